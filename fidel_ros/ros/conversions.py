"""Adapters between ROS messages and the core's numpy / dataclass types."""

from __future__ import annotations

import array
from collections.abc import Mapping, Sequence
from typing import Any

from fidel_msgs.msg import AnomalyScore, CameraScore, FailureEvent
import numpy as np
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import Header

from fidel_ros.core.images import rgb_to_jpeg
from fidel_ros.io.images import rgb_to_image_fields

__all__ = ['header_stamp_ns', 'copy_header', 'rgb_to_image_msg', 'joint_positions',
           'score_msg', 'camera_scores', 'compressed_image_msg', 'event_msg', 'VERDICT_CODES']

# FailureEvent.VERDICT_* values
VERDICT_CODES = {'failure': 1, 'benign': 2}


def header_stamp_ns(header: Any) -> int:
    """Nanoseconds of a std_msgs/Header stamp."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def copy_header(header: Any) -> Any:
    """A fresh std_msgs/Header with the same stamp and frame_id."""
    out = Header(frame_id=str(header.frame_id))
    out.stamp.sec = int(header.stamp.sec)
    out.stamp.nanosec = int(header.stamp.nanosec)
    return out


def rgb_to_image_msg(rgb: np.ndarray, header: Any) -> Any:
    """A sensor_msgs/Image (rgb8) holding ``rgb``, with a copy of ``header``."""
    fields = rgb_to_image_fields(rgb, 'rgb8')
    msg = Image(header=copy_header(header), height=int(fields['height']),
                width=int(fields['width']), encoding='rgb8', is_bigendian=0,
                step=int(fields['step']))
    msg.data = array.array('B', fields['data'].tobytes())
    return msg


def joint_positions(msg: Any) -> tuple[np.ndarray, tuple[str, ...]]:
    """(positions as float64, joint names) of a sensor_msgs/JointState (positions may be
    empty: a driver that publishes velocities or efforts only)."""
    position = np.asarray(msg.position, dtype=np.float64).reshape(-1)
    return position, tuple(str(n) for n in msg.name)


def score_msg(header: Any, fields: dict[str, Any], channel: str = '',
              cameras: Sequence[Any] = ()) -> Any:
    """fidel_msgs/AnomalyScore with a copy of the frame's header, the crossing ``channel``
    and each camera's part (``cameras``: fidel_msgs/CameraScore, camera_scores)."""
    return AnomalyScore(header=copy_header(header), channel=str(channel),
                        cameras=list(cameras), **fields)


def camera_scores(fields: Sequence[Mapping[str, Any]]) -> list[Any]:
    """Each camera's part of a scored frame set as fidel_msgs/CameraScore, from
    fidel_ros.io.results.camera_score_fields (the fields fidel replay --bag writes too)."""
    return [CameraScore(**part) for part in fields]


def compressed_image_msg(rgb: np.ndarray, header: Any, quality: int = 85) -> Any:
    """A sensor_msgs/CompressedImage (JPEG) of ``rgb`` with a copy of ``header``."""
    msg = CompressedImage(header=copy_header(header), format='jpeg')
    msg.data = array.array('B', rgb_to_jpeg(rgb, quality))
    return msg


def verdict_event(request: Any, verdict: Any) -> Any:
    """fidel_msgs/FailureEvent of one VLM verdict on its request (runtime.decision)."""
    return event_msg(request.context, verdict.verdict, verdict.ok, request.score or 0.0,
                     request.memory_step, verdict.explanation, verdict.backend, verdict.error,
                     verdict.latency_s, request.current_rgb, request.reference_rgb,
                     request.heatmap_rgb, difference=verdict.difference)


def event_msg(header: Any, verdict: str, ok: bool, score: float, memory_step: int,
              explanation: str, backend: str, error: str | None, vlm_latency_s: float,
              current_rgb: np.ndarray | None = None, reference_rgb: np.ndarray | None = None,
              heatmap_rgb: np.ndarray | None = None, difference: str = '') -> Any:
    """fidel_msgs/FailureEvent with JPEG images; images that are None stay empty."""
    msg = FailureEvent(
        header=copy_header(header), verdict=VERDICT_CODES.get(verdict, 0), ok=bool(ok),
        score=float(score), memory_step=int(memory_step), explanation=str(explanation),
        backend=str(backend), error=str(error or ''), vlm_latency_s=float(vlm_latency_s),
        difference=str(difference))
    for name, rgb in (('current_image', current_rgb), ('reference_image', reference_rgb),
                      ('heatmap_image', heatmap_rgb)):
        if rgb is not None:
            setattr(msg, name, compressed_image_msg(rgb, header))
    return msg
