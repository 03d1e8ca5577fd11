"""Calibration of every rule's thresholds on scored calibration episodes.

Two ways: ``calibrate_cross_fitted`` (what build-memory does) uses every demonstration,
each scored out of fold; ``calibrate`` uses a split into E_A (per-step models and channel
scales) and E_B (band widths). Either way the band width of a rule is a calibration
quantile (``band_quantile``) of the episode-level (sup over time) statistic that rule
thresholds online, computed on episodes that fitted none of what it depends on.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from statistics import NormalDist
from typing import Any, Sequence

import numpy as np

from fidel_ros.core.choices import DEFAULT_PATCH_FRACTION
from fidel_ros.core.detection.conformal import (band_quantile, CalibrationError, check_alpha,
                                                check_calibration_size, check_fraction,
                                                EpisodeScores, patch_count_threshold,
                                                rank_from_top)
from fidel_ros.core.detection.fusion import (base_channel, camera_names_of, merge_channels,
                                             RobotThresholds)
from fidel_ros.core.detection.thresholds import (check_episode, FUSED_CHANNELS, FUSED_SCALE_FLOORS,
                                                 REGRESS_FLOOR_REL, Thresholds)


LEVEL_FLOOR = 0.2
# A per-step spread is at least this quantile over the steps of the spreads measured (how
# much the calibration episodes differ elsewhere in the task): see _step_model.
SPREAD_QUANTILE = 0.9
# Channels scaled by their largest episode sup, not their calibration rank: the steps the
# alignment went back are zero for most demonstrations and large for the few that retry, so
# the k-th largest sup depends on which fold holds the retries (see _scales).
LARGEST_SUP_CHANNELS = ('regress',)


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


def _step_model(values: np.ndarray, memory_step: np.ndarray, steps: int, window: int,
                floor_rel: float, min_samples: int = 1, level_floor: float = 0.0,
                spread_quantile: float | None = SPREAD_QUANTILE
                ) -> tuple[np.ndarray, np.ndarray]:
    """Windowed mean and floored std per aligned step of values (N, C): two (T, C) arrays.

    The window around each step widens until it holds min_samples frames. The std is at
    least ``floor_rel`` times the overall std, ``level_floor`` times the mean and, unless
    ``spread_quantile`` is None, that quantile over the steps of the std measured per step:
    where every calibration episode does the same (a fixed home pose, the first steps, a
    phase all demonstrations pass identically) the measured spread is about zero and a run
    that differs by a little would be many sigma out; no step is taken to be surer than
    the episodes are at a typical step.
    """
    shift = values.mean(axis=0)
    x = values - shift  # centred, so the one-pass variance does not cancel
    count = np.bincount(memory_step, minlength=steps).astype(np.float64)
    s1 = np.zeros((steps, x.shape[1]))
    s2 = np.zeros((steps, x.shape[1]))
    np.add.at(s1, memory_step, x)
    np.add.at(s2, memory_step, x * x)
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
    mean = mean + shift
    std = np.maximum(np.maximum(std, floor), level_floor * np.abs(mean))
    if spread_quantile is not None:
        std = np.maximum(std, np.quantile(std, spread_quantile, axis=0, keepdims=True))
    return mean, std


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


def _check_settings(steps: int, smooth_steps: int, rho_floor_rel: float,
                    min_samples: int) -> None:
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise CalibrationError(f'steps must be a positive integer (memory steps T), '
                               f'got {steps!r}')
    if isinstance(smooth_steps, bool) or not isinstance(smooth_steps, (int, np.integer)) \
            or smooth_steps < 0:
        raise CalibrationError(f'smooth_steps must be an integer >= 0, got {smooth_steps!r}')
    if not math.isfinite(float(rho_floor_rel)) or float(rho_floor_rel) < 0:
        raise CalibrationError(f'rho_floor_rel must be finite and >= 0, got {rho_floor_rel!r}')
    if isinstance(min_samples, bool) or not isinstance(min_samples, (int, np.integer)) \
            or min_samples < 1:
        raise CalibrationError(f'min_samples must be an integer >= 1, got {min_samples!r}')


def _check_episodes(episodes: Sequence[EpisodeScores], steps: int) -> int:
    """The patch count the episodes share; CalibrationError for anything unusable."""
    for episode in episodes:
        if not isinstance(episode, EpisodeScores):
            raise CalibrationError(f'calibration episodes must be EpisodeScores, '
                                   f'got {type(episode).__name__}')
        if len(episode) == 0:
            raise CalibrationError(f'calibration episode {episode.name!r} has no frames')
    n_patches = episodes[0].n_patches
    for episode in episodes:
        check_episode(episode, steps, n_patches)
    return n_patches


@dataclass(frozen=True)
class _Settings:
    steps: int
    alpha: float
    patch_fraction: float
    mask: np.ndarray
    smooth_steps: int
    rho_floor_rel: float
    min_samples: int
    fused_channels: tuple[str, ...]
    level_floor: float
    spread_quantile: float | None = SPREAD_QUANTILE
    # The memory's channel scales of a cross-fitted calibration: the k-th largest sup, k
    # the folds' (scale_from_top). None: the calibration rank of the sups given.
    scale_from_top: int | None = None


def _step_models(episodes: Sequence[EpisodeScores], settings: _Settings) -> Thresholds:
    """Per-step models of every channel from ``episodes``; no scales, no bands yet."""
    def stack(attribute: str) -> np.ndarray:
        return np.concatenate([getattr(e, attribute) for e in episodes])

    scores, memory_step = stack('scores'), stack('memory_step')
    heatmaps = stack('heatmaps').astype(np.float64)
    model = {'steps': settings.steps, 'window': settings.smooth_steps,
             'floor_rel': settings.rho_floor_rel, 'min_samples': settings.min_samples}
    spread = {'spread_quantile': settings.spread_quantile}
    # The visual spread is at least LEVEL_FLOOR of its level: where every demonstration is
    # nearly identical (the first steps of a task) the spread is tiny, and a robot that
    # starts a little differently would otherwise be a many-sigma outlier. (Floored so
    # too, the joint and place channels lost power and gained false alarms on Meta-World:
    # docs/benchmarks.md.)
    time_mean, time_rho = _step_model(scores[:, None], memory_step,
                                      level_floor=settings.level_floor, **spread, **model)
    space_mean, space_rho = _step_model(heatmaps, memory_step, **spread, **model)
    # The Gaussian baseline: mean + z_(1 - alpha) std per step, the std as measured.
    g_mean, g_std = _step_model(scores[:, None], memory_step, spread_quantile=None, **model)
    z_alpha = NormalDist().inv_cdf(1 - settings.alpha)
    models = Thresholds(
        alpha=settings.alpha, patch_fraction=settings.patch_fraction, steps=settings.steps,
        time_mean=time_mean[:, 0], time_rho=time_rho[:, 0], h_time=math.inf,
        space_mean=space_mean, space_rho=space_rho, mask=settings.mask, h_space=math.inf,
        gaussian_upper=(g_mean + z_alpha * g_std)[:, 0],
        global_threshold=float(np.quantile(scores, 1 - settings.alpha)),
        time_stats_b=np.zeros(0), space_stats_b=np.zeros((0, int(settings.mask.sum()))),
        n_a=len(episodes), n_b=0, smooth_steps=settings.smooth_steps,
        rho_floor_rel=settings.rho_floor_rel, min_samples=settings.min_samples,
        level_floor=settings.level_floor)
    places = [e.place_scores for e in episodes]
    if all(p is not None for p in places):
        place_mean, place_rho = _step_model(np.concatenate(places)[:, None], memory_step,
                                            **spread, **model)
        models = replace(models, place_mean=place_mean[:, 0], place_rho=place_rho[:, 0])
    # The joint deviation gets a per-step model of its own when every frame has joints.
    joints = [e.joint_scores for e in episodes]
    if all(j is not None and np.isfinite(j).all() for j in joints):
        joint_mean, joint_rho = _step_model(np.concatenate(joints)[:, None], memory_step,
                                            **spread, **model)
        models = replace(models, joint_mean=joint_mean[:, 0], joint_rho=joint_rho[:, 0])
    return models


def _channel_sups(models: Thresholds, episode: EpisodeScores) -> dict[str, float]:
    """Sup over the episode's frames of each fused channel, normalised by ``models``."""
    decided = models.decide_episode(episode)
    channels = models._channels(episode, decided.time_statistic, decided.space_statistic)
    return {name: float(np.nanmax(values)) for name, values in channels.items()}


