"""Thread count and floating-point settings for everything that runs torch or ONNX Runtime.

One place for them, called by every command that encodes or scores (build-memory, replay,
bench, demo, the monitor node) before it builds an encoder: ONNX Runtime sessions take their
thread count from torch's when they are created.
"""

from __future__ import annotations

# One thread is the fastest setting measured on a 2-core machine: at batch 1 the encoder and
# the scorer's small products gain little from a second thread, which the camera callback,
# the VLM worker or a second replay job then lack (docs/benchmarks.md).
DEFAULT_THREADS = 1


def configure(threads: int | None = None, flush_denormal: bool = True) -> int:
    """Set torch's intra-op threads (``None``: DEFAULT_THREADS) and flush denormal floats to
    zero; returns the thread count in force.

    Denormals (values below 1e-38 in float32) take a slow path on x86 CPUs; the encoder's
    activations produce some, and flushing them measured up to 1.5x faster for torch's
    EfficientNet-Lite0 (issue 16). Nothing this project computes depends on them.
    """
    import torch

    count = DEFAULT_THREADS if threads is None else int(threads)
    if count < 1:
        raise ValueError(f'threads must be at least 1; got {threads}')
    torch.set_num_threads(count)
    torch.set_flush_denormal(flush_denormal)
    return torch.get_num_threads()
