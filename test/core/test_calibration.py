"""Cross-fitted calibration: out-of-fold statistics, cross-fitted scales, both guarantees."""

from dataclasses import replace

import numpy as np
import pytest

from fidel_ros.core.detection import calibration
from fidel_ros.core.detection.calibration import (calibrate, calibrate_cross_fitted,
                                                  calibrate_on_runs)
from fidel_ros.core.detection.conformal import band_quantile, CalibrationError
from fidel_ros.core.detection.threshold_state import calibration_from_state, calibration_to_state
from fidel_ros.sim.scores import make_task, sample_episode


@pytest.fixture(scope='module')
def task():
    return make_task(21)


def _episodes(task, n, seed):
    rng = np.random.default_rng(seed)
    return [sample_episode(task, rng, name=f'demo{i}') for i in range(n)]


def test_each_statistic_comes_from_models_fitted_without_its_fold(task):
    episodes = _episodes(task, 30, 1)
    folds = [i % 5 for i in range(30)]
    thresholds = calibrate_cross_fitted(episodes, folds, task.steps, 0.1)
    settings = calibration._settings(episodes, task.steps, 0.1, 0.05, None, 2, 0.1, 20,
                                     calibration.FUSED_CHANNELS)
    for fold in range(5):
        inside = [i for i in range(30) if folds[i] == fold]
        outside = [i for i in range(30) if folds[i] != fold]
        fitted = calibration._fit([episodes[i] for i in outside],
                                  [folds[i] for i in outside], settings)
        for i in inside:
            time_sup, space_sups, fused_sup = calibration._band_statistics(fitted, episodes[i])
            assert thresholds.fused_stats_b[i] == pytest.approx(fused_sup)
            assert thresholds.time_stats_b[i] == pytest.approx(time_sup)
            np.testing.assert_allclose(thresholds.space_stats_b[i], space_sups)
    assert thresholds.h_fused == band_quantile(thresholds.fused_stats_b, 0.1)
    assert (thresholds.n_a, thresholds.n_b, thresholds.folds) == (30, 30, 5)
    # What ships is fitted on all of them, its scales as far out as the folds' (2nd largest).
    every = calibration._fit(episodes, folds, replace(settings, scale_from_top=2))
    np.testing.assert_allclose(thresholds.time_mean, every.time_mean)
    assert thresholds.fused_scales == every.fused_scales


def test_the_memory_scales_lie_as_far_out_as_the_folds_scales(task):
    """Each fold's channel scales are the calibration rank of its other folds' sups (26 of
    27 at alpha 0.1: the 2nd largest); the memory's are the 2nd largest of all 30 sups, not
    their calibration rank (28 of 30, the 3rd largest): smaller scales than the folds'
    would make the memory's statistic on a new episode larger than the out-of-fold ones its
    band is the quantile of, and alarm more often than alpha."""
    episodes = _episodes(task, 30, 3)
    folds = [i % 10 for i in range(30)]
    assert calibration.scale_from_top(folds, 0.1) == 2
    assert calibration.scale_from_top([i % 10 for i in range(40)], 0.1) == 3  # 36 others
    assert calibration.scale_from_top([i % 2 for i in range(6)], 0.1) is None  # too few
    settings = calibration._settings(episodes, task.steps, 0.1, 0.05, None, 2, 0.1, 20,
                                     calibration.FUSED_CHANNELS)
    sups = calibration._sups(episodes, folds, settings,
                             calibration._step_models(episodes, settings))
    values = np.sort([s['time'] for s in sups])
    shipped = calibrate_cross_fitted(episodes, folds, task.steps, 0.1)
    assert shipped.fused_scales['time'] == max(values[-2], calibration.FUSED_SCALE_FLOORS['time'])
    assert band_quantile(values[:27], 0.1) == values[25]  # a fold's: the 2nd largest of 27


def test_scales_are_not_fitted_on_the_episodes_of_the_per_step_models(task):
    """A per-step model fitted on few frames per step fits its own episodes too tightly:
    scaled in sample, its channel looks smaller than it is on new episodes."""
    episodes = _episodes(task, 24, 2)
    folds = [i % 6 for i in range(24)]
    settings = calibration._settings(episodes, task.steps, 0.1, 0.05, None, 0, 0.0, 1,
                                     calibration.FUSED_CHANNELS, level_floor=0.0)
    in_sample = calibration._fit(episodes, None, settings).fused_scales
    cross_fitted = calibration._fit(episodes, folds, settings).fused_scales
    assert cross_fitted['time'] > in_sample['time']
    assert cross_fitted['joint'] > in_sample['joint']


def test_cross_fitted_false_alarms_within_alpha(task):
    """Over calibration draws the held-out false-alarm rate stays at alpha (synthetic
    nominal episodes; benchmarks/coverage.py measures it at scale)."""
    rng = np.random.default_rng(3)
    rates = []
    for _ in range(12):
        calib = [sample_episode(task, rng) for _ in range(30)]
        thresholds = calibrate_cross_fitted(calib, [i % 10 for i in range(30)], task.steps,
                                            0.2)
        nominal = [sample_episode(task, rng) for _ in range(40)]
        rates.append(np.mean([thresholds.decide_episode(e).alarm('cp_fused')
                              for e in nominal]))
    assert np.mean(rates) <= 0.2 + 0.06


