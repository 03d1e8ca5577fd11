"""Deployment on a robot: namespaces, the fail-safe stop, honest health, time, launch.

Real processes over localhost DDS: the monitor and the stop bridge run as their own
processes under a namespace; this test process plays the camera, the joint states, the
clock and the robot's stop service.
"""

from __future__ import annotations

import importlib.util
import os
import signal
import sys
import time
import types
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip('rclpy')

from ros_helpers import (REPO, NodeProcess, RosPeer, demo_episode, next_domain_id,  # noqa: E402
                         wait_for, with_anomaly)

pytestmark = pytest.mark.ros
MONITOR = 'fidel_ros.ros.monitor'
BRIDGE = 'fidel_ros.ros.stop_bridge'
STALE = 3


class RobotPeer(RosPeer):
    """Camera, joint states, clock and the stop service of a robot in namespace ``ns``."""

    def __init__(self, domain: int, ns: str) -> None:
        super().__init__(domain, 'robot_peer')
        from diagnostic_msgs.msg import DiagnosticArray
        from fidel_msgs.msg import AnomalyScore, FailureEvent
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import Image, JointState
        from std_msgs.msg import Bool
        from std_srvs.srv import Trigger
        self.ns = ns
        self.image_pub = self.node.create_publisher(Image, f'{ns}/camera/image_raw', 10)
        self.joint_pub = self.node.create_publisher(JointState, f'{ns}/joint_states', 10)
        self.clock_pub = self.node.create_publisher(Clock, '/clock', 10)
        self.stops: list[float] = []
        self.node.create_service(Trigger, f'{ns}/stop', self._on_stop)
        self.scores: list[Any] = []
        self.events: list[Any] = []
        self.failure: list[bool] = []
        self.diagnostics: dict[str, list[tuple[Any, dict[str, str]]]] = {}
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.score_sub = self.node.create_subscription(
            AnomalyScore, f'{ns}/fidel/score', self._keep(self.scores), 100)
        self.node.create_subscription(FailureEvent, f'{ns}/fidel/events',
                                      self._keep(self.events), 10)
        self.node.create_subscription(Bool, f'{ns}/fidel/failure',
                                      lambda m: self._keep(self.failure)(m.data), latched)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 50)

    def _keep(self, target: list) -> Any:
        def keep(item: Any) -> None:
            with self.lock:
                target.append(item)
        return keep

    def _on_stop(self, request: Any, response: Any) -> Any:
        with self.lock:
            self.stops.append(time.monotonic())
        response.success, response.message = True, 'stopped'
        return response

    def _on_diag(self, msg: Any) -> None:
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            values['_level'] = str(ord(status.level))
            values['_message'] = status.message
            with self.lock:
                self.diagnostics.setdefault(status.name, []).append((msg.header.stamp, values))

    def scored(self) -> int:
        with self.lock:
            return len(self.scores)

    def frame_scored(self, stamp_ns: int, rgb: np.ndarray, joints: np.ndarray | None = None,
                     names: list[str] | None = None, timeout: float = 30.0) -> bool:
        """Send a frame (see ``frame``) and wait until it is scored: the node keeps only the
        newest frame, and one sent while it is busy would be dropped."""
        before = self.scored()
        self.frame(stamp_ns, rgb, joints, names)
        return wait_for(lambda: self.scored() > before, timeout)

    def n_stops(self) -> int:
        with self.lock:
            return len(self.stops)

    def last_diag(self, name: str) -> dict[str, str]:
        with self.lock:
            entries = self.diagnostics.get(name, [])
            return entries[-1][1] if entries else {}

    def frame(self, stamp_ns: int, rgb: np.ndarray, joints: np.ndarray | None = None,
              names: list[str] | None = None) -> None:
        from sensor_msgs.msg import Image, JointState
        if joints is not None:
            state = JointState(name=list(names or []), position=[float(v) for v in joints])
            state.header.stamp.sec, state.header.stamp.nanosec = divmod(stamp_ns, 10**9)
            self.joint_pub.publish(state)
            time.sleep(0.02)  # the joint state first, as a driver publishing at a higher rate
        msg = Image(encoding='rgb8', height=rgb.shape[0], width=rgb.shape[1],
                    step=rgb.shape[1] * 3)
        msg.header.frame_id = 'camera'
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 10**9)
        msg.data = rgb.tobytes()
        self.image_pub.publish(msg)

    def clock(self, seconds: int) -> None:
        from rosgraph_msgs.msg import Clock
        msg = Clock()
        msg.clock.sec = seconds
        self.clock_pub.publish(msg)


