"""Building a memory: per-step mean and floored std of the memory demonstrations' patch
features (and joint states), their frames aligned onto the memory steps."""

from __future__ import annotations

import json
import platform
from collections.abc import Mapping
from typing import Any, Callable, Iterable, Iterator, Sequence

import numpy as np
import torch

from fidel_ros import __version__
from fidel_ros.core.encoders.errors import EncoderError
from fidel_ros.core.images import rgb_to_jpeg
from fidel_ros.core.cameras import CameraNameError, check_camera_name, DEFAULT_CAMERA
from fidel_ros.core.memory.memory import CAMERA_FIELDS, CameraMemory, FidelMemoryError, Memory
from fidel_ros.core.encoders.pca import PCAReducer

ABS_STD_FLOOR = 1e-6
JOINT_ABS_STD_FLOOR = 1e-4
# Each joint's std at least this fraction of its std over the whole task (docs/method.md,
# step 4): the fraction the visual channel's spread is floored at of its level.
JOINT_STD_FLOOR_REL = 0.2
REFERENCE_MAX_SIDE = 320
REFERENCE_JPEG_QUALITY = 85
_END = object()


class MemoryBuildError(FidelMemoryError):
    """The inputs to build_memory are inconsistent."""


def check_name(name: str) -> str:
    """A camera name the memory can hold (core.cameras.check_camera_name), else
    MemoryBuildError."""
    try:
        return check_camera_name(name)
    except CameraNameError as exc:
        raise MemoryBuildError(str(exc)) from None


def align_to_steps(n_frames: int, steps: int) -> np.ndarray:
    """Memory step of each frame by normalised progress: (n_frames,) int, monotone.

    The first frame maps to step 0 and the last to steps - 1; when n_frames >= steps every
    step receives at least one frame.
    """
    if n_frames < 1 or steps < 1:
        raise MemoryBuildError(f'cannot align {n_frames} frames onto {steps} steps')
    if n_frames == 1:
        return np.zeros(1, dtype=np.int64)
    progress = np.arange(n_frames) / (n_frames - 1)
    return np.rint(progress * (steps - 1)).astype(np.int64)


def step_to_frame(n_frames: int, steps: int) -> np.ndarray:
    """Nearest frame of each memory step by normalised progress: (steps,) int."""
    if n_frames < 1 or steps < 1:
        raise MemoryBuildError(f'cannot align {n_frames} frames onto {steps} steps')
    if steps == 1:
        return np.zeros(1, dtype=np.int64)
    progress = np.arange(steps) / (steps - 1)
    return np.rint(progress * (n_frames - 1)).astype(np.int64)


def default_steps(lengths: Sequence[int], cap: int = 300) -> int:
    """The median episode length, capped at ``cap``."""
    if len(lengths) == 0 or min(lengths) < 1:
        raise MemoryBuildError(f'episode lengths must be positive, got {list(lengths)}')
    return int(max(1, min(cap, int(np.median(lengths)))))


def _pool_steps(x: torch.Tensor, radius: int) -> torch.Tensor:
    """Sum over steps t-radius..t+radius (clipped) along dim 0."""
    if radius <= 0:
        return x
    csum = torch.cat([torch.zeros_like(x[:1]), x.cumsum(0)])
    steps = x.shape[0]
    hi = torch.clamp(torch.arange(steps) + radius + 1, max=steps)
    lo = torch.clamp(torch.arange(steps) - radius, min=0)
    return csum[hi] - csum[lo]


def _encode_jpeg(rgb: np.ndarray, max_side: int, quality: int) -> bytes:
    if not (isinstance(rgb, np.ndarray) and rgb.ndim == 3 and rgb.shape[2] == 3
            and rgb.dtype == np.uint8):
        raise MemoryBuildError(
            f'reference frames must be RGB uint8 arrays (H, W, 3), got '
            f'{getattr(rgb, "dtype", type(rgb).__name__)} {getattr(rgb, "shape", "")}')
    return rgb_to_jpeg(rgb, quality, max_side=max_side)


