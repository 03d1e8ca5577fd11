"""Several cameras, one monitor, over DDS across processes: a fixed view (/camera/image_raw,
camera ``camera``) and a wrist view (/wrist/image_raw, ``wrist``) of the toy scene, one
memory of both. Both cameras played from a bag at their recorded rate decide as `fidel
replay` with two --image-topic; a camera gone silent fails closed; a camera changing size
and frames skewed in stamp are counted on that camera, and a frame set never pairs frames
of different moments. The pairing itself, without processes: test_monitor_cameras.py."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip('rclpy')

from ros_helpers import (NodeProcess, RosPeer, next_domain_id, run_module,  # noqa: E402
                         wait_for, with_anomaly)

pytestmark = pytest.mark.ros
PERIOD_NS = 100_000_000  # 10 Hz
START_NS = 1_000_000_000
CAMERAS = {'camera': '/camera/image_raw', 'wrist': '/wrist/image_raw'}
IMAGE_TOPICS = 'image_topics:=/camera/image_raw,/wrist/image_raw'  # named from the topics


@pytest.fixture(scope='module')
def two_camera_scenes(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Toy demonstrations with the wrist camera (as `fidel sim --cameras fixed,wrist`)."""
    from fidel_ros.sim.toy_scenarios import generate_toy_scenarios
    out = tmp_path_factory.mktemp('two_cameras')
    generate_toy_scenarios(out, n_demos=12, n_tests=1, seed=3, size=(96, 96), n_frames=24,
                           progress=False, wrist=True)
    return out


@pytest.fixture(scope='module')
def two_camera_memory(two_camera_scenes: Path, tmp_path_factory: pytest.TempPathFactory
                      ) -> Path:
    """One memory of both cameras, built from both topics."""
    from fidel_ros.tools.cli import main
    path = tmp_path_factory.mktemp('memory2') / 'two_cameras.safetensors'
    assert main(['build-memory', str(two_camera_scenes / 'demos'), '-o', str(path),
                 '--alpha', '0.25', '--task', 'toy task', '--quiet', '--device', 'cpu',
                 '--image-topic', CAMERAS['camera'], '--image-topic', CAMERAS['wrist']]) == 0
    return path


def _demo(memory: Path, demos: Path) -> dict[str, Any]:
    """The first demonstration the memory was built from: each camera's frames, the joint
    states, the stamps."""
    from fidel_ros.core.memory.file import load_memory
    from fidel_ros.io.episodes import open_episode
    name = sorted(load_memory(memory).metadata['folds'])[0]
    frames = {camera: list(open_episode(demos / name, image_topic=topic))
              for camera, topic in CAMERAS.items()}
    return {'rgb': {c: [f.rgb for f in fs] for c, fs in frames.items()},
            'joints': [f.joints for f in frames['camera']]}


def _write(path: Path, rgb: dict[str, list[np.ndarray]], joints: list[Any]) -> Path:
    from fidel_ros.io.bags import write_cameras_bag
    from fidel_ros.sim.toy import JOINT_NAMES
    sets = [(START_NS + i * PERIOD_NS, (rgb['camera'][i], rgb['wrist'][i]), joints[i])
            for i in range(len(joints))]
    return write_cameras_bag(path, sets, [(CAMERAS['camera'], 'camera'),
                                          (CAMERAS['wrist'], 'wrist')],
                             storage='mcap', joint_names=list(JOINT_NAMES))


def _stamp(msg: Any) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


