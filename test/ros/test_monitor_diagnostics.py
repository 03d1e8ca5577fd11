"""The monitor's diagnostics level, without ROS processes: only the middleware's losses and
frames dropped in the node say the node cannot keep up (the counting itself:
test/runtime/test_frames.py)."""

from __future__ import annotations

import math

import pytest

pytest.importorskip('diagnostic_msgs')

from diagnostic_msgs.msg import DiagnosticStatus  # noqa: E402

from fidel_ros.ros.monitor_diagnostics import diagnostic_level, percentile  # noqa: E402
from fidel_ros.runtime.frames import FrameTally, Rates, rates  # noqa: E402


def _values(**extra: str) -> dict[str, str]:
    values = {'cannot_score': '', 'seconds_since_frame': '0.10', 'input_topic': '/cam',
              'scored_hz': '1.00', 'input_hz': '1.00', 'skip_reasons': '',
              'last_skip_reason': '', 'last_joint_reason': '', 'failure_latched': 'False'}
    values.update(extra)
    return values


def test_cannot_keep_up_only_when_received_frames_go_unscored_or_the_middleware_lost_them(
        ) -> None:
    # one frame a second, every one scored: OK, whatever the stamps say
    ok = rates(FrameTally(0.0, 10, 10, 0, 0), FrameTally(1.0, 11, 11, 0, 0))
    assert diagnostic_level(_values(), ok)[0] == DiagnosticStatus.OK
    dropped = rates(FrameTally(0.0, 10, 10, 0, 0), FrameTally(1.0, 20, 12, 8, 0))
    level, message = diagnostic_level(_values(), dropped)
    assert level == DiagnosticStatus.WARN and message.startswith('cannot keep up')
    assert '8 of 10' in message
    lost = rates(FrameTally(0.0, 10, 10, 0, 0), FrameTally(1.0, 13, 13, 0, 7))
    assert diagnostic_level(_values(), lost)[1].startswith('cannot keep up')
    assert rates(None, FrameTally(1.0, 1, 1, 0, 0)) == Rates()


def test_latency_percentiles() -> None:
    assert math.isnan(percentile([], 50)) and percentile([1.0, 2.0, 3.0], 50) == 2.0


def test_several_cameras_without_frame_sets_say_frame_sets_not_frames() -> None:
    """With several cameras the monitor's counts are of frame sets: a fixed camera that
    sends while the wrist is silent is not said to send nothing (its own status says it
    sends; the wrist's that it is silent)."""
    several = _values(input_topic='/camera/image_raw, /wrist/image_raw',
                      cameras='camera, wrist', seconds_since_frame='5.82')
    level, message = diagnostic_level(several, Rates())
    assert level == DiagnosticStatus.STALE
    assert message == 'no frame set from /camera/image_raw, /wrist/image_raw for 5.82 s'
    level, message = diagnostic_level(dict(several, seconds_since_frame='never'), Rates())
    assert level == DiagnosticStatus.WARN and message.startswith('no frame set made yet')
    assert diagnostic_level(_values(seconds_since_frame='5.82'), Rates())[1] == \
        'no frame on /cam for 5.82 s'


def test_a_joint_two_drivers_publish_is_a_warning() -> None:
    ok = rates(FrameTally(0.0, 10, 10, 0, 0), FrameTally(1.0, 11, 11, 0, 0))
    level, message = diagnostic_level(_values(joints_of_two_drivers='gripper'), ok)
    assert level == DiagnosticStatus.WARN
    assert message.startswith('joints gripper are published by two drivers')
    assert diagnostic_level(_values(joints_of_two_drivers=''), ok)[0] == DiagnosticStatus.OK
