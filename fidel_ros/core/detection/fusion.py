"""The robot's thresholds over its cameras: one fused statistic, one band (docs/method.md,
step 14).

Each camera keeps its own ``Thresholds`` (fidel_ros.core.detection.thresholds): the
per-step models of its visual, patch and place deviations, and the bands of its own rules
as if it were alone. The fused rule (cp_fused) takes every camera's channels (visual,
place) with the joint and regress channels, which the robot has once, each over its own
scale; the statistic is their largest, and ONE band for the robot is the calibration
quantile of its episode sups (fidel_ros.core.detection.calibration:
``calibrate_cameras_cross_fitted``, ``calibrate_cameras_on_runs``), so at most alpha of the
nominal episodes alarm for the robot, not per camera (docs/guarantee.md). The comparison
rules (cp_time, cp_space, gaussian, global_quantile) are the first camera's.

Channel names: a memory of one camera keeps the names its Thresholds gives them (``time``,
``place``, ``joint``, ``regress``), so its statistic, scales and band are exactly that
camera's; with several cameras a camera's channels carry its name (``wrist/time``), the
joint and regress ones are the robot's (``joint``, ``regress``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import TypeVar

import numpy as np

from fidel_ros.core.detection.conformal import EpisodeScores, ScoreError
from fidel_ros.core.detection.scoring import FrameScore
from fidel_ros.core.detection.thresholds import (BAND_SOURCES, EpisodeDecisions,
                                                 FrameDecisions, frame_scores, RuleDecision,
                                                 Thresholds)

# The channels the robot has once (from its first camera's scores: every camera's are the
# same, scored at the one aligned step).
SHARED_CHANNELS = ('joint', 'regress')

_Value = TypeVar('_Value')
# An episode's scores as the robot's thresholds take them: each camera's by name, or, for a
# memory of one camera, its one EpisodeScores.
CameraEpisodes = EpisodeScores | Mapping[str, EpisodeScores]


def channel_key(camera: str, channel: str, several: bool) -> str:
    """The name of a camera's channel in the robot's fused rule (see the module docstring)."""
    if channel in SHARED_CHANNELS or not several:
        return channel
    return f'{camera}/{channel}'


def base_channel(key: str) -> str:
    """The channel of a fused rule's key, without its camera ('wrist/time' -> 'time')."""
    return key.rsplit('/', 1)[-1]


def merge_channels(per_camera: Mapping[str, Mapping[str, _Value]]) -> dict[str, _Value]:
    """The robot's channels from each camera's (camera -> channel -> value, in camera
    order): the cameras' own under channel_key, the shared ones from the first camera."""
    several = len(per_camera) > 1
    merged: dict[str, _Value] = {}
    for i, (camera, channels) in enumerate(per_camera.items()):
        for name, value in channels.items():
            if name in SHARED_CHANNELS and i > 0:
                continue
            merged[channel_key(camera, name, several)] = value
    return merged


def same_moment(episodes: Mapping[str, EpisodeScores]) -> None:
    """ScoreError unless every camera's scores of an episode are of the same frames at the
    same aligned steps (one filter aligns the frame sets)."""
    if not episodes:
        raise ScoreError('an episode without cameras')
    first = next(iter(episodes.values()))
    for camera, episode in episodes.items():
        if len(episode) != len(first) or not np.array_equal(episode.memory_step,
                                                            first.memory_step):
            raise ScoreError(f'camera {camera!r} of episode {episode.name!r} has other frames '
                             'or aligned steps than the first camera; every camera of a frame '
                             'set is scored at the one aligned step')


