"""Image message <-> RGB conversion (rosbags-like and rclpy messages)."""

from __future__ import annotations

import array
import io
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image as PILImage

from fidel_ros.core.images import ImageDecodeError, rgb_to_jpeg, rgb_to_png
from fidel_ros.io.images import image_msg_to_rgb, rgb_to_image_fields
from fidel_ros.io.storage import jpeg_quality

RNG = np.random.default_rng(3)
RGB = RNG.integers(0, 256, (5, 7, 3), dtype=np.uint8)


def _msg(**fields) -> SimpleNamespace:
    return SimpleNamespace(**fields)


@pytest.mark.parametrize('encoding', ['rgb8', 'bgr8', 'rgba8', 'bgra8'])
def test_color_round_trip(encoding: str) -> None:
    fields = rgb_to_image_fields(RGB, encoding)
    assert fields['step'] == 7 * (4 if 'a' in encoding[3:] else 3)
    np.testing.assert_array_equal(image_msg_to_rgb(_msg(**fields)), RGB)


def test_bgr_channel_order() -> None:
    data = np.array([[[1, 2, 3]]], np.uint8).reshape(-1)
    msg = _msg(height=1, width=1, encoding='bgr8', is_bigendian=0, step=3, data=data)
    np.testing.assert_array_equal(image_msg_to_rgb(msg)[0, 0], [3, 2, 1])


def test_mono8_and_padded_step() -> None:
    gray = RNG.integers(0, 256, (4, 6), dtype=np.uint8)
    padded = np.zeros((4, 8), np.uint8)
    padded[:, :6] = gray
    padded[:, 6:] = 77  # padding must be ignored
    msg = _msg(height=4, width=6, encoding='mono8', is_bigendian=0, step=8,
               data=padded.reshape(-1))
    out = image_msg_to_rgb(msg)
    assert out.shape == (4, 6, 3)
    for c in range(3):
        np.testing.assert_array_equal(out[:, :, c], gray)


def test_rgb8_padded_step() -> None:
    padded = np.full((5, 7 * 3 + 5), 9, np.uint8)
    padded[:, :21] = RGB.reshape(5, 21)
    msg = _msg(height=5, width=7, encoding='rgb8', is_bigendian=0, step=26,
               data=bytes(padded.reshape(-1)))
    np.testing.assert_array_equal(image_msg_to_rgb(msg), RGB)


@pytest.mark.parametrize('encoding', ['mono16', '16UC1'])
def test_16bit_both_endiannesses(encoding: str) -> None:
    values = np.array([[0, 257, 65535], [1000, 2000, 4000]], np.uint16)
    expected = np.rint(values / 257.0).astype(np.uint8)
    for order, flag in (('<', 0), ('>', 1)):
        data = values.astype(order + 'u2').tobytes()
        msg = _msg(height=2, width=3, encoding=encoding, is_bigendian=flag, step=6, data=data)
        out = image_msg_to_rgb(msg)
        np.testing.assert_array_equal(out[:, :, 0], expected)
        np.testing.assert_array_equal(out[:, :, 2], expected)
    # a fixed depth range, e.g. millimetres up to 4 m
    out = image_msg_to_rgb(msg, max16=4000.0)
    assert out[1, 2, 0] == 255 and out[1, 0, 0] == round(1000 / 4000 * 255)


def test_32fc1_scaled_clipped_and_nan() -> None:
    values = np.array([[0.0, 0.5, 2.0, np.nan]], np.float32)
    msg = _msg(height=1, width=4, encoding='32FC1', is_bigendian=0, step=16,
               data=values.tobytes())
    np.testing.assert_array_equal(image_msg_to_rgb(msg)[0, :, 0], [0, 128, 255, 0])


@pytest.mark.parametrize('encoding, code', [('yuv422', 'UYVY'), ('uyvy', 'UYVY'),
                                            ('yuv422_yuy2', 'YUYV'), ('yuyv', 'YUYV')])
def test_yuv422_encodings(encoding: str, code: str) -> None:
    import cv2
    flat = np.zeros((4, 6, 3), np.uint8)
    flat[:, :2] = (200, 30, 30)
    flat[:, 2:] = (20, 40, 220)
    packed = cv2.cvtColor(flat, getattr(cv2, f'COLOR_RGB2YUV_{code}'))
    rgb = image_msg_to_rgb(_msg(height=4, width=6, encoding=encoding, is_bigendian=0, step=12,
                                data=packed.tobytes()))
    assert rgb.shape == (4, 6, 3)
    assert np.abs(rgb.astype(int) - flat).max() <= 12  # chroma is shared by pixel pairs
    with pytest.raises(ImageDecodeError, match='odd'):
        image_msg_to_rgb(_msg(height=1, width=3, encoding=encoding, is_bigendian=0, step=6,
                              data=bytes(6)))


