"""Node ``fidel`` (executable ``monitor``): scores camera frames against a memory of demos.

Two node classes share one implementation (``_MonitorMixin``):

- ``Monitor``, a plain node: it checks its settings at construction (a bad setting: the
  process exits with status 2 and one line), then loads the memory off the constructor,
  while its heartbeat already runs, and starts scoring;
- ``LifecycleMonitor``, a managed node modelled on ros2/demos ``lifecycle_py`` talker:
  on_configure checks the settings, loads the memory and creates the lifecycle publishers,
  subscriptions and timers; on_activate starts scoring; on_cleanup destroys them.

In both, ``~/failure`` (std_msgs/Bool, reliable, transient local) is a plain publisher that
exists in every state: it is the e-stop signal and the heartbeat. It is re-published every
``heartbeat_period_s`` (steady clock) and is true while the robot must be stopped: a
confirmed failure (latched until ``~/reset``), no frame for ``input_timeout_s`` while active
(latched too), or a monitor that cannot score (its memory did not load). Nothing else is
published while the node is not active.

Threads: the camera and joint-state callbacks only store the newest message (a one-slot
mailbox; an overwritten frame is counted as dropped); a scoring thread runs the
``OnlinePipeline``; the VLM runs in the semantic filter's ``VlmWorker`` thread; services,
parameters and diagnostics run on a SingleThreadedExecutor (its callbacks are short but for
configure, which loads the memory), and the heartbeat has a thread of its own on the steady
clock, so it beats on while the memory loads. (rclpy's MultiThreadedExecutor received only a third
of a 60 Hz camera's frames here: docs/benchmarks.md, "Live".)
"""

from __future__ import annotations

import argparse
import collections
import math
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from fidel_msgs.msg import AnomalyScore, FailureEvent
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.exceptions import NameValidationException, ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CompressedImage, Image, JointState
from std_msgs.msg import Bool
from std_srvs.srv import Trigger

from fidel_ros.errors import RosError
from fidel_ros.core.choices import SEARCHES, THRESHOLD_RULES
from fidel_ros.io.images import ImageDecodeError, SUPPORTED_ENCODINGS
from fidel_ros.io.storage import live_input_notes
from fidel_ros.core.heatmap import calibrated_overlay
from fidel_ros.ros import conversions as conv
from fidel_ros.ros.common import program_args, split_ros_args
from fidel_ros.ros.parameters import declare_parameters, MONITOR_PARAMETERS
from fidel_ros.core.settings import RANGES, SettingError, check_setting, set_threads
from fidel_ros.runtime.joints import JointPairing
from fidel_ros.semantic import (BACKENDS, VLM_PARAMETERS, VlmWorker,
                                chat_completions_url, check_policy, filter_from_config)

TRANSPORTS = ('raw', 'compressed')
RUNTIME_PARAMETERS = ('task_description', 'patch_fraction', 'debounce', 'heatmap.enabled',
                      'heatmap.every_n')
# Diagnostics: a WARN when more than this fraction of the frames received in the last
# period were dropped (the camera outruns the scorer).
MAX_DROPPED_FRACTION = 0.5
# History depth of the joint state subscription (see _create_entities).
JOINT_QUEUE_DEPTH = 100


class MonitorSetupError(RosError, ValueError):
    """The monitor cannot start with these parameters; the message says what to change."""


