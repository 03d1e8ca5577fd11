"""Conversion between ROS image messages and RGB numpy arrays, without cv_bridge.

Functions here are duck-typed: they accept any object with the fields of
``sensor_msgs/msg/Image`` (height, width, encoding, is_bigendian, step, data) or
``sensor_msgs/msg/CompressedImage`` (format, data), so rosbags-deserialised and rclpy
messages both work.

Non-8-bit encodings are mapped to 8 bits with a fixed scale (not per frame), so that the
same scene always gives the same encoder input: 16-bit values are divided by ``max16 / 255``
(default 65535, i.e. the full range; pass e.g. 5000 for millimetre depth up to 5 m) and
float values by ``max_float / 255`` (default 1.0); results are clipped to [0, 255] and
NaN/inf become 0. Single-channel images are replicated to three channels.
"""

from __future__ import annotations

import io
from typing import Any

import cv2
import numpy as np
from PIL import Image as PILImage

from fidel_ros.core.images import (_gray_to_rgb, _scale_to_u8, check_rgb, compressed_to_rgb,
                                   ImageDecodeError)


# encoding -> (channels, numpy dtype of one channel)
_ENCODINGS: dict[str, tuple[int, str]] = {
    'rgb8': (3, 'u1'),
    'bgr8': (3, 'u1'),
    'rgba8': (4, 'u1'),
    'bgra8': (4, 'u1'),
    'mono8': (1, 'u1'),
    '8UC1': (1, 'u1'),
    '8UC3': (3, 'u1'),
    '8UC4': (4, 'u1'),
    'mono16': (1, 'u2'),
    '16UC1': (1, 'u2'),
    '32FC1': (1, 'f4'),
    # packed 4:2:2 YUV, two bytes a pixel: ROS's yuv422 is UYVY, yuv422_yuy2 is YUYV
    'yuv422': (2, 'u1'),
    'uyvy': (2, 'u1'),
    'yuv422_yuy2': (2, 'u1'),
    'yuyv': (2, 'u1'),
    # raw Bayer mosaics, named by the colours of the top-left 2x2 block
    **{f'bayer_{p}{bits}': (1, 'u1' if bits == 8 else 'u2')
       for p in ('rggb', 'bggr', 'gbrg', 'grbg') for bits in (8, 16)},
}

_YUV_CODES = {'yuv422': 'COLOR_YUV2RGB_UYVY', 'uyvy': 'COLOR_YUV2RGB_UYVY',
              'yuv422_yuy2': 'COLOR_YUV2RGB_YUYV', 'yuyv': 'COLOR_YUV2RGB_YUYV'}

SUPPORTED_ENCODINGS: tuple[str, ...] = tuple(_ENCODINGS)

# What a frame shows, whatever its encoding: colour, mono (8-bit intensity), mono16 (16-bit
# intensity) or depth (16UC1 and 32FC1, REP 118). Every frame reaches the encoder as RGB, so
# a frame of another kind than the memory's decodes fine but scores far above the band on
# every frame: the node and replay skip it (kind_refusal). rgb8 and bgr8, raw or
# compressed, are one kind: colour.
COLOUR, MONO, MONO16, DEPTH = 'colour', 'mono', 'mono16', 'depth'
FRAME_KINDS = (COLOUR, MONO, MONO16, DEPTH)
_KIND_OF_ENCODING: dict[str, str] = {
    **{name: COLOUR for name in ('rgb8', 'bgr8', 'rgba8', 'bgra8', '8UC3', '8UC4', 'yuv422',
                                 'uyvy', 'yuv422_yuy2', 'yuyv')},
    **{name: COLOUR for name in _ENCODINGS if name.startswith('bayer_')},
    'mono8': MONO, '8UC1': MONO, 'mono16': MONO16, '16UC1': DEPTH, '32FC1': DEPTH,
}
# Pillow's image modes (a JPEG or PNG payload)
_KIND_OF_MODE: dict[str, str] = {
    'L': MONO, 'LA': MONO, '1': MONO, 'I;16': MONO16, 'I;16B': MONO16, 'I;16L': MONO16,
    'I': DEPTH, 'F': DEPTH,
}


