"""How recorded frames are stored (raw, PNG, JPEG, video codec), and when two sides differ.

A memory built from AV1 video scores raw camera frames as anomalous throughout, and the
reverse (docs/benchmarks.md, "Compressed video against raw frames"): the memory records the
storage of its demonstrations (``source_storage``) and replay and the node warn when their
input is stored otherwise. ``--domain`` (fidel_ros.core.encoders.domain) is the measured remedy.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from typing import Any

import numpy as np
from PIL import Image

from fidel_ros.core.choices import DEFAULT_IMAGE_TOPIC

from fidel_ros.errors import DataError
from fidel_ros.io.bags import COMPRESSED_TYPE, is_same_camera, iter_raw_messages, typestore
from fidel_ros.io.images import (COLOUR, encoding_kind, FRAME_KINDS, message_kind, MONO,
                                 MONO16)

# IJG standard luminance quantisation table (quality 50), natural order
_IJG_LUMA = np.array([
    16, 11, 10, 16, 24, 40, 51, 61, 12, 12, 14, 19, 26, 58, 60, 55,
    14, 13, 16, 24, 40, 57, 69, 56, 14, 17, 22, 29, 51, 87, 80, 62,
    18, 22, 37, 56, 68, 109, 103, 77, 24, 35, 55, 64, 81, 104, 113, 92,
    49, 64, 78, 87, 103, 121, 120, 101, 72, 92, 95, 98, 112, 100, 103, 99], np.float64)
LOSSLESS = ('raw', 'png')


def jpeg_quality(data: bytes) -> int | None:
    """The IJG quality (1-100) a JPEG was most likely written with, from its tables."""
    try:
        with Image.open(io.BytesIO(data)) as image:
            tables = getattr(image, 'quantization', None) or {}
    except (OSError, ValueError):
        return None
    if 0 not in tables:
        return None
    luma = np.asarray(tables[0], np.float64)
    if luma.size != 64:
        return None
    scale = 100.0 * luma.sum() / _IJG_LUMA.sum()
    quality = (200.0 - scale) / 2.0 if scale <= 100.0 else 5000.0 / scale
    return int(min(100, max(1, round(quality))))


def image_bytes_storage(data: bytes) -> dict[str, Any]:
    """Storage of one encoded image (JPEG with its quality, PNG, or another format)."""
    if data[:3] == b'\xff\xd8\xff':
        return {'kind': 'jpeg', 'quality': jpeg_quality(data)}
    if data[:8] == b'\x89PNG\r\n\x1a\n':
        return {'kind': 'png'}
    return {'kind': 'image'}


def bag_storage(path: Any, image_topic: str) -> dict[str, Any]:
    """Storage of a bag's image topic: raw sensor_msgs/Image (with its encoding) or the
    compressed format (with the kind of frame it holds, ``frame_kind``: see
    fidel_ros.io.images.message_kind)."""
    for _, msgtype, _, raw in iter_raw_messages(path, [image_topic]):
        if msgtype != COMPRESSED_TYPE:
            msg = typestore().deserialize_cdr(raw, msgtype)
            return {'kind': 'raw', 'encoding': str(msg.encoding)}
        msg = typestore().deserialize_cdr(raw, msgtype)
        storage = image_bytes_storage(bytes(np.asarray(msg.data, np.uint8)))
        kind = message_kind(msg)[0]
        if kind is not None:
            storage['frame_kind'] = kind
        return storage
    return {'kind': 'raw'}


def storage_kind(storage: dict[str, Any] | None) -> tuple[str, str] | None:
    """(kind, label) of the frames a storage record describes (colour, mono, mono16,
    depth; fidel_ros.io.images), or None when it does not say."""
    if not storage:
        return None
    encoding = storage.get('encoding')
    if encoding and encoding_kind(encoding) is not None:
        return str(encoding_kind(encoding)), str(encoding)
    if storage.get('frame_kind') in FRAME_KINDS:
        return str(storage['frame_kind']), describe(storage)
    pix_fmt = str(storage.get('pix_fmt') or '')
    if storage.get('kind') == 'video' and pix_fmt:
        if pix_fmt.startswith(('gray', 'ya')):  # ffmpeg's grey formats: gray, gray16le, ya8
            return (MONO if pix_fmt in ('gray', 'ya8') else MONO16), describe(storage)
        return COLOUR, describe(storage)
    return None


def memory_frame_kind(memory: Any) -> tuple[str, str] | None:
    """(kind, label) of the frames a camera of a memory was built from (``memory``: one
    camera's part, or a memory: its first camera): what its source storage says (the
    demonstrations' encoding), else, for an older memory or storage that does not say,
    what its reference frames show (grey or colour); None when it holds neither."""
    memory = getattr(memory, 'first', memory)
    known = storage_kind(memory.metadata.get('source_storage'))
    if known is not None:
        return known
    frames = list(getattr(memory, 'reference_frames', None) or [])
    if not frames:
        return None
    picks = sorted({0, len(frames) // 2, len(frames) - 1})
    grey = True
    for t in picks:
        rgb = memory.reference_frame(t).astype(np.int16)
        spread = rgb.max(axis=2) - rgb.min(axis=2)
        grey = grey and float(np.mean(spread > 12)) < 0.01  # JPEG chroma noise stays below
    return (MONO, 'grey reference frames') if grey else (COLOUR, 'colour reference frames')


def episode_storage(episode: Any) -> dict[str, Any]:
    """Storage of an opened episode (a bag ``Episode`` or a ``LeRobotEpisode``)."""
    storage = getattr(episode, 'storage', None)
    if storage is not None:
        return dict(storage)
    return bag_storage(episode.path, episode.image_topic)


def source_metadata(sources: Sequence[Any], image_topic: str, joint_topic: str,
                    camera: str | None) -> dict[str, Any]:
    """Memory metadata about where the demonstrations' frames come from.

    ``camera``: the LeRobot camera key actually read (the default one when none was given),
    None for bags; ``image_topic``: None when no demonstration is a bag (it was not read);
    ``source_storage``: the first demonstration's storage, with ``mixed: true`` when the
    demonstrations are not all stored alike.
    """
    cameras, storages = set(), []
    for source in sources:
        episode = source.open(image_topic=image_topic, joint_topic=joint_topic, camera=camera)
        cameras.add(getattr(episode, 'camera_key', None))
        storage = episode_storage(episode)
        if storage not in storages:
            storages.append(storage)
    out: dict[str, Any] = {'camera': sorted(c for c in cameras if c)[0]
                           if any(cameras) else None}
    if not any(getattr(s, 'kind', 'bag') == 'bag' for s in sources):
        out['image_topic'] = None
    storage = dict(storages[0]) if storages else {'kind': 'raw'}
    if len(storages) > 1:
        storage['mixed'] = True
    out['source_storage'] = storage
    return out


def describe(storage: dict[str, Any] | None) -> str:
    """'av1 video (yuv420p)', 'JPEG q75', 'raw frames', 'PNG images'."""
    if not storage:
        return 'unknown storage'
    kind = storage.get('kind')
    if kind == 'video':
        pix = f' ({storage["pix_fmt"]})' if storage.get('pix_fmt') else ''
        return f'{storage.get("codec") or "unknown codec"} video{pix}'
    if kind == 'jpeg':
        quality = storage.get('quality')
        return f'JPEG q{quality}' if quality else 'JPEG'
    if kind == 'png':
        return 'PNG images'
    if kind == 'raw':
        return 'raw frames'
    return str(kind)


def _domain(storage: dict[str, Any]) -> tuple[Any, ...]:
    kind = storage.get('kind')
    if kind in LOSSLESS:
        return ('lossless',)
    if kind == 'video':
        return ('video', storage.get('codec'))
    if kind == 'jpeg':
        # JPEG qualities within 10 of each other give near-identical features
        quality = storage.get('quality')
        return ('jpeg', None if quality is None else int(quality) // 10)
    return (kind,)


def suggested_domain(memory: dict[str, Any], query: dict[str, Any]) -> str | None:
    """The domain step measured to close the gap between two storages, if one did.

    docs/benchmarks.md, "Compressed video against raw frames" (toy scenes): JPEG
    re-encoding at the JPEG side's quality closes raw/JPEG (0 false alarms either way);
    blur:4 closes a video memory against raw queries; nothing measured closes a raw or JPEG
    memory against video queries.
    """
    kinds = {memory.get('kind'), query.get('kind')}
    if memory.get('kind') == 'video' and query.get('kind') in LOSSLESS:
        return 'blur:4'
    if 'jpeg' in kinds and 'video' not in kinds:
        jpeg = memory if memory.get('kind') == 'jpeg' else query
        return f'jpeg:{jpeg.get("quality") or 75}'
    return None


def storage_mismatch(memory: dict[str, Any] | None, query: dict[str, Any] | None,
                     domain: str | None = None) -> str | None:
    """A one-line warning when query frames are stored unlike the memory's, else None."""
    if not memory or not query or _domain(memory) == _domain(query):
        return None
    suggestion = suggested_domain(memory, query)
    if domain:
        remedy = f'the memory applies the domain step {domain} on both sides'
        if suggestion and suggestion != domain:
            remedy += f' (measured to close this gap: {suggestion})'
    elif suggestion:
        remedy = (f'rebuild the memory with --domain {suggestion} (measured to remove '
                  'these false alarms, docs/benchmarks.md) or from recordings stored like '
                  'this input')
    else:
        remedy = 'rebuild the memory from recordings stored like this input'
    return (f'the memory was built from {describe(memory)} but these frames are '
            f'{describe(query)}: compression alone can flag every frame; {remedy}')


class InputMismatchError(DataError, ValueError):
    """Frames asked for come from another camera or topic than the memory's."""


def resolve_input(metadata: dict[str, Any], image_topic: str | None, camera: str | None,
                  force: bool = False, default_topic: str = DEFAULT_IMAGE_TOPIC
                  ) -> tuple[str, str | None, list[str]]:
    """(image topic, LeRobot camera, warnings) to read, given what the memory was built from.

    Unset values default to the memory's. A different camera key or bag topic is refused
    (another camera scores as an anomaly on every frame) unless ``force``; it then comes
    with a warning. A topic and its ``/compressed`` twin (image_transport's naming) are one
    camera: accepted as they are.
    """
    notes: list[str] = []
    chosen = []
    for what, given, stored, flag in (
            ('camera', camera, metadata.get('camera'), '--camera'),
            ('image topic', image_topic, metadata.get('image_topic'), '--image-topic')):
        same = given == stored or (what == 'image topic' and given is not None and
                                   stored is not None and is_same_camera(given, stored))
        if given is None or stored is None or same:
            chosen.append(stored if given is None else given)
            continue
        message = (f'the memory was built from {what} {stored!r}, not {given!r}: frames of '
                   'another camera score as anomalous throughout')
        if not force:
            raise InputMismatchError(f'{message}; leave {flag} unset to use {stored!r}, or '
                                     'pass --force-camera to score this one anyway')
        notes.append(f'warning: {message} (--force-camera given)')
        chosen.append(given)
    return chosen[1] or default_topic, chosen[0], notes


def live_input_notes(metadata: dict[str, Any], topic: str, transport: str,
                     domain: str | None = None) -> list[str]:
    """Warnings for the live node: a topic or a transport unlike the memory's sources.

    The node cannot tell a remapped topic of the same camera from another camera, so a
    different topic is a warning there, not a refusal; the memory's topic and its
    ``/compressed`` twin (what the node subscribes with image_transport compressed) are one.
    """
    notes = []
    stored = metadata.get('image_topic')
    if stored and not is_same_camera(stored, topic):
        notes.append(f'the memory was built from bag topic {stored!r}, the node subscribes '
                     f'{topic!r}: make sure it is the same camera')
    live = {'kind': 'jpeg'} if transport == 'compressed' else {'kind': 'raw'}
    memory_storage = metadata.get('source_storage')
    if transport == 'compressed' and memory_storage and memory_storage.get('kind') == 'jpeg':
        live = dict(memory_storage)  # the quality of live JPEG is unknown until decoded
    note = storage_mismatch(memory_storage, live, domain)
    if note is not None:
        notes.append(note)
    return notes
