"""Two baselines on the same patch features as FIDeL, for the scenario studies.

- PatchCore-style (framewise, time-agnostic): the score of a frame is the largest, over its
  patches, nearest-neighbour distance to a bank of patches from every frame of the memory
  episodes (a seeded random subsample of them: a random coreset).
- PaDiM-style (phase-indexed, per-step diagonal Gaussian): each frame is compared with the
  memory step at its normalised progress; the score is the largest, over patches, normalised
  distance sqrt(mean_f ((q - mu) / sigma)^2) with the memory's mean and (floored) std, the
  diagonal of FIDeL's ground cost. Indexing by frame_index / (N - 1) needs the episode length
  N, which an online monitor does not know (a cheat in favour of the baseline); indexing by
  the demonstrations' pace (``pace``) is what a live monitor could do.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from fidel_ros.errors import FidelError


class BaselineError(FidelError, ValueError):
    """Features or memory statistics that the baselines cannot use; says what to fix."""


def _check_features(features: torch.Tensor, name: str = 'features') -> None:
    if not isinstance(features, torch.Tensor) or features.ndim != 3:
        shape = tuple(features.shape) if isinstance(features, torch.Tensor) else type(features)
        raise BaselineError(f'{name} must be a (N, P, F) tensor of patch features; got {shape}')
    if features.shape[0] == 0:
        raise BaselineError(f'{name} has no frames')


def patch_bank(episodes: Sequence[torch.Tensor], size: int | None = 16384,
               seed: int = 0) -> torch.Tensor:
    """All patches (M, F) of the memory episodes' frames, or a seeded random subsample of
    ``size`` of them (None: keep all)."""
    if not episodes:
        raise BaselineError('no memory episodes to build a patch bank from')
    for i, episode in enumerate(episodes):
        _check_features(episode, f'memory episode {i}')
    dims = {int(e.shape[2]) for e in episodes}
    if len(dims) != 1:
        raise BaselineError(f'memory episodes have different feature dims {sorted(dims)}; '
                            'encode them all with the same encoder')
    bank = torch.cat([e.reshape(-1, e.shape[2]) for e in episodes]).float()
    if size is not None:
        if size < 1:
            raise BaselineError(f'bank size must be positive (or None for all); got {size}')
        if size < len(bank):
            generator = torch.Generator().manual_seed(seed)
            keep = torch.randperm(len(bank), generator=generator)[:size]
            bank = bank[keep.sort().values]
    return bank


def patchcore_scores(features: torch.Tensor, bank: torch.Tensor,
                     frames_per_chunk: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Scores (N,) and per-patch nearest-neighbour distances (N, P) of frames (N, P, F)."""
    _check_features(features)
    if bank.ndim != 2 or bank.shape[1] != features.shape[2]:
        raise BaselineError(f'bank must be (M, {features.shape[2]}) like the features; got '
                            f'{tuple(bank.shape)}')
    if frames_per_chunk < 1:
        raise BaselineError(f'frames_per_chunk must be positive; got {frames_per_chunk}')
    n, p, f = features.shape
    bank = bank.to(features.device, torch.float32)
    distances = []
    for start in range(0, n, frames_per_chunk):
        queries = features[start:start + frames_per_chunk].reshape(-1, f).float()
        nearest = torch.cdist(queries, bank).amin(dim=1)
        distances.append(nearest.reshape(-1, p))
    heat = torch.cat(distances).cpu().numpy().astype(np.float64)
    return heat.max(axis=1), heat


def phase_steps(n_frames: int, steps: int, pace: int | None = None) -> np.ndarray:
    """Memory step (n_frames,) of each frame by its phase.

    Without ``pace``: frame i of an episode of n_frames maps to round(i / (n_frames - 1) *
    (steps - 1)), the normalised progress, which needs the episode length. With ``pace``
    (the demonstrations' length in frames): round(i / (pace - 1) * (steps - 1)), clipped at
    the last step, i.e. the frame is assumed to run at the demonstrations' speed.
    """
    if n_frames < 1 or steps < 1:
        raise BaselineError(f'need at least one frame and one step; got {n_frames} frames, '
                            f'{steps} steps')
    if pace is not None and pace < 2:
        raise BaselineError(f'pace (demonstration length in frames) must be >= 2; got {pace}')
    length = n_frames if pace is None else pace
    if length == 1:
        return np.zeros(n_frames, dtype=np.int64)
    progress = np.arange(n_frames) / (length - 1)
    return np.minimum(np.rint(progress * (steps - 1)), steps - 1).astype(np.int64)


def padim_scores(features: torch.Tensor, mean: torch.Tensor, std: torch.Tensor,
                 steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scores (N,) and per-patch normalised distances (N, P) of frames (N, P, F), frame i
    compared with memory step ``steps[i]`` of ``mean`` and ``std`` (T, P, F)."""
    _check_features(features)
    if mean.ndim != 3 or mean.shape != std.shape or mean.shape[1:] != features.shape[1:]:
        raise BaselineError(
            f'memory mean and std must be (T, {features.shape[1]}, {features.shape[2]}) like '
            f'the features; got {tuple(mean.shape)} and {tuple(std.shape)}: use the encoder '
            'that built the memory')
    steps = np.asarray(steps)
    if steps.shape != (features.shape[0],):
        raise BaselineError(f'need one memory step per frame ({features.shape[0]}); got '
                            f'shape {steps.shape}')
    if steps.size and (steps.min() < 0 or steps.max() >= mean.shape[0]):
        raise BaselineError(f'memory steps must be in [0, {mean.shape[0]}); got '
                            f'{int(steps.min())}..{int(steps.max())}')
    index = torch.as_tensor(steps, dtype=torch.long, device=mean.device)
    z = (features.to(mean.device).float() - mean[index]) / std[index]
    heat = z.pow(2).mean(dim=2).sqrt().cpu().numpy().astype(np.float64)
    return heat.max(axis=1), heat
