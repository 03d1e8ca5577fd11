"""The monitor's threads besides the executor: the scoring thread and the heartbeat.

The scoring thread takes the newest frame from the camera's frame accounting (with several
cameras, the newest frame set: fidel_ros.ros.monitor_cameras), skips it when it cannot be
scored (another kind of camera, undecodable, not the memory's size: counted, with the
reason, and with several cameras on the camera it came from), starts a new episode after an
idle pause, pairs it with its joint state, runs it through the decision path (pipeline, VLM
gate, failure latch) and publishes its score (each camera's part and the crossing channel),
its anomaly flag and each camera's heatmap. Between two frames it applies a
runtime parameter change, the node's new settings (``MonitorNode.take_settings``): the one
place they take effect. The heartbeat calls the node's beat on the monotonic clock whatever
the executor is doing (loading a memory, say): ~/failure is re-published on it.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Callable, Protocol

import numpy as np
import rclpy
from std_msgs.msg import Bool

from fidel_ros.core.images import ImageDecodeError
from fidel_ros.io.images import image_msg_to_rgb, kind_refusal, message_kind, SUPPORTED_ENCODINGS
from fidel_ros.io.results import camera_score_fields, score_fields
from fidel_ros.ros import conversions as conv
from fidel_ros.ros.monitor_cameras import CameraFrames
from fidel_ros.ros.monitor_diagnostics import Counters
from fidel_ros.ros.monitor_entities import Outputs
from fidel_ros.runtime.channels import crossing_channel, frame_channels
from fidel_ros.runtime.decision import DecisionPath
from fidel_ros.runtime.frames import FrameAccounting, Received, STAMP_PROBLEMS
from fidel_ros.runtime.joints import JointPairing
from fidel_ros.runtime.settings import MonitorSettings


class Node(Protocol):
    """What the scoring thread uses of its node (fidel_ros.ros.monitor_node.MonitorNode)."""

    counters: Counters
    lock: threading.Lock

    @property
    def context(self) -> Any: ...

    @property
    def settings(self) -> MonitorSettings: ...

    def get_logger(self) -> Any: ...

    def take_settings(self) -> tuple[MonitorSettings, MonitorSettings] | None: ...

    def new_episode(self, clear_latch: bool,
                    joints_received_before: float | None = None) -> int: ...


def skip_kind(msg: Any) -> str:
    """Why an image message that failed to decode was bad: empty, encoding or corrupt."""
    if len(getattr(msg, 'data', b'')) == 0 or (
            hasattr(msg, 'encoding') and int(msg.height) * int(msg.width) == 0):
        return 'empty'
    if hasattr(msg, 'encoding') and str(msg.encoding) not in SUPPORTED_ENCODINGS:
        return 'encoding'
    return 'corrupt'


class ScoringThread:
    """Scores the frames of one camera, or the frame sets of several, on a thread of its
    own, from start() to stop().

    ``frames``: the accounting it takes frames (frame sets) from; ``cameras``: with several
    cameras, their frames and accounting (CameraFrames), None for one. ``frame_kinds``: each
    camera's kind of frame in the memory (colour, mono, depth), by camera name; frames of
    another kind are skipped, never scored."""

    def __init__(self, node: Node, path: DecisionPath, outputs: Outputs,
                 frames: FrameAccounting, joints: JointPairing | None,
                 frame_kinds: dict[str, tuple[str, str] | None],
                 cameras: CameraFrames | None = None) -> None:
        self.node, self.path, self.outputs = node, path, outputs
        self.frames, self.joints, self.frame_kinds = frames, joints, frame_kinds
        self.cameras = cameras
        self.log = node.get_logger()
        self._running = False
        self._counted = False  # the frame being scored is counted (scored or skipped)
        self._thread = threading.Thread(target=self._run, name='fidel-scoring', daemon=True)

    def start(self) -> None:
        self._running = True
        self._thread.start()

    def stop(self, timeout: float = 1.0) -> None:
        """Stop scoring, without waiting for a VLM call in flight."""
        self._running = False
        self.frames.mailbox.wake()
        if self.path.worker is not None:
            self.path.worker.stop(timeout=0.2)
        self._thread.join(timeout)

    def _run(self) -> None:
        while self._running:
            frame = self.frames.take(timeout=0.2)
            self._apply_settings()  # after the wait: a change made meanwhile scores this frame
            if frame is None or not self._running:
                continue
            self._counted = False
            try:
                self._score(frame)
            except Exception as exc:  # noqa: BLE001 - keep the node alive, report it
                if not self._running or not rclpy.ok(context=self.node.context):
                    return
                reason = f'scoring failed: {type(exc).__name__}: {exc}'
                if not self._counted:  # every frame is counted once: scored or skipped
                    self._skip('error', reason)
                else:
                    with self.node.lock:
                        self.node.counters.last_error = reason
                    self.log.error(reason, throttle_duration_sec=5.0)

    def _apply_settings(self) -> None:
        """A runtime parameter change, between two frames: what the settings make of the
        pipeline and the decision path follows them (heatmaps are read per frame)."""
        changed = self.node.take_settings()
        if changed is None:
            return
        old, new = changed
        pipeline = self.path.pipeline
        if new.patch_fraction != old.patch_fraction:
            pipeline.set_patch_fraction(pipeline.calibrated_patch_fraction
                                        if new.patch_fraction == -1 else new.patch_fraction)
        if new.debounce != old.debounce:
            pipeline.set_debounce(new.debounce)
        self.path.task = new.task_description or pipeline.task

    def _skip(self, kind: str, reason: str, camera: str | None = None) -> None:
        """A frame (set) not scored; ``camera``: with several cameras, the camera whose
        frame it was for (counted on that camera too)."""
        self._counted = True
        if camera is not None and self.cameras is not None:
            self.cameras.camera[camera].skip(kind, reason)
            reason = f'camera {camera}: {reason}'
        self.frames.skip(kind, reason)
        with self.node.lock:
            self.node.counters.last_error = reason
        self.log.warn(f'skipping frame: {reason}', throttle_duration_sec=5.0)

    def _joints_at(self, stamp_ns: int) -> np.ndarray | None:
        """The frame's joint state in the memory's joint order, or None (counted, logged)."""
        if self.path.pipeline.memory.joint_dim is None or self.joints is None:
            return None
        paired = self.joints.pair(stamp_ns, running=lambda: self._running)
        if paired.positions is None:
            self.frames.without_joints(paired.kind, paired.reason)
            self.log.warn(f'scoring a frame without joint state: {paired.reason}',
                          throttle_duration_sec=10.0)
        return paired.positions

    def _frames_of(self, frame: Received) -> dict[str, Received]:
        """Each camera's frame of what was taken: a frame set's, or the one camera's."""
        if self.cameras is None:
            return {next(iter(self.frame_kinds)): frame}
        return dict(frame.msg.frames)

    def _decode(self, frames: dict[str, Received]) -> dict[str, np.ndarray] | None:
        """Each camera's frame as RGB, checked against the memory; None when one cannot be
        scored (skipped and counted, on its camera with several)."""
        from fidel_ros.runtime.pipeline import FrameSizeError, PipelineError  # torch: here
        several = self.cameras is not None
        rgbs = {}
        for name, received in frames.items():
            camera = name if several else None
            msg = received.msg
            # a remap onto a depth or mono camera is not a task failure
            refusal = kind_refusal(self.frame_kinds[name], message_kind(msg))
            if refusal is not None:
                self._skip('encoding', refusal, camera)
                return None
            try:
                rgb = image_msg_to_rgb(msg)
            except ImageDecodeError as exc:
                self._skip(skip_kind(msg), str(exc), camera)
                return None
            try:
                self.path.pipeline.check_frame(rgb, name)
            except FrameSizeError as exc:
                self._skip('size', str(exc), camera)
                return None
            except PipelineError as exc:
                self._skip('invalid', str(exc), camera)
                return None
            rgbs[name] = rgb
        return rgbs

    def _score(self, frame: Received) -> None:
        from fidel_ros.runtime.pipeline import PipelineError  # torch: here
        started = time.monotonic()
        frames = self._frames_of(frame)
        rgbs = self._decode(frames)
        if rgbs is None:
            return
        idle_s = self.frames.usable(frame)
        if self.cameras is not None:
            self.cameras.usable(frame.msg)
        if idle_s is not None:
            self.log.info(f'no frame for {idle_s:.1f} s: new episode')
            # joint states of the new episode may have come with or just before this frame;
            # those received in the first half of the silence are the old one's
            self.node.new_episode(clear_latch=False,
                                  joints_received_before=frame.received_at - idle_s / 2)
        elapsed = self.frames.elapsed(frame.stamp_ns)
        header = next(iter(frames.values())).msg.header  # the first camera's: the set's
        joints = self._joints_at(frame.stamp_ns)
        frame_set = next(iter(rgbs.values())) if self.cameras is None else rgbs
        try:
            decision = self.path.step(frame_set, joints, frame.stamp_ns,
                                      elapsed_frames=elapsed, context=header)
        except PipelineError as exc:
            self._skip('invalid', str(exc))
            return
        n_frame, stamp_problem = self.frames.scored(frame.stamp_ns, frame.unstamped)
        if self.cameras is not None:
            self.cameras.scored(frame.msg)
        self._counted = True
        if stamp_problem:  # the first of its kind in this episode; /diagnostics counts all
            self.log.warn(f'scoring a frame with {STAMP_PROBLEMS[stamp_problem]} (counted '
                          f'on /diagnostics as stamps_{stamp_problem})')
        result = decision.result
        thresholds = self.path.pipeline.thresholds_for(joints)
        channel = crossing_channel(thresholds, result)
        parts = conv.camera_scores(camera_score_fields(result,
                                                       frame_channels(thresholds, result)))
        latency = time.monotonic() - frame.received_at
        with self.node.lock:
            self.node.counters.anomalies += bool(result.anomaly)
            self.node.counters.queue_age_s = started - frame.received_at
            self.node.counters.latencies.append(latency)
        outputs, settings = self.outputs, self.node.settings
        outputs.score.publish(conv.score_msg(header, score_fields(result, latency), channel,
                                             parts))
        outputs.anomaly.publish(Bool(data=bool(result.anomaly)))
        if not settings.heatmap_enabled or n_frame % settings.heatmap_every_n:
            return
        for name, heatmap in outputs.heatmaps.items():
            raw, jpeg = heatmap.raw, heatmap.jpeg
            if not (raw.get_subscription_count() or jpeg.get_subscription_count()):
                continue
            overlay = self.path.overlay(decision, rgbs, name)
            own = frames[name].msg.header  # each camera's heatmap has its frame's header
            if raw.get_subscription_count():
                raw.publish(conv.rgb_to_image_msg(overlay, own))
            if jpeg.get_subscription_count():
                jpeg.publish(conv.compressed_image_msg(overlay, own))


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
