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

    def __init__(self, domain_id: int, kind: str, refuse_first: int = 0) -> None:
        super().__init__(domain_id, 'stop_peer')
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from std_msgs.msg import Bool
        qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.failure_pub = self.node.create_publisher(Bool, '/fidel/failure', qos)
        self.kind = kind
        self.calls: list[Any] = []
        self.refuse_first = refuse_first
        self.service: Any = None

    def offer_service(self, name: str = '/robot/stop') -> None:
        from std_srvs.srv import Empty, SetBool, Trigger
        srv = {'trigger': Trigger, 'empty': Empty, 'setbool': SetBool}[self.kind]
        self.service = self.node.create_service(srv, name, self._on_call)

    def _on_call(self, request: Any, response: Any) -> Any:
        with self.lock:
            self.calls.append(request)
            refuse = len(self.calls) <= self.refuse_first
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
        time.sleep(0.3)
        peer.failure(True)
        assert wait_for(lambda: peer.n_calls() == 2, 15), bridge.output()
        time.sleep(0.8)
        assert peer.n_calls() == 2
        assert bridge.wait_output('robot stop confirmed')
        assert bridge.stop() == 0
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
