"""The toy tabletop's scenario kinds: what each shows, how it is labelled, the time cap."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fidel_ros.io.episodes import open_episode
from fidel_ros.io.labels import read_labels
from fidel_ros.sim.toy import ANOMALIES, FAILURE_KINDS, make_episode, NOMINAL_KINDS, \
    nominal_variant, ToySceneError
from fidel_ros.sim.toy_scenarios import generate_toy_scenarios

SIZE = (32, 32)
NEW = ('wrong_target', 'passerby', 'shake')


def test_old_kinds_and_nominal_frames_unchanged_by_the_new_kinds() -> None:
    # Some kinds draw from a stream of their own: the frames of the others do not depend on it.
    nominal = make_episode(4, n_frames=10, size=SIZE)
    for kind in ANOMALIES:
        episode = make_episode(4, n_frames=10, size=SIZE, anomaly=kind)
        assert np.array_equal(episode.frames[:episode.onset], nominal.frames[:episode.onset])


@pytest.mark.parametrize('kind', NEW)
def test_new_kind_is_visible_and_labelled(kind: str) -> None:
    nominal = make_episode(7, n_frames=20, size=(48, 48))
    episode = make_episode(7, n_frames=20, size=(48, 48), anomaly=kind, time_cap=2.0)
    onset = episode.onset
    labels = episode.anomaly_labels
    assert onset is not None and 0 < onset and labels[onset] and not labels[:onset].any()
    if kind in FAILURE_KINDS:
        assert len(episode.frames) == 40 and labels[onset:].all()
        # The arm idles at home once it has put the block down at the wrong place.
        assert np.array_equal(episode.joints[-1], episode.joints[-2])
        assert np.allclose(episode.joints[-1], nominal.joints[-1])
        assert not np.array_equal(episode.frames[-1], nominal.frames[-1])
    else:
        # A passing anomaly: over before the episode ends, which it does as the nominal one.
        assert len(episode.frames) == 20 and not labels[-1] and labels.sum() >= 2
        np.testing.assert_array_equal(episode.joints, nominal.joints)
    shown = [i for i in np.flatnonzero(labels) if i < len(nominal.frames)]
    diffs = [np.abs(episode.frames[i].astype(int) - nominal.frames[i]).mean() for i in shown]
    if kind in FAILURE_KINDS:
        # The arm turns away gradually: the frames part from the nominal ones within a few.
        assert max(diffs[:6]) > 3.0
    else:
        assert min(diffs) > 0.3 and np.mean(diffs) > 3.0, diffs


def test_scenarios_with_chosen_kinds_and_a_time_cap(tmp_path: Path) -> None:
    kinds = ['put_back', 'wrong_target', 'passerby', 'shake']
    summary = generate_toy_scenarios(tmp_path, n_demos=1, n_tests=5, seed=2, size=SIZE,
                                     n_frames=10, progress=False, kinds=kinds, time_cap=2.0)
    assert summary['kinds'] == kinds and summary['time_cap'] == 2.0
    assert json.loads((tmp_path / 'scenarios.json').read_text())['kinds'] == kinds
    labels = read_labels(tmp_path / 'labels.csv')
    header = (tmp_path / 'labels.csv').read_text().splitlines()[0]
    assert header == 'episode,frame,anomaly,failure,kind,onset'
    tests = {e['kind']: e for e in summary['episodes'] if e['split'] == 'tests'}
    assert set(tests) == {'nominal', *kinds}
    for kind, e in tests.items():
        lab = labels[e['name']]
        assert len(open_episode(tmp_path / 'tests' / e['name'])) == e['frames'] == len(lab.frames)
        if kind == 'nominal':
            assert e['frames'] == 10 and not lab.anomaly.any()
        elif kind in FAILURE_KINDS:
            assert e['failure'] and e['frames'] == 20
            np.testing.assert_array_equal(lab.failure, np.arange(20) >= e['onset'])
            assert lab.anomaly[e['onset']:].all()
        else:
            assert not e['failure'] and e['frames'] == 10 and not lab.failure.any()
            assert lab.anomaly.any() and not lab.anomaly[-1]


def test_bad_kinds_and_caps(tmp_path: Path) -> None:
    with pytest.raises(ToySceneError, match='unknown toy anomaly kind'):
        generate_toy_scenarios(tmp_path, n_demos=1, n_tests=2, kinds=['explode'],
                               progress=False)
    with pytest.raises(ToySceneError, match='time_cap'):
        make_episode(0, n_frames=8, size=SIZE, anomaly='put_back', time_cap=0.5)


@pytest.mark.parametrize('seed', (3, 11))
def test_speed_kinds_render_the_plan_over_more_or_fewer_frames(seed: int) -> None:
    nominal = make_episode(seed, n_frames=20, size=SIZE)
    slower = nominal_variant('slower', seed, 20)
    faster = nominal_variant('faster', seed, 20)
    assert set(slower) == set(faster) == {'speed'}
    assert 0.5 <= slower['speed'] <= 0.8 and 1.15 <= faster['speed'] <= 1.3
    slow = make_episode(seed, n_frames=20, size=SIZE, **slower)
    fast = make_episode(seed, n_frames=20, size=SIZE, **faster)
    assert len(slow.frames) == round(20 / slower['speed']) > 20
    assert len(fast.frames) == round(20 / faster['speed']) < 20
    for episode in (slow, fast):
        assert not episode.anomaly_labels.any() and episode.onset is None
        # The same plan from the same start to the same end, through other poses.
        np.testing.assert_allclose(episode.joints[[0, -1]], nominal.joints[[0, -1]])
    # A slower motion, not repeated frames: the arm moves between (almost) every frame.
    moving = np.abs(np.diff(slow.joints, axis=0)).max(axis=1) > 0
    assert moving.mean() > 0.6
    assert not any(np.array_equal(a, b) for a, b in zip(slow.joints[4:-4], slow.joints[5:-4]))


@pytest.mark.parametrize('seed', (3, 11))
def test_paused_holds_still_with_fresh_noise_then_resumes(seed: int) -> None:
    n = 20
    variant = nominal_variant('paused', seed, n)
    start, held = variant['pause']
    assert round(0.2 * n) <= start <= round(0.7 * n) and round(0.15 * n) <= held <= round(0.3 * n)
    nominal = make_episode(seed, n_frames=n, size=SIZE)
    episode = make_episode(seed, n_frames=n, size=SIZE, **variant)
    assert episode.pause == (start, held) and len(episode.frames) == n + held
    assert not episode.anomaly_labels.any()
    # The nominal run up to the pause, the pose held (with new sensor noise each frame),
    # then the rest of the nominal run.
    np.testing.assert_array_equal(episode.joints[:start + 1], nominal.joints[:start + 1])
    assert (episode.joints[start:start + held + 1] == episode.joints[start]).all()
    np.testing.assert_allclose(episode.joints[start + held:], nominal.joints[start:])
    still = episode.frames[start:start + held + 1].astype(int)
    assert all(not np.array_equal(a, b) for a, b in zip(still[:-1], still[1:]))
    assert max(np.abs(a - b).mean() for a, b in zip(still[:-1], still[1:])) < 3.5
    with pytest.raises(ToySceneError, match='nominal episodes'):
        make_episode(seed, n_frames=n, size=SIZE, anomaly='shake', pause=(5, 2))
    with pytest.raises(ToySceneError, match='pause must start'):
        make_episode(seed, n_frames=n, size=SIZE, pause=(n, 2))
    with pytest.raises(ToySceneError, match='nominal kind'):
        nominal_variant('drop', seed)


def test_scenarios_with_counts_and_nominal_kinds(tmp_path: Path) -> None:
    counts = {'nominal': 3, **{k: 1 for k in NOMINAL_KINDS}, 'put_back': 1}
    summary = generate_toy_scenarios(tmp_path, n_demos=1, seed=2, size=SIZE, n_frames=10,
                                     progress=False, counts=counts, time_cap=2.0)
    assert summary['test_counts'] == counts
    assert summary['kinds'] == [*NOMINAL_KINDS, 'put_back']
    tests = [e for e in summary['episodes'] if e['split'] == 'tests']
    assert [e['kind'] for e in tests] == ['nominal', 'nominal', 'slower', 'faster', 'paused',
                                          'put_back', 'nominal']
    labels = read_labels(tmp_path / 'labels.csv')
    rows = (tmp_path / 'labels.csv').read_text().splitlines()[1:]
    assert {r.split(',')[4] for r in rows} == {'nominal', *NOMINAL_KINDS, 'put_back'}
    for e in tests:
        lab = labels[e['name']]
        assert len(open_episode(tmp_path / 'tests' / e['name'])) == e['frames'] == len(lab.frames)
        if e['kind'] in ('nominal', *NOMINAL_KINDS):
            assert not lab.anomaly.any() and not lab.failure.any() and e['onset'] is None
    by_kind = {e['kind']: e for e in tests}
    assert by_kind['slower']['frames'] > 10 > by_kind['faster']['frames']
    assert by_kind['paused']['frames'] == 10 + by_kind['paused']['variant']['pause_frames']
    assert by_kind['put_back']['frames'] == 20
    with pytest.raises(ToySceneError, match='unknown toy anomaly kind'):
        generate_toy_scenarios(tmp_path, n_demos=0, counts={'nominal': 1, 'sideways': 1},
                               progress=False)


def _blue(frames: np.ndarray) -> np.ndarray:
    """The share of each frame's pixels that show the blue block."""
    rgb = frames.astype(int)
    return (rgb[..., 2] - rgb[..., 0] > 60).mean(axis=(-1, -2))


