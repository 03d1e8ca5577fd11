"""The frame accounting (fidel_ros.runtime.frames, runtime.gaps) and the stamp rule
(fidel_ros.io.stamps), without ROS: what becomes of each frame a camera sends, as the node
counts it, and the rule for stamps that are zero, repeat or go backwards that the node and
`fidel replay` share."""

from __future__ import annotations

import threading
import time
from typing import Any

from fidel_ros.io.stamps import message_time
from fidel_ros.runtime.frames import (EpisodeStamps, FrameAccounting, FrameTally, Mailbox,
                                      Rates, rates)
from fidel_ros.runtime.gaps import SequenceGaps, StampGaps

MS = 1_000_000
S = 1_000_000_000


def test_mailbox_keeps_only_the_newest_and_counts_drops() -> None:
    box = Mailbox()
    assert box.take(timeout=0.01) is None
    for i in range(5):
        box.put(i)
    assert box.take(timeout=0.01) == 4
    assert (box.received, box.dropped) == (5, 4)
    box.put(5)
    box.clear()
    assert box.take(timeout=0.01) is None and box.dropped == 5
    got: list[Any] = []
    reader = threading.Thread(target=lambda: got.append(box.take(timeout=5)))
    reader.start()
    time.sleep(0.05)
    box.put('late')
    reader.join(5)
    assert got == ['late']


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


def test_rates_between_two_tallies() -> None:
    assert rates(None, FrameTally(1.0, 1, 1, 0, 0)) == Rates()
    rate = rates(FrameTally(0.0, 10, 10, 0, 0), FrameTally(2.0, 30, 22, 6, 2, 1, 3))
    assert (rate.input_hz, rate.scored_hz) == (10.0, 6.0)
    assert (rate.dropped, rate.sent, rate.received) == (8, 22, 20)
    assert (rate.skipped, rate.scored, rate.without_joints) == (1, 12, 3)


def test_a_zero_stamp_is_the_receive_time() -> None:
    """The stamp rule: a header stamp that is set is the message's time; a zero (or
    negative) one is unset, and the time it was received stands in."""
    assert message_time(5 * S, 9 * S) == (5 * S, False)
    assert message_time(0, 9 * S) == (9 * S, True)
    assert message_time(-1, 9 * S) == (9 * S, True)


def test_episode_stamps_count_zero_repeated_and_backward_stamps() -> None:
    stamps = EpisodeStamps()
    kinds = [stamps.add(t, unstamped) for t, unstamped in
             [(1 * S, False), (2 * S, False), (2 * S, False), (1 * S, False), (3 * S, False),
              (50 * S, True), (51 * S, True)]]
    assert kinds == ['', '', 'repeated', 'backwards', '', 'zero', 'zero']
    assert (stamps.zero, stamps.repeated, stamps.backwards) == (2, 1, 1)


def _received(accounting: FrameAccounting, stamp_ns: int, now_ns: int) -> Any:
    accounting.receive(object(), stamp_ns, now_ns)
    frame = accounting.take(timeout=1.0)
    assert frame is not None
    return frame


def test_frames_received_skipped_and_scored_are_counted() -> None:
    frames = FrameAccounting()
    frames.activate(0)
    first = _received(frames, 1 * S, 10 * S)
    assert (first.stamp_ns, first.unstamped, first.received_ns) == (1 * S, False, 10 * S)
    assert frames.usable(first) is None
    assert frames.elapsed(first.stamp_ns) == 1              # an episode's first frame
    assert frames.scored(first.stamp_ns, first.unstamped) == (1, '')
    frames.receive(object(), 2 * S, 11 * S)
    frames.receive(object(), 2 * S, 12 * S)               # overwrites the unread one
    dropped = frames.take(timeout=1.0)
    frames.skip('size', 'frame is 4x4 but the memory was built from 8x8 frames')
    later = _received(frames, 5 * S, 14 * S)
    assert frames.usable(later) is None
    # no camera period yet (two stamp gaps): 1 + the dropped and skipped frames between
    assert dropped is not None and frames.elapsed(later.stamp_ns) == 3
    frames.without_joints('slop', 'no joint state within joint_slop_s')
    assert frames.scored(later.stamp_ns, later.unstamped) == (2, '')
    frames.message_lost(2)
    report = frames.report(15 * S)
    counts = report.counts
    assert (report.tally.received, report.tally.scored, report.tally.dropped) == (4, 2, 1)
    assert report.tally.lost == 2 and report.seconds_since_frame == 1.0
    assert (counts.skipped, dict(counts.skip_reasons)) == (1, {'size': 1})
    assert counts.last_skip.startswith('frame is 4x4')
    assert (counts.without_joints, dict(counts.without_joints_reasons)) == (1, {'slop': 1})
    assert frames.silent_s(16 * S) == 2.0  # since the last usable frame