class Robot(RosPeer):
    """Publishes both cameras and the joint states; records ~/score, ~/failure, ~/events,
    the wrist's heatmap and the monitor's /diagnostics statuses (the monitor's, each
    camera's)."""

    def __init__(self, domain: int, memory: Path, compressed: tuple[str, ...] = ()) -> None:
        super().__init__(domain, 'robot')
        from diagnostic_msgs.msg import DiagnosticArray
        from fidel_msgs.msg import AnomalyScore, FailureEvent
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import Image, JointState
        from std_msgs.msg import Bool
        self.memory = str(memory)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.scores: list[Any] = []
        self.events: list[Any] = []
        self.failure: list[bool] = []
        self.heatmaps: list[Any] = []
        self.status: dict[str, dict[str, str]] = {}  # 'monitor', 'camera wrist', ...
        self.levels: dict[str, tuple[int, str]] = {}
        self._outputs = [
            self.node.create_subscription(AnomalyScore, '/fidel/score',
                                          self._keep(self.scores), 1000),
            self.node.create_subscription(FailureEvent, '/fidel/events',
                                          self._keep(self.events), 10)]
        self.node.create_subscription(Bool, '/fidel/failure',
                                      lambda m: self._keep(self.failure)(m.data), latched)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 10)
        self.node.create_subscription(Image, '/fidel/wrist/heatmap',
                                      self._keep(self.heatmaps), 10)
        from sensor_msgs.msg import CompressedImage
        self.compressed = compressed  # cameras sent as JPEG on <topic>/compressed
        self.images = {c: self.node.create_publisher(CompressedImage, f'{t}/compressed', 10)
                       if c in compressed else self.node.create_publisher(Image, t, 10)
                       for c, t in CAMERAS.items()}
        self.joint_pub = self.node.create_publisher(JointState, '/joint_states', 10)

    def _keep(self, store: list) -> Any:
        def keep(msg: Any) -> None:
            with self.lock:
                store.append(msg)
        return keep

    def _on_diag(self, msg: Any) -> None:
        for status in msg.status:
            if status.hardware_id == self.memory and status.name.startswith('/fidel: '):
                key = status.name[len('/fidel: '):]
                with self.lock:
                    self.status[key] = {kv.key: kv.value for kv in status.values}
                    self.levels[key] = (ord(status.level), status.message)

    def diag(self, key: str = 'monitor') -> dict[str, str]:
        with self.lock:
            return dict(self.status.get(key, {}))

    def matched(self) -> bool:
        """The monitor's outputs reach us and its subscriptions see our publishers."""
        with self.lock:
            heard = bool(self.status.get('monitor')) and bool(self.failure)
        diag = self.diag()
        return heard and all(s.get_publisher_count() > 0 for s in self._outputs) and \
            int(diag.get('input_publishers', 0)) > 0 and int(diag.get('joint_publishers', 0)) > 0

    def send(self, stamp_ns: int, images: dict[str, np.ndarray], joints: Any = None,
             stamps: dict[str, int] | None = None) -> None:
        """The joint state, then each camera's frame (``stamps``: a camera's own stamp)."""
        from sensor_msgs.msg import CompressedImage, Image, JointState
        from fidel_ros.core.images import rgb_to_jpeg
        from fidel_ros.sim.toy import JOINT_NAMES
        if joints is not None:
            state = JointState(name=list(JOINT_NAMES), position=[float(v) for v in joints])
            state.header.stamp.sec, state.header.stamp.nanosec = divmod(stamp_ns, 10**9)
            self.joint_pub.publish(state)
        for camera, rgb in images.items():
            msg: Any = CompressedImage(format='jpeg', data=rgb_to_jpeg(rgb, 95)) \
                if camera in self.compressed else \
                Image(encoding='rgb8', height=rgb.shape[0], width=rgb.shape[1],
                      step=rgb.shape[1] * 3, data=rgb.tobytes())
            msg.header.frame_id = camera
            own = (stamps or {}).get(camera, stamp_ns)
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(own, 10**9)
            self.images[camera].publish(msg)

    def reset_monitor(self) -> Any:
        from std_srvs.srv import Trigger
        return self.call(Trigger, '/fidel/reset', Trigger.Request())

    def count(self) -> int:
        with self.lock:
            return len(self.scores)

    def latest_failure(self) -> bool | None:
        with self.lock:
            return self.failure[-1] if self.failure else None


def _monitor(domain: int, tmp_path: Path, memory: Path, *params: str) -> NodeProcess:
    args = ['--ros-args', '-p', f'memory:={memory}', '-p', 'device:=cpu', '-p',
            'vlm.backend:=none', *[x for p in params for x in ('-p', p)]]
    return NodeProcess('fidel_ros.ros.monitor', args, domain, tmp_path)


def _started(robot: Robot, monitor: NodeProcess) -> None:
    assert monitor.wait_output('monitoring', 120), monitor.output()
    assert wait_for(robot.matched, 30), (robot.status, monitor.output())