@pytest.mark.timing
def test_namespaced_monitor_and_bridge_stop_once_then_fail_safe_on_sigkill(
        memory_path: Path, demos_dir: Path, tmp_path: Path) -> None:
    from fidel_ros.core.images import compressed_to_rgb
    from fidel_ros.sim.toy import JOINT_NAMES
    frames, joints = demo_episode(memory_path, demos_dir)
    names = list(JOINT_NAMES)
    assert joints[0] is not None and len(names) == joints[0].size
    domain, ns = next_domain_id(), '/robot1'
    idle_reset_s = 3.0  # far above the time a frame takes to be scored, on a loaded machine too
    monitor_args = ['--ros-args', '-r', f'__ns:={ns}', '--params-file',
                    str(REPO / 'config' / 'monitor.yaml'), '-p', f'memory:={memory_path}',
                    '-r', 'image:=camera/image_raw', '-p', f'idle_reset_s:={idle_reset_s}',
                    '-p', 'heartbeat_period_s:=0.2']
    bridge_args = ['--ros-args', '-r', f'__ns:={ns}', '--params-file',
                   str(REPO / 'config' / 'stop_bridge.yaml'), '-p', 'stop_service:=stop',
                   '-p', 'heartbeat_timeout_s:=1.0', '-p', 'startup_timeout_s:=60.0',
                   '-p', 'retry_initial_s:=0.2']
    status = f'{ns}/fidel: monitor'
    with RobotPeer(domain, ns) as peer, \
            NodeProcess(BRIDGE, bridge_args, domain, tmp_path) as bridge, \
            NodeProcess(MONITOR, monitor_args, domain, tmp_path) as monitor:
        assert bridge.wait_output(f'watching {ns}/fidel/failure'), bridge.output()
        assert monitor.wait_output(f'monitoring {ns}/camera/image_raw', 90), monitor.output()
        # no frames yet: the node says so, it does not report OK
        assert wait_for(lambda: peer.last_diag(status).get('_level') == '1', 10), \
            peer.diagnostics.keys()
        assert 'no frame received' in peer.last_diag(status)['_message']
        # both directions matched before the first (best-effort) frame: the node's camera and
        # joint subscriptions see our publishers, ours sees its score publisher
        assert wait_for(lambda: all(int(peer.last_diag(status).get(f'{name}_publishers', '0'))
                                    for name in ('input', 'joint'))
                        and peer.score_sub.get_publisher_count() > 0, 30), \
            peer.last_diag(status)

        # nominal frames, joint states named in another order; stamps 100 ms apart, and
        # three camera frames missing after the fifth; each frame once the one before is
        # scored
        reorder = names[::-1]
        stamps = [10**9 + i * 10**8 for i in (0, 1, 2, 3, 4, 8, 9)]
        for i, stamp in enumerate(stamps):
            assert peer.frame_scored(stamp, frames[i], joints[i][::-1], reorder), \
                monitor.output()
        # one frame whose joint state lacks a joint the memory knows
        stamp = 10**9 + 10 * 10**8
        assert peer.frame_scored(stamp, frames[7], joints[7][:-1], names[:-1]), monitor.output()
        # one frame whose nearest joint state (the previous one, 100 ms earlier) is outside
        # joint_slop_s (50 ms)
        assert peer.frame_scored(stamp + 10**8, frames[8]), monitor.output()
        assert peer.scored() == 9
        assert wait_for(lambda: peer.last_diag(status).get('scored') == '9', 5), \
            peer.last_diag(status)
        assert peer.last_diag(status).get('without_joints') == '2', peer.last_diag(status)
        diag = peer.last_diag(status)
        assert diag['lost_by_stamp'] == '3', diag
        assert 'input_hz' in diag and 'scored_hz' in diag
        with peer.lock:
            by_stamp = {(s.header.stamp.sec, s.header.stamp.nanosec): s for s in peer.scores}
            scores = list(peer.scores)
        lacking = {divmod(stamp, 10**9), divmod(stamp + 10**8, 10**9)}
        assert all(np.isnan(s.joint_score) for k, s in by_stamp.items() if k in lacking)
        assert all(np.isfinite(s.joint_score) for k, s in by_stamp.items() if k not in lacking)
        assert all(s.elapsed_s > 0 for s in scores[1:])
        assert {s.rule for s in scores} == {'cp_fused'} and not any(s.anomaly for s in scores)
        assert peer.n_stops() == 0

        # a failure: exactly one stop call, however many anomalous frames follow
        for i in range(9, 17):
            assert peer.frame_scored(10**9 + (3 + i) * 10**8, with_anomaly(frames[i])), \
                monitor.output()
        assert wait_for(lambda: peer.n_stops() == 1, 20), monitor.output() + bridge.output()
        assert wait_for(lambda: peer.failure and peer.failure[-1] is True, 5)
        time.sleep(1.5)  # heartbeats of the latched failure do not call it again
        assert peer.n_stops() == 1
        assert wait_for(lambda: len(peer.events) >= 1, 5)
        event = peer.events[0]
        assert event.current_image.format == 'jpeg' and event.heatmap_image.format == 'jpeg'
        assert compressed_to_rgb(bytes(event.current_image.data)).shape == frames[0].shape
        assert event.current_image.header.stamp == event.header.stamp

        # idle_reset_s starts a new episode but never clears the latch
        time.sleep(idle_reset_s + 0.3)
        peer.frame(10**9 + 30 * 10**8, frames[0])
        assert wait_for(lambda: peer.last_diag(status).get('episode') == '1', 5)
        assert peer.last_diag(status)['failure_latched'] == 'True'
        assert peer.failure[-1] is True and peer.n_stops() == 1
        # frames stop coming: STALE
        assert wait_for(lambda: peer.last_diag(status).get('_level') == str(STALE), 6)

        # the monitor dies without a word: the bridge stops the robot on the missing heartbeat,
        # not before heartbeat_timeout_s (1 s) less one heartbeat period (0.2 s) has passed
        killed_at = time.monotonic()
        monitor.proc.send_signal(signal.SIGKILL)
        assert wait_for(lambda: peer.n_stops() == 2, 15), bridge.output()
        assert peer.stops[1] - killed_at >= 0.8
        assert 'monitor silent' in bridge.output()
        assert 'Traceback' not in monitor.output() + bridge.output()


