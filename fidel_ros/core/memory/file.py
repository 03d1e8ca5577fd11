"""The memory file: one safetensors file holding tensors for the statistics, the reference
frames (JPEG bytes), an optional PCA state and the calibration slots, and a JSON header in
the safetensors metadata with the format name, its version and everything needed to use it;
a checksum over all of it is checked on reading.

Two layouts, by the number of cameras (docs/method.md, step 14):

- version 1, one camera: the layout of every memory built before several cameras existed,
  read and written as it was (``mean``, ``std``, ``reference_jpeg``, ``reference_offsets``,
  ``reduction.*``; the camera's metadata fields in the one header, its name, when given,
  as ``camera_name``), so such a memory loads and scores exactly as it did;
- version 2, several cameras: each camera's tensors under ``cameras.<name>.`` and its
  metadata in the header's ``cameras`` list, in the memory's camera order; the joint
  statistics and the calibration once, as in version 1.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import secrets
import shutil
import socket
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from fidel_ros.core.cameras import camera_name, CameraNameError, check_camera_name, \
    DEFAULT_CAMERA
from fidel_ros.core.images import compressed_to_rgb, ImageDecodeError
from fidel_ros.core.memory.header import check_metadata, FIX
from fidel_ros.core.memory.memory import CAMERA_FIELDS, CameraMemory, FidelMemoryError, Memory
from fidel_ros.core.detection.threshold_state import calibration_from_state, STATE_FORMAT

FORMAT_NAME = 'fidel-memory'
# The layouts this code reads and writes: 1 for a memory of one camera, 2 for several.
ONE_CAMERA_VERSION = 1
FORMAT_VERSION = 2
CHECKSUM_KEY = 'sha256'
# Room a memory file needs at most, beyond which build-memory refuses before encoding:
# the mean and std tensors of T=300 steps of float32 are the bulk.
MIN_FREE_BYTES = 1 << 20


class MemoryFileError(FidelMemoryError):
    """A memory file is unreadable, truncated, invalid or not a memory at all."""


class MemoryNotFoundError(MemoryFileError, FileNotFoundError):
    """The memory file does not exist."""


class MemoryVersionError(MemoryFileError):
    """The memory file was written in another format version."""


class MemoryExistsError(MemoryFileError):
    """A memory file is at the destination and may not be replaced."""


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
    probe = path.with_name(f'.{path.name}.{secrets.token_hex(6)}.probe')
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o600))
    except OSError as exc:
        raise MemoryFileError(f'cannot write the memory to {path}: {exc.strerror or exc}; '
                              'choose a writable destination with -o') from None
    finally:
        _remove(probe)
    free = shutil.disk_usage(path.parent).free
    if free < needed_bytes:
        raise MemoryFileError(
            f'cannot write the memory to {path}: {free} bytes free on that disk, about '
            f'{needed_bytes} needed; free space or choose another destination with -o')
    return path


def save_memory(memory: Memory, path: str | os.PathLike[str], *, replace: bool = True) -> Path:
    """Write ``memory`` to one .safetensors file (atomically) and return its path.

    The file is written under a hidden temporary name in the same folder, synced, and
    renamed into place; the temporary name is chosen before the file exists, so an
    exception at any point (a signal turned into one: tools.signals) leaves nothing behind,
    and a temporary file a killed save left (its process gone) is removed first.
    Without ``replace`` the final step is an exclusive link: a file that appeared at
    ``path`` meanwhile (another build into the same output) is never replaced, and
    MemoryExistsError says so.
    """
    path = Path(path)
    validate_memory(memory)
    tensors: dict[str, torch.Tensor] = {}
    if memory.joint_mean is not None and memory.joint_std is not None:
        tensors['joint_mean'] = memory.joint_mean.detach().cpu().contiguous()
        tensors['joint_std'] = memory.joint_std.detach().cpu().contiguous()
    if len(memory.cameras) == 1:
        camera = memory.first
        version = ONE_CAMERA_VERSION
        tensors.update(_camera_tensors(camera, ''))
        metadata = {**memory.metadata, **camera.metadata, 'camera_name': camera.name}
    else:
        version = FORMAT_VERSION
        for camera in memory.cameras:
            tensors.update(_camera_tensors(camera, f'cameras.{camera.name}.'))
        metadata = {**memory.metadata, 'cameras': [{'name': camera.name, **camera.metadata}
                                                   for camera in memory.cameras]}
    for key, stored in memory.calibration.items():
        array = np.asarray(stored)
        if array.dtype.kind not in 'biuf':
            raise MemoryFileError(
                f'calibration[{key!r}] has dtype {array.dtype}; only numeric or bool '
                f'arrays can be stored')
        tensors[f'calibration.{key}'] = torch.from_numpy(np.ascontiguousarray(array).copy())
    header = {
        'format': FORMAT_NAME,
        'format_version': version,
        'metadata': metadata,
        'calibration_meta': memory.calibration_meta,
    }
    try:
        text = json.dumps(header, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise MemoryFileError(
            f'memory metadata must be JSON-serialisable (no NaN/inf): {exc}') from exc
    checksum = tensors_checksum(tensors, text)
    tmp = _temporary_name(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(path)
        os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o600))
        save_file(tensors, str(tmp), metadata={'format': FORMAT_NAME,
                                               'format_version': str(version),
                                               'fidel': text, CHECKSUM_KEY: checksum})
        with open(tmp, 'rb') as handle:  # on disk before the rename makes it final
            os.fsync(handle.fileno())
        os.chmod(tmp, new_file_mode())  # 0600 would hide it from other users
        if replace:
            os.replace(tmp, path)
        else:
            try:
                _link_new(tmp, path)
            except FileExistsError:
                raise MemoryExistsError(
                    f'memory file {path} was written by another process while this one ran '
                    '(another build into the same -o?): it is kept; pass --force to replace '
                    'it, or choose another -o; this memory was not written') from None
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
        _remove(tmp)
    return path


def _camera_tensors(camera: CameraMemory, prefix: str) -> dict[str, torch.Tensor]:
    """One camera's tensors under ``prefix``: statistics, reference frames, PCA state."""
    blob = b''.join(camera.reference_frames)
    offsets = np.cumsum([0] + [len(b) for b in camera.reference_frames], dtype=np.int64)
    tensors = {
        f'{prefix}mean': camera.mean.detach().cpu().contiguous(),
        f'{prefix}std': camera.std.detach().cpu().contiguous(),
        f'{prefix}reference_jpeg': torch.frombuffer(bytearray(blob), dtype=torch.uint8)
        if blob else torch.zeros(0, dtype=torch.uint8),
        f'{prefix}reference_offsets': torch.from_numpy(offsets),
    }
    for key, value in camera.reduction.items():
        tensors[f'{prefix}reduction.{key}'] = value.detach().cpu().contiguous()
    return tensors


