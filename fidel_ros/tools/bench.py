"""`fidel bench`: per-stage latency and throughput on this machine.

Encoders are timed on random frames at their input size; the detector (the filter: cost
matrices and Sinkhorn against a random memory) per memory size by fidel_ros.tools.bench_core,
which also times the published way of computing it (exact EMD in a Python loop over t). The
searches the filter is compared with are timed by benchmarks/searches.py.
"""

from collections.abc import Sequence
import errno
import json
from pathlib import Path
import platform
import time
from typing import Any

import numpy as np
import torch

from fidel_ros.tools.bench_core import (bench_detector, bench_frame_set, bench_reference_emd,
                                        matmul_gflops)
from fidel_ros.core.choices import DEFAULT_SEARCH
from fidel_ros.core.device import resolve_device
from fidel_ros.core.encoders.backbones import (build_encoder, DEFAULT_ENCODER, _dinov2_encoder,
                                               _resnet_encoder)
from fidel_ros.core.encoders.encoder import Encoder

# The hub encoders' architectures (microsoft/resnet-18, facebook/dinov2-small / -base), for
# timing them where their weights cannot be had: speed does not depend on the weights.
_HUB_CONFIGS: dict[str, dict[str, Any]] = {
    'resnet18': dict(embedding_size=64, hidden_sizes=[64, 128, 256, 512], depths=[2, 2, 2, 2],
                     layer_type='basic'),
    'dinov2-small': dict(hidden_size=384, num_hidden_layers=12, num_attention_heads=6,
                         intermediate_size=1536, patch_size=14, image_size=224),
    'dinov2-base': dict(hidden_size=768, num_hidden_layers=12, num_attention_heads=12,
                        intermediate_size=3072, patch_size=14, image_size=224),
}


def _random_hub_encoder(name: str, device: str) -> Encoder:
    # heavy (about 2 s): only --random-weights needs transformers
    from transformers import Dinov2Config, Dinov2Model, ResNetConfig, ResNetModel

    torch.manual_seed(0)
    if name == 'resnet18':
        resnet = ResNetModel(ResNetConfig(**_HUB_CONFIGS[name]))
        return _resnet_encoder(name, resnet, 'random', device, (224, 224))
    dinov2 = Dinov2Model(Dinov2Config(**_HUB_CONFIGS[name]))
    return _dinov2_encoder(name, dinov2, 'random', device, (224, 224))


