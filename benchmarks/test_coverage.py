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
    """The robot's one band against a monitor per camera (either alarms), with independent
    noise per camera: one camera is one camera either way; with three, the monitors per
    camera alarm far more often, the robot's band within the cross-fitted bound (2 alpha at
    worst: docs/guarantee.md)."""
    from benchmarks.coverage import cameras_coverage_study, format_cameras_table
    rows = {r['cameras']: r for r in cameras_coverage_study(0.1, (1, 3), n_trials=20, seed=2)}
    one, three = rows[1], rows[3]
    assert one['false_alarm_rate'] == one['per_camera_rate']
    assert one['false_alarm_rate'] <= 0.1 + 3 * one['false_alarm_stderr']
    assert three['false_alarm_rate'] <= 0.2
    assert three['per_camera_rate'] > three['false_alarm_rate'] + 0.05
    assert format_cameras_table(list(rows.values())).count('\n') == 3