def _versions() -> dict[str, str]:
    return {'fidel_ros': __version__, 'torch': torch.__version__, 'numpy': np.__version__,
            'python': platform.python_version()}


ReferenceSource = Sequence[np.ndarray] | np.ndarray | Callable[[int], np.ndarray] | None
# One episode's patch features: one camera's (N, P, F), or each camera's by name.
EpisodeFeatures = torch.Tensor | Mapping[str, torch.Tensor]


def build_memory(features: Iterable[EpisodeFeatures],
                 joints: Iterable[np.ndarray | None] | None,
                 reference_frames: ReferenceSource | Mapping[str, ReferenceSource],
                 encoder_config: dict[str, Any], grid: tuple[int, int], steps: int,
                 std_floor_rel: float = 0.1, pool_steps: int = 1,
                 metadata: dict[str, Any] | None = None,
                 reduction_state: dict[str, torch.Tensor] | None = None,
                 joint_std_floor_rel: float = JOINT_STD_FLOOR_REL,
                 pca_dims: int | None = None,
                 pca_seed: int = 0, frame_steps: Sequence[np.ndarray] | None = None,
                 alignment: str = 'normalised progress', typical_floor: bool = True,
                 camera: str = DEFAULT_CAMERA,
                 camera_metadata: Mapping[str, Mapping[str, Any]] | None = None) -> Memory:
    """Per-step mean and floored std of the memory episodes' patch features, per camera.

    ``features``: one item per memory episode (any iterable, e.g. a generator that encodes
    episode after episode: only running sums are kept), a (N_i, P, F) tensor of one camera
    (named ``camera``) or a mapping camera name -> (N_i, P, F) tensor, the same cameras in
    every episode (each row one frame set: the cameras' frames of one moment). ``joints``:
    one (N_i, J) array or None per episode (episodes without joints are left out of the
    joint statistics), or None for no joints at all. ``reference_frames``: T frames (one
    per step), an episode's N frames (subsampled onto the steps), a callable step -> frame,
    or None; by camera name for several cameras. Frames are aligned to steps by normalised
    progress; a step that gets no frame of an episode (a short episode) takes its nearest
    one. The std (population, ddof=0) pools steps t +- pool_steps and is floored at
    std_floor_rel times each feature's overall std, at an absolute epsilon and, with
    ``typical_floor``, at its median over the steps (``_at_least_typical``); the joint
    states' std likewise, but at ``joint_std_floor_rel`` times each joint's overall std
    (demonstrations that hold a joint alike at every step do not make a run that holds it
    a little otherwise a failure). Every camera is encoded alike (``encoder_config``, ``grid``);
    ``camera_metadata`` adds fields of each camera (its frame size, topic, storage).

    ``frame_steps`` (one (K_i, 2) array of (frame, step) pairs per episode, e.g. from
    ``fidel_ros.core.memory.alignment.align_episodes``) replaces the alignment by normalised
    progress; ``alignment`` names the method in the metadata.

    ``pca_dims`` fits a PCA on the memory features of one camera, stores it in the camera's
    ``reduction`` and records it in its encoder config (the features must then all fit in
    RAM at once); ``reduction_state`` instead declares that ``features`` are already reduced
    by it.
    """
    if pca_dims is not None:
        features, reduction_state, encoder_config = _fit_pca(
            features, pca_dims, pca_seed, reduction_state, encoder_config)
    if steps < 1:
        raise MemoryBuildError(f'steps must be >= 1, got {steps}')
    if pool_steps < 0 or std_floor_rel < 0 or joint_std_floor_rel < 0:
        raise MemoryBuildError('pool_steps, std_floor_rel and joint_std_floor_rel must be >= 0')
    n_patches = int(grid[0]) * int(grid[1])
    visual: dict[str, _StepMoments] = {}
    joint = _StepMoments(steps)
    lengths: list[int] = []
    joint_iter = iter(joints) if joints is not None else None
    pairs_iter = iter(frame_steps) if frame_steps is not None else None
    for i, item in enumerate(features):
        by_camera = _by_camera(item, camera, i)
        if visual and list(by_camera) != list(visual):
            raise MemoryBuildError(f'episode {i} has the cameras {list(by_camera)}, earlier '
                                   f'episodes {list(visual)}')
        length = _check_episode_features(by_camera, i, n_patches, grid, visual)
        pairs = _next_pairs(pairs_iter, i, length, steps)
        for name, feats in by_camera.items():
            visual.setdefault(name, _StepMoments(steps)).add(
                feats.detach().to('cpu', torch.float64), pairs)
        lengths.append(length)
        q = _next_joints(joint_iter, i)
        if q is not None:
            dim = None if joint.sums is None else joint.sums.shape[1]
            if q.ndim != 2 or len(q) != length or (dim is not None and q.shape[1] != dim):
                raise MemoryBuildError(
                    f'joint states of episode {i} have shape {q.shape}, expected '
                    f'({length}, {dim or "J"}) (one row per frame, the same joints in '
                    f'every episode)')
            if not np.isfinite(q).all():
                raise MemoryBuildError(f'joint states of episode {i} hold NaN or inf')
            joint.add(torch.from_numpy(q), pairs)
    if not lengths:
        raise MemoryBuildError('no memory episodes: give at least one episode of features')
    if joint_iter is not None and next(joint_iter, _END) is not _END:
        raise MemoryBuildError(
            f'more joint entries than the {len(lengths)} feature episodes; pass None for '
            f'episodes without joint states')
    if reduction_state and len(visual) > 1:
        raise MemoryBuildError('a PCA reduces the features of one camera; a memory of several '
                               'cameras is built without --pca')

    references = (reference_frames if isinstance(reference_frames, Mapping)
                  else {name: reference_frames for name in visual})
    extra = camera_metadata or {}
    cameras = []
    for name, moments in visual.items():
        mean, std = moments.moments(pool_steps)
        floor = torch.clamp(std_floor_rel * moments.overall_std(), min=ABS_STD_FLOOR)
        std = torch.maximum(std, floor)
        if typical_floor:
            std = _at_least_typical(std)
        camera_meta = dict(extra.get(name, {}))
        camera_meta.update({'encoder': json.loads(json.dumps(encoder_config)),
                            'grid': [int(grid[0]), int(grid[1])], 'n_patches': n_patches,
                            'feature_dim': int(mean.shape[2])})
        cameras.append(CameraMemory(
            check_name(name), mean.to(torch.float32), std.to(torch.float32),
            reference_frame_bytes(references.get(name), steps), camera_meta,
            dict(reduction_state or {})))
    joint_mean = joint_std = None
    if joint.sums is not None:
        joint_mean, joint_std = joint.moments(pool_steps)
        joint_std = torch.maximum(joint_std, torch.clamp(
            joint_std_floor_rel * joint.overall_std(), min=JOINT_ABS_STD_FLOOR))
        if typical_floor:
            joint_std = _at_least_typical(joint_std)
        joint_mean, joint_std = joint_mean.to(torch.float32), joint_std.to(torch.float32)

    meta = {k: v for k, v in (metadata or {}).items() if k not in CAMERA_FIELDS}
    meta.update({
        'steps': int(steps),
        'std_floor_rel': float(std_floor_rel),
        'joint_std_floor_rel': float(joint_std_floor_rel),
        'std_floor': 'median over steps' if typical_floor else 'none',
        'std_floor_abs': ABS_STD_FLOOR,
        'pool_steps': int(pool_steps),
        'episode_lengths': lengths,
        'n_memory_episodes': len(lengths),
        'n_joint_episodes': joint.episodes,
        'alignment': alignment if frame_steps is not None else 'normalised progress',
        'versions': _versions(),
    })
    return Memory(cameras=cameras, joint_mean=joint_mean, joint_std=joint_std, metadata=meta)