def test_a_malformed_camera_list_exits_before_anything_loads(tmp_path: Path) -> None:
    out = run_module('fidel_ros.ros.monitor', [
        '--ros-args', '-p', f'memory:={tmp_path / "m.safetensors"}', '-p',
        'image_topics:=/camera/image_raw,,/wrist/image_raw'], next_domain_id())
    assert out.returncode == 2, out.stderr
    assert "monitor: cannot start: image_topics '/camera/image_raw,,/wrist/image_raw' has an " \
        'empty entry' in out.stderr and 'Traceback' not in out.stderr, out.stderr


def test_a_memory_of_two_cameras_refuses_one_topic_naming_both(
        two_camera_memory: Path, tmp_path: Path) -> None:
    """The default (one camera on image) with a memory of two: cannot score, fails closed,
    and says which cameras to give and how."""
    domain = next_domain_id()
    with Robot(domain, two_camera_memory) as robot, \
            _monitor(domain, tmp_path, two_camera_memory) as monitor:
        assert monitor.wait_output('cannot score', 120), monitor.output()
        assert wait_for(lambda: robot.latest_failure() is True, 30), monitor.output()
        assert wait_for(lambda: bool(robot.diag().get('cannot_score')), 30), robot.status
        said = robot.diag()['cannot_score']
        assert 'subscribes one camera (image, image_topics unset)' in said, said
        assert 'has the camera(s) camera, wrist' in said, said
        assert 'image_topics:=camera=/camera/image_raw,wrist=/wrist/image_raw' in said, said
        assert monitor.stop() == 0, monitor.output()