def _scales(sups: Sequence[Mapping[str, float]], settings: _Settings) -> dict[str, float]:
    """Each fused channel's scale: its own conformal band, the calibration quantile
    (``band_quantile``, the largest sup when they are too few) of its episode sups, floored
    (a camera's channel of the robot's rule, ``wrist/time``, as its channel ``time``).

    So each channel alone would alarm at most alpha of the episodes, and a channel whose
    sups are zero for most episodes and large for a few (a gripper resting at its limit)
    takes those few as its scale: their statistic cannot set the fused band far above the
    other channels'.

    The channels of LARGEST_SUP_CHANNELS (regress) take their largest sup, in the folds
    and in the memory alike: with three retrying demonstrations among 30 (23, 23 and 11
    steps back on peg-insert-side) the fold holding a 23 and the 11 had, among its others'
    sups, one retry and then 6 steps as its 2nd largest, its out-of-fold statistics were
    23 / 6 and 11 / 6, and that 1.83 was the band of every channel; with the largest sup a fold's
    retry is above 1 only when the fold holds every retry as large.
    """
    floors = dict(FUSED_SCALE_FLOORS,
                  regress=max(FUSED_SCALE_FLOORS['regress'], REGRESS_FLOOR_REL * settings.steps))
    names = [name for name in (sups[0] if sups else {})
             if base_channel(name) in settings.fused_channels and all(name in s for s in sups)]
    names.sort(key=lambda name: settings.fused_channels.index(base_channel(name)))
    scales = {}
    for name in names:
        values = np.array([s[name] for s in sups])
        if base_channel(name) in LARGEST_SUP_CHANNELS:
            band = float(values.max())
        elif settings.scale_from_top is not None:
            band = float(np.sort(values)[-min(settings.scale_from_top, len(values))])
        else:
            band = band_quantile(values, settings.alpha)
        scales[name] = max(band if math.isfinite(band) else float(values.max()),
                           floors[base_channel(name)])
    return scales


