"""The monitor node: start-up errors, bad frames, parameters and reset (real processes)."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip('rclpy')

from ros_helpers import (REPO, NodeProcess, RosPeer, demo_episode, next_domain_id,  # noqa: E402
                         run_module, wait_for)

pytestmark = pytest.mark.ros
MODULE = 'fidel_ros.ros.monitor'


def test_help() -> None:
    out = run_module(MODULE, ['--help'], next_domain_id())
    assert out.returncode == 0 and 'memory' in out.stdout


@pytest.mark.parametrize('params, message', [
    ([], 'parameter memory is required'),
    (['--params-file', str(REPO / 'config' / 'monitor.yaml')], 'parameter memory is required'),
    (['-p', 'memory:=/nonexistent', '-p', 'threshold_rule:=median'], 'cp_space, cp_time'),
    (['-p', 'memory:=/nonexistent', '-p', 'patch_fraction:=2.0'], 'patch_fraction'),
    (['-p', 'memory:=/nonexistent', '-p', 'patch_fraction:=1.0'], 'in [0, 1)'),
    (['-p', 'memory:=/nonexistent', '-p', 'torch_threads:=0'], 'torch_threads must be'),
    (['-p', 'memory:=/nonexistent', '-p', 'vlm.on_error:=panic'], 'on_error'),
    (['-p', 'memory:=/nonexistent', '-p', 'vlm.cooldown:=-1.0'], 'vlm.cooldown'),
    (['-p', 'memory:=/nonexistent', '-p', 'vlm.min_consecutive:=0'], 'vlm.min_consecutive'),
    (['-p', 'memory:=/nonexistent', '-p', 'vlm.clip_frames:=0'], 'vlm.clip_frames must be'),
    # a misspelt name, which rclpy ignores: the setting would stay at its default (off)
    (['-p', 'memory:=/nonexistent', '-p', 'input_timeout:=1.0'],
     'no parameter input_timeout (did you mean input_timeout_s?)'),
    (['-p', 'memory:=/nonexistent', '--params-file',
      str(REPO / 'test' / 'data' / 'misspelt_params.yaml')],
     'no parameter vlm.timout (did you mean vlm.timeout?)'),
    (['-p', 'memory:=/nonexistent', '-p', 'device:=gpu'], 'cpu, cuda, cuda:N or auto'),
    (['-p', 'memory:=/nonexistent', '-p', 'vlm.backend:=openai',
      '-p', 'vlm.url:=ftp://gpu-box/v1'], 'not an http(s) URL'),
    # ROS arguments rclpy cannot parse
    (['-p'], 'bad ROS arguments'),
    (['--params-file', '/nonexistent/monitor.yaml'], 'bad ROS arguments'),
])
def test_cannot_start_exits_non_zero_with_a_message(params: list[str], message: str) -> None:
    out = run_module(MODULE, ['--ros-args', *params], next_domain_id())
    assert out.returncode == 2, out.stderr
    assert message in out.stderr and 'Traceback' not in out.stderr + out.stdout


@pytest.mark.parametrize('content', [None, b'not a memory at all'])
def test_a_memory_that_cannot_load_holds_the_stop(content: bytes | None, tmp_path: Path) -> None:
    # Policy: the node stays up in the cannot-score state, failure=true (heartbeat on),
    # diagnostics ERROR naming the file; a bad setting instead exits 2 (test above).
    bad = tmp_path / 'memory.fidel'
    if content is not None:
        bad.write_bytes(content)
    domain = next_domain_id()
    args = ['--ros-args', '-p', f'memory:={bad}', '-p', 'heartbeat_period_s:=0.2']
    with MonitorPeer(domain, bad) as peer, NodeProcess(MODULE, args, domain, tmp_path) as node:
        assert node.wait_output('cannot score', 60), node.output()
        assert wait_for(lambda: peer.failure and peer.failure[-1] is True, 20), node.output()
        count = len(peer.failure)
        assert wait_for(lambda: len(peer.failure) >= count + 3, 5)  # the heartbeat goes on
        assert all(peer.failure[count:])
        assert node.proc.poll() is None
        assert str(bad) in node.output() and 'Traceback' not in node.output()


def _unloadable_memory(kind: str, tmp_path: Path, memory_path: Path) -> Path:
    """A memory path the monitor cannot load, of the given kind."""
    bad = tmp_path / 'memory.safetensors'
    if kind == 'directory':
        bad.mkdir()
    elif kind == 'fifo':
        os.mkfifo(bad)
    elif kind == 'empty':
        bad.write_bytes(b'')
    elif kind == 'not a memory':
        bad.write_bytes(b'not a memory at all')
    elif kind == 'a header field of the wrong type':  # with a valid checksum
        from fidel_ros.core.memory.file import load_memory, save_memory
        memory = load_memory(memory_path)
        memory.metadata['joint_names'] = 7
        save_memory(memory, bad)
    return bad


@pytest.mark.parametrize('lifecycle', [False, True], ids=['plain', 'lifecycle'])
@pytest.mark.parametrize('kind', ['missing', 'directory', 'fifo', 'empty', 'not a memory',
                                  'a header field of the wrong type'])
def test_failure_is_true_from_the_first_message_of_a_monitor_that_cannot_load_its_memory(
        kind: str, lifecycle: bool, memory_path: Path, tmp_path: Path) -> None:
    """Subscribed (transient local) before the monitor starts: the first ~/failure it
    publishes is true, and so is every heartbeat after it; it stays up, failing closed, and
    says why in one line."""
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState
    bad = _unloadable_memory(kind, tmp_path, memory_path)
    domain = next_domain_id()
    args = ['--lifecycle'] * lifecycle + ['--ros-args', '-p', f'memory:={bad}',
                                          '-p', 'heartbeat_period_s:=0.2']
    with MonitorPeer(domain, bad) as peer, NodeProcess(MODULE, args, domain, tmp_path) as node:
        if lifecycle:
            change = ChangeState.Request(
                transition=Transition(id=Transition.TRANSITION_CONFIGURE))
            # A failed configure leaves the node unconfigured: configuring again is harmless.
            assert not peer.call(ChangeState, '/fidel/change_state', change, timeout=60,
                                 resend_s=5).success
        assert node.wait_output('cannot score', 60), node.output()
        assert wait_for(lambda: len(peer.failure) >= 3, 10), (peer.failure, node.output())
        assert peer.failure[0] is True and all(peer.failure), peer.failure
        assert node.proc.poll() is None
        assert str(bad) in node.output() and 'Traceback' not in node.output()


class MonitorPeer(RosPeer):
    """Publishes camera frames; records the monitor's scores and diagnostics."""

    def __init__(self, domain: int, memory: Path | str = '') -> None:
        super().__init__(domain, 'monitor_peer')
        self.memory = str(memory)  # tells our monitor's diagnostics from any other's
        from diagnostic_msgs.msg import DiagnosticArray
        from fidel_msgs.msg import AnomalyScore
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import Image
        from std_msgs.msg import Bool
        self.image_pub = self.node.create_publisher(Image, '/camera/image_raw', 10)
        self.scores: list[Any] = []
        self.heatmaps: list[Any] = []
        self.diagnostics: list[dict[str, str]] = []
        self.failure: list[bool] = []
        self._outputs = [
            self.node.create_subscription(Image, '/fidel/heatmap', self.heatmaps.append, 10),
            self.node.create_subscription(AnomalyScore, '/fidel/score', self._on_score, 100)]
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 10)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.node.create_subscription(Bool, '/fidel/failure',
                                      lambda m: self.failure.append(m.data), latched)

    def _on_score(self, msg: Any) -> None:
        with self.lock:
            self.scores.append(msg)

    def _on_diag(self, msg: Any) -> None:
        for status in msg.status:
            if status.name == '/fidel: monitor' and status.hardware_id == self.memory:
                values = {kv.key: kv.value for kv in status.values}
                values['_level'] = str(ord(status.level))
                values['_message'] = status.message
                with self.lock:
                    self.diagnostics.append(values)

    def last_diag(self) -> dict[str, str]:
        with self.lock:
            return self.diagnostics[-1] if self.diagnostics else {}

    def matched(self, inputs: tuple[str, ...] = ('input',)) -> bool:
        """Both directions are matched: the monitor's diagnostics say its subscriptions
        (``inputs``: 'input', 'joint') see a publisher, and our score and heatmap
        subscriptions see its publishers. A frame sent before the node's subscription has
        matched us is lost (best effort), as is a score published before ours match it."""
        diag = self.last_diag()
        return all(int(diag.get(f'{name}_publishers', '0')) > 0 for name in inputs) and \
            all(sub.get_publisher_count() > 0 for sub in self._outputs)

    def publish(self, stamp_ns: int, rgb: np.ndarray | None = None, **fields: Any) -> None:
        from sensor_msgs.msg import Image
        msg = Image()
        msg.header.frame_id = 'cam'
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        if rgb is not None:
            msg.height, msg.width = rgb.shape[:2]
            msg.encoding, msg.step = 'rgb8', rgb.shape[1] * 3
            msg.data = rgb.tobytes()
        for name, value in fields.items():
            setattr(msg, name, value)
        self.image_pub.publish(msg)


