"""The decision path: one frame set in, one decision out, for the node and for replay.

    frame set (each camera's frame of one moment; one array for one camera)
          -> OnlinePipeline: encoder, transport score, conformal thresholds, debounce
          -> anomaly -> VLM gate (N anomalous frames in a row, a cooldown) -> verdict
          -> FailureLatch (a confirmed failure stays until reset)

``DecisionPath`` is that sequence as one object. The VLM worker is injected: the node runs
a threaded ``VlmWorker`` (verdicts arrive later, on the worker's thread, and the cooldown
runs on the node's clock), replay a synchronous one (the verdict is part of the frame's
decision and the cooldown runs on the frames' stamps). Without a worker (no VLM) every
anomaly is a failure, decided at once with the verdict NO_VLM. The node and ``fidel
replay`` differ only in the worker they inject.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
import threading
from typing import Any, Callable

import numpy as np

from fidel_ros.core.detection.heatmap import calibrated_overlay
from fidel_ros.runtime.channels import detector_evidence
from fidel_ros.runtime.latch import FailureLatch
from fidel_ros.runtime.pipeline import FrameResult, FrameSet, OnlinePipeline
from fidel_ros.runtime.worker import VlmWorker
from fidel_ros.semantic import CameraImages, JudgeRequest, Verdict

# The verdict on every anomaly when no VLM is configured (the conservative default).
NO_VLM = Verdict('failure', 'no VLM configured: every anomaly is a failure', 'none')
# Frames before the current one kept for a VLM clip (SemanticFilter sends clip_frames - 1).
RECENT_FRAMES = 4


@dataclass
class DecisionRequest(JudgeRequest):
    """A VLM request, with the episode it belongs to and what its caller attached
    (``context``: the node keeps the frame's ROS header there)."""

    memory_step: int = 0
    episode: int = 0
    context: Any = None


@dataclass
class Decision:
    """What the decision path made of one frame set.

    ``failure`` is the latch after this frame set (with a synchronous worker, its verdict
    included); ``confirmed`` is True on the frame set that latched it. ``request`` is the
    VLM request submitted for it, ``verdict`` its answer when it came at once.
    ``overlays`` holds each camera's calibrated heatmap overlay once made (for the VLM, or
    by ``DecisionPath.overlay``); ``overlay`` is the first camera's.
    """

    result: FrameResult
    failure: bool
    confirmed: bool = False
    reason: str = ''
    request: DecisionRequest | None = None
    verdict: Verdict | None = None
    overlays: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def overlay(self) -> np.ndarray | None:
        return self.overlays.get(self.result.cameras[0].camera)


VerdictCallback = Callable[[DecisionRequest, Verdict, bool], None]
FailureCallback = Callable[[int, str, Any], None]


class DecisionPath:
    """Frames of one episode at a time through the pipeline, the VLM gate and the latch.

    ``step`` runs on one thread (the node's scoring thread, replay's loop); ``reset``,
    ``confirm`` and the worker's verdicts may come from others. ``on_verdict(request,
    verdict, confirmed)`` is called for every verdict since the last ~/reset and
    ``on_failure(stamp_ns, reason, context)`` on the rising edge of the latch; both run on
    the thread that decided (the worker's, for a threaded worker).
    """

    def __init__(self, pipeline: OnlinePipeline, *, task: str | None = None,
                 worker: VlmWorker | None = None, on_verdict: VerdictCallback | None = None,
                 on_failure: FailureCallback | None = None,
                 latch: FailureLatch | None = None) -> None:
        self.pipeline = pipeline
        self.task = task or pipeline.task
        self.worker = worker
        self.on_verdict = on_verdict
        self.on_failure = on_failure
        # the node passes the latch it holds in every state (it outlives a deactivation)
        self.latch = latch if latch is not None else FailureLatch()
        self.episode = 0
        self._judged_from = 0     # the first episode whose VLM verdicts still count
        self._lock = threading.Lock()
        self._recent: deque[np.ndarray] = deque(maxlen=RECENT_FRAMES)
        self._reset_pipeline = True  # a new path starts a new episode
        # The verdict given on the stepping thread itself (no VLM, a synchronous worker):
        # (request, verdict, confirmed). Thread-local, so a threaded worker's never shows.
        self._answered = threading.local()
        if worker is not None:
            worker.on_verdict = self._take_verdict

    @property
    def failed(self) -> bool:
        with self._lock:
            return self.latch.failed

    @property
    def reason(self) -> str:
        """Why the latch is set ('' while it is not)."""
        with self._lock:
            return self.latch.reason

    def reset(self, clear_latch: bool = True) -> int:
        """A new episode: the alignment, debounce and clip start again (the pipeline on the
        next step, on the stepping thread); returns the episode number. ``clear_latch``
        (~/reset) also clears the latch and the VLM gate, dropping a call in flight; without
        it (an idle reset) a VLM judgement of the episode before still latches."""
        with self._lock:
            self.episode += 1
            self._recent.clear()
            self._reset_pipeline = True
            if clear_latch:
                self.latch.reset()
                self._judged_from = self.episode
            episode = self.episode
        if self.worker is not None and clear_latch:
            self.worker.reset()
        return episode

    def overlay(self, decision: Decision, frames: FrameSet,
                camera: str | None = None) -> np.ndarray:
        """A camera's calibrated heatmap overlay of the decision's frame set (default: the
        first camera's), made once per frame set (the VLM's request, the node's heatmap,
        replay's video, bag and plot show the same). ``frames``: the frame set, or that
        camera's RGB frame."""
        name = camera or self.pipeline.cameras[0]
        if name not in decision.overlays:
            rgb = frames[name] if isinstance(frames, Mapping) else frames
            part = decision.result.camera(name)
            decision.overlays[name] = calibrated_overlay(
                rgb, part.heatmap, self.pipeline.thresholds.camera(name),
                decision.result.memory_step, self.pipeline.memory.camera(name).grid)
        return decision.overlays[name]

    def step(self, frames: FrameSet, joints: np.ndarray | None = None, stamp_ns: int = 0,
             elapsed_frames: int = 1, context: Any = None) -> Decision:
        """Decide about one frame set (see OnlinePipeline.process for the arguments;
        ``context`` travels with a VLM request to the callbacks). Raises PipelineError for a
        frame set that cannot be scored (the caller counts it as skipped)."""
        with self._lock:
            reset, self._reset_pipeline = self._reset_pipeline, False
            episode = self.episode
        if reset:
            self.pipeline.reset()
        result = self.pipeline.process(frames, joints, stamp_ns, elapsed_frames=elapsed_frames)
        checked = self.pipeline.frame_set(frames)
        first, rgb = next(iter(checked.items()))
        decision = Decision(result, failure=self.failed)
        if result.anomaly and not decision.failure:
            for name in checked:
                self.overlay(decision, checked, name)
            with self._lock:
                recent = tuple(self._recent)
            others = tuple(CameraImages(name, frame, self.pipeline.reference_frame(
                result.memory_step, name), decision.overlays[name])
                for name, frame in list(checked.items())[1:])
            decision.request = DecisionRequest(
                task=self.task,
                reference_rgb=self.pipeline.reference_frame(result.memory_step, first),
                current_rgb=rgb, heatmap_rgb=decision.overlays[first], stamp_ns=result.stamp_ns,
                score=result.transport_cost, recent_rgb=recent, camera=first,
                other_cameras=others, memory_step=result.memory_step, episode=episode,
                context=context,
                evidence=detector_evidence(self.pipeline.thresholds_for(joints), result))
            self._answered.value = None
            if self.worker is None:
                self._take_verdict(decision.request, NO_VLM)
            else:
                # The verdict thread may latch a failure (or a reset begin a new episode)
                # since this frame read the latch: such a request is not sent.
                self.worker.submit(decision.request, wanted=lambda: self._wanted(episode))
            # No VLM or a synchronous worker: answered (and maybe latched) by now.
            answered = self._answered.value
            if answered is not None and answered[0] is decision.request:
                decision.verdict, decision.confirmed = answered[1], answered[2]
        elif not result.anomaly and self.worker is not None:
            self.worker.notify_nominal()
        with self._lock:
            self._recent.append(rgb)
            decision.failure = self.latch.failed
            decision.reason = self.latch.reason if decision.failure else ''
        return decision

    def confirm(self, stamp_ns: int, reason: str, context: Any = None,
                episode: int | None = None) -> bool:
        """Latch a failure (of ``episode``, when given: a late one of an episode before the
        last ~/reset is ignored); True on the rising edge, which calls on_failure."""
        with self._lock:
            if episode is not None and episode < self._judged_from:
                return False
            if not self.latch.confirm(stamp_ns, reason):
                return False
        if self.worker is not None:
            self.worker.reset()  # nothing is left to judge in this episode
        if self.on_failure is not None:
            self.on_failure(stamp_ns, reason, context)
        return True

    def _wanted(self, episode: int) -> bool:
        """A request of ``episode`` is still worth asking: no ~/reset since, unlatched."""
        return episode >= self._judged_from and not self.latch.failed

    def _take_verdict(self, request: JudgeRequest, verdict: Verdict) -> None:
        assert isinstance(request, DecisionRequest)
        with self._lock:
            current = request.episode >= self._judged_from and not self.latch.failed
        if not current:
            return  # a verdict of an earlier episode, or after the failure latched
        confirmed = False
        if verdict.verdict == 'failure':
            reason = ('anomaly (no VLM configured)' if verdict is NO_VLM
                      else f'VLM: {verdict.explanation}')
            confirmed = self.confirm(int(request.stamp_ns or 0), reason, request.context,
                                     request.episode)
        self._answered.value = (request, verdict, confirmed)
        if self.on_verdict is not None:
            self.on_verdict(request, verdict, confirmed)
