"""Offline studies whose tables go into docs/benchmarks.md."""
