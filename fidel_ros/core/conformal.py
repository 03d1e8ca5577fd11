"""Conformal thresholds in time and space (DESIGN.md section 1, step 9).

Thresholds are calibrated on the calibration half Z of the demonstrations, never on the
episodes that built the memory: per-step statistics come from E_A, the band width h from the
episode-level (sup over time) nonconformity of E_B. Under exchangeability of nominal
episodes, a new nominal episode raises a CP-time (or CP-time+space) alarm with probability at
most alpha. The Gaussian and global-quantile rules are baselines without that guarantee.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from fractions import Fraction
from statistics import NormalDist
from typing import Any, Mapping, Sequence

import numpy as np

from fidel_ros.errors import CoreError
from fidel_ros.core.choices import THRESHOLD_RULES

STATE_FORMAT = 'fidel.conformal'
STATE_VERSION = 2
# Version 1 states (before cp_fused) still load; their fused rule is the CP-time rule.
READABLE_STATE_VERSIONS = (1, 2)
# Evidence the fused rule combines (see Thresholds._channels) and the smallest scale of
# each: normalised deviations below 0.5 are not a scale, nor is going back by less than
# 5 % of the memory steps (at least 2): a robot that pauses makes the alignment wobble
# back by a step or two (measured on Meta-World, docs/benchmarks.md), a task put back
# where it started by a third of the task or more.
FUSED_CHANNELS = ('time', 'joint', 'regress')
FUSED_SCALE_FLOORS = {'time': 0.5, 'space': 0.5, 'joint': 0.5, 'regress': 2.0}
REGRESS_FLOOR_REL = 0.05


class CalibrationError(CoreError, ValueError):
    """The calibration set or its parameters cannot give the requested guarantee."""


class ScoreError(CoreError, ValueError):
    """Scores, aligned steps or heatmaps are malformed (NaN, wrong shape, out of range)."""


@dataclass
class EpisodeScores:
    """Per-frame scorer outputs of one episode: D_A (N,), t_min (N,), heatmaps (N, P) and
    optionally the joint deviation at t_min (N,; NaN for a frame scored without joints)."""

    scores: np.ndarray
    t_min: np.ndarray
    heatmaps: np.ndarray
    name: str = ''
    joint_scores: np.ndarray | None = None
    regress: np.ndarray | None = None

    def __post_init__(self) -> None:
        label = f'episode {self.name!r}' if self.name else 'episode'
        scores = np.asarray(self.scores, dtype=np.float64)
        if scores.ndim != 1:
            raise ScoreError(f'{label}: scores must have shape (N,), got {scores.shape}')
        t_min = np.asarray(self.t_min)
        if t_min.shape != scores.shape:
            raise ScoreError(f'{label}: t_min must have shape {scores.shape} like the scores, '
                             f'got {t_min.shape}')
        if not np.issubdtype(t_min.dtype, np.integer):
            t_float = t_min.astype(np.float64)
            if not np.all(np.isfinite(t_float)) or np.any(t_float != np.round(t_float)):
                raise ScoreError(f'{label}: t_min must hold integer memory steps')
        t_min = t_min.astype(np.int64)
        if np.any(t_min < 0):
            raise ScoreError(f'{label}: t_min must be >= 0, got {int(t_min.min())}')
        heatmaps = np.asarray(self.heatmaps, dtype=np.float32)
        if heatmaps.ndim != 2 or heatmaps.shape[0] != scores.shape[0]:
            raise ScoreError(f'{label}: heatmaps must have shape ({scores.shape[0]}, P), '
                             f'got {heatmaps.shape}')
        bad = np.flatnonzero(~np.isfinite(scores))
        if bad.size:
            raise ScoreError(f'{label}: score of frame {int(bad[0])} is {scores[bad[0]]}; '
                             'scores must be finite (check the encoder output and the memory)')
        bad = np.flatnonzero(~np.all(np.isfinite(heatmaps), axis=1))
        if bad.size:
            raise ScoreError(f'{label}: heatmap of frame {int(bad[0])} is not finite; '
                             'heatmaps must be finite (check the encoder output and the memory)')
        if self.joint_scores is not None:
            joint_scores = np.asarray(self.joint_scores, dtype=np.float64)
            if joint_scores.shape != scores.shape or np.isinf(joint_scores).any():
                raise ScoreError(f'{label}: joint scores must have shape {scores.shape} and '
                                 'be finite or NaN (no joints for that frame)')
            self.joint_scores = joint_scores
        if self.regress is not None:
            regress = np.asarray(self.regress, dtype=np.float64)
            if regress.shape != scores.shape or not np.isfinite(regress).all() \
                    or (regress < 0).any():
                raise ScoreError(f'{label}: regress must have shape {scores.shape}, finite '
                                 'and >= 0 (steps the alignment went back)')
            self.regress = regress
        self.scores, self.t_min, self.heatmaps = scores, t_min, heatmaps

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    @property
    def n_patches(self) -> int:
        return int(self.heatmaps.shape[1])


def split_sizes(n_total: int) -> tuple[int, int, int]:
    """Sizes (memory Y, E_A, E_B) of memory.split_episodes: Y gets ceil(N/2), E_B the
    larger half of the rest."""
    z = n_total // 2
    return n_total - z, z // 2, z - z // 2


def _check_alpha(alpha: Any) -> float:
    try:
        value = float(alpha)
    except (TypeError, ValueError):
        raise CalibrationError(f'alpha must be a number in (0, 1), got {alpha!r}') from None
    if not 0.0 < value < 1.0:
        raise CalibrationError(f'alpha must be in (0, 1) (e.g. 0.05), got {alpha!r}')
    return value


def min_calibration_size(alpha: float) -> int:
    """Smallest |E_B| for which the (1 - alpha) conformal quantile is finite."""
    return math.ceil(1 / Fraction(_check_alpha(alpha))) - 1


def required_demonstrations(alpha: float) -> int:
    """Smallest total number of demonstrations whose split gives enough E_B episodes."""
    needed = min_calibration_size(alpha)
    n_total = 4 * max(needed, 1)
    while n_total > 1 and split_sizes(n_total - 1)[2] >= needed:
        n_total -= 1
    return n_total


def min_alpha(n_b: int) -> str:
    """The smallest alpha, rounded up to 3 significant digits, that n_b E_B episodes accept.

    Exactly 1 / (n_b + 1); printed rounded up (1/3 -> 0.334), since rounded down it is refused.
    """
    exact = Fraction(1, n_b + 1)
    digits = 3 - math.floor(math.log10(exact)) - 1
    value = Fraction(math.ceil(exact * 10 ** digits), 10 ** digits)
    return f'{float(value):.{max(digits, 0)}f}'.rstrip('0').rstrip('.')


def check_calibration_size(n_b: int, alpha: float) -> None:
    """Raise CalibrationError when n_b E_B episodes cannot give a finite threshold."""
    alpha = _check_alpha(alpha)
    needed = min_calibration_size(alpha)
    if n_b >= needed:
        return
    hint = 'record more demonstrations'
    if n_b > 0:
        hint += f' or use alpha >= {min_alpha(n_b)}'
    raise CalibrationError(
        f'alpha={alpha:g} needs at least {needed} calibration episodes in E_B '
        f'({required_demonstrations(alpha)} demonstrations in total: half build the memory, '
        f'the other half split into E_A and E_B); you gave {n_b} in E_B; {hint}')


def conformal_quantile(values: np.ndarray, alpha: float) -> float:
    """The ceil((1 - alpha)(n + 1))-th smallest value; inf when that rank exceeds n."""
    values = np.sort(np.asarray(values, dtype=np.float64).ravel())
    rank = math.ceil((1 - Fraction(_check_alpha(alpha))) * (values.size + 1))
    return float(values[rank - 1]) if rank <= values.size else math.inf


def patch_count_threshold(fraction: float, n_watched: int) -> int:
    """Smallest k with k / n_watched > fraction: 'count above > fraction' is 'count >= k'.

    Hence 'the k-th largest deviation exceeds h' is exactly 'more than fraction of the
    watched patches exceed h', ties included. Computed with the same float division the
    fraction is reported with, so the two never disagree by rounding.
    """
    if n_watched < 1:
        raise CalibrationError('no watched patch: the mask must leave at least one patch')
    fraction = _check_fraction(fraction)
    k = min(max(math.floor(fraction * n_watched) + 1, 1), n_watched)
    while k > 1 and (k - 1) / n_watched > fraction:
        k -= 1
    while k < n_watched and not k / n_watched > fraction:
        k += 1
    return k


def _check_fraction(fraction: Any) -> float:
    try:
        value = float(fraction)
    except (TypeError, ValueError):
        raise CalibrationError(f'patch_fraction must be a number in [0, 1), '
                               f'got {fraction!r}') from None
    if not 0.0 <= value < 1.0:
        raise CalibrationError(f'patch_fraction must be in [0, 1) (fraction of watched '
                               f'patches that may exceed their bound), got {fraction!r}')
    return value


def _fill_missing(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Rows (T, C) from the rows (n_valid, C) of the valid steps: linear interpolation
    over the steps in between, ends held."""
    idx = np.flatnonzero(valid)
    steps = np.arange(valid.size)
    right = np.searchsorted(idx, steps)
    hi = np.clip(right, 0, idx.size - 1)
    lo = np.clip(right - 1, 0, idx.size - 1)
    span = idx[hi] - idx[lo]
    weight = np.where(span > 0, (steps - idx[lo]) / np.maximum(span, 1), 0.0)
    weight = np.clip(weight, 0.0, 1.0)[:, None]
    return values[lo] * (1 - weight) + values[hi] * weight


