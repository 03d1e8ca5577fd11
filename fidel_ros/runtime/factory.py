"""The decision path from the monitor's settings: one factory for the node and `fidel replay`.

    load_pipeline(settings)                  the memory, its encoder and thresholds
    semantic_filter(settings)                the VLM backend under its deadline and policy
    decision_path(pipeline, settings, filter, threaded=...)
                                             the VLM gate and the failure latch around them

The node calls them with the MonitorSettings it read from its parameters (the pipeline and
the filter on configure, the path on each activate, with a threaded VLM worker on its
clock), replay with its ReplaySettings (a MonitorSettings; all three at once, a synchronous
worker). Threads are the caller's (fidel_ros.runtime.settings.set_threads) before the first.
"""

from __future__ import annotations

from typing import Callable

from fidel_ros.runtime.settings import MonitorSettings
from fidel_ros.runtime.decision import DecisionPath, FailureCallback, VerdictCallback
from fidel_ros.runtime.latch import FailureLatch
from fidel_ros.runtime.pipeline import OnlinePipeline
from fidel_ros.runtime.worker import VlmWorker
from fidel_ros.semantic import build_filter, SemanticFilter


def load_pipeline(settings: MonitorSettings) -> OnlinePipeline:
    """The memory file's pipeline with the settings' search, device, rule (and whether the
    others are decided too), patch fraction, debounce, encoder weights and mask ('' and -1:
    the memory's own)."""
    return OnlinePipeline.from_memory_file(
        settings.memory, search=settings.search or None, device=settings.device,
        threshold_rule=settings.threshold_rule,
        patch_fraction=None if settings.patch_fraction == -1 else settings.patch_fraction,
        debounce=settings.debounce, encoder_weights=settings.encoder_weights or None,
        mask=settings.mask or None, compare_rules=settings.compare_rules)


def semantic_filter(settings: MonitorSettings) -> SemanticFilter:
    """The settings' semantic filter (backend none: no VLM, every anomaly is a failure)."""
    return build_filter(
        settings.vlm_backend, url=settings.vlm_url or None, model=settings.vlm_model or None,
        timeout=settings.vlm_timeout, on_error=settings.vlm_on_error,
        api_key_env=settings.vlm_api_key_env, max_new_tokens=settings.vlm_max_new_tokens,
        device=settings.vlm_device, fixed_verdict=settings.vlm_fixed_verdict,
        fixed_delay_s=settings.vlm_fixed_delay, response_format=settings.vlm_response_format,
        clip_frames=settings.vlm_clip_frames)


def decision_path(pipeline: OnlinePipeline, settings: MonitorSettings,
                  semantic: SemanticFilter, *, threaded: bool,
                  clock: Callable[[], float] | None = None,
                  on_verdict: VerdictCallback | None = None,
                  on_failure: FailureCallback | None = None,
                  latch: FailureLatch | None = None) -> DecisionPath:
    """The decision path over ``pipeline``: its VLM worker (none without a VLM) gates by the
    settings' min_consecutive and cooldown, on its own thread and ``clock`` when
    ``threaded`` (the node), else within each step on the frames' stamps (replay)."""
    worker = None
    if semantic.name != 'none':
        worker = VlmWorker(semantic, min_consecutive=settings.vlm_min_consecutive,
                           cooldown_s=settings.vlm_cooldown, clock=clock, threaded=threaded)
    return DecisionPath(pipeline, task=settings.task_description or None, worker=worker,
                        on_verdict=on_verdict, on_failure=on_failure, latch=latch)