def test_missing_memory_stops_the_robot_and_sim_time_from_a_params_file(tmp_path: Path
                                                                        ) -> None:
    params = tmp_path / 'params.yaml'
    params.write_text('/**:\n  ros__parameters:\n    use_sim_time: true\n'
                      '    heartbeat_period_s: 0.2\n')
    domain, ns = next_domain_id(), '/robot2'
    missing = tmp_path / 'nope.safetensors'
    monitor_args = ['--ros-args', '-r', f'__ns:={ns}', '--params-file', str(params),
                    '-p', f'memory:={missing}']
    bridge_args = ['--ros-args', '-r', f'__ns:={ns}', '-p', 'stop_service:=stop',
                   '-p', 'retry_initial_s:=0.2']
    with RobotPeer(domain, ns) as peer, \
            NodeProcess(MONITOR, monitor_args, domain, tmp_path) as monitor, \
            NodeProcess(BRIDGE, bridge_args, domain, tmp_path) as bridge:
        for _ in range(30):
            peer.clock(1234)
            time.sleep(0.1)
            if peer.n_stops():
                break
        assert wait_for(lambda: peer.n_stops() == 1, 40), monitor.output() + bridge.output()
        assert 'cannot score' in monitor.output() and str(missing) in monitor.output()
        assert 'failure raised' in bridge.output()
        name = f'{ns}/fidel: monitor'

        def stamped_by_clock() -> bool:
            with peer.lock:
                return any(stamp.sec in (1234, 1235) for stamp, _ in
                           peer.diagnostics.get(name, []))

        for _ in range(50):  # the node clock follows /clock: diagnostics carry its time
            peer.clock(1235)
            if wait_for(stamped_by_clock, 0.2):
                break
        assert stamped_by_clock(), peer.diagnostics.get(name)
        with peer.lock:
            values = peer.diagnostics[name][-1][1]
        assert values['_level'] == '2' and 'cannot score' in values['_message']
        time.sleep(1.0)
        assert peer.n_stops() == 1 and monitor.proc.poll() is None


def test_bridge_without_a_monitor_reports_an_error(tmp_path: Path) -> None:
    domain, ns = next_domain_id(), '/robot3'
    args = ['--ros-args', '-r', f'__ns:={ns}', '-p', 'startup_timeout_s:=1.0']
    with RobotPeer(domain, ns) as peer, NodeProcess(BRIDGE, args, domain, tmp_path) as bridge:
        assert bridge.wait_output(f'no monitor on {ns}/fidel/failure', 20), bridge.output()
        name = f'{ns}/fidel_stop_bridge: stop bridge'
        assert wait_for(lambda: peer.last_diag(name).get('_level') == '2', 10)
        assert peer.last_diag(name)['publishers'] == '0'
        assert peer.n_stops() == 0