def test_the_wrist_view_follows_the_gripper() -> None:
    nominal = make_episode(3, n_frames=20, size=SIZE)
    episode = make_episode(3, n_frames=20, size=SIZE, wrist=True)
    assert nominal.wrist_frames is None and episode.wrist_frames.shape == episode.frames.shape
    # The second view changes nothing else.
    np.testing.assert_array_equal(episode.frames, nominal.frames)
    np.testing.assert_array_equal(episode.joints, nominal.joints)
    wrist, fixed = episode.wrist_frames.astype(int), episode.frames.astype(int)
    assert all(np.abs(w - f).mean() > 20 for w, f in zip(wrist, fixed))
    # Where the arm moves the whole wrist view moves; the fixed one changes where the arm is.
    for k in range(0, 17, 3):
        assert np.abs(wrist[k + 3] - wrist[k]).mean() > 2 * np.abs(fixed[k + 3] - fixed[k]).mean()
    # Close above the block it fills much of the wrist view; from home it is out of it.
    blue_wrist, blue_fixed = _blue(episode.wrist_frames), _blue(episode.frames)
    assert blue_wrist[0] < 0.005 and blue_wrist.max() > max(0.05, 5 * blue_fixed.max())
    # The arm holds still: the wrist view too, but for its sensor noise.
    variant = nominal_variant('paused', 3, 20)
    start, held = variant['pause']
    paused = make_episode(3, n_frames=20, size=SIZE, wrist=True, **variant).wrist_frames
    still = paused[start:start + held + 1].astype(int)
    assert max(np.abs(a - b).mean() for a, b in zip(still[:-1], still[1:])) < 3.5


