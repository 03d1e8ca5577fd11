"""The memory of expert demonstrations: per-step patch-feature statistics.

A memory file is one safetensors file: tensors for the statistics, the reference frames
(JPEG bytes), an optional PCA state and the calibration slots, and a JSON header in the
safetensors metadata with the format name, its version and everything needed to use it.
"""

from __future__ import annotations

import dataclasses
import errno
import hashlib
import json
import math
import os
import platform
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from fidel_ros import __version__
from fidel_ros.core.conformal import STATE_FORMAT, Thresholds
from fidel_ros.core.encoders import EncoderError, PCAReducer
from fidel_ros.core.images import compressed_to_rgb, rgb_to_jpeg

from fidel_ros.errors import CoreError

FORMAT_NAME = 'fidel-memory'
FORMAT_VERSION = 1
ABS_STD_FLOOR = 1e-6
JOINT_ABS_STD_FLOOR = 1e-4
REFERENCE_MAX_SIDE = 320
REFERENCE_JPEG_QUALITY = 85
_END = object()
CHECKSUM_KEY = 'sha256'
# Room a memory file needs at most, beyond which build-memory refuses before encoding:
# the mean and std tensors of T=300 steps of float32 are the bulk.
MIN_FREE_BYTES = 1 << 20


def tensors_checksum(tensors: dict[str, Any], header: str) -> str:
    """SHA-256 over the JSON header and every tensor's name, dtype, shape and bytes."""
    digest = hashlib.sha256(header.encode('utf-8'))
    for name in sorted(tensors):
        tensor = tensors[name].detach().cpu().contiguous()
        digest.update(f'\0{name}\0{tensor.dtype}\0{tuple(tensor.shape)}\0'.encode())
        digest.update(tensor.numpy().tobytes())
    return digest.hexdigest()


def new_file_mode() -> int:
    """The mode a file created now gets from the umask (0o666 & ~umask): what the memory
    file is given, rather than its temporary file's 0600."""
    try:
        with open('/proc/self/status') as status:  # reads the umask without changing it
            for line in status:
                if line.startswith('Umask:'):
                    return 0o666 & ~int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    umask = os.umask(0o022)
    os.umask(umask)
    return 0o666 & ~umask


def check_destination(path: str | os.PathLike[str], needed_bytes: int = MIN_FREE_BYTES) -> Path:
    """Fail now, naming the path, when a memory file cannot be written there.

    Checks that `path` is not a folder, that its folder exists (or can be made) and takes a
    new file, and that about `needed_bytes` are free. Meant to run before the encoding.
    """
    path = Path(path)
    if path.is_dir():
        raise MemoryFileError(f'memory output {path} is a folder; give a file name, e.g. '
                              f'{path / "memory.safetensors"}')
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=f'.{path.name}.', suffix='.probe', dir=path.parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise MemoryFileError(f'cannot write the memory to {path}: {exc.strerror or exc}; '
                              'choose a writable destination with -o') from None
    free = shutil.disk_usage(path.parent).free
    if free < needed_bytes:
        raise MemoryFileError(
            f'cannot write the memory to {path}: {free} bytes free on that disk, about '
            f'{needed_bytes} needed; free space or choose another destination with -o')
    return path


class FidelMemoryError(CoreError, ValueError):
    """Base class of memory errors caused by bad input or files."""


class MemoryBuildError(FidelMemoryError):
    """The inputs to build_memory are inconsistent."""


class SplitError(FidelMemoryError):
    """The episodes cannot be split as asked."""


class MemoryFileError(FidelMemoryError):
    """A memory file is unreadable, truncated, invalid or not a memory at all."""


class MemoryNotFoundError(MemoryFileError, FileNotFoundError):
    """The memory file does not exist."""


class MemoryVersionError(MemoryFileError):
    """The memory file was written in another format version."""


