"""A memory file's header, field by field: what each metadata field the code reads must be.

The checksum says a file is the one that was written, not that what was written is
sound: a header field of the wrong type (``joint_names`` a number, ``pace`` a string, a
grid of floats) would otherwise surface as a traceback wherever the field is first used
(the node's scoring thread, replay's first frame). `check_metadata` runs on every load,
after the checksum, and names the first malformed field (MemoryFileError). Fields it does
not know are left alone: a newer build may add some.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

from fidel_ros.core.detection.phase import FilterSettings
from fidel_ros.core.detection.scoring import JOINT_REDUCTIONS, STORED_SETTINGS
from fidel_ros.core.memory.memory import CAMERA_FIELDS, FidelMemoryError, Memory

FIX = 'rebuild it with fidel build-memory'


class MemoryHeaderError(FidelMemoryError):
    """A field of a memory file's header is malformed."""


def _is_whole(value: Any, minimum: int = 0) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= minimum


def _is_number(value: Any) -> bool:
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(value))


def _is_text(value: Any) -> bool:
    return isinstance(value, str)


def _is_pair(value: Any) -> bool:
    return isinstance(value, list) and len(value) == 2 and all(_is_whole(v, 1) for v in value)


def _optional(check: Callable[[Any], bool]) -> Callable[[Any], bool]:
    return lambda value: value is None or check(value)


def _is_encoder(value: Any) -> bool:
    return (isinstance(value, dict) and _is_text(value.get('name'))
            and _optional(_is_pair)(value.get('input_size'))
            and _optional(_is_whole)(value.get('seed'))
            and _optional(_is_text)(value.get('domain')))


def _is_storage(value: Any) -> bool:
    return isinstance(value, dict) and all(
        v is None or isinstance(v, (str, bool)) or _is_number(v) for v in value.values())


def _is_pace(value: Any) -> bool:
    return isinstance(value, dict) and all(
        _is_number(value.get(k)) and value[k] > 0 for k in ('steps_per_s', 'frame_rate_hz'))


def _is_scorer(value: Any) -> bool:
    return isinstance(value, dict) and all(
        k in STORED_SETTINGS
        and (v in JOINT_REDUCTIONS if k == 'joint_reduce' else _is_number(v))
        for k, v in value.items())


def _is_filter(value: Any) -> bool:
    if not isinstance(value, dict) or not all(
            _is_number(v) or (k == 'speeds' and isinstance(v, list)
                              and all(_is_number(s) for s in v))
            for k, v in value.items()):
        return False
    try:
        FilterSettings.from_dict(value)  # its own checks: known names, ranges
    except (ValueError, TypeError):
        return False
    return True


