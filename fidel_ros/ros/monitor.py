"""Node ``fidel`` (executable ``monitor``): scores camera frames against a memory of demos.

Threads: the camera and joint-state callbacks only store the newest message (a one-slot
mailbox; an overwritten frame is counted as dropped); a scoring thread runs the
``OnlinePipeline``; the VLM runs in the semantic filter's ``VlmWorker`` thread; services,
parameters and diagnostics run on a MultiThreadedExecutor. So a slow VLM never delays a
score and a slow score never blocks the camera callback.
"""

from __future__ import annotations

import argparse
import collections
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from fidel_ros.ros.common import program_args, split_ros_args

THRESHOLD_RULES = ('cp_space', 'cp_time', 'gaussian', 'global_quantile')
SEARCHES = ('', 'tracked', 'full')
TRANSPORTS = ('raw', 'compressed')
RUNTIME_PARAMETERS = ('task_description', 'patch_fraction', 'debounce', 'heatmap.enabled',
                      'heatmap.every_n')


class MonitorSetupError(ValueError):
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
class Counters:
    """What the node did with the frames it received (reported on /diagnostics)."""

    scored: int = 0
    skipped: int = 0
    skip_reasons: collections.Counter = field(default_factory=collections.Counter)
    anomalies: int = 0
    failures: int = 0
    resets: int = 0
    last_error: str = ''
    queue_age_s: float = float('nan')
    latencies: collections.deque = field(default_factory=lambda: collections.deque(maxlen=500))


def percentile(values: Sequence[float], q: float) -> float:
    """q-th percentile of ``values`` (NaN when empty)."""
    if not values:
        return float('nan')
    return float(np.percentile(np.asarray(values, dtype=np.float64), q))


def skip_kind(msg: Any) -> str:
    """Why an image message that failed to decode was bad: empty, encoding or corrupt."""
    from fidel_ros.data.images import SUPPORTED_ENCODINGS
    if len(getattr(msg, 'data', b'')) == 0 or (
            hasattr(msg, 'encoding') and int(msg.height) * int(msg.width) == 0):
        return 'empty'
    if hasattr(msg, 'encoding') and str(msg.encoding) not in SUPPORTED_ENCODINGS:
        return 'encoding'
    return 'corrupt'