def test_training_conditional_band_is_higher_and_needs_more_episodes(task):
    episodes = _episodes(task, 30, 4)
    folds = [i % 10 for i in range(30)]
    marginal = calibrate_cross_fitted(episodes, folds, task.steps, 0.1)
    conditional = calibrate_cross_fitted(episodes, folds, task.steps, 0.1, delta=0.1)
    assert conditional.delta == 0.1 and marginal.delta is None
    assert conditional.h_fused >= marginal.h_fused
    np.testing.assert_array_equal(conditional.fused_stats_b, marginal.fused_stats_b)
    with pytest.raises(CalibrationError, match='delta=0.1 needs at least 22'):
        calibrate_cross_fitted(episodes[:20], folds[:20], task.steps, 0.1, delta=0.1)


def test_refusals(task):
    episodes = _episodes(task, 10, 5)
    with pytest.raises(CalibrationError, match='needs at least 9'):
        calibrate_cross_fitted(episodes[:8], [i % 4 for i in range(8)], task.steps, 0.1)
    with pytest.raises(CalibrationError, match='two folds'):
        calibrate_cross_fitted(episodes, [0] * 10, task.steps, 0.1)
    with pytest.raises(CalibrationError, match='9 fold labels for 10'):
        calibrate_cross_fitted(episodes, [0, 1] * 4 + [0], task.steps, 0.1)
    with pytest.raises(CalibrationError, match='E_A is empty'):
        calibrate([], episodes, task.steps, 0.1)


def _policy_run(task, rng):
    """A successful run of a policy unlike the demonstrations (another pace, another path):
    its joints deviate more and its frames cost more at every phase."""
    run = sample_episode(task, rng)
    run.joint_scores = run.joint_scores * 1.8
    run.scores = run.scores * 1.15
    return run


def test_calibrate_on_runs_keeps_the_models_and_takes_each_band_from_the_runs(task):
    rng = np.random.default_rng(8)
    demos = [sample_episode(task, rng) for _ in range(30)]
    thresholds = calibrate_cross_fitted(demos, [i % 10 for i in range(30)], task.steps, 0.1)
    runs = [_policy_run(task, rng) for _ in range(12)]
    recalibrated = calibrate_on_runs(thresholds, runs)
    for name in ('time_mean', 'time_rho', 'space_mean', 'joint_mean', 'joint_rho',
                 'place_mean', 'gaussian_upper'):
        np.testing.assert_array_equal(getattr(recalibrated, name), getattr(thresholds, name))
    assert recalibrated.fused_scales == thresholds.fused_scales
    sups = [thresholds.decide_episode(run).fused_statistic.max() for run in runs]
    assert band_quantile(sups, 0.1) == max(sups) > thresholds.h_fused  # rank 12 of 12
    assert recalibrated.h_fused == max(sups)
    assert recalibrated.h_time == max(thresholds.h_time, band_quantile(
        [thresholds.decide_episode(run).time_statistic.max() for run in runs], 0.1))
    np.testing.assert_array_equal(recalibrated.demo_fused_stats, thresholds.fused_stats_b)
    assert (recalibrated.band_source, recalibrated.n_b, thresholds.band_source) == \
        ('runs', 12, 'demonstrations')
    saved = calibration_from_state(*calibration_to_state(recalibrated))[0].as_one_camera()
    assert saved.band_source == 'runs' and saved.h_fused == recalibrated.h_fused
    np.testing.assert_array_equal(saved.demo_space_stats, thresholds.space_stats_b)
    assert saved.with_patch_fraction(0.2).h_space == max(
        thresholds.with_patch_fraction(0.2).h_space,
        replace(recalibrated, demo_space_stats=np.zeros((0, 0))).with_patch_fraction(
            0.2).h_space)
    assert calibrate_on_runs(thresholds, runs, alpha=0.2).h_fused <= recalibrated.h_fused
    conditional = calibrate_on_runs(thresholds, runs + [_policy_run(task, rng)
                                                        for _ in range(10)], delta=0.1)
    assert conditional.delta == 0.1


def test_no_band_from_runs_is_below_the_demonstrations_band(task):
    """Runs of a steadier policy than the demonstrations would set a narrower band, under
    which episodes like the demonstrations alarm more than alpha: the band stays theirs."""
    rng = np.random.default_rng(11)
    demos = [sample_episode(task, rng) for _ in range(30)]
    thresholds = calibrate_cross_fitted(demos, [i % 10 for i in range(30)], task.steps, 0.1)
    steady = []
    for _ in range(12):
        run = sample_episode(task, rng)
        run.joint_scores = run.joint_scores * 0.3
        run.scores = thresholds.time_mean[run.memory_step] * 0.9
        steady.append(run)
    recalibrated = calibrate_on_runs(thresholds, steady)
    assert recalibrated.h_fused == thresholds.h_fused
    again = calibrate_on_runs(recalibrated, steady)  # recalibrated again: the same floor
    np.testing.assert_array_equal(again.demo_fused_stats, thresholds.fused_stats_b)
    assert again.h_fused == thresholds.h_fused
    with pytest.raises(CalibrationError, match='30 demonstrations are too few for alpha=0.02'):
        calibrate_on_runs(thresholds, steady * 5, alpha=0.02)


