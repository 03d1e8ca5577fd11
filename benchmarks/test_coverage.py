"""The coverage study: the conformal rules' false-alarm guarantee, measured on synthetic
episodes (fidel_ros.sim.scores), and what the per-frame baselines lack."""

import pytest

from benchmarks.coverage import coverage_study, format_table
from fidel_ros.core.choices import THRESHOLD_RULES


@pytest.fixture(scope='module')
def study() -> dict:
    rows = coverage_study([0.1, 0.2], THRESHOLD_RULES, n_trials=200, seed=3)
    return {(row['alpha'], row['rule']): row for row in rows}


@pytest.mark.parametrize('alpha', [0.1, 0.2])
@pytest.mark.parametrize('rule', ['cp_time', 'cp_space', 'cp_fused'])
def test_false_alarm_rate_within_alpha(study, alpha, rule):
    row = study[alpha, rule]
    # Held-out nominal episodes with any alarm, over fresh calibration draws per trial.
    assert row['false_alarm_rate'] <= alpha + 3 * row['false_alarm_stderr'] + 1e-9, row
    assert row['false_alarm_rate'] > alpha / 4, row


def test_baselines_have_no_episode_guarantee(study):
    # Per-frame rules fire on most nominal episodes: why the CP rules exist.
    assert study[0.1, 'global_quantile']['false_alarm_rate'] > 0.5
    assert study[0.1, 'gaussian']['false_alarm_rate'] > 0.5


def test_space_rule_detects_small_local_deviation_more_often(study):
    space = study[0.1, 'cp_space']['detection_rate']
    time = study[0.1, 'cp_time']['detection_rate']
    assert space >= 0.8
    assert space >= time + 0.15


def test_format_table_lists_every_row(study):
    table = format_table(list(study.values()))
    assert table.count('\n') == len(study) + 1
    assert '| 0.2 | cp_space |' in table


def test_one_band_for_the_robot_over_several_cameras():
    """The robot's one band against a monitor per camera, episodes of one pace seen by each
    camera with its own view and noise: one camera is one camera either way; with three,
    monitors per camera at alpha alarm far more often, and the robot's band stays near
    alpha where the union bound (alpha / 3 each) detects less."""
    from benchmarks.coverage import camera_coverage_study, format_camera_table
    rows = {r['cameras']: r
            for r in camera_coverage_study((1, 3), alpha=0.1, n_trials=15, seed=2,
                                           n_calib=30, n_test=20)}
    one, three = rows[1], rows[3]
    assert one['fused_false_alarm_rate'] == one['separate_false_alarm_rate']
    assert one['fused_false_alarm_rate'] <= 0.1 + 3 * one['fused_false_alarm_stderr']
    assert three['fused_false_alarm_rate'] <= 0.1 + 3 * three['fused_false_alarm_stderr']
    assert three['separate_false_alarm_rate'] > three['fused_false_alarm_rate'] + 0.04
    assert three['fused_detection_rate'] > three['bonferroni_detection_rate']
    assert format_camera_table(list(rows.values())).count('\n') == 3
