"""What a replay is told (ReplaySettings), what it reports per episode (EpisodeReplay), and
the task a worker process or a Ray node replays one episode from."""

from __future__ import annotations

from dataclasses import dataclass, field, fields

from fidel_ros.core.choices import DEFAULT_JOINT_TOPIC
from fidel_ros.runtime.settings import MonitorSettings, SETTINGS
from fidel_ros.io.episodes import EpisodeSource
from fidel_ros.tools.cameras import CameraInput


@dataclass(frozen=True, kw_only=True)
class ReplaySettings(MonitorSettings):
    """What a replay is told, typed: the monitor's settings (the node's parameters, those
    `fidel replay` offers set from its options, the node's own ones unused) and where
    replay reads the episodes and what it writes."""

    output: str
    # each camera's bag topic and LeRobot key, NAME=SOURCE (or SOURCE for a memory of one
    # camera); unset: the memory's (tools.cameras.memory_inputs)
    image_topic: tuple[str, ...] = ()
    joint_topic: str = DEFAULT_JOINT_TOPIC
    camera: tuple[str, ...] = ()
    force_camera: bool = False
    labels: str | None = None
    video: bool = False
    bag: bool = False
    vlm_baseline: bool = False
    quiet: bool = False


def replay_fields() -> tuple[str, ...]:
    """The fields `fidel replay`'s options set: the settings table's rows with an option,
    and replay's own fields (the CLI names each option's dest after its field)."""
    monitor = {f.name for f in fields(MonitorSettings)}
    return (tuple(s.field for s in SETTINGS if s.option)
            + tuple(f.name for f in fields(ReplaySettings) if f.name not in monitor))


@dataclass
class EpisodeReplay:
    name: str
    frames: int = 0            # frames (frame sets) scored
    frames_total: int = 0      # image frames in the recording (of the first camera)
    skipped: int = 0
    skip_reasons: list[str] = field(default_factory=list)
    first_anomaly: int | None = None
    first_failure: int | None = None
    vlm_calls: int = 0
    mean_latency_ms: float = float('nan')
    status: str = 'complete'
    without_joints: int = 0    # frames scored without a usable joint state (memory has them)
    unpaired: int = 0          # frames of any camera in no frame set (several cameras)
    # frames scored on a zero, a repeated or a backward header stamp (runtime.frames)
    stamps_zero: int = 0
    stamps_repeated: int = 0
    stamps_backwards: int = 0
    warnings: list[str] = field(default_factory=list)  # one line per kind of problem


# settings, the cameras read, episode
ReplayTask = tuple[ReplaySettings, list[CameraInput], EpisodeSource]