def test_two_cameras_played_at_their_rate_decide_as_replay(
        two_camera_memory: Path, two_camera_scenes: Path, tmp_path: Path) -> None:
    """One decision path: a two-camera bag played by `play` at its recorded rate (both
    cameras, 10 Hz) through the node gives, per frame set, the score, threshold, aligned
    step, anomaly, crossing channel and each camera's transport cost that `fidel replay
    --image-topic ... --image-topic ...` writes, and the same frame latches the failure.
    The anomaly is on the wrist camera alone: the channel that crosses names it."""
    from sensor_msgs.msg import Image, JointState
    from fidel_ros.io.results import read_results
    from fidel_ros.tools.cli import main
    demo = _demo(two_camera_memory, two_camera_scenes / 'demos')
    onset = len(demo['joints']) // 2
    rgb = {'camera': demo['rgb']['camera'],
           'wrist': demo['rgb']['wrist'][:onset] + [with_anomaly(f)
                                                    for f in demo['rgb']['wrist'][onset:]]}
    bag = _write(tmp_path / 'anomalous_wrist', rgb, demo['joints'])
    stamps = [START_NS + i * PERIOD_NS for i in range(len(demo['joints']))]
    domain = next_domain_id()
    with Robot(domain, two_camera_memory) as robot, \
            _monitor(domain, tmp_path, two_camera_memory, IMAGE_TOPICS,
                     'heatmap.enabled:=false') as monitor:
        _started(robot, monitor)
        for camera in ('camera', 'wrist'):  # each camera's heatmap under its name
            assert robot.node.count_publishers(f'/fidel/{camera}/heatmap') == 1
        assert robot.node.count_publishers('/fidel/heatmap') == 0
        robot.node.destroy_publisher(robot.images['camera'])  # the player publishes now
        robot.node.destroy_publisher(robot.images['wrist'])
        robot.node.destroy_publisher(robot.joint_pub)
        assert wait_for(lambda: int(robot.diag().get('input_publishers', 1)) == 0, 30)
        # the player plays once every topic has two subscribers: the monitor, and ours, made
        # once the monitor's diagnostics count the player (so no frame is lost unmatched)
        player = NodeProcess('fidel_ros.ros.play', [str(bag), '--rate', '1',
                                                    '--wait-for-subscribers', '2',
                                                    '--wait-timeout', '60'], domain, tmp_path)
        assert wait_for(lambda: int(robot.diag().get('input_publishers', 0)) > 0 and
                        int(robot.diag().get('joint_publishers', 0)) > 0, 60), \
            (robot.status, player.output())
        seconds = [robot.node.create_subscription(kind, topic, lambda msg: None, 10)
                   for kind, topic in ((Image, CAMERAS['camera']), (Image, CAMERAS['wrist']),
                                       (JointState, '/joint_states'))]
        assert player.wait(120) == 0, player.output()
        for subscription in seconds:
            robot.node.destroy_subscription(subscription)

        def settled() -> bool:
            diag = robot.diag()
            sets = int(diag.get('received', -1))
            return robot.count() == int(diag.get('scored', -1)) and sets == \
                int(diag['scored']) + int(diag['dropped']) + int(diag['skipped']) and \
                all(int(robot.diag(f'camera {c}').get('received', 0)) == len(stamps)
                    for c in CAMERAS)
        assert wait_for(settled, 30), (robot.status, monitor.output())
        with robot.lock:
            live = {_stamp(m): m for m in robot.scores}
            events = list(robot.events)
        diag = robot.diag()
        cameras = {c: robot.diag(f'camera {c}') for c in CAMERAS}
        assert monitor.stop() == 0, monitor.output()

    # every frame set of the bag made (both cameras' frames of each moment, none left out),
    # scored or dropped (the node keeps the newest frame set), none skipped
    for camera, values in cameras.items():
        assert (values['paired'], values['unpaired'], values['missing']) == \
            (str(len(stamps)), '0', '0'), (camera, values)
    assert int(diag['received']) == len(stamps), diag
    assert (int(diag['skipped']), int(diag['without_joints'])) == (0, 0), diag
    assert diag['cameras'] == 'camera, wrist'
    scored = sorted(live)
    assert len(scored) == int(diag['scored']) and set(scored) <= set(stamps)
    replayed = bag
    if len(scored) < len(stamps):  # replay the frame sets the node scored
        keep = [stamps.index(s) for s in scored]
        replayed = _write(tmp_path / 'scored_sets', {c: [v[i] for i in keep]
                                                     for c, v in rgb.items()},
                          [demo['joints'][i] for i in keep])
    out = tmp_path / 'replay'
    assert main(['replay', str(replayed), '--memory', str(two_camera_memory), '-o', str(out),
                 '--image-topic', CAMERAS['camera'], '--image-topic', CAMERAS['wrist'],
                 '--device', 'cpu', '--quiet']) == 0
    offline = read_results(out / 'scores.csv')
    manifest = json.loads((out / 'manifest.json').read_text())
    assert [int(s) for s in offline['stamp_ns']] == scored, manifest
    msgs = [live[s] for s in scored]
    for column, field in (('score', 'score'), ('threshold', 'threshold'),
                          ('joint_score', 'joint_score')):
        np.testing.assert_allclose([getattr(m, field) for m in msgs], offline[column],
                                   rtol=1e-4, atol=1e-5, err_msg=column, equal_nan=True)
    for i, camera in enumerate(CAMERAS):
        assert [m.cameras[i].camera for m in msgs] == [camera] * len(msgs)
        for column in ('transport_cost', 'transport_cost_mean', 'place_score',
                       'patch_fraction'):
            field = 'transport_cost_mean' if column == 'transport_cost_mean' else column
            np.testing.assert_allclose([getattr(m.cameras[i], field) for m in msgs],
                                       offline[f'{camera}/{column}'], rtol=1e-4, atol=1e-5,
                                       err_msg=f'{camera}/{column}', equal_nan=True)
    assert [m.memory_step for m in msgs] == [int(v) for v in offline['memory_step']]
    assert [m.anomaly for m in msgs] == [bool(v) for v in offline['anomaly']]
    assert [m.channel for m in msgs] == [str(v) if isinstance(v, str) else ''
                                         for v in offline['channel']]
    # the wrist's anomaly is the wrist's: the channel crossing names the camera
    crossed = [m.channel for m in msgs if m.channel]
    assert crossed and all(c.startswith('wrist/') for c in crossed[:1]), crossed
    failed = [s for s, flag in zip(scored, offline['failure']) if flag]
    assert failed, 'the anomalous wrist latches a failure offline'
    assert [_stamp(e) for e in events] == [failed[0]]
    print(f'{len(scored)}/{len(stamps)} frame sets scored live at the recorded rate; first '
          f'crossing {crossed[0]} at frame {stamps.index(failed[0])} (onset {onset})')