def _by_camera(item: EpisodeFeatures, camera: str, i: int) -> dict[str, torch.Tensor]:
    if isinstance(item, Mapping):
        if not item:
            raise MemoryBuildError(f'episode {i} has no camera')
        return dict(item)
    return {camera: item}


def _check_episode_features(by_camera: Mapping[str, torch.Tensor], i: int, n_patches: int,
                            grid: tuple[int, int], visual: Mapping[str, '_StepMoments']) -> int:
    """The episode's frame count; MemoryBuildError for features of the wrong shape."""
    lengths = set()
    for name, feats in by_camera.items():
        where = f'episode {i}' + (f', camera {name}' if len(by_camera) > 1 else '')
        if not isinstance(feats, torch.Tensor) or feats.ndim != 3 or len(feats) == 0:
            raise MemoryBuildError(
                f'{where} features must be a (N>0, P, F) tensor, got '
                f'{tuple(getattr(feats, "shape", ()))}')
        if feats.shape[1] != n_patches:
            raise MemoryBuildError(
                f'{where} has {feats.shape[1]} patches but grid {tuple(grid)} has '
                f'{n_patches}')
        sums = visual[name].sums if name in visual else None
        if sums is not None and feats.shape[2] != sums.shape[2]:
            raise MemoryBuildError(
                f'{where} has {feats.shape[2]} features, earlier episodes {sums.shape[2]}')
        lengths.add(len(feats))
    if len(lengths) != 1:
        raise MemoryBuildError(f'episode {i}: the cameras have {sorted(lengths)} frames; each '
                               'row is one frame set, so every camera needs one per row')
    return lengths.pop()


