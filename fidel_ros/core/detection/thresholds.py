"""The rules' decision for a frame or an episode, from calibrated thresholds (docs/method.md,
steps 9 and 10): CP-fused, CP-time, CP-time+space, Gaussian and global quantile."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Mapping

import numpy as np

from fidel_ros.core.choices import THRESHOLD_RULES
from fidel_ros.core.detection.conformal import (band_quantile, check_fraction, EpisodeScores,
                                                patch_count_threshold, ScoreError)

# Evidence the fused rule combines (see Thresholds._channels) and the smallest scale of
# each: normalised deviations below 0.5 are not a scale, nor is going back by less than
# 5 % of the memory steps (at least 2): a robot that pauses makes the alignment wobble
# back by a step or two (measured on Meta-World, docs/benchmarks.md), a task put back
# where it started by a third of the task or more.
FUSED_CHANNELS = ('time', 'place', 'joint', 'regress')
FUSED_SCALE_FLOORS = {'time': 0.5, 'space': 0.5, 'place': 0.5, 'joint': 0.5, 'regress': 2.0}
REGRESS_FLOOR_REL = 0.05
# What a band can be calibrated on (Thresholds.band_source).
BAND_SOURCES = ('demonstrations', 'runs')


@dataclass(frozen=True)
class FrameDecisions:
    """Decisions of every rule for one frame, and the quantities behind them."""

    cp_time: bool
    cp_space: bool
    cp_fused: bool
    gaussian: bool
    global_quantile: bool
    threshold: float  # CP-time upper bound at memory_step
    mean: float  # calibrated mean of D_A at memory_step
    patch_fraction: float  # fraction of watched patches above their bound
    space_statistic: float  # k-th largest normalised patch deviation
    time_statistic: float  # (D_A - mean) / rho at memory_step
    fused_statistic: float  # max of the time statistic and the normalised joint deviation

    def flag(self, rule: str) -> bool:
        """The decision of one rule, by name (see THRESHOLD_RULES)."""
        return bool(getattr(self, _check_rule(rule)))


@dataclass(frozen=True)
class RuleDecision:
    """One rule's decision for one frame (Thresholds.decide_rule), and the quantities the
    monitor reports beside it whatever the rule."""

    rule: str
    flag: bool  # statistic > threshold (before debouncing)
    statistic: float  # what the rule compares (see Thresholds._rule_statistic)
    threshold: float
    mean: float  # calibrated mean of D_A at memory_step
    patch_fraction: float  # fraction of watched patches above their bound


@dataclass(frozen=True)
class EpisodeDecisions:
    """FrameDecisions fields as arrays (N,) over the frames of an episode."""

    cp_time: np.ndarray
    cp_space: np.ndarray
    cp_fused: np.ndarray
    gaussian: np.ndarray
    global_quantile: np.ndarray
    threshold: np.ndarray
    mean: np.ndarray
    patch_fraction: np.ndarray
    space_statistic: np.ndarray
    time_statistic: np.ndarray
    fused_statistic: np.ndarray

    def flags(self, rule: str) -> np.ndarray:
        return getattr(self, _check_rule(rule))

    def alarm(self, rule: str) -> bool:
        """Whether the rule flags any frame of the episode."""
        return bool(np.any(self.flags(rule)))

    def __getitem__(self, index: int) -> FrameDecisions:
        return FrameDecisions(*(getattr(self, f.name)[index].item() for f in fields(self)))


def _check_rule(rule: str) -> str:
    if rule not in THRESHOLD_RULES:
        raise ValueError(f'unknown threshold rule {rule!r}; choose one of '
                         f'{", ".join(THRESHOLD_RULES)}')
    return rule


@dataclass(frozen=True)
class Thresholds:
    """Calibrated thresholds for all rules; see calibrate()."""

    alpha: float
    patch_fraction: float
    steps: int
    time_mean: np.ndarray  # (T,)
    time_rho: np.ndarray  # (T,)
    h_time: float
    space_mean: np.ndarray  # (T, P)
    space_rho: np.ndarray  # (T, P)
    mask: np.ndarray  # (P,) bool, True = watched
    h_space: float
    gaussian_upper: np.ndarray  # (T,)
    global_threshold: float
    time_stats_b: np.ndarray  # (n_B,) sup-over-time nonconformity of each E_B episode
    space_stats_b: np.ndarray  # (n_B, n_watched): per k, max over frames of k-th largest
    n_a: int
    n_b: int
    smooth_steps: int
    rho_floor_rel: float
    min_samples: int = 1
    # cp_fused: per-step mean and spread (T,) of the joint deviation at memory_step (empty when
    # the calibration episodes had no joints), the scale of each channel (from E_A), the
    # band width and the E_B statistics.
    joint_mean: np.ndarray = field(default_factory=lambda: np.zeros(0))
    joint_rho: np.ndarray = field(default_factory=lambda: np.zeros(0))
    fused_scales: Mapping[str, float] = field(default_factory=dict)
    h_fused: float = math.nan
    fused_stats_b: np.ndarray = field(default_factory=lambda: np.zeros(0))
    # None: the bands hold marginally; else training-conditionally at this delta.
    delta: float | None = None
    # The place deviation's per-step mean and spread (T,) (empty: not calibrated).
    place_mean: np.ndarray = field(default_factory=lambda: np.zeros(0))
    place_rho: np.ndarray = field(default_factory=lambda: np.zeros(0))
    # Cross-fitted calibration: the number of folds (0: a split into E_A and E_B).
    folds: int = 0
    # The visual spread is floored at this fraction of its level.
    level_floor: float = 0.0
    # What the band widths were calibrated on: the demonstrations (out of fold), or
    # successful runs of the deployed policy (calibrate_on_runs). Calibrated on runs, the
    # demonstrations' out-of-fold statistics are kept (time (n,), space (n, n_watched),
    # fused (n,)): no band is below theirs, so the demonstrations' guarantee holds too.
    band_source: str = BAND_SOURCES[0]
    demo_time_stats: np.ndarray = field(default_factory=lambda: np.zeros(0))
    demo_space_stats: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    demo_fused_stats: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def has_joints(self) -> bool:
        """Whether the fused rule uses the joints (else it is the CP-time rule)."""
        return self.joint_mean.size > 0

    @property
    def n_patches(self) -> int:
        return int(self.mask.size)

    @property
    def n_watched(self) -> int:
        return int(self.mask.sum())

    @property
    def space_k(self) -> int:
        return patch_count_threshold(self.patch_fraction, self.n_watched)

    @property
    def time_upper(self) -> np.ndarray:
        """CP-time upper bound per step: mu^t + rho^t h."""
        return self.time_mean + self.time_rho * self.h_time

    def with_patch_fraction(self, fraction: float) -> Thresholds:
        """Thresholds for another patch fraction, h_space recalibrated exactly from E_B.

        The guarantee holds for the new fraction as long as it is chosen without looking at
        the calibration results (picking the fraction that makes E_B look best voids it).
        A new mask needs a full calibrate().
        """
        fraction = check_fraction(fraction)
        k = patch_count_threshold(fraction, self.n_watched)
        h_space = band_quantile(self.space_stats_b[:, k - 1], self.alpha, self.delta)
        if len(self.demo_space_stats):
            h_space = max(h_space, band_quantile(self.demo_space_stats[:, k - 1], self.alpha,
                                                 self.delta))
        return replace(self, patch_fraction=fraction, h_space=h_space)

    def decide(self, score: float, memory_step: int, heatmap: np.ndarray,
               joint_score: float = math.nan, regress: float = 0.0,
               place_score: float | None = None) -> FrameDecisions:
        """Decisions of all rules for one frame (to compare them; the monitor decides one
        rule with decide_rule)."""
        return self.decide_episode(self._frame(score, memory_step, heatmap, joint_score,
                                               regress, place_score))[0]

    def decide_rule(self, rule: str, score: float, memory_step: int, heatmap: np.ndarray,
                    joint_score: float = math.nan, regress: float = 0.0,
                    place_score: float | None = None) -> RuleDecision:
        """The decision of one rule for one frame, computed without the other rules; the
        same values as decide() gives for that rule (the same code computes them)."""
        rule = _check_rule(rule)
        frame = self._frame(score, memory_step, heatmap, joint_score, regress, place_score)
        self._check_episode(frame)
        z = self._space_deviations(frame)
        statistic, threshold = self._rule_statistic(rule, frame, z)
        return RuleDecision(
            rule=rule, flag=bool(statistic[0] > threshold[0]),
            statistic=float(statistic[0]), threshold=float(threshold[0]),
            mean=float(self.time_mean[frame.memory_step][0]),
            patch_fraction=float(self._patch_fraction(z)[0]))

    def _frame(self, score: float, memory_step: int, heatmap: np.ndarray,
               joint_score: float, regress: float, place_score: float | None
               ) -> EpisodeScores:
        heatmap = np.asarray(heatmap)
        if heatmap.ndim != 1:
            raise ScoreError(f'heatmap must have shape ({self.n_patches},), got {heatmap.shape}')
        return frame_scores(score, memory_step, heatmap, joint_score, regress, place_score)

    def channel_values(self, episode: EpisodeScores) -> dict[str, np.ndarray]:
        """The fused rule's channels of every frame of an episode before their scales
        (``_channels``): what the robot's fused rule (fidel_ros.core.detection.fusion) takes
        of this camera."""
        self._check_episode(episode)
        z = self._space_deviations(episode)
        return self._channels(episode, self._time_statistic(episode), self._space_statistic(z))

    def decide_episode(self, episode: EpisodeScores) -> EpisodeDecisions:
        """Decisions of all rules for every frame of an episode (calibration, the study)."""
        self._check_episode(episode)
        t = episode.memory_step
        z = self._space_deviations(episode)
        time_stat = self._time_statistic(episode)
        space_stat = self._space_statistic(z)
        fused_stat = self._fused_statistic(episode, time_stat, space_stat)
        return EpisodeDecisions(
            cp_time=time_stat > self.h_time,
            cp_space=space_stat > self.h_space,
            cp_fused=fused_stat > self.h_fused,
            gaussian=episode.scores > self.gaussian_upper[t],
            global_quantile=episode.scores > self.global_threshold,
            threshold=self.time_upper[t],
            mean=self.time_mean[t],
            patch_fraction=self._patch_fraction(z),
            space_statistic=space_stat,
            time_statistic=time_stat,
            fused_statistic=fused_stat,
        )

    def _rule_statistic(self, rule: str, episode: EpisodeScores, z: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
        """(statistic, threshold) per frame (N,) that ``rule`` compares: a frame is flagged
        when the statistic exceeds the threshold. For the conformal rules the statistic is a
        normalised deviation and the threshold the calibrated band width; the Gaussian and
        global-quantile baselines compare D_A itself. ``z``: _space_deviations(episode)."""
        n = len(episode)
        if rule == 'cp_time':
            return self._time_statistic(episode), np.full(n, self.h_time)
        if rule == 'cp_space':
            return self._space_statistic(z), np.full(n, self.h_space)
        if rule == 'cp_fused':
            fused = self._fused_statistic(episode, self._time_statistic(episode),
                                          self._space_statistic(z))
            return fused, np.full(n, self.h_fused)
        if rule == 'gaussian':
            return episode.scores, self.gaussian_upper[episode.memory_step]
        return episode.scores, np.full(n, self.global_threshold)

    def _space_statistic(self, z: np.ndarray) -> np.ndarray:
        """The k-th largest normalised patch deviation of each frame."""
        k = self.space_k
        if len(z):
            return np.partition(z, z.shape[1] - k, axis=1)[:, z.shape[1] - k]
        return np.zeros(0)

    def _patch_fraction(self, z: np.ndarray) -> np.ndarray:
        """The fraction of watched patches above their bound, per frame."""
        return np.count_nonzero(z > self.h_space, axis=1) / self.n_watched

    def _check_episode(self, episode: EpisodeScores) -> None:
        check_episode(episode, self.steps, self.n_patches)

    def _time_statistic(self, episode: EpisodeScores) -> np.ndarray:
        t = episode.memory_step
        return (episode.scores - self.time_mean[t]) / self.time_rho[t]

    def _channels(self, episode: EpisodeScores, time_stat: np.ndarray,
                  space_stat: np.ndarray) -> dict[str, np.ndarray]:
        """The fused rule's evidence per frame: the CP-time and CP-space statistics, the
        place and joint deviations at memory_step normalised by their per-step models (the joint
        one NaN without joints), and how many steps the alignment went back from the
        furthest it had reached."""
        channels = {'time': time_stat, 'space': space_stat}
        if self.place_mean.size and episode.place_scores is not None:
            t = episode.memory_step
            channels['place'] = (episode.place_scores - self.place_mean[t]) / self.place_rho[t]
        if self.has_joints and episode.joint_scores is not None:
            t = episode.memory_step
            channels['joint'] = (episode.joint_scores - self.joint_mean[t]) / self.joint_rho[t]
        if episode.regress is not None:
            channels['regress'] = episode.regress
        return channels

    def _fused_statistic(self, episode: EpisodeScores, time_stat: np.ndarray,
                         space_stat: np.ndarray) -> np.ndarray:
        """The largest channel in units of its scale (channels that are missing, or NaN
        for a frame scored without joints, are left out; with no scales: the time one)."""
        if not self.fused_scales:
            return time_stat
        fused = np.full(time_stat.shape, -np.inf)
        for name, values in self._channels(episode, time_stat, space_stat).items():
            if name in self.fused_scales:
                fused = np.fmax(fused, values / self.fused_scales[name])
        return fused

    def _space_deviations(self, episode: EpisodeScores) -> np.ndarray:
        """Normalised deviations (N, n_watched) of the watched patches."""
        t = episode.memory_step
        heat = episode.heatmaps[:, self.mask].astype(np.float64)
        return (heat - self.space_mean[t][:, self.mask]) / self.space_rho[t][:, self.mask]

    def summary(self) -> dict:
        """JSON-able digest for logs and build reports."""
        return {
            'alpha': self.alpha, 'patch_fraction': self.patch_fraction, 'steps': self.steps,
            'n_a': self.n_a, 'n_b': self.n_b, 'h_time': self.h_time, 'h_space': self.h_space,
            'h_fused': self.h_fused, 'fused_scales': dict(self.fused_scales),
            'space_k': self.space_k, 'n_watched': self.n_watched, 'n_patches': self.n_patches,
            'global_threshold': self.global_threshold, 'delta': self.delta,
            'folds': self.folds, 'band_source': self.band_source,
        }


def frame_scores(score: float, memory_step: int, heatmap: np.ndarray, joint_score: float,
                 regress: float, place_score: float | None) -> EpisodeScores:
    """One frame's scores as an episode of one frame (heatmap (P,))."""
    return EpisodeScores(np.array([score], dtype=np.float64), np.array([memory_step]),
                         np.asarray(heatmap)[None, :], joint_scores=np.array([joint_score]),
                         regress=np.array([regress]),
                         place_scores=None if place_score is None else np.array([place_score]))


def check_episode(episode: EpisodeScores, steps: int, n_patches: int) -> None:
    label = f'episode {episode.name!r}' if episode.name else 'episode'
    if episode.n_patches != n_patches:
        raise ScoreError(f'{label}: heatmaps have {episode.n_patches} patches, the thresholds '
                         f'{n_patches}; use the memory (encoder) the thresholds belong to')
    if len(episode) and int(episode.memory_step.max()) >= steps:
        raise ScoreError(f'{label}: memory_step {int(episode.memory_step.max())} is outside the '
                         f'{steps} memory steps')