# This machine's name as temporary file names carry it (letters, digits, '-' and '_').
_HOST = re.sub(r'[^A-Za-z0-9_-]', '_', socket.gethostname()) or 'host'


def _temporary_name(path: Path) -> Path:
    """A hidden name beside ``path`` naming its writer (this host, this process), so that a
    later save can tell the leftover of a killed one (SIGKILL cannot be caught) from a file
    another save is still writing."""
    return path.with_name(f'.{path.name}.{_HOST}.{os.getpid()}.{secrets.token_hex(6)}.tmp')


def remove_stale_temporaries(path: Path) -> list[Path]:
    """Remove the temporary files of ``path`` whose writer was a process of this host that
    is gone (a build killed while it wrote); those of a live process or of another host (a
    shared folder) are left. Returns the files removed."""
    prefix = f'.{path.name}.'
    removed: list[Path] = []
    try:
        names = os.listdir(path.parent)
    except OSError:
        return removed
    for name in names:
        if not (name.startswith(prefix) and name.endswith('.tmp')):
            continue
        parts = name[len(prefix):-len('.tmp')].split('.')
        if len(parts) != 3 or parts[0] != _HOST or not parts[1].isdigit():
            continue  # another host's, or a name from before writers were named: left
        if _process_alive(int(parts[1])):
            continue
        _remove(path.parent / name)
        removed.append(path.parent / name)
    return removed


