"""The monitor's counting of lost frames, without ROS processes: a slower or
paused camera and a new time base are not lost frames; only the middleware's losses and
frames dropped in the node say the node cannot keep up."""

from __future__ import annotations

import pytest

pytest.importorskip('diagnostic_msgs')

from diagnostic_msgs.msg import DiagnosticStatus  # noqa: E402

from fidel_ros.ros.monitor_diagnostics import (FrameTally, Rates, SequenceGaps,  # noqa: E402
                                               StampGaps, diagnostic_level, rates)

MS = 1_000_000


def _feed(gaps: StampGaps, stamps_ms: list[int]) -> int:
    return sum(gaps.add(ms * MS) for ms in stamps_ms)


def test_a_gap_in_a_steady_stream_is_lost_frames_once_the_stream_is_back() -> None:
    gaps = StampGaps()
    steady = list(range(0, 1000, 100))
    assert _feed(gaps, steady) == 0 and gaps.period_ns == 100 * MS
    assert gaps.add(1200 * MS) == 0          # 3 periods: 2 frames lost, if it comes back
    assert gaps.add(1300 * MS) == 2          # it did
    assert gaps.add(1300 * MS) == 0          # the same stamp again is no gap
    assert _feed(gaps, list(range(1400, 2000, 100))) == 0


def test_a_slower_camera_is_a_new_period_not_lost_frames() -> None:
    gaps = StampGaps()
    _feed(gaps, list(range(0, 2000, 100)))            # 10 Hz
    assert _feed(gaps, list(range(2900, 9000, 1000))) == 0  # then 1 Hz
    assert gaps.new_periods == 1 and gaps.period_ns == 1000 * MS
    assert gaps.frames_between(7900 * MS, 8900 * MS) == 1
    assert _feed(gaps, list(range(9000, 10000, 100))) == 0  # 10 Hz again
    assert gaps.period_ns == 100 * MS


def test_a_pause_and_a_backwards_stamp_are_not_lost_frames() -> None:
    gaps = StampGaps()
    _feed(gaps, list(range(0, 2000, 100)))
    assert _feed(gaps, list(range(7000, 8000, 100))) == 0   # 5 s without frames
    assert gaps.pauses == 1
    assert _feed(gaps, list(range(500, 2000, 100))) == 0    # a new time base
    assert gaps.new_time_bases == 1 and gaps.period_ns == 100 * MS
    # and after both, a real gap is still seen
    assert _feed(gaps, [2300, 2400, 2500]) == 3


def test_sequence_numbers_count_what_never_reached_the_node() -> None:
    seq = SequenceGaps()
    assert [seq.add(n, 1) for n in (1, 2, 5, 6)] == [0, 0, 2, 0] and seq.lost == 2
    assert seq.add(9, 2) == 0 and seq.add(20, 1) == 0   # two publishers interleave: no count
    assert seq.add(1, 1) == 0 and seq.add(2, 1) == 0    # a new publisher starts again at 1
    assert seq.add(None, 1) == 0 and seq.add(3, 1) == 0  # an rmw without numbers
    assert seq.add(100_000, 1) == 0 and seq.lost == 2     # another publisher, not losses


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