@pytest.mark.parametrize('pattern', ['rggb', 'bggr', 'gbrg', 'grbg'])
@pytest.mark.parametrize('bits', [8, 16])
def test_bayer_encodings(pattern: str, bits: int) -> None:
    # a pure red scene: only the mosaic's red sites are lit, wherever the pattern puts them
    h, w = 6, 8
    red_site = [(i // 2, i % 2) for i, c in enumerate(pattern) if c == 'r'][0]
    top = 255 if bits == 8 else 65535
    mosaic = np.zeros((h, w), np.uint8 if bits == 8 else '>u2')
    mosaic[red_site[0]::2, red_site[1]::2] = top
    rgb = image_msg_to_rgb(_msg(height=h, width=w, encoding=f'bayer_{pattern}{bits}',
                                is_bigendian=int(bits == 16), step=w * bits // 8,
                                data=mosaic.tobytes()))
    inner = rgb[2:-2, 2:-2].reshape(-1, 3).astype(int)
    assert (inner[:, 0] > 200).all() and (inner[:, 1:] < 30).all(), inner[:4]


def test_bad_messages_raise_clear_errors() -> None:
    good = rgb_to_image_fields(RGB)
    with pytest.raises(ImageDecodeError, match="unsupported image encoding 'nv21'"):
        image_msg_to_rgb(_msg(**{**good, 'encoding': 'nv21'}))
    with pytest.raises(ImageDecodeError, match='step\\*height'):
        image_msg_to_rgb(_msg(**{**good, 'data': good['data'][:-3]}))
    with pytest.raises(ImageDecodeError, match='empty image'):
        image_msg_to_rgb(_msg(**{**good, 'data': b''}))
    with pytest.raises(ImageDecodeError, match='smaller than'):
        image_msg_to_rgb(_msg(**{**good, 'step': 5}))
    with pytest.raises(ImageDecodeError, match='cannot decode compressed'):
        image_msg_to_rgb(_msg(format='jpeg', data=b'not a jpeg'))
    with pytest.raises(ImageDecodeError, match='not an image message'):
        image_msg_to_rgb(object())
    with pytest.raises(ImageDecodeError, match='RGB uint8'):
        rgb_to_image_fields(RGB.astype(np.float32))


def test_compressed_jpeg_and_png() -> None:
    jpeg = rgb_to_jpeg(RGB, 95)
    expected = np.asarray(PILImage.open(io.BytesIO(jpeg)).convert('RGB'))
    np.testing.assert_array_equal(image_msg_to_rgb(_msg(format='jpeg', data=jpeg)), expected)
    png = np.frombuffer(rgb_to_png(RGB), np.uint8)
    np.testing.assert_array_equal(image_msg_to_rgb(_msg(format='png', data=png)), RGB)
    # 16-bit PNG (e.g. depth) uses the same fixed scale as raw mono16
    buf = io.BytesIO()
    PILImage.fromarray(np.array([[0, 65535]], np.uint16)).save(buf, format='PNG')
    out = image_msg_to_rgb(_msg(format='png', data=buf.getvalue()))
    np.testing.assert_array_equal(out[0, :, 0], [0, 255])


def test_array_array_data_like_rclpy() -> None:
    fields = rgb_to_image_fields(RGB, 'bgr8')
    fields['data'] = array.array('B', bytes(fields['data']))
    np.testing.assert_array_equal(image_msg_to_rgb(_msg(**fields)), RGB)


def test_real_rclpy_messages() -> None:
    sensor_msgs = pytest.importorskip('sensor_msgs.msg')
    fields = rgb_to_image_fields(RGB, 'rgba8')
    msg = sensor_msgs.Image(height=fields['height'], width=fields['width'],
                            encoding=fields['encoding'], is_bigendian=False,
                            step=fields['step'], data=bytes(fields['data']))
    np.testing.assert_array_equal(image_msg_to_rgb(msg), RGB)
    compressed = sensor_msgs.CompressedImage(format='png', data=rgb_to_png(RGB))
    np.testing.assert_array_equal(image_msg_to_rgb(compressed), RGB)


def _smooth(height: int, width: int) -> np.ndarray:
    yy, xx = np.mgrid[0:height, 0:width]
    return np.stack([xx * 255 // max(width - 1, 1), yy * 255 // max(height - 1, 1),
                     (xx + yy) % 256], -1).astype(np.uint8)


@pytest.mark.parametrize('quality', [50, 85, 95])
def test_jpeg_round_trip_keeps_size_colours_and_quality(quality: int) -> None:
    rgb = _smooth(48, 64)
    data = rgb_to_jpeg(rgb, quality)
    back = image_msg_to_rgb(_msg(format='jpeg', data=data))
    assert back.shape == rgb.shape
    assert np.abs(back.astype(int) - rgb).mean() < 3.0  # RGB order kept, lossy but close
    assert jpeg_quality(data) == quality
    # the same bytes as Pillow's encoder at that quality (what the package used before)
    buf = io.BytesIO()
    PILImage.fromarray(rgb).save(buf, format='JPEG', quality=quality)
    assert data == buf.getvalue()


@pytest.mark.parametrize('shape, max_side, expected', [
    ((480, 640), 320, (240, 320)), ((640, 480), 320, (320, 240)),
    ((100, 300), 1024, (100, 300)), ((3, 1000), 100, (1, 100))])
def test_jpeg_max_side_bounds_the_longer_side(shape, max_side, expected) -> None:
    rgb = _smooth(*shape)
    back = image_msg_to_rgb(_msg(format='jpeg', data=rgb_to_jpeg(rgb, 90, max_side=max_side)))
    assert back.shape == (*expected, 3)


def test_jpeg_refuses_bad_settings() -> None:
    with pytest.raises(ValueError, match='quality'):
        rgb_to_jpeg(RGB, 0)
    with pytest.raises(ValueError, match='max_side'):
        rgb_to_jpeg(RGB, 90, max_side=0)
    with pytest.raises(ImageDecodeError, match='RGB uint8'):
        rgb_to_jpeg(RGB.astype(np.float32))


def test_frame_kinds_of_encodings_and_payloads() -> None:
    """Colour, mono, mono16 and depth: what a frame shows, from its encoding (raw) or its
    format and header (compressed), without decoding the pixels."""
    from fidel_ros.io.images import encoding_kind, kind_refusal, message_kind
    for encoding in ('rgb8', 'bgr8', 'rgba8', 'bgra8', '8UC3', 'yuv422', 'bayer_rggb8'):
        assert encoding_kind(encoding) == 'colour'
    assert (encoding_kind('mono8'), encoding_kind('8UC1'), encoding_kind('mono16')) == \
        ('mono', 'mono', 'mono16')
    assert encoding_kind('16UC1') == encoding_kind('32FC1') == 'depth'
    assert encoding_kind('nv21') is None
    assert message_kind(_msg(**rgb_to_image_fields(RGB, 'bgr8'))) == ('colour', 'bgr8')
    assert message_kind(_msg(**rgb_to_image_fields(RGB, 'mono8'))) == ('mono', 'mono8')
    grey = io.BytesIO()
    PILImage.fromarray(RGB[:, :, 0]).save(grey, format='JPEG')
    kind, label = message_kind(_msg(format='jpeg', data=grey.getvalue()))
    assert kind == 'mono' and '(L)' in label
    assert message_kind(_msg(format='jpeg', data=rgb_to_jpeg(RGB)))[0] == 'colour'
    # image_transport names the source encoding before the ';'
    assert message_kind(_msg(format='mono8; jpeg compressed mono8',
                             data=rgb_to_jpeg(RGB)))[0] == 'mono'
    assert message_kind(_msg(format='16UC1; compressedDepth png', data=b'x'))[0] == 'depth'
    assert message_kind(_msg(format='jpeg', data=b'garbage'))[0] is None  # the decoder says
    memory = ('colour', 'rgb8')
    assert kind_refusal(memory, ('colour', 'bgr8')) is None
    assert kind_refusal(memory, (None, 'nv21')) is None and kind_refusal(None, ('depth', 'x'))\
        is None
    reason = kind_refusal(memory, ('depth', '32FC1'))
    assert '32FC1 frames are depth' in reason and 'colour' in reason and 'remap' in reason


def test_the_memory_frame_kind_from_its_storage_or_its_reference_frames() -> None:
    from fidel_ros.io.storage import memory_frame_kind, storage_kind

    class Memory:
        def __init__(self, storage: dict | None, refs: list[np.ndarray]) -> None:
            self.metadata = {'source_storage': storage} if storage else {}
            self.reference_frames = [rgb_to_jpeg(r, 90) for r in refs]

        def reference_frame(self, t: int) -> np.ndarray:
            from fidel_ros.core.images import compressed_to_rgb
            return compressed_to_rgb(self.reference_frames[t])

    colour = RNG.integers(0, 256, (32, 32, 3), dtype=np.uint8)
    grey = np.repeat(colour[:, :, :1], 3, axis=2)
    assert memory_frame_kind(Memory({'kind': 'raw', 'encoding': 'rgb8'}, [grey])) == \
        ('colour', 'rgb8')
    assert memory_frame_kind(Memory({'kind': 'raw', 'encoding': 'mono8'}, [])) == \
        ('mono', 'mono8')
    assert storage_kind({'kind': 'jpeg', 'quality': 80, 'frame_kind': 'mono'})[0] == 'mono'
    assert storage_kind({'kind': 'video', 'codec': 'av1', 'pix_fmt': 'yuv420p'})[0] == 'colour'
    assert storage_kind({'kind': 'video', 'codec': 'h264', 'pix_fmt': 'gray'})[0] == 'mono'
    # storage that does not say (an older memory, JPEG of unknown mode): the references do
    assert memory_frame_kind(Memory({'kind': 'jpeg', 'quality': 90}, [colour, grey])) == \
        ('colour', 'colour reference frames')
    assert memory_frame_kind(Memory(None, [grey, grey, grey]))[0] == 'mono'
    assert memory_frame_kind(Memory(None, [])) is None