class Mailbox:
    """One slot holding the newest item; putting over an unread item counts it as dropped."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: Any = None
        self.received = 0
        self.dropped = 0

    def put(self, item: Any) -> None:
        with self._cond:
            self.received += 1
            if self._item is not None:
                self.dropped += 1
            self._item = item
            self._cond.notify()

    def take(self, timeout: float) -> Any:
        """The newest item (removing it), or None after ``timeout`` seconds."""
        with self._cond:
            if self._item is None:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            return item

    def clear(self) -> None:
        """Drop the unread item, if any (counted as dropped)."""
        with self._cond:
            if self._item is not None:
                self.dropped += 1
                self._item = None

    def wake(self) -> None:
        with self._cond:
            self._cond.notify_all()

    @property
    def pending(self) -> Any:
        with self._cond:
            return self._item


@dataclass
class Heartbeat:
    """Calls ``beat`` every ``period_s`` seconds (monotonic clock) on a thread of its own,
    whatever the executor is doing, until stop()."""

    def __init__(self, period_s: float, beat: Callable[[], None]) -> None:
        self._period_s, self._beat = period_s, beat
        self._stopped = threading.Event()
        self._thread = threading.Thread(target=self._run, name='fidel-heartbeat', daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stopped.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=2 * self._period_s + 1.0)

    def _run(self) -> None:
        due = time.monotonic()
        while not self._stopped.is_set():
            try:
                self._beat()
            except Exception:  # noqa: BLE001 - the context is shutting down under us
                if self._stopped.is_set():
                    return
                raise
            due += self._period_s
            self._stopped.wait(max(0.0, due - time.monotonic()))


@dataclass
class Counters:
    """What the node did with the frames it received (reported on /diagnostics)."""

    scored: int = 0
    skipped: int = 0
    skip_reasons: collections.Counter = field(default_factory=collections.Counter)
    anomalies: int = 0
    failures: int = 0
    resets: int = 0
    without_joints: int = 0
    lost_by_stamp: int = 0
    last_error: str = ''
    queue_age_s: float = float('nan')
    latencies: collections.deque = field(default_factory=lambda: collections.deque(maxlen=500))


class StampGaps:
    """Frames missing between received header stamps, against the camera's measured period."""

    def __init__(self, window: int = 50) -> None:
        self._gaps: collections.deque = collections.deque(maxlen=window)
        self._last_ns: int | None = None

    @property
    def period_ns(self) -> float | None:
        """Median stamp gap of the recent frames (the camera's period), once known."""
        return float(np.median(self._gaps)) if len(self._gaps) >= 3 else None

    def add(self, stamp_ns: int) -> int:
        """Record a received frame's stamp; returns how many frames are missing before it."""
        last, self._last_ns = self._last_ns, stamp_ns
        if last is None or stamp_ns <= last:
            return 0
        gap = stamp_ns - last
        period = self.period_ns
        self._gaps.append(gap)
        if period is None or period <= 0:
            return 0
        return max(0, int(round(gap / period)) - 1)

    def frames_between(self, earlier_ns: int | None, later_ns: int) -> int | None:
        """Camera frames from ``earlier_ns`` to ``later_ns`` (>= 1), or None if unknown."""
        period = self.period_ns
        if earlier_ns is None or later_ns <= earlier_ns or not period:
            return None
        return max(1, int(round((later_ns - earlier_ns) / period)))


def percentile(values: Sequence[float], q: float) -> float:
    """q-th percentile of ``values`` (NaN when empty)."""
    if not values:
        return float('nan')
    return float(np.percentile(np.asarray(values, dtype=np.float64), q))


def skip_kind(msg: Any) -> str:
    """Why an image message that failed to decode was bad: empty, encoding or corrupt."""
    if len(getattr(msg, 'data', b'')) == 0 or (
            hasattr(msg, 'encoding') and int(msg.height) * int(msg.width) == 0):
        return 'empty'
    if hasattr(msg, 'encoding') and str(msg.encoding) not in SUPPORTED_ENCODINGS:
        return 'encoding'
    return 'corrupt'


def compressed_topic(resolved_image: str) -> str:
    """image_transport's name for the compressed stream of ``resolved_image``."""
    return resolved_image.rstrip('/') + '/compressed'


def check_range(name: str, value: Any) -> None:
    """MonitorSetupError unless ``value`` is in the setting's range (patch_fraction: or -1)."""
    if name == 'patch_fraction' and value == -1.0:
        return
    try:
        check_setting(name, value)
    except SettingError as exc:
        extra = '; use -1 for the calibrated fraction' if name == 'patch_fraction' else ''
        raise MonitorSetupError(f'{exc}{extra}') from None


def check_patch_fraction(value: float) -> None:
    """-1 (the calibrated fraction) or [0, 1), what conformal.Thresholds accepts."""
    check_range('patch_fraction', value)


def check_device(device: str) -> None:
    if device in ('cpu', 'cuda', 'auto') or (
            device.startswith('cuda:') and device[5:].isdigit()):
        return
    raise MonitorSetupError(f'parameter device is {device!r}: use cpu, cuda, cuda:N or auto')


