"""A ROS 2 bag of the monitor's output topics, written offline by `fidel replay --bag`.

The topics and types are those the live node publishes (/fidel/score, /fidel/anomaly,
/fidel/failure, /fidel/heatmap), so the bag opens in Foxglove next to the camera bag. The
fidel_msgs definitions are read from the .msg files (installed share or the source tree)
and registered with rosbags; no ROS installation is needed.
"""

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import get_types_from_msg, get_typestore, Stores

from fidel_ros.io.results import camera_score_fields, score_fields

NODE_NAMESPACE = '/fidel'


def _msg_dir() -> Path:
    try:
        from ament_index_python.packages import get_package_share_directory
        return Path(get_package_share_directory('fidel_msgs')) / 'msg'
    except (ImportError, LookupError, ValueError, OSError):
        return Path(__file__).resolve().parents[1] / 'msg_defs' / 'msg'


def fidel_typestore():
    """A Jazzy typestore that also knows fidel_msgs."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for path in sorted(_msg_dir().glob('*.msg')):
        types.update(get_types_from_msg(path.read_text(), f'fidel_msgs/msg/{path.stem}'))
    store.register(types)
    return store


class OutputBag:
    """Writes one episode's monitor outputs; use as a context manager."""

    def __init__(self, path: Path, heatmaps: bool = True) -> None:
        self.store = fidel_typestore()
        self.writer = Writer(Path(path), version=8, storage_plugin=StoragePlugin.MCAP)
        self.writer.open()
        ns = NODE_NAMESPACE
        self.heatmaps = heatmaps
        self._last_stamp_ns = 0
        self.score_conn = self.writer.add_connection(
            f'{ns}/score', 'fidel_msgs/msg/AnomalyScore', typestore=self.store)
        self.anomaly_conn = self.writer.add_connection(
            f'{ns}/anomaly', 'std_msgs/msg/Bool', typestore=self.store)
        self.failure_conn = self.writer.add_connection(
            f'{ns}/failure', 'std_msgs/msg/Bool', typestore=self.store)
        self.heatmap_conn = self.writer.add_connection(
            f'{ns}/heatmap', 'sensor_msgs/msg/Image', typestore=self.store)

    def _header(self, stamp_ns: int, frame_id: str):
        types = self.store.types
        stamp = types['builtin_interfaces/msg/Time'](sec=stamp_ns // 10**9,
                                                     nanosec=stamp_ns % 10**9)
        return types['std_msgs/msg/Header'](stamp=stamp, frame_id=frame_id)

    def write(self, result: Any, failure: bool, overlay_rgb: np.ndarray | None,
              frame_id: str = 'camera', channel: str = '',
              channels: Mapping[str, float] | None = None) -> None:
        """One frame set's outputs (``result``: a runtime FrameResult), as the live node
        publishes: ``channel`` the one that crossed the band ('' on a frame not flagged),
        ``channels`` the fused rule's over their scales (runtime.channels.frame_channels),
        each camera's in its CameraScore."""
        fields = score_fields(result, result.latency_s)
        types, ns = self.store.types, result.stamp_ns
        header = self._header(ns, frame_id)
        cameras = [types['fidel_msgs/msg/CameraScore'](**part)
                   for part in camera_score_fields(result, channels or {})]
        score = types['fidel_msgs/msg/AnomalyScore'](header=header, channel=str(channel),
                                                     cameras=cameras, **fields)
        self.writer.write(self.score_conn, ns, self.store.serialize_cdr(
            score, 'fidel_msgs/msg/AnomalyScore'))
        for conn, flag in ((self.anomaly_conn, result.anomaly), (self.failure_conn, failure)):
            self.writer.write(conn, ns, self.store.serialize_cdr(
                types['std_msgs/msg/Bool'](data=bool(flag)), 'std_msgs/msg/Bool'))
        if self.heatmaps and overlay_rgb is not None:
            rgb = np.ascontiguousarray(overlay_rgb, dtype=np.uint8)
            image = types['sensor_msgs/msg/Image'](
                header=header, height=rgb.shape[0], width=rgb.shape[1], encoding='rgb8',
                is_bigendian=0, step=rgb.shape[1] * 3, data=rgb.reshape(-1))
            self.writer.write(self.heatmap_conn, ns, self.store.serialize_cdr(
                image, 'sensor_msgs/msg/Image'))

    def close(self) -> None:
        self.writer.close()

    def __enter__(self) -> 'OutputBag':
        return self

    def __exit__(self, *exc) -> None:
        self.close()