def _window_widths(count: np.ndarray, window: int, min_samples: int) -> np.ndarray:
    """Per step, the smallest half-width >= window whose window holds min_samples frames.

    Steps whose own window is empty stay so (they are interpolated from their neighbours).
    Steps that few calibration frames aligned to would otherwise get a mean and spread from
    a handful of frames, and a spread that happens to be small makes a threshold that dips.
    """
    steps = count.size
    cum = np.concatenate([[0.0], np.cumsum(count)])
    t = np.arange(steps)
    width = np.full(steps, int(window))
    while True:
        n = cum[np.clip(t + width + 1, 0, steps)] - cum[np.clip(t - width, 0, steps)]
        short = (n > 0) & (n < min_samples) & (width < steps)
        if not short.any():
            return width
        width[short] += 1


def _step_model(values: np.ndarray, t_min: np.ndarray, steps: int, window: int,
                floor_rel: float, min_samples: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Windowed mean and floored std per aligned step of values (N, C): two (T, C) arrays.

    The window around each step widens until it holds min_samples frames.
    """
    shift = values.mean(axis=0)
    x = values - shift  # centred, so the one-pass variance does not cancel
    count = np.bincount(t_min, minlength=steps).astype(np.float64)
    s1 = np.zeros((steps, x.shape[1]))
    s2 = np.zeros((steps, x.shape[1]))
    np.add.at(s1, t_min, x)
    np.add.at(s2, t_min, x * x)
    width = _window_widths(count, window, min_samples)
    lo = np.clip(np.arange(steps) - width, 0, steps)
    hi = np.clip(np.arange(steps) + width + 1, 0, steps)

    def windowed(a: np.ndarray) -> np.ndarray:
        cum = np.concatenate([np.zeros((1,) + a.shape[1:]), np.cumsum(a, axis=0)])
        return cum[hi] - cum[lo]

    n = windowed(count)
    valid = n > 0
    mean = windowed(s1)[valid] / n[valid, None]
    var = np.maximum(windowed(s2)[valid] / n[valid, None] - mean ** 2, 0.0)
    mean = _fill_missing(mean, valid)
    std = _fill_missing(np.sqrt(var), valid)
    scale = math.sqrt(float(np.mean(x.var(axis=0))))
    floor = max(floor_rel * scale, 1e-9 * (1.0 + float(np.max(np.abs(values)))))
    return mean + shift, np.maximum(std, floor)


@dataclass(frozen=True)
class Decision:
    """Decisions of every rule for one frame, and the quantities behind them."""

    cp_time: bool
    cp_space: bool
    cp_fused: bool
    gaussian: bool
    global_quantile: bool
    threshold: float  # CP-time upper bound at t_min
    mean: float  # calibrated mean of D_A at t_min
    patch_fraction: float  # fraction of watched patches above their bound
    space_statistic: float  # k-th largest normalised patch deviation
    time_statistic: float  # (D_A - mean) / rho at t_min
    fused_statistic: float  # max of the time statistic and the normalised joint deviation

    def flag(self, rule: str) -> bool:
        """The decision of one rule, by name (see THRESHOLD_RULES)."""
        return bool(getattr(self, _check_rule(rule)))


@dataclass(frozen=True)
class EpisodeDecisions:
    """Decision fields as arrays (N,) over the frames of an episode."""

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

    def __getitem__(self, index: int) -> Decision:
        return Decision(*(getattr(self, f.name)[index].item() for f in fields(self)))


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
    # cp_fused: per-step mean and spread (T,) of the joint deviation at t_min (empty when
    # the calibration episodes had no joints), the scale of each channel (from E_A), the
    # band width and the E_B statistics.
    joint_mean: np.ndarray = field(default_factory=lambda: np.zeros(0))
    joint_rho: np.ndarray = field(default_factory=lambda: np.zeros(0))
    fused_scales: Mapping[str, float] = field(default_factory=dict)
    h_fused: float = math.nan
    fused_stats_b: np.ndarray = field(default_factory=lambda: np.zeros(0))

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
        fraction = _check_fraction(fraction)
        k = patch_count_threshold(fraction, self.n_watched)
        h_space = conformal_quantile(self.space_stats_b[:, k - 1], self.alpha)
        return replace(self, patch_fraction=fraction, h_space=h_space)

    def decide(self, score: float, t_min: int, heatmap: np.ndarray,
               joint_score: float = math.nan, regress: float = 0.0) -> Decision:
        """Decisions of all rules for one frame."""
        heatmap = np.asarray(heatmap)
        if heatmap.ndim != 1:
            raise ScoreError(f'heatmap must have shape ({self.n_patches},), got {heatmap.shape}')
        frame = EpisodeScores(np.array([score], dtype=np.float64), np.array([t_min]),
                              heatmap[None, :], joint_scores=np.array([joint_score]),
                              regress=np.array([regress]))
        return self.decide_episode(frame)[0]

    def rule_score(self, rule: str, decision: Decision, score: float,
                   t_min: int) -> tuple[float, float]:
        """(statistic, threshold) that ``rule`` compares for one frame: the frame is flagged
        when the statistic exceeds the threshold. For the conformal rules the statistic is
        a normalised deviation and the threshold the calibrated band width; the Gaussian
        and global-quantile baselines compare D_A itself."""
        rule = _check_rule(rule)
        if rule == 'cp_time':
            return decision.time_statistic, self.h_time
        if rule == 'cp_space':
            return decision.space_statistic, self.h_space
        if rule == 'cp_fused':
            return decision.fused_statistic, self.h_fused
        if rule == 'gaussian':
            return float(score), float(self.gaussian_upper[t_min])
        return float(score), self.global_threshold

    def decide_episode(self, episode: EpisodeScores) -> EpisodeDecisions:
        """Decisions of all rules for every frame of an episode (as in replay)."""
        self._check_episode(episode)
        t = episode.t_min
        time_stat = self._time_statistic(episode)
        z = self._space_deviations(episode)
        k = self.space_k
        if len(episode):
            space_stat = np.partition(z, z.shape[1] - k, axis=1)[:, z.shape[1] - k]
        else:
            space_stat = np.zeros(0)
        above = np.count_nonzero(z > self.h_space, axis=1)
        fused_stat = self._fused_statistic(episode, time_stat, space_stat)
        return EpisodeDecisions(
            cp_time=time_stat > self.h_time,
            cp_space=space_stat > self.h_space,
            cp_fused=fused_stat > self.h_fused,
            gaussian=episode.scores > self.gaussian_upper[t],
            global_quantile=episode.scores > self.global_threshold,
            threshold=self.time_upper[t],
            mean=self.time_mean[t],
            patch_fraction=above / self.n_watched,
            space_statistic=space_stat,
            time_statistic=time_stat,
            fused_statistic=fused_stat,
        )

    def _check_episode(self, episode: EpisodeScores) -> None:
        _check_episode(episode, self.steps, self.n_patches)

    def _time_statistic(self, episode: EpisodeScores) -> np.ndarray:
        t = episode.t_min
        return (episode.scores - self.time_mean[t]) / self.time_rho[t]

    def _channels(self, episode: EpisodeScores, time_stat: np.ndarray,
                  space_stat: np.ndarray) -> dict[str, np.ndarray]:
        """The fused rule's evidence per frame: the CP-time and CP-space statistics, the
        joint deviation at t_min normalised by its per-step model (NaN without joints), and
        how many steps the alignment went back from the furthest it had reached."""
        channels = {'time': time_stat, 'space': space_stat}
        if self.has_joints and episode.joint_scores is not None:
            t = episode.t_min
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
        t = episode.t_min
        heat = episode.heatmaps[:, self.mask].astype(np.float64)
        return (heat - self.space_mean[t][:, self.mask]) / self.space_rho[t][:, self.mask]

    def summary(self) -> dict:
        """JSON-able digest for logs and build reports."""
        return {
            'alpha': self.alpha, 'patch_fraction': self.patch_fraction, 'steps': self.steps,
            'n_a': self.n_a, 'n_b': self.n_b, 'h_time': self.h_time, 'h_space': self.h_space,
            'h_fused': self.h_fused, 'fused_scales': dict(self.fused_scales),
            'space_k': self.space_k, 'n_watched': self.n_watched, 'n_patches': self.n_patches,
            'global_threshold': self.global_threshold,
        }

    def to_state(self) -> tuple[dict[str, np.ndarray], dict]:
        """Arrays and JSON-able metadata for the memory file (see from_state)."""
        tensors = {
            'time.mean': self.time_mean,
            'time.rho': self.time_rho,
            'time.stats_b': self.time_stats_b,
            'space.mean': self.space_mean,
            'space.rho': self.space_rho,
            'space.mask': self.mask.astype(np.uint8),
            'space.stats_b': self.space_stats_b,
            'gaussian.upper': self.gaussian_upper,
            'joint.mean': self.joint_mean,
            'joint.rho': self.joint_rho,
            'fused.stats_b': self.fused_stats_b,
        }
        tensors = {key: np.ascontiguousarray(value) for key, value in tensors.items()}
        meta = {
            'format': STATE_FORMAT,
            'version': STATE_VERSION,
            'rules': list(THRESHOLD_RULES),
            'alpha': self.alpha,
            'patch_fraction': self.patch_fraction,
            'steps': self.steps,
            'n_a': self.n_a,
            'n_b': self.n_b,
            'h_time': self.h_time,
            'h_space': self.h_space,
            'space_k': self.space_k,
            'n_watched': self.n_watched,
            'global_threshold': self.global_threshold,
            'smooth_steps': self.smooth_steps,
            'rho_floor_rel': self.rho_floor_rel,
            'min_samples': self.min_samples,
            'h_fused': self.h_fused,
            'fused_scales': dict(self.fused_scales),
        }
        return tensors, meta

    @classmethod
    def from_state(cls, tensors: Mapping[str, Any], meta: Mapping[str, Any]) -> Thresholds:
        """Rebuild thresholds saved with to_state()."""
        fix = 'rebuild the memory with a current fidel build-memory'
        if meta.get('format') != STATE_FORMAT \
                or meta.get('version') not in READABLE_STATE_VERSIONS:
            raise CalibrationError(
                f'calibration format {meta.get("format")!r} version {meta.get("version")!r} '
                f'is not {STATE_FORMAT!r} version {STATE_VERSION}; {fix}')
        keys = ('time.mean', 'time.rho', 'time.stats_b', 'space.mean', 'space.rho',
                'space.mask', 'space.stats_b', 'gaussian.upper')
        missing = [key for key in keys if key not in tensors]
        missing += [key for key in ('alpha', 'patch_fraction', 'steps', 'n_a', 'n_b', 'h_time',
                                    'h_space', 'global_threshold', 'smooth_steps',
                                    'rho_floor_rel') if key not in meta]
        if missing:
            raise CalibrationError(f'calibration lacks {", ".join(missing)}; {fix}')
        arr = {key: np.asarray(tensors[key]) for key in keys}
        steps = int(meta['steps'])
        thresholds = cls(
            alpha=float(meta['alpha']),
            patch_fraction=float(meta['patch_fraction']),
            steps=steps,
            time_mean=arr['time.mean'].astype(np.float64),
            time_rho=arr['time.rho'].astype(np.float64),
            h_time=float(meta['h_time']),
            space_mean=arr['space.mean'].astype(np.float64),
            space_rho=arr['space.rho'].astype(np.float64),
            mask=arr['space.mask'].astype(bool),
            h_space=float(meta['h_space']),
            gaussian_upper=arr['gaussian.upper'].astype(np.float64),
            global_threshold=float(meta['global_threshold']),
            time_stats_b=arr['time.stats_b'].astype(np.float64),
            space_stats_b=arr['space.stats_b'].astype(np.float64),
            n_a=int(meta['n_a']),
            n_b=int(meta['n_b']),
            smooth_steps=int(meta['smooth_steps']),
            rho_floor_rel=float(meta['rho_floor_rel']),
            min_samples=int(meta.get('min_samples', 1)),
        )
        if meta.get('version') == 1:
            thresholds = replace(thresholds, h_fused=thresholds.h_time,
                                 fused_stats_b=thresholds.time_stats_b)
        else:
            missing = [key for key in ('joint.mean', 'joint.rho', 'fused.stats_b')
                       if key not in tensors] + [key for key in ('h_fused', 'fused_scales')
                                                 if key not in meta]
            if missing:
                raise CalibrationError(f'calibration lacks {", ".join(missing)}; {fix}')
            thresholds = replace(
                thresholds, h_fused=float(meta['h_fused']),
                fused_scales=_read_scales(meta['fused_scales'], fix),
                joint_mean=np.asarray(tensors['joint.mean'], np.float64),
                joint_rho=np.asarray(tensors['joint.rho'], np.float64),
                fused_stats_b=np.asarray(tensors['fused.stats_b'], np.float64))
        p = thresholds.n_patches
        shapes_ok = (
            thresholds.time_mean.shape == thresholds.time_rho.shape == (steps,)
            and thresholds.gaussian_upper.shape == (steps,)
            and thresholds.space_mean.shape == thresholds.space_rho.shape == (steps, p)
            and thresholds.time_stats_b.shape == (thresholds.n_b,)
            and thresholds.space_stats_b.shape == (thresholds.n_b, thresholds.n_watched)
            and thresholds.joint_mean.shape == thresholds.joint_rho.shape
            and thresholds.joint_mean.shape in ((0,), (steps,))
            and thresholds.fused_stats_b.shape == (thresholds.n_b,))
        if not shapes_ok:
            raise CalibrationError(f'calibration arrays have inconsistent shapes; {fix}')
        _check_state_values(thresholds, fix)
        return thresholds


def _read_scales(scales: Any, fix: str) -> dict[str, float]:
    if not isinstance(scales, Mapping) or any(
            name not in FUSED_SCALE_FLOORS or not isinstance(value, (int, float))
            or not math.isfinite(value) or value <= 0 for name, value in scales.items()):
        raise CalibrationError(f'calibration fused_scales {scales!r} are malformed; {fix}')
    return {str(name): float(value) for name, value in scales.items()}


def _check_state_values(t: Thresholds, fix: str) -> None:
    """Refuse loaded thresholds whose values cannot come from calibrate() (NaN, rho <= 0, ...)."""
    problems = []
    for name, values in (('time.mean', t.time_mean), ('space.mean', t.space_mean)):
        if not np.isfinite(values).all():
            problems.append(f'{name} holds NaN or infinite values')
    for name, values in (('time.rho', t.time_rho), ('space.rho', t.space_rho)):
        if not (np.isfinite(values) & (values > 0)).all():
            problems.append(f'{name} must be finite and > 0')
    for name, values in (('gaussian.upper', t.gaussian_upper),
                         ('time.stats_b', t.time_stats_b), ('space.stats_b', t.space_stats_b)):
        if np.isnan(values).any():
            problems.append(f'{name} holds NaN')
    for name, value in (('h_time', t.h_time), ('h_space', t.h_space),
                        ('global_threshold', t.global_threshold)):
        if not math.isfinite(value):
            problems.append(f'{name} is {value}')
    if not 0 < t.alpha < 1:
        problems.append(f'alpha {t.alpha} is not in (0, 1)')
    if not 0 <= t.patch_fraction < 1:
        problems.append(f'patch_fraction {t.patch_fraction} is not in [0, 1)')
    if t.steps < 1 or t.n_a < 1 or t.n_b < 1:
        problems.append(f'steps {t.steps}, n_a {t.n_a}, n_b {t.n_b} must be >= 1')
    if not t.mask.any():
        problems.append('the mask watches no patch')
    if problems:
        raise CalibrationError(f'calibration is corrupt: {"; ".join(problems)}; {fix}')


def _check_episode(episode: EpisodeScores, steps: int, n_patches: int) -> None:
    label = f'episode {episode.name!r}' if episode.name else 'episode'
    if episode.n_patches != n_patches:
        raise ScoreError(f'{label}: heatmaps have {episode.n_patches} patches, the thresholds '
                         f'{n_patches}; use the memory (encoder) the thresholds belong to')
    if len(episode) and int(episode.t_min.max()) >= steps:
        raise ScoreError(f'{label}: t_min {int(episode.t_min.max())} is outside the '
                         f'{steps} memory steps')


def _check_mask(mask: np.ndarray | None, n_patches: int) -> np.ndarray:
    if mask is None:
        return np.ones(n_patches, dtype=bool)
    mask = np.asarray(mask)
    if mask.shape != (n_patches,) or mask.dtype != bool:
        raise CalibrationError(f'mask must be a bool array of shape ({n_patches},) (one flag '
                               f'per patch, True = watched), got {mask.dtype} {mask.shape}')
    if not mask.any():
        raise CalibrationError('the mask excludes every patch; leave at least one watched')
    return mask.copy()


def calibrate(episodes_a: Sequence[EpisodeScores], episodes_b: Sequence[EpisodeScores],
              steps: int, alpha: float, patch_fraction: float = 0.05,
              mask: np.ndarray | None = None, smooth_steps: int = 2,
              rho_floor_rel: float = 0.1, min_samples: int = 20,
              fused_channels: Sequence[str] = FUSED_CHANNELS) -> Thresholds:
    """Calibrate all rules on scored calibration episodes E_A and E_B.

    Per-step mean and std (modulation rho) of D_A, and of each heatmap patch, come from E_A,
    pooled over steps t - smooth_steps .. t + smooth_steps (wider where that window holds
    fewer than min_samples E_A frames: with 4 episodes in E_A on Meta-World this cut the
    CP-time+space band width from 17 to 5.3, see docs/benchmarks.md), interpolated
    over steps no frame
    aligned to, and floored at rho_floor_rel times the overall std (for patches: its RMS over
    patches). The CP band widths are the conformal quantiles of the E_B sup-over-time
    statistics: for CP-time the normalised score, for CP-time+space the k-th largest
    normalised deviation of the watched patches (k from patch_fraction), the statistic the
    online rule thresholds. The Gaussian baseline uses
    mean + z_(1-alpha) std per step, the global one the (1 - alpha) quantile of all frame
    scores, both over E_A and E_B.
    """
    alpha = _check_alpha(alpha)
    patch_fraction = _check_fraction(patch_fraction)
    check_calibration_size(len(episodes_b), alpha)
    if len(episodes_a) < 1:
        raise CalibrationError('E_A is empty: at least one calibration episode must give the '
                               'per-step statistics')
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise CalibrationError(f'steps must be a positive integer (memory steps T), '
                               f'got {steps!r}')
    if isinstance(smooth_steps, bool) or not isinstance(smooth_steps, (int, np.integer)) \
            or smooth_steps < 0:
        raise CalibrationError(f'smooth_steps must be an integer >= 0, got {smooth_steps!r}')
    if not math.isfinite(float(rho_floor_rel)) or float(rho_floor_rel) < 0:
        raise CalibrationError(f'rho_floor_rel must be finite and >= 0, got {rho_floor_rel!r}')
    steps = int(steps)
    episodes = list(episodes_a) + list(episodes_b)
    for episode in episodes:
        if not isinstance(episode, EpisodeScores):
            raise CalibrationError(f'calibration episodes must be EpisodeScores, '
                                   f'got {type(episode).__name__}')
        if len(episode) == 0:
            raise CalibrationError(f'calibration episode {episode.name!r} has no frames')
    n_patches = episodes[0].n_patches
    for episode in episodes:
        _check_episode(episode, steps, n_patches)
    mask = _check_mask(mask, n_patches)
    n_watched = int(mask.sum())

    def stack(group: Sequence[EpisodeScores]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return (np.concatenate([e.scores for e in group]),
                np.concatenate([e.t_min for e in group]),
                np.concatenate([e.heatmaps for e in group]).astype(np.float64))

    scores_a, t_a, heat_a = stack(episodes_a)
    if isinstance(min_samples, bool) or not isinstance(min_samples, (int, np.integer)) \
            or min_samples < 1:
        raise CalibrationError(f'min_samples must be an integer >= 1, got {min_samples!r}')
    model = {'steps': steps, 'window': smooth_steps, 'floor_rel': float(rho_floor_rel),
             'min_samples': int(min_samples)}
    time_mean, time_rho = _step_model(scores_a[:, None], t_a, **model)
    space_mean, space_rho = _step_model(heat_a, t_a, **model)
    scores_all, t_all, _ = stack(episodes)
    g_mean, g_std = _step_model(scores_all[:, None], t_all, **model)
    z_alpha = NormalDist().inv_cdf(1 - alpha)

    partial = Thresholds(
        alpha=alpha, patch_fraction=patch_fraction, steps=steps,
        time_mean=time_mean[:, 0], time_rho=time_rho[:, 0], h_time=math.inf,
        space_mean=space_mean, space_rho=space_rho, mask=mask, h_space=math.inf,
        gaussian_upper=(g_mean + z_alpha * g_std)[:, 0],
        global_threshold=float(np.quantile(scores_all, 1 - alpha)),
        time_stats_b=np.zeros(0), space_stats_b=np.zeros((0, n_watched)),
        n_a=len(episodes_a), n_b=len(episodes_b), smooth_steps=int(smooth_steps),
        rho_floor_rel=float(rho_floor_rel), min_samples=int(min_samples))
    time_stats_b = np.array([partial._time_statistic(e).max() for e in episodes_b])
    # Row j of the descending sort is the (j+1)-th largest deviation of each frame.
    space_stats_b = np.stack([(-np.sort(-partial._space_deviations(e), axis=1)).max(axis=0)
                              for e in episodes_b])
    k = patch_count_threshold(patch_fraction, n_watched)
    partial = replace(partial, time_stats_b=time_stats_b, space_stats_b=space_stats_b,
                      h_time=conformal_quantile(time_stats_b, alpha),
                      h_space=conformal_quantile(space_stats_b[:, k - 1], alpha))
    # cp_fused: the joint deviation at t_min gets a per-step model of its own from E_A (when
    # every E_A frame has joints); each channel's scale is the (1 - alpha) quantile of its
    # E_A episode sups (floored), so the fused statistic is fixed by E_A alone, and its band
    # width is the conformal quantile of its E_B sups: the guarantee covers the rule as
    # applied.
    joint_a = [e.joint_scores for e in episodes_a]
    if all(j is not None and np.isfinite(j).all() for j in joint_a):
        joint_mean, joint_rho = _step_model(np.concatenate(joint_a)[:, None], t_a, **model)
        partial = replace(partial, joint_mean=joint_mean[:, 0], joint_rho=joint_rho[:, 0])
    sups: dict[str, list[float]] = {}
    for episode in episodes_a:
        decided = partial.decide_episode(episode)
        for name, values in partial._channels(episode, decided.time_statistic,
                                              decided.space_statistic).items():
            sups.setdefault(name, []).append(float(np.nanmax(values)))
    floors = dict(FUSED_SCALE_FLOORS,
                  regress=max(FUSED_SCALE_FLOORS['regress'], REGRESS_FLOOR_REL * steps))
    scales = {name: max(float(np.quantile(values, 1 - alpha)), floors[name])
              for name, values in sups.items()
              if name in fused_channels and len(values) == len(episodes_a)}
    partial = replace(partial, fused_scales=scales)
    fused_stats_b = np.array([partial.decide_episode(e).fused_statistic.max()
                              for e in episodes_b])
    return replace(partial, fused_stats_b=fused_stats_b,
                   h_fused=conformal_quantile(fused_stats_b, alpha))


class Debouncer:
    """Raise an anomaly only after min_consecutive anomalous frames in a row.

    1 (default) raises on the first anomalous frame: the lowest latency, and the conformal
    false-alarm bound applies as calibrated. Larger values suppress isolated false alarms
    (an episode can only raise fewer alarms, so the bound still holds, conservatively) at the
    cost of min_consecutive - 1 frames of extra latency and missing anomalies shorter than
    min_consecutive frames.
    """

    def __init__(self, min_consecutive: int = 1) -> None:
        if isinstance(min_consecutive, bool) or not isinstance(min_consecutive, int) \
                or min_consecutive < 1:
            raise ValueError(f'min_consecutive must be an integer >= 1, got {min_consecutive!r}')
        self.min_consecutive = min_consecutive
        self.run = 0

    def update(self, flag: bool) -> bool:
        """Feed one frame's raw decision; True while the anomaly is raised."""
        self.run = self.run + 1 if flag else 0
        return self.run >= self.min_consecutive

    def reset(self) -> None:
        self.run = 0
