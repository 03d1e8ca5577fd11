"""The stop bridge, as a real process, against a real stop service in the test process."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip('rclpy')

from ros_helpers import NodeProcess, RosPeer, next_domain_id, run_module, wait_for  # noqa: E402

pytestmark = pytest.mark.ros
MODULE = 'fidel_ros.ros.stop_bridge'


class StopPeer(RosPeer):
    """Publishes /fidel/failure (latched) and offers a stop service that counts calls."""

    def __init__(self, domain_id: int, kind: str, refuse_first: int = 0,
                 hang_s: float = 0.0) -> None:
        super().__init__(domain_id, 'stop_peer')
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from std_msgs.msg import Bool
        qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.failure_pub = self.node.create_publisher(Bool, '/fidel/failure', qos)
        self.kind = kind
        self.calls: list[Any] = []
        self.refuse_first = refuse_first
        self.hang_s = hang_s          # each call blocks the peer's executor this long
        self.call_times: list[float] = []
        self.service: Any = None

    def offer_service(self, name: str = '/robot/stop') -> None:
        from std_srvs.srv import Empty, SetBool, Trigger
        srv = {'trigger': Trigger, 'empty': Empty, 'setbool': SetBool}[self.kind]
        self.service = self.node.create_service(srv, name, self._on_call)

    def _on_call(self, request: Any, response: Any) -> Any:
        with self.lock:
            self.calls.append(request)
            self.call_times.append(time.monotonic())
            refuse = len(self.calls) <= self.refuse_first
        if self.hang_s:
            time.sleep(self.hang_s)   # a robot controller that answers late
        if hasattr(response, 'success'):
            response.success = not refuse
            response.message = 'refused' if refuse else 'stopped'
        return response

    def n_calls(self) -> int:
        with self.lock:
            return len(self.calls)

    def failure(self, value: bool) -> None:
        from std_msgs.msg import Bool
        self.failure_pub.publish(Bool(data=value))


def _reset_seen(bridge: NodeProcess, resets: int) -> bool:
    """Wait until the bridge has logged its `resets`-th 'failure reset': the failure topic
    keeps one message (latched, depth 1), so a failure raised again before the bridge took
    the reset would overwrite it and there would be no edge to see."""
    return wait_for(lambda: bridge.output().count('failure reset') >= resets, 15)


def _bridge(domain: int, tmp_path: Path, kind: str, *extra: str) -> NodeProcess:
    # these tests publish fidel/failure once per edge, not as a heartbeat: no heartbeat timeout
    args = ['--ros-args', '-p', f'stop_service_type:={kind}', '-p', 'retry_initial_s:=0.2',
            '-p', 'retry_max_s:=0.4', '-p', 'heartbeat_timeout_s:=0.0', *extra]
    return NodeProcess(MODULE, args, domain, tmp_path)


def test_help_and_bad_type(tmp_path: Path) -> None:
    domain = next_domain_id()
    out = run_module(MODULE, ['--help'], domain)
    assert out.returncode == 0 and 'stop_service_type' in out.stdout
    out = run_module(MODULE, ['--ros-args', '-p', 'stop_service_type:=halt'], domain)
    assert out.returncode == 2
    assert 'trigger, empty, setbool' in out.stderr and 'Traceback' not in out.stderr
    out = run_module(MODULE, ['--ros-args', '-p', 'no_value'], domain)
    assert out.returncode == 2
    assert 'bad ROS arguments' in out.stderr and 'Traceback' not in out.stderr
    # a misspelt name, which rclpy ignores: the stop bridge would never notice a silent
    # monitor sooner than its default
    out = run_module(MODULE, ['--ros-args', '-p', 'heartbeat_timeout:=0.5'], domain)
    assert out.returncode == 2
    assert 'no parameter heartbeat_timeout (did you mean heartbeat_timeout_s?)' in out.stderr
    assert 'Traceback' not in out.stderr
    # one params file for both nodes: the monitor's parameters are let through
    params = tmp_path / 'both.yaml'
    params.write_text('/**:\n  ros__parameters:\n    input_timeout_s: 1.0\n'
                      '    stop_servce: /arm/stop\n')
    out = run_module(MODULE, ['--ros-args', '--params-file', str(params)], domain)
    assert out.returncode == 2
    assert 'no parameter stop_servce (did you mean stop_service?)' in out.stderr
    assert 'input_timeout_s' not in out.stderr


@pytest.mark.parametrize('kind', ['trigger', 'empty', 'setbool'])
def test_called_once_per_rising_edge(kind: str, tmp_path: Path) -> None:
    domain = next_domain_id()
    with StopPeer(domain, kind) as peer, _bridge(domain, tmp_path, kind) as bridge:
        peer.offer_service()
        assert bridge.wait_output('watching'), bridge.output()
        peer.failure(False)
        time.sleep(0.5)
        assert peer.n_calls() == 0
        peer.failure(True)
        assert wait_for(lambda: peer.n_calls() == 1, 15), bridge.output()
        # repeated true for the same failure: no second call
        peer.failure(True)
        time.sleep(1.0)
        assert peer.n_calls() == 1
        if kind == 'setbool':
            assert peer.calls[0].data is True
        # reset and raise again: exactly one more call
        peer.failure(False)
        assert _reset_seen(bridge, 1), bridge.output()
        peer.failure(True)
        assert wait_for(lambda: peer.n_calls() == 2, 15), bridge.output()
        time.sleep(0.8)
        assert peer.n_calls() == 2
        assert bridge.wait_output('robot stop confirmed')
        assert bridge.stop() == 0, bridge.output()
        assert 'Traceback' not in bridge.output()


def test_retries_until_service_appears_and_after_refusal(tmp_path: Path) -> None:
    domain = next_domain_id()
    with StopPeer(domain, 'trigger', refuse_first=1) as peer, \
            _bridge(domain, tmp_path, 'trigger', '-p', 'stop_service:=/arm/halt') as bridge:
        assert bridge.wait_output('watching'), bridge.output()
        peer.failure(True)  # latched: the bridge sees it even if it subscribed later
        assert bridge.wait_output('is not available'), bridge.output()
        time.sleep(1.0)
        assert peer.n_calls() == 0
        peer.offer_service('/arm/halt')
        # first call refused, retried once, then confirmed; no further calls
        assert wait_for(lambda: peer.n_calls() == 2, 20), bridge.output()
        assert bridge.wait_output('robot stop confirmed'), bridge.output()
        time.sleep(1.0)
        assert peer.n_calls() == 2
        assert 'refused to stop' in bridge.output()


def test_reset_before_service_appears_cancels(tmp_path: Path) -> None:
    domain = next_domain_id()
    with StopPeer(domain, 'empty') as peer, _bridge(domain, tmp_path, 'empty') as bridge:
        assert bridge.wait_output('watching'), bridge.output()
        peer.failure(True)
        assert bridge.wait_output('is not available'), bridge.output()
        peer.failure(False)
        assert bridge.wait_output('cancelling the stop call'), bridge.output()
        peer.offer_service()
        time.sleep(1.5)
        assert peer.n_calls() == 0


def test_hanging_service_is_called_once(tmp_path: Path) -> None:
    """A service that answers after 3x call_timeout_s receives exactly one call for one
    failure: the bridge awaits the call it sent instead of queueing more behind it, and
    logs the timeout once."""
    domain = next_domain_id()
    with StopPeer(domain, 'trigger', hang_s=2.5) as peer, \
            _bridge(domain, tmp_path, 'trigger', '-p', 'call_timeout_s:=0.8') as bridge:
        peer.offer_service()
        assert bridge.wait_output('watching'), bridge.output()
        assert wait_for(lambda: peer.node.count_clients('/robot/stop') >= 1, 10)
        peer.failure(True)
        assert bridge.wait_output('robot stop confirmed', 20), bridge.output()
        time.sleep(2.0)  # time for any queued duplicate to reach the service
        assert peer.n_calls() == 1, bridge.output()
        assert bridge.output().count('no response from /robot/stop within') == 1, \
            bridge.output()
        # a reset while the next failure's call hangs cannot recall it; the failure raised
        # again awaits that call instead of sending a second one behind it
        peer.failure(False)
        assert _reset_seen(bridge, 1), bridge.output()
        peer.failure(True)
        assert wait_for(lambda: peer.n_calls() == 2, 10), bridge.output()
        peer.failure(False)
        assert bridge.wait_output('cannot be recalled'), bridge.output()
        peer.failure(True)
        assert bridge.wait_output('awaiting the call already sent'), bridge.output()
        assert wait_for(lambda: bridge.output().count('robot stop confirmed') == 2, 10), \
            bridge.output()
        time.sleep(1.0)
        assert peer.n_calls() == 2, bridge.output()
        assert bridge.stop() == 0, bridge.output()
        assert 'Traceback' not in bridge.output()


@pytest.mark.timing
def test_late_service_called_as_soon_as_it_appears(tmp_path: Path) -> None:
    """A stop service that appears while the bridge waits between retries is called at once,
    not at the next backoff step (here 10 s away; the bound is half of that)."""
    domain = next_domain_id()
    backoff_s = 10.0
    with StopPeer(domain, 'trigger') as peer, \
            _bridge(domain, tmp_path, 'trigger', '-p', f'retry_initial_s:={backoff_s}',
                    '-p', f'retry_max_s:={backoff_s}') as bridge:
        assert bridge.wait_output('watching'), bridge.output()
        peer.failure(True)
        assert bridge.wait_output('is not available'), bridge.output()
        time.sleep(0.3)
        offered = time.monotonic()
        peer.offer_service()
        assert wait_for(lambda: peer.n_calls() == 1, 2 * backoff_s), bridge.output()
        delay = peer.call_times[0] - offered
        assert delay < backoff_s / 2, f'called {delay:.2f} s after the service appeared'
        assert bridge.wait_output('robot stop confirmed'), bridge.output()
        time.sleep(0.5)
        assert peer.n_calls() == 1


_HUNG_SERVICE = '''
import signal, sys, time
import rclpy
from rclpy.executors import ExternalShutdownException
from std_srvs.srv import Trigger
rclpy.init()
def on_term(*_):
    raise KeyboardInterrupt  # out of the hung callback: the node leaves the graph cleanly
signal.signal(signal.SIGTERM, on_term)
node = rclpy.create_node('hung_robot')
def on_call(request, response):
    print('CALLED', flush=True)
    time.sleep(120)  # a controller that never answers
    return response
node.create_service(Trigger, '/robot/stop', on_call)
print('OFFERED', flush=True)
try:
    rclpy.spin(node)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
node.destroy_node()
rclpy.try_shutdown()
'''


def test_call_resent_when_a_hung_service_goes_away(tmp_path: Path) -> None:
    """The one case in which an unanswered call is sent again: its server went away (the
    request went with it); the service that comes back is called at once."""
    import subprocess
    import sys
    from ros_helpers import ros_env
    domain = next_domain_id()
    log = open(tmp_path / 'hung.log', 'w+')
    hung = subprocess.Popen([sys.executable, '-c', _HUNG_SERVICE], env=ros_env(domain),
                            stdout=log, stderr=subprocess.STDOUT, text=True)
    try:
        with StopPeer(domain, 'trigger') as peer, \
                _bridge(domain, tmp_path, 'trigger', '-p', 'call_timeout_s:=0.5') as bridge:
            assert bridge.wait_output('watching'), bridge.output()
            assert wait_for(lambda: 'OFFERED' in (tmp_path / 'hung.log').read_text(), 20)
            assert wait_for(lambda: peer.node.count_services('/robot/stop') == 1, 10)
            peer.failure(True)
            assert bridge.wait_output('still awaiting that call'), bridge.output()
            assert 'CALLED' in (tmp_path / 'hung.log').read_text()
            time.sleep(1.0)
            assert bridge.output().count('calling /robot/stop') == 1, bridge.output()
            hung.terminate()
            hung.wait(timeout=15)
            assert bridge.wait_output('went away'), bridge.output()
            peer.offer_service()  # called as soon as it appears (the test above)
            assert wait_for(lambda: peer.n_calls() == 1, 10), bridge.output()
            assert bridge.wait_output('robot stop confirmed'), bridge.output()
            time.sleep(0.5)
            assert peer.n_calls() == 1
    finally:
        if hung.poll() is None:
            hung.kill()
            hung.wait(timeout=5)
        log.close()
