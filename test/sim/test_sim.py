"""fidel sim: Meta-World scenario generation (labels, bags, determinism, resume, anomalies)."""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

# mujoco chooses its GL backend on import; importorskip below imports it.
os.environ.setdefault('MUJOCO_GL', 'egl')
pytest.importorskip('metaworld', reason='fidel sim needs metaworld==3.1.1 (pip install .[sim])')
pytest.importorskip('mujoco', reason='fidel sim needs mujoco==3.3.0 (pip install .[sim])')

from fidel_ros.io.bags import list_topics, typestore  # noqa: E402
from fidel_ros.io.episodes import open_episode  # noqa: E402
from fidel_ros.io.bags import iter_raw_messages  # noqa: E402
from fidel_ros.io.labels import read_labels  # noqa: E402
from fidel_ros.sim.anomalies import ANOMALIES, make_anomaly  # noqa: E402
from fidel_ros.sim.generate import (LABEL_HEADER, START_NS, generate_scenarios,  # noqa: E402
                                    parse_kinds, parse_size)
from fidel_ros.sim.metaworld_scenes import MetaWorldScene, SimError  # noqa: E402
from fidel_ros.sim.rollout import rollout  # noqa: E402
from fidel_ros.tools.cli import build_parser, main  # noqa: E402

SIZE = 64
SETTINGS = dict(task='pick-place-v3', seed=3, size=SIZE, kinds='lighting,drop',
                max_steps=120, progress=False)


@pytest.fixture(scope='module')
def scenario(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp('sim') / 'out'
    summary = generate_scenarios(out, n_demos=2, n_tests=3, **SETTINGS)
    return out, summary


@pytest.fixture(scope='module')
def scene() -> MetaWorldScene:
    with MetaWorldScene('pick-place-v3', 32, 32) as s:
        yield s


def _frames(bag: Path) -> list[np.ndarray]:
    return [f.rgb for f in open_episode(bag)]


def test_layout_and_summary(scenario: tuple[Path, dict]) -> None:
    out, summary = scenario
    assert sorted(p.name for p in (out / 'demos').iterdir()) == ['demo_000', 'demo_001']
    assert sorted(p.name for p in (out / 'tests').iterdir()) == [
        'test_000_nominal', 'test_001_lighting', 'test_002_drop']
    on_disk = json.loads((out / 'scenarios.json').read_text())
    assert on_disk['seed'] == 3 and on_disk['task'] == 'pick-place-v3'
    assert on_disk['kinds'] == ['lighting', 'drop']
    assert 'puck' in on_disk['task_description']
    assert on_disk['episodes'] == summary['episodes']
    by_name = {e['name']: e for e in summary['episodes']}
    assert all(by_name[n]['success'] for n in ('demo_000', 'demo_001', 'test_000_nominal',
                                               'test_001_lighting'))
    # Demonstrations stop shortly after success, so their lengths follow the task.
    assert all(e['length'] <= 120 for e in summary['episodes'] if e['split'] == 'demos')
    assert summary['generated'] and not summary['reused']
    assert summary['timing']['frames_rendered'] == sum(e['length'] for e in summary['episodes'])


def test_labels(scenario: tuple[Path, dict]) -> None:
    out, summary = scenario
    with (out / 'labels.csv').open(newline='') as handle:
        rows = list(csv.reader(handle))
    assert tuple(rows[0]) == LABEL_HEADER
    labels = read_labels(out / 'labels.csv')
    tests = {e['name']: e for e in summary['episodes'] if e['split'] == 'tests'}
    assert set(labels) == set(tests)
    for name, episode in tests.items():
        lab = labels[name]
        n = len(open_episode(out / 'tests' / name))
        assert n == episode['length'] and np.array_equal(lab.frames, np.arange(n))
        onset = episode['onset']
        if episode['kind'] == 'nominal':
            assert onset == -1 and not lab.anomaly.any() and not lab.failure.any()
            continue
        assert 0 < onset < n
        assert not lab.anomaly[:onset].any() and lab.anomaly[onset:].all()
        expected = lab.anomaly if not episode['success'] else np.zeros(n, np.int8)
        np.testing.assert_array_equal(lab.failure, expected)
    assert not tests['test_001_lighting']['failure']
    # The expert cannot finish with the gripper forced open after the grasp.
    assert tests['test_002_drop']['failure'] and labels['test_002_drop'].failure.any()
    kinds = {r[0]: (r[4], r[5]) for r in rows[1:]}
    assert kinds['test_002_drop'] == ('drop', str(tests['test_002_drop']['onset']))


def test_bag_topics_and_stamps(scenario: tuple[Path, dict]) -> None:
    out, summary = scenario
    bag = out / 'tests' / 'test_001_lighting'
    topics = list_topics(bag)
    n = summary['episodes'][3]['length']
    assert topics == {'/camera/image_raw': ('sensor_msgs/msg/Image', n),
                      '/joint_states': ('sensor_msgs/msg/JointState', n)}
    frames = list(open_episode(bag))
    assert [f.stamp_ns - START_NS for f in frames[:3]] == [0, 50_000_000, 100_000_000]
    assert frames[0].rgb.shape == (SIZE, SIZE, 3) and frames[0].rgb.dtype == np.uint8
    assert frames[0].joints.shape == (9,) and frames[0].frame_id == 'camera'
    image = joint = None
    for topic, msgtype, _, raw in iter_raw_messages(bag):
        msg = typestore().deserialize_cdr(raw, msgtype)
        if topic == '/camera/image_raw' and image is None:
            image = msg
        if topic == '/joint_states' and joint is None:
            joint = msg
    assert image.encoding == 'rgb8' and (image.width, image.height) == (SIZE, SIZE)
    assert list(joint.name) == [f'right_j{i}' for i in range(7)] + ['r_close', 'l_close']
    # The lighting change is visible: later frames differ from the earlier ones' brightness.
    onset = summary['episodes'][3]['onset']
    before = np.mean([f.rgb.mean() for f in frames[max(0, onset - 3):onset]])
    after = np.mean([f.rgb.mean() for f in frames[onset:onset + 3]])
    assert abs(after - before) > 5.0


def test_same_seed_same_frames(scenario: tuple[Path, dict], tmp_path: Path) -> None:
    out, _ = scenario
    # Fewer demos: episodes must not depend on what was generated before them.
    again = generate_scenarios(tmp_path / 'again', n_demos=1, n_tests=3, **SETTINGS)
    assert [e['name'] for e in again['episodes']] == [
        'demo_000', 'test_000_nominal', 'test_001_lighting', 'test_002_drop']
    for split, name in [('demos', 'demo_000'), ('tests', 'test_001_lighting'),
                        ('tests', 'test_002_drop')]:
        a, b = _frames(out / split / name), _frames(tmp_path / 'again' / split / name)
        assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))
    assert (tmp_path / 'again' / 'labels.csv').read_bytes() == \
        (out / 'labels.csv').read_bytes()
    other = generate_scenarios(tmp_path / 'other', n_demos=1, n_tests=0,
                               **{**SETTINGS, 'seed': 4})
    assert not np.array_equal(_frames(out / 'demos' / 'demo_000')[0],
                              _frames(tmp_path / 'other' / 'demos' / 'demo_000')[0])
    assert other['episodes'][0]['env_seed'] != again['episodes'][0]['env_seed']