def _process_alive(pid: int) -> bool:
    """Whether a process with this id runs on this host (another user's counts)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove(path: Path) -> None:
    """Remove a temporary file of ours if it was made (its folder may not even exist)."""
    try:
        path.unlink()
    except (FileNotFoundError, NotADirectoryError):
        pass


def _link_new(tmp: Path, path: Path) -> None:
    """Give ``tmp`` the name ``path`` unless that name exists (FileExistsError): a hard
    link, atomic; where the file system has none, an exclusive create of ``path`` then a
    rename over it (the name is taken at once, the file complete a moment later)."""
    try:
        os.link(tmp, path)
        return
    except FileExistsError:
        raise
    except OSError as exc:
        if exc.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EXDEV,
                             errno.EMLINK):
            raise
    os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
    os.replace(tmp, path)


def load_memory(path: str | os.PathLike[str]) -> Memory:
    """Read and validate a memory file written by save_memory."""
    path = Path(path)
    if not path.exists():
        raise MemoryNotFoundError(
            f'memory file {path} does not exist; build one with fidel build-memory')
    if not path.is_file():
        raise MemoryFileError(f'memory path {path} is not a file')
    try:
        with safe_open(str(path), framework='pt') as handle:
            raw_meta = handle.metadata() or {}
            # copied out of safetensors' mapping of the file: a file copied over it later
            # (in place, as cp does) would kill the process with SIGBUS at the next read
            tensors = {k: handle.get_tensor(k).clone() for k in handle.keys()}
    except Exception as exc:  # safetensors raises its own error types for bad files
        raise MemoryFileError(
            f'{path} is truncated or not a fidel memory file (cannot read it as '
            f'safetensors: {exc}); rebuild it with fidel build-memory') from exc
    if raw_meta.get('format') != FORMAT_NAME or 'fidel' not in raw_meta:
        raise MemoryFileError(
            f'{path} is a safetensors file but not a fidel memory (no {FORMAT_NAME!r} '
            f'header); build a memory with fidel build-memory')
    version = raw_meta.get('format_version')
    if version not in (str(ONE_CAMERA_VERSION), str(FORMAT_VERSION)):
        raise MemoryVersionError(
            f'{path} is a fidel memory of format version {version}, but this fidel_ros '
            f'reads versions {ONE_CAMERA_VERSION} and {FORMAT_VERSION}; rebuild it from the '
            f'demonstrations with fidel build-memory')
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

    try:
        if version == str(ONE_CAMERA_VERSION):
            cameras = [_camera_of_one(path, metadata, tensors)]
        else:
            cameras = _cameras_of_several(path, metadata, tensors)
    except CameraNameError as exc:
        raise MemoryFileError(f'{path} is not a valid memory: {exc}') from exc
    memory = Memory(
        cameras=cameras,
        joint_mean=tensors.get('joint_mean'),
        joint_std=tensors.get('joint_std'),
        metadata=metadata,
        calibration={k[len('calibration.'):]: v.numpy() for k, v in tensors.items()
                     if k.startswith('calibration.')},
        calibration_meta=calibration_meta,
    )
    try:
        check_metadata(memory)  # types and ranges first: validate_memory converts them
        validate_memory(memory)
        if memory.calibration_meta.get('format') == STATE_FORMAT:
            calibration_from_state(memory.calibration, memory.calibration_meta,
                                   memory.camera_names)
    except (MemoryFileError, ValueError) as exc:
        raise MemoryFileError(f'{path} is not a valid memory: {exc}') from exc
    return memory


def _camera_of_one(path: Path, metadata: dict[str, Any],
                   tensors: dict[str, torch.Tensor]) -> CameraMemory:
    """The camera of a version-1 file; its metadata fields move out of ``metadata``. A file
    that does not name its camera (built before several cameras existed) names it after its
    LeRobot key or bag topic (core.cameras.camera_name)."""
    fields = {key: metadata.pop(key) for key in CAMERA_FIELDS if key in metadata}
    name = metadata.pop('camera_name', None)
    if name is None:
        name = camera_name(fields.get('camera') or fields.get('image_topic') or DEFAULT_CAMERA)
    return _camera(path, str(name), fields, tensors, '')


def _cameras_of_several(path: Path, metadata: dict[str, Any],
                        tensors: dict[str, torch.Tensor]) -> list[CameraMemory]:
    """The cameras of a version-2 file, in the order of its header's ``cameras`` list."""
    listed = metadata.pop('cameras', None)
    if not isinstance(listed, list) or len(listed) < 2 or not all(
            isinstance(c, dict) and isinstance(c.get('name'), str) for c in listed):
        raise MemoryFileError(f'{path} is not a valid memory: its header lists no cameras (a '
                              'list of two or more objects with a name); rebuild it with '
                              'fidel build-memory')
    cameras = []
    for entry in listed:
        fields = {k: v for k, v in entry.items() if k != 'name'}
        name = check_camera_name(entry['name'])
        cameras.append(_camera(path, name, fields, tensors, f'cameras.{name}.'))
    return cameras


def _camera(path: Path, name: str, fields: dict[str, Any], tensors: dict[str, torch.Tensor],
            prefix: str) -> CameraMemory:
    frames = _split_frames(path, tensors, prefix)
    _check_frames_decode(path, name if prefix else '', frames)
    reduction = {k[len(f'{prefix}reduction.'):]: v for k, v in tensors.items()
                 if k.startswith(f'{prefix}reduction.')}
    return CameraMemory(name, _require(path, tensors, f'{prefix}mean'),
                        _require(path, tensors, f'{prefix}std'), frames, fields, reduction)


def _check_frames_decode(path: Path, camera: str, frames: list[bytes]) -> None:
    """Every reference frame decodes: the node shows one to the VLM at each anomaly, and
    one that does not decode would fail that frame's scoring (never latching the failure).
    About 0.5 ms a frame (320 px JPEG), once per load."""
    for step, data in enumerate(frames):
        try:
            compressed_to_rgb(data, 'jpeg')
        except ImageDecodeError as exc:
            where = f' of camera {camera!r}' if camera else ''
            raise MemoryFileError(
                f'{path} is not a valid memory: its reference frame{where} at step {step} '
                f'does not decode ({exc}); {FIX}') from None