@dataclass(frozen=True)
class RobotThresholds:
    """The thresholds of a memory's cameras and the robot's fused rule over them (see the
    module docstring).

    ``cameras``: each camera's Thresholds, in the memory's camera order. ``fused_scales``:
    the scale of each of the robot's channels (merge_channels names); ``h_fused`` the band,
    ``fused_stats_b`` the episode sups it is the calibration quantile of; calibrated on
    runs (``band_source`` 'runs'), ``demo_fused_stats`` keeps the demonstrations' sups.
    """

    cameras: Mapping[str, Thresholds]
    fused_scales: Mapping[str, float]
    h_fused: float
    fused_stats_b: np.ndarray
    band_source: str = BAND_SOURCES[0]
    demo_fused_stats: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @classmethod
    def of_one_camera(cls, name: str, thresholds: Thresholds) -> RobotThresholds:
        """The robot's thresholds of a memory of one camera: that camera's own fused rule."""
        return cls({name: thresholds}, dict(thresholds.fused_scales), thresholds.h_fused,
                   thresholds.fused_stats_b, thresholds.band_source,
                   thresholds.demo_fused_stats)

    def as_one_camera(self) -> Thresholds:
        """A memory of one camera: its Thresholds with the robot's fused rule (as its file
        holds them)."""
        if self.several:
            raise ValueError('the thresholds are of several cameras')
        return replace(self.first, fused_scales=dict(self.fused_scales), h_fused=self.h_fused,
                       fused_stats_b=self.fused_stats_b, band_source=self.band_source,
                       demo_fused_stats=self.demo_fused_stats)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.cameras)

    @property
    def several(self) -> bool:
        return len(self.cameras) > 1

    @property
    def first(self) -> Thresholds:
        """The first camera's thresholds: the comparison rules are decided on them."""
        return next(iter(self.cameras.values()))

    def camera(self, name: str) -> Thresholds:
        if name not in self.cameras:
            raise ScoreError(f'no camera {name!r}; the thresholds are of '
                             f'{", ".join(self.names)}')
        return self.cameras[name]

    @property
    def alpha(self) -> float:
        return self.first.alpha

    @property
    def delta(self) -> float | None:
        return self.first.delta

    @property
    def steps(self) -> int:
        return self.first.steps

    @property
    def patch_fraction(self) -> float:
        return self.first.patch_fraction

    @property
    def has_joints(self) -> bool:
        return self.first.has_joints

    @property
    def folds(self) -> int:
        return self.first.folds

    @property
    def n_b(self) -> int:
        return int(len(self.fused_stats_b))

    def with_patch_fraction(self, fraction: float) -> RobotThresholds:
        """Every camera's CP-time+space band recalibrated for another patch fraction
        (Thresholds.with_patch_fraction); the fused rule does not depend on it."""
        return replace(self, cameras={name: t.with_patch_fraction(fraction)
                                      for name, t in self.cameras.items()})

    def by_camera(self, episodes: CameraEpisodes) -> Mapping[str, EpisodeScores]:
        """An episode's scores by camera, checked to be of this robot's cameras in order and
        of the same moments (a bare EpisodeScores: the one camera's)."""
        if isinstance(episodes, EpisodeScores):
            if self.several:
                raise ScoreError(f'scores of one camera; the thresholds are of '
                                 f'{", ".join(self.names)}: give each camera\'s, by name')
            episodes = {self.names[0]: episodes}
        self._check(episodes)
        return episodes

    def channel_values(self, episodes: CameraEpisodes) -> dict[str, np.ndarray]:
        """The robot's channels of every frame set of an episode (camera -> its scores),
        before their scales."""
        episodes = self.by_camera(episodes)
        return merge_channels({name: t.channel_values(episodes[name])
                               for name, t in self.cameras.items()})

    def fused_statistic(self, episodes: CameraEpisodes) -> np.ndarray:
        """The largest channel over its scale, per frame set (channels missing, or NaN for a
        frame scored without joints, are left out; with no scales: the first camera's
        visual statistic)."""
        channels = self.channel_values(episodes)
        if not self.fused_scales:
            return channels[channel_key(self.names[0], 'time', self.several)]
        fused = np.full(len(next(iter(self.by_camera(episodes).values()))), -np.inf)
        for name, values in channels.items():
            if name in self.fused_scales:
                fused = np.fmax(fused, values / self.fused_scales[name])
        return fused

    def decide_episode(self, episodes: CameraEpisodes) -> EpisodeDecisions:
        """Every rule's decision on every frame set of an episode: cp_fused the robot's, the
        others the first camera's."""
        episodes = self.by_camera(episodes)
        decided = self.first.decide_episode(episodes[self.names[0]])
        fused = self.fused_statistic(episodes)
        return replace(decided, cp_fused=fused > self.h_fused, fused_statistic=fused)

    def frame_episodes(self, frame: FrameScore) -> dict[str, EpisodeScores]:
        """A scored frame set as one-frame episodes, by camera."""
        if len(frame.cameras) != len(self.cameras):
            raise ScoreError(f'a frame set of {len(frame.cameras)} cameras; the thresholds are '
                             f'of {len(self.cameras)} ({", ".join(self.names)})')
        return {name: frame_scores(scored.score, frame.memory_step, scored.heatmap,
                                   frame.joint_score, frame.regress, scored.place)
                for name, scored in zip(self.names, frame.cameras)}

    def decide(self, frame: FrameScore) -> FrameDecisions:
        """Every rule's decision on one frame set (to compare them)."""
        return self.decide_episode(self.frame_episodes(frame))[0]

    def decide_rule(self, rule: str, frame: FrameScore) -> RuleDecision:
        """One rule's decision on one frame set, without the other rules: cp_fused the
        robot's (the first camera's mean and patch fraction beside it), the others the
        first camera's (Thresholds.decide_rule)."""
        first = frame.cameras[0]
        decision = self.first.decide_rule(rule, first.score, frame.memory_step, first.heatmap,
                                          frame.joint_score, frame.regress, first.place)
        if rule != 'cp_fused' or not self.several:
            return decision
        statistic = float(self.fused_statistic(self.frame_episodes(frame))[0])
        return replace(decision, flag=bool(statistic > self.h_fused), statistic=statistic,
                       threshold=self.h_fused)

    def summary(self) -> dict:
        """JSON-able digest for logs and build reports: the first camera's (of one camera,
        the only one's), with the robot's fused rule and, for several, each camera's."""
        out = dict(self.first.summary(), h_fused=self.h_fused,
                   fused_scales=dict(self.fused_scales), band_source=self.band_source)
        if self.several:
            out['cameras'] = {name: {'h_time': t.h_time, 'h_space': t.h_space}
                              for name, t in self.cameras.items()}
        return out

    def _check(self, episodes: Mapping[str, EpisodeScores]) -> None:
        if list(episodes) != list(self.cameras):
            raise ScoreError(f'scores of the cameras {list(episodes)}; the thresholds are of '
                             f'{", ".join(self.names)} (in that order)')
        same_moment(episodes)


def camera_names_of(episodes: Sequence[Mapping[str, EpisodeScores]]) -> tuple[str, ...]:
    """The cameras every episode has, in order (ScoreError when episodes differ)."""
    if not episodes:
        raise ScoreError('no episodes')
    names = tuple(episodes[0])
    for episode in episodes:
        if tuple(episode) != names:
            raise ScoreError(f'an episode of the cameras {list(episode)}, another of '
                             f'{list(names)}; every episode has the memory\'s cameras')
        same_moment(episode)
    return names