def test_the_fixed_camera_shakes_alone() -> None:
    nominal = make_episode(5, n_frames=20, size=SIZE, wrist=True)
    shaken = make_episode(5, n_frames=20, size=SIZE, wrist=True, anomaly='shake')
    np.testing.assert_array_equal(shaken.wrist_frames, nominal.wrist_frames)
    assert not np.array_equal(shaken.frames, nominal.frames)


def test_scenarios_with_a_wrist_camera(tmp_path: Path) -> None:
    from fidel_ros.io.bags import iter_raw_messages, list_topics
    one = generate_toy_scenarios(tmp_path / 'one', n_demos=1, n_tests=2, seed=2, size=SIZE,
                                 n_frames=10, progress=False)
    two = generate_toy_scenarios(tmp_path / 'two', n_demos=1, n_tests=2, seed=2, size=SIZE,
                                 n_frames=10, progress=False, wrist=True)
    assert 'image_topics' not in one
    assert two['image_topics'] == {'fixed': '/camera/image_raw', 'wrist': '/wrist/image_raw'}
    assert (tmp_path / 'two' / 'labels.csv').read_text() == \
        (tmp_path / 'one' / 'labels.csv').read_text()
    for index, e in enumerate(two['episodes']):
        bag = Path(e['split']) / e['name']
        n = e['frames']
        assert set(list_topics(tmp_path / 'two' / bag)) == {
            '/camera/image_raw', '/wrist/image_raw', '/joint_states'}
        fixed = list(open_episode(tmp_path / 'two' / bag))
        wrist = list(open_episode(tmp_path / 'two' / bag, image_topic='/wrist/image_raw'))
        assert len(fixed) == len(wrist) == n
        assert [f.stamp_ns for f in fixed] == [f.stamp_ns for f in wrist]
        assert wrist[0].frame_id == 'wrist' and fixed[0].frame_id == 'camera'
        episode = make_episode(2000 + index, n_frames=10, size=SIZE, wrist=True,
                               anomaly=None if e['kind'] == 'nominal' else e['kind'])
        np.testing.assert_array_equal(np.array([f.rgb for f in wrist]), episode.wrist_frames)
        # The fixed view and the joints as in the set without the wrist camera.
        for topic in ('/camera/image_raw', '/joint_states'):
            assert [m[2:] for m in iter_raw_messages(tmp_path / 'two' / bag, [topic])] == \
                [m[2:] for m in iter_raw_messages(tmp_path / 'one' / bag, [topic])]
    # A folder is completed with the cameras it was written with.
    with pytest.raises(ToySceneError, match='written without the wrist camera'):
        generate_toy_scenarios(tmp_path / 'one', n_demos=1, n_tests=2, seed=2, size=SIZE,
                               n_frames=10, progress=False, wrist=True)
