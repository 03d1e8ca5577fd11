"""Helpers for tests that start ROS 2 processes and talk to them over localhost DDS.

Test scenes: nominal frames are those of a demonstration the memory was built from, so they
match the memory by construction; the anomaly paints a large saturated square over the
scene from the onset on.
"""

from __future__ import annotations

import collections
import fcntl
import itertools
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from fidel_ros.core.memory.file import load_memory

REPO = Path(__file__).resolve().parents[1]
_domains = itertools.count()
# Domains this process took lately, with the lock that claims each (the oldest first).
_claims: collections.deque[tuple[int, int]] = collections.deque()
_KEEP_CLAIMS = 16
_CLAIM_DIR = Path(tempfile.gettempdir()) / 'fidel_ros_test_domains'


def _bound_udp_ports() -> set[int]:
    """The local UDP ports bound on this host (its network namespace)."""
    ports = set()
    for table in ('/proc/net/udp', '/proc/net/udp6'):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if len(fields) > 1 and ':' in fields[1]:
                ports.add(int(fields[1].rsplit(':', 1)[1], 16))
    return ports


def _domain_in_use(domain: int, ports: set[int]) -> bool:
    """A DDS participant of `domain` lives on this host: RTPS gives each domain the 250 UDP
    ports from 7400 + 250 * domain (discovery and user traffic of each participant)."""
    base = 7400 + 250 * domain
    return any(base <= port < base + 250 for port in ports)


def _claim(domain: int) -> int | None:
    """An exclusive lock on the domain's file, held while this process uses the domain (so
    that two test runs on one host never pick it at once), or None when another holds it."""
    _CLAIM_DIR.mkdir(exist_ok=True)
    fd = os.open(_CLAIM_DIR / f'{domain}.lock', os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return None
    return fd


def next_domain_id() -> int:
    """A ROS_DOMAIN_ID in 1..100 that no other DDS participant on this host uses.

    Test runs share a host (CI jobs, a developer's second run): two tests on one domain hear
    each other's monitors, failures and stop services. So a domain is taken only when no
    UDP port of its range is bound and no other process holds its claim; this process keeps
    its last few claims (the domains of the tests just run, whose nodes may still be
    exiting). Only when every domain is busy does it fall back to a guess.
    """
    start = os.getpid() * 7 + next(_domains) * 13
    ports = _bound_udp_ports()
    recent = {domain for domain, _ in _claims}
    for offset in range(100):
        domain = 1 + (start + offset) % 100
        if domain in recent or _domain_in_use(domain, ports):
            continue
        fd = _claim(domain)
        if fd is None:
            continue
        _claims.append((domain, fd))
        while len(_claims) > _KEEP_CLAIMS:
            os.close(_claims.popleft()[1])
        return domain
    return 1 + start % 100


def ros_env(domain_id: int) -> dict[str, str]:
    """Environment for a child process: localhost discovery, own domain, repo importable."""
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['PYTHONUNBUFFERED'] = '1'
    env['RCUTILS_LOGGING_BUFFERED_STREAM'] = '0'
    paths = [str(REPO)] + [p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p]
    env['PYTHONPATH'] = os.pathsep.join(paths)
    return env


class NodeProcess:
    """A child process running ``python -m MODULE ARGS``; output goes to a log file."""

    def __init__(self, module: str, args: Sequence[str], domain_id: int, log_dir: Path,
                 name: str | None = None) -> None:
        self.name = name or module.rsplit('.', 1)[-1]
        self.log_path = Path(log_dir) / f'{self.name}.log'
        self._log = open(self.log_path, 'wb')
        self.proc = subprocess.Popen(
            [sys.executable, '-m', module, *args], env=ros_env(domain_id), cwd=str(REPO),
            stdout=self._log, stderr=subprocess.STDOUT)

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors='replace')

    def wait_output(self, text: str, timeout: float = 20.0) -> bool:
        """Wait until ``text`` appears in the process output."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if text in self.output():
                return True
            if self.proc.poll() is not None:
                return text in self.output()
            time.sleep(0.1)
        return False

    def wait(self, timeout: float) -> int:
        return self.proc.wait(timeout=timeout)

    def stop(self, timeout: float = 10.0) -> int:
        """SIGINT, then wait; kill if it does not exit within ``timeout``."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        self._log.close()
        return self.proc.returncode

    def __enter__(self) -> 'NodeProcess':
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()


