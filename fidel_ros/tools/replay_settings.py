"""What a replay is told (ReplaySettings), what it reports per episode (EpisodeReplay), and
the task a worker process or a Ray node replays one episode from."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

from fidel_ros.core.choices import DEFAULT_RULE
from fidel_ros.io.episodes import EpisodeSource


@dataclass(frozen=True)
class ReplaySettings:
    """What a replay is told, typed (the arguments of `replay`, one to one)."""

    memory: str
    output: str
    search: str | None = None
    threshold_rule: str = DEFAULT_RULE
    compare_rules: bool = False
    patch_fraction: float | None = None
    debounce: int = 1
    device: str = 'auto'
    encoder_weights: str | None = None
    image_topic: str | None = None
    joint_topic: str = '/joint_states'
    camera: str | None = None
    force_camera: bool = False
    task: str | None = None
    labels: str | None = None
    video: bool = False
    bag: bool = False
    vlm_baseline: bool = False
    vlm: Mapping[str, Any] = field(default_factory=dict)
    quiet: bool = False


@dataclass
class EpisodeReplay:
    name: str
    frames: int = 0            # frames scored
    frames_total: int = 0      # image frames in the recording
    skipped: int = 0
    skip_reasons: list[str] = field(default_factory=list)
    first_anomaly: int | None = None
    first_failure: int | None = None
    vlm_calls: int = 0
    mean_latency_ms: float = float('nan')
    status: str = 'complete'
    without_joints: int = 0    # frames scored without a usable joint state (memory has them)
    warnings: list[str] = field(default_factory=list)  # at most one line


# settings, image topic, camera, episode
ReplayTask = tuple[ReplaySettings, str, str | None, EpisodeSource]