def _set_params(peer: MonitorPeer, **values: Any) -> list[Any]:
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter
    request = SetParameters.Request(
        parameters=[Parameter(k.replace('__', '.'), value=v).to_parameter_msg()
                    for k, v in values.items()])
    return list(peer.call(SetParameters, '/fidel/set_parameters', request).results)


def _get_params(peer: MonitorPeer, *names: str) -> list[Any]:
    from rcl_interfaces.srv import GetParameters
    from rclpy.parameter import parameter_value_to_python
    answer = peer.call(GetParameters, '/fidel/get_parameters', GetParameters.Request(names=names))
    return [parameter_value_to_python(value) for value in answer.values]


def test_bad_frames_are_counted_and_the_node_keeps_running(memory_path: Path, demos_dir: Path,
                                                           tmp_path: Path) -> None:
    from std_srvs.srv import Trigger
    good = demo_episode(memory_path, demos_dir)[0][0]
    h, w = good.shape[:2]
    domain = next_domain_id()
    args = ['--ros-args', '-p', f'memory:={memory_path}', '-r', 'image:=/camera/image_raw']
    with MonitorPeer(domain, memory_path) as peer, \
            NodeProcess(MODULE, args, domain, tmp_path) as node:
        assert node.wait_output('monitoring', 90), node.output()
        assert wait_for(peer.matched, 30), (peer.last_diag(), node.output())
        assert wait_for(lambda: peer.failure and not any(peer.failure), 10)
        peer.publish(1_000_000_000, good)
        assert wait_for(lambda: len(peer.scores) == 1, 30), node.output()
        score = peer.scores[0]
        assert (score.header.stamp.sec, score.header.stamp.nanosec) == (1, 0)
        assert score.header.frame_id == 'cam' and np.isfinite(score.score)
        assert score.latency_s > 0 and score.rule == 'cp_fused'  # the default rule
        assert np.isfinite(score.transport_cost) and np.isfinite(score.threshold)
        assert wait_for(lambda: len(peer.heatmaps) == 1, 10)
        heatmap = peer.heatmaps[0]
        assert (heatmap.height, heatmap.width, heatmap.encoding) == (h, w, 'rgb8')
        assert heatmap.header.stamp == score.header.stamp and heatmap.header.frame_id == 'cam'

        bad = [
            dict(rgb=good, encoding='nv21'),                       # unsupported encoding
            dict(rgb=np.zeros((h // 2, w // 2, 3), np.uint8)),     # not the memory's size
            dict(rgb=None),                                        # empty
            dict(rgb=good, data=good.tobytes()[:-7]),              # truncated data
        ]
        for i, fields in enumerate(bad):
            peer.publish(2_000_000_000 + i, **fields)
            # one at a time: the node keeps only the newest frame, so a frame sent while it
            # is still busy with the previous one would be counted dropped, not skipped
            assert wait_for(lambda: peer.last_diag().get('skipped') == str(i + 1), 20), \
                peer.last_diag()
        peer.publish(3_000_000_000, good)
        assert wait_for(lambda: len(peer.scores) == 2, 30), node.output()
        assert wait_for(lambda: (peer.last_diag().get('skipped'), peer.last_diag().get('scored'))
                        == ('4', '2'), 10), peer.last_diag()
        diag = peer.last_diag()
        assert int(diag['received']) == 6, diag
        assert int(diag['scored']) + int(diag['dropped']) + int(diag['skipped']) == 6
        for kind in ('encoding', 'size', 'empty', 'corrupt'):
            assert kind in diag['skip_reasons']
        assert node.proc.poll() is None
        log = node.output()
        assert 'unsupported image encoding' in log and 'Traceback' not in log

        # runtime parameters: allowed ones change, the others are refused with a reason
        results = _set_params(peer, patch_fraction=0.5, debounce=2, heatmap__every_n=3)
        assert all(r.successful for r in results), results
        refused = _set_params(peer, search='full')[0]
        assert not refused.successful and refused.reason
        assert not _set_params(peer, debounce=0)[0].successful
        # patch_fraction: what conformal accepts, [0, 1) or -1; a refusal says why
        refused = _set_params(peer, patch_fraction=1.0)[0]
        assert not refused.successful and '[0, 1)' in refused.reason
        assert _set_params(peer, patch_fraction=-1.0)[0].successful

        response = peer.call(Trigger, '/fidel/reset', Trigger.Request())
        assert response.success and 'episode 1' in response.message
        assert node.stop(timeout=10) == 0, node.output()
        assert 'Traceback' not in node.output()


def test_conversions_round_trip() -> None:
    from std_msgs.msg import Header

    from fidel_ros.io.images import image_msg_to_rgb
    from fidel_ros.io.results import camera_score_fields, score_fields
    from fidel_ros.runtime.frame_result import CameraResult, FrameResult
    from fidel_ros.ros import conversions as conv
    header = Header(frame_id='cam')
    header.stamp.sec, header.stamp.nanosec = 12, 345
    rgb = np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    msg = conv.rgb_to_image_msg(rgb, header)
    assert conv.header_stamp_ns(msg.header) == 12_000_000_345 and msg.header is not header
    np.testing.assert_array_equal(image_msg_to_rgb(msg), rgb)
    cameras = (CameraResult('camera', 1.5, 1.0, 0.1, np.zeros((2, 2), np.float32), 0.5),
               CameraResult('wrist', 2.5, 2.0, 0.3, np.zeros((2, 2), np.float32), 0.7))
    result = FrameResult(
        stamp_ns=0, score=3.5, threshold=2.0, rule='cp_space', memory_step=7, progress=0.5,
        patch_fraction_threshold=0.2, joint_score=float('nan'), anomaly=True,
        anomaly_cp_time=None, anomaly_cp_space=True, anomaly_cp_fused=None,
        anomaly_gaussian=None, anomaly_global_quantile=None, cameras=cameras, latency_s=0.01,
        encode_s=0.0, score_s=0.0, elapsed_s=0.1)
    parts = conv.camera_scores(camera_score_fields(result, {'wrist/visual': 1.25}))
    score = conv.score_msg(header, score_fields(result, 0.25), 'wrist/visual', parts)
    # each camera's part, in the memory's order; the message's own fields the first camera's
    assert [(c.camera, c.transport_cost, c.transport_cost_mean, c.patch_fraction)
            for c in score.cameras] == [('camera', 1.5, 1.0, pytest.approx(0.1)),
                                        ('wrist', 2.5, 2.0, pytest.approx(0.3))]
    assert score.channel == 'wrist/visual' and score.cameras[1].visual == 1.25
    assert np.isnan(score.cameras[0].visual) and np.isnan(score.cameras[1].place)
    assert (score.transport_cost, score.memory_step, score.anomaly,
            score.anomaly_cp_space) == (1.5, 7, True, True)
    assert (score.rule, score.threshold, score.score) == ('cp_space', 2.0, 3.5)
    assert score.elapsed_s == pytest.approx(0.1)
    assert np.isnan(score.joint_score) and score.latency_s == 0.25
    # rules the pipeline did not decide (no compare_rules) are false on the message
    assert not (score.anomaly_cp_fused or score.anomaly_cp_time or score.anomaly_gaussian
                or score.anomaly_global_quantile)
    event = conv.event_msg(header, 'benign', False, 1.5, 7, 'why', 'fixed', 'timeout', 3.0,
                           current_rgb=rgb)
    assert event.verdict == event.VERDICT_BENIGN and event.error == 'timeout'
    assert event.current_image.format == 'jpeg' and len(event.reference_image.data) == 0
    from fidel_ros.core.images import compressed_to_rgb
    assert compressed_to_rgb(bytes(event.current_image.data)).shape == rgb.shape


def test_lifecycle_configure_fails_cleanly_without_memory(tmp_path: Path) -> None:
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetState
    domain = next_domain_id()
    args = ['--lifecycle', '--ros-args', '-p', 'memory:=/nonexistent/memory.fidel']
    with MonitorPeer(domain) as peer, NodeProcess(MODULE, args, domain, tmp_path) as node:
        state = peer.call(GetState, '/fidel/get_state', GetState.Request(), timeout=30)
        assert state.current_state.label == 'unconfigured'
        change = ChangeState.Request(transition=Transition(id=Transition.TRANSITION_CONFIGURE))
        assert not peer.call(ChangeState, '/fidel/change_state', change).success
        assert node.wait_output('does not exist'), node.output()
        state = peer.call(GetState, '/fidel/get_state', GetState.Request())
        assert state.current_state.label == 'unconfigured' and node.proc.poll() is None
        assert wait_for(lambda: peer.failure and peer.failure[-1] is True, 10)  # stop held
        assert node.stop(timeout=10) == 0, node.output()
        assert 'Traceback' not in node.output()


def test_lifecycle_configure_loads_and_activate_starts_scoring(memory_path: Path,
                                                               demos_dir: Path,
                                                               tmp_path: Path) -> None:
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState
    good = demo_episode(memory_path, demos_dir)[0][0]
    domain = next_domain_id()
    # input_timeout_s: the silence after the one frame that latches the failure, long
    # enough that the frame is scored and reported well within it
    timeout_s = 5.0
    args = ['--lifecycle', '--ros-args', '-p', f'memory:={memory_path}',
            '-r', 'image:=/camera/image_raw', '-p', f'input_timeout_s:={timeout_s}']

    def transition(peer: MonitorPeer, kind: int) -> bool:
        request = ChangeState.Request(transition=Transition(id=kind))
        return peer.call(ChangeState, '/fidel/change_state', request, timeout=60).success

    with MonitorPeer(domain, memory_path) as peer, \
            NodeProcess(MODULE, args, domain, tmp_path) as node:
        assert transition(peer, Transition.TRANSITION_CONFIGURE), node.output()
        assert wait_for(lambda: peer.image_pub.get_subscription_count() > 0, 20)
        peer.publish(1_000_000_000, good)
        # configured, not active: frames are ignored, nothing is published but the latched
        # failure state (the heartbeat)
        assert wait_for(lambda: bool(peer.failure), 10) and not any(peer.failure)
        time.sleep(1.5)  # what an active node would have scored by now
        assert peer.scores == [] and peer.diagnostics == []
        assert transition(peer, Transition.TRANSITION_ACTIVATE)
        assert wait_for(peer.matched, 30), (peer.last_diag(), node.output())
        peer.publish(2_000_000_000, good)
        assert wait_for(lambda: len(peer.scores) == 1, 30), node.output()
        assert peer.scores[0].header.stamp.sec == 2
        assert not any(peer.failure), peer.last_diag()  # neither activating nor the frame
        # the camera goes silent while active: after input_timeout_s the failure latches
        assert wait_for(lambda: peer.failure[-1] is True, 3 * timeout_s), node.output()
        assert wait_for(lambda: 'no usable frame on /camera/image_raw' in
                        peer.last_diag().get('stop_reason', ''), 5), peer.last_diag()
        assert transition(peer, Transition.TRANSITION_DEACTIVATE)
        assert transition(peer, Transition.TRANSITION_CLEANUP)
        assert node.stop(timeout=10) == 0, node.output()
        assert 'Traceback' not in node.output()


def test_compressed_transport(memory_path: Path, demos_dir: Path, tmp_path: Path) -> None:
    from sensor_msgs.msg import CompressedImage

    from fidel_ros.core.images import rgb_to_jpeg
    good = demo_episode(memory_path, demos_dir)[0][0]
    domain = next_domain_id()
    # image_transport's naming: <image>/compressed
    args = ['--ros-args', '-p', f'memory:={memory_path}', '-p', 'image_transport:=compressed',
            '-r', 'image:=/camera/image_raw']
    with MonitorPeer(domain, memory_path) as peer, \
            NodeProcess(MODULE, args, domain, tmp_path) as node:
        jpeg_heatmaps: list[Any] = []
        jpeg_heatmaps_sub = peer.node.create_subscription(
            CompressedImage, '/fidel/heatmap/compressed', jpeg_heatmaps.append, 10)
        pub = peer.node.create_publisher(CompressedImage, '/camera/image_raw/compressed', 10)
        assert node.wait_output('monitoring', 90), node.output()
        # discovery completes on both sides before the first (best-effort) frame
        assert wait_for(lambda: peer.matched() and jpeg_heatmaps_sub.get_publisher_count() > 0,
                        30), (peer.last_diag(), node.output())

        def send(sec: int, data: bytes) -> None:
            msg = CompressedImage(format='jpeg', data=data)
            msg.header.stamp.sec = sec
            pub.publish(msg)

        # one frame at a time (the node keeps only the newest)
        send(1, b'\xff\xd8 not really a jpeg')
        assert wait_for(lambda: 'corrupt: 1' in peer.last_diag().get('skip_reasons', ''), 20), \
            peer.last_diag()
        send(2, rgb_to_jpeg(good, 95))
        assert wait_for(lambda: len(peer.scores) == 1, 30), node.output()
        assert peer.scores[0].header.stamp.sec == 2
        # the heatmap as JPEG, with the camera's header, for Foxglove / RViz
        assert wait_for(lambda: len(jpeg_heatmaps) == 1, 10)
        from fidel_ros.core.images import compressed_to_rgb
        assert jpeg_heatmaps[0].format == 'jpeg' and jpeg_heatmaps[0].header.stamp.sec == 2
        assert compressed_to_rgb(bytes(jpeg_heatmaps[0].data)).shape == good.shape


def test_a_joint_state_after_its_frame_is_paired_on_the_first_frame_of_an_episode(
        memory_path: Path, demos_dir: Path, tmp_path: Path) -> None:
    """The driver sends the joint state 40 ms after its frame, on the first frame of an
    episode, also after the joint stream paused between two episodes: each frame is scored
    with its own state, also when no state has come in the last second."""
    from sensor_msgs.msg import JointState
    from std_srvs.srv import Trigger
    from fidel_ros.sim.toy import JOINT_NAMES
    frames, joints = demo_episode(memory_path, demos_dir)
    domain = next_domain_id()
    # joint_slop_s, the longest wait for the state, far above the 40 ms it comes after its
    # frame (the frames' stamps are 100 ms apart: the nearest state is still the frame's own)
    args = ['--ros-args', '-p', f'memory:={memory_path}', '-r', 'image:=/camera/image_raw',
            '-p', 'joint_slop_s:=1.0', '-p', 'heatmap.enabled:=false']
    with MonitorPeer(domain, memory_path) as peer, \
            NodeProcess(MODULE, args, domain, tmp_path) as node:
        joint_pub = peer.node.create_publisher(JointState, '/joint_states', 10)

        def send_joints(stamp_ns: int, positions: np.ndarray) -> None:
            msg = JointState(name=list(JOINT_NAMES), position=[float(x) for x in positions])
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
            joint_pub.publish(msg)

        assert node.wait_output('monitoring', 90), node.output()
        assert wait_for(lambda: peer.matched(('input', 'joint')), 30), \
            (peer.last_diag(), node.output())
        assert wait_for(lambda: peer.failure and not any(peer.failure), 10)
        for episode, start_ns in enumerate((1_000_000_000, 60_000_000_000)):
            if episode:
                time.sleep(1.5)   # the joint stream pauses between the two episodes
                assert peer.call(Trigger, '/fidel/reset', Trigger.Request()).success
            for i in range(3):
                stamp = start_ns + i * 100_000_000
                peer.publish(stamp, frames[i])
                time.sleep(0.04)
                send_joints(stamp, joints[i])
                # the next frame once this one is scored (a frame that came while the node
                # is busy would be dropped: only the newest is kept)
                n = 3 * episode + i + 1
                assert wait_for(lambda: len(peer.scores) == n, 30), node.output()
        assert wait_for(lambda: peer.last_diag().get('scored') == '6', 10), peer.last_diag()
        assert peer.last_diag()['without_joints'] == '0', peer.last_diag()
        assert all(np.isfinite(s.joint_score) for s in peer.scores), \
            [s.joint_score for s in peer.scores]
        assert node.stop(timeout=10) == 0, node.output()


def test_a_value_set_before_configure_is_refused_at_once_with_the_tables_reason(
        memory_path: Path, tmp_path: Path) -> None:
    """`ros2 param set` on an unconfigured managed monitor: a value the parameter table
    refuses is refused when it is set, naming the range or the choices, and not stored (it
    was stored, and refused first by configure); the values it accepts are stored and
    configure takes them."""
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState
    domain = next_domain_id()
    args = ['--lifecycle', '--ros-args', '-p', f'memory:={memory_path}']
    with MonitorPeer(domain, memory_path) as peer, \
            NodeProcess(MODULE, args, domain, tmp_path) as node:
        refused = _set_params(peer, debounce=0)[0]
        assert not refused.successful and 'debounce must be in [1, inf), got 0' in refused.reason
        refused = _set_params(peer, patch_fraction=1.0)[0]
        assert not refused.successful and 'patch_fraction must be in [0, 1)' in refused.reason
        assert _get_params(peer, 'debounce', 'patch_fraction') == [1, -1.0]  # not stored
        results = _set_params(peer, debounce=3, patch_fraction=0.5)
        assert all(r.successful for r in results), results
        assert _get_params(peer, 'debounce', 'patch_fraction') == [3, 0.5]
        change = ChangeState.Request(transition=Transition(id=Transition.TRANSITION_CONFIGURE))
        assert peer.call(ChangeState, '/fidel/change_state', change, timeout=60,
                         resend_s=5).success, node.output()
        assert 'Traceback' not in node.output()


def test_a_runtime_parameter_change_takes_effect_from_the_next_frame(
        memory_path: Path, demos_dir: Path, tmp_path: Path) -> None:
    """Runtime parameters change the settings whole, between two frames: the frame scored
    after a change has the new patch fraction and heatmap setting, and the calibrated
    fraction comes back with -1."""
    frames = demo_episode(memory_path, demos_dir)[0]
    domain = next_domain_id()
    args = ['--ros-args', '-p', f'memory:={memory_path}', '-r', 'image:=/camera/image_raw']
    with MonitorPeer(domain, memory_path) as peer, \
            NodeProcess(MODULE, args, domain, tmp_path) as node:
        assert node.wait_output('monitoring', 90), node.output()
        assert wait_for(peer.matched, 30), (peer.last_diag(), node.output())

        def score(i: int) -> Any:
            peer.publish((i + 1) * 1_000_000_000, frames[i])
            assert wait_for(lambda: len(peer.scores) == i + 1, 30), node.output()
            return peer.scores[i]

        calibrated = score(0).patch_fraction_threshold
        assert wait_for(lambda: len(peer.heatmaps) == 1, 10)
        assert all(r.successful for r in _set_params(peer, patch_fraction=0.5,
                                                     heatmap__enabled=False))
        assert score(1).patch_fraction_threshold == pytest.approx(0.5)
        assert _set_params(peer, heatmap__enabled=True)[0].successful
        score(2)
        # the heatmaps come in order after their scores: the second is the third frame's,
        # so the second frame had none
        assert wait_for(lambda: len(peer.heatmaps) == 2, 10)
        assert [h.header.stamp.sec for h in peer.heatmaps] == [1, 3]
        assert _set_params(peer, patch_fraction=-1.0)[0].successful
        assert score(3).patch_fraction_threshold == pytest.approx(calibrated)
        assert calibrated != pytest.approx(0.5)
        assert node.stop(timeout=10) == 0, node.output()
        assert 'Traceback' not in node.output()


def test_a_memory_file_overwritten_under_the_running_monitor_is_not_read_again(
        memory_path: Path, demos_dir: Path, tmp_path: Path) -> None:
    """The memory is read whole at configure: copying another file over it in place (cp)
    while the monitor runs leaves the loaded memory scoring (it died of SIGBUS when the
    tensors stayed mapped from the file)."""
    frames = demo_episode(memory_path, demos_dir)[0]
    memory = tmp_path / 'memory.safetensors'
    memory.write_bytes(memory_path.read_bytes())
    domain = next_domain_id()
    args = ['--ros-args', '-p', f'memory:={memory}', '-r', 'image:=/camera/image_raw',
            '-p', 'heatmap.enabled:=false']
    with MonitorPeer(domain, memory) as peer, \
            NodeProcess(MODULE, args, domain, tmp_path) as node:
        assert node.wait_output('monitoring', 90), node.output()
        assert wait_for(peer.matched, 30), (peer.last_diag(), node.output())
        peer.publish(10**9, frames[0])
        assert wait_for(lambda: len(peer.scores) == 1, 30), node.output()
        memory.write_bytes(b'not a memory any more')  # truncated and rewritten in place
        for i in range(1, 4):
            peer.publish((i + 1) * 10**9, frames[i])
            assert wait_for(lambda: len(peer.scores) == i + 1, 30), \
                (node.proc.poll(), node.output())
        assert node.proc.poll() is None and not any(peer.failure)
        assert node.stop(timeout=10) == 0, node.output()
        assert 'Traceback' not in node.output()


@pytest.mark.parametrize('lifecycle', [False, True], ids=['unmanaged', 'managed'])
def test_a_monitor_killed_while_latched_comes_back_latched_until_reset(
        lifecycle: bool, memory_path: Path, tmp_path: Path) -> None:
    """The e-stop convention across a crash: a failure latched (here by the input timeout)
    is on disk; the monitor SIGKILLed and started again says failure from its first message,
    why, in every state (managed: before any configure); ~/reset clears it and the file. A
    deliberate stop (SIGINT) while latched removes the file: the next start is not latched."""
    from std_srvs.srv import Trigger
    latch = tmp_path / 'state' / 'fidel.failure_latch.json'
    domain = next_domain_id()
    base = ['--ros-args', '-p', f'memory:={memory_path}', '-p', 'heartbeat_period_s:=0.2',
            '-p', f'failure_latch_file:={latch}']
    timed_out = base + ['-p', 'input_timeout_s:=1.0']
    with MonitorPeer(domain, memory_path) as peer, \
            NodeProcess(MODULE, timed_out, domain, tmp_path, name='first') as first:
        assert wait_for(lambda: peer.failure[-1:] == [True], 60), (peer.failure, first.output())
        assert 'input_timeout_s' in first.output() and latch.is_file()
        first.proc.kill()  # no shutdown of any kind
        first.proc.wait(timeout=10)
    restarted = ['--lifecycle'] * lifecycle + base
    with MonitorPeer(domain, memory_path) as peer, \
            NodeProcess(MODULE, restarted, domain, tmp_path, name='second') as second:
        assert wait_for(lambda: len(peer.failure) >= 3, 60), (peer.failure, second.output())
        assert all(peer.failure), peer.failure
        assert second.wait_output('FAILURE latched before this monitor started', 10)
        assert 'input_timeout_s' in second.output().split('before this monitor started')[1]
        if not lifecycle:
            assert wait_for(lambda: 'before this monitor started' in
                            peer.last_diag().get('stop_reason', ''), 10), peer.last_diag()
            assert peer.last_diag()['latch_file'] == str(latch)
            assert peer.call(Trigger, '/fidel/reset', Trigger.Request()).success
            assert wait_for(lambda: peer.failure[-1:] == [False], 10), peer.failure
            assert not latch.exists()
    if lifecycle:
        return
    with MonitorPeer(domain, memory_path) as peer:
        with NodeProcess(MODULE, timed_out, domain, tmp_path, name='third') as third:
            latched = wait_for(lambda: peer.failure[-1:] == [True], 60)
            assert latched, (peer.failure, third.output())
            assert latch.is_file()
            assert third.stop() == 0  # SIGINT: a deliberate stop
        assert not latch.exists(), third.output()
        assert 'a deliberate stop, so the next start is not latched' in third.output()
    with MonitorPeer(domain, memory_path) as peer, \
            NodeProcess(MODULE, base, domain, tmp_path, name='fourth') as fourth:
        assert wait_for(lambda: len(peer.failure) >= 3, 60), (peer.failure, fourth.output())
        assert not any(peer.failure), peer.failure