def run_module(module: str, args: Sequence[str], domain_id: int,
               timeout: float = 60.0) -> subprocess.CompletedProcess:
    """Run ``python -m MODULE ARGS`` to completion, capturing text output."""
    return subprocess.run([sys.executable, '-m', module, *args], env=ros_env(domain_id),
                          cwd=str(REPO), capture_output=True, text=True, timeout=timeout)


class RosPeer:
    """An in-process rclpy node on its own context, spun in a background thread."""

    def __init__(self, domain_id: int, name: str = 'test_peer') -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.lock = threading.Lock()
        self._running = True
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            while self._running and self.context.ok():
                self.executor.spin_once(timeout_sec=0.05)
        except Exception:  # noqa: BLE001 - the context was shut down under us
            pass

    def close(self) -> None:
        self._running = False
        self._thread.join(timeout=5)
        self.executor.shutdown(timeout_sec=1)
        self.node.destroy_node()
        self.context.try_shutdown()

    def call(self, srv_type: Any, name: str, request: Any, timeout: float = 10.0,
             resend_s: float | None = None) -> Any:
        """The service's answer to ``request``. ``resend_s``: send it again after that many
        seconds without an answer, for a request that may run twice: a server that has not
        yet discovered the client's response reader when it answers drops the response
        (rmw_fastrtps waits 100 ms for it; ros2/rmw_fastrtps#390, ros2/rmw_cyclonedds#74),
        which a busy machine makes likely, and the client would wait forever."""
        client = self.node.create_client(srv_type, name)
        assert client.wait_for_service(timeout_sec=timeout), f'no service {name}'
        deadline = time.monotonic() + timeout
        future = client.call_async(request)
        while not wait_for(future.done, min(resend_s or timeout, deadline - time.monotonic())):
            assert resend_s and time.monotonic() < deadline, f'{name} did not answer'
            future = client.call_async(request)
        self.node.destroy_client(client)
        return future.result()

    def __enter__(self) -> 'RosPeer':
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def wait_for(predicate: Callable[[], bool], timeout: float, interval: float = 0.05) -> bool:
    """Poll ``predicate`` until true or ``timeout`` seconds pass; returns its last value."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return bool(predicate())


def demo_episode(memory_path: Path, demos_dir: Path
                 ) -> tuple[list[np.ndarray], list[np.ndarray | None]]:
    """Frames and joint states of the first demonstration the memory was built from."""
    from fidel_ros.io.episodes import open_episode
    name = sorted(load_memory(memory_path).metadata['folds'])[0]
    bags = [p for p in Path(demos_dir).iterdir() if p.name == name or p.stem == name]
    assert bags, f'no bag of demonstration {name} in {demos_dir}'
    frames = list(open_episode(bags[0]))
    return [f.rgb for f in frames], [f.joints for f in frames]


def with_anomaly(rgb: np.ndarray) -> np.ndarray:
    """``rgb`` with a magenta square over its middle half."""
    out = rgb.copy()
    h, w = out.shape[:2]
    out[h // 4:3 * h // 4, w // 4:3 * w // 4] = (255, 0, 255)
    return out


def anomalous_episode(memory_path: Path, demos_dir: Path, onset_fraction: float = 0.5
                      ) -> tuple[list[np.ndarray], list[np.ndarray | None], int]:
    """A demonstration made anomalous from ``onset`` on: (frames, joints, onset index)."""
    frames, joints = demo_episode(memory_path, demos_dir)
    onset = int(len(frames) * onset_fraction)
    return frames[:onset] + [with_anomaly(f) for f in frames[onset:]], joints, onset


def write_bag(path: Path, frames: list[np.ndarray], period_ns: int = 100_000_000,
              start_ns: int = 1_000_000_000, joints: list[np.ndarray | None] | None = None,
              **kwargs: Any) -> Path:
    """A bag of the frames (and joint states, when given) at a fixed period.

    Joint states are named like the toy scenes' (the memory pairs joints by name).
    """
    from fidel_ros.io.bags import write_episode_bag
    from fidel_ros.sim.toy import JOINT_NAMES
    if joints and any(j is not None for j in joints):
        kwargs.setdefault('joint_names', list(JOINT_NAMES))
    joints = joints or [None] * len(frames)
    return write_episode_bag(path, [(start_ns + i * period_ns, f, j)
                                    for i, (f, j) in enumerate(zip(frames, joints))],
                             storage='mcap', **kwargs)