def scale_from_top(folds: Sequence[int], alpha: float) -> int | None:
    """The k with which the memory's channel scales are the k-th largest of the N episodes'
    sups: the folds' own, the largest k at which a fold's scale is its calibration rank
    among the sups of the other folds (the 2nd largest of 27 at alpha 0.1, 30 episodes in
    10 folds). None when a fold has too few others for the rank.

    The band is the quantile of out-of-fold statistics, each taken with its fold's scales;
    the memory's scales must be at least as far out among their sups, else they are smaller
    than the folds', the memory's statistic on a new episode larger than the out-of-fold
    ones, and the band too low (false alarms 0.117-0.132 at alpha 0.1 with the calibration
    rank of all 30, 1 to 3 cameras: benchmarks.md, "Several cameras").
    """
    ks = [rank_from_top(sum(1 for f in folds if f != label), alpha) for label in set(folds)]
    if not ks or None in ks:
        return None
    return max(k for k in ks if k is not None)


def _fit(episodes: Sequence[EpisodeScores], folds: Sequence[int] | None,
         settings: _Settings) -> Thresholds:
    """Per-step models from ``episodes`` and the fused rule's channel scales.

    With ``folds`` (one fold label per episode, at least two labels) the scales come from
    cross-fitted sups: each fold's channels normalised by the models of the other folds,
    so that no channel is scaled on the episodes that fitted its per-step model (a model
    fitted on few episodes fits them more tightly than it fits new ones). Without folds,
    the sups of the episodes themselves.
    """
    models = _step_models(episodes, settings)
    return replace(models, fused_scales=_scales(_sups(episodes, folds, settings, models),
                                                settings))


def _sups(episodes: Sequence[EpisodeScores], folds: Sequence[int] | None,
          settings: _Settings, models: Thresholds) -> list[dict[str, float]]:
    """Each episode's channel sups (in the episodes' order) for the channel scales: with
    ``folds`` (at least two labels) normalised by the models of the other folds, else by
    ``models``, fitted on all of them."""
    labels = sorted(set(folds)) if folds is not None else []
    if folds is None or len(labels) < 2:
        return [_channel_sups(models, e) for e in episodes]
    sups: dict[int, dict[str, float]] = {}
    for label in labels:
        others = [e for e, f in zip(episodes, folds) if f != label]
        fold_models = _step_models(others, settings)
        sups.update({i: _channel_sups(fold_models, e)
                     for i, (e, f) in enumerate(zip(episodes, folds)) if f == label})
    return [sups[i] for i in range(len(episodes))]


