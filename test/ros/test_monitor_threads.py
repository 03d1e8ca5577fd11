"""The monitor's scoring thread without ROS processes: a frame that decodes but fails in
the decision path is not scored, so it does not hold off `input_timeout_s` (the README,
"What stops the robot": no frame scored for that long while active latches a failure)."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace
from typing import Any, cast

import numpy as np
import rclpy
from rclpy.context import Context
from sensor_msgs.msg import Image

from fidel_ros.ros.monitor_cameras import input_silence
from fidel_ros.ros.monitor_diagnostics import Counters
from fidel_ros.ros.monitor_threads import ScoringThread
from fidel_ros.runtime.frames import FrameAccounting
from fidel_ros.runtime.pipeline import PipelineError

S = 1_000_000_000


class _Logger:
    def __getattr__(self, name: str) -> Any:
        return lambda *args, **kwargs: None


class _Path:
    """A decision path whose every step fails (a GPU gone, a broken encoder)."""

    worker = None

    def __init__(self, error: Exception) -> None:
        self.error, self.steps = error, 0
        self.pipeline = SimpleNamespace(memory=SimpleNamespace(joint_dim=None),
                                        check_frame=lambda rgb, name: None)

    def step(self, *args: Any, **kwargs: Any) -> Any:
        self.steps += 1
        raise self.error


def _image() -> Image:
    return Image(height=4, width=4, encoding='rgb8', step=12,
                 data=np.zeros((4, 4, 3), np.uint8).tobytes())


def _scoring_fails(error: Exception) -> None:
    context = Context()
    rclpy.init(context=context)
    try:
        node = SimpleNamespace(counters=Counters(), lock=threading.Lock(), context=context,
                               settings=None, get_logger=_Logger, take_settings=lambda: None,
                               new_episode=lambda *a, **k: 0)
        frames, path = FrameAccounting(), _Path(error)
        start = 100 * S  # the node clock when scoring started (0 is a clock not started)
        frames.activate(start)
        fake_path: Any = path  # nothing is published: no outputs
        thread = ScoringThread(node, fake_path, outputs=cast(Any, None), frames=frames,
                               joints=None, frame_kinds={'': None})
        thread.start()
        try:
            for i in range(1, 7):  # a frame every 0.5 s for 3 s, none of them scored
                frames.receive(_image(), start + i * S // 2, start + i * S // 2)
                deadline = time.monotonic() + 10
                while path.steps < i and time.monotonic() < deadline:
                    time.sleep(0.01)
            assert path.steps == 6
        finally:
            thread.stop()
        assert frames.report(start + 3 * S).tally.scored == 0
        # 3.2 s after scoring started, no frame was scored: the input timed out
        reason = input_silence(frames, None, None, '/camera/image_raw', 1.0,
                               start + 3 * S + S // 5)
        assert reason is not None and reason.startswith('no usable frame on /camera/image_raw')
    finally:
        rclpy.shutdown(context=context)


def test_frames_failing_in_the_decision_path_let_the_input_time_out() -> None:
    _scoring_fails(RuntimeError('CUDA error: an illegal memory access was encountered'))


def test_frames_the_pipeline_refuses_let_the_input_time_out() -> None:
    _scoring_fails(PipelineError('features are not finite'))
