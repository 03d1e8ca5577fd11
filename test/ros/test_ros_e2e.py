"""End to end: play -> monitor -> stop bridge -> a robot's stop service, all real processes."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip('rclpy')

from ros_helpers import (NodeProcess, RosPeer, anomalous_episode, next_domain_id,  # noqa: E402
                         wait_for, write_bag)

pytestmark = pytest.mark.ros
PERIOD_NS = 100_000_000  # 10 Hz
GRIPPER_TOPIC = '/gripper/joint_states'
START_NS = 1_000_000_000


@pytest.fixture(scope='module')
def episode(memory_path: Path, demos_dir: Path, tmp_path_factory: pytest.TempPathFactory
            ) -> tuple[Path, list[np.ndarray], int]:
    frames, joints, onset = anomalous_episode(memory_path, demos_dir)
    bag = write_bag(tmp_path_factory.mktemp('e2e') / 'anomalous', frames, PERIOD_NS, START_NS,
                    joints=joints, frame_id='cam')
    return bag, frames, onset


def _stamp(msg: Any) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


class Robot(RosPeer):
    """Offers /robot/stop; records scores, failure flags, events and diagnostics."""

    def __init__(self, domain: int, memory: Path) -> None:
        super().__init__(domain, 'robot')
        self.memory = str(memory)  # tells our monitor's diagnostics from any other's
        from diagnostic_msgs.msg import DiagnosticArray
        from fidel_msgs.msg import AnomalyScore, FailureEvent
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from std_msgs.msg import Bool
        from std_srvs.srv import Trigger
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.scores: list[tuple[float, Any]] = []
        self.failure: list[tuple[float, bool]] = []
        self.events: list[tuple[float, Any]] = []
        self.stops: list[float] = []
        self.diag: dict[str, str] = {}
        self.diag_messages: list[tuple[int, str]] = []  # (level, message)
        self.node.create_service(Trigger, '/robot/stop', self._on_stop)
        self._outputs = [
            self.node.create_subscription(AnomalyScore, '/fidel/score', self._keep(self.scores),
                                          1000),
            self.node.create_subscription(FailureEvent, '/fidel/events', self._keep(self.events),
                                          10)]
        self.node.create_subscription(
            Bool, '/fidel/failure', lambda m: self._keep(self.failure)(m.data), latched)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 10)
        from sensor_msgs.msg import Image, JointState
        self.image_pub = self.node.create_publisher(Image, '/camera/image_raw', 10)
        self.joint_pub = self.node.create_publisher(JointState, '/joint_states', 10)
        # a gripper's driver of its own on the same topic, or on one of its own (send's
        # ``gripper_apart_ns`` and ``gripper_topic``)
        self.gripper_pub = self.node.create_publisher(JointState, '/joint_states', 10)
        self.gripper_topic_pub = self.node.create_publisher(JointState, GRIPPER_TOPIC, 10)

    def _keep(self, store: list) -> Any:
        def keep(msg: Any) -> None:
            with self.lock:
                store.append((time.monotonic(), msg))
        return keep

    def _on_stop(self, request: Any, response: Any) -> Any:
        with self.lock:
            self.stops.append(time.monotonic())
        response.success, response.message = True, 'stopped'
        return response

    def _on_diag(self, msg: Any) -> None:
        for status in msg.status:
            if status.name == '/fidel: monitor' and status.hardware_id == self.memory:
                with self.lock:
                    self.diag = {kv.key: kv.value for kv in status.values}
                    self.diag_messages.append((ord(status.level), status.message))

    def matched(self) -> bool:
        """The monitor's outputs reach us: its diagnostics and heartbeat came, and our score
        and event subscriptions see its publishers (a score published before they do is
        lost: the publishers are volatile)."""
        with self.lock:
            heard = bool(self.diag) and bool(self.failure)
        return heard and all(sub.get_publisher_count() > 0 for sub in self._outputs)

    def hears_us(self) -> bool:
        """The monitor's image and joint subscriptions see our publishers (its diagnostics
        say so): a frame we send before that is lost (best effort)."""
        with self.lock:
            diag = dict(self.diag)
        return all(int(diag.get(f'{name}_publishers', '0')) > 0 for name in ('input', 'joint'))

    def send(self, stamp_ns: int, rgb: np.ndarray, joints: np.ndarray | None,
             gripper_apart_ns: int | None = None, gripper_topic: bool = False) -> None:
        """One camera frame, its joint state (same stamp) just before it, as the bag has
        them; with ``gripper_apart_ns`` the last joint (the gripper's) is published apart,
        by a publisher of its own (on GRIPPER_TOPIC with ``gripper_topic``), stamped that
        much after the frame."""
        from sensor_msgs.msg import Image, JointState
        from fidel_ros.sim.toy import JOINT_NAMES
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        if joints is not None:
            values = [float(v) for v in joints]
            arm = len(values) - (gripper_apart_ns is not None)
            state = JointState(name=list(JOINT_NAMES)[:arm], position=values[:arm])
            state.header.stamp.sec, state.header.stamp.nanosec = sec, nanosec
            self.joint_pub.publish(state)
            if gripper_apart_ns is not None:
                gripper = JointState(name=list(JOINT_NAMES)[arm:], position=values[arm:])
                gripper.header.stamp.sec, gripper.header.stamp.nanosec = divmod(
                    stamp_ns + gripper_apart_ns, 1_000_000_000)
                (self.gripper_topic_pub if gripper_topic else self.gripper_pub).publish(gripper)
        msg = Image(encoding='rgb8', height=rgb.shape[0], width=rgb.shape[1],
                    step=rgb.shape[1] * 3, data=rgb.tobytes())
        msg.header.frame_id = 'cam'
        msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
        self.image_pub.publish(msg)

    def latest_failure(self) -> bool | None:
        with self.lock:
            return self.failure[-1][1] if self.failure else None

    def reset_monitor(self) -> Any:
        from std_srvs.srv import Trigger
        return self.call(Trigger, '/fidel/reset', Trigger.Request())


def _monitor(domain: int, tmp_path: Path, memory: Path, *params: str) -> NodeProcess:
    args = ['--ros-args', '-p', f'memory:={memory}', '-r', 'image:=/camera/image_raw',
            *[x for p in params for x in ('-p', p)]]
    return NodeProcess('fidel_ros.ros.monitor', args, domain, tmp_path)


def _play(domain: int, tmp_path: Path, bag: Path, *extra: str, subscribers: int = 1
          ) -> NodeProcess:
    return NodeProcess('fidel_ros.ros.play', [str(bag), '--wait-for-subscribers',
                                              str(subscribers), '--wait-timeout', '30',
                                              *extra], domain, tmp_path)


def _heard(robot: Robot) -> tuple[int, int]:
    """The publishers the monitor's image and joint subscriptions are matched with, as its
    /diagnostics last said."""
    with robot.lock:
        return (int(robot.diag.get('input_publishers', 0)),
                int(robot.diag.get('joint_publishers', 0)))


def _play_once_heard(robot: Robot, domain: int, tmp_path: Path, bag: Path) -> None:
    """Play ``bag`` at its recorded rate once the monitor's subscriptions are matched with
    the player's publishers, then wait until it exits and the monitor no longer counts it.

    A frame published before the monitor's side of the match exists is lost (best effort),
    and at the start of a stream no later frame reveals it. So the player waits for two
    subscribers per topic: the monitor, and one the robot adds once the monitor's
    /diagnostics count the player among their publishers."""
    from sensor_msgs.msg import Image, JointState
    before = _heard(robot)
    player = _play(domain, tmp_path, bag, '--rate', '1', subscribers=2)
    assert wait_for(lambda: all(now > was for now, was in zip(_heard(robot), before)), 60), \
        (robot.diag, player.output())
    seconds = [robot.node.create_subscription(kind, topic, lambda msg: None, 10) for kind, topic
               in ((Image, '/camera/image_raw'), (JointState, '/joint_states'))]
    try:
        assert player.wait(120) == 0, player.output()
    finally:
        for subscription in seconds:
            robot.node.destroy_subscription(subscription)
    assert wait_for(lambda: _heard(robot) == before, 30), robot.diag


def _accounted(robot: Robot) -> bool:
    """Every received frame is accounted for: scored, dropped or skipped."""
    d = robot.diag
    return bool(d) and int(d['received']) > 0 and \
        int(d['scored']) + int(d['dropped']) + int(d['skipped']) == int(d['received'])


def _settled(robot: Robot, last_ns: int) -> bool:
    """The last frame is scored (only the newest is kept: it always is) and every received
    frame is accounted for."""
    with robot.lock:
        last = _stamp(robot.scores[-1][1]) if robot.scores else None
    return last == last_ns and _accounted(robot)


def test_anomalous_episode_stops_the_robot_once(memory_path: Path, episode: Any,
                                                tmp_path: Path) -> None:
    bag, frames, onset = episode
    onset_ns = START_NS + onset * PERIOD_NS
    domain = next_domain_id()
    with Robot(domain, memory_path) as robot, \
            _monitor(domain, tmp_path, memory_path, 'vlm.backend:=none') as monitor, \
            NodeProcess('fidel_ros.ros.stop_bridge', ['--ros-args', '-p',
                        'stop_service:=/robot/stop'], domain, tmp_path) as bridge:
        assert monitor.wait_output('monitoring', 90), monitor.output()
        assert bridge.wait_output('watching', 30), bridge.output()
        assert wait_for(lambda: robot.latest_failure() is False, 20)
        assert wait_for(robot.matched, 30), monitor.output()
        player = _play(domain, tmp_path, bag)
        assert player.wait(120) == 0, player.output()
        last_ns = START_NS + (len(frames) - 1) * PERIOD_NS
        assert wait_for(lambda: _settled(robot, last_ns), 30), (robot.diag, monitor.output())
        assert wait_for(lambda: len(robot.stops) == 1, 20), bridge.output()
        time.sleep(1.5)
        assert len(robot.stops) == 1, 'the stop service must be called exactly once'
        diag = dict(robot.diag)

        with robot.lock:
            scores = [m for _, m in robot.scores]
            events = [m for _, m in robot.events]
        stamps = [_stamp(m) for m in scores]
        assert stamps == sorted(stamps) and all(m.header.frame_id == 'cam' for m in scores)
        # How many of the 10 Hz frames the node keeps up with is a matter of speed (the
        # scores are the newest frames it had); every one it scored was published.
        assert len(scores) == int(diag['scored'])
        # the bag's joint states reach the pipeline (the memory has joint statistics)
        assert sum(np.isfinite(m.joint_score) for m in scores) >= len(scores) // 2
        nominal = [m for m in scores if _stamp(m) < onset_ns]
        anomalous = [m for m in scores if _stamp(m) >= onset_ns]
        assert nominal and not any(m.anomaly for m in nominal), [m.score for m in nominal]
        assert any(m.anomaly for m in anomalous)
        assert robot.latest_failure() is True
        assert len(events) == 1 and events[0].verdict == events[0].VERDICT_FAILURE
        assert _stamp(events[0]) >= onset_ns
        assert events[0].current_image.format == 'jpeg'
        from fidel_ros.core.images import compressed_to_rgb
        assert compressed_to_rgb(bytes(events[0].current_image.data)).shape == frames[0].shape

        assert robot.reset_monitor().success
        assert wait_for(lambda: robot.latest_failure() is False, 10)
        assert bridge.wait_output('failure reset', 10), bridge.output()
        assert len(robot.stops) == 1
        for proc in (monitor, bridge):
            assert proc.stop(timeout=10) == 0, proc.output()
            assert 'Traceback' not in proc.output()
    # That these scores are `fidel replay`'s: test_live_and_replay_make_the_same_decisions,
    # which controls the inputs (half speed, every joint state paired).


@pytest.mark.timing
def test_slow_vlm_does_not_delay_scores_and_shutdown_is_clean(memory_path: Path, episode: Any,
                                                              tmp_path: Path) -> None:
    """A VLM call of 12 s: scores keep coming while it is in flight, none waits for it, and
    SIGINT exits without waiting for it. Timing: each bound is the call's duration, which a
    VLM on the scoring or the shutdown path would add, far above what a loaded machine adds
    (a SIGINT took 4.3 s at load 5 on 2 cores: the bound was 4 s)."""
    bag, frames, onset = episode
    domain = next_domain_id()
    delay = 12.0
    with Robot(domain, memory_path) as robot, \
            _monitor(domain, tmp_path, memory_path, 'vlm.backend:=fixed',
                     f'vlm.fixed_delay:={delay}', 'vlm.timeout:=30.0',
                     'vlm.cooldown:=0.0') as monitor:
        assert monitor.wait_output('monitoring', 90), monitor.output()
        assert wait_for(robot.matched, 30), monitor.output()
        player = _play(domain, tmp_path, bag, '--loop')
        try:
            assert wait_for(lambda: len(robot.events) >= 1, 60 + delay), (
                robot.diag, len(robot.scores), monitor.output())
            event_at, event = robot.events[0]
            assert event.backend == 'fixed' and event.vlm_latency_s >= delay * 0.9
            assert robot.latest_failure() is True
            with robot.lock:
                scores = list(robot.scores)
            # the first anomalous frame asks the VLM (vlm.min_consecutive 1)
            first_anomaly = next(t for t, m in scores if m.anomaly)
            during = [m.latency_s for t, m in scores if first_anomaly <= t < event_at]
            # scores kept coming while the call was in flight (a VLM on the scoring path
            # lets none through for 12 s) ...
            assert len(during) >= 4, (len(during), robot.diag)
            # ... and none waited for it (that one would carry the call's 12 s)
            assert max(during) < delay / 2, max(during)

            # a new episode, a new anomaly, a call in flight: SIGINT exits without waiting
            # for the call, which started after the reset
            # (the diagnostics say the first call is over, then that the next one runs)
            assert wait_for(lambda: robot.diag.get('vlm_in_flight') == 'False', 10), \
                {k: v for k, v in robot.diag.items() if k.startswith('vlm_')}
            reset_at = time.monotonic()
            assert robot.reset_monitor().success
            assert wait_for(lambda: robot.diag.get('vlm_in_flight') == 'True', 30), \
                {k: v for k, v in robot.diag.items() if k.startswith('vlm_')}
            started = time.monotonic()
            assert monitor.stop(timeout=10) == 0, monitor.output()
            exited_at = time.monotonic()
            print(f'SIGINT to exit with a VLM call in flight: {exited_at - started:.2f} s')
            assert exited_at < reset_at + delay, (started - reset_at, exited_at - started)
            assert 'Traceback' not in monitor.output()
        finally:
            player.stop()


@pytest.mark.slow
def test_burst_keeps_up_with_the_newest_frame(memory_path: Path, demos_dir: Path,
                                              tmp_path: Path) -> None:
    import os
    frames, _, _ = anomalous_episode(memory_path, demos_dir, onset_fraction=1.0)
    n, period = 600, 1_000_000_000 // 60
    bag = write_bag(tmp_path / 'burst', [frames[i % len(frames)] for i in range(n)], period)
    domain = next_domain_id()

    def rss_mb(pid: int) -> float:
        with open(f'/proc/{pid}/status') as status:
            line = next(x for x in status if x.startswith('VmRSS:'))
        return int(line.split()[1]) / 1024

    with Robot(domain, memory_path) as robot, _monitor(domain, tmp_path, memory_path) as monitor:
        assert monitor.wait_output('monitoring', 90), monitor.output()
        assert wait_for(robot.matched, 30), monitor.output()
        player = _play(domain, tmp_path, bag)
        assert wait_for(lambda: len(robot.scores) >= 5, 60)
        early = rss_mb(monitor.proc.pid)
        assert player.wait(120) == 0, player.output()
        time.sleep(1.0)
        assert wait_for(lambda: _accounted(robot), 20), str(dict(robot.diag))
        late = rss_mb(monitor.proc.pid)
        diag = dict(robot.diag)
        received, scored, dropped = (int(diag[k]) for k in ('received', 'scored', 'dropped'))
        # How many of a 60 Hz camera's frames arrive is a matter of speed (measured by
        # live_bench, docs/benchmarks.md), not asserted here; every one that did is counted.
        assert scored + dropped + int(diag['skipped']) == received and scored > 0
        with robot.lock:
            last = _stamp(robot.scores[-1][1])
        # the newest frame is always scored in the end
        assert last >= 1_000_000_000 + (n - 5) * period
        # When most of the camera's frames go unscored (dropped in the node or lost before
        # it), the node says so on /diagnostics, with the rate it achieves.
        with robot.lock:
            warnings = [m for level, m in robot.diag_messages if level == 1]
        if scored < n / 2:
            assert any(m.startswith('cannot keep up: scoring') for m in warnings), \
                robot.diag_messages
        assert late - early < 150, (early, late)
        print(f'burst: received {received}, scored {scored}, dropped {dropped}, '
              f'p50 {diag["latency_p50_s"]} s, p95 {diag["latency_p95_s"]} s, '
              f'rss {early:.0f} -> {late:.0f} MB (pid {os.getpid()})')
        assert monitor.stop() == 0, monitor.output()


@pytest.mark.parametrize('stamps', ['regular', 'repeated and backward', 'gripper apart',
                                    'gripper on its own topic'])
def test_live_and_replay_make_the_same_decisions(memory_path: Path, episode: Any,
                                                 stamps: str, tmp_path: Path) -> None:
    """One decision path: a bag through the node over DDS and through `fidel replay` gives
    the same score, threshold, aligned step and anomaly per frame, and the same failure;
    also when header stamps repeat or go backwards (one stamp rule: each is scored as
    stamped, and counted the same on /diagnostics and in the manifest), and when the
    gripper's joint comes from a publisher of its own, 4 ms after the arm's, on the same
    topic or on one of its own (`joint_topics`; one joint state, merged joint by joint, live
    as in the bag)."""
    from fidel_ros.io.bags import write_episode_bag
    from fidel_ros.io.episodes import open_episode
    from fidel_ros.io.results import read_results
    from fidel_ros.sim.toy import JOINT_NAMES
    from fidel_ros.tools.replay import replay
    from fidel_ros.tools.replay_settings import ReplaySettings
    bag, frames, onset = episode
    apart_ns = 4_000_000 if stamps.startswith('gripper') else None
    own_topic = stamps == 'gripper on its own topic'
    joint_topics = f'/joint_states,{GRIPPER_TOPIC}' if own_topic else '/joint_states'
    if apart_ns is not None:
        names = list(JOINT_NAMES)
        gripper = (names[-1:], apart_ns, GRIPPER_TOPIC) if own_topic else (names[-1:], apart_ns)
        bag = write_episode_bag(tmp_path / 'gripper_apart',
                                [(f.stamp_ns, f.rgb, f.joints) for f in open_episode(bag)],
                                storage='mcap', joint_names=names, frame_id='cam',
                                joint_sources=[(names[:-1], 0), gripper])
    elif stamps != 'regular':
        recorded = list(open_episode(bag))
        header = [f.stamp_ns for f in recorded]
        header[5] = header[4]                 # the previous frame's stamp again
        header[9] = header[8] - 30_000_000    # 30 ms before the previous frame's
        bag = write_episode_bag(tmp_path / 'restamped',
                                [(f.stamp_ns, f.rgb, f.joints) for f in recorded],
                                storage='mcap', joint_names=list(JOINT_NAMES), frame_id='cam',
                                header_stamps_ns=header)
    out = tmp_path / 'replay'
    # the node's joint_slop_s offline too: one pairing rule, one setting
    assert replay([bag], ReplaySettings(memory=str(memory_path), output=str(out), device='cpu',
                                        quiet=True, joint_slop_s=0.09,
                                        joint_topic=joint_topics)) == 0
    offline = read_results(out / 'scores.csv')
    counts = ('stamps_zero', 'stamps_repeated', 'stamps_backwards')
    manifest = json.loads((out / 'manifest.json').read_text())['episodes'][bag.name]
    domain = next_domain_id()
    recorded = list(open_episode(bag if apart_ns is None else episode[0]))
    with Robot(domain, memory_path) as robot, \
            _monitor(domain, tmp_path, memory_path, 'vlm.backend:=none', 'device:=cpu',
                     'heatmap.enabled:=false', 'joint_slop_s:=0.09',
                     *([f'joint_topics:={joint_topics}'] if own_topic else [])) as monitor:
        assert monitor.wait_output('monitoring', 90), monitor.output()
        assert wait_for(lambda: robot.matched() and robot.hears_us(), 30), \
            (robot.diag, monitor.output())
        # The bag's frames and joint states at their stamps, each frame once the previous
        # one is scored: the node, which keeps only the newest frame, drops none however
        # slowly it scores, so every frame is compared.
        for i, frame in enumerate(recorded):
            robot.send(frame.stamp_ns, frame.rgb, frame.joints, apart_ns, own_topic)
            assert wait_for(lambda: len(robot.scores) == i + 1, 30), \
                (i, robot.diag, monitor.output())
        assert wait_for(lambda: int(robot.diag.get('scored', 0)) == len(frames) and
                        _accounted(robot), 30), (len(robot.scores), robot.diag)
        diag = dict(robot.diag)
        # the same inputs: no frame dropped or skipped, each paired with its own joint state
        # (joint_slop_s: the node waits up to 90 ms for it, less than the 100 ms period)
        assert (int(diag['dropped']), int(diag['skipped'])) == (0, 0), diag
        assert int(diag['without_joints']) == 0, diag
        assert diag['joints_of_two_drivers'] == '', diag   # an arm and a gripper share none
        with robot.lock:
            live = [msg for _, msg in robot.scores]  # in the order sent: the frames'
            events = [msg for _, msg in robot.events]
        assert monitor.stop() == 0, monitor.output()

    # the same stamps counted live and offline
    assert [int(diag[k]) for k in counts] == [manifest[k] for k in counts], (diag, manifest)
    assert [manifest[k] for k in counts] == ([0, 1, 1] if stamps == 'repeated and backward'
                                             else [0, 0, 0])
    stamps_live = [_stamp(m) for m in live]
    assert stamps_live == [int(s) for s in offline['stamp_ns']] == \
        [f.stamp_ns for f in recorded]
    for column, field in (('joint_score', 'joint_score'), ('transport_cost', 'transport_cost'),
                          ('score', 'score'), ('threshold', 'threshold')):
        np.testing.assert_allclose([getattr(m, field) for m in live], offline[column],
                                   rtol=1e-4, atol=1e-5, err_msg=column, equal_nan=True)
    assert [m.memory_step for m in live] == [int(v) for v in offline['memory_step']]
    assert [m.anomaly for m in live] == [bool(v) for v in offline['anomaly']]
    # the failure: the same frame latches it, live (its event) and offline (its row)
    failed = [s for s, flag in zip(stamps_live, offline['failure']) if flag]
    assert failed, 'the anomalous episode latches a failure offline'
    assert [_stamp(e) for e in events] == [failed[0]]
    assert events[0].backend == 'none'


def _other_demonstration(memory_path: Path, demos_dir: Path, frames: int
                         ) -> tuple[list[np.ndarray], list[np.ndarray | None]]:
    """The first ``frames`` frames and joint states of a demonstration other than the one
    the anomalous episode is made of (so its joints differ)."""
    from fidel_ros.core.memory.file import load_memory
    from fidel_ros.io.episodes import open_episode
    name = sorted(load_memory(memory_path).metadata['folds'])[1]
    bag = next(p for p in Path(demos_dir).iterdir() if p.name == name or p.stem == name)
    recorded = list(open_episode(bag))[:frames]
    return [f.rgb for f in recorded], [f.joints for f in recorded]


def _first(flags: list[bool], stamps: list[int]) -> int | None:
    return next((s for s, flag in zip(stamps, flags) if flag), None)


@pytest.mark.timing
@pytest.mark.slow
def test_live_at_the_recorded_rate_beside_a_busy_process_decides_as_replay(
        memory_path: Path, demos_dir: Path, episode: Any, tmp_path: Path) -> None:
    """As `make demo` plays: bags at their recorded rate (10 Hz) by `play`, one after the
    other into one monitor with ~/reset between them, every bag stamped from the same start,
    while a busy process takes a core. Each episode gets the decision `fidel replay` makes:
    the same first anomalous frame, the same frame latching the failure (or none), and per
    frame the same anomaly and aligned step.

    Frames: the node keeps only the newest frame, so at the recorded rate a frame that comes
    while it is still scoring is dropped, and a frame may be lost before it. Neither is
    hidden: every frame the bag has is either scored (on ~/score) or counted on /diagnostics
    as dropped or lost_before_node. Replay is then run on the frames the node scored (all of
    them when none went unscored, the usual case), so both decide on the same frames.
    """
    import subprocess
    import sys
    from fidel_ros.io.bags import write_episode_bag
    from fidel_ros.io.episodes import open_episode
    from fidel_ros.io.results import read_results
    from fidel_ros.sim.toy import JOINT_NAMES
    from fidel_ros.tools.replay import replay
    from fidel_ros.tools.replay_settings import ReplaySettings
    from fidel_msgs.msg import FailureEvent
    anomalous_bag = episode[0]
    # The first episode is shorter (1.5 s) than the joint states the node keeps (2 s), so
    # its states' stamps overlap those of the next episode, which must not use them.
    nominal_frames, nominal_joints = _other_demonstration(memory_path, demos_dir, 15)
    nominal_bag = write_bag(tmp_path / 'nominal', nominal_frames, PERIOD_NS, START_NS,
                            joints=nominal_joints, frame_id='cam')
    bags = {'nominal': nominal_bag, 'anomalous': anomalous_bag}
    domain = next_domain_id()
    busy = subprocess.Popen([sys.executable, '-c', 'while True: pass'])
    played: dict[str, tuple[list[Any], list[Any], dict[str, int]]] = {}
    keys = ('received', 'scored', 'dropped', 'skipped', 'lost_before_node', 'without_joints')
    try:
        with Robot(domain, memory_path) as robot, \
                _monitor(domain, tmp_path, memory_path, 'vlm.backend:=none', 'device:=cpu',
                         'heatmap.enabled:=false') as monitor:
            assert monitor.wait_output('monitoring', 90), monitor.output()
            assert wait_for(robot.matched, 30), (robot.diag, monitor.output())
            before = dict.fromkeys(keys, 0)
            for name, bag in bags.items():
                assert robot.reset_monitor().success
                with robot.lock:
                    start = (len(robot.scores), len(robot.events))
                _play_once_heard(robot, domain, tmp_path, bag)
                last_ns = START_NS + (len(list(open_episode(bag))) - 1) * PERIOD_NS
                played_at = time.monotonic()

                def settled() -> bool:
                    """Every frame received is accounted for and /diagnostics counts every
                    score seen; the last frame is scored, or (lost on its way: no later
                    frame reveals the gap) 3 s passed."""
                    with robot.lock:
                        seen = len(robot.scores)
                        last = _stamp(robot.scores[-1][1]) if robot.scores else None
                    if not (_accounted(robot) and int(robot.diag['scored']) == seen):
                        return False
                    return last == last_ns or time.monotonic() - played_at > 3.0
                assert wait_for(settled, 30), f'{name}: {dict(robot.diag)}\n{monitor.output()}'
                with robot.lock:
                    scores = [m for _, m in robot.scores[start[0]:]]
                    events = [m for _, m in robot.events[start[1]:]]
                    diag = {k: int(robot.diag[k]) for k in keys}
                played[name] = scores, events, {k: diag[k] - before[k] for k in keys}
                before = diag
            assert monitor.stop() == 0, monitor.output()
    finally:
        busy.kill()
        busy.wait(10)

    for name, bag in bags.items():
        scores, events, counts = played[name]
        recorded = list(open_episode(bag))
        live = {_stamp(m): m for m in scores}
        # every frame of the bag is scored or counted; none is skipped, none scored without
        # its own joint state
        assert len(live) == len(scores) == counts['scored'], (name, counts)
        unscored = [f.stamp_ns for f in recorded if f.stamp_ns not in live]
        counted = counts['dropped'] + counts['lost_before_node']
        # a frame lost on its way is counted by the gap it leaves before the next one; only
        # the bag's last frames have no next one (and then none of those was received)
        uncounted = len(unscored) - counted
        assert uncounted >= 0, (name, counts, unscored)
        tail = [f.stamp_ns for f in recorded][len(recorded) - uncounted:]
        assert uncounted == 0 or (unscored[-uncounted:] == tail and
                                  counts['received'] + counts['lost_before_node'] ==
                                  len(recorded) - uncounted), \
            (name, counts, unscored)
        assert (counts['skipped'], counts['without_joints']) == (0, 0), (name, counts)
        if len(live) == len(recorded):
            replayed = bag
        else:  # the frames the node scored, at their stamps
            replayed = write_episode_bag(
                tmp_path / f'scored_{name}',
                [(f.stamp_ns, f.rgb, f.joints) for f in recorded if f.stamp_ns in live],
                storage='mcap', joint_names=list(JOINT_NAMES), frame_id='cam')
        out = tmp_path / f'replay_{name}'
        assert replay([replayed], ReplaySettings(memory=str(memory_path), output=str(out),
                                                 device='cpu', quiet=True)) == 0
        offline = read_results(out / 'scores.csv')
        order = np.argsort(offline['stamp_ns'])
        stamps = [int(offline['stamp_ns'][i]) for i in order]
        assert stamps == sorted(live), name
        flags = [bool(v) for v in offline['anomaly'][order]]
        failed = [bool(v) for v in offline['failure'][order]]
        live_flags = [bool(live[s].anomaly) for s in stamps]
        # the decisions: first anomalous frame, the frame that latched the failure (the
        # failure verdict's event live, the first failed row offline), or none
        latched = [_stamp(e) for e in events if e.verdict == FailureEvent.VERDICT_FAILURE]
        assert _first(live_flags, stamps) == _first(flags, stamps), name
        assert latched[:1] == [s for s, f in zip(stamps, failed) if f][:1], name
        assert len(latched) <= 1, name  # latched once, until the next reset
        # and per frame, the same anomaly flag and aligned step
        assert live_flags == flags, name
        assert [live[s].memory_step for s in stamps] == \
            [int(v) for v in offline['memory_step'][order]], name
        index = {f.stamp_ns: f.index for f in recorded}
        print(f'{name}: {len(live)}/{len(recorded)} frames scored live at the recorded '
              f'rate ({counts["dropped"]} dropped, {counts["lost_before_node"]} lost before '
              f'the node), first anomaly at frame {index.get(_first(flags, stamps))}, '
              f'failure at frame {index.get(latched[0]) if latched else None}')
    assert played['anomalous'][1], 'the anomalous episode latches a failure'
