"""Inputs unlike the memory's, into the real node over DDS: frames of another kind
of camera, missing or unusable joint states, and a camera that changes its rate."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip('rclpy')

from ros_helpers import NodeProcess, demo_episode, next_domain_id, wait_for  # noqa: E402
from test_ros_monitor import MODULE, MonitorPeer  # noqa: E402

pytestmark = pytest.mark.ros
WARN = '1'


def _node_args(memory_path: Path, *extra: str) -> list[str]:
    return ['--ros-args', '-p', f'memory:={memory_path}', '-r', 'image:=/camera/image_raw',
            '-p', 'heatmap.enabled:=false', *extra]


def _other_kinds(rgb: np.ndarray) -> list[dict]:
    """The frame as a mono, a depth (float and 16-bit) camera would send it."""
    h, w = rgb.shape[:2]
    grey = rgb.mean(axis=2).astype(np.uint8)
    depth = (grey.astype(np.float32) / 255.0)
    return [dict(encoding='mono8', step=w, data=grey.tobytes()),
            dict(encoding='32FC1', step=4 * w, data=depth.tobytes()),
            dict(encoding='16UC1', step=2 * w, data=(depth * 4000).astype('<u2').tobytes())]


def test_frames_of_another_kind_of_camera_are_skipped_never_scored(
        memory_path: Path, demos_dir: Path, tmp_path: Path) -> None:
    """A remap onto a mono or depth camera: every such frame is skipped as 'encoding' with
    the reason, WARN while they come; none is scored, no failure latches. bgr8 is colour
    like the memory's rgb8 and is scored."""
    frames = demo_episode(memory_path, demos_dir)[0]
    domain = next_domain_id()
    with MonitorPeer(domain, memory_path) as peer, \
            NodeProcess(MODULE, _node_args(memory_path), domain, tmp_path) as node:
        assert node.wait_output('monitoring', 90), node.output()
        assert wait_for(lambda: peer.image_pub.get_subscription_count() > 0, 20)
        assert wait_for(lambda: peer.failure and not any(peer.failure), 10)
        time.sleep(0.5)
        stamp = 10**9
        peer.publish(stamp, frames[0])
        assert wait_for(lambda: len(peer.scores) == 1, 30), node.output()
        # 3 s of frames of other kinds, at 10 Hz
        for i in range(30):
            stamp += 10**8
            peer.publish(stamp, frames[0], **_other_kinds(frames[1 + i % 3])[i % 3])
            time.sleep(0.1)
        assert wait_for(lambda: peer.last_diag().get('skipped') == '30', 10), peer.last_diag()
        diag = peer.last_diag()
        assert len(peer.scores) == 1 and diag['scored'] == '1', diag
        assert diag['skip_reasons'] == 'encoding: 30', diag
        assert 'are depth' in diag['last_skip_reason'] and 'colour' in diag['last_skip_reason']
        with peer.lock:
            skipping = [d for d in peer.diagnostics if d['_message'].startswith('skipping')]
        assert skipping and all(d['_level'] == WARN for d in skipping), peer.diagnostics
        assert 'encoding' in skipping[-1]['_message']
        assert not any(peer.failure) and diag['failure_latched'] == 'False'
        # the colour camera again, as bgr8: scored, and the warning about skips is gone
        for i in range(15):
            stamp += 10**8
            bgr = np.ascontiguousarray(frames[2 + i][:, :, ::-1])
            peer.publish(stamp, bgr, encoding='bgr8')
            time.sleep(0.1)
        assert wait_for(lambda: len(peer.scores) == 16, 30), node.output()
        assert wait_for(lambda: not peer.last_diag()['_message'].startswith('skipping'), 5)
        assert not any(s.anomaly for s in peer.scores), [s.score for s in peer.scores]
        assert not any(peer.failure)
        assert 'Traceback' not in node.output()