def encoding_kind(encoding: str) -> str | None:
    """The kind of frame (COLOUR, MONO, MONO16, DEPTH) an Image encoding holds; None when
    the encoding is unknown (its frames are refused when decoded)."""
    return _KIND_OF_ENCODING.get(str(encoding).strip())


def image_mode_kind(mode: str) -> str:
    """The kind of frame a Pillow image mode holds (colour for the colour modes)."""
    return _KIND_OF_MODE.get(str(mode), COLOUR)


def compressed_kind(data: bytes, fmt: str = '') -> tuple[str | None, str]:
    """(kind, label) of a CompressedImage payload: from the encoding image_transport names
    in ``fmt`` ('mono8; jpeg compressed mono8'), else from the image's header (its mode),
    without decoding the pixels. (None, label) when neither says."""
    fmt = str(fmt).strip()
    if ';' in fmt:
        kind = encoding_kind(fmt.split(';', 1)[0])
        if kind is not None:
            return kind, fmt
    try:
        with PILImage.open(io.BytesIO(data)) as img:
            mode = img.mode
    except (OSError, ValueError, SyntaxError):
        return None, fmt or 'compressed'  # corrupt: the decoder says why
    return image_mode_kind(mode), f'{fmt or img.format or "compressed"} ({mode})'


def message_kind(msg: Any) -> tuple[str | None, str]:
    """(kind, label) of an Image or CompressedImage message: the kind of frame its encoding
    holds and the encoding as the message names it; (None, label) when it says nothing
    known (an unknown encoding, a corrupt payload: decoding refuses those)."""
    if is_compressed(msg):
        try:
            data = bytes(_as_bytes(msg.data)[:65536])  # the header is at the start
        except (AttributeError, TypeError, ValueError):
            return None, 'compressed'
        return compressed_kind(data, str(getattr(msg, 'format', '')))
    encoding = str(getattr(msg, 'encoding', ''))
    return encoding_kind(encoding), encoding


def kind_refusal(memory: tuple[str, str] | None, frame: tuple[str | None, str]) -> str | None:
    """Why a frame is not scored against a memory of another kind of frames, or None.

    ``memory``: (kind, label) of the memory's frames (fidel_ros.io.storage.memory_frame_kind;
    None when unknown: nothing is refused); ``frame``: (kind, label) of the frame
    (``message_kind``; a kind of None is left to the decoder). The one rule of the node and
    of `fidel replay`.
    """
    if memory is None or frame[0] is None or frame[0] == memory[0]:
        return None
    return (f'{frame[1]} frames are {frame[0]}, the memory was built from {memory[0]} '
            f'frames ({memory[1]}): another kind of camera scores as anomalous on every '
            'frame, so these are not scored; remap image to the camera the demonstrations '
            'were recorded with')


def _as_bytes(data: Any) -> np.ndarray:
    """Return message data as a flat uint8 array without copying when possible."""
    if isinstance(data, np.ndarray):
        return np.ascontiguousarray(data).reshape(-1).view(np.uint8)
    try:
        return np.frombuffer(memoryview(data), dtype=np.uint8)
    except TypeError:
        return np.asarray(list(data), dtype=np.uint8)


def is_compressed(msg: Any) -> bool:
    """True for CompressedImage-like objects (a ``format`` field and no ``encoding``)."""
    return hasattr(msg, 'format') and not hasattr(msg, 'encoding')


