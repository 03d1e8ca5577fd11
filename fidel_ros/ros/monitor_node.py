"""The monitor as one managed node (``MonitorNode``), in the style of ros2/demos
``lifecycle_py``'s talker: on_configure checks the settings, loads the memory and creates
the entities it holds by handle (fidel_ros.ros.monitor_entities); on_activate starts the
scoring thread; on_deactivate stops it; on_cleanup and on_shutdown destroy exactly what
on_configure created. ``~/failure`` (the e-stop signal and heartbeat) and /diagnostics
exist in every state. What the node does is described in fidel_ros.ros.monitor.
"""

from __future__ import annotations

import threading
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
import rclpy.logging
from rclpy.clock import Clock, ClockType
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Bool

from fidel_ros.io.stamps import message_time
from fidel_ros.io.storage import memory_frame_kind
from fidel_ros.ros import conversions as conv
from fidel_ros.ros.monitor_cameras import CameraFrames, input_silence, match_cameras
from fidel_ros.ros.monitor_diagnostics import Counters, diagnostic_values, monitor_diagnostics
from fidel_ros.ros.monitor_entities import Callbacks, create_entities, destroy_entities, Entities
from fidel_ros.ros.monitor_settings import (changed_settings, check_files, check_settings,
                                            image_inputs, ImageInput, joint_topics,
                                            MonitorSetupError, refused_before_configure)
from fidel_ros.ros.monitor_threads import Heartbeat, ScoringThread
from fidel_ros.ros.parameters import declare_parameters, MONITOR_PARAMETERS
from fidel_ros.runtime.frames import FrameAccounting
from fidel_ros.runtime.joints import JointPairing
from fidel_ros.runtime.latch import FailureLatch, latch_path
from fidel_ros.runtime.settings import MonitorSettings, read_settings, set_threads

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
SUCCESS, FAILURE = TransitionCallbackReturn.SUCCESS, TransitionCallbackReturn.FAILURE