@dataclass(frozen=True)
class Split:
    """Episode names of the memory half Y and the calibration halves A and B of Z."""

    memory: list[str]
    calib_a: list[str]
    calib_b: list[str]

    def to_dict(self) -> dict[str, list[str]]:
        return {'memory': list(self.memory), 'calib_a': list(self.calib_a),
                'calib_b': list(self.calib_b)}


def split_episodes(names: Sequence[str], seed: int) -> Split:
    """Seeded random split: memory gets ceil(N/2), the rest splits into A and B.

    B (which sets the conformal quantile) gets the larger half of the rest. The result
    depends only on the set of names and the seed, not on their order.
    """
    names = [str(n) for n in names]
    if not names:
        raise SplitError('no episodes to split: give at least one demonstration')
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise SplitError(f'episode names must be unique; repeated: {duplicates}')
    order = np.random.default_rng(seed).permutation(len(names))
    shuffled = [sorted(names)[i] for i in order]
    n_memory = math.ceil(len(names) / 2)
    rest = shuffled[n_memory:]
    n_a = len(rest) // 2
    return Split(memory=sorted(shuffled[:n_memory]), calib_a=sorted(rest[:n_a]),
                 calib_b=sorted(rest[n_a:]))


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


@dataclass(eq=False)
class Memory:
    """Per-step statistics of the memory demonstrations (see DESIGN.md step 4)."""

    mean: torch.Tensor
    std: torch.Tensor
    joint_mean: torch.Tensor | None
    joint_std: torch.Tensor | None
    reference_frames: list[bytes]
    metadata: dict[str, Any]
    calibration: dict[str, np.ndarray] = field(default_factory=dict)
    calibration_meta: dict[str, Any] = field(default_factory=dict)
    reduction: dict[str, torch.Tensor] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return int(self.mean.shape[0])

    @property
    def n_patches(self) -> int:
        return int(self.mean.shape[1])

    @property
    def feature_dim(self) -> int:
        return int(self.mean.shape[2])

    @property
    def grid(self) -> tuple[int, int]:
        h, w = self.metadata['grid']
        return int(h), int(w)

    @property
    def encoder_config(self) -> dict[str, Any]:
        return self.metadata.get('encoder', {})

    @property
    def task(self) -> str:
        return str(self.metadata.get('task', ''))

    @property
    def joint_dim(self) -> int | None:
        return None if self.joint_mean is None else int(self.joint_mean.shape[1])

    def reference_frame(self, t: int) -> np.ndarray:
        """The reference RGB frame of memory step t."""
        if not self.reference_frames:
            raise FidelMemoryError('this memory holds no reference frames')
        if not 0 <= t < len(self.reference_frames):
            raise IndexError(f'step {t} out of range 0..{len(self.reference_frames) - 1}')
        return compressed_to_rgb(self.reference_frames[t], 'jpeg')

    def reduce(self, features: Any) -> Any:
        """Apply the memory's PCA (if any) to raw encoder features (..., F_raw).

        Also takes an object with a ``features`` tensor attribute (a dataclass) and returns
        a copy with reduced features.
        """
        if not isinstance(features, torch.Tensor):
            if not hasattr(features, 'features'):
                raise TypeError(f'cannot reduce a {type(features).__name__}: pass a tensor')
            return dataclasses.replace(features, features=self.reduce(features.features))
        if not self.reduction:
            return features

        return PCAReducer.from_state(self.reduction).transform(features)

    def to(self, device: str | torch.device) -> 'Memory':
        """A copy whose tensors live on ``device``."""
        def move(x: torch.Tensor | None) -> torch.Tensor | None:
            return None if x is None else x.to(device)

        return Memory(self.mean.to(device), self.std.to(device), move(self.joint_mean),
                      move(self.joint_std), list(self.reference_frames), dict(self.metadata),
                      dict(self.calibration), dict(self.calibration_meta),
                      {k: v.to(device) for k, v in self.reduction.items()})

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the memory to one .safetensors file (atomically) and return its path."""
        path = Path(path)
        self._validate()
        tensors: dict[str, torch.Tensor] = {
            'mean': self.mean.detach().cpu().contiguous(),
            'std': self.std.detach().cpu().contiguous(),
        }
        if self.joint_mean is not None and self.joint_std is not None:
            tensors['joint_mean'] = self.joint_mean.detach().cpu().contiguous()
            tensors['joint_std'] = self.joint_std.detach().cpu().contiguous()
        blob = b''.join(self.reference_frames)
        offsets = np.cumsum([0] + [len(b) for b in self.reference_frames], dtype=np.int64)
        tensors['reference_jpeg'] = torch.frombuffer(bytearray(blob), dtype=torch.uint8) \
            if blob else torch.zeros(0, dtype=torch.uint8)
        tensors['reference_offsets'] = torch.from_numpy(offsets)
        for key, value in self.reduction.items():
            tensors[f'reduction.{key}'] = value.detach().cpu().contiguous()
        for key, value in self.calibration.items():
            array = np.asarray(value)
            if array.dtype.kind not in 'biuf':
                raise MemoryFileError(
                    f'calibration[{key!r}] has dtype {array.dtype}; only numeric or bool '
                    f'arrays can be stored')
            tensors[f'calibration.{key}'] = torch.from_numpy(np.ascontiguousarray(array).copy())
        header = {
            'format': FORMAT_NAME,
            'format_version': FORMAT_VERSION,
            'metadata': self.metadata,
            'calibration_meta': self.calibration_meta,
        }
        try:
            text = json.dumps(header, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise MemoryFileError(
                f'memory metadata must be JSON-serialisable (no NaN/inf): {exc}') from exc
        checksum = tensors_checksum(tensors, text)
        tmp = None
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f'.{path.name}.', dir=path.parent)
            os.close(fd)
            save_file(tensors, tmp, metadata={'format': FORMAT_NAME,
                                              'format_version': str(FORMAT_VERSION),
                                              'fidel': text, CHECKSUM_KEY: checksum})
            with open(tmp, 'rb') as handle:  # on disk before the rename makes it final
                os.fsync(handle.fileno())
            os.chmod(tmp, new_file_mode())  # mkstemp's 0600 would hide it from other users
            os.replace(tmp, path)
        except (OSError, SafetensorError) as exc:
            # safetensors reports the OS error in its own type: 'I/O error: ... (os error 28)'
            code = exc.errno if isinstance(exc, OSError) else next(
                (int(w.strip('()')) for w in str(exc).split() if w.strip('()').isdigit()), None)
            reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
            full = code in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)
            raise MemoryFileError(
                f'cannot write the memory to {path}: {reason}'
                f'{" (disk full?)" if full else ""}; nothing was written under that name'
            ) from None
        finally:
            if tmp is not None and os.path.exists(tmp):
                os.unlink(tmp)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> 'Memory':
        """Read and validate a memory file written by :meth:`save`."""
        path = Path(path)
        if not path.exists():
            raise MemoryNotFoundError(
                f'memory file {path} does not exist; build one with fidel build-memory')
        if not path.is_file():
            raise MemoryFileError(f'memory path {path} is not a file')
        try:
            with safe_open(str(path), framework='pt') as handle:
                raw_meta = handle.metadata() or {}
                tensors = {k: handle.get_tensor(k) for k in handle.keys()}
        except Exception as exc:  # safetensors raises its own error types for bad files
            raise MemoryFileError(
                f'{path} is truncated or not a fidel memory file (cannot read it as '
                f'safetensors: {exc}); rebuild it with fidel build-memory') from exc
        if raw_meta.get('format') != FORMAT_NAME or 'fidel' not in raw_meta:
            raise MemoryFileError(
                f'{path} is a safetensors file but not a fidel memory (no {FORMAT_NAME!r} '
                f'header); build a memory with fidel build-memory')
        version = raw_meta.get('format_version')
        if version != str(FORMAT_VERSION):
            raise MemoryVersionError(
                f'{path} is a fidel memory of format version {version}, but this fidel_ros '
                f'reads version {FORMAT_VERSION}; rebuild it from the demonstrations with '
                f'fidel build-memory')
        stored = raw_meta.get(CHECKSUM_KEY)
        if stored is None:
            raise MemoryFileError(
                f'{path} has no checksum of its tensors (written by an older fidel_ros); '
                'rebuild it with fidel build-memory')
        if tensors_checksum(tensors, raw_meta['fidel']) != stored:
            raise MemoryFileError(
                f'{path} is corrupt: its tensors do not match the checksum stored when it was '
                'written; copy it again or rebuild it with fidel build-memory')
        try:
            header = json.loads(raw_meta['fidel'])
            metadata = dict(header['metadata'])
            calibration_meta = dict(header.get('calibration_meta', {}))
        except (ValueError, KeyError, TypeError) as exc:
            raise MemoryFileError(f'{path} has a corrupt JSON header: {exc}') from exc

        offsets = tensors.pop('reference_offsets', None)
        blob = tensors.pop('reference_jpeg', None)
        frames = _split_frames(path, blob, offsets)
        memory = cls(
            mean=_require(path, tensors, 'mean'),
            std=_require(path, tensors, 'std'),
            joint_mean=tensors.get('joint_mean'),
            joint_std=tensors.get('joint_std'),
            reference_frames=frames,
            metadata=metadata,
            calibration={k[len('calibration.'):]: v.numpy() for k, v in tensors.items()
                         if k.startswith('calibration.')},
            calibration_meta=calibration_meta,
            reduction={k[len('reduction.'):]: v for k, v in tensors.items()
                       if k.startswith('reduction.')},
        )
        try:
            memory._validate()
            if memory.calibration_meta.get('format') == STATE_FORMAT:
                Thresholds.from_state(memory.calibration, memory.calibration_meta)
        except (MemoryFileError, ValueError) as exc:
            raise MemoryFileError(f'{path} is not a valid memory: {exc}') from exc
        return memory

    def _validate(self) -> None:
        """Check shapes, dtypes and values against the metadata."""
        for key in ('grid', 'steps', 'feature_dim'):
            if key not in self.metadata:
                raise MemoryFileError(f'metadata lacks {key!r}')
        try:
            grid_h, grid_w = (int(v) for v in self.metadata['grid'])
            steps = int(self.metadata['steps'])
            dim = int(self.metadata['feature_dim'])
        except (TypeError, ValueError) as exc:
            raise MemoryFileError(f'metadata grid/steps/feature_dim malformed: {exc}') from exc
        expected = (steps, grid_h * grid_w, dim)
        for name in ('mean', 'std'):
            tensor = getattr(self, name)
            _check_tensor(name, tensor, expected)
        if not bool((self.std > 0).all()):
            raise MemoryFileError('std has values <= 0; it must be floored')
        if (self.joint_mean is None) != (self.joint_std is None):
            raise MemoryFileError('joint_mean and joint_std must be both present or both absent')
        if self.joint_mean is not None and self.joint_std is not None:
            joint_shape = (steps, int(self.joint_mean.shape[-1]))
            _check_tensor('joint_mean', self.joint_mean, joint_shape)
            _check_tensor('joint_std', self.joint_std, joint_shape)
            if not bool((self.joint_std > 0).all()):
                raise MemoryFileError('joint_std has values <= 0; it must be floored')
        if self.reference_frames and len(self.reference_frames) != steps:
            raise MemoryFileError(
                f'{len(self.reference_frames)} reference frames for {steps} steps')
        if self.reduction:
            if set(self.reduction) != {'mean', 'components'}:
                raise MemoryFileError(
                    f'PCA state must hold mean and components, got {sorted(self.reduction)}')
            raw = int(self.reduction['mean'].shape[0])
            _check_tensor('reduction.mean', self.reduction['mean'], (raw,))
            _check_tensor('reduction.components', self.reduction['components'], (raw, dim))


def _check_tensor(name: str, tensor: Any, shape: tuple[int, ...]) -> None:
    if not isinstance(tensor, torch.Tensor):
        raise MemoryFileError(f'{name} is a {type(tensor).__name__}, expected a torch.Tensor')
    if tensor.dtype != torch.float32:
        raise MemoryFileError(f'{name} has dtype {tensor.dtype}, expected float32')
    if tuple(tensor.shape) != tuple(shape):
        raise MemoryFileError(
            f'{name} has shape {tuple(tensor.shape)}, but the metadata (steps, grid, '
            f'feature_dim) says {tuple(shape)}')
    if not bool(torch.isfinite(tensor).all()):
        raise MemoryFileError(f'{name} holds NaN or infinite values')


def _require(path: Path, tensors: dict[str, torch.Tensor], key: str) -> torch.Tensor:
    if key not in tensors:
        raise MemoryFileError(f'{path} lacks the {key!r} tensor; it is not a complete memory')
    return tensors[key]


def _split_frames(path: Path, blob: torch.Tensor | None,
                  offsets: torch.Tensor | None) -> list[bytes]:
    if blob is None or offsets is None:
        raise MemoryFileError(f'{path} lacks the reference frame tensors')
    if blob.dtype != torch.uint8 or offsets.dtype != torch.int64 or offsets.ndim != 1:
        raise MemoryFileError(f'{path} has malformed reference frame tensors')
    ends = offsets.tolist()
    if not ends or ends[0] != 0 or ends[-1] != blob.numel() \
            or any(b < a for a, b in zip(ends, ends[1:])):
        raise MemoryFileError(f'{path} has inconsistent reference frame offsets')
    data = blob.numpy().tobytes()
    return [data[a:b] for a, b in zip(ends, ends[1:])]


ReferenceSource = Sequence[np.ndarray] | np.ndarray | Callable[[int], np.ndarray] | None


def build_memory(features: Iterable[torch.Tensor], joints: Iterable[np.ndarray | None] | None,
                 reference_frames: ReferenceSource, encoder_config: dict[str, Any],
                 grid: tuple[int, int], steps: int, std_floor_rel: float = 0.1,
                 pool_steps: int = 1, metadata: dict[str, Any] | None = None,
                 reduction_state: dict[str, torch.Tensor] | None = None,
                 joint_std_floor_rel: float | None = None, pca_dims: int | None = None,
                 pca_seed: int = 0, frame_steps: Sequence[np.ndarray] | None = None,
                 alignment: str = 'normalised progress') -> Memory:
    """Per-step mean and floored std of the memory episodes' patch features.

    ``features``: one (N_i, P, F) tensor per memory episode (any iterable, e.g. a generator
    that encodes episode after episode: only running sums are kept). ``joints``: one
    (N_i, J) array or None per episode (episodes without joints are left out of the joint
    statistics), or None for no joints at all. ``reference_frames``: T frames (one per
    step), an episode's N frames (subsampled onto the steps), a callable step -> frame, or
    None. Frames are aligned to steps by normalised progress; a step that gets no frame of
    an episode (a short episode) takes its nearest one. The std (population, ddof=0) pools
    steps t +- pool_steps and is floored at std_floor_rel times each feature's overall std,
    and at an absolute epsilon.

    ``frame_steps`` (one (K_i, 2) array of (frame, step) pairs per episode, e.g. from
    ``fidel_ros.core.alignment.align_episodes``) replaces the alignment by normalised progress;
    ``alignment`` names the method in the metadata.

    ``pca_dims`` fits a PCA on the memory features, stores it in ``memory.reduction`` and
    records it in the encoder config (the features must then all fit in RAM at once);
    ``reduction_state`` instead declares that ``features`` are already reduced by it.
    """
    if pca_dims is not None:
        features, reduction_state, encoder_config = _fit_pca(
            features, pca_dims, pca_seed, reduction_state, encoder_config)
    if steps < 1:
        raise MemoryBuildError(f'steps must be >= 1, got {steps}')
    if pool_steps < 0 or std_floor_rel < 0:
        raise MemoryBuildError('pool_steps and std_floor_rel must be >= 0')
    n_patches = int(grid[0]) * int(grid[1])
    visual = _StepMoments(steps)
    joint = _StepMoments(steps)
    lengths: list[int] = []
    joint_iter = iter(joints) if joints is not None else None
    pairs_iter = iter(frame_steps) if frame_steps is not None else None
    for i, feats in enumerate(features):
        if not isinstance(feats, torch.Tensor) or feats.ndim != 3 or len(feats) == 0:
            raise MemoryBuildError(
                f'episode {i} features must be a (N>0, P, F) tensor, got '
                f'{tuple(getattr(feats, "shape", ()))}')
        if feats.shape[1] != n_patches:
            raise MemoryBuildError(
                f'episode {i} has {feats.shape[1]} patches but grid {tuple(grid)} has '
                f'{n_patches}')
        if visual.sums is not None and feats.shape[2] != visual.sums.shape[2]:
            raise MemoryBuildError(
                f'episode {i} has {feats.shape[2]} features, earlier episodes '
                f'{visual.sums.shape[2]}')
        pairs = _next_pairs(pairs_iter, i, len(feats), steps)
        visual.add(feats.detach().to('cpu', torch.float64), pairs)
        lengths.append(len(feats))
        q = _next_joints(joint_iter, i)
        if q is not None:
            dim = None if joint.sums is None else joint.sums.shape[1]
            if q.ndim != 2 or len(q) != len(feats) or (dim is not None and q.shape[1] != dim):
                raise MemoryBuildError(
                    f'joint states of episode {i} have shape {q.shape}, expected '
                    f'({len(feats)}, {dim or "J"}) (one row per frame, the same joints in '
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

    mean, std = visual.moments(pool_steps)
    floor = torch.clamp(std_floor_rel * visual.overall_std(), min=ABS_STD_FLOOR)
    std = torch.maximum(std, floor)
    joint_mean = joint_std = None
    if joint.sums is not None:
        rel = std_floor_rel if joint_std_floor_rel is None else joint_std_floor_rel
        joint_mean, joint_std = joint.moments(pool_steps)
        joint_std = torch.maximum(
            joint_std, torch.clamp(rel * joint.overall_std(), min=JOINT_ABS_STD_FLOOR))
        joint_mean, joint_std = joint_mean.to(torch.float32), joint_std.to(torch.float32)

    meta = dict(metadata or {})
    meta.update({
        'encoder': json.loads(json.dumps(encoder_config)),
        'grid': [int(grid[0]), int(grid[1])],
        'steps': int(steps),
        'n_patches': n_patches,
        'feature_dim': int(mean.shape[2]),
        'std_floor_rel': float(std_floor_rel),
        'std_floor_abs': ABS_STD_FLOOR,
        'pool_steps': int(pool_steps),
        'episode_lengths': lengths,
        'n_memory_episodes': len(lengths),
        'n_joint_episodes': joint.episodes,
        'alignment': alignment if frame_steps is not None else 'normalised progress',
        'versions': _versions(),
    })
    return Memory(mean=mean.to(torch.float32), std=std.to(torch.float32),
                  joint_mean=joint_mean, joint_std=joint_std,
                  reference_frames=_reference_bytes(reference_frames, steps),
                  metadata=meta, reduction=dict(reduction_state or {}))


def _fit_pca(features: Iterable[torch.Tensor], dims: int, seed: int,
             reduction_state: dict[str, torch.Tensor] | None, encoder_config: dict[str, Any]
             ) -> tuple[list[torch.Tensor], dict[str, torch.Tensor], dict[str, Any]]:

    if reduction_state or encoder_config.get('reduction'):
        raise MemoryBuildError('the features are already reduced: do not also give pca_dims')
    raw = [f.detach().cpu() for f in features]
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


def _reference_bytes(source: ReferenceSource, steps: int) -> list[bytes]:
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
