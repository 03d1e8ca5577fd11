"""Test plans with a number of episodes per kind, the kinds spread evenly over the plan."""

from __future__ import annotations

from collections.abc import Mapping

from fidel_ros.sim.metaworld_scenes import SimError


def interleave(counts: Mapping[str, int]) -> list[str]:
    """The kind of every test episode, ``counts[kind]`` of each, spread evenly: the j-th
    episode of a kind of n sits at (j + 1/2) / n of the plan (ties in ``counts`` order), so a
    plan cut short keeps about the same share of every kind."""
    bad = {k: n for k, n in counts.items() if not isinstance(n, int) or n < 0}
    if bad:
        raise SimError(f'episode counts must be whole numbers >= 0; got {bad}')
    slots = [((j + 0.5) / n, order, kind) for order, (kind, n) in enumerate(counts.items())
             for j in range(n)]
    return [kind for *_, kind in sorted(slots)]