def _fit_cameras(episodes: Sequence[Mapping[str, EpisodeScores]], folds: Sequence[int],
                 settings: Mapping[str, _Settings]) -> RobotThresholds:
    """Each camera's per-step models and channel scales (``_fit``), and the scales of the
    robot's channels (every camera's with the joint and regress ones: merge_channels) from
    the same cross-fitted sups; no band yet."""
    cameras: dict[str, Thresholds] = {}
    sups: dict[str, list[dict[str, float]]] = {}
    for name, camera_settings in settings.items():
        views = [e[name] for e in episodes]
        models = _step_models(views, camera_settings)
        sups[name] = _sups(views, folds, camera_settings, models)
        cameras[name] = replace(models, fused_scales=_scales(sups[name], camera_settings))
    robot = [merge_channels({name: sups[name][i] for name in settings})
             for i in range(len(episodes))]
    scales = _scales(robot, next(iter(settings.values())))
    return RobotThresholds(cameras, scales, math.inf, np.zeros(0))


def _band_statistics(fitted: Thresholds, episode: EpisodeScores
                     ) -> tuple[float, np.ndarray, float]:
    """An episode's sup over time of the CP-time statistic, of the j-th largest normalised
    patch deviation for every j (row j of the descending sort), and of the fused one."""
    decided = fitted.decide_episode(episode)
    space = (-np.sort(-fitted._space_deviations(episode), axis=1)).max(axis=0)
    return (float(decided.time_statistic.max()), space,
            float(decided.fused_statistic.max()))


def _with_bands(fitted: Thresholds, statistics: Sequence[tuple[float, np.ndarray, float]],
                delta: float | None) -> Thresholds:
    """Thresholds whose band widths are the calibration quantiles of ``statistics``."""
    time_stats = np.array([s[0] for s in statistics])
    space_stats = np.stack([s[1] for s in statistics])
    fused_stats = np.array([s[2] for s in statistics])
    alpha = fitted.alpha
    k = patch_count_threshold(fitted.patch_fraction, fitted.n_watched)
    return replace(fitted, n_b=len(statistics), delta=delta,
                   time_stats_b=time_stats, h_time=band_quantile(time_stats, alpha, delta),
                   space_stats_b=space_stats,
                   h_space=band_quantile(space_stats[:, k - 1], alpha, delta),
                   fused_stats_b=fused_stats,
                   h_fused=band_quantile(fused_stats, alpha, delta))


def _settings(episodes: Sequence[EpisodeScores], steps: int, alpha: float,
              patch_fraction: float, mask: np.ndarray | None, smooth_steps: int,
              rho_floor_rel: float, min_samples: int,
              fused_channels: Sequence[str], level_floor: float = LEVEL_FLOOR,
              spread_quantile: float | None = SPREAD_QUANTILE) -> _Settings:
    _check_settings(steps, smooth_steps, rho_floor_rel, min_samples)
    if not math.isfinite(float(level_floor)) or float(level_floor) < 0:
        raise CalibrationError(f'level_floor must be finite and >= 0, got {level_floor!r}')
    if spread_quantile is not None and not 0 <= float(spread_quantile) <= 1:
        raise CalibrationError(f'spread_quantile must be None or in [0, 1], got '
                               f'{spread_quantile!r}')
    n_patches = _check_episodes(episodes, int(steps))
    return _Settings(steps=int(steps), alpha=alpha,  # checked by the caller
                     patch_fraction=check_fraction(patch_fraction),
                     mask=_check_mask(mask, n_patches), smooth_steps=int(smooth_steps),
                     rho_floor_rel=float(rho_floor_rel), min_samples=int(min_samples),
                     fused_channels=tuple(fused_channels), level_floor=float(level_floor),
                     spread_quantile=None if spread_quantile is None else float(spread_quantile))