def test_a_memory_with_joints_run_without_usable_joint_states_warns(
        memory_path: Path, demos_dir: Path, tmp_path: Path) -> None:
    """No joint state publisher: a warning at start-up and WARN on /diagnostics naming it;
    states with no positions (velocities only) and NaN positions count as frames without a
    joint state, each named so; valid states end it."""
    from sensor_msgs.msg import JointState
    from fidel_ros.sim.toy import JOINT_NAMES
    frames, joints = demo_episode(memory_path, demos_dir)
    domain = next_domain_id()
    with MonitorPeer(domain, memory_path) as peer, \
            NodeProcess(MODULE, _node_args(memory_path), domain, tmp_path) as node:
        assert node.wait_output('monitoring', 90), node.output()
        assert node.wait_output('has no publisher after', 10), node.output()
        assert wait_for(lambda: peer.image_pub.get_subscription_count() > 0, 20)
        time.sleep(0.5)
        stamp = 10**9
        for i in range(12):
            stamp += 10**8
            peer.publish(stamp, frames[i % len(frames)])
            time.sleep(0.1)
        assert wait_for(lambda: peer.last_diag().get('without_joints') == '12', 10), \
            peer.last_diag()
        with peer.lock:
            warned = [d for d in peer.diagnostics if 'without a joint state' in d['_message']]
        assert warned and warned[-1]['_level'] == WARN, peer.diagnostics
        assert 'no publisher' in warned[-1]['_message'], warned[-1]
        assert warned[-1]['without_joints_reasons'] == 'none: 12'

        joint_pub = peer.node.create_publisher(JointState, '/joint_states', 10)
        assert wait_for(lambda: joint_pub.get_subscription_count() > 0, 20)
        time.sleep(0.5)

        def frame(i: int, positions: np.ndarray) -> None:
            nonlocal stamp
            stamp += 10**8
            msg = JointState(name=list(JOINT_NAMES), position=[float(x) for x in positions],
                             velocity=[0.0] * len(JOINT_NAMES))
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
            joint_pub.publish(msg)
            time.sleep(0.01)
            peer.publish(stamp, frames[i % len(frames)])
            time.sleep(0.1)

        for i in range(6):  # a driver that publishes velocities only
            frame(i, np.zeros(0))
        assert wait_for(lambda: peer.last_diag().get('without_joints') == '18', 10), \
            peer.last_diag()
        assert peer.last_diag()['without_joints_reasons'] == 'none: 18'
        assert 'no joint state with positions received' in peer.last_diag()['_message']
        for i in range(12):
            frame(i, np.full_like(joints[i % len(joints)], np.nan))
        assert wait_for(lambda: 'nan: 12' in peer.last_diag().get('without_joints_reasons', ''),
                        10), peer.last_diag()
        assert peer.last_diag()['without_joints'] == '30'
        with peer.lock:
            warned = [d for d in peer.diagnostics if 'NaN' in d['_message']]
        assert warned and warned[-1]['_level'] == WARN, peer.diagnostics
        with peer.lock:
            scored = list(peer.scores)
        assert len(scored) == 30 and all(np.isnan(s.joint_score) for s in scored)
        # usable joint states: the warning ends
        for i in range(15):
            frame(i, joints[i % len(joints)])
        assert wait_for(lambda: len(peer.scores) == 45, 20), node.output()
        assert wait_for(lambda: 'joint state' not in peer.last_diag()['_message'], 5), \
            peer.last_diag()
        assert peer.last_diag()['without_joints'] == '30'
        assert 'Traceback' not in node.output()


def test_a_slower_paused_or_restamped_camera_is_not_frames_lost(
        memory_path: Path, demos_dir: Path, tmp_path: Path) -> None:
    """Real frames at 10 Hz, then 1 Hz, then 10 Hz, a pause, a backwards stamp, and last a
    real gap of 3 frames in a steady stream: every frame published is received and scored,
    so the node never says it cannot keep up; only the real gap counts as lost by stamp."""
    frames, joints = demo_episode(memory_path, demos_dir)
    domain = next_domain_id()
    with MonitorPeer(domain, memory_path) as peer, \
            NodeProcess(MODULE, _node_args(memory_path), domain, tmp_path) as node:
        assert node.wait_output('monitoring', 90), node.output()
        assert wait_for(lambda: peer.image_pub.get_subscription_count() > 0, 20)
        time.sleep(0.5)
        sent = 0

        def run(start_ns: int, period_ns: int, n: int, wall_s: float) -> int:
            nonlocal sent
            for i in range(n):
                peer.publish(start_ns + i * period_ns, frames[sent % len(frames)])
                sent += 1
                time.sleep(wall_s)
            return start_ns + (n - 1) * period_ns

        last = run(10**9, 10**8, 20, 0.1)                    # 10 Hz
        last = run(last + 10**9, 10**9, 6, 1.0)              # 1 Hz
        last = run(last + 10**8, 10**8, 10, 0.1)             # 10 Hz again
        time.sleep(1.5)                                       # a pause
        last = run(last + 2 * 10**9, 10**8, 10, 0.1)
        last = run(10**9, 10**8, 15, 0.1)                    # a new time base
        run(last + 4 * 10**8, 10**8, 5, 0.1)                 # 3 frames missing
        assert wait_for(lambda: peer.last_diag().get('scored') == str(sent), 20), \
            peer.last_diag()
        time.sleep(1.2)
        diag = peer.last_diag()
        assert diag['received'] == str(sent) and diag['dropped'] == '0', diag
        assert diag['lost_before_node'] == '0', diag
        with peer.lock:
            messages = [d['_message'] for d in peer.diagnostics]
        assert not any(m.startswith('cannot keep up') for m in messages), messages
        assert diag['lost_by_stamp'] == '3', diag
        assert diag['camera_new_periods'] == '1' and diag['camera_pauses'] == '1', diag
        assert diag['camera_new_time_bases'] == '1', diag
        assert 'Traceback' not in node.output()