def _at_least_typical(std: torch.Tensor) -> torch.Tensor:
    """Each component's per-step spread (T, ...) at least its median over the steps.

    Where every demonstration is nearly identical (a fixed home pose, the first steps of a
    task, a gripper resting at its limit) the spread measured at a step is about zero, and
    a run that starts a millimetre or a few milliseconds otherwise would be many sigma out:
    no step is taken to be surer than the demonstrations are at a typical step of the task
    (how much they differ elsewhere; docs/method.md, step 4).
    """
    return torch.maximum(std, std.median(dim=0, keepdim=True).values)


def _fit_pca(features: Iterable[EpisodeFeatures], dims: int, seed: int,
             reduction_state: dict[str, torch.Tensor] | None, encoder_config: dict[str, Any]
             ) -> tuple[list[torch.Tensor], dict[str, torch.Tensor], dict[str, Any]]:

    if reduction_state or encoder_config.get('reduction'):
        raise MemoryBuildError('the features are already reduced: do not also give pca_dims')
    episodes = list(features)
    if any(isinstance(f, Mapping) and len(f) > 1 for f in episodes):
        raise MemoryBuildError('a PCA reduces the features of one camera; a memory of several '
                               'cameras is built without --pca')
    raw = [(next(iter(f.values())) if isinstance(f, Mapping) else f).detach().cpu()
           for f in episodes]
    try:
        reducer = PCAReducer.fit(raw, dims, seed=seed)
    except EncoderError as exc:
        raise MemoryBuildError(f'cannot fit the PCA: {exc}') from exc
    config = dict(encoder_config, reduction=reducer.config(), feature_dim=dims)
    return [reducer.transform(f) for f in raw], reducer.to_state(), config


def _next_pairs(pairs_iter: Iterator[np.ndarray] | None, i: int, n_frames: int,
                steps: int) -> np.ndarray | None:
    if pairs_iter is None:
        return None
    try:
        pairs = np.asarray(next(pairs_iter), dtype=np.int64)
    except StopIteration:
        raise MemoryBuildError(f'no frame-to-step pairs for episode {i}; give one array per '
                               'episode') from None
    if pairs.ndim != 2 or pairs.shape[1] != 2 or len(pairs) == 0 \
            or pairs[:, 0].min() < 0 or pairs[:, 0].max() >= n_frames \
            or pairs[:, 1].min() < 0 or pairs[:, 1].max() >= steps:
        raise MemoryBuildError(
            f'frame-to-step pairs of episode {i} must be (K, 2) with frames in 0..{n_frames - 1} '
            f'and steps in 0..{steps - 1}')
    if len(np.unique(pairs[:, 1])) != steps:
        raise MemoryBuildError(f'frame-to-step pairs of episode {i} leave memory steps without '
                               'a frame; every step needs one')
    return pairs