# -- the launch file, parsed with a small fake of launch / launch_ros ------------------------

class _Action:
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.args, self.kwargs = args, kwargs


class _Config:
    def __init__(self, name: str) -> None:
        self.name = name

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _Config) and other.name == self.name

    def __hash__(self) -> int:
        return hash(self.name)


def _fake_launch_modules(share: Path) -> dict[str, types.ModuleType]:
    def module(name: str, **attrs: Any) -> types.ModuleType:
        mod = types.ModuleType(name)
        mod.__dict__.update(attrs)
        return mod

    class LaunchDescription(list):
        pass

    return {
        'launch': module('launch', LaunchDescription=LaunchDescription),
        'launch.actions': module('launch.actions',
                                 DeclareLaunchArgument=type('DeclareLaunchArgument',
                                                            (_Action,), {})),
        'launch.conditions': module('launch.conditions',
                                    IfCondition=type('IfCondition', (_Action,), {}),
                                    UnlessCondition=type('UnlessCondition', (_Action,), {})),
        'launch.substitutions': module('launch.substitutions', LaunchConfiguration=_Config),
        'launch_ros': module('launch_ros'),
        'launch_ros.actions': module('launch_ros.actions',
                                     Node=type('Node', (_Action,), {}),
                                     LifecycleNode=type('LifecycleNode', (_Action,), {})),
        'ament_index_python': module('ament_index_python'),
        'ament_index_python.packages': module(
            'ament_index_python.packages',
            get_package_share_directory=lambda name: str(share)),
    }


def test_launch_file_arguments_and_nodes(monkeypatch: pytest.MonkeyPatch) -> None:
    try:
        import launch_ros  # noqa: F401
        real = True
    except ImportError:
        real = False
        for name, mod in _fake_launch_modules(REPO).items():
            monkeypatch.setitem(sys.modules, name, mod)
    spec = importlib.util.spec_from_file_location('fidel_launch',
                                                  REPO / 'launch' / 'fidel.launch.py')
    launch_file = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(launch_file)
    description = launch_file.generate_launch_description()
    if real:  # pragma: no cover - only on a machine with launch_ros
        assert description.entities
        return
    arguments = {a.args[0]: a.kwargs for a in description
                 if type(a).__name__ == 'DeclareLaunchArgument'}
    for name in ('memory', 'namespace', 'use_sim_time', 'image_transport', 'lifecycle',
                 'params_file', 'bridge_params_file', 'respawn'):
        assert name in arguments, name
    assert arguments['params_file']['default_value'] == os.path.join(str(REPO), 'config',
                                                                     'monitor.yaml')
    assert (REPO / 'config' / 'monitor.yaml').read_text().count('/**:') == 1
    assert (REPO / 'config' / 'stop_bridge.yaml').read_text().count('/**:') == 1
    nodes = [a for a in description if type(a).__name__ in ('Node', 'LifecycleNode')]
    by_kind = {(type(n).__name__, n.kwargs['executable']): n.kwargs for n in nodes}
    plain, managed = by_kind[('Node', 'monitor')], by_kind[('LifecycleNode', 'monitor')]
    bridge = by_kind[('Node', 'stop_bridge')]
    assert arguments['respawn']['default_value'] == 'true'
    for node in (plain, managed, bridge):
        assert node['namespace'] == _Config('namespace')
        # started again after a crash: the latch file and the heartbeat keep the robot stopped
        assert node['respawn'] == _Config('respawn')
        assert 0 < node['respawn_delay'] < 5.0
        assert any(isinstance(p, dict) and p.get('use_sim_time') == _Config('use_sim_time')
                   for p in node['parameters'])
    assert plain['condition'].args[0] == _Config('lifecycle')
    assert type(plain['condition']).__name__ == 'UnlessCondition'
    assert type(managed['condition']).__name__ == 'IfCondition'
    assert managed['arguments'] == ['--lifecycle']
    assert plain['parameters'][0] == _Config('params_file')
    assert plain['parameters'][1]['image_transport'] == _Config('image_transport')
    assert ('image', _Config('image')) in plain['remappings']
    assert bridge['parameters'][0] == _Config('bridge_params_file')