@pytest.mark.timing
def test_a_silent_camera_fails_closed_and_is_reported_on_its_own(
        two_camera_memory: Path, two_camera_scenes: Path, tmp_path: Path) -> None:
    """The wrist stops while the fixed camera goes on: no frame set is scored, and after
    input_timeout_s the failure latches as for a silent single camera, the reason naming
    the wrist; /diagnostics says it on the wrist's own status (its anchors missing, then
    stale). Before, the wrist's heatmap comes on ~/wrist/heatmap with the wrist's header."""
    demo = _demo(two_camera_memory, two_camera_scenes / 'demos')
    domain = next_domain_id()
    with Robot(domain, two_camera_memory) as robot, \
            _monitor(domain, tmp_path, two_camera_memory, IMAGE_TOPICS,
                     'input_timeout_s:=1.0') as monitor:
        _started(robot, monitor)
        assert wait_for(lambda: robot.node.count_publishers('/fidel/wrist/heatmap') == 1, 30)
        # no frame since activation latched already: a reset, then frames within the timeout
        assert robot.reset_monitor().success
        assert wait_for(lambda: robot.latest_failure() is False, 10), robot.status
        for i in range(5):
            stamp = START_NS + i * PERIOD_NS
            robot.send(stamp, {c: demo['rgb'][c][i] for c in CAMERAS}, demo['joints'][i])
            assert wait_for(lambda: robot.count() == i + 1, 30), (robot.status,
                                                                  monitor.output())
        assert wait_for(lambda: len(robot.heatmaps) > 0, 10), robot.status
        heatmap = robot.heatmaps[-1]
        assert heatmap.header.frame_id == 'wrist' and _stamp(heatmap) in \
            [START_NS + i * PERIOD_NS for i in range(5)]
        assert robot.latest_failure() is False
        # the wrist falls silent; the fixed camera goes on at 10 Hz
        silent_from = time.monotonic()
        i = 5
        while robot.latest_failure() is not True and time.monotonic() - silent_from < 10:
            robot.send(START_NS + i * PERIOD_NS, {'camera': demo['rgb']['camera'][i % 24]},
                       demo['joints'][i % 24])
            i += 1
            time.sleep(0.1)
        latched_after = time.monotonic() - silent_from
        assert robot.latest_failure() is True, (robot.status, monitor.output())
        assert 0.8 <= latched_after < 4.0, latched_after
        assert robot.count() == 5  # no frame set without the wrist was scored
        for _ in range(25):  # the fixed camera keeps sending: the wrist's status goes stale
            robot.send(START_NS + i * PERIOD_NS, {'camera': demo['rgb']['camera'][i % 24]},
                       demo['joints'][i % 24])
            i += 1
            time.sleep(0.1)
        assert wait_for(lambda: robot.levels.get('camera wrist', (0, ''))[0] == 3 and
                        robot.diag('camera camera').get('received') == str(i), 10), \
            (i, robot.levels, robot.status)
        diag, wrist = robot.diag(), robot.diag('camera wrist')
        camera = robot.diag('camera camera')
        level, message = robot.levels['monitor']
        assert robot.latest_failure() is True  # latched until ~/reset
        assert monitor.stop() == 0, monitor.output()
    assert 'camera wrist (/wrist/image_raw): no frame for' in diag['stop_reason'], diag
    assert 'no usable frame set' in diag['stop_reason'] and diag['failure_latched'] == 'True'
    # the fixed camera's frames wait for the wrist, then are counted without it
    assert int(wrist['missing']) >= 20 and int(camera['unpaired']) >= 20, (wrist, camera)
    assert int(camera['received']) == i and int(wrist['received']) == 5, (camera, wrist)
    assert 'no frame of camera wrist within frame_slop_s' in camera['last_unpaired_reason']
    assert level == 3 and 'camera wrist: no frame on /wrist/image_raw for' in message, message


