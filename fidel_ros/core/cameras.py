"""Camera names: what a memory calls each of its cameras (docs/method.md, step 14).

A memory of several cameras (a fixed view and a wrist view) holds one part per camera, each
under a short name (``fixed``, ``wrist``) that scores.csv columns, channels (``wrist/visual``)
and the VLM's image labels carry. A name comes from where the camera's frames are read: a
bag's image topic (``/wrist/image_raw`` -> ``wrist``), a LeRobot camera key
(``observation.images.wrist`` -> ``wrist``), or is given as ``NAME=TOPIC``.

This module imports no more than the errors, so the CLI parses camera options without
loading torch.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

from fidel_ros.errors import CoreError

# The name of the camera of a memory that does not name its camera (one camera, built before
# several cameras existed, from the default topic /camera/image_raw).
DEFAULT_CAMERA = 'camera'
# Topic segments that say what kind of image a topic carries, not which camera: dropped
# from the end of a topic before its last segment names the camera
# (/camera/color/image_raw/compressed -> camera).
_IMAGE_SEGMENTS = frozenset({'image_raw', 'image', 'image_rect', 'image_color',
                             'image_rect_color', 'image_mono', 'color', 'rgb', 'compressed'})
_NAME = re.compile(r'[A-Za-z0-9_-]{1,40}')


class CameraNameError(CoreError, ValueError):
    """A camera name or a NAME=SOURCE option that cannot name a camera."""


def check_camera_name(name: str) -> str:
    """``name`` when it can name a camera: 1 to 40 letters, digits, '_' or '-' (it becomes
    part of file keys and column names), else CameraNameError."""
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise CameraNameError(f'camera name {name!r} must be 1 to 40 letters, digits, _ or -')
    return name


def camera_name(source: str) -> str:
    """The name a camera gets from where its frames are read: the last dotted part of a
    LeRobot camera key, else the last segment of a topic that is not an image kind
    (``image_raw``, ``color``, ``compressed``, ...), made of letters, digits, '_' and '-'
    (other characters become '_'); DEFAULT_CAMERA when nothing is left."""
    text = str(source).strip()
    if '/' not in text and '.' in text:  # a LeRobot key: observation.images.wrist
        parts = [text.rsplit('.', 1)[-1]]
    else:
        parts = [p for p in text.split('/') if p]
        while parts and parts[-1] in _IMAGE_SEGMENTS:
            parts.pop()
    name = re.sub(r'[^A-Za-z0-9_-]', '_', parts[-1])[:40] if parts else ''
    return name.strip('_') or DEFAULT_CAMERA


def parse_camera_sources(values: Sequence[str], what: str = '--image-topic'
                         ) -> dict[str, str]:
    """Camera name -> source (topic or LeRobot key) from options given as ``NAME=SOURCE``
    or ``SOURCE`` (named by ``camera_name``), in the order given; CameraNameError for a
    malformed name, two cameras of one name or one source given twice."""
    cameras: dict[str, str] = {}
    for value in values:
        name, sep, source = str(value).partition('=')
        if not sep:
            name, source = camera_name(value), str(value)
        name, source = name.strip(), source.strip()
        if not source:
            raise CameraNameError(f'{what} {value!r} names no topic or key: give NAME=SOURCE '
                                  'or SOURCE')
        check_camera_name(name)
        if name in cameras:
            raise CameraNameError(
                f'{what}: two cameras are named {name!r} ({cameras[name]} and {source}); '
                f'name them: {what} fixed={cameras[name]} {what} wrist={source}')
        if source in cameras.values():
            raise CameraNameError(f'{what}: {source} is given twice')
        cameras[name] = source
    return cameras
