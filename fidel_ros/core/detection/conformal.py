"""Conformal pieces shared by calibration and the thresholds: the scored episodes they work
on, the conformal quantile, the calibration-set size an alpha needs and the patch count of
the CP-time+space rule.

Thresholds are calibrated on demonstrations scored by memories that never saw them (out of
fold, fidel_ros.core.detection.calibration): the band width of a rule is a calibration
quantile of the episode-level (sup over time) statistic that rule thresholds. Under
exchangeability of nominal episodes a new nominal episode raises an alarm of a conformal
rule with probability at most about alpha (docs/guarantee.md). The Gaussian and
global-quantile rules are baselines without that guarantee.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np

from fidel_ros.errors import CoreError


class CalibrationError(CoreError, ValueError):
    """The calibration set or its parameters cannot give the requested guarantee."""


class ScoreError(CoreError, ValueError):
    """Scores, aligned steps or heatmaps are malformed (NaN, wrong shape, out of range)."""


@dataclass
class EpisodeScores:
    """Per-frame scorer outputs of one episode: D_A (N,), memory_step (N,), heatmaps (N, P) and
    optionally the joint deviation at memory_step (N,; NaN for a frame scored without joints),
    the steps gone back (N,) and the place deviation (N,)."""

    scores: np.ndarray
    memory_step: np.ndarray
    heatmaps: np.ndarray
    name: str = ''
    joint_scores: np.ndarray | None = None
    regress: np.ndarray | None = None
    place_scores: np.ndarray | None = None

    def __post_init__(self) -> None:
        label = f'episode {self.name!r}' if self.name else 'episode'
        scores = np.asarray(self.scores, dtype=np.float64)
        if scores.ndim != 1:
            raise ScoreError(f'{label}: scores must have shape (N,), got {scores.shape}')
        memory_step = np.asarray(self.memory_step)
        if memory_step.shape != scores.shape:
            raise ScoreError(f'{label}: memory_step must have shape {scores.shape} like the '
                             f'scores, got {memory_step.shape}')
        if not np.issubdtype(memory_step.dtype, np.integer):
            t_float = memory_step.astype(np.float64)
            if not np.all(np.isfinite(t_float)) or np.any(t_float != np.round(t_float)):
                raise ScoreError(f'{label}: memory_step must hold integer memory steps')
        memory_step = memory_step.astype(np.int64)
        if np.any(memory_step < 0):
            raise ScoreError(f'{label}: memory_step must be >= 0, got {int(memory_step.min())}')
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
        if self.place_scores is not None:
            place = np.asarray(self.place_scores, dtype=np.float64)
            if place.shape != scores.shape or not np.isfinite(place).all():
                raise ScoreError(f'{label}: place scores must have shape {scores.shape} and be '
                                 'finite')
            self.place_scores = place
        self.scores, self.memory_step, self.heatmaps = scores, memory_step, heatmaps

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    @property
    def n_patches(self) -> int:
        return int(self.heatmaps.shape[1])


def check_alpha(alpha: Any) -> float:
    try:
        value = float(alpha)
    except (TypeError, ValueError):
        raise CalibrationError(f'alpha must be a number in (0, 1), got {alpha!r}') from None
    if not 0.0 < value < 1.0:
        raise CalibrationError(f'alpha must be in (0, 1) (e.g. 0.05), got {alpha!r}')
    return value


def check_delta(delta: Any) -> float | None:
    """None (a marginal guarantee) or a number in (0, 1)."""
    if delta is None:
        return None
    try:
        value = float(delta)
    except (TypeError, ValueError):
        raise CalibrationError(f'delta must be a number in (0, 1) or None, '
                               f'got {delta!r}') from None
    if not 0.0 < value < 1.0:
        raise CalibrationError(f'delta must be in (0, 1) (e.g. 0.1), got {delta!r}')
    return value


def calibration_rank(n: int, alpha: float, delta: float | None = None) -> int | None:
    """Rank (1-based, among n sorted calibration statistics) of the band width; None when
    n statistics are too few.

    Marginal (delta None): ceil((1 - alpha)(n + 1)), so that a new exchangeable episode
    exceeds it with probability at most alpha. Training-conditional (delta given): the
    smallest rank r whose coverage, distributed as Beta(r, n + 1 - r) over calibration
    draws, falls below 1 - alpha with probability at most delta, i.e.
    P(Binomial(n, 1 - alpha) >= r) <= delta: then, with probability at least 1 - delta
    over the calibration episodes, the false-alarm rate of the band is at most alpha.
    """
    alpha = check_alpha(alpha)
    delta = check_delta(delta)
    if delta is None:
        rank = math.ceil((1 - Fraction(alpha)) * (n + 1))
        return rank if rank <= n else None
    coverage = 1.0 - alpha
    tail = 0.0  # P(Binomial(n, coverage) >= r), for r from n down
    for r in range(n, 0, -1):
        tail += math.exp(math.lgamma(n + 1) - math.lgamma(r + 1) - math.lgamma(n - r + 1)
                         + r * math.log(coverage) + (n - r) * math.log(alpha))
        if tail > delta:
            return r + 1 if r < n else None
    return 1


def min_calibration_size(alpha: float, delta: float | None = None) -> int:
    """Fewest calibration episodes that give a finite band at alpha (and delta), in closed
    form (any alpha answers at once; 1e-9 needs about a billion).

    Marginal: ceil((1 - alpha)(n + 1)) <= n exactly when n >= 1 / alpha - 1 (in alpha's
    exact binary value, as calibration_rank computes it). Training-conditional: the top
    rank is the first to exist, once P(Binomial(n, 1 - alpha) >= n) = (1 - alpha)^n <=
    delta, i.e. n >= log(delta) / log(1 - alpha); the float rounding of that quotient is
    settled by calibration_rank's own test of the top rank.
    """
    alpha = check_alpha(alpha)
    delta = check_delta(delta)
    if delta is None:
        return max(1, math.ceil(1 / Fraction(alpha) - 1))
    log_coverage = math.log(1.0 - alpha)
    if log_coverage == 0.0:  # 1 - alpha rounds to 1, and -log(1 - alpha) is alpha
        return math.ceil(Fraction(-math.log(delta)) / Fraction(alpha))
    n = max(1, math.ceil(math.log(delta) / log_coverage))
    while n > 1 and math.exp((n - 1) * log_coverage) <= delta:
        n -= 1
    while math.exp(n * log_coverage) > delta:
        n += 1
    return n


def min_alpha(n: int) -> str:
    """The smallest alpha, rounded up to 3 significant digits, that n calibration episodes
    accept (marginal guarantee).

    Exactly 1 / (n + 1); printed rounded up (1/3 -> 0.334), since rounded down it is refused.
    """
    exact = Fraction(1, n + 1)
    digits = 3 - math.floor(math.log10(exact)) - 1
    value = Fraction(math.ceil(exact * 10 ** digits), 10 ** digits)
    return f'{float(value):.{max(digits, 0)}f}'.rstrip('0').rstrip('.')


def check_calibration_size(n: int, alpha: float, delta: float | None = None,
                           runs: bool = False) -> None:
    """Raise CalibrationError when n calibration episodes cannot give a finite band: the
    demonstrations (every one calibrates, scored out of fold), or with ``runs`` successful
    runs of the deployed policy (``fidel calibrate``)."""
    alpha = check_alpha(alpha)
    delta = check_delta(delta)
    needed = min_calibration_size(alpha, delta)
    if n >= needed:
        return
    what, how = (('successful runs of the policy', '') if runs else
                 ('calibration episodes', ' (every demonstration calibrates, scored out of '
                                          'fold)'))
    hint = 'record more ' + ('successful runs' if runs else 'demonstrations')
    if n > 0 and delta is None:
        hint += f' or use alpha >= {min_alpha(n)}'
    elif n > 0:
        hint += ' or use a larger delta or alpha'
    guarantee = f'alpha={alpha:g}' + (f' with delta={delta:g}' if delta is not None else '')
    raise CalibrationError(f'{guarantee} needs at least {needed} {what}{how}; you gave {n}; '
                           f'{hint}')


def rank_from_top(n: int, alpha: float, delta: float | None = None) -> int | None:
    """k such that the band of n calibration statistics is their k-th largest; None when
    n statistics are too few."""
    rank = calibration_rank(n, alpha, delta)
    return None if rank is None else n - rank + 1


def band_quantile(values: np.ndarray, alpha: float, delta: float | None = None) -> float:
    """The calibration_rank-th smallest value; inf when the values are too few."""
    values = np.sort(np.asarray(values, dtype=np.float64).ravel())
    rank = calibration_rank(values.size, alpha, delta)
    return float(values[rank - 1]) if rank is not None else math.inf


def conformal_quantile(values: np.ndarray, alpha: float) -> float:
    """The ceil((1 - alpha)(n + 1))-th smallest value; inf when that rank exceeds n."""
    return band_quantile(values, alpha)


def patch_count_threshold(fraction: float, n_watched: int) -> int:
    """Smallest k with k / n_watched > fraction: 'count above > fraction' is 'count >= k'.

    Hence 'the k-th largest deviation exceeds h' is exactly 'more than fraction of the
    watched patches exceed h', ties included. Computed with the same float division the
    fraction is reported with, so the two never disagree by rounding.
    """
    if n_watched < 1:
        raise CalibrationError('no watched patch: the mask must leave at least one patch')
    fraction = check_fraction(fraction)
    k = min(max(math.floor(fraction * n_watched) + 1, 1), n_watched)
    while k > 1 and (k - 1) / n_watched > fraction:
        k -= 1
    while k < n_watched and not k / n_watched > fraction:
        k += 1
    return k


def check_fraction(fraction: Any) -> float:
    try:
        value = float(fraction)
    except (TypeError, ValueError):
        raise CalibrationError(f'patch_fraction must be a number in [0, 1), '
                               f'got {fraction!r}') from None
    if not 0.0 <= value < 1.0:
        raise CalibrationError(f'patch_fraction must be in [0, 1) (fraction of watched '
                               f'patches that may exceed their bound), got {fraction!r}')
    return value
