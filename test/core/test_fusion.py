"""One fused statistic and one band for the robot over its cameras (docs/method.md, step
14): at most alpha of the nominal episodes alarm for the robot, not per camera."""

from dataclasses import asdict

import numpy as np
import pytest

from fidel_ros.core.detection.calibration import (calibrate_cameras_cross_fitted,
                                                  calibrate_cameras_on_runs,
                                                  calibrate_cross_fitted)
from fidel_ros.core.detection.conformal import EpisodeScores, ScoreError
from fidel_ros.core.detection.threshold_state import (calibration_from_state,
                                                      calibration_to_state)

STEPS, FRAMES, PATCHES = 12, 30, 16
ALPHA = 0.1
CAMERAS = ('fixed', 'wrist')


def _episode(rng: np.random.Generator, name: str, cameras=CAMERAS, shift: float = 0.0
             ) -> dict[str, EpisodeScores]:
    """One nominal episode seen by each camera: the robot's joint deviation and alignment
    shared, each camera's visual, patch and place deviations of its own noise (``shift``
    raises the first camera's visual level, as a failure only it sees would)."""
    steps = np.minimum(np.arange(FRAMES) * STEPS // FRAMES, STEPS - 1)
    joints = np.ones(FRAMES)  # the arm exactly as demonstrated: the cameras' channels lead
    regress = np.zeros(FRAMES)
    out = {}
    for i, camera in enumerate(cameras):
        level = 1.0 + 0.3 * np.sin(steps / 3.0)
        scores = level + 0.1 * rng.standard_normal(FRAMES) + (shift if i == 0 else 0.0)
        heatmaps = (1.0 + 0.2 * rng.standard_normal((FRAMES, PATCHES))).astype(np.float32)
        place = 2.0 + 0.2 * rng.standard_normal(FRAMES)
        out[camera] = EpisodeScores(scores, steps, heatmaps, name, joint_scores=joints,
                                    regress=regress, place_scores=place)
    return out


def _episodes(n: int, seed: int, cameras=CAMERAS) -> list[dict[str, EpisodeScores]]:
    rng = np.random.default_rng(seed)
    return [_episode(rng, f'e{seed}_{i}', cameras) for i in range(n)]


@pytest.fixture(scope='module')
def robot():
    demos = _episodes(60, 1)
    return calibrate_cameras_cross_fitted(demos, [i % 10 for i in range(60)], STEPS, ALPHA)


def test_one_band_for_the_robot_above_each_cameras_own(robot):
    assert robot.names == CAMERAS and robot.several
    assert sorted(robot.fused_scales) == ['fixed/place', 'fixed/time', 'joint', 'regress',
                                          'wrist/place', 'wrist/time']
    # Each channel on its own scale: a camera's in the robot's rule as in its own.
    for camera in CAMERAS:
        own = robot.camera(camera).fused_scales
        assert robot.fused_scales[f'{camera}/time'] == own['time']
        assert robot.fused_scales['joint'] == own['joint']
    # The largest of more channels of independent noise: each demonstration's out-of-fold
    # sup is at least each camera's own (often above it), and so is the band.
    assert len(robot.fused_stats_b) == 60
    for camera in CAMERAS:
        own = robot.camera(camera)
        assert (robot.fused_stats_b >= own.fused_stats_b).all()
        assert (robot.fused_stats_b > own.fused_stats_b).mean() > 0.3
        assert robot.h_fused >= own.h_fused
    assert robot.h_fused > min(robot.camera(c).h_fused for c in CAMERAS)


def test_nominal_episodes_alarm_at_most_alpha_for_the_robot_not_per_camera(robot):
    tests = _episodes(600, 2)
    robot_alarms = np.array([robot.decide_episode(e).alarm('cp_fused') for e in tests])
    # Two monitors, each with its own camera's band: either alarms.
    either = np.array([any(robot.camera(c).decide_episode(e[c]).alarm('cp_fused')
                           for c in CAMERAS) for e in tests])
    assert robot_alarms.mean() <= ALPHA + 0.05
    assert either.mean() > robot_alarms.mean() + 0.04
    # The fused statistic is every camera's: a deviation one camera alone sees alarms.
    rng = np.random.default_rng(3)
    seen_by_fixed = _episode(rng, 'drop', shift=3.0)
    assert robot.decide_episode(seen_by_fixed).alarm('cp_fused')


def test_decide_rule_on_a_frame_set_is_the_episode_decision(robot):
    """The pipeline's path (one frame set) and calibration's (whole episodes) agree."""
    from fidel_ros.core.detection.scoring import CameraScore, FrameScore
    episode = _episodes(1, 4)[0]
    every = robot.decide_episode(episode)
    for k in range(FRAMES):
        first = episode['fixed']
        frame = FrameScore(
            memory_step=int(first.memory_step[k]), progress=0.0,
            joint_score=float(first.joint_scores[k]), n_steps_evaluated=1,
            regress=float(first.regress[k]),
            cameras=tuple(CameraScore(float(episode[c].scores[k]), episode[c].heatmaps[k],
                                      np.zeros(STEPS), float(episode[c].place_scores[k]))
                          for c in CAMERAS))
        decision = robot.decide_rule('cp_fused', frame)
        assert decision.statistic == pytest.approx(every.fused_statistic[k])
        assert decision.threshold == robot.h_fused
        assert decision.flag == bool(every.cp_fused[k])


def test_one_camera_is_calibrated_exactly_as_before():
    demos = _episodes(20, 5, cameras=('camera',))
    folds = [i % 5 for i in range(20)]
    robot = calibrate_cameras_cross_fitted(demos, folds, STEPS, ALPHA)
    alone = calibrate_cross_fitted([d['camera'] for d in demos], folds, STEPS, ALPHA)
    assert not robot.several and robot.fused_scales == alone.fused_scales
    assert robot.h_fused == alone.h_fused
    got, want = asdict(robot.as_one_camera()), asdict(alone)
    for key, value in want.items():
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(got[key], value, err_msg=key)
        else:
            assert got[key] == value, key
    # Saved as every memory of one camera was.
    tensors, meta = calibration_to_state(robot)
    assert 'cameras' not in meta and not any(k.startswith('camera.') for k in tensors)


def test_the_robots_calibration_round_trips_and_names_its_cameras(robot):
    tensors, meta = calibration_to_state(robot)
    assert [c['name'] for c in meta['cameras']] == list(CAMERAS)
    back, without = calibration_from_state(tensors, meta, CAMERAS)
    assert without is None and back.names == CAMERAS and back.h_fused == robot.h_fused
    assert back.fused_scales == robot.fused_scales
    np.testing.assert_array_equal(back.fused_stats_b, robot.fused_stats_b)
    from fidel_ros.core.detection.conformal import CalibrationError
    with pytest.raises(CalibrationError, match=r"cameras \['fixed', 'wrist'\] for the "
                                               r"memory's \['fixed', 'side'\]"):
        calibration_from_state(tensors, meta, ('fixed', 'side'))


def test_runs_recalibrate_the_one_band_never_below_the_demonstrations(robot):
    from fidel_ros.core.detection.conformal import band_quantile
    rng = np.random.default_rng(6)
    calm = [_episode(rng, f'run{i}') for i in range(12)]
    again = calibrate_cameras_on_runs(robot, calm, ALPHA)
    assert again.band_source == 'runs' and again.h_fused == max(
        band_quantile(again.fused_stats_b, ALPHA), robot.h_fused)
    np.testing.assert_array_equal(again.demo_fused_stats, robot.fused_stats_b)
    assert again.fused_scales == robot.fused_scales  # the demonstrations' scales stay
    slow = [_episode(rng, f'slow{i}', shift=0.4) for i in range(12)]
    wider = calibrate_cameras_on_runs(robot, slow, ALPHA)
    assert wider.h_fused > robot.h_fused and len(wider.fused_stats_b) == 12
    with pytest.raises(ScoreError, match='other frames or aligned steps'):
        broken = _episode(rng, 'broken')
        broken['wrist'].memory_step[3] += 1
        calibrate_cameras_on_runs(robot, [broken] + calm[:11], ALPHA)


def test_one_cameras_scores_are_refused_by_a_robot_of_two(robot):
    episode = _episodes(1, 7)[0]
    with pytest.raises(ScoreError, match="scores of one camera; the thresholds are of fixed, "
                                         "wrist: give each camera's, by name"):
        robot.decide_episode(episode['fixed'])
    with pytest.raises(ScoreError, match=r"scores of the cameras \['wrist', 'fixed'\]"):
        robot.decide_episode({'wrist': episode['wrist'], 'fixed': episode['fixed']})