def calibrate(episodes_a: Sequence[EpisodeScores], episodes_b: Sequence[EpisodeScores],
              steps: int, alpha: float, patch_fraction: float = DEFAULT_PATCH_FRACTION,
              mask: np.ndarray | None = None, smooth_steps: int = 2,
              rho_floor_rel: float = 0.1, min_samples: int = 20,
              fused_channels: Sequence[str] = FUSED_CHANNELS,
              delta: float | None = None, level_floor: float = LEVEL_FLOOR,
              spread_quantile: float | None = SPREAD_QUANTILE) -> Thresholds:
    """Calibrate all rules on two disjoint sets of scored calibration episodes (a split).

    Per-step mean and std (modulation rho) of D_A, of each heatmap patch and of the joint
    deviation come from E_A, pooled over steps t - smooth_steps .. t + smooth_steps (wider
    where that window holds fewer than min_samples E_A frames: with 4 episodes in E_A on
    Meta-World this cut the CP-time+space band width from 17 to 5.3, see
    docs/benchmarks.md), interpolated over steps no frame aligned to, and floored at
    rho_floor_rel times the overall std (for patches: its RMS over patches), for the
    visual channel at level_floor times its mean there, and at the spread_quantile over
    the steps of the spreads measured (``_step_model``); each fused channel's scale is its
    own conformal band (``_scales``). The band widths are the calibration quantiles
    (``band_quantile``) of the E_B sup-over-time statistics: for CP-time the normalised
    score, for CP-time+space the k-th largest normalised deviation of the watched patches
    (k from patch_fraction), for cp_fused the largest scaled channel: the statistics the
    online rules threshold. The Gaussian baseline uses mean + z_(1-alpha) rho per step,
    the global one the (1 - alpha) quantile of the E_A frame scores.
    """
    alpha = check_alpha(alpha)
    check_calibration_size(len(episodes_b), alpha, delta)
    if len(episodes_a) < 1:
        raise CalibrationError('E_A is empty: at least one calibration episode must give the '
                               'per-step statistics')
    settings = _settings(list(episodes_a) + list(episodes_b), steps, alpha, patch_fraction,
                         mask, smooth_steps, rho_floor_rel, min_samples, fused_channels,
                         level_floor, spread_quantile)
    fitted = _fit(list(episodes_a), None, settings)
    return _with_bands(fitted, [_band_statistics(fitted, e) for e in episodes_b], delta)


def _fold_labels(folds: Sequence[int], n_episodes: int, alpha: float,
                 delta: float | None) -> list[int]:
    """The fold labels of a cross-fitted calibration of ``n_episodes``, sorted, or
    CalibrationError: one label per episode, at least two folds, enough episodes."""
    if len(folds) != n_episodes:
        raise CalibrationError(f'got {len(folds)} fold labels for {n_episodes} episodes')
    labels = sorted(set(folds))
    if len(labels) < 2:
        raise CalibrationError('cross-fitting needs at least two folds')
    check_calibration_size(n_episodes, alpha, delta)
    return labels


def _split(folds: Sequence[int], label: int) -> tuple[list[int], list[int]]:
    """The episodes of fold ``label`` and those of the other folds (indices)."""
    return ([i for i, f in enumerate(folds) if f == label],
            [i for i, f in enumerate(folds) if f != label])


def calibrate_cross_fitted(episodes: Sequence[EpisodeScores], folds: Sequence[int],
                           steps: int, alpha: float,
                           patch_fraction: float = DEFAULT_PATCH_FRACTION,
                           mask: np.ndarray | None = None, smooth_steps: int = 2,
                           rho_floor_rel: float = 0.1, min_samples: int = 20,
                           fused_channels: Sequence[str] = FUSED_CHANNELS,
                           delta: float | None = None,
                           level_floor: float = LEVEL_FLOOR,
                           spread_quantile: float | None = SPREAD_QUANTILE) -> Thresholds:
    """Calibrate all rules on every demonstration, each scored out of fold.

    ``episodes``: every demonstration scored against the memory built without its fold
    (``folds[i]`` is episode i's fold). The statistic of each episode is computed with
    per-step models and scales fitted on the other folds only (``_fit``), so no episode's
    statistic was fitted on it; the band widths are the calibration quantiles of those N
    out-of-fold sups, and the models that ship are fitted on all N episodes. See
    docs/guarantee.md for what this guarantees (and docs/method.md, step 11).
    """
    alpha = check_alpha(alpha)
    episodes = list(episodes)
    labels = _fold_labels(folds, len(episodes), alpha, delta)
    settings = _settings(episodes, steps, alpha, patch_fraction, mask, smooth_steps,
                         rho_floor_rel, min_samples, fused_channels, level_floor,
                         spread_quantile)
    statistics: dict[int, tuple[float, np.ndarray, float]] = {}
    for label in labels:
        inside, outside = _split(folds, label)
        fitted = _fit([episodes[i] for i in outside], [folds[i] for i in outside], settings)
        for i in inside:
            statistics[i] = _band_statistics(fitted, episodes[i])
    final = _fit(episodes, list(folds),
                 replace(settings, scale_from_top=scale_from_top(folds, alpha)))
    final = _with_bands(final, [statistics[i] for i in range(len(episodes))], delta)
    return replace(final, folds=len(labels))