def test_resume(scenario: tuple[Path, dict], tmp_path: Path) -> None:
    out = tmp_path / 'copy'
    shutil.copytree(scenario[0], out)
    bag = out / 'tests' / 'test_000_nominal'
    expected = _frames(bag)
    stamp = (out / 'demos' / 'demo_000' / 'metadata.yaml').stat().st_mtime_ns
    # An interrupted episode: the bag is there but its metadata (written last) is not.
    (bag / 'metadata.yaml').unlink()
    summary = generate_scenarios(out, n_demos=2, n_tests=3, **SETTINGS)
    assert summary['generated'] == ['test_000_nominal']
    assert len(summary['reused']) == 4
    assert (out / 'demos' / 'demo_000' / 'metadata.yaml').stat().st_mtime_ns == stamp
    resumed = _frames(bag)
    assert all(np.array_equal(x, y) for x, y in zip(expected, resumed))
    assert (out / 'labels.csv').read_bytes() == (scenario[0] / 'labels.csv').read_bytes()
    with pytest.raises(SimError, match='other settings'):
        generate_scenarios(out, n_demos=2, n_tests=3, **{**SETTINGS, 'size': 48})


def test_a_folder_fidel_sim_did_not_write_is_refused(tmp_path: Path) -> None:
    """-o a folder of recordings named like the plan's (demos/demo_000, the toy generator's
    set) deleted them and overwrote labels.csv."""
    out = tmp_path / 'robot_data'
    (out / 'demos' / 'demo_000').mkdir(parents=True)
    (out / 'demos' / 'demo_000' / 'metadata.yaml').write_text('mine')
    (out / 'labels.csv').write_text('mine')
    with pytest.raises(SimError, match=r'demos/demo_000, labels.csv, not written by fidel sim'):
        generate_scenarios(out, n_demos=2, n_tests=0, **SETTINGS)
    assert (out / 'demos' / 'demo_000' / 'metadata.yaml').read_text() == 'mine'
    assert (out / 'labels.csv').read_text() == 'mine' and not (out / '.episodes').exists()


def test_anomaly_starts_at_onset(scene: MetaWorldScene) -> None:
    nominal = rollout(scene, 11, render=True, max_frames=120)
    assert nominal.succeeded
    for kind in ('distractor', 'lighting'):
        anomaly = make_anomaly(kind, np.random.default_rng(0))
        onset = anomaly.plan(nominal)
        trace = rollout(scene, 11, anomaly, render=True, max_frames=120)
        assert trace.succeeded and len(trace) == len(nominal)
        assert all(np.array_equal(a, b) for a, b in
                   zip(trace.frames[:onset], nominal.frames[:onset]))
        assert not np.array_equal(trace.frames[onset], nominal.frames[onset])
        np.testing.assert_array_equal(trace.joints, nominal.joints)
    # The scene is restored: the nominal run renders as before.
    assert np.array_equal(rollout(scene, 11, render=True, max_frames=5).frames[4],
                          nominal.frames[4])