def _make_node_classes() -> tuple[type, type]:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from fidel_msgs.msg import AnomalyScore, FailureEvent
    from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                    ParameterType, SetParametersResult)
    from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
    from rclpy.event_handler import SubscriptionEventCallbacks
    from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from sensor_msgs.msg import CompressedImage, Image, JointState
    from std_msgs.msg import Bool
    from std_srvs.srv import Trigger

    from fidel_ros.data.images import ImageDecodeError
    from fidel_ros.ros import conversions as conv
    from fidel_ros.semantic import VLM_PARAMETERS, JudgeRequest, VlmWorker, filter_from_config
    from fidel_ros.semantic.backends import check_policy

    @dataclass
    class MonitorRequest(JudgeRequest):
        """A VLM request with what the node needs to publish its verdict."""

        header: Any = None
        t_min: int = 0
        episode: int = 0

    kinds = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
             float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING}

    def descriptor(text: str, default: Any, runtime: bool = False,
                   float_range: tuple[float, float] | None = None,
                   int_range: tuple[int, int] | None = None) -> ParameterDescriptor:
        desc = ParameterDescriptor(description=text, type=kinds[type(default)],
                                   read_only=not runtime)
        if float_range is not None:
            desc.floating_point_range = [FloatingPointRange(
                from_value=float_range[0], to_value=float_range[1], step=0.0)]
        if int_range is not None:
            desc.integer_range = [IntegerRange(
                from_value=int_range[0], to_value=int_range[1], step=1)]
        return desc

    class Monitor(Node):
        """The FIDeL monitoring node (a plain node: starts scoring at once)."""

        def __init__(self, lifecycle: bool = False) -> None:
            super().__init__('fidel')
            self._declare()
            self._setup_done = False
            self._running = False
            if not lifecycle:
                self.setup()
                self.start()

        def setup(self) -> None:
            """Check the parameters, load the memory, create publishers and subscriptions."""
            p = self._param
            self.memory_path = str(p('memory'))
            if not self.memory_path:
                raise MonitorSetupError(
                    'parameter memory is required: give the memory file built by '
                    '`fidel build-memory`, e.g. --ros-args -p memory:=/path/to/memory')
            for name, allowed in (('threshold_rule', THRESHOLD_RULES), ('search', SEARCHES),
                                  ('image_transport', TRANSPORTS)):
                if p(name) not in allowed:
                    raise MonitorSetupError(
                        f'parameter {name} is {p(name)!r}: use one of {", ".join(allowed)}')
            self._check_patch_fraction(float(p('patch_fraction')))
            check_policy(float(p('vlm.timeout')), str(p('vlm.on_error')))
            if not Path(self.memory_path).exists():
                raise FileNotFoundError(
                    f'memory file {self.memory_path} does not exist; build one with '
                    '`fidel build-memory DEMOS... -o MEMORY` and pass its path')
            self.pipeline = self._load_pipeline()
            self.pipeline.warm_up()
            self._task = str(p('task_description')) or self.pipeline.task
            self._heatmap_enabled = bool(p('heatmap.enabled'))
            self._heatmap_every = int(p('heatmap.every_n'))
            self._idle_reset_s = float(p('idle_reset_s'))
            self._vlm_backend = str(p('vlm.backend'))
            self._vlm_filter = filter_from_config(
                {name: p(f'vlm.{name}') for name, _, _ in VLM_PARAMETERS})
            self._vlm: Any = None
            self._min_consecutive = int(p('vlm.min_consecutive'))
            self._cooldown = float(p('vlm.cooldown'))

            # short critical sections only: latch, counters, episode, pending pipeline ops;
            # the pipeline itself is only touched by the scoring thread
            self._lock = threading.Lock()
            self._ops: list[Callable[[], None]] = []
            self._mailbox = Mailbox()
            # recent joint states (stamp_ns, positions); a frame takes the nearest in time
            self._joints: collections.deque = collections.deque(maxlen=64)
            # the last scored frames, sent as a clip when vlm.clip_frames > 1
            self._recent: collections.deque = collections.deque(maxlen=4)
            self._joints_lock = threading.Lock()
            self._counters = Counters()
            self._failed = False
            self._episode = 0
            self._last_frame_at: float | None = None
            self._frames_in_episode = 0
            # Frames dropped, lost or skipped when the last frame was scored (None: new episode).
            self._missed_at_score: int | None = None
            self._thread: threading.Thread | None = None

            depth = int(p('qos_depth'))
            reliable = QoSProfile(depth=max(depth, 10), reliability=ReliabilityPolicy.RELIABLE)
            latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.TRANSIENT_LOCAL)
            self.score_pub = self.create_publisher(AnomalyScore, '~/score', reliable)
            self.heatmap_pub = self.create_publisher(Image, '~/heatmap', QoSProfile(depth=2))
            self.anomaly_pub = self.create_publisher(Bool, '~/anomaly', reliable)
            self.failure_pub = self.create_publisher(Bool, '~/failure', latched)
            self.events_pub = self.create_publisher(FailureEvent, '~/events', reliable)
            self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
            self.failure_pub.publish(Bool(data=False))

            sensor_qos = QoSProfile(depth=depth, reliability=qos_profile_sensor_data.reliability,
                                    durability=qos_profile_sensor_data.durability,
                                    history=qos_profile_sensor_data.history)
            image_type = CompressedImage if p('image_transport') == 'compressed' else Image
            # Frames the middleware dropped before the callback saw them (its queue of
            # qos_depth was full) are reported by the message-lost event and counted too.
            self._lost_in_transport = 0
            events = SubscriptionEventCallbacks(message_lost=self._on_message_lost)
            self._entities = [
                self.create_subscription(image_type, 'image', self._on_image, sensor_qos,
                                         callback_group=MutuallyExclusiveCallbackGroup(),
                                         event_callbacks=events),
                self.create_subscription(JointState, 'joint_states', self._on_joints,
                                         sensor_qos,
                                         callback_group=MutuallyExclusiveCallbackGroup())]
            services = MutuallyExclusiveCallbackGroup()
            self._entities.append(self.create_service(Trigger, '~/reset', self._on_reset,
                                                      callback_group=services))
            self._entities.append(self.create_timer(1.0, self._publish_diagnostics,
                                                    callback_group=services))
            self._entities += [self.score_pub, self.heatmap_pub, self.anomaly_pub,
                               self.failure_pub, self.events_pub, self.diag_pub]
            self.add_on_set_parameters_callback(self._on_set_parameters)
            self._setup_done = True
            self.get_logger().info(
                f'monitoring {self.resolve_topic_name("image")} ({p("image_transport")}) with '
                f'memory {self.memory_path}, rule {p("threshold_rule")}, search {p("search")}, '
                f'VLM {self._vlm_backend}')
            from fidel_ros.data.storage import live_input_notes
            for note in live_input_notes(self.pipeline.memory.metadata,
                                         self.resolve_topic_name('image'),
                                         p('image_transport'),
                                         self.pipeline.encoder.config.get('domain')):
                self.get_logger().warn(note)

        def start(self) -> None:
            """Start the scoring thread and the VLM worker."""
            if self._vlm_backend != 'none':
                self._vlm = VlmWorker(self._vlm_filter, min_consecutive=self._min_consecutive,
                                      cooldown_s=self._cooldown, on_verdict=self._on_verdict)
            self._mailbox.clear()
            self._running = True
            self._thread = threading.Thread(target=self._score_loop, name='fidel-scoring',
                                            daemon=True)
            self._thread.start()

        def stop(self, timeout: float = 1.0) -> None:
            """Stop the scoring and VLM threads without waiting for a VLM call."""
            self._running = False
            if not self._setup_done:
                return
            self._mailbox.wake()
            if self._vlm is not None:
                self._vlm.stop(timeout=0.2)
                self._vlm = None
            if self._thread is not None:
                self._thread.join(timeout)
                self._thread = None

        def teardown(self) -> None:
            """Undo setup(): release the memory, the VLM and the ROS entities."""
            self.stop()
            if not self._setup_done:
                return
            self._vlm_filter.close()
            self.remove_on_set_parameters_callback(self._on_set_parameters)
            for entity in self._entities:
                for destroy in (self.destroy_subscription, self.destroy_service,
                                self.destroy_timer, self.destroy_publisher):
                    try:
                        if destroy(entity):
                            break
                    except (TypeError, AttributeError):
                        continue
            self._entities = []
            self.pipeline = None
            self._setup_done = False

        # -- parameters --------------------------------------------------------------

        def _declare(self) -> None:
            d = self.declare_parameter
            d('memory', '', descriptor('Memory file built by `fidel build-memory` (required).',
                                       ''))
            d('threshold_rule', 'cp_space', descriptor(
                'Decision rule: cp_space (CP time+space), cp_time, gaussian, global_quantile.',
                ''))
            d('patch_fraction', -1.0, descriptor(
                'CP-space: fraction of watched patches above their bound that makes a frame '
                'anomalous, in (0, 1]; -1 keeps the fraction the memory was calibrated with.',
                0.0, runtime=True, float_range=(-1.0, 1.0)))
            d('mask', '', descriptor(
                'Optional mask image (PNG, camera size, white = watched); it must be the one '
                'the memory was calibrated with (fidel build-memory --mask).', ''))
            d('search', '', descriptor(
                'Alignment search: tracked (few steps per frame, real time) or full; empty: '
                'the one the memory was calibrated with (another one is refused).', ''))
            d('device', 'cpu', descriptor('Torch device: cpu, cuda, cuda:N or auto.', ''))
            d('torch_threads', 1, descriptor(
                'CPU threads for torch (0: torch default). One thread is faster on small '
                'machines shared with DDS, the camera driver and the policy: see '
                'docs/benchmarks.md.', 0, int_range=(0, 256)))
            d('encoder_weights', '', descriptor(
                'Optional local weights of the memory\'s encoder (default: the packaged ones).',
                ''))
            d('task_description', '', descriptor(
                'Task told to the VLM; empty uses the task stored in the memory.', '',
                runtime=True))
            d('debounce', 1, descriptor(
                'Anomalous frames in a row before the anomaly flag is raised.', 0, runtime=True,
                int_range=(1, 1000)))
            d('heatmap.enabled', True, descriptor('Publish the heatmap overlay on ~/heatmap.',
                                                  True, runtime=True))
            d('heatmap.every_n', 1, descriptor('Publish the heatmap of every n-th scored frame.',
                                               0, runtime=True, int_range=(1, 1000)))
            d('image_transport', 'raw', descriptor(
                'raw (sensor_msgs/Image) or compressed (sensor_msgs/CompressedImage).', ''))
            d('qos_depth', 1, descriptor('History depth of the camera subscription.', 0,
                                         int_range=(1, 100)))
            d('idle_reset_s', 0.0, descriptor(
                'Start a new episode when no frame came for this many seconds (0: never).', 0.0,
                float_range=(0.0, 86400.0)))
            for name, default, text in VLM_PARAMETERS:
                d(f'vlm.{name}', default, descriptor(f'VLM: {text}.', default))

        def _param(self, name: str) -> Any:
            return self.get_parameter(name).value

        @staticmethod
        def _check_patch_fraction(value: float) -> None:
            if value != -1.0 and not 0.0 < value <= 1.0:
                raise MonitorSetupError(
                    f'patch_fraction {value} is not in (0, 1]; use -1 for the calibrated one')

        def _load_pipeline(self) -> Any:
            from fidel_ros.pipeline import OnlinePipeline
            p = self._param
            if int(p('torch_threads')) > 0:
                from fidel_ros.settings import set_threads as configure
                configure(int(p('torch_threads')))  # threads, denormals: as fidel replay
            fraction = float(p('patch_fraction'))
            kwargs: dict[str, Any] = {}
            if p('mask'):
                kwargs['mask'] = str(p('mask'))
            if p('encoder_weights'):
                kwargs['encoder_weights'] = str(p('encoder_weights'))
            pipeline = OnlinePipeline.from_memory_file(
                self.memory_path, search=str(p('search')) or None, device=str(p('device')),
                threshold_rule=str(p('threshold_rule')), debounce=int(p('debounce')),
                **kwargs)
            self._calibrated_fraction = float(pipeline.patch_fraction)
            if fraction != -1.0:
                pipeline.set_patch_fraction(fraction)
            return pipeline

        def _on_set_parameters(self, params: list[Any]) -> Any:
            for param in params:
                if param.name not in RUNTIME_PARAMETERS:
                    return SetParametersResult(
                        successful=False,
                        reason=f'{param.name} cannot change at runtime; restart the node')
                if param.name == 'patch_fraction':
                    try:
                        self._check_patch_fraction(float(param.value))
                    except MonitorSetupError as exc:
                        return SetParametersResult(successful=False, reason=str(exc))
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
                    elif param.name == 'heatmap.enabled':
                        self._heatmap_enabled = bool(param.value)
                    elif param.name == 'heatmap.every_n':
                        self._heatmap_every = int(param.value)
                    self.get_logger().info(f'{param.name} set to {param.value!r}')
            return SetParametersResult(successful=True)

        # -- callbacks: store only ---------------------------------------------------

        def _on_image(self, msg: Any) -> None:
            if self._running:
                self._mailbox.put((msg, time.monotonic()))

        def _on_joints(self, msg: Any) -> None:
            positions = conv.joint_positions(msg)
            if positions is not None:
                with self._joints_lock:
                    self._joints.append((conv.header_stamp_ns(msg.header), positions))

        # -- scoring thread -------------------------------------------------------------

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

        def _elapsed_frames_locked(self) -> int:
            """Camera frames since the last scored one: 1 plus those missed in between."""
            missed = self._mailbox.dropped + self._lost_in_transport + self._counters.skipped
            previous, self._missed_at_score = self._missed_at_score, missed
            return 1 if previous is None else 1 + max(0, missed - previous)

        def _joints_at(self, stamp_ns: int) -> np.ndarray | None:
            """The received joint state nearest in time to ``stamp_ns``, if it fits the memory."""
            expected = self.pipeline.memory.joint_dim
            with self._joints_lock:
                if not self._joints or expected is None:
                    return None
                joints = min(self._joints, key=lambda j: abs(j[0] - stamp_ns))[1]
            if joints.size != expected:
                self.get_logger().warn(
                    f'joint state has {joints.size} positions, the memory {expected}: '
                    'ignoring joint states', throttle_duration_sec=10.0)
                return None
            return joints

        def _score(self, msg: Any, received_at: float) -> None:
            from fidel_ros.pipeline import PipelineError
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
                idle = (self._idle_reset_s > 0 and self._last_frame_at is not None
                        and received_at - self._last_frame_at > self._idle_reset_s)
                if idle:
                    self.get_logger().info(
                        f'no frame for {received_at - self._last_frame_at:.1f} s: new episode')
                    self._new_episode_locked()
                self._last_frame_at = received_at
                ops, self._ops = self._ops, []
                elapsed = self._elapsed_frames_locked()
            for op in ops:
                op()
            try:
                result = self.pipeline.process(rgb, self._joints_at(stamp_ns), stamp_ns,
                                               elapsed_frames=elapsed)
            except PipelineError as exc:
                self._skip('invalid', str(exc))
                return
            with self._lock:
                episode = self._episode
                failed = self._failed
                self._frames_in_episode += 1
                n_frame = self._frames_in_episode
                self._counters.scored += 1
                self._counted = True
                self._counters.anomalies += bool(result.anomaly)
                self._counters.queue_age_s = started - received_at
                heatmap_on = self._heatmap_enabled and n_frame % self._heatmap_every == 0
                task = self._task
            header = msg.header
            latency = time.monotonic() - received_at
            self.score_pub.publish(conv.score_msg(result, header, latency))
            self.anomaly_pub.publish(Bool(data=bool(result.anomaly)))
            with self._lock:
                self._counters.latencies.append(latency)
            overlay = None
            if heatmap_on and self.heatmap_pub.get_subscription_count() > 0:
                overlay = self._overlay(rgb, result.heatmap)
                self.heatmap_pub.publish(conv.rgb_to_image_msg(overlay, header))
            with self._lock:
                recent = tuple(self._recent)
                self._recent.append(rgb)  # the frames before the next one, for a VLM clip
            if result.anomaly and not failed:
                self._on_anomaly(result, rgb, overlay, header, episode, task, recent)
            elif not result.anomaly and self._vlm is not None:
                self._vlm.notify_nominal()

        def _overlay(self, rgb: np.ndarray, heatmap: np.ndarray) -> np.ndarray:
            from fidel_ros.plots import overlay_heatmap
            return overlay_heatmap(rgb, heatmap)

        # -- anomaly -> failure ------------------------------------------------------

        def _on_anomaly(self, result: Any, rgb: np.ndarray, overlay: np.ndarray | None,
                        header: Any, episode: int, task: str,
                        recent: tuple[np.ndarray, ...] = ()) -> None:
            reference = self.pipeline.reference_frame(int(result.t_min))
            if overlay is None:
                overlay = self._overlay(rgb, result.heatmap)
            if self._vlm is None:
                self._confirm_failure(header, episode)
                self.events_pub.publish(conv.event_msg(
                    header, 'failure', True, result.score, result.t_min,
                    'no VLM configured: every anomaly is a failure', 'none', None, 0.0,
                    rgb, reference, overlay))
                return
            self._vlm.submit(MonitorRequest(
                task=task, reference_rgb=reference, current_rgb=rgb, heatmap_rgb=overlay,
                recent_rgb=recent,
                stamp_ns=conv.header_stamp_ns(header), score=float(result.score),
                header=header, t_min=int(result.t_min), episode=episode))

        def _confirm_failure(self, header: Any, episode: int) -> bool:
            with self._lock:
                if self._failed or episode != self._episode:
                    return False
                self._failed = True
                self._counters.failures += 1
            if self._vlm is not None:
                self._vlm.reset()  # nothing left to judge in this episode
            self.failure_pub.publish(Bool(data=True))
            self.get_logger().warn(
                f'FAILURE confirmed at frame stamp {conv.header_stamp_ns(header)} ns')
            return True

        def _on_verdict(self, request: Any, verdict: Any) -> None:
            with self._lock:
                current = request.episode == self._episode and not self._failed
            if not current or not self._running:
                return  # a verdict of an earlier episode, or after the failure latched
            header = request.header
            if verdict.verdict == 'failure':
                self._confirm_failure(header, request.episode)
            else:
                self.get_logger().info(f'VLM: benign anomaly ({verdict.explanation})')
            if not verdict.ok:
                with self._lock:
                    self._counters.last_error = f'VLM: {verdict.error}'
            self.events_pub.publish(conv.event_msg(
                header, verdict.verdict, verdict.ok, request.score or 0.0, request.t_min,
                verdict.explanation, verdict.backend, verdict.error, verdict.latency_s,
                request.current_rgb, request.reference_rgb, request.heatmap_rgb,
                difference=verdict.difference))

        # -- reset, diagnostics, shutdown --------------------------------------------

        def _new_episode_locked(self) -> None:
            # the scoring thread resets the pipeline before it scores the next frame
            self._ops.append(self.pipeline.reset)
            if self._vlm is not None:
                self._vlm.reset()
            self._episode += 1
            self._recent.clear()
            self._frames_in_episode = 0
            self._missed_at_score = None
            self._counters.resets += 1
            if self._failed:
                self._failed = False
            self.failure_pub.publish(Bool(data=False))

        def _on_reset(self, request: Any, response: Any) -> Any:
            with self._lock:
                self._new_episode_locked()
                episode = self._episode
            self.get_logger().info(f'reset: episode {episode} starts, failure latch cleared')
            response.success = True
            response.message = f'episode {episode} started'
            return response

        def diagnostics(self) -> dict[str, str]:
            """The values published on /diagnostics, as strings."""
            with self._lock:
                c = self._counters
                latencies = list(c.latencies)
                values = {
                    'received': self._mailbox.received, 'scored': c.scored,
                    'dropped': self._mailbox.dropped, 'skipped': c.skipped,
                    'lost_before_node': self._lost_in_transport,
                    'skip_reasons': ', '.join(f'{k}: {v}' for k, v in
                                              sorted(c.skip_reasons.items())),
                    'anomalies': c.anomalies, 'failures': c.failures,
                    'failure_latched': self._failed, 'episode': self._episode,
                    'resets': c.resets, 'queue_age_s': f'{c.queue_age_s:.4f}',
                    'latency_p50_s': f'{percentile(latencies, 50):.4f}',
                    'latency_p95_s': f'{percentile(latencies, 95):.4f}',
                    'last_error': c.last_error,
                }
            stats = self._vlm.stats() if self._vlm is not None else None
            values['vlm_backend'] = self._vlm_backend
            values['vlm_calls'] = stats.calls if stats else 0
            values['vlm_errors'] = stats.errors if stats else 0
            values['vlm_in_flight'] = stats.in_flight if stats else False
            values['vlm_latency_s'] = f'{stats.last_latency_s:.3f}' if stats else 'nan'
            return {k: str(v) for k, v in values.items()}

        def _on_message_lost(self, status: Any) -> None:
            with self._lock:
                self._lost_in_transport += int(status.total_count_change)

        def _publish_diagnostics(self) -> None:
            values = self.diagnostics()
            status = DiagnosticStatus(name='fidel: monitor', hardware_id=self.memory_path)
            if values['failure_latched'] == 'True':
                status.level, status.message = DiagnosticStatus.ERROR, 'failure latched'
            elif values['last_error']:
                status.level, status.message = DiagnosticStatus.WARN, values['last_error']
            else:
                status.level, status.message = DiagnosticStatus.OK, 'monitoring'
            status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
            array = DiagnosticArray(status=[status])
            array.header.stamp = self.get_clock().now().to_msg()
            self.diag_pub.publish(array)

    class LifecycleMonitor(Monitor, LifecycleNode):
        """The managed variant: configure loads the memory, activate starts scoring."""

        def __init__(self) -> None:
            super().__init__(lifecycle=True)

        def on_configure(self, state: Any) -> Any:
            try:
                self.setup()
            except (ValueError, OSError, ImportError) as exc:
                self.get_logger().error(f'configure failed: {exc}')
                self.teardown()
                return TransitionCallbackReturn.FAILURE
            return TransitionCallbackReturn.SUCCESS

        def on_activate(self, state: Any) -> Any:
            self.start()
            return super().on_activate(state)

        def on_deactivate(self, state: Any) -> Any:
            self.stop()
            return super().on_deactivate(state)

        def on_cleanup(self, state: Any) -> Any:
            self.teardown()
            return TransitionCallbackReturn.SUCCESS

        def on_shutdown(self, state: Any) -> Any:
            self.teardown()
            return TransitionCallbackReturn.SUCCESS

    return Monitor, LifecycleMonitor


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='monitor',
        description='Node fidel: scores camera frames against a FIDeL memory and publishes '
                    '~/score, ~/heatmap, ~/anomaly, ~/failure (latched), ~/events and '
                    '/diagnostics; service ~/reset. Settings are ROS parameters (memory is '
                    'required), e.g. monitor --ros-args -p memory:=memory.fidel '
                    '-r image:=/camera/image_raw, or --params-file config/monitor.yaml.')
    parser.add_argument('--lifecycle', action='store_true',
                        help='run as a managed (lifecycle) node: configure loads the memory, '
                             'activate starts scoring')
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``monitor`` executable."""
    own, ros_args = split_ros_args(program_args(argv))
    args = build_parser().parse_args(own)

    import rclpy
    from rclpy.exceptions import NameValidationException, ParameterException
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor

    rclpy.init(args=['monitor', *ros_args])
    node = None
    try:
        try:
            monitor, lifecycle_monitor = _make_node_classes()
            node = lifecycle_monitor() if args.lifecycle else monitor()
        except (ValueError, OSError, ImportError, ParameterException,
                NameValidationException) as exc:
            print(f'monitor: cannot start: {exc}', file=sys.stderr)
            return 2
        executor = MultiThreadedExecutor(num_threads=4)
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