def test_stamps_that_repeat_go_backwards_or_are_zero_are_counted_per_episode(
        memory_path: Path, demos_dir: Path, tmp_path: Path) -> None:
    """The stamp rule over DDS: every such frame is scored and counted for its episode on
    /diagnostics; a zero stamp is the time the frame was received (so the alignment is told
    the time between two unstamped frames), for joint states too, which pair with their
    frames by it; a ~/reset starts the counts again."""
    from sensor_msgs.msg import JointState
    from std_srvs.srv import Trigger
    from fidel_ros.sim.toy import JOINT_NAMES
    frames, joints = demo_episode(memory_path, demos_dir)
    domain = next_domain_id()
    args = _node_args(memory_path, '-p', 'joint_slop_s:=0.5')
    with MonitorPeer(domain, memory_path) as peer, \
            NodeProcess(MODULE, args, domain, tmp_path) as node:
        joint_pub = peer.node.create_publisher(JointState, '/joint_states', 10)
        assert node.wait_output('monitoring', 90), node.output()
        assert wait_for(lambda: peer.matched(('input', 'joint')), 30), \
            (peer.last_diag(), node.output())
        sent = 0

        def send(stamp_ns: int) -> None:
            """A frame and its joint state (same stamp, just before it), once the previous
            frame is scored (the node keeps only the newest)."""
            nonlocal sent
            state = JointState(name=list(JOINT_NAMES),
                               position=[float(x) for x in joints[sent % len(joints)]])
            state.header.stamp.sec, state.header.stamp.nanosec = divmod(stamp_ns, 10**9)
            joint_pub.publish(state)
            time.sleep(0.02)
            peer.publish(stamp_ns, frames[sent % len(frames)])
            sent += 1
            assert wait_for(lambda: len(peer.scores) == sent, 30), node.output()

        for stamp in (10**9, 11 * 10**8, 11 * 10**8, 10**9, 0, 0):
            send(stamp)
        keys = ('stamps_zero', 'stamps_repeated', 'stamps_backwards')
        assert wait_for(lambda: peer.last_diag().get('scored') == '6', 10), peer.last_diag()
        diag = peer.last_diag()
        assert [diag[k] for k in keys] == ['2', '1', '1'], diag
        assert diag['without_joints'] == '0', diag
        with peer.lock:
            scores = list(peer.scores)
        # the output keeps the camera's header; the time between the two unstamped frames
        # is the time between their arrivals
        assert [s.header.stamp.sec for s in scores[4:]] == [0, 0]
        assert 0 < scores[5].elapsed_s < 30, scores[5].elapsed_s
        assert all(np.isfinite(s.joint_score) for s in scores), [s.joint_score for s in scores]
        assert 'zero header stamp' in node.output()

        assert peer.call(Trigger, '/fidel/reset', Trigger.Request()).success
        for stamp in (5 * 10**9, 0):
            send(stamp)
        assert wait_for(lambda: peer.last_diag().get('scored') == '8', 10), peer.last_diag()
        assert [peer.last_diag()[k] for k in keys] == ['1', '0', '0'], peer.last_diag()
        assert 'Traceback' not in node.output()


def test_sim_time_that_starts_late_or_goes_back_is_no_input_silence(
        memory_path: Path, demos_dir: Path, tmp_path: Path) -> None:
    """use_sim_time with the monitor started before /clock (its clock reads 0, then a bag
    played with --clock jumps it to the recording's time): frames flowing are no silence,
    no failure latches; when the clock goes back (a simulator reset) and the camera stops,
    input_timeout_s still latches, counted from the reset."""
    from rosgraph_msgs.msg import Clock
    frames = demo_episode(memory_path, demos_dir)[0]
    domain = next_domain_id()
    args = _node_args(memory_path, '-p', 'use_sim_time:=true', '-p', 'input_timeout_s:=2.0')
    with MonitorPeer(domain, memory_path) as peer, \
            NodeProcess(MODULE, args, domain, tmp_path) as node:
        clock = peer.node.create_publisher(Clock, '/clock', 10)
        assert node.wait_output('monitoring', 90), node.output()
        assert wait_for(peer.matched, 30), (peer.last_diag(), node.output())
        assert wait_for(lambda: clock.get_subscription_count() > 0, 20)
        now = 1000 * 10**9

        def run(n: int, camera: bool = True) -> None:
            nonlocal now
            for i in range(n):
                now += 10**8
                tick = Clock()
                tick.clock.sec, tick.clock.nanosec = divmod(now, 10**9)
                clock.publish(tick)
                if camera:
                    peer.publish(now, frames[i % len(frames)])
                time.sleep(0.1)

        run(10, camera=False)  # the clock runs a second before the camera's first frame
        run(15)
        assert wait_for(lambda: int(peer.last_diag().get('scored', '0')) >= 10, 20), \
            peer.last_diag()
        assert not any(peer.failure), (peer.last_diag(), node.output())
        now = 10 * 10**9  # the clock goes back, and the camera stops with it
        run(40, camera=False)  # 4 s of sim time without a frame
        assert wait_for(lambda: peer.last_diag().get('failure_latched') == 'True', 10), \
            peer.last_diag()
        reason = peer.last_diag()['stop_reason']
        assert 'no usable frame' in reason and 'for 1000' not in reason, reason
        # and /diagnostics says the camera is stale, counted from the reset too
        assert wait_for(lambda: peer.last_diag().get('_level') == '3', 10), peer.last_diag()
        assert 0 < float(peer.last_diag()['seconds_since_frame']) < 100, peer.last_diag()
        assert 'Traceback' not in node.output()