def validate_memory(memory: Memory) -> None:
    """Check the memory's shapes, dtypes and values against its metadata (MemoryFileError)."""
    if not memory.cameras:
        raise MemoryFileError('the memory has no camera')
    names = [camera.name for camera in memory.cameras]
    if len(set(names)) != len(names):
        raise MemoryFileError(f'two cameras of the memory have one name: {names}')
    if 'steps' not in memory.metadata:
        raise MemoryFileError("metadata lacks 'steps'")
    try:
        steps = int(memory.metadata['steps'])
    except (TypeError, ValueError) as exc:
        raise MemoryFileError(f'metadata steps malformed: {exc}') from exc
    for camera in memory.cameras:
        _validate_camera(camera, steps, len(memory.cameras) > 1)
    if (memory.joint_mean is None) != (memory.joint_std is None):
        raise MemoryFileError('joint_mean and joint_std must be both present or both absent')
    if memory.joint_mean is not None and memory.joint_std is not None:
        joint_shape = (steps, int(memory.joint_mean.shape[-1]))
        _check_tensor('joint_mean', memory.joint_mean, joint_shape)
        _check_tensor('joint_std', memory.joint_std, joint_shape)
        if not bool((memory.joint_std > 0).all()):
            raise MemoryFileError('joint_std has values <= 0; it must be floored')


def _validate_camera(camera: CameraMemory, steps: int, several: bool) -> None:
    try:
        check_camera_name(camera.name)
    except CameraNameError as exc:
        raise MemoryFileError(str(exc)) from None
    where = f'camera {camera.name!r}: ' if several else ''
    for key in ('grid', 'feature_dim'):
        if key not in camera.metadata:
            raise MemoryFileError(f'{where}metadata lacks {key!r}')
    try:
        grid_h, grid_w = (int(v) for v in camera.metadata['grid'])
        dim = int(camera.metadata['feature_dim'])
    except (TypeError, ValueError) as exc:
        raise MemoryFileError(f'{where}metadata grid/feature_dim malformed: {exc}') from exc
    expected = (steps, grid_h * grid_w, dim)
    for name in ('mean', 'std'):
        _check_tensor(f'{where}{name}', getattr(camera, name), expected)
    if not bool((camera.std > 0).all()):
        raise MemoryFileError(f'{where}std has values <= 0; it must be floored')
    if camera.reference_frames and len(camera.reference_frames) != steps:
        raise MemoryFileError(
            f'{where}{len(camera.reference_frames)} reference frames for {steps} steps')
    if camera.reduction:
        if set(camera.reduction) != {'mean', 'components'}:
            raise MemoryFileError(
                f'{where}PCA state must hold mean and components, got '
                f'{sorted(camera.reduction)}')
        raw = int(camera.reduction['mean'].shape[0])
        _check_tensor(f'{where}reduction.mean', camera.reduction['mean'], (raw,))
        _check_tensor(f'{where}reduction.components', camera.reduction['components'],
                      (raw, dim))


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
        raise MemoryFileError(f'{path} lacks the {key!r} tensor; it is not a complete memory: '
                              f'{FIX}')
    return tensors[key]


def _split_frames(path: Path, tensors: dict[str, torch.Tensor], prefix: str) -> list[bytes]:
    """The reference frames stored under ``prefix`` (a camera's tensors; '' in version 1)."""
    keys = (f'{prefix}reference_jpeg', f'{prefix}reference_offsets')
    missing = [key for key in keys if key not in tensors]
    if missing:
        raise MemoryFileError(f'{path} lacks the {" and ".join(map(repr, missing))} tensor'
                              f'{"s" if len(missing) > 1 else ""}; it is not a complete '
                              f'memory: {FIX}')
    blob, offsets = (tensors[key] for key in keys)
    if blob.dtype != torch.uint8 or offsets.dtype != torch.int64 or offsets.ndim != 1:
        raise MemoryFileError(f'{path} has malformed reference frame tensors ({keys[0]!r} '
                              f'{blob.dtype}, must be uint8; {keys[1]!r} {offsets.dtype} of '
                              f'{offsets.ndim} dimensions, must be int64 of 1): {FIX}')
    ends = offsets.tolist()
    if not ends or ends[0] != 0 or ends[-1] != blob.numel() \
            or any(b < a for a, b in zip(ends, ends[1:])):
        raise MemoryFileError(f'{path} has inconsistent reference frame offsets '
                              f'({keys[1]!r}): {FIX}')
    data = blob.numpy().tobytes()
    return [data[a:b] for a, b in zip(ends, ends[1:])]