def test_too_few_runs_are_refused_with_the_number_needed(task):
    rng = np.random.default_rng(9)
    demos = [sample_episode(task, rng) for _ in range(20)]
    thresholds = calibrate_cross_fitted(demos, [i % 5 for i in range(20)], task.steps, 0.1)
    runs = [_policy_run(task, rng) for _ in range(8)]
    with pytest.raises(CalibrationError,
                       match='needs at least 9 successful runs of the policy; you gave 8; '
                             r'record more successful runs or use alpha >= 0\.112'):
        calibrate_on_runs(thresholds, runs)
    with pytest.raises(CalibrationError, match='delta=0.1 needs at least 22 successful runs'):
        calibrate_on_runs(thresholds, runs * 2, delta=0.1)


def test_runs_of_the_policy_hold_its_false_alarms_at_alpha_where_the_demonstrations_do_not(
        task):
    """A policy unlike its demonstrations alarms on most of its successful runs under the
    demonstrations' band; calibrated on 19 of its runs, fresh runs alarm at alpha."""
    rng = np.random.default_rng(10)
    under_demonstrations, under_runs = [], []
    for _ in range(12):
        demos = [sample_episode(task, rng) for _ in range(30)]
        thresholds = calibrate_cross_fitted(demos, [i % 10 for i in range(30)], task.steps,
                                            0.2)
        recalibrated = calibrate_on_runs(thresholds, [_policy_run(task, rng)
                                                      for _ in range(19)])
        fresh = [_policy_run(task, rng) for _ in range(30)]
        under_demonstrations.append(np.mean([thresholds.decide_episode(e).alarm('cp_fused')
                                             for e in fresh]))
        under_runs.append(np.mean([recalibrated.decide_episode(e).alarm('cp_fused')
                                   for e in fresh]))
    assert np.mean(under_demonstrations) > 0.5
    assert np.mean(under_runs) <= 0.2 + 0.06


def test_a_few_identical_outliers_of_one_channel_do_not_blind_the_others(task):
    """Three demonstrations whose gripper rests at its limit give one channel the same large
    value (issue 26: 3.826993 three times set the band; a wrong target then never
    alarmed): each channel's scale is its own conformal band, so those three cannot lift
    the fused band above the others' and a visual deviation still alarms."""
    def demos(outliers):
        rng = np.random.default_rng(12)
        episodes = [sample_episode(task, rng) for _ in range(30)]
        for e in episodes[:outliers]:
            e.joint_scores = e.joint_scores.copy()
            e.joint_scores[5] = 40.0
        return episodes

    folds = [i % 10 for i in range(30)]
    clean = calibrate_cross_fitted(demos(0), folds, task.steps, 0.1)
    resting = calibrate_cross_fitted(demos(3), folds, task.steps, 0.1)
    assert resting.h_fused <= 1.2 * clean.h_fused
    assert resting.fused_scales['time'] == clean.fused_scales['time']
    deviated = sample_episode(task, np.random.default_rng(13))
    deviated.scores = deviated.scores.copy()
    level = clean.time_mean[deviated.memory_step[10]]
    deviated.scores[10] = level + 3 * clean.fused_scales['time'] * clean.h_fused \
        * clean.time_rho[deviated.memory_step[10]]
    assert clean.decide_episode(deviated).alarm('cp_fused')
    assert resting.decide_episode(deviated).alarm('cp_fused')


def test_a_few_retrying_demonstrations_do_not_set_the_band(task):
    """Three of 30 demonstrations retry (the alignment goes back 23, 23 and 11 steps), one
    fold holding a 23 and the 11. Scaled by the calibration rank, that fold's regress scale
    is a small step back and its out-of-fold statistics many times 1: the band of every
    channel (issue 26, peg-insert-side: 23 / 6 and 11 / 6, a band of 1.83). Regress takes
    its largest sup, the other fold's retry, so the band stays the other channels'."""
    def demos(retries):
        episodes = _episodes(task, 30, 14)
        for e, steps_back in zip(episodes, retries):
            e.regress = np.zeros(len(e.scores))
            e.regress[len(e.scores) // 2] = steps_back
        return episodes

    folds = [0, 1, 0] + [i % 10 for i in range(27)]
    clean = calibrate_cross_fitted(demos([0.0, 0.0, 0.0]), folds, task.steps, 0.1)
    retrying = calibrate_cross_fitted(demos([23.0, 23.0, 11.0]), folds, task.steps, 0.1)
    assert retrying.fused_scales['regress'] == 23.0
    assert retrying.h_fused <= 1.05 * clean.h_fused
    assert np.sort(retrying.fused_stats_b)[-3:] == pytest.approx(
        np.sort(clean.fused_stats_b)[-3:], rel=0.05)