def test_elapsed_frames_follow_the_stamps_once_the_period_is_known() -> None:
    frames = FrameAccounting()
    for i in range(5):  # 10 Hz: the period is measured from the received stamps
        frame = _received(frames, S + i * 100 * MS, S + i * 100 * MS)
        frames.elapsed(frame.stamp_ns)
    frames.receive(object(), S + 800 * MS, S + 800 * MS)  # three frames later by stamp
    assert frames.elapsed(frames.take(timeout=1.0).stamp_ns) == 4
    frames.new_episode()  # a new episode starts counting again
    assert frames.elapsed(_received(frames, S + 900 * MS, S + 900 * MS).stamp_ns) == 1


def test_idle_reset_rule_and_per_episode_stamp_counts() -> None:
    frames = FrameAccounting(idle_reset_s=2.0)
    frames.activate(0)
    unstamped = _received(frames, 0, 10 * S)  # a driver that does not stamp its frames
    assert (unstamped.stamp_ns, unstamped.unstamped) == (10 * S, True)
    assert frames.usable(unstamped) is None
    assert frames.scored(unstamped.stamp_ns, unstamped.unstamped) == (1, 'zero')
    again = _received(frames, 0, 11 * S)
    assert frames.usable(again) is None  # 1 s: the same episode
    assert frames.scored(again.stamp_ns, again.unstamped) == (2, '')  # said once
    late = _received(frames, 5 * S, 14 * S)
    assert frames.usable(late) == 3.0  # 3 s without a usable frame: a new episode
    assert frames.scored(late.stamp_ns, False) == (3, 'backwards')
    report = frames.report(14 * S)
    assert (report.stamps_zero, report.stamps_backwards) == (2, 1)
    frames.new_episode()
    assert frames.report(14 * S).stamps_zero == 0
    assert frames.scored(6 * S, False) == (1, '')


def test_the_silence_counts_from_when_the_node_clock_starts_or_goes_back() -> None:
    """input_timeout_s runs on the node clock: under use_sim_time it reads 0 until the first
    /clock (a bag played with --clock then jumps to its recording's time), and a simulator
    reset sends it back. Neither is silence: it counts from when the clock runs again."""
    frames = FrameAccounting()
    frames.activate(0)  # activated before the first /clock
    assert frames.silent_s(0) == 0.0
    assert frames.silent_s(1000 * S) == 0.0  # the first /clock: no 1000 s of silence
    assert frames.silent_s(1003 * S) == 3.0  # and from then on the camera is silent
    assert frames.usable(_received(frames, 1003 * S, 1003 * S)) is None
    frames.scored(1003 * S, False)  # a frame scored: the silence restarts at its arrival
    assert frames.silent_s(1004 * S) == 1.0
    assert frames.silent_s(10 * S) == 0.0  # the clock went back (a simulator reset)
    assert frames.silent_s(12 * S) == 2.0  # a camera silent since is still caught


def test_seconds_since_frame_counts_from_a_clock_that_went_back() -> None:
    """/diagnostics goes STALE on seconds_since_frame (node clock): after the clock went
    back (a simulator reset) with the camera dead, it counts from the reset, so the camera
    shows stale 2 s later, not once the clock passed its old time."""
    frames = FrameAccounting()
    frames.activate(900 * S)
    frames.receive(object(), 1000 * S, 1000 * S)
    assert frames.report(1001 * S).seconds_since_frame == 1.0
    assert frames.report(10 * S).seconds_since_frame == 0.0  # the clock went back
    assert frames.report(13 * S).seconds_since_frame == 3.0