class _MonitorMixin:
    """The monitor's behaviour; the node classes below only decide how entities are made."""

    lifecycle = False

    # -- construction (both variants) -------------------------------------------------

    def _init_monitor(self) -> None:
        self._declare()
        self._lock = threading.Lock()
        self._latch = _latch()
        self._stop_reason = ''      # why the latch is set
        self._cannot_score = ''     # why the monitor cannot score (setup failed), if it cannot
        self._state = 'unconfigured'
        self._running = False
        self._configured = False
        self.pipeline: Any = None
        self.memory_path = str(self._param('memory'))
        self._entities: list[Any] = []
        self._outputs: dict[str, Any] = {}
        self._vlm: Any = None
        self._vlm_filter: Any = None
        self._decisions: Any = None  # the DecisionPath while active
        self._thread: threading.Thread | None = None
        self._reset_state()
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        # Not a lifecycle publisher: the latched failure state is published in every state.
        self.failure_pub = self.create_publisher(Bool, '~/failure', latched)
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._heartbeat_thread = Heartbeat(float(self._param('heartbeat_period_s')),
                                           self._heartbeat)
        self._heartbeat_thread.start()
        self.add_on_set_parameters_callback(self._on_set_parameters)

    def _reset_state(self) -> None:
        self._ops: list[Callable[[], None]] = []
        self._mailbox = Mailbox()
        self._joints: JointPairing | None = None
        self._counters = Counters()
        self._stamps = StampGaps()
        self._lost_in_transport = 0
        self._episode = 0
        self._last_frame_node_ns: int | None = None  # the last usable (decoded) frame
        self._last_rx_node_ns: int | None = None     # the last frame received
        self._active_since_node_ns: int | None = None
        self._frames_in_episode = 0
        self._last_scored_stamp: int | None = None
        self._missed_at_score: int | None = None
        self._rates: tuple[float, int, int, int, int] | None = None

    # -- settings -----------------------------------------------------------------------

    def _declare(self) -> None:
        declare_parameters(self, MONITOR_PARAMETERS)

    def _param(self, name: str) -> Any:
        return self.get_parameter(name).value

    def check_settings(self) -> None:
        """Every setting that can be checked without loading anything (MonitorSetupError)."""
        p = self._param
        self.memory_path = str(p('memory'))
        if not self.memory_path:
            raise MonitorSetupError(
                'parameter memory is required: give the memory file built by '
                '`fidel build-memory`, e.g. --ros-args -p memory:=/path/to/memory')
        for name, allowed in (('threshold_rule', THRESHOLD_RULES), ('search', ('', *SEARCHES)),
                              ('image_transport', TRANSPORTS), ('vlm.backend', BACKENDS)):
            if p(name) not in allowed:
                raise MonitorSetupError(
                    f'parameter {name} is {p(name)!r}: use one of {", ".join(allowed)}')
        for name in RANGES:
            check_range(name, p(name))
        check_device(str(p('device')))
        try:
            check_policy(float(p('vlm.timeout')), str(p('vlm.on_error')))
            if p('vlm.backend') == 'openai' and p('vlm.url'):
                chat_completions_url(str(p('vlm.url')))
        except ValueError as exc:
            raise MonitorSetupError(str(exc)) from None

    def _check_files(self) -> None:
        """Files named by the settings, before the (slow) memory load."""
        p = self._param
        for name, hint in (('memory', 'build one with `fidel build-memory DEMOS... -o MEMORY` '
                                      'and pass its path'),
                           ('mask', 'give the PNG mask the memory was calibrated with'),
                           ('encoder_weights', 'give the encoder weights file, or leave it '
                                               'empty for the packaged ones')):
            path = str(p(name))
            if path and not Path(path).exists():
                raise FileNotFoundError(f'{name} file {path} does not exist; {hint}')

    # -- configure / activate / deactivate / cleanup ---------------------------------------

    def configure(self) -> None:
        """Check settings and files, load the memory, create outputs and inputs."""
        self.check_settings()
        self._check_files()
        self.pipeline = self._load_pipeline()
        self.pipeline.warm_up()
        p = self._param
        self._task = str(p('task_description')) or self.pipeline.task
        self._heatmap_enabled = bool(p('heatmap.enabled'))
        self._heatmap_every = int(p('heatmap.every_n'))
        self._idle_reset_s = float(p('idle_reset_s'))
        self._input_timeout_s = float(p('input_timeout_s'))
        self._joint_slop_ns = int(float(p('joint_slop_s')) * 1e9)
        self._joint_names = self.pipeline.memory.metadata.get('joint_names') or None
        self._rule = str(p('threshold_rule'))
        self._vlm_backend = str(p('vlm.backend'))
        self._vlm_filter = filter_from_config(
            {name: p(f'vlm.{name}') for name, _, _ in VLM_PARAMETERS})
        self._min_consecutive = int(p('vlm.min_consecutive'))
        self._cooldown = float(p('vlm.cooldown'))
        self._reset_state()
        self._create_entities()
        with self._lock:
            self._cannot_score = ''
            self._configured = True
            self._state = 'inactive'
        self._publish_failure()
        self.get_logger().info(
            f'monitoring {self._image_topic} ({p("image_transport")}) with memory '
            f'{self.memory_path}, rule {self._rule}, search {self.pipeline.search}, '
            f'VLM {self._vlm_backend}')
        for note in live_input_notes(self.pipeline.memory.metadata, self._image_topic,
                                     p('image_transport'),
                                     self.pipeline.encoder.config.get('domain')):
            self.get_logger().warn(note)

    def _create_entities(self) -> None:
        p = self._param
        depth = int(p('qos_depth'))
        reliable = QoSProfile(depth=max(depth, 10), reliability=ReliabilityPolicy.RELIABLE)
        pub = self._output_publisher
        self._outputs = {
            'score': pub(AnomalyScore, '~/score', reliable),
            'heatmap': pub(Image, '~/heatmap', QoSProfile(depth=2)),
            'heatmap_jpeg': pub(CompressedImage, '~/heatmap/compressed', QoSProfile(depth=2)),
            'anomaly': pub(Bool, '~/anomaly', reliable),
            'events': pub(FailureEvent, '~/events', reliable),
        }
        if self.lifecycle:
            self._outputs['diagnostics'] = pub(DiagnosticArray, '/diagnostics', 10)
        sensor_qos = QoSProfile(depth=depth, reliability=qos_profile_sensor_data.reliability,
                                durability=qos_profile_sensor_data.durability,
                                history=qos_profile_sensor_data.history)
        image = self.resolve_topic_name('image')
        if p('image_transport') == 'compressed':
            image_type, self._image_topic = CompressedImage, compressed_topic(image)
        else:
            image_type, self._image_topic = Image, image
        # Frames the middleware dropped before the callback saw them (its queue of qos_depth
        # was full) are reported by the message-lost event and counted too.
        events = SubscriptionEventCallbacks(message_lost=self._on_message_lost)
        # Joint states are small and may come at hundreds of Hz: a deep queue, so that none
        # is overwritten while the executor is busy with a frame (the frame would then be
        # scored without its state).
        joint_qos = QoSProfile(depth=JOINT_QUEUE_DEPTH,
                               reliability=qos_profile_sensor_data.reliability,
                               durability=qos_profile_sensor_data.durability,
                               history=qos_profile_sensor_data.history)
        self._joint_sub = self.create_subscription(
            JointState, 'joint_states', self._on_joints, joint_qos)
        self._joints = JointPairing(self._joint_slop_ns / 1e9, self._joint_names,
                                    self.pipeline.memory.joint_dim or 0,
                                    publishers=self._joint_sub.get_publisher_count)
        self._entities = [
            self.create_subscription(image_type, self._image_topic, self._on_image, sensor_qos,
                                     event_callbacks=events),
            self._joint_sub,
            self.create_service(Trigger, '~/reset', self._on_reset),
        ]
        if self.lifecycle:
            self._entities.append(self._diagnostics_timer())

    def activate(self) -> None:
        """Start the scoring thread and the VLM worker, on replay's decision path."""
        from fidel_ros.runtime.decision import DecisionPath  # torch: not for --help
        if self._vlm_backend != 'none':
            self._vlm = VlmWorker(self._vlm_filter, min_consecutive=self._min_consecutive,
                                  cooldown_s=self._cooldown,
                                  clock=lambda: self._node_ns() / 1e9)
        self._decisions = DecisionPath(self.pipeline, task=self._task, worker=self._vlm,
                                       on_verdict=self._on_verdict,
                                       on_failure=self._on_failure, latch=self._latch)
        self._mailbox.clear()
        with self._lock:
            self._active_since_node_ns = self._node_ns()
            self._last_frame_node_ns = None
            self._state = 'active'
        self._running = True
        self._thread = threading.Thread(target=self._score_loop, name='fidel-scoring',
                                        daemon=True)
        self._thread.start()

    def deactivate(self, timeout: float = 1.0) -> None:
        """Stop the scoring and VLM threads without waiting for a VLM call."""
        self._running = False
        with self._lock:
            if self._configured:
                self._state = 'inactive'
        self._mailbox.wake()
        if self._vlm is not None:
            self._vlm.stop(timeout=0.2)
            self._vlm = None
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        self._decisions = None

    def cleanup(self) -> None:
        """Undo configure(): release the memory, the VLM and the ROS entities."""
        self.deactivate()
        if self._vlm_filter is not None:
            self._vlm_filter.close()
            self._vlm_filter = None
        for entity in self._entities:
            for destroy in (self.destroy_subscription, self.destroy_service,
                            self.destroy_timer):
                try:
                    if destroy(entity):
                        break
                except (TypeError, AttributeError):
                    continue
        for publisher in self._outputs.values():
            self._destroy_output(publisher)
        self._entities, self._outputs = [], {}
        self.pipeline = None
        with self._lock:
            self._configured = False
            self._state = 'unconfigured'

    def teardown(self) -> None:
        """Stop the heartbeat and undo configure(); call before destroy_node()."""
        self._heartbeat_thread.stop()
        if self._configured:
            self.cleanup()

    def cannot_score(self, reason: str) -> None:
        """The monitor cannot score: say why, hold the stop (failure true) until it can."""
        with self._lock:
            self._cannot_score = reason
            self._state = 'cannot score'
        self.get_logger().error(f'cannot score: {reason}; publishing failure=true so the robot '
                                'is stopped')
        self._publish_failure()

    def _load_pipeline(self) -> Any:
        from fidel_ros.runtime.pipeline import OnlinePipeline  # torch: not for --help
        p = self._param
        set_threads(int(p('torch_threads')))  # threads, denormals: as fidel replay
        fraction = float(p('patch_fraction'))
        kwargs: dict[str, Any] = {}
        if p('mask'):
            kwargs['mask'] = str(p('mask'))
        if p('encoder_weights'):
            kwargs['encoder_weights'] = str(p('encoder_weights'))
        pipeline = OnlinePipeline.from_memory_file(
            self.memory_path, search=str(p('search')) or None, device=str(p('device')),
            threshold_rule=str(p('threshold_rule')), debounce=int(p('debounce')), **kwargs)
        self._calibrated_fraction = float(pipeline.patch_fraction)
        if fraction != -1.0:
            pipeline.set_patch_fraction(fraction)
        return pipeline

    # -- runtime parameters ---------------------------------------------------------------

    def _on_set_parameters(self, params: list[Any]) -> Any:
        configured = getattr(self, '_configured', False)
        for param in params:
            if not configured or param.name == 'use_sim_time':
                continue  # before configure, check_settings() judges them; rclpy owns time
            if param.name not in RUNTIME_PARAMETERS:
                return SetParametersResult(
                    successful=False,
                    reason=f'{param.name} cannot change at runtime; restart the node')
            try:
                if param.name in RANGES:
                    check_range(param.name, param.value)
                if param.name == 'patch_fraction':
                    value = float(param.value)
                    self.pipeline.thresholds.with_patch_fraction(
                        self._calibrated_fraction if value == -1.0 else value)
            except ValueError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        if not configured:
            return SetParametersResult(successful=True)
        with self._lock:
            for param in params:
                if param.name == 'patch_fraction':
                    value = float(param.value)
                    fraction = self._calibrated_fraction if value == -1.0 else value
                    self._ops.append(lambda f=fraction: self.pipeline.set_patch_fraction(f))
                elif param.name == 'debounce':
                    n = int(param.value)
                    self._ops.append(lambda n=n: self.pipeline.set_debounce(n))
                elif param.name == 'task_description':
                    self._task = str(param.value) or self.pipeline.task
                    if self._decisions is not None:
                        self._decisions.task = self._task
                elif param.name == 'heatmap.enabled':
                    self._heatmap_enabled = bool(param.value)
                elif param.name == 'heatmap.every_n':
                    self._heatmap_every = int(param.value)
                self.get_logger().info(f'{param.name} set to {param.value!r}')
        return SetParametersResult(successful=True)

    # -- callbacks: store only --------------------------------------------------------------

    def _node_ns(self) -> int:
        return int(self.get_clock().now().nanoseconds)

    def _on_image(self, msg: Any) -> None:
        if not self._running:
            return
        missing = self._stamps.add(conv.header_stamp_ns(msg.header))
        now = self._node_ns()
        with self._lock:
            self._counters.lost_by_stamp += missing
            self._last_rx_node_ns = now
        self._mailbox.put((msg, time.monotonic(), now))

    def _on_joints(self, msg: Any) -> None:
        joint = conv.joint_positions(msg)
        pairing = self._joints
        if joint is not None and pairing is not None:
            pairing.add(conv.header_stamp_ns(msg.header), *joint)

    def _on_message_lost(self, status: Any) -> None:
        with self._lock:
            self._lost_in_transport += int(status.total_count_change)

    # -- scoring thread ---------------------------------------------------------------------

    def _score_loop(self) -> None:
        while self._running:
            item = self._mailbox.take(timeout=0.2)
            if item is None or not self._running:
                continue
            self._counted = False
            try:
                self._score(*item)
            except Exception as exc:  # noqa: BLE001 - keep the node alive, report it
                if not self._running or not rclpy.ok(context=self.context):
                    return
                reason = f'scoring failed: {type(exc).__name__}: {exc}'
                if not self._counted:  # every frame is counted once: scored or skipped
                    self._skip('error', reason)
                else:
                    self._counters.last_error = reason
                    self.get_logger().error(reason, throttle_duration_sec=5.0)

    def _skip(self, kind: str, reason: str) -> None:
        self._counted = True
        with self._lock:
            self._counters.skipped += 1
            self._counters.skip_reasons[kind] += 1
            self._counters.last_error = reason
        self.get_logger().warn(f'skipping frame: {reason}', throttle_duration_sec=5.0)

    def _elapsed_locked(self, stamp_ns: int) -> tuple[int, float]:
        """Camera frames and seconds since the last scored frame.

        Frames: from the header stamps against the camera's measured period when both are
        known, else 1 plus the frames dropped, lost or skipped in between.
        """
        missed = self._mailbox.dropped + self._lost_in_transport + self._counters.skipped
        previous, self._missed_at_score = self._missed_at_score, missed
        counted = 1 if previous is None else 1 + max(0, missed - previous)
        last, self._last_scored_stamp = self._last_scored_stamp, stamp_ns
        if previous is None:
            last = None  # a new episode
        by_stamp = self._stamps.frames_between(last, stamp_ns)
        seconds = (stamp_ns - last) / 1e9 if last is not None and stamp_ns > last else math.nan
        return (by_stamp if by_stamp is not None else counted), seconds

    def _joints_at(self, stamp_ns: int) -> np.ndarray | None:
        """The frame's joint state in the memory's joint order, or None (counted, logged)."""
        pairing = self._joints
        if self.pipeline.memory.joint_dim is None or pairing is None:
            return None
        paired = pairing.pair(stamp_ns, running=lambda: self._running)
        if paired.positions is None:
            with self._lock:
                self._counters.without_joints += 1
            self.get_logger().warn(f'scoring a frame without joint state: {paired.reason}',
                                   throttle_duration_sec=10.0)
        return paired.positions

    def _score(self, msg: Any, received_at: float, received_node_ns: int) -> None:
        from fidel_ros.runtime.pipeline import PipelineError  # torch: not for --help
        started = time.monotonic()
        try:
            rgb = conv.image_msg_to_rgb(msg)
        except ImageDecodeError as exc:
            self._skip(skip_kind(msg), str(exc))
            return
        expected = self.pipeline.expected_image_size
        if expected is not None and tuple(rgb.shape[:2]) != tuple(expected):
            self._skip('size', f'frame is {rgb.shape[1]}x{rgb.shape[0]} but the memory '
                       f'expects {expected[1]}x{expected[0]} (WxH); use the camera '
                       'resolution of the demonstrations or rebuild the memory')
            return
        stamp_ns = conv.header_stamp_ns(msg.header)
        with self._lock:
            last = self._last_frame_node_ns
            if (self._idle_reset_s > 0 and last is not None
                    and received_node_ns - last > self._idle_reset_s * 1e9):
                self.get_logger().info(
                    f'no frame for {(received_node_ns - last) / 1e9:.1f} s: new episode')
                self._new_episode_locked(clear_latch=False)
            self._last_frame_node_ns = received_node_ns
            ops, self._ops = self._ops, []
            frames, seconds = self._elapsed_locked(stamp_ns)
        for op in ops:
            op()
        try:
            decision = self._decisions.step(rgb, self._joints_at(stamp_ns), stamp_ns,
                                            elapsed_frames=frames, context=msg.header)
        except PipelineError as exc:
            self._skip('invalid', str(exc))
            return
        result = decision.result
        with self._lock:
            self._frames_in_episode += 1
            n_frame = self._frames_in_episode
            self._counters.scored += 1
            self._counted = True
            self._counters.anomalies += bool(result.anomaly)
            self._counters.queue_age_s = started - received_at
            heatmap_on = self._heatmap_enabled and n_frame % self._heatmap_every == 0
        header = msg.header
        latency = time.monotonic() - received_at
        fields = conv.score_fields(result, seconds if math.isfinite(seconds) else 0.0, latency)
        self._outputs['score'].publish(conv.score_msg(header, fields))
        self._outputs['anomaly'].publish(Bool(data=bool(result.anomaly)))
        with self._lock:
            self._counters.latencies.append(latency)
        raw_pub, jpeg_pub = self._outputs['heatmap'], self._outputs['heatmap_jpeg']
        if heatmap_on and (raw_pub.get_subscription_count() or jpeg_pub.get_subscription_count()):
            overlay = decision.overlay
            if overlay is None:
                overlay = calibrated_overlay(rgb, result.heatmap, self.pipeline.thresholds,
                                             result.t_min, self.pipeline.memory.grid)
            if raw_pub.get_subscription_count():
                raw_pub.publish(conv.rgb_to_image_msg(overlay, header))
            if jpeg_pub.get_subscription_count():
                jpeg_pub.publish(conv.compressed_image_msg(overlay, header))

    # -- anomaly -> failure: callbacks of the decision path --------------------------------

    def _on_failure(self, stamp_ns: int, reason: str, header: Any) -> None:
        """The latch's rising edge (scoring, VLM or heartbeat thread)."""
        with self._lock:
            self._stop_reason = reason
            self._counters.failures += 1
        self._publish_failure()
        self.get_logger().warn(f'FAILURE latched ({reason}) at stamp {stamp_ns} ns')

    def _confirm_failure(self, reason: str) -> None:
        """A failure the node itself finds (no usable frame for input_timeout_s)."""
        stamp, decisions = self._node_ns(), self._decisions
        if decisions is not None:
            decisions.confirm(stamp, reason)  # calls _on_failure on the rising edge
            return
        with self._lock:  # deactivated meanwhile: the latch is still the node's
            edge = self._latch.confirm(stamp)
        if edge:
            self._on_failure(stamp, reason, None)

    def _on_verdict(self, request: Any, verdict: Any, confirmed: bool) -> None:
        """Every verdict of the current episode: an event on ~/events."""
        if not self._running:
            return
        if verdict.verdict != 'failure':
            self.get_logger().info(f'VLM: benign anomaly ({verdict.explanation})')
        if not verdict.ok:
            with self._lock:
                self._counters.last_error = f'VLM: {verdict.error}'
        self._outputs['events'].publish(conv.event_msg(
            request.context, verdict.verdict, verdict.ok, request.score or 0.0, request.t_min,
            verdict.explanation, verdict.backend, verdict.error, verdict.latency_s,
            request.current_rgb, request.reference_rgb, request.heatmap_rgb,
            difference=verdict.difference))

    # -- reset, heartbeat, diagnostics ------------------------------------------------------

    def _new_episode_locked(self, clear_latch: bool) -> None:
        # the decision path resets the pipeline before it scores the next frame
        if self._decisions is not None:
            self._decisions.reset(clear_latch=clear_latch)
        elif clear_latch:
            self._latch.reset()
        self._episode += 1
        if self._joints is not None:
            self._joints.new_episode()
        self._frames_in_episode = 0
        self._missed_at_score = None
        self._counters.resets += 1
        if clear_latch:
            self._stop_reason = ''

    def _on_reset(self, request: Any, response: Any) -> Any:
        with self._lock:
            self._new_episode_locked(clear_latch=True)
            episode = self._episode
            if self._active_since_node_ns is not None:
                self._active_since_node_ns = self._node_ns()
                self._last_frame_node_ns = None
        self._publish_failure()
        self.get_logger().info(f'reset: episode {episode} starts, failure latch cleared')
        response.success = True
        response.message = f'episode {episode} started'
        return response

    def stop_required(self) -> bool:
        with self._lock:
            return self._latch.failed or bool(self._cannot_score)

    def _publish_failure(self) -> None:
        self.failure_pub.publish(Bool(data=self.stop_required()))

    def _heartbeat(self) -> None:
        self._check_input_timeout()
        self._publish_failure()

    def _check_input_timeout(self) -> None:
        with self._lock:
            if (not self._running or self._input_timeout_s <= 0 or self._latch.failed
                    or self._active_since_node_ns is None):
                return
            since = self._last_frame_node_ns or self._active_since_node_ns
            silent_s = (self._node_ns() - since) / 1e9
        if silent_s > self._input_timeout_s:
            self._confirm_failure(f'no usable frame on {self._image_topic} for '
                                  f'{silent_s:.1f} s (input_timeout_s {self._input_timeout_s})')

    def diagnostics(self) -> dict[str, str]:
        """The values published on /diagnostics, as strings."""
        now = time.monotonic()
        with self._lock:
            c = self._counters
            latencies = list(c.latencies)
            received, scored, dropped = self._mailbox.received, c.scored, self._mailbox.dropped
            # Frames the camera sent that never reached the callback (seen as stamp gaps or
            # reported lost by DDS) are frames this node could not keep up with, too.
            lost = c.lost_by_stamp + self._lost_in_transport
            previous, self._rates = self._rates, (now, received, scored, dropped, lost)
            if previous is not None and now > previous[0]:
                dt = now - previous[0]
                input_hz, scored_hz = (received - previous[1]) / dt, (scored - previous[2]) / dt
                lost_now = lost - previous[4]
                dropped_window = (dropped - previous[3] + lost_now,
                                  received - previous[1] + lost_now)
            else:
                input_hz = scored_hz = math.nan
                dropped_window = (0, 0)
            since = self._last_rx_node_ns
            values = {
                'state': self._state, 'input_topic': getattr(self, '_image_topic', ''),
                'received': received, 'scored': scored, 'dropped': dropped,
                'skipped': c.skipped, 'lost_before_node': self._lost_in_transport,
                'lost_by_stamp': c.lost_by_stamp, 'without_joints': c.without_joints,
                'input_hz': f'{input_hz:.2f}', 'scored_hz': f'{scored_hz:.2f}',
                'seconds_since_frame': ('never' if since is None else
                                        f'{(self._node_ns() - since) / 1e9:.2f}'),
                'skip_reasons': ', '.join(f'{k}: {v}' for k, v in sorted(c.skip_reasons.items())),
                'anomalies': c.anomalies, 'failures': c.failures,
                'failure_latched': self._latch.failed, 'stop_reason': self._stop_reason,
                'cannot_score': self._cannot_score, 'episode': self._episode,
                'resets': c.resets, 'queue_age_s': f'{c.queue_age_s:.4f}',
                'latency_p50_s': f'{percentile(latencies, 50):.4f}',
                'latency_p95_s': f'{percentile(latencies, 95):.4f}',
                'last_error': c.last_error,
            }
            self._dropped_window = dropped_window
        stats = self._vlm.stats() if self._vlm is not None else None
        values['vlm_backend'] = getattr(self, '_vlm_backend', '')
        values['vlm_calls'] = stats.calls if stats else 0
        values['vlm_errors'] = stats.errors if stats else 0
        values['vlm_in_flight'] = stats.in_flight if stats else False
        values['vlm_latency_s'] = f'{stats.last_latency_s:.3f}' if stats else 'nan'
        return {k: str(v) for k, v in values.items()}

    def diagnostic_level(self, values: dict[str, str]) -> tuple[int, str]:
        """(level, message): ERROR when it cannot score; STALE/WARN when frames do not come
        or are dropped; a latched task failure is a value, not a fault of the node."""
        if values['cannot_score']:
            return DiagnosticStatus.ERROR, f'cannot score: {values["cannot_score"]}'
        if values['seconds_since_frame'] == 'never':
            return DiagnosticStatus.WARN, (
                f'no frame received on {values["input_topic"]}: check the topic name, its '
                'type (image_transport) and QoS')
        if float(values['seconds_since_frame']) > 2.0:
            return DiagnosticStatus.STALE, (
                f'no frame on {values["input_topic"]} for {values["seconds_since_frame"]} s')
        dropped, received = self._dropped_window
        if received and dropped / received > MAX_DROPPED_FRACTION:
            return DiagnosticStatus.WARN, (
                f'cannot keep up: scoring {values["scored_hz"]} Hz of {values["input_hz"]} Hz '
                f'received ({dropped} of {received} camera frames dropped or lost before the '
                'node in the last second)')
        latched = ' (failure latched)' if values['failure_latched'] == 'True' else ''
        return DiagnosticStatus.OK, f'monitoring at {values["scored_hz"]} Hz{latched}'

    def _diagnostics_timer(self) -> Any:
        return self.create_timer(1.0, self._publish_diagnostics, clock=self._steady)

    def _publish_diagnostics(self) -> None:
        values = self.diagnostics()
        level, message = self.diagnostic_level(values)
        status = DiagnosticStatus(name=f'{self.get_fully_qualified_name()}: monitor',
                                  hardware_id=self.memory_path, level=level, message=message)
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        publisher = self._outputs.get('diagnostics') or getattr(
            self, '_outputs_always', {}).get('diagnostics')
        if publisher is not None:
            publisher.publish(array)