def bench_encoder(name: str, device: str, n_frames: int, batch: int = 1,
                  image_size: tuple[int, int] = (224, 224), runtime: str = 'auto',
                  random_weights: bool = False) -> dict:
    if random_weights and name in _HUB_CONFIGS:
        encoder = _random_hub_encoder(name, device)
        encoder.use_runtime(runtime)
    else:
        encoder = build_encoder(name, device=device, runtime=runtime)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, size=(batch, *image_size, 3), dtype=np.uint8)
    encoder.encode(frames)  # warm-up
    times = []
    for _ in range(max(1, n_frames // batch)):
        start = time.perf_counter()
        encoder.encode(frames)
        if device.startswith('cuda'):
            torch.cuda.synchronize()
        times.append((time.perf_counter() - start) / batch)
    return {'stage': 'encoder', 'encoder': name, 'runtime': encoder.runtime, 'batch': batch,
            'grid': list(encoder.grid),
            'F': encoder.feature_dim, 'ms_per_frame_p50': float(np.median(times) * 1e3),
            'ms_per_frame_p95': float(np.percentile(times, 95) * 1e3)}


def bench(*, steps: Sequence[int] = (100, 300), patches: Sequence[int] = (196,),
          features: Sequence[int] = (128,), frames: int = 20,
          encoders: Sequence[str] = (DEFAULT_ENCODER,),
          runtimes: Sequence[str] = ('auto',), random_weights: bool = False,
          reference: bool = False, device: str = 'cpu', cameras: Sequence[int] = (),
          json_path: str | Path | None = None) -> list[dict]:
    """`fidel bench`: time the encoders and the detector (the filter) at every size given,
    print the tables and return the rows (also written to `json_path` as JSON when given).
    ``cameras``: also time a frame set of that many cameras end to end (the first encoder
    and runtime, one encoder call for the set, the filter and one transport per camera) at
    every memory size of ``steps``: p50 and p95 milliseconds per frame set.

    Threads and denormal flushing are the caller's (fidel_ros.runtime.settings.set_threads).
    """
    results = []
    device = resolve_device(device)
    if json_path:  # before the timings, which take minutes: not an error after them
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        if Path(json_path).is_dir():
            raise IsADirectoryError(errno.EISDIR, 'bench --json names a folder; give a file '
                                    'name', str(json_path))
    print(f'# fidel bench on {platform.processor() or platform.machine()}, '
          f'torch {torch.__version__}, {torch.get_num_threads()} threads, device {device}')
    gflops = matmul_gflops(device=device)
    print(f'matmul throughput: {gflops:.1f} GFLOP/s (float32)')
    for name in encoders:
        for runtime in runtimes:
            for batch in (1, 8):
                row = bench_encoder(name, device, frames, batch, runtime=runtime,
                                    random_weights=random_weights)
                results.append(row)
                print(f"encoder {name:<18} {row['runtime']:<11} batch {batch}: "
                      f"{row['ms_per_frame_p50']:6.1f} ms/frame "
                      f"(p95 {row['ms_per_frame_p95']:.1f}), grid {row['grid']}, F={row['F']}")
    print('| search | T | P | F | cost ms | sinkhorn ms | total ms/frame | steps/frame |')
    print('|---|---|---|---|---|---|---|---|')
    for memory_steps in steps:
        for patch_count in patches:
            for feature_dim in features:
                row = bench_detector(memory_steps, patch_count, feature_dim, frames, device)
                row.update({'stage': 'detector', 'search': DEFAULT_SEARCH, 'T': memory_steps,
                            'P': patch_count, 'F': feature_dim})
                results.append(row)
                print(f"| {DEFAULT_SEARCH} | {memory_steps} | {patch_count} | {feature_dim} | "
                      f"{row['cost_ms']:.2f} | {row['sinkhorn_ms']:.2f} | "
                      f"{row['total_ms']:.2f} | {row['steps_evaluated']:.1f} |")
                if reference:
                    row = bench_reference_emd(memory_steps, patch_count, feature_dim,
                                              max(2, frames // 10))
                    row.update({'stage': 'reference_emd', 'T': memory_steps, 'P': patch_count,
                                'F': feature_dim})
                    results.append(row)
                    print(f"| published (ot.emd2 loop) | {memory_steps} | {patch_count} | "
                          f"{feature_dim} | | | {row['total_ms']:.1f} | {memory_steps} |")
    if cameras:
        encoder = None
        if encoders:
            if random_weights and encoders[0] in _HUB_CONFIGS:
                encoder = _random_hub_encoder(encoders[0], device)
                encoder.use_runtime(runtimes[0])
            else:
                encoder = build_encoder(encoders[0], device=device, runtime=runtimes[0])
        print('| cameras | T | encoder | encode ms p50 | score ms p50 | frame set ms p50 | '
              'frame set ms p95 |')
        print('|---|---|---|---|---|---|---|')
        for count in cameras:
            for memory_steps in steps:
                row = bench_frame_set(count, memory_steps, encoder, frames, device)
                results.append(row)
                print(f"| {count} | {memory_steps} | {row['encoder'] or '-'} "
                      f"({row['runtime'] or '-'}) | {row['encode_ms_p50']:.1f} | "
                      f"{row['score_ms_p50']:.1f} | {row['ms_per_frame_set_p50']:.1f} | "
                      f"{row['ms_per_frame_set_p95']:.1f} |")
    if json_path:
        with open(json_path, 'w') as handle:
            json.dump({'matmul_gflops': gflops, 'results': results}, handle, indent=1)
    return results
