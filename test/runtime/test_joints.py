"""Joint pairing: the state nearest in stamp within the slop, by name, waiting for a late one."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from fidel_ros.runtime.joints import HORIZON_S, JointPairing, MAX_FUTILE_WAITS, order_joints

MS = 1_000_000
NAMES = ('a', 'b')


def test_nearest_within_the_slop_in_the_memory_order() -> None:
    pairing = JointPairing(0.05, ['b', 'a'], 2)
    pairing.add(1000 * MS, np.array([1.0, 2.0]), NAMES)
    pairing.add(1100 * MS, np.array([3.0, 4.0]), NAMES)
    assert pairing.pair(1040 * MS).positions.tolist() == [2.0, 1.0]
    assert pairing.pair(1060 * MS).positions.tolist() == [4.0, 3.0]
    late = pairing.pair(1300 * MS)
    assert late.positions is None and 'joint_slop_s (0.05 s)' in late.reason


def test_a_repeated_stamp_pairs_with_the_newest_state_and_a_tie_with_the_earlier() -> None:
    """A driver that repeats a stamp: the state received last with it is the frame's; a
    frame halfway between two states takes the earlier one, as the bag reader does."""
    pairing = JointPairing(0.05, None, 2)
    pairing.add(1000 * MS, np.array([1.0, 1.0]), NAMES)
    pairing.add(1000 * MS, np.array([2.0, 2.0]), NAMES)
    pairing.add(1020 * MS, np.array([3.0, 3.0]), NAMES)
    assert pairing.pair(1000 * MS).positions.tolist() == [2.0, 2.0]
    assert pairing.pair(1010 * MS).positions.tolist() == [2.0, 2.0]


class WaitClock:
    """The pairing's clock: the real one, counting the calls (a pair() that waits reads it,
    one that does not never does) and saying when the first wait begins."""

    def __init__(self) -> None:
        self.calls = 0
        self.waiting = threading.Event()

    def __call__(self) -> float:
        self.calls += 1
        self.waiting.set()
        return time.monotonic()


def _add_once_waiting(pairing: JointPairing, clock: WaitClock, stamp_ns: int,
                      positions: np.ndarray) -> threading.Thread:
    """Add a state as soon as ``pair`` waits for one: after its frame, however late the
    thread runs (no sleep to race with)."""
    def add() -> None:
        assert clock.waiting.wait(10)
        pairing.add(stamp_ns, positions, NAMES)
    thread = threading.Thread(target=add, daemon=True)
    thread.start()
    return thread


def test_a_state_arriving_after_its_frame_is_waited_for() -> None:
    """The first frame of an episode, its state sent after it: paired, not lost. The slop
    (10 s) is the longest wait; the state wakes the wait long before it ends."""
    clock = WaitClock()
    pairing = JointPairing(10.0, None, 2, clock=clock)
    adder = _add_once_waiting(pairing, clock, 5000 * MS, np.array([1.0, 2.0]))
    started = time.monotonic()
    paired = pairing.pair(5000 * MS)
    assert paired.positions is not None and paired.positions.tolist() == [1.0, 2.0]
    assert time.monotonic() - started < 5.0   # woken by the state, not by the deadline
    adder.join(5)


def test_after_a_pause_the_first_frame_still_waits_for_its_state() -> None:
    clock = WaitClock()
    pairing = JointPairing(10.0, None, 2, clock=clock)
    pairing.add(1000 * MS, np.array([0.0, 0.0]))
    assert pairing.pair(1000 * MS).positions is not None
    assert clock.calls == 0   # its state was there: no wait
    # the joint stream stopped for 1.5 s (between two recordings) and resumes with the frame:
    # the frame waits for its own state, not the one of before the pause (within the slop)
    adder = _add_once_waiting(pairing, clock, 2500 * MS, np.array([5.0, 6.0]))
    assert pairing.pair(2500 * MS).positions.tolist() == [5.0, 6.0]
    adder.join(5)


def test_no_wait_without_publisher_and_no_endless_waits_for_a_silent_one() -> None:
    """Whether pair() waited, by whether it read the clock (not by how long it took)."""
    clock = WaitClock()
    silent = JointPairing(0.1, None, 2, publishers=lambda: 0, clock=clock)
    assert silent.pair(1000 * MS).positions is None
    assert clock.calls == 0
    clock = WaitClock()
    quiet = JointPairing(0.05, None, 2, clock=clock)   # a publisher that never publishes
    waits = []
    for i in range(MAX_FUTILE_WAITS + 2):
        before, started = clock.calls, time.monotonic()
        assert quiet.pair((1000 + 100 * i) * MS).positions is None
        waits.append((clock.calls > before, time.monotonic() - started))
    assert all(waited and took >= 0.04 for waited, took in waits[:MAX_FUTILE_WAITS]), waits
    assert not any(waited for waited, _ in waits[MAX_FUTILE_WAITS:]), waits
    quiet.new_episode()                    # a new episode waits again
    before, started = clock.calls, time.monotonic()
    quiet.pair(9000 * MS)
    assert clock.calls > before and time.monotonic() - started >= 0.04


def test_a_new_time_base_forgets_the_old_states() -> None:
    pairing = JointPairing(0.05, None, 2, publishers=lambda: 0)
    pairing.add(100_000 * MS, np.array([9.0, 9.0]))
    restart = 100_000 * MS - int((HORIZON_S + 1) * 1e9)
    pairing.add(restart, np.array([1.0, 1.0]))
    assert pairing.pair(100_000 * MS).positions is None
    assert pairing.pair(restart).positions.tolist() == [1.0, 1.0]


def test_a_new_episode_does_not_pair_with_the_previous_episodes_states() -> None:
    """A recording played again after a reset repeats the previous episode's stamps: its
    frames pair with their own states, as replay pairs them, never with the old ones."""
    clock = WaitClock()
    pairing = JointPairing(10.0, None, 2, clock=clock)
    for k in range(10):  # the previous episode: 1 s of states from 1000 ms on
        pairing.add((1000 + 100 * k) * MS, np.array([9.0, float(k)]))
    pairing.new_episode()
    # the new episode's first frame (stamp 1000 ms again) comes before its state: it waits
    # for that state rather than take the old one of the same stamp
    adder = _add_once_waiting(pairing, clock, 1000 * MS, np.array([1.0, 0.0]))
    assert pairing.pair(1000 * MS).positions.tolist() == [1.0, 0.0]
    adder.join(5)


def test_a_new_episode_keeps_the_states_received_after_it_began() -> None:
    pairing = JointPairing(0.05, None, 2, publishers=lambda: 0)
    pairing.add(1000 * MS, np.array([9.0, 9.0]))
    began = time.monotonic()
    time.sleep(0.01)  # the previous episode's state was received before, the new one after
    pairing.add(1000 * MS, np.array([1.0, 1.0]))
    pairing.new_episode(received_before=began)
    assert pairing.pair(1000 * MS).positions.tolist() == [1.0, 1.0]


def test_nan_positions_and_missing_names_are_not_a_joint_state() -> None:
    pairing = JointPairing(0.05, ['a', 'b'], 2, publishers=lambda: 0)
    pairing.add(1000 * MS, np.array([np.nan, 1.0]), NAMES)
    nan = pairing.pair(1000 * MS)
    assert nan.positions is None and 'NaN' in nan.reason
    lacking = JointPairing(0.05, ['a', 'b'], 2, publishers=lambda: 0)
    lacking.add(2000 * MS, np.array([1.0, 2.0]), ('a', 'c'))
    missing = lacking.pair(2000 * MS)
    assert missing.positions is None and "lacks joints ['b']" in missing.reason


def test_order_joints() -> None:
    assert order_joints(np.array([1.0, 2.0]), ('b', 'a'), ['a', 'b'], 2).tolist() == [2, 1]
    assert order_joints(np.array([1.0, 2.0]), (), ['a', 'b'], 2).tolist() == [1, 2]
    with pytest.raises(ValueError, match="lacks joints \\['c'\\]"):
        order_joints(np.array([1.0, 2.0]), ('b', 'a'), ['a', 'c'], 2)
    with pytest.raises(ValueError, match='3 positions, the memory 2'):
        order_joints(np.array([1.0, 2.0, 3.0]), (), None, 2)
    # a joint of the memory named twice (a driver's bug): neither position is taken
    with pytest.raises(ValueError, match="names joints \\['a'\\] more than once"):
        order_joints(np.array([1.0, 2.0, 3.0]), ('a', 'b', 'a'), ['a', 'b'], 2)
    # a joint the memory does not watch named twice is no matter
    assert order_joints(np.array([1.0, 2.0, 3.0, 4.0]), ('a', 'x', 'b', 'x'), ['a', 'b'],
                        2).tolist() == [1, 3]


def test_why_a_frame_has_no_joint_state_is_named_and_kinded() -> None:
    """The reasons the node counts and WARNs with: none received (no publisher),
    none within the slop (how far the nearest is), missing names, NaN positions."""
    from fidel_ros.runtime.joints import finite_joints
    silent = JointPairing(0.05, ['a', 'b'], 2, publishers=lambda: 0)
    none = silent.pair(1000 * MS)
    assert (none.positions, none.kind) == (None, 'none') and 'no publisher' in none.reason
    pairing = JointPairing(0.05, ['a', 'b'], 2, publishers=lambda: 0)
    pairing.add(1000 * MS, np.array([1.0, np.nan]), NAMES)
    nan = pairing.pair(1000 * MS)
    assert nan.kind == 'nan' and 'NaN' in nan.reason and 'joints b' in nan.reason
    far = pairing.pair(1200 * MS)
    assert far.kind == 'slop' and 'nearest 0.2 s away)' in far.reason
    # a camera on sim time, the joint driver on the wall clock: said so
    apart = pairing.pair(1000 * MS + 1_700_000_000 * 10**9)
    assert apart.kind == 'slop' and 'stamped by two clocks' in apart.reason
    lacking = JointPairing(0.05, ['a', 'b'], 2, publishers=lambda: 0)
    lacking.add(1300 * MS, np.array([1.0]), ('a',))
    assert lacking.pair(1300 * MS).kind == 'names'
    # b's state a source of its own, stamped 0.3 s before: b is named as the one too far
    pairing.add(1300 * MS, np.array([1.0]), ('a',))
    stale = pairing.pair(1300 * MS)
    assert stale.kind == 'slop' and 'for joints b (nearest 0.3 s away)' in stale.reason
    pairing.add(1400 * MS, np.array([1.0, 2.0, 3.0]), ('a', 'b', 'a'))
    twice = pairing.pair(1400 * MS)
    assert twice.kind == 'names' and 'more than once' in twice.reason
    assert finite_joints(np.array([0.5, 1.0])).positions.tolist() == [0.5, 1.0]
    assert finite_joints(None).kind == 'none'
    assert finite_joints(np.array([np.inf, 0.0]), ['x', 'y']).reason.endswith('(joints x)')


def test_states_without_positions_are_counted_and_named_as_the_reason() -> None:
    """A driver that publishes velocities only: its states are no joint state, and a frame
    says so instead of 'no joint state received'."""
    pairing = JointPairing(0.05, ['b', 'a'], 2, publishers=lambda: 1)
    for k in range(3):
        pairing.add((1000 + 10 * k) * MS, np.zeros(0), NAMES)
    missing = pairing.pair(1010 * MS, running=lambda: False)
    assert missing.positions is None and missing.kind == 'none'
    assert 'no joint state with positions received (3 without' in missing.reason
    pairing.add(1020 * MS, np.array([1.0, 2.0]), NAMES)
    assert pairing.pair(1020 * MS).positions.tolist() == [2.0, 1.0]


ARM, GRIPPER = ('j1', 'j2'), ('finger',)
MEMORY = ['j1', 'j2', 'finger']


def test_an_arm_and_a_gripper_publishing_apart_are_one_joint_state() -> None:
    """Two publishers on one topic, each naming its own joints (an arm's driver and a
    gripper's): each joint of the memory takes the nearest state naming it; the merged
    state is within the slop only when every joint's is, and says which is not."""
    from fidel_ros.runtime.joints import merge_nearest, pair_nearest
    pairing = JointPairing(0.05, MEMORY, 3, publishers=lambda: 0)
    for k in range(5):   # arm at 100 Hz, gripper at 50 Hz, 3 ms behind
        pairing.add((1000 + 10 * k) * MS, np.array([k, 10.0 + k]), ARM)
        if k % 2 == 0:
            pairing.add((1003 + 10 * k) * MS, np.array([100.0 + k]), GRIPPER)
    paired = pairing.pair(1020 * MS)
    assert paired.positions.tolist() == [2.0, 12.0, 102.0]
    assert pairing.pair(1031 * MS).positions.tolist() == [3.0, 13.0, 102.0]
    # a frame at 1091: the gripper's 1043 is 48 ms away, within the slop, the arm's 1040
    # 51 ms: the arm's joints are named as too far
    far = pairing.pair(1091 * MS, running=lambda: False)
    assert far.kind == 'slop' and 'for joints j1, j2 (nearest 0.051 s away)' in far.reason
    # the rule itself, as replay applies it to a bag's nearest state of each source
    arm = (1000 * MS, np.array([1.0, 2.0]), ARM)
    gripper = (1040 * MS, np.array([3.0]), GRIPPER)
    merged = merge_nearest(1010 * MS, [arm, gripper], None)
    assert merged[0] == 1040 * MS and merged[2] == ARM + GRIPPER
    assert merged[1].tolist() == [1.0, 2.0, 3.0]
    assert pair_nearest(1010 * MS, [arm, gripper], 0.05, MEMORY, 3).positions.tolist() == \
        [1.0, 2.0, 3.0]
    slop = pair_nearest(1010 * MS, [arm, gripper], 0.02, MEMORY, 3)
    assert slop.kind == 'slop' and 'for joints finger (nearest 0.03 s away)' in slop.reason
    # a state that names every joint: the nearest of the sources naming each joint
    full = (1012 * MS, np.array([7.0, 8.0, 9.0]), ('finger', 'j1', 'j2'))
    assert merge_nearest(1010 * MS, [arm, full, gripper], MEMORY)[1].tolist() == [8, 9, 7]
    # one source: its state as received, whatever it names
    assert merge_nearest(1010 * MS, [arm], MEMORY) is arm
    assert merge_nearest(1010 * MS, [], MEMORY) is None
    twice = (1012 * MS, np.array([7.0, 8.0]), ('finger', 'finger'))
    assert pair_nearest(1010 * MS, [arm, twice], 0.05, MEMORY, 3).kind == 'names'


def test_a_frame_waits_for_every_source_of_the_memorys_joints() -> None:
    """The arm's state for a frame has come, the gripper's not yet: the frame waits for it
    (up to the slop), and a source of joints the memory does not watch is not waited for."""
    clock = WaitClock()
    pairing = JointPairing(10.0, MEMORY, 3, clock=clock)
    pairing.add(1000 * MS, np.array([0.0, 0.0]), ARM)
    pairing.add(1000 * MS, np.array([0.0]), GRIPPER)
    pairing.add(1000 * MS, np.array([5.0]), ('head_pan',))   # not the memory's
    pairing.add(2000 * MS, np.array([1.0, 1.0]), ARM)
    adder = threading.Thread(target=lambda: (clock.waiting.wait(10), pairing.add(
        2001 * MS, np.array([2.0]), GRIPPER)), daemon=True)
    adder.start()
    started = time.monotonic()
    paired = pairing.pair(2000 * MS)
    assert paired.positions is not None and paired.positions.tolist() == [1.0, 1.0, 2.0]
    assert time.monotonic() - started < 5.0   # woken by the gripper's state
    adder.join(5)


def test_a_slower_driver_of_joints_another_has_sent_is_not_waited_for() -> None:
    """A second publisher of the same joints at 1 Hz (a GUI left running): the frame whose
    joints the 100 Hz driver has sent does not wait a slop for it."""
    clock = WaitClock()
    pairing = JointPairing(10.0, MEMORY, 3, clock=clock)
    pairing.add(900 * MS, np.array([9.0, 9.0, 9.0]), ('finger', 'j1', 'j2'))
    pairing.add(1000 * MS, np.array([1.0, 2.0]), ARM)
    pairing.add(1000 * MS, np.array([3.0]), GRIPPER)
    paired = pairing.pair(1000 * MS)
    assert clock.calls == 0 and paired.positions.tolist() == [1.0, 2.0, 3.0]


def test_a_source_silent_for_the_horizon_is_forgotten() -> None:
    """A gripper driver that stops: after HORIZON_S its old states are gone, frames are
    named as lacking its joints, and nothing waits for it."""
    clock = WaitClock()
    pairing = JointPairing(10.0, MEMORY, 3, publishers=lambda: 1, clock=clock)
    pairing.add(1000 * MS, np.array([0.0]), GRIPPER)
    later = 1000 * MS + int((HORIZON_S + 0.5) * 1e9)
    pairing.add(later, np.array([1.0, 1.0]), ARM)
    started = time.monotonic()
    lacking = pairing.pair(later)
    assert time.monotonic() - started < 5.0 and clock.calls == 0   # no wait
    assert lacking.kind == 'names' and "lacks joints ['finger']" in lacking.reason


def test_joints_two_drivers_publish_are_named() -> None:
    """An arm and a gripper apart share no joint; a joint_state_publisher left running
    beside them shares every one it names; the same driver naming its joints in another
    order is one driver."""
    pairing = JointPairing(0.05, MEMORY, 3, publishers=lambda: 0)
    pairing.add(1000 * MS, np.array([1.0, 2.0]), ARM)
    pairing.add(1000 * MS, np.array([3.0]), GRIPPER)
    pairing.add(1010 * MS, np.array([2.0, 1.0]), ARM[::-1])
    assert pairing.shared_joints() == []
    pairing.add(1020 * MS, np.array([0.0, 0.0, 0.0, 0.0]), ('j1', 'j2', 'finger', 'head'))
    assert pairing.shared_joints() == MEMORY   # in the memory's order, its joints only