def _latch() -> Any:
    from fidel_ros.runtime.decision import FailureLatch  # torch: not for --help
    return FailureLatch()


class Monitor(_MonitorMixin, Node):
    """The FIDeL monitoring node, unmanaged: configures and activates itself at start-up.

    Bad settings raise MonitorSetupError from the constructor. The memory loads in a
    callback after spinning starts, so the heartbeat runs meanwhile; if it cannot load,
    the node stays up in the cannot-score state, holding failure=true.
    """

    def __init__(self) -> None:
        Node.__init__(self, 'fidel')
        self._init_monitor()
        self.check_settings()
        # The plain node reports on /diagnostics from the start, cannot-score included.
        self._outputs_always = {'diagnostics': self.create_publisher(DiagnosticArray,
                                                                     '/diagnostics', 10)}
        self._diagnostics_timer()
        self._setup_timer = self.create_timer(0.0, self._setup_once, clock=self._steady)

    def _output_publisher(self, kind: Any, name: str, qos: Any) -> Any:
        return self.create_publisher(kind, name, qos)

    def _destroy_output(self, publisher: Any) -> None:
        self.destroy_publisher(publisher)

    def _setup_once(self) -> None:
        self.destroy_timer(self._setup_timer)
        try:
            self.configure()
        except (ValueError, OSError, ImportError, RuntimeError) as exc:
            self.cannot_score(str(exc))
            return
        self.activate()


