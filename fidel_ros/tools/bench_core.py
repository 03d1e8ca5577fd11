"""Latency benchmarks of the detector core on a random memory (wired into ``fidel bench``).

Queries walk through the memory at demo pace (step t at frame t), with noise, so that the
filter follows them as it does a nominal episode. Times are wall-clock per frame. Random
features make Sinkhorn converge unrealistically fast, so by default it runs a fixed number of
iterations (``tol=0``, ``max_iter`` of the scorer): an upper bound of the real cost. The
searches the filter is compared with are timed by benchmarks/searches.py through
``bench_detector``'s ``scorer_type``.
"""

import time
from typing import Any, Callable

import numpy as np
import ot
import torch

from fidel_ros.core.choices import DEFAULT_SEARCH
from fidel_ros.core.detection.scoring import Scorer
from fidel_ros.core.detection.transport import PreparedMemory, relative_epsilon, sinkhorn


class _RandomMemory:
    def __init__(self, steps: int, patches: int, dim: int, device: str, seed: int = 0,
                 name: str = 'camera'):
        self.name = name
        generator = torch.Generator().manual_seed(seed)
        base = torch.randn(patches, dim, generator=generator)
        walk = torch.cumsum(0.05 * torch.randn(steps, patches, dim, generator=generator), 0)
        self.mean = (base + walk).to(device)
        self.std = (0.5 + 0.5 * torch.rand(steps, patches, dim, generator=generator)).to(device)
        # Seven joints moving smoothly through the task, as the filter's evidence.
        self.joint_mean = torch.cumsum(0.05 * torch.randn(steps, 7, generator=generator), 0)
        self.joint_std = torch.full((steps, 7), 0.02)
        self.metadata = {'episode_lengths': [steps]}


class _RandomCameras:
    """A random memory of several cameras (one _RandomMemory each, the joints the first's),
    as the scorer reads one: ``cameras``, ``joint_mean``, ``joint_std``, ``metadata``."""

    def __init__(self, cameras: int, steps: int, patches: int, dim: int, device: str):
        self.cameras = [_RandomMemory(steps, patches, dim, device, seed=i, name=f'camera{i}')
                        for i in range(cameras)]
        first = self.cameras[0]
        self.joint_mean, self.joint_std, self.metadata = \
            first.joint_mean, first.joint_std, first.metadata