class MonitorNode(LifecycleNode):
    """The FIDeL monitoring node, managed: configure loads, activate scores (see above).

    A failed configure leaves it unconfigured in the cannot-score state (failure=true) until
    a configure succeeds.
    """

    def __init__(self) -> None:
        super().__init__('fidel')
        declare_parameters(self, MONITOR_PARAMETERS, refuse_unknown=True)
        self.settings: MonitorSettings = read_settings(self._parameter)
        self.lock = threading.Lock()
        self.counters = Counters()
        self.frames = FrameAccounting()
        self.steady = Clock(clock_type=ClockType.STEADY_TIME)
        name = self.get_fully_qualified_name()
        self._latch = FailureLatch(latch_path(self.settings.failure_latch_file, name), name)
        self._state = 'unconfigured'
        self._cannot_score = ''     # why the monitor cannot score (configure failed)
        # ~/failure has published (after the first configure; at once if latched before)
        self._said = self._latch.restore()
        if self._said:
            self.get_logger().warn(f'FAILURE {self._latch.reason}; ~/reset clears it')
        self.counters.last_error = self._latch.check_writable()
        if self.counters.last_error:
            self.get_logger().error(f'{self.counters.last_error}: a failure that latches will '
                                    'not be latched after a restart (failure_latch_file)')
        self._episode = 0
        self._next_settings: MonitorSettings | None = None  # a runtime change, to apply
        self._image_topic = ''
        self._inputs: list[ImageInput] = []
        self._joint_topics: list[str] = []
        self._cameras: CameraFrames | None = None  # several cameras: their frame sets
        # what on_configure makes and on_cleanup undoes
        self._pipeline: Any = None
        self._vlm_filter: Any = None
        self._joints: JointPairing | None = None
        self._entities: Entities | None = None
        self._scoring: ScoringThread | None = None  # while active
        # in every state
        self._failure = self.create_publisher(Bool, '~/failure', LATCHED)
        self._diagnostics = self._diagnostics_publisher()
        self._diagnostics_timer = self.create_timer(1.0, self._publish_diagnostics,
                                                    clock=self.steady)
        self._heartbeat = Heartbeat(self.settings.heartbeat_period_s, self._beat)
        self._heartbeat.start()
        self.add_on_set_parameters_callback(self._on_set_parameters)

    def _parameter(self, name: str) -> Any:
        return self.get_parameter(name).value

    def _diagnostics_publisher(self) -> Any:
        """/diagnostics: the managed node reports while active only."""
        return self.create_lifecycle_publisher(DiagnosticArray, '/diagnostics', 10)

    def _now_ns(self) -> int:
        return int(self.get_clock().now().nanoseconds)

    # -- transitions ---------------------------------------------------------------------------

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self._configure()
        except Exception as exc:  # noqa: BLE001 - whatever the memory holds: fail closed
            known = isinstance(exc, (ValueError, OSError, ImportError, RuntimeError))
            self._release()
            self._cannot(str(exc) if known else f'{type(exc).__name__} while configuring '
                         f'with memory {self._parameter("memory")}: {exc}')
            return FAILURE
        return SUCCESS

    def _configure(self) -> None:
        """Check the settings and files, load the memory, create the entities."""
        from fidel_ros.runtime.factory import load_pipeline, semantic_filter  # torch
        settings = read_settings(self._parameter)
        check_settings(settings)
        check_files(settings)  # before the (slow) memory load
        set_threads(settings.torch_threads)  # threads, denormals: as fidel replay
        inputs = image_inputs(settings)  # a malformed list before the memory loads
        self._joint_topics = joint_topics(settings)
        self._pipeline = load_pipeline(settings)
        memory = self._pipeline.memory
        cameras = self._pipeline.cameras
        self._inputs = match_cameras(
            inputs, cameras, {c.name: c.metadata.get('image_topic') for c in memory.cameras},
            settings.memory)
        self._pipeline.warm_up()
        self._vlm_filter = semantic_filter(settings)
        with self.lock:
            self.settings, self._next_settings = settings, None
            self.counters, self._episode = Counters(), 0
            if len(cameras) > 1:
                self._cameras = CameraFrames(cameras, settings.frame_slop_s,
                                             settings.idle_reset_s)
                self.frames = self._cameras.sets
            else:
                self._cameras = None
                self.frames = FrameAccounting(settings.idle_reset_s)
        self._create_entities(settings)
        with self.lock:
            self._cannot_score, self._state = '', 'inactive'
        self._say_failure()
        assert self._entities is not None
        info, warnings = self._entities.start_notes(settings, self._pipeline)
        self.get_logger().info(info)
        for warning in warnings:
            self.get_logger().warn(warning)

    def _create_entities(self, settings: MonitorSettings) -> None:
        callbacks = Callbacks(image=self._on_image, joints=self._on_joints,
                              message_lost=self._on_message_lost, reset=self._on_reset,
                              joint_check=self._check_joint_publishers)
        self._entities = entities = create_entities(self, settings, self._inputs, callbacks,
                                                    self.steady, self._joint_topics)
        self._image_topic = entities.image_topic
        memory = self._pipeline.memory
        self._joints = JointPairing(settings.joint_slop_s,
                                    memory.metadata.get('joint_names') or None,
                                    memory.joint_dim or 0,
                                    publishers=entities.joint_publishers)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        from fidel_ros.runtime.factory import decision_path  # torch: not for --help
        result = super().on_activate(state)  # the lifecycle publishers first
        if result != SUCCESS:
            return result
        assert self._entities is not None
        path = decision_path(
            self._pipeline, self.settings, self._vlm_filter, threaded=True,
            clock=lambda: self._now_ns() / 1e9, on_verdict=self._on_verdict,
            on_failure=self._on_failure, latch=self._latch)
        if self._cameras is not None:
            self._cameras.activate(self._now_ns())
        else:
            self.frames.activate(self._now_ns())
        memory = self._pipeline.memory
        scoring = ScoringThread(self, path, self._entities.outputs, self.frames, self._joints,
                                {c.name: memory_frame_kind(c) for c in memory.cameras},
                                self._cameras)
        with self.lock:
            self._scoring, self._state = scoring, 'active'
        scoring.start()
        return SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_scoring()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release()
        return SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release()
        return SUCCESS

    def destroy_node(self) -> None:
        self._heartbeat.stop()
        self._release()
        super().destroy_node()

    def _stop_scoring(self) -> None:
        with self.lock:
            scoring, self._scoring = self._scoring, None
            if self._state == 'active':
                self._state = 'inactive'
        if scoring is not None:
            scoring.stop()

    def _release(self) -> None:
        """Undo on_configure: stop scoring, close the VLM, destroy what it created."""
        self._stop_scoring()
        if self._vlm_filter is not None:
            self._vlm_filter.close()
        if self._entities is not None:
            destroy_entities(self, self._entities)
        self._entities = self._vlm_filter = self._pipeline = self._joints = None
        self._cameras = None
        with self.lock:
            self._state = 'unconfigured'

    def _cannot(self, reason: str) -> None:
        """The monitor cannot score: say why, hold the stop (failure true) until it can."""
        with self.lock:
            self._cannot_score, self._state = reason, 'cannot score'
        self.get_logger().error(f'cannot score: {reason}; publishing failure=true so the '
                                'robot is stopped')
        self._say_failure()

    # -- runtime parameters -------------------------------------------------------------------

    def _on_set_parameters(self, params: list[Any]) -> SetParametersResult:
        changes = {p.name: p.value for p in params if p.name != 'use_sim_time'}  # rclpy's
        if self._pipeline is None:  # before configure: each value now, the whole at configure
            refused = refused_before_configure(changes)
            return SetParametersResult(successful=not refused, reason=refused)
        with self.lock:
            try:
                self._next_settings = changed_settings(self._next_settings or self.settings,
                                                       changes)
            except MonitorSetupError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        for name, value in changes.items():
            self.get_logger().info(f'{name} set to {value!r}')
        return SetParametersResult(successful=True)

    def take_settings(self) -> tuple[MonitorSettings, MonitorSettings] | None:
        """(old, new) settings when a runtime change came, which the scoring thread applies
        before its next frame: from then on they are the node's settings; else None."""
        with self.lock:
            new, self._next_settings = self._next_settings, None
            if new is None:
                return None
            old, self.settings = self.settings, new
            return old, new

    # -- callbacks: store only -----------------------------------------------------------------

    def _on_image(self, camera: str, msg: Any, info: Any) -> None:
        if self._scoring is None:
            return
        entities = self._entities
        sequence = info.get('publication_sequence_number') if isinstance(info, dict) else None
        publishers = 0
        if sequence is not None and entities is not None:
            publishers = entities.publishers_of(camera)
        cameras = self._cameras
        if cameras is not None:
            cameras.receive(camera, msg, conv.header_stamp_ns(msg.header), self._now_ns(),
                            sequence, publishers)
        else:
            self.frames.receive(msg, conv.header_stamp_ns(msg.header), self._now_ns(),
                                sequence, publishers)

    def _on_joints(self, msg: Any) -> None:
        pairing = self._joints
        if pairing is not None:
            stamp, _ = message_time(conv.header_stamp_ns(msg.header), self._now_ns())
            pairing.add(stamp, *conv.joint_positions(msg))

    def _on_message_lost(self, camera: str, status: Any) -> None:
        cameras = self._cameras
        accounting = cameras.camera[camera] if cameras is not None else self.frames
        accounting.message_lost(int(status.total_count_change))

    def _check_joint_publishers(self) -> None:
        """Once, a grace period after configure: a memory built with joint states, and
        nobody publishes them (a missing remap) is said on the log."""
        entities = self._entities
        if entities is None:
            return
        entities.joint_check.cancel()
        warning = entities.missing_joints_warning(self._pipeline.memory.joint_dim)
        if warning:
            self.get_logger().warn(warning)

    # -- episodes, failures, heartbeat -----------------------------------------------------------

    def new_episode(self, clear_latch: bool, joints_received_before: float | None = None
                    ) -> int:
        """A new episode: alignment and debounce start again, with ``clear_latch`` the VLM
        gate too (DecisionPath.reset), and the joint states received before
        ``joints_received_before`` (time.monotonic; default: all kept) are forgotten, so
        that a recording played again, whose stamps repeat the previous episode's, pairs its
        frames with its own states, as replay does. Returns the episode's number."""
        with self.lock:
            if self._scoring is not None:
                self._scoring.path.reset(clear_latch=clear_latch)
            elif clear_latch:
                self._latch.reset()
            self._episode += 1
            if self._joints is not None:
                self._joints.new_episode(joints_received_before)
            if self._cameras is not None:  # a reset: a recording played again pairs anew
                self._cameras.new_episode(restart_pairing=clear_latch)
            else:
                self.frames.new_episode()
            self.counters.resets += 1
            return self._episode

    def _on_reset(self, request: Any, response: Any) -> Any:
        episode = self.new_episode(clear_latch=True)
        cameras = self._cameras
        (cameras if cameras is not None else self.frames).restart_silence(self._now_ns())
        self._say_failure()
        self.get_logger().info(f'reset: episode {episode} starts, failure latch cleared')
        self._report_latch_file()
        response.success, response.message = True, f'episode {episode} started'
        return response

    def _on_failure(self, stamp_ns: int, reason: str, header: Any) -> None:
        """The latch's rising edge (scoring, VLM or heartbeat thread)."""
        with self.lock:
            self.counters.failures += 1
        self._say_failure()
        self.get_logger().warn(f'FAILURE latched ({reason}) at stamp {stamp_ns} ns')
        self._report_latch_file()

    def _on_verdict(self, request: Any, verdict: Any, confirmed: bool) -> None:
        """Every verdict since the last reset: an event on ~/events."""
        entities = self._entities
        if self._scoring is None or entities is None:
            return
        if verdict.verdict != 'failure':
            self.get_logger().info(f'VLM: benign anomaly ({verdict.explanation})')
        if not verdict.ok:
            with self.lock:
                self.counters.last_error = f'VLM: {verdict.error}'
        entities.events.publish(conv.verdict_event(request, verdict))

    def stopped_deliberately(self) -> None:
        """Ctrl-C, SIGTERM or shutdown: the latch file goes (fidel_ros.runtime.latch); a
        crash or a kill leaves it, so a respawned monitor starts latched."""
        # the context is shut down by now: not the node's logger, whose /rosout is gone
        log = rclpy.logging.get_logger('fidel_ros.monitor')
        if self._latch.failed:
            log.info(f'{self.get_fully_qualified_name()} stopped while a failure is latched: '
                     'a deliberate stop, so the next start is not latched')
        self._latch.forget_file()
        if self._latch.file_error:
            log.error(self._latch.file_error)

    def _report_latch_file(self) -> None:
        if self._latch.file_error:
            with self.lock:
                self.counters.last_error = self._latch.file_error
            self.get_logger().error(self._latch.file_error)

    def _say_failure(self) -> None:
        """Publish ~/failure now (and, from the first time, on every beat)."""
        self._said = True
        self._publish_failure()

    def _publish_failure(self) -> None:
        with self.lock:
            stop = self._latch.failed or bool(self._cannot_score)
        self._failure.publish(Bool(data=stop))

    def _beat(self) -> None:
        """The heartbeat (its own thread): the input timeout, then ~/failure once said."""
        try:
            cameras = self._cameras
            if cameras is not None:  # anchors that waited too long for a silent camera
                cameras.decide_stale()
            self._check_input_timeout()
            if self._said:
                self._publish_failure()
        except Exception:
            if self.context.ok():
                raise  # SIGINT shut the context down under a publish: not an error

    def _check_input_timeout(self) -> None:
        timeout_s = self.settings.input_timeout_s
        with self.lock:
            scoring = self._scoring
            if scoring is None or timeout_s <= 0 or self._latch.failed:
                return
        now_ns = self._now_ns()
        reason = input_silence(self.frames, self._cameras, self._entities, self._image_topic,
                               timeout_s, now_ns)
        if reason:
            scoring.path.confirm(now_ns, reason)  # calls _on_failure on the rising edge

    # -- diagnostics ------------------------------------------------------------------------------

    def _publish_diagnostics(self) -> None:
        scoring = self._scoring
        worker = scoring.path.worker if scoring is not None else None
        stats = worker.stats() if worker is not None else None
        now_ns = self._now_ns()
        report = self.frames.report(now_ns)
        entities, cameras = self._entities, self._cameras
        with self.lock:
            values = diagnostic_values(
                report, self.counters, state=self._state, input_topic=self._image_topic,
                failure_latched=self._latch.failed, stop_reason=self._latch.reason,
                latch_file=str(self._latch.path or ''),
                cannot_score=self._cannot_score, episode=self._episode,
                vlm_backend=self.settings.vlm_backend, vlm_stats=stats,
                input_publishers=0 if entities is None else entities.input_publishers(),
                joint_publishers=0 if entities is None else entities.joint_publishers(),
                shared_joints=() if self._joints is None else self._joints.shared_joints())
        array = monitor_diagnostics(self.get_fully_qualified_name(), self.settings.memory,
                                    values, report.rate, entities, cameras, now_ns)
        array.header.stamp = self.get_clock().now().to_msg()
        self._diagnostics.publish(array)