def _next_joints(joint_iter: Iterator[np.ndarray | None] | None, i: int) -> np.ndarray | None:
    if joint_iter is None:
        return None
    try:
        q = next(joint_iter)
    except StopIteration:
        raise MemoryBuildError(
            f'no joint entry for episode {i}; pass one per episode (None for episodes '
            f'without joint states)') from None
    return None if q is None else np.asarray(q, dtype=np.float64)


class _StepMoments:
    """Running per-step sums of samples (N, ...) aligned onto the memory steps."""

    def __init__(self, steps: int) -> None:
        self.steps = steps
        self.sums: torch.Tensor | None = None
        self.sumsq: torch.Tensor | None = None
        self.counts = torch.zeros(steps, dtype=torch.float64)
        self.episodes = 0

    def add(self, x: torch.Tensor, pairs: np.ndarray | None = None) -> None:
        """Add one episode (float64, one row per frame), aligned by the (frame, step)
        ``pairs`` when given, else by normalised progress."""
        n_frames = len(x)
        weight = None
        if pairs is not None:
            # Each episode weighs the same at every step, however many of its frames the
            # warping put there (a demo that paused would otherwise dominate that step).
            index, where = pairs[:, 0], torch.from_numpy(pairs[:, 1])
            per_step = np.bincount(pairs[:, 1], minlength=self.steps)
            weight = torch.from_numpy(1.0 / per_step[pairs[:, 1]])
        else:
            frame_steps = align_to_steps(n_frames, self.steps)
            missing = np.setdiff1d(np.arange(self.steps), frame_steps)
            index = np.concatenate([np.arange(n_frames),
                                    step_to_frame(n_frames, self.steps)[missing]])
            where = torch.from_numpy(np.concatenate([frame_steps, missing]))
        samples = x[torch.from_numpy(index)]
        if weight is None:
            weight = torch.ones(len(where), dtype=torch.float64)
        if self.sums is None or self.sumsq is None:
            self.sums = torch.zeros(self.steps, *x.shape[1:], dtype=torch.float64)
            self.sumsq = torch.zeros_like(self.sums)
        weighted = samples * weight.view((-1,) + (1,) * (samples.ndim - 1))
        self.sums.index_add_(0, where, weighted)
        self.sumsq.index_add_(0, where, weighted * samples)
        self.counts.index_add_(0, where, weight)
        self.episodes += 1

    def overall_std(self) -> torch.Tensor:
        """Std of each last-dim component over all samples and all other dims."""
        assert self.sums is not None and self.sumsq is not None
        dims = tuple(range(self.sums.ndim - 1))
        n = self.counts.sum() * (self.sums[0].numel() // self.sums.shape[-1])
        mean = self.sums.sum(dims) / n
        return (self.sumsq.sum(dims) / n - mean ** 2).clamp_min(0).sqrt()

    def moments(self, pool: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std per step, pooled over steps t +- pool."""
        assert self.sums is not None and self.sumsq is not None
        sums = _pool_steps(self.sums, pool)
        sumsq = _pool_steps(self.sumsq, pool)
        counts = _pool_steps(self.counts, pool)
        n = counts.view((-1,) + (1,) * (sums.ndim - 1))
        mean = sums / n
        return mean, (sumsq / n - mean ** 2).clamp_min(0).sqrt()


def reference_frame_bytes(source: ReferenceSource, steps: int) -> list[bytes]:
    """The reference frames (one per step) as JPEG bytes, as the memory stores them."""
    if source is None:
        return []
    if callable(source):
        frames = [source(t) for t in range(steps)]
    else:
        if len(source) == 0:
            raise MemoryBuildError('reference_frames is empty; pass None for no frames')
        picks = range(steps) if len(source) == steps else step_to_frame(len(source), steps)
        frames = [source[int(i)] for i in picks]
    return [_encode_jpeg(np.asarray(f), REFERENCE_MAX_SIDE, REFERENCE_JPEG_QUALITY)
            for f in frames]
