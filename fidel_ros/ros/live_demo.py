"""The live half of `fidel demo`: real nodes in real processes, talking DDS.

Starts a stand-in robot offering /robot/stop, the stop bridge and the monitor; plays
episodes into the monitor with `play`; listens to /fidel/score, /fidel/events and
/fidel/failure; and reports which frames were flagged, which frame latched the failure, when
it latched and when the stop service was called.
"""

from dataclasses import dataclass, field
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Bool
from std_srvs.srv import Trigger

from fidel_msgs.msg import AnomalyScore, FailureEvent

from fidel_ros.core.choices import DEFAULT_IMAGE_TOPIC, DEFAULT_JOINT_TOPIC


def _executable(name: str) -> list[str]:
    """The installed executable, found as `ros2 run` finds it, or the module as a fallback."""
    try:
        from ament_index_python.packages import get_package_prefix
        path = Path(get_package_prefix('fidel_ros')) / 'lib' / 'fidel_ros' / name
        if path.is_file():
            return [str(path)]
    except (ImportError, LookupError, ValueError, OSError):
        pass
    module = {'monitor': 'monitor', 'stop_bridge': 'stop_bridge', 'play': 'play'}[name]
    return [sys.executable, '-m', f'fidel_ros.ros.{module}']


@dataclass
class PlayedEpisode:
    name: str
    frames_played: int
    scores: list[tuple[int, bool, float, float]] = field(default_factory=list)
    failure_at: float | None = None
    failure_stamp: int | None = None  # the header stamp of the frame that latched it
    stop_calls: list[str] = field(default_factory=list)  # the robot's 'STOP called' lines
    played_at: float = 0.0


class _Listener(Node):
    def __init__(self) -> None:
        super().__init__('fidel_demo_listener')
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.scores: list[tuple[int, bool, float, float]] = []
        self.failure = False
        self.failure_at: float | None = None
        self.failure_stamps: list[int] = []  # frames whose verdict was a failure
        self.create_subscription(AnomalyScore, '/fidel/score', self._on_score, 100)
        self.create_subscription(FailureEvent, '/fidel/events', self._on_event, 10)
        self.create_subscription(Bool, '/fidel/failure', self._on_failure, latched)
        self.reset_client = self.create_client(Trigger, '/fidel/reset')

    def _on_score(self, msg: AnomalyScore) -> None:
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        self.scores.append((stamp, msg.anomaly, msg.score, msg.threshold))

    def _on_event(self, msg: FailureEvent) -> None:
        if msg.verdict == FailureEvent.VERDICT_FAILURE:
            self.failure_stamps.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)

    def _on_failure(self, msg: Bool) -> None:
        if msg.data and not self.failure:
            self.failure_at = time.time()  # wall clock, as the robot stand-in logs it
        self.failure = msg.data

    def spin_for(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            rclpy.spin_once(self, timeout_sec=0.05)

    def reset_monitor(self, timeout: float = 10.0) -> bool:
        if not self.reset_client.wait_for_service(timeout_sec=timeout):
            return False
        future = self.reset_client.call_async(Trigger.Request())
        deadline = time.monotonic() + timeout
        while not future.done() and time.monotonic() < deadline:
            rclpy.spin_once(self, timeout_sec=0.05)
        self.spin_for(0.3)
        return future.done() and future.result().success


class LiveDemo:
    """Owns the node processes; use as a context manager so they are always stopped."""

    def __init__(self, memory: Path, log_dir: Path, env: dict | None = None) -> None:
        self.memory = memory
        self.log_dir = log_dir
        self.env = dict(env or os.environ)
        self.env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
        self.env['PYTHONUNBUFFERED'] = '1'
        self.processes: dict[str, subprocess.Popen] = {}
        self.robot_log = log_dir / 'robot_standin.log'

    def _start(self, name: str, command: list[str]) -> None:
        log = (self.log_dir / f'{name}.log').open('w')
        self.processes[name] = subprocess.Popen(command, env=self.env, stdout=log,
                                                stderr=subprocess.STDOUT)

    def __enter__(self) -> 'LiveDemo':
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self._start('robot_standin', [sys.executable, '-m', 'fidel_ros.ros.robot_standin',
                                      '--service', '/robot/stop', '--type', 'trigger'])
        self._start('stop_bridge', _executable('stop_bridge') + [
            '--ros-args', '-p', 'stop_service:=/robot/stop', '-p', 'stop_service_type:=trigger'])
        # each run of the demo is a new robot: a failure the last run latched is not kept
        latch = self.log_dir / 'failure_latch.json'
        latch.unlink(missing_ok=True)
        self._start('monitor', _executable('monitor') + [
            '--ros-args', '-p', f'memory:={self.memory}', '-r', f'image:={DEFAULT_IMAGE_TOPIC}',
            '-r', f'joint_states:={DEFAULT_JOINT_TOPIC}', '-p', 'heatmap.every_n:=5',
            '-p', f'failure_latch_file:={latch}'])
        for key in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE'):
            if key in self.env:
                os.environ[key] = self.env[key]
        rclpy.init()
        self.listener = _Listener()
        return self

    def wait_ready(self, timeout: float = 120.0) -> None:
        """Wait until the monitor offers its reset service (memory loaded, encoder built)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for name, process in self.processes.items():
                if process.poll() is not None:
                    raise RuntimeError(f'{name} exited with code {process.returncode}; see '
                                       f'{self.log_dir / (name + ".log")}')
            if self.listener.reset_client.wait_for_service(timeout_sec=0.5):
                return
        raise RuntimeError(f'the monitor did not come up within {timeout:.0f} s; see '
                           f'{self.log_dir / "monitor.log"}')

    def stop_calls(self) -> list[str]:
        return [line for line in self.robot_log.read_text().splitlines()
                if line.startswith('STOP called')]

    def play(self, bag: Path, name: str, frames: int) -> PlayedEpisode:
        """Reset the monitor, play one bag at its original rate, collect what came back."""
        if not self.listener.reset_monitor():
            raise RuntimeError('the monitor did not answer ~/reset')
        self.listener.scores.clear()
        self.listener.failure_stamps.clear()
        self.listener.failure_at = None
        calls_before = len(self.stop_calls())
        started = time.monotonic()
        player = subprocess.Popen(_executable('play') + [str(bag), '--wait-for-subscribers',
                                                         '1'],
                                  env=self.env, stdout=subprocess.DEVNULL,
                                  stderr=(self.log_dir / f'play_{name}.log').open('w'))
        while player.poll() is None:
            self.listener.spin_for(0.1)
        self.listener.spin_for(2.0)   # the last frames' scores, the failure latch, the stop
        # a failure latched at the last frames: its stop call may take longer (a loaded
        # machine), wait for it rather than report a latched failure with no stop
        deadline = time.monotonic() + 15.0
        while (self.listener.failure_at is not None and len(self.stop_calls()) == calls_before
               and time.monotonic() < deadline):
            self.listener.spin_for(0.1)
        stamps = self.listener.failure_stamps
        played = PlayedEpisode(name, frames, list(self.listener.scores),
                               self.listener.failure_at, stamps[0] if stamps else None,
                               played_at=started)
        played.stop_calls = self.stop_calls()[calls_before:]
        return played

    def __exit__(self, *exc) -> None:
        self.listener.destroy_node()
        rclpy.try_shutdown()
        for process in self.processes.values():
            if process.poll() is None:
                process.send_signal(signal.SIGINT)
        for process in self.processes.values():
            try:
                process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