def calibrate_on_runs(thresholds: Thresholds, runs: Sequence[EpisodeScores],
                      alpha: float | None = None, delta: float | None = None) -> Thresholds:
    """The thresholds with every band recalibrated on successful runs of the deployed policy.

    ``thresholds``: those of a memory (its per-step models and channel scales, fitted on
    the demonstrations alone); ``runs``: successful runs of the policy, each scored against
    that memory exactly as the node scores frames. The models and scales are kept, so
    nothing the statistics depend on was fitted on a run, and each band is the
    calibration quantile (``band_quantile``) of the runs' episode sups: split conformal
    prediction with the runs as the calibration set. For a new run of the same policy,
    exchangeable with them, a rule alarms with probability at most ``alpha`` (exact,
    marginal) or, with ``delta``, the false-alarm rate is at most alpha with probability
    1 - delta over the draw of the runs (docs/guarantee.md). No band is set below the
    demonstrations' band at the same alpha and delta (their out-of-fold statistics are
    kept): an episode like the demonstrations keeps its guarantee too. ``alpha`` defaults
    to the memory's; the Gaussian and global-quantile baselines keep their values.
    """
    alpha = thresholds.alpha if alpha is None else check_alpha(alpha)
    runs = list(runs)
    check_calibration_size(len(runs), alpha, delta, runs=True)
    _check_episodes(runs, thresholds.steps)
    if thresholds.band_source == 'runs':  # recalibrated again: the demonstrations' stay
        demos = (thresholds.demo_time_stats, thresholds.demo_space_stats,
                 thresholds.demo_fused_stats)
    else:
        demos = (thresholds.time_stats_b, thresholds.space_stats_b, thresholds.fused_stats_b)
    fitted = replace(thresholds, alpha=alpha)
    banded = _with_bands(fitted, [_band_statistics(fitted, run) for run in runs], delta)
    from_demos = _with_bands(fitted, list(zip(*demos)), delta)
    if not math.isfinite(from_demos.h_fused):
        raise CalibrationError(
            f'the memory\'s {len(demos[2])} demonstrations are too few for alpha={alpha:g}'
            f'{"" if delta is None else f" with delta={delta:g}"}: its band would be '
            'infinite; use the alpha (and delta) the memory was built with, or rebuild it '
            'with more demonstrations')
    return replace(banded, band_source='runs',
                   h_time=max(banded.h_time, from_demos.h_time),
                   h_space=max(banded.h_space, from_demos.h_space),
                   h_fused=max(banded.h_fused, from_demos.h_fused),
                   demo_time_stats=demos[0], demo_space_stats=demos[1],
                   demo_fused_stats=demos[2])