def _queries(memory: _RandomMemory, n_frames: int, seed: int = 1) -> list[torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    steps = memory.mean.shape[0]
    return [memory.mean[i % steps] + 0.5 * memory.std[i % steps] * torch.randn(
        memory.mean.shape[1:], generator=generator).to(memory.mean.device)
        for i in range(n_frames)]


def _sync(device: str) -> None:
    if str(device).startswith('cuda'):
        torch.cuda.synchronize()


def matmul_gflops(m: int = 2048, k: int = 256, n: int = 256, repeats: int = 20,
                  device: str = 'cpu') -> float:
    """Measured float32 matrix-multiply throughput (GFLOP/s) at a cost-matrix-like shape."""
    a = torch.randn(m, k, device=device)
    b = torch.randn(k, n, device=device)
    torch.matmul(a, b)
    _sync(device)
    start = time.perf_counter()
    for _ in range(repeats):
        torch.matmul(a, b)
    _sync(device)
    return 2.0 * m * k * n * repeats / (time.perf_counter() - start) / 1e9


def bench_detector(T: int, P: int, F: int, n_frames: int = 20, device: str = 'cpu', *,
                   scorer_type: type[Scorer] = Scorer, search: str = DEFAULT_SEARCH,
                   looked_at: Callable[[Scorer], int] | None = None,
                   **scorer_options: Any) -> dict[str, Any]:
    """Per-frame milliseconds of cost, Sinkhorn and the whole scorer for one configuration.

    ``cost_ms`` is the cost matrices for the steps a frame looks at (``looked_at(scorer)``;
    the filter's one step by default): squared costs and lower bounds, as the search
    computes them; ``sinkhorn_ms`` is Sinkhorn on as many steps as the scorer evaluated on
    average; ``total_ms`` is the median ``Scorer.score`` time after the first frame, whose
    time is ``acquisition_ms``. ``scorer_type`` and ``search``: the scorer timed (a
    subclass times the study's searches: benchmarks/searches.py).
    """
    memory = _RandomMemory(T, P, F, device)
    queries = _queries(memory, n_frames + 1)
    scorer = scorer_type(memory, search=search, device=device,
                         **{'tol': 0.0, **scorer_options})
    joints = [memory.joint_mean[i % T].numpy() for i in range(n_frames + 1)]
    start = time.perf_counter()
    scorer.score(queries[0], joints[0])
    _sync(device)
    acquisition = time.perf_counter() - start
    queries = queries[1:]
    results, times = [], []
    for q, j in zip(queries, joints[1:]):
        start = time.perf_counter()
        results.append(scorer.score(q, j))
        _sync(device)
        times.append(time.perf_counter() - start)
    # The median resists other processes on a shared machine better than the mean.
    total = float(np.median(times))
    evaluated = float(np.mean([r.n_steps_evaluated for r in results]))
    iterations = float(np.mean([r.n_iter for r in results]))

    prepared = PreparedMemory.from_stats(memory.mean, memory.std, device=device)
    looked = 1 if looked_at is None else looked_at(scorer)
    steps = torch.arange(looked, device=device)
    terms = [prepared.query_terms(q) for q in queries]
    buffer = torch.empty(looked * P * P, device=device)
    start = time.perf_counter()
    for t in terms:
        prepared.squared_costs(t, steps, out=buffer)
    _sync(device)
    cost_time = (time.perf_counter() - start) / n_frames
    batch = max(1, int(round(evaluated)))
    costs = [prepared.costs_from_terms(t, steps[:batch]) for t in terms]
    epsilon = relative_epsilon(costs[0][0].T, scorer.epsilon_rel)
    start = time.perf_counter()
    for c in costs:
        sinkhorn(c, epsilon, max_iter=scorer.max_iter, tol=scorer.tol)
    _sync(device)
    sinkhorn_time = (time.perf_counter() - start) / n_frames

    flops = 2.0 * looked * P * 2 * F * P
    gflops = matmul_gflops(m=min(looked * P, 8192), k=2 * F, n=P, device=device)
    return {
        'T': T, 'P': P, 'F': F, 'search': search, 'device': str(device),
        'threads': torch.get_num_threads(), 'n_frames': n_frames,
        'cost_ms': 1000 * cost_time, 'sinkhorn_ms': 1000 * sinkhorn_time,
        'total_ms': 1000 * total, 'acquisition_ms': 1000 * acquisition,
        'steps_evaluated': evaluated,
        'sinkhorn_iterations': iterations, 'cost_gflop': flops / 1e9,
        'matmul_gflops': gflops, 'cost_ms_at_matmul_peak': 1000 * flops / (gflops * 1e9),
    }


def bench_reference_emd(T: int, P: int, F: int, n_frames: int = 2) -> dict[str, Any]:
    """The published way: exact EMD (``ot.emd2``) in a Python loop over all T steps."""
    memory = _RandomMemory(T, P, F, 'cpu')
    queries = _queries(memory, n_frames)
    prepared = PreparedMemory.from_stats(memory.mean, memory.std)
    weights = np.full(P, 1.0 / P)
    start = time.perf_counter()
    for q in queries:
        costs = prepared.costs(q).double().numpy()
        values = [ot.emd2(weights, weights, costs[t]) for t in range(T)]
        int(np.argmin(values))
    total = (time.perf_counter() - start) / n_frames
    return {'T': T, 'P': P, 'F': F, 'search': 'reference-emd', 'device': 'cpu',
            'threads': torch.get_num_threads(), 'n_frames': n_frames,
            'total_ms': 1000 * total}


# Frame sets scored before the timed ones: the first pays for the acquisition, the next few
# for lazy allocations (measured: up to 0.3 s each on a busy 2-core machine).
FRAME_SET_WARM_UP = 5


def bench_frame_set(cameras: int, T: int, encoder: Any, n_frames: int = 20,
                    device: str = 'cpu',
                    image_size: tuple[int, int] = (224, 224)) -> dict[str, Any]:
    """Per-frame-set milliseconds (p50 and p95) of a frame set of ``cameras`` cameras as the
    pipeline scores it: the cameras' frames encoded in one call (``encoder``: an Encoder;
    None: not timed), then one filter step and one transport per camera against a random
    memory of T steps per camera (tol=0, as ``bench_detector``). The scored features walk
    through the memory at demo pace, so the filter follows them as a nominal episode."""
    if cameras < 1:
        raise ValueError(f'a frame set has at least one camera; got {cameras}')
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, size=(*image_size, 3), dtype=np.uint8)
              for _ in range(cameras)]
    if encoder is not None:
        P, F = int(encoder.grid[0] * encoder.grid[1]), int(encoder.feature_dim)
        encoder.encode(frames)  # warm-up
    else:
        P, F = 196, 128
    memory = _RandomCameras(cameras, T, P, F, device)
    queries = [_queries(camera, n_frames + FRAME_SET_WARM_UP) for camera in memory.cameras]
    joints = [memory.joint_mean[i % T].numpy() for i in range(n_frames + FRAME_SET_WARM_UP)]
    scorer = Scorer(memory, search=DEFAULT_SEARCH, device=device, tol=0.0)
    for i in range(FRAME_SET_WARM_UP):  # acquisition and lazy allocations, not timed
        scorer.score([q[i] for q in queries], joints[i])
    encode_ms, score_ms = [], []
    for i in range(FRAME_SET_WARM_UP, n_frames + FRAME_SET_WARM_UP):
        start = time.perf_counter()
        if encoder is not None:
            encoder.encode(frames)
        _sync(device)
        encoded = time.perf_counter()
        scorer.score([q[i] for q in queries], joints[i])
        _sync(device)
        done = time.perf_counter()
        encode_ms.append(1000 * (encoded - start))
        score_ms.append(1000 * (done - encoded))
    total = np.add(encode_ms, score_ms)
    return {
        'stage': 'frame_set', 'cameras': cameras, 'T': T, 'P': P, 'F': F,
        'encoder': getattr(encoder, 'name', None), 'runtime': getattr(encoder, 'runtime', None),
        'device': str(device), 'threads': torch.get_num_threads(), 'n_frames': n_frames,
        'encode_ms_p50': float(np.median(encode_ms)),
        'score_ms_p50': float(np.median(score_ms)),
        'ms_per_frame_set_p50': float(np.median(total)),
        'ms_per_frame_set_p95': float(np.percentile(total, 95)),
    }