class LifecycleMonitor(_MonitorMixin, LifecycleNode):
    """The managed variant: configure loads the memory, activate starts scoring.

    A failed configure leaves the node unconfigured in the cannot-score state (failure=true)
    until a configure succeeds.
    """

    lifecycle = True

    def __init__(self) -> None:
        LifecycleNode.__init__(self, 'fidel')
        self._init_monitor()

    def _output_publisher(self, kind: Any, name: str, qos: Any) -> Any:
        return self.create_lifecycle_publisher(kind, name, qos)

    def _destroy_output(self, publisher: Any) -> None:
        self.destroy_lifecycle_publisher(publisher)

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.configure()
        except (ValueError, OSError, ImportError, RuntimeError) as exc:
            self.get_logger().error(f'configure failed: {exc}')
            self.cleanup()
            self.cannot_score(str(exc))
            return TransitionCallbackReturn.FAILURE
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.activate()
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.deactivate()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.cleanup()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.cleanup()
        return TransitionCallbackReturn.SUCCESS


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='monitor',
        description='Node fidel: scores camera frames against a FIDeL memory and publishes '
                    '~/score, ~/heatmap, ~/anomaly, ~/failure (latched, the heartbeat), '
                    '~/events and /diagnostics; service ~/reset. Settings are ROS parameters '
                    '(memory is required), e.g. monitor --ros-args -p memory:=memory.fidel '
                    '-r image:=/camera/image_raw, or --params-file config/monitor.yaml.')
    parser.add_argument('--lifecycle', action='store_true',
                        help='run as a managed (lifecycle) node: configure loads the memory, '
                             'activate starts scoring')
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``monitor`` executable."""
    own, ros_args = split_ros_args(program_args(argv))
    args = build_parser().parse_args(own)

    rclpy.init(args=['monitor', *ros_args])
    node: Any = None
    try:
        try:
            node = LifecycleMonitor() if args.lifecycle else Monitor()
        except (ValueError, ParameterException, NameValidationException) as exc:
            print(f'monitor: cannot start: {exc}', file=sys.stderr)
            return 2
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.teardown()
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