# field: (what it must be, its check); every field may be absent, but for REQUIRED. The
# fields of CAMERA_FIELDS are checked in each camera's metadata, the others in the robot's.
FIELDS: dict[str, tuple[str, Callable[[Any], bool]]] = {
    'grid': ('two whole numbers >= 1 (patch rows, columns)', _is_pair),
    'steps': ('a whole number >= 1', lambda v: _is_whole(v, 1)),
    'feature_dim': ('a whole number >= 1', lambda v: _is_whole(v, 1)),
    'n_patches': ('a whole number >= 1', lambda v: _is_whole(v, 1)),
    'encoder': ('an object with the encoder name (text), input_size (two whole numbers), '
                'seed and domain', _is_encoder),
    'task': ('text', _is_text),
    'image_size': ('two whole numbers >= 1 (height, width) or null', _optional(_is_pair)),
    'image_topic': ('text or null', _optional(_is_text)),
    'joint_topic': ('text or null', _optional(_is_text)),
    'camera': ('text or null', _optional(_is_text)),
    'source_storage': ('an object of text, number or true/false values, or null',
                       _optional(_is_storage)),
    'search': ('text', _is_text),
    'scorer': (f'an object of numbers, named among {", ".join(STORED_SETTINGS)} (joint_reduce '
               f'one of {", ".join(JOINT_REDUCTIONS)})', _is_scorer),
    'filter': ('an object of the phase filter settings (numbers; speeds a list of numbers)',
               _is_filter),
    'pace': ('an object with steps_per_s and frame_rate_hz, numbers > 0, or null',
             _optional(_is_pace)),
    'episode_lengths': ('a list of whole numbers >= 1',
                        lambda v: isinstance(v, list) and all(_is_whole(n, 1) for n in v)),
    'seed': ('a whole number', lambda v: isinstance(v, int) and not isinstance(v, bool)),
    'folds': ('an object of whole numbers by demonstration name',
              lambda v: isinstance(v, dict) and all(_is_whole(n) for n in v.values())),
    'alignment': ('text', _is_text),
    'reference_episode': ('text', _is_text),
    'std_floor_rel': ('a number >= 0', lambda v: _is_number(v) and v >= 0),
    'joint_std_floor_rel': ('a number >= 0', lambda v: _is_number(v) and v >= 0),
    'std_floor_abs': ('a number >= 0', lambda v: _is_number(v) and v >= 0),
    'pool_steps': ('a whole number >= 0', _is_whole),
    'n_memory_episodes': ('a whole number >= 0', _is_whole),
    'n_joint_episodes': ('a whole number >= 0', _is_whole),
    'versions': ('an object of texts',
                 lambda v: isinstance(v, dict) and all(_is_text(s) for s in v.values())),
}
REQUIRED = ('grid', 'steps', 'feature_dim')


def _fail(field: str, must: str, value: Any, camera: str = '') -> MemoryHeaderError:
    shown = repr(value)
    shown = shown if len(shown) <= 80 else shown[:77] + '...'
    where = f' of camera {camera!r}' if camera else ''
    return MemoryHeaderError(f'metadata field {field!r}{where} must be {must}, got {shown} '
                             f'({type(value).__name__}); {FIX}')


def check_metadata(memory: Memory) -> None:
    """Every metadata field the code reads has its type and range (the robot's fields in
    ``memory.metadata``, each camera's in its own), and the joint names agree with the joint
    statistics (steps, grid and feature_dim against the statistics' shape:
    file.validate_memory); MemoryHeaderError names the first field that does not."""
    several = len(memory.cameras) > 1
    parts: list[tuple[str, Mapping[str, Any], bool]] = [('', memory.metadata, False)]
    parts += [(camera.name if several else '', camera.metadata, True)
              for camera in memory.cameras]
    for camera, metadata, of_camera in parts:
        for field in REQUIRED:
            if (field in CAMERA_FIELDS) == of_camera and field not in metadata:
                where = f' of camera {camera!r}' if camera else ''
                raise MemoryHeaderError(f'metadata{where} lacks {field!r}; {FIX}')
        for field, (must, check) in FIELDS.items():
            if (field in CAMERA_FIELDS) == of_camera and field in metadata \
                    and not check(metadata[field]):
                raise _fail(field, must, metadata[field], camera)
        if of_camera:
            grid_h, grid_w = metadata['grid']
            if 'n_patches' in metadata and metadata['n_patches'] != grid_h * grid_w:
                raise _fail('n_patches', f'the grid\'s patch count, {grid_h * grid_w}',
                            metadata['n_patches'], camera)
    _check_joint_names(memory.metadata.get('joint_names'), memory.joint_dim)


def _check_joint_names(names: Any, joint_dim: int | None) -> None:
    if names is None:
        return
    if joint_dim is None:
        raise _fail('joint_names', 'null: the memory has no joint statistics', names)
    if not (isinstance(names, list) and len(names) == joint_dim
            and all(_is_text(n) and n for n in names) and len(set(names)) == len(names)):
        raise _fail('joint_names', f'a list of {joint_dim} distinct joint names (text), one '
                    'per joint of the statistics, or null', names)