def test_a_size_change_and_skewed_stamps_are_counted_on_their_camera(
        two_camera_memory: Path, two_camera_scenes: Path, tmp_path: Path) -> None:
    """Frame sets whose wrist frame is of another size are skipped, counted on the wrist
    (not on the fixed camera); a wrist frame stamped 45 ms off its moment (beyond the 20 ms
    slop, and 55 ms from the next) never joins a frame set: the fixed camera's frame of that
    moment is counted without one, the wrist's as in none, and only the frame sets of one
    moment are scored."""
    demo = _demo(two_camera_memory, two_camera_scenes / 'demos')
    domain = next_domain_id()
    sent = []
    with Robot(domain, two_camera_memory) as robot, \
            _monitor(domain, tmp_path, two_camera_memory, IMAGE_TOPICS,
                     'heatmap.enabled:=false') as monitor:
        _started(robot, monitor)

        def send(i: int, wrist: np.ndarray | None = None, skew_ns: int = 0) -> None:
            stamp = START_NS + i * PERIOD_NS
            images = {'camera': demo['rgb']['camera'][i], 'wrist': demo['rgb']['wrist'][i]
                      if wrist is None else wrist}
            robot.send(stamp, images, demo['joints'][i], {'wrist': stamp + skew_ns})
            sent.append(stamp)

        def scored(n: int) -> bool:
            return robot.count() == n

        def skipped(n: int) -> bool:
            return int(robot.diag().get('skipped', -1)) == n

        for i in range(3):
            send(i)
            assert wait_for(lambda: scored(i + 1), 30), (robot.status, monitor.output())
        small = demo['rgb']['wrist'][3][::2, ::2].copy()  # 48x48 where the memory has 96x96
        for n, i in enumerate(range(3, 6)):
            send(i, wrist=small)
            assert wait_for(lambda: skipped(n + 1), 30), robot.status
        for i in range(6, 17):  # odd moments: the wrist's frame is 45 ms off
            send(i, skew_ns=45_000_000 if i % 2 else 0)
            if i % 2:
                time.sleep(0.3)
            else:
                assert wait_for(lambda: scored(3 + (i - 4) // 2), 30), (i, robot.status)

        def counted() -> bool:
            return robot.diag('camera camera').get('unpaired') == '5' and \
                robot.diag('camera wrist').get('unpaired') == '5'
        assert wait_for(counted, 10), robot.status
        with robot.lock:
            stamps = [_stamp(m) for m in robot.scores]
            parts = [[(c.camera, c.transport_cost) for c in m.cameras] for m in robot.scores]
        diag = robot.diag()
        camera, wrist = robot.diag('camera camera'), robot.diag('camera wrist')
        assert monitor.stop() == 0, monitor.output()
    even = [START_NS + i * PERIOD_NS for i in range(6, 17, 2)]
    assert stamps == sent[:3] + even, stamps
    assert all([name for name, _ in p] == ['camera', 'wrist'] and
               all(np.isfinite(cost) for _, cost in p) for p in parts)
    # the size change: on the wrist, not on the fixed camera; the frame sets not scored
    assert (wrist['skipped'], wrist['skip_reasons']) == ('3', 'size: 3'), wrist
    assert "frame of camera 'wrist' is 48x48" in wrist['last_skip_reason'], wrist
    assert camera['skipped'] == '0', camera
    assert (diag['skipped'], diag['skip_reasons']) == ('3', 'size: 3'), diag
    assert diag['last_skip_reason'].startswith('camera wrist: '), diag
    # the skew: 5 fixed frames without a wrist frame of their moment, 5 wrist frames in none
    assert (camera['paired'], camera['unpaired'], camera['missing']) == ('12', '5', '0')
    assert (wrist['paired'], wrist['unpaired'], wrist['missing']) == ('12', '5', '5')
    assert 'no frame of camera wrist within frame_slop_s (0.02 s)' in \
        camera['last_unpaired_reason'], camera
    assert int(diag['scored']) == 9 and int(diag['received']) == 12, diag


def test_a_camera_dropping_a_frame_is_counted_on_that_camera(
        two_camera_memory: Path, two_camera_scenes: Path, tmp_path: Path) -> None:
    """The wrist's frame of one moment never comes: that moment's frame set is not made
    (the fixed camera's frame counted without one, the wrist's gap in its stamps counted on
    the wrist), every other moment is scored. The wrist is compressed here, the fixed camera
    raw: each camera's transport is its own."""
    demo = _demo(two_camera_memory, two_camera_scenes / 'demos')
    domain = next_domain_id()
    with Robot(domain, two_camera_memory, compressed=('wrist',)) as robot, \
            _monitor(domain, tmp_path, two_camera_memory,
                     'image_topics:=/camera/image_raw,/wrist/image_raw/compressed',
                     'heatmap.enabled:=false') as monitor:
        _started(robot, monitor)
        assert robot.diag('camera wrist')['input_topic'] == '/wrist/image_raw/compressed'
        assert robot.diag('camera camera')['input_topic'] == '/camera/image_raw'
        for i in range(14):
            stamp = START_NS + i * PERIOD_NS
            cameras = ('camera',) if i == 8 else ('camera', 'wrist')
            robot.send(stamp, {c: demo['rgb'][c][i] for c in cameras}, demo['joints'][i])
            if i == 8:  # decided once the wrist's next frame shows nothing nearer comes
                time.sleep(0.3)  # a camera's period apart, as a camera sends
                continue
            assert wait_for(lambda: robot.count() == i + (0 if i > 8 else 1), 30), \
                (i, robot.status, monitor.output())

        def counted() -> bool:
            return robot.diag('camera wrist').get('received') == '13' and \
                robot.diag('camera camera').get('received') == '14'
        assert wait_for(counted, 10), robot.status
        with robot.lock:
            stamps = [_stamp(m) for m in robot.scores]
        camera, wrist = robot.diag('camera camera'), robot.diag('camera wrist')
        assert monitor.stop() == 0, monitor.output()
    assert stamps == [START_NS + i * PERIOD_NS for i in range(14) if i != 8]
    assert (camera['unpaired'], camera['missing'], camera['lost_by_stamp']) == ('1', '0', '0')
    assert (wrist['unpaired'], wrist['missing'], wrist['lost_by_stamp']) == ('0', '1', '1'), \
        wrist
    assert wrist['camera_period_s'] == '0.1000', wrist


def test_the_managed_monitor_makes_and_destroys_every_cameras_entities(
        two_camera_memory: Path, two_camera_scenes: Path, tmp_path: Path) -> None:
    """`monitor --lifecycle` with two cameras: configure subscribes both and makes both
    heatmaps, cleanup destroys them all, a configure again makes them afresh, and frame sets
    are scored after each activation."""
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState
    demo = _demo(two_camera_memory, two_camera_scenes / 'demos')
    domain = next_domain_id()
    args = ['--lifecycle', '--ros-args', '-p', f'memory:={two_camera_memory}', '-p',
            'device:=cpu', '-p', IMAGE_TOPICS]

    def transition(robot: Robot, kind: int) -> bool:
        request = ChangeState.Request(transition=Transition(id=kind))
        return bool(robot.call(ChangeState, '/fidel/change_state', request, timeout=120).success)

    def subscribed() -> list[int]:
        return [robot.images[c].get_subscription_count() for c in CAMERAS]

    with Robot(domain, two_camera_memory) as robot, \
            NodeProcess('fidel_ros.ros.monitor', args, domain, tmp_path) as node:
        for round_ in range(2):
            assert transition(robot, Transition.TRANSITION_CONFIGURE), node.output()
            assert wait_for(lambda: subscribed() == [1, 1], 20), subscribed()
            assert [robot.node.count_publishers(f'/fidel/{c}/heatmap') for c in CAMERAS] == \
                [1, 1]
            assert transition(robot, Transition.TRANSITION_ACTIVATE), node.output()
            assert wait_for(lambda: robot.node.count_publishers('/fidel/score') == 1 and
                            robot.images['wrist'].get_subscription_count() == 1, 20)
            time.sleep(0.5)  # the score subscription matched on both sides
            stamp = START_NS + round_ * PERIOD_NS
            robot.send(stamp, {c: demo['rgb'][c][round_] for c in CAMERAS},
                       demo['joints'][round_])
            assert wait_for(lambda: robot.count() == round_ + 1, 30), node.output()
            assert _stamp(robot.scores[-1]) == stamp
            assert transition(robot, Transition.TRANSITION_DEACTIVATE)
            assert transition(robot, Transition.TRANSITION_CLEANUP)
            assert wait_for(lambda: subscribed() == [0, 0], 20), subscribed()
            assert wait_for(lambda: robot.node.count_publishers('/fidel/wrist/heatmap') == 0,
                            20)
        assert node.stop(timeout=10) == 0, node.output()
        assert 'Traceback' not in node.output(), node.output()