def calibrate_cameras_cross_fitted(episodes: Sequence[Mapping[str, EpisodeScores]],
                                   folds: Sequence[int], steps: int, alpha: float,
                                   patch_fraction: float = DEFAULT_PATCH_FRACTION,
                                   masks: Mapping[str, np.ndarray] | None = None,
                                   delta: float | None = None,
                                   **options: Any) -> RobotThresholds:
    """The robot's thresholds over its cameras, on every demonstration scored out of fold
    (docs/method.md, steps 11 and 14).

    ``episodes``: each demonstration's scores per camera (camera -> EpisodeScores, the same
    cameras in the same order for all), scored against the memory built without its fold
    (``folds[i]``). Each camera's thresholds are those calibrate_cross_fitted gives its
    scores (its per-step models, channel scales and the bands of its own rules); the
    robot's fused rule takes every camera's channels with the joint and regress ones, each
    scaled by its own cross-fitted band, and its ONE band is the calibration quantile of the
    N out-of-fold episode sups of that statistic, each computed with models and scales
    fitted on the other folds only. ``masks``: a camera's patch mask, by name (default: all
    patches watched). ``options``: calibrate_cross_fitted's (smooth_steps, rho_floor_rel,
    min_samples, fused_channels, level_floor, spread_quantile). A memory of one camera gets
    exactly that camera's thresholds (RobotThresholds.of_one_camera).
    """
    alpha = check_alpha(alpha)
    episodes = list(episodes)
    names = camera_names_of(episodes)
    labels = _fold_labels(folds, len(episodes), alpha, delta)
    unknown = sorted(set(masks or {}) - set(names))
    if unknown:
        raise CalibrationError(f'masks of cameras {unknown} the episodes do not have')
    settings = {name: _settings([e[name] for e in episodes], steps, alpha, patch_fraction,
                                (masks or {}).get(name), **_options(options))
                for name in names}
    statistics: dict[int, tuple[dict[str, tuple[float, np.ndarray, float]], float]] = {}
    for label in labels:
        inside, outside = _split(folds, label)
        fitted = _fit_cameras([episodes[i] for i in outside], [folds[i] for i in outside],
                              settings)
        for i in inside:
            statistics[i] = ({name: _band_statistics(fitted.cameras[name], episodes[i][name])
                              for name in names},
                             float(fitted.fused_statistic(episodes[i]).max()))
    from_top = scale_from_top(folds, alpha)
    final = _fit_cameras(episodes, list(folds),
                         {name: replace(camera, scale_from_top=from_top)
                          for name, camera in settings.items()})
    cameras = {name: replace(_with_bands(final.cameras[name],
                                         [statistics[i][0][name] for i in range(len(episodes))],
                                         delta), folds=len(labels))
               for name in names}
    fused = np.array([statistics[i][1] for i in range(len(episodes))])
    robot = replace(final, cameras=cameras, h_fused=band_quantile(fused, alpha, delta),
                    fused_stats_b=fused)
    return robot if robot.several else RobotThresholds.of_one_camera(names[0],
                                                                     robot.as_one_camera())


def _options(options: Mapping[str, Any]) -> dict[str, Any]:
    """calibrate_cross_fitted's keyword defaults, overridden by ``options``."""
    known = {'smooth_steps': 2, 'rho_floor_rel': 0.1, 'min_samples': 20,
             'fused_channels': FUSED_CHANNELS, 'level_floor': LEVEL_FLOOR,
             'spread_quantile': SPREAD_QUANTILE}
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise CalibrationError(f'unknown calibration options {unknown}')
    return {**known, **options}


def calibrate_cameras_on_runs(thresholds: RobotThresholds,
                              runs: Sequence[Mapping[str, EpisodeScores]],
                              alpha: float | None = None,
                              delta: float | None = None) -> RobotThresholds:
    """The robot's thresholds with every band recalibrated on successful runs of the
    deployed policy (calibrate_on_runs, per camera for its own rules and once for the
    robot's fused rule): each run scored per camera (camera -> EpisodeScores) against the
    memory as the node scores frame sets; the models and scales stay the demonstrations',
    the fused band is the calibration quantile of the runs' fused sups, never below the
    demonstrations' (docs/guarantee.md)."""
    alpha = thresholds.alpha if alpha is None else check_alpha(alpha)
    runs = list(runs)
    check_calibration_size(len(runs), alpha, delta, runs=True)
    names = camera_names_of(runs)
    if names != thresholds.names:
        raise CalibrationError(f'runs of the cameras {list(names)}; the memory has '
                               f'{", ".join(thresholds.names)}')
    cameras = {name: calibrate_on_runs(t, [run[name] for run in runs], alpha, delta)
               for name, t in thresholds.cameras.items()}
    demos = (thresholds.demo_fused_stats if thresholds.band_source == 'runs'
             else thresholds.fused_stats_b)
    fitted = replace(thresholds, cameras=cameras)
    stats = np.array([float(fitted.fused_statistic(run).max()) for run in runs])
    from_demos = band_quantile(demos, alpha, delta)
    if not math.isfinite(from_demos):
        raise CalibrationError(
            f'the memory\'s {len(demos)} demonstrations are too few for alpha={alpha:g}'
            f'{"" if delta is None else f" with delta={delta:g}"}: its band would be '
            'infinite; use the alpha (and delta) the memory was built with, or rebuild it '
            'with more demonstrations')
    robot = replace(fitted, band_source='runs',
                    h_fused=max(band_quantile(stats, alpha, delta), from_demos),
                    fused_stats_b=stats, demo_fused_stats=demos)
    return robot if robot.several else RobotThresholds.of_one_camera(names[0],
                                                                     robot.as_one_camera())