def image_msg_to_rgb(msg: Any, *, max16: float = 65535.0, max_float: float = 1.0) -> np.ndarray:
    """Convert an Image or CompressedImage message to an (H, W, 3) uint8 RGB array."""
    if is_compressed(msg):
        return compressed_to_rgb(bytes(_as_bytes(msg.data)), str(msg.format), max16=max16)
    try:
        height, width = int(msg.height), int(msg.width)
        encoding, step = str(msg.encoding), int(msg.step)
        bigendian = bool(msg.is_bigendian)
        data = _as_bytes(msg.data)
    except AttributeError as err:
        raise ImageDecodeError(
            f'not an image message ({type(msg).__name__}): {err}; expected the fields of '
            'sensor_msgs/msg/Image or sensor_msgs/msg/CompressedImage') from None
    if encoding not in _ENCODINGS:
        raise ImageDecodeError(
            f'unsupported image encoding {encoding!r}; supported: '
            f'{", ".join(SUPPORTED_ENCODINGS)} (or use sensor_msgs/CompressedImage)')
    if height <= 0 or width <= 0 or data.size == 0:
        raise ImageDecodeError(f'empty image ({width}x{height}, {data.size} bytes of data)')
    channels, kind = _ENCODINGS[encoding]
    itemsize = np.dtype(kind).itemsize
    row_bytes = width * channels * itemsize
    if step < row_bytes:
        raise ImageDecodeError(
            f'step {step} is smaller than width*channels*bytes = {row_bytes} for '
            f'{width}x{height} {encoding}')
    if data.size != step * height:
        raise ImageDecodeError(
            f'image data has {data.size} bytes but step*height = {step}*{height} = '
            f'{step * height} for {width}x{height} {encoding}')
    rows = data.reshape(height, step)[:, :row_bytes]
    dtype = np.dtype(kind).newbyteorder('>' if bigendian else '<') if itemsize > 1 else kind
    pixels = np.ascontiguousarray(rows).view(dtype).reshape(height, width, channels)
    if encoding in _YUV_CODES or encoding.startswith('bayer_'):
        return _cv_convert(pixels, encoding, max16)
    if kind == 'u2':
        return _gray_to_rgb(_scale_to_u8(pixels[:, :, 0], max16))
    if kind == 'f4':
        return _gray_to_rgb(_scale_to_u8(pixels[:, :, 0], max_float))
    if channels == 1:
        return _gray_to_rgb(pixels[:, :, 0])
    if encoding in ('bgr8', 'bgra8', '8UC3', '8UC4'):
        # OpenCV convention: 8UC3/8UC4 hold BGR(A)
        return np.ascontiguousarray(pixels[:, :, 2::-1])
    return np.ascontiguousarray(pixels[:, :, :3])


def _cv_convert(pixels: np.ndarray, encoding: str, max16: float) -> np.ndarray:
    """YUV 4:2:2 and Bayer frames to RGB with OpenCV (as cv_bridge does)."""
    if encoding in _YUV_CODES:
        if pixels.shape[1] % 2:
            raise ImageDecodeError(f'{encoding} image width {pixels.shape[1]} is odd; 4:2:2 '
                                   'packs two pixels in four bytes, so it must be even')
        return cv2.cvtColor(pixels, getattr(cv2, _YUV_CODES[encoding]))
    pattern = encoding[len('bayer_'):len('bayer_') + 4].upper()
    # native byte order, contiguous: what OpenCV takes
    mosaic = np.ascontiguousarray(pixels[:, :, 0], dtype=pixels.dtype.newbyteorder('='))
    rgb = cv2.cvtColor(mosaic, getattr(cv2, f'COLOR_Bayer{pattern}2RGB'))
    return _scale_to_u8(rgb, max16) if rgb.dtype == np.uint16 else rgb


def rgb_to_image_fields(rgb: np.ndarray, encoding: str = 'rgb8') -> dict[str, Any]:
    """Fields of a sensor_msgs/msg/Image holding ``rgb`` (rgb8, bgr8, rgba8, bgra8, mono8).

    ``data`` is a flat uint8 numpy array (accepted by rosbags; use ``bytes(...)`` or
    ``array.array('B', ...)`` for rclpy if needed).
    """
    rgb = check_rgb(rgb)
    if encoding == 'rgb8':
        pixels = rgb
    elif encoding == 'bgr8':
        pixels = rgb[:, :, ::-1]
    elif encoding in ('rgba8', 'bgra8'):
        color = rgb if encoding == 'rgba8' else rgb[:, :, ::-1]
        alpha = np.full(rgb.shape[:2] + (1,), 255, np.uint8)
        pixels = np.concatenate([color, alpha], axis=2)
    elif encoding == 'mono8':
        pixels = np.asarray(PILImage.fromarray(rgb).convert('L'))[:, :, None]
    else:
        raise ImageDecodeError(
            f'cannot encode RGB as {encoding!r}; use one of rgb8, bgr8, rgba8, bgra8, mono8')
    height, width, channels = pixels.shape
    return {
        'height': height,
        'width': width,
        'encoding': encoding,
        'is_bigendian': 0,
        'step': width * channels,
        'data': np.ascontiguousarray(pixels).reshape(-1),
    }


# name used in the shared contract
rgb_to_image_msg_fields = rgb_to_image_fields
