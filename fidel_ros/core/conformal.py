"""Conformal pieces shared by calibration and the thresholds: the scored episodes they work
on, the conformal quantile, the calibration-set size an alpha needs and the patch count of
the CP-time+space rule.

Thresholds are calibrated on the calibration half Z of the demonstrations, never on the
episodes that built the memory: per-step statistics come from E_A, the band width h from the
episode-level (sup over time) nonconformity of E_B. Under exchangeability of nominal
episodes, a new nominal episode raises a CP-time (or CP-time+space) alarm with probability at
most alpha. The Gaussian and global-quantile rules are baselines without that guarantee.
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
    """Sizes (memory Y, E_A, E_B) of split.split_episodes: Y gets ceil(N/2), E_B the
    larger half of the rest."""
    z = n_total // 2
    return n_total - z, z // 2, z - z // 2


def check_alpha(alpha: Any) -> float:
    try:
        value = float(alpha)
    except (TypeError, ValueError):
        raise CalibrationError(f'alpha must be a number in (0, 1), got {alpha!r}') from None
    if not 0.0 < value < 1.0:
        raise CalibrationError(f'alpha must be in (0, 1) (e.g. 0.05), got {alpha!r}')
    return value


def min_calibration_size(alpha: float) -> int:
    """Smallest |E_B| for which the (1 - alpha) conformal quantile is finite."""
    return math.ceil(1 / Fraction(check_alpha(alpha))) - 1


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
    alpha = check_alpha(alpha)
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
    rank = math.ceil((1 - Fraction(check_alpha(alpha))) * (values.size + 1))
    return float(values[rank - 1]) if rank <= values.size else math.inf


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
