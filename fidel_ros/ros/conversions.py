"""Adapters between ROS messages and the core's numpy / dataclass types."""

from __future__ import annotations

import array
from typing import Any

import numpy as np

from fidel_ros.data.images import image_msg_to_rgb, rgb_to_image_fields

__all__ = ['header_stamp_ns', 'copy_header', 'rgb_to_image_msg', 'image_msg_to_rgb',
           'joint_positions', 'score_msg', 'event_msg', 'VERDICT_CODES']

# FailureEvent.VERDICT_* values
VERDICT_CODES = {'failure': 1, 'benign': 2}


def header_stamp_ns(header: Any) -> int:
    """Nanoseconds of a std_msgs/Header stamp."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def copy_header(header: Any) -> Any:
    """A fresh std_msgs/Header with the same stamp and frame_id."""
    from std_msgs.msg import Header
    out = Header(frame_id=str(header.frame_id))
    out.stamp.sec = int(header.stamp.sec)
    out.stamp.nanosec = int(header.stamp.nanosec)
    return out


def rgb_to_image_msg(rgb: np.ndarray, header: Any) -> Any:
    """A sensor_msgs/Image (rgb8) holding ``rgb``, with a copy of ``header``."""
    from sensor_msgs.msg import Image
    fields = rgb_to_image_fields(rgb, 'rgb8')
    msg = Image(header=copy_header(header), height=int(fields['height']),
                width=int(fields['width']), encoding='rgb8', is_bigendian=0,
                step=int(fields['step']))
    msg.data = array.array('B', fields['data'].tobytes())
    return msg


def joint_positions(msg: Any) -> np.ndarray | None:
    """Positions of a sensor_msgs/JointState as float64, or None when it has none."""
    position = np.asarray(msg.position, dtype=np.float64).reshape(-1)
    return position if position.size else None


def score_msg(result: Any, header: Any, latency_s: float) -> Any:
    """fidel_msgs/AnomalyScore from a pipeline FrameResult."""
    from fidel_msgs.msg import AnomalyScore
    return AnomalyScore(
        header=copy_header(header), score=float(result.score),
        threshold=float(result.threshold), mean=float(result.mean),
        t_min=int(result.t_min), progress=float(result.progress),
        patch_fraction=float(result.patch_fraction),
        patch_fraction_threshold=float(result.patch_fraction_threshold),
        joint_score=float(result.joint_score), anomaly=bool(result.anomaly),
        anomaly_cp_time=bool(result.anomaly_cp_time),
        anomaly_cp_space=bool(result.anomaly_cp_space),
        anomaly_gaussian=bool(result.anomaly_gaussian), latency=float(latency_s))


def event_msg(header: Any, verdict: str, ok: bool, score: float, t_min: int,
              explanation: str, backend: str, error: str | None, vlm_latency_s: float,
              current_rgb: np.ndarray | None = None, reference_rgb: np.ndarray | None = None,
              heatmap_rgb: np.ndarray | None = None, difference: str = '') -> Any:
    """fidel_msgs/FailureEvent; images that are None stay empty."""
    from fidel_msgs.msg import FailureEvent
    msg = FailureEvent(
        header=copy_header(header), verdict=VERDICT_CODES.get(verdict, 0), ok=bool(ok),
        score=float(score), t_min=int(t_min), explanation=str(explanation),
        backend=str(backend), error=str(error or ''), vlm_latency=float(vlm_latency_s),
        difference=str(difference))
    for name, rgb in (('current_image', current_rgb), ('reference_image', reference_rgb),
                      ('heatmap_image', heatmap_rgb)):
        if rgb is not None:
            setattr(msg, name, rgb_to_image_msg(rgb, header))
    return msg