def test_a_slower_camera_sees_every_kth_control_step(scene: MetaWorldScene) -> None:
    """steps_per_frame K: the expert acts at every control step, the frames show every
    K-th state (a 10 Hz camera on the 20 Hz control loop: the arm moves twice as far)."""
    every = rollout(scene, 4, render=False, max_frames=120)
    second = rollout(scene, 4, render=False, max_frames=120, steps_per_frame=2)
    assert every.succeeded and second.succeeded
    n = min(len(second), (len(every) + 1) // 2)
    np.testing.assert_array_equal(second.joints[:n], every.joints[::2][:n])
    assert abs(len(second) - (len(every) - 8) / 2 - 8) <= 1  # the 8-frame tail in frames
    with pytest.raises(ValueError, match='steps_per_frame'):
        rollout(scene, 4, render=False, steps_per_frame=0)


def test_failure_kinds_change_the_outcome(scene: MetaWorldScene) -> None:
    nominal = rollout(scene, 12, render=False, max_frames=120)
    assert nominal.succeeded and nominal.lift_frame is not None
    drop = make_anomaly('drop', np.random.default_rng(1))
    onset = drop.plan(nominal)
    assert nominal.lift_frame < onset < nominal.first_success
    trace = rollout(scene, 12, drop, render=False, max_frames=len(nominal) + 30)
    assert not trace.succeeded
    np.testing.assert_array_equal(trace.joints[:onset + 1], nominal.joints[:onset + 1])
    # Object back near the table, no longer carried.
    assert trace.obj_pos[-1, 2] < nominal.obj_pos[onset, 2]
    miss = make_anomaly('miss', np.random.default_rng(2))
    onset = miss.plan(nominal)
    assert onset < nominal.close_frame
    trace = rollout(scene, 12, miss, render=False, max_frames=len(nominal) + 30)
    assert not trace.succeeded
    assert trace.obj_pos[:, 2].max() < nominal.obj_pos[0, 2] + 0.02


def test_slow_is_nominal_but_longer(scene: MetaWorldScene) -> None:
    nominal = rollout(scene, 13, render=False, max_frames=120)
    slow = make_anomaly('slow', np.random.default_rng(0))
    assert slow.plan(nominal) == 0 and not slow.is_anomaly
    trace = rollout(scene, 13, slow, render=False, max_frames=300)
    assert trace.succeeded and len(trace) > 1.3 * len(nominal)


def test_bad_requests(tmp_path: Path) -> None:
    with pytest.raises(SimError, match='known kinds'):
        parse_kinds('drop,explode')
    assert parse_kinds('all') == tuple(ANOMALIES)
    assert parse_size('160x120') == (160, 120) and parse_size(64) == (64, 64)
    with pytest.raises(SimError, match='WxH'):
        parse_size('big')
    with pytest.raises(SimError, match='out of range'):
        parse_size(4)
    with pytest.raises(SimError, match='unknown Meta-World task'):
        MetaWorldScene('pick-place-v99')
    with pytest.raises(SimError, match='nothing to generate'):
        generate_scenarios(tmp_path / 'x', n_demos=0, n_tests=0, progress=False)
    with pytest.raises(SimError, match='lifts the object'):
        make_anomaly('drop', np.random.default_rng(0)).plan(_still_trace())


def test_put_back_refuses_a_task_whose_object_lifts_before_the_grasp() -> None:
    from fidel_ros.sim.trace import Trace
    n = 20  # the object rises at frame 5 (hammer: the head lifts as the hand closes), the
    grab = np.where(np.arange(n) >= 8, 1.0, -1.0)  # fingers are commanded shut at frame 8
    obj = np.zeros((n, 3))
    obj[5:, 2] = 0.1
    lifted = Trace(seed=0, obj_pos=obj, hand_pos=np.zeros((n, 3)), goal_pos=np.ones(3),
                   grab=grab, success=np.arange(n) >= 15, joints=np.zeros((n, 9)))
    with pytest.raises(SimError, match=r'lifts \(frame 5\) before the fingers close \(frame 8\)'):
        make_anomaly('put_back', np.random.default_rng(0)).plan(lifted)


def _still_trace():  # a run in which nothing is ever lifted
    from fidel_ros.sim.trace import Trace
    n = 20
    return Trace(seed=0, obj_pos=np.zeros((n, 3)), hand_pos=np.zeros((n, 3)),
                 goal_pos=np.ones(3), grab=np.full(n, -1.0), success=np.zeros(n, bool),
                 joints=np.zeros((n, 9)))


def test_cli(capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    assert main(['sim', '--list-kinds']) == 0
    listed = capsys.readouterr().out
    assert all(kind in listed for kind in ('distractor', 'lighting', 'drop', 'miss'))
    assert main(['sim', '-o', str(tmp_path / 'o'), '--kinds', 'nope', '--no-progress']) == 2
    assert 'unknown anomaly kind' in capsys.readouterr().err
    defaults = build_parser().parse_args(['sim'])
    assert (defaults.demos, defaults.tests, defaults.max_steps) == (10, 8, 150)
    assert defaults.time_cap == 2.0 and defaults.kinds == 'distractor,lighting,drop,miss'


def test_new_kind_in_a_few_lines(scene: MetaWorldScene) -> None:
    from fidel_ros.sim.anomalies import Anomaly, register

    class Vanish(Anomaly):
        kind = 'test-vanish'

        def plan(self, nominal):
            return self._between(5, 10)

        def begin(self, scene):
            scene.model.geom_rgba[scene.model.geom('objGeom').id, 3] = 0.0

    register(Vanish)
    try:
        with pytest.raises(ValueError, match='registered twice'):
            register(Vanish)
        nominal = rollout(scene, 14, render=True, max_frames=20)
        anomaly = make_anomaly('test-vanish', np.random.default_rng(0))
        onset = anomaly.plan(nominal)
        trace = rollout(scene, 14, anomaly, render=True, max_frames=20)
        assert np.array_equal(trace.frames[onset - 1], nominal.frames[onset - 1])
        assert not np.array_equal(trace.frames[onset], nominal.frames[onset])
        np.testing.assert_array_equal(trace.joints, nominal.joints)
        assert 'test-vanish' in parse_kinds('drop,test-vanish')
    finally:
        ANOMALIES.pop('test-vanish', None)


NEW_FAILURES = ('knocked', 'wrong_target', 'put_back')
NEW_BENIGN = ('passerby', 'shake')


@pytest.fixture(scope='module')
def new_kinds(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp('sim_new') / 'out'
    summary = generate_scenarios(out, n_demos=0, n_tests=6, task='pick-place-v3', seed=5,
                                 size=32, kinds=NEW_FAILURES + NEW_BENIGN, max_steps=120,
                                 progress=False)
    return out, summary


def test_new_kinds_labels_and_outcomes(new_kinds: tuple[Path, dict]) -> None:
    out, summary = new_kinds
    labels = read_labels(out / 'labels.csv')
    episodes = {e['kind']: e for e in summary['episodes']}
    assert set(episodes) == {'nominal', *NEW_FAILURES, *NEW_BENIGN}
    for kind, e in episodes.items():
        lab = labels[e['name']]
        n = e['length']
        assert len(open_episode(out / 'tests' / e['name'])) == n == len(lab.frames)
        if kind == 'nominal':
            continue
        onset = e['onset']
        assert 0 < onset < n and lab.anomaly[onset] and not lab.anomaly[:onset].any()
        assert lab.anomaly.sum() == e['anomaly_frames']
        if kind in NEW_FAILURES:
            # Failed tasks run to the cap (2x the nominal run) and are failures from the
            # onset to the end.
            assert not e['success'] and e['failure'] and e['first_success'] is None
            assert n == math.ceil(2.0 * e['nominal_length'])
            assert lab.anomaly[onset:].all()
            np.testing.assert_array_equal(lab.failure, np.arange(n) >= onset)
        else:
            # Benign, and over before the episode ends (it ends as the nominal run does).
            assert e['success'] and not e['failure'] and not lab.failure.any()
            assert n == e['nominal_length']
            last = int(np.flatnonzero(lab.anomaly)[-1])
            assert last < n - 1
            # A shake is one span; a passer-by may be hidden behind the arm for a while.
            assert lab.anomaly[onset:last + 1].all() or kind == 'passerby'
    rows = list(csv.reader((out / 'labels.csv').open(newline='')))
    assert tuple(rows[0]) == LABEL_HEADER
    assert {r[4] for r in rows[1:]} == {'nominal', *NEW_FAILURES, *NEW_BENIGN}


def test_failure_kinds_end_as_described(scene: MetaWorldScene) -> None:
    nominal = rollout(scene, 21, render=False, max_frames=120)
    assert nominal.succeeded
    cap = 2 * len(nominal)
    start, goal = nominal.obj_pos[0], nominal.goal_pos
    knocked = make_anomaly('knocked', np.random.default_rng(0))
    onset = knocked.plan(nominal)
    assert onset < nominal.close_frame
    trace = rollout(scene, 21, knocked, render=False, max_frames=cap)
    assert len(trace) == cap and not trace.success.any()
    np.testing.assert_array_equal(trace.joints[:onset + 1], nominal.joints[:onset + 1])
    end = trace.obj_pos[-1]
    # Out of the hand's reach (x >= -0.5, y >= 0.4), still on the table, never lifted.
    assert end[0] < -0.52 or end[1] < 0.38
    assert abs(end[2] - start[2]) < 0.01 and trace.obj_pos[:, 2].max() < start[2] + 0.02
    wrong = make_anomaly('wrong_target', np.random.default_rng(1))
    onset = wrong.plan(nominal)
    assert nominal.lift_frame < onset < nominal.first_success
    trace = rollout(scene, 21, wrong, render=False, max_frames=cap)
    assert len(trace) == cap and not trace.success.any()
    # Held up at the wrong place, far from the goal.
    assert trace.obj_pos[-1, 2] > start[2] + 0.03
    assert np.linalg.norm(trace.obj_pos[-1, :2] - goal[:2]) > 0.1
    assert np.linalg.norm(trace.obj_pos[-1] - (goal + wrong._offset)) < 0.05
    back = make_anomaly('put_back', np.random.default_rng(2))
    onset = back.plan(nominal)
    assert nominal.lift_frame < onset < nominal.first_success
    trace = rollout(scene, 21, back, render=False, max_frames=cap)
    assert len(trace) == cap and not trace.success.any()
    assert trace.obj_pos[onset:, 2].max() > start[2] + 0.02
    # Back where it started, the hand home: the last frames look like the first ones.
    assert np.linalg.norm(trace.obj_pos[-1] - start) < 0.02
    assert np.linalg.norm(trace.hand_pos[-1] - nominal.hand_pos[0]) < 0.03
    assert np.abs(trace.joints[-1, :7] - nominal.joints[0, :7]).max() < 0.15


@pytest.mark.parametrize('kind', NEW_BENIGN)
def test_benign_kinds_only_change_the_view(scene: MetaWorldScene, kind: str) -> None:
    nominal = rollout(scene, 22, render=True, max_frames=120)
    anomaly = make_anomaly(kind, np.random.default_rng(3))
    onset = anomaly.plan(nominal)
    assert anomaly.end is not None and onset < anomaly.end < len(nominal)
    trace = rollout(scene, 22, anomaly, render=True, max_frames=2 * len(nominal))
    assert trace.succeeded and len(trace) == len(nominal)
    np.testing.assert_array_equal(trace.joints, nominal.joints)
    changed = np.array([not np.array_equal(a, b) for a, b in zip(trace.frames, nominal.frames)])
    # Only the frames labelled anomalous differ; the passer-by is labelled while in view.
    np.testing.assert_array_equal(changed, trace.anomalous)
    assert not changed[:onset].any() and not changed[anomaly.end:].any()
    assert changed.sum() >= 5
    if kind == 'shake':
        assert changed[onset:anomaly.end].all()


NOMINAL_VARIANTS = ('slower', 'faster', 'paused')


def _hand_speeds(trace) -> np.ndarray:
    return np.linalg.norm(np.diff(trace.hand_pos, axis=0), axis=1)


@pytest.mark.parametrize('seed', (13, 22))
def test_speed_kinds_command_another_arm_speed_and_stay_nominal(scene: MetaWorldScene,
                                                                seed: int) -> None:
    nominal = rollout(scene, seed, render=False, max_frames=120)
    assert nominal.succeeded
    lengths = {}
    for kind, (low, high) in (('slower', (0.5, 0.8)), ('faster', (1.15, 1.3))):
        anomaly = make_anomaly(kind, np.random.default_rng(seed))
        assert anomaly.plan(nominal) == 0 and not anomaly.is_anomaly
        assert anomaly.outcome == 'succeed' and low <= anomaly.speed <= high
        trace = rollout(scene, seed, anomaly, render=False, max_frames=300)
        assert scene.arm_speed == pytest.approx(anomaly.speed)
        assert trace.succeeded and not trace.anomalous.any()
        lengths[kind] = len(trace)
        # The hand's top speed scales with the factor (the saturated actions too: the
        # scene's action scale, not the action, is scaled).
        ratio = _hand_speeds(trace).max() / _hand_speeds(nominal).max()
        assert ratio == pytest.approx(anomaly.speed, abs=0.1)
    assert lengths['slower'] > len(nominal) > lengths['faster']
    # Episodes stay independent: the next reset commands the demonstrations' speed again.
    again = rollout(scene, seed, render=False, max_frames=120)
    assert scene.arm_speed == 1.0
    np.testing.assert_array_equal(again.joints, nominal.joints)
    scene.set_arm_speed(0.7)
    scene.restore_model()
    assert scene.arm_speed == 1.0
    with pytest.raises(SimError, match='positive'):
        scene.set_arm_speed(0.0)


@pytest.mark.parametrize('seed', (13, 21))
def test_paused_holds_still_then_resumes(scene: MetaWorldScene, seed: int) -> None:
    nominal = rollout(scene, seed, render=False, max_frames=120)
    paused = make_anomaly('paused', np.random.default_rng(seed))
    onset = paused.plan(nominal)
    n = len(nominal)
    assert not paused.is_anomaly and paused.outcome == 'succeed'
    assert round(0.2 * n) <= onset <= round(0.7 * n)
    assert round(0.15 * n) <= paused.pause <= round(0.3 * n) and paused.end == onset + paused.pause
    trace = rollout(scene, seed, paused, render=False, max_frames=math.ceil(1.6 * n))
    assert trace.succeeded and not trace.anomalous.any()
    np.testing.assert_array_equal(trace.joints[:onset + 1], nominal.joints[:onset + 1])
    speeds = _hand_speeds(trace)
    # The hand settles onto its last commanded position (it lags it while moving), stays
    # there to the pause's end, then moves on; the run lasts about the pause longer.
    settled = speeds[onset + 6:paused.end]
    assert settled.max() < 0.003 < speeds[:onset].max()
    assert speeds[paused.end:paused.end + 10].max() > 2 * settled.max()
    assert abs(len(trace) - (n + paused.pause)) <= 6


@pytest.fixture(scope='module')
def nominal_variants(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp('sim_variants') / 'out'
    counts = {'nominal': 1, **{k: 1 for k in NOMINAL_VARIANTS}, 'drop': 1}
    summary = generate_scenarios(out, n_demos=0, task='pick-place-v3', seed=6, size=32,
                                 counts=counts, max_steps=120, progress=False)
    return out, summary


def test_nominal_variants_are_labelled_nominal_and_succeed(
        nominal_variants: tuple[Path, dict]) -> None:
    out, summary = nominal_variants
    assert summary['test_counts'] == {'nominal': 1, 'slower': 1, 'faster': 1, 'paused': 1,
                                      'drop': 1}
    assert summary['kinds'] == [*NOMINAL_VARIANTS, 'drop']
    labels = read_labels(out / 'labels.csv')
    episodes = {e['kind']: e for e in summary['episodes']}
    assert set(episodes) == {'nominal', *NOMINAL_VARIANTS, 'drop'}
    for kind in NOMINAL_VARIANTS:
        e = episodes[kind]
        lab = labels[e['name']]
        assert e['success'] and not e['failure'] and e['onset'] == -1
        assert e['anomaly_frames'] == 0 and len(lab.frames) == e['length']
        assert not lab.anomaly.any() and not lab.failure.any()
    # nominal_length: the nominal run of the same environment seed.
    slower, faster, paused = (episodes[k] for k in NOMINAL_VARIANTS)
    assert slower['length'] > slower['nominal_length']
    assert faster['length'] < faster['nominal_length']
    assert 0.5 <= slower['variant']['arm_speed'] <= 0.8
    assert 1.15 <= faster['variant']['arm_speed'] <= 1.3
    assert paused['variant']['pause_frames'] >= 1
    assert abs(paused['length'] - paused['nominal_length']
               - paused['variant']['pause_frames']) <= 6
    rows = list(csv.reader((out / 'labels.csv').open(newline='')))
    assert {r[4] for r in rows[1:]} == {'nominal', *NOMINAL_VARIANTS, 'drop'}
    assert episodes['drop']['failure'] and labels[episodes['drop']['name']].anomaly.any()


def test_list_kinds_marks_the_nominal_kinds(capsys: pytest.CaptureFixture) -> None:
    assert main(['sim', '--list-kinds']) == 0
    lines = {line.split()[0]: line for line in capsys.readouterr().out.splitlines()}
    for kind in ('slow', *NOMINAL_VARIANTS):
        assert lines[kind].endswith('[nominal]')
    for kind in ('drop', 'distractor', 'passerby'):
        assert '[nominal]' not in lines[kind]


def test_counts_plan_and_parse() -> None:
    from fidel_ros.sim.generate import episode_plan, parse_counts
    from fidel_ros.sim.plans import interleave

    assert interleave({'nominal': 4, 'slower': 2, 'drop': 1}) == [
        'nominal', 'slower', 'nominal', 'drop', 'nominal', 'slower', 'nominal']
    assert interleave({'nominal': 0}) == []
    with pytest.raises(SimError, match='whole numbers'):
        interleave({'nominal': -1})
    assert parse_counts('nominal=2, slower=1') == {'nominal': 2, 'slower': 1}
    with pytest.raises(SimError, match='KIND=N'):
        parse_counts('nominal')
    with pytest.raises(SimError, match='unknown anomaly kind'):
        parse_counts({'nominal': 1, 'sideways': 1})
    plan = episode_plan(1, 0, (), counts={'nominal': 2, 'paused': 1})
    assert [name for *_, name in plan] == ['demo_000', 'test_000_nominal', 'test_001_paused',
                                           'test_002_nominal']
    # Without counts, the old cycle.
    assert [k for _, _, k, _ in episode_plan(0, 3, ('drop',))] == ['nominal', 'drop', 'nominal']


# Two cameras: the fixed view and the gripper's (fidel sim --cameras fixed,wrist).
WRIST_TOPIC = '/wrist/image_raw'


@pytest.fixture(scope='module')
def wrist_scene() -> MetaWorldScene:
    with MetaWorldScene('pick-place-v3', 32, 32, cameras=('wrist', 'fixed')) as s:
        yield s


def _changed(a: np.ndarray, b: np.ndarray) -> float:
    """The share of pixels that differ between two frames."""
    return float((a != b).any(axis=-1).mean())


def test_the_wrist_view_moves_with_the_gripper(scene: MetaWorldScene,
                                               wrist_scene: MetaWorldScene) -> None:
    assert wrist_scene.cameras == ('fixed', 'wrist')
    one = rollout(scene, 11, render=True, max_frames=120)
    two = rollout(wrist_scene, 11, render=True, max_frames=120)
    # The second view changes nothing of the run or of the fixed view.
    assert one.views == {} and list(two.views) == ['wrist']
    np.testing.assert_array_equal(two.joints, one.joints)
    assert len(two.frames) == len(two.views['wrist']) == len(one.frames) == len(two)
    assert all(np.array_equal(a, b) for a, b in zip(two.frames, one.frames))
    wrist, fixed = two.views['wrist'], two.frames
    assert all(_changed(w, f) > 0.5 for w, f in zip(wrist, fixed))
    # The hand moves: its camera's whole view moves, the fixed view changes where the arm is.
    for k in range(0, len(two) - 10, 10):
        assert np.linalg.norm(two.hand_pos[k + 10] - two.hand_pos[k]) > 0.005
        assert _changed(wrist[k], wrist[k + 10]) > 0.6 > 0.3 > _changed(fixed[k], fixed[k + 10])


def test_the_wrist_sees_the_object_under_the_fingers(wrist_scene: MetaWorldScene) -> None:
    """The puck fills several times more of the wrist view once it is between the fingers
    than at the start; the fixed view sees it small throughout."""
    lift = rollout(wrist_scene, 11, render=False, max_frames=120).lift_frame
    assert lift is not None
    puck = wrist_scene.model.geom('objGeom').id
    wrist_scene.reset(11)
    shares = {}
    for k in range(lift + 1):
        if k in (0, lift):
            seen = wrist_scene.render_views()
            wrist_scene.model.geom_rgba[puck, 3] = 0.0
            hidden = wrist_scene.render_views()
            wrist_scene.restore_model()
            shares[k] = [_changed(a, b) for a, b in zip(seen, hidden)]
        wrist_scene.step(wrist_scene.expert_action())
    (_, wrist_start), (fixed_lift, wrist_lift) = shares[0], shares[lift]
    assert wrist_lift > 3 * wrist_start and wrist_lift > 0.03
    assert wrist_lift > 10 * fixed_lift and fixed_lift < 0.01


@pytest.mark.parametrize('kind,wrist_sees', [('shake', False), ('passerby', False),
                                             ('lighting', True)])
def test_each_view_sees_what_it_sees(wrist_scene: MetaWorldScene, kind: str,
                                     wrist_sees: bool) -> None:
    """Benign kinds stay as they are: the fixed camera shakes and sees the person pass,
    the camera on the hand does neither; the light changes for both."""
    nominal = rollout(wrist_scene, 22, render=True, max_frames=120)
    anomaly = make_anomaly(kind, np.random.default_rng(3))
    onset = anomaly.plan(nominal)
    trace = rollout(wrist_scene, 22, anomaly, render=True, max_frames=2 * len(nominal))
    assert trace.succeeded and len(trace) == len(nominal)
    fixed = np.array([not np.array_equal(a, b) for a, b in zip(trace.frames, nominal.frames)])
    wrist = np.array([not np.array_equal(a, b)
                      for a, b in zip(trace.views['wrist'], nominal.views['wrist'])])
    np.testing.assert_array_equal(fixed, trace.anomalous)
    assert fixed.sum() >= 5 and not wrist[:onset].any()
    if wrist_sees:
        assert wrist[onset:].all()
    else:
        assert not wrist.any()


@pytest.fixture(scope='module')
def two_cameras(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp('sim_wrist') / 'out'
    summary = generate_scenarios(out, n_demos=1, n_tests=2, cameras='fixed,wrist', **SETTINGS)
    return out, summary


def test_two_camera_bags_hold_both_views_at_the_same_stamps(
        two_cameras: tuple[Path, dict]) -> None:
    out, summary = two_cameras
    assert summary['cameras'] == ['fixed', 'wrist']
    assert summary['image_topics'] == {'fixed': '/camera/image_raw', 'wrist': WRIST_TOPIC}
    assert summary['timing']['views_per_frame'] == 2
    for e in summary['episodes']:
        bag = out / e['split'] / e['name']
        n = e['length']
        assert list_topics(bag) == {'/camera/image_raw': ('sensor_msgs/msg/Image', n),
                                    WRIST_TOPIC: ('sensor_msgs/msg/Image', n),
                                    '/joint_states': ('sensor_msgs/msg/JointState', n)}
        fixed, wrist = list(open_episode(bag)), list(open_episode(bag, image_topic=WRIST_TOPIC))
        assert [f.stamp_ns for f in fixed] == [f.stamp_ns for f in wrist] == [
            START_NS + k * 50_000_000 for k in range(n)]
        assert {f.frame_id for f in fixed} == {'camera'} and {f.frame_id for f in wrist} == \
            {'wrist'}
        assert wrist[0].rgb.shape == (SIZE, SIZE, 3)
        for a, b in zip(fixed, wrist):
            np.testing.assert_array_equal(a.joints, b.joints)
            assert _changed(a.rgb, b.rgb) > 0.5


def test_two_cameras_leave_the_run_the_fixed_view_and_the_labels_as_they_were(
        scenario: tuple[Path, dict], two_cameras: tuple[Path, dict]) -> None:
    (one, one_summary), (two, two_summary) = scenario, two_cameras
    names = [e['name'] for e in two_summary['episodes']]
    assert names == ['demo_000', 'test_000_nominal', 'test_001_lighting']
    old = {e['name']: e for e in one_summary['episodes']}
    for e in two_summary['episodes']:
        assert e == old[e['name']]
        bag = Path(e['split']) / e['name']
        for topic in ('/camera/image_raw', '/joint_states'):
            assert [m[2:] for m in iter_raw_messages(two / bag, [topic])] == \
                [m[2:] for m in iter_raw_messages(one / bag, [topic])]
    one_labels = (one / 'labels.csv').read_text().splitlines()
    two_labels = (two / 'labels.csv').read_text().splitlines()
    assert two_labels == [row for row in one_labels if not row.startswith('test_002')]


def test_without_cameras_the_bags_are_as_before(scenario: tuple[Path, dict],
                                                tmp_path: Path) -> None:
    """The option off: no new setting, the bag one camera's, as write_episode_bag writes
    it (the call fidel sim made before there were cameras)."""
    from fidel_ros.io.bags import write_episode_bag
    out, summary = scenario
    assert 'cameras' not in summary and 'image_topics' not in summary
    on_disk = json.loads((out / 'scenarios.json').read_text())
    assert 'cameras' not in on_disk and 'image_topics' not in on_disk
    record = json.loads((out / '.episodes' / 'test_001_lighting.json').read_text())
    assert 'cameras' not in record['settings']
    bag = out / 'tests' / 'test_001_lighting'
    frames = list(open_episode(bag))
    again = write_episode_bag(tmp_path / bag.name, [(f.stamp_ns, f.rgb, f.joints)
                                                    for f in frames],
                              joint_names=summary['joint_names'], frame_id='camera')
    assert sorted(p.name for p in bag.iterdir()) == sorted(p.name for p in again.iterdir())
    for file in bag.iterdir():
        assert file.read_bytes() == (again / file.name).read_bytes(), file.name


def test_a_set_with_two_cameras_resumes_only_with_them(two_cameras: tuple[Path, dict]) -> None:
    out, _ = two_cameras
    with pytest.raises(SimError, match=r'other settings \(cameras differ\)'):
        generate_scenarios(out, n_demos=1, n_tests=2, **SETTINGS)
    again = generate_scenarios(out, n_demos=1, n_tests=2, cameras=['wrist', 'fixed'],
                               **SETTINGS)
    assert again['generated'] == [] and len(again['reused']) == 3


def test_cameras_option(capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    from fidel_ros.sim.metaworld_scenes import parse_cameras
    with pytest.raises(SystemExit) as done:
        main(['sim', '--help'])
    assert done.value.code == 0
    help_text = ' '.join(capsys.readouterr().out.split())
    assert '--cameras' in help_text and '--cameras fixed,wrist' in help_text
    assert '/wrist/image_raw' in help_text
    assert build_parser().parse_args(['sim']).cameras == 'fixed'
    assert parse_cameras('wrist, fixed,wrist') == ('fixed', 'wrist')
    for value, message in (('fixed,top', 'unknown camera(s) top; cameras: fixed, wrist, '
                                         'behind'),
                           ('wrist', 'cameras wrist: fixed, the view the labels describe, '
                                     'must be among them'),
                           ('', 'cameras (none): fixed')):
        out = tmp_path / 'refused'
        assert main(['sim', '-o', str(out), '--cameras', value, '--no-progress']) == 2
        err = capsys.readouterr().err
        assert err.count('\n') == 1 and err.startswith('fidel sim: error: ') and message in err
        assert not out.exists()
    with pytest.raises(SimError, match='unknown camera'):
        MetaWorldScene('pick-place-v3', 32, 32, cameras=('fixed', 'side'))


def test_the_hand_is_where_the_recorded_joints_put_it(scene: MetaWorldScene) -> None:
    trace = rollout(scene, 13, render=False, max_frames=60)
    hands = scene.hand_positions(trace.joints)
    # what Meta-World observed of the hand, frame by frame, from the joints alone
    np.testing.assert_allclose(hands, trace.hand_pos, atol=1e-6)
    assert np.ptp(hands[:, 2]) > 0.05  # the arm moved: not one pose compared with itself
    np.testing.assert_array_equal(scene.joint_positions(), trace.joints[-1])  # untouched
    with pytest.raises(SimError, match='joints must be'):
        scene.hand_positions(trace.joints[:, :3])
