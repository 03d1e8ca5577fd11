"""Calibration of every rule's thresholds on scored calibration episodes E_A and E_B.

Per-step statistics come from E_A, the band widths from the episode-level (sup over time)
nonconformity of E_B (see fidel_ros.core.conformal).
"""

from __future__ import annotations

import math
from dataclasses import replace
from statistics import NormalDist
from typing import Sequence

import numpy as np

from fidel_ros.core.conformal import (CalibrationError, check_alpha, check_calibration_size,
                                      check_fraction, conformal_quantile, EpisodeScores,
                                      patch_count_threshold)
from fidel_ros.core.thresholds import (check_episode, FUSED_CHANNELS, FUSED_SCALE_FLOORS,
                                       REGRESS_FLOOR_REL, Thresholds)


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
    alpha = check_alpha(alpha)
    patch_fraction = check_fraction(patch_fraction)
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
        check_episode(episode, steps, n_patches)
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
