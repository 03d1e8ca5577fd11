"""RGB frames as the algorithm sees them: the uint8 (H, W, 3) check, and JPEG/PNG bytes.

The one JPEG encoder of the package (OpenCV) and the compressed-image decoder live here, in
the core, because the memory stores its reference frames as JPEG and the encoder's
``--domain jpeg:Q`` step round-trips frames through it; fidel_ros.io.images builds the ROS
image conversions on top.
"""

from __future__ import annotations

import io
from typing import Any

import cv2
import numpy as np
from PIL import Image as PILImage

from fidel_ros.errors import CoreError


class ImageDecodeError(CoreError, ValueError):
    """An image message cannot be converted to RGB."""


def _scale_to_u8(values: np.ndarray, max_value: float) -> np.ndarray:
    if max_value <= 0:
        raise ImageDecodeError(f'scale maximum must be positive, got {max_value}')
    scaled = values.astype(np.float32) * np.float32(255.0 / max_value)
    scaled = np.nan_to_num(scaled, nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(np.rint(scaled), 0, 255).astype(np.uint8)


def _gray_to_rgb(gray: np.ndarray) -> np.ndarray:
    return np.repeat(gray[:, :, None], 3, axis=2)


def compressed_to_rgb(data: bytes, fmt: str = '', *, max16: float = 65535.0) -> np.ndarray:
    """Decode JPEG/PNG bytes (a CompressedImage payload) to an (H, W, 3) uint8 RGB array."""
    if 'compresseddepth' in fmt.lower():
        raise ImageDecodeError(
            f'compressedDepth images are not supported (format {fmt!r}); record the raw '
            'depth image or a plain png/jpeg CompressedImage')
    if not data:
        raise ImageDecodeError(f'empty compressed image (format {fmt!r})')
    try:
        with PILImage.open(io.BytesIO(data)) as img:
            img.load()
            if img.mode in ('I;16', 'I;16B', 'I;16L', 'I'):
                return _gray_to_rgb(_scale_to_u8(np.asarray(img), max16))
            return np.asarray(img.convert('RGB'), dtype=np.uint8)
    except (OSError, ValueError, SyntaxError) as err:
        raise ImageDecodeError(
            f'cannot decode compressed image (format {fmt!r}, {len(data)} bytes): {err}'
        ) from None


def check_rgb(rgb: Any) -> np.ndarray:
    """Return ``rgb`` if it is an (H, W, 3) uint8 array, else raise ImageDecodeError."""
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 \
            or rgb.shape[2] != 3 or rgb.shape[0] == 0 or rgb.shape[1] == 0:
        desc = f'{rgb.dtype} {rgb.shape}' if isinstance(rgb, np.ndarray) else type(rgb).__name__
        raise ImageDecodeError(f'expected an RGB uint8 array of shape (H, W, 3), got {desc}')
    return rgb


def rgb_to_jpeg(rgb: np.ndarray, quality: int = 90, max_side: int | None = None) -> bytes:
    """JPEG bytes of an RGB uint8 array: the one JPEG encoder of the package.

    With ``max_side``, the image is first downscaled (area averaging) so that its longer
    side is at most ``max_side`` pixels. The bytes equal Pillow's at the same quality
    (both use libjpeg-turbo with 4:2:0 chroma subsampling).
    """
    rgb = check_rgb(rgb)
    if not 1 <= int(quality) <= 100:
        raise ValueError(f'JPEG quality must be in 1..100, got {quality}')
    height, width = rgb.shape[:2]
    if max_side is not None:
        if int(max_side) < 1:
            raise ValueError(f'max_side must be >= 1 pixel, got {max_side}')
        if max(height, width) > max_side:
            scale = max_side / max(height, width)
            size = (max(1, round(width * scale)), max(1, round(height * scale)))
            rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
    ok, data = cv2.imencode('.jpg', np.ascontiguousarray(rgb[:, :, ::-1]),
                            [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ImageDecodeError(f'OpenCV could not encode a {width}x{height} image as JPEG')
    return data.tobytes()


def rgb_to_png(rgb: np.ndarray) -> bytes:
    """Encode an RGB uint8 array as PNG bytes."""
    buf = io.BytesIO()
    PILImage.fromarray(check_rgb(rgb)).save(buf, format='PNG')
    return buf.getvalue()
