"""The pace study's numbers on a small toy set (both bands, both sides of the decision) and
its grasp measurement."""

import os
from types import SimpleNamespace

import numpy as np
import pytest

from benchmarks.pace import (carry_offset, cross_rate, cut_to_duration, format_report,
                             grasp_offsets, hand_reach, hand_text, load_set, mean_orientation,
                             own_distances, path_distances, study_set, summary_table,
                             turned_degrees, why)
from fidel_ros.sim.toy_scenarios import generate_toy_scenarios


def test_the_pace_study_reports_both_bands_and_both_sides(tmp_path):
    generate_toy_scenarios(tmp_path / 'toy', n_demos=8, seed=4, size=(64, 64), n_frames=20,
                           progress=False, counts={'nominal': 3, 'slower': 5,
                                                   'displaced_object': 2})
    report = study_set(tmp_path / 'toy', draws=3, alpha=0.25, n_runs=3)
    demonstrations, runs = report['bands']['demonstrations'], report['bands']['runs:slower']
    assert set(report['bands']) == {'demonstrations', 'runs:slower'}  # too few faster runs
    assert runs['band_range'][0] >= demonstrations['band']  # never below the demos' band
    assert 0.0 <= runs['kinds']['slower']['alarmed_share'] <= 1.0
    assert runs['kinds']['slower']['episodes'] == 2  # the runs not drawn to calibrate
    row = demonstrations['kinds']['displaced_object']
    assert row['episodes'] == 2 and len(row['delays']) + row['missed'] == 2
    assert 0.5 < demonstrations['auroc'] <= 1.0
    text = format_report(report)
    assert '| demonstrations |' in text and '| runs:slower |' in text
    assert (tmp_path / 'toy' / 'pace_features.safetensors').is_file()  # encoded once
    assert 'hand' not in report  # the toy has no arm to follow
    header, _, row = summary_table([report]).splitlines()
    assert header.split(' | ')[-1] == 'displaced_object |'  # the failed kind, its delay
    cells = [cell.strip() for cell in row.strip('|').split('|')]
    nominal = demonstrations['kinds']['nominal']['alarmed']
    assert cells[:4] == ['toy', 'toy', '10', f'{nominal}/3']
    assert cells[5] == '-'  # no faster runs
    assert cells[9].endswith(' / -')  # calibrated on slower runs only
    flagged = runs['kinds']['displaced_object']['failed_flagged']
    assert cells[10] == f'{flagged:.1f} / -'
    assert 0 <= flagged <= runs['kinds']['displaced_object']['failed'] == 2


def test_the_carried_object_is_measured_below_the_hand_only_while_carried():
    n = 10
    hand = np.zeros((n, 3))
    hand[:, 2] = np.linspace(0.20, 0.30, n)
    obj = np.zeros((n, 3))
    obj[:5, 2] = 0.02                        # on the table
    obj[5:, 2] = hand[5:, 2] - 0.045         # lifted, 45 mm below the hand
    grab = np.array([np.nan, -1, -1, 1, 1, 1, 1, 1, 1, 1])
    assert carry_offset(obj, hand, grab) == pytest.approx(-0.045)
    assert carry_offset(obj, hand, -np.ones(n)) is None          # fingers never closed
    assert carry_offset(np.full((n, 3), 0.02), hand, grab) is None  # never lifted


def test_the_grasp_of_each_pace_is_re_simulated_from_the_recorded_seeds(tmp_path):
    pytest.importorskip('metaworld', reason='the grasp command needs the simulator (.[sim])')
    os.environ.setdefault('MUJOCO_GL', 'egl')
    from fidel_ros.sim.generate import generate_scenarios
    generate_scenarios(tmp_path / 'pp', task='pick-place-v3', n_demos=1, seed=3, size=32,
                       counts='slower=1', max_steps=120, progress=False)
    grips = grasp_offsets(tmp_path / 'pp')
    assert len(grips['demonstrations']) == 1 and len(grips['slower']) == 1
    assert grips['faster'] == []
    # held below the hand, by at most the fingers' length
    assert all(-0.1 < g.offset < 0.0 for held in grips.values() for g in held
               if g.offset is not None)
    # the object's orientation at the end, a unit quaternion
    assert all(np.linalg.norm(g.end_quaternion) == pytest.approx(1.0, abs=1e-6)
               for held in grips.values() for g in held)


def test_turned_degrees_measures_the_rotation_between_orientations():
    half = np.sqrt(0.5)
    reference = np.array([1.0, 0.0, 0.0, 0.0])
    turned = np.array([[1.0, 0.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0],  # the same rotation
                       [half, 0.0, 0.0, half]])                       # 90 degrees about z
    np.testing.assert_allclose(turned_degrees(turned, reference), [0.0, 0.0, 90.0], atol=1e-6)
    # q and -q are one rotation: their mean is that rotation, not zero
    np.testing.assert_allclose(mean_orientation(turned[:2]), reference)


def test_cross_rate_decides_another_sets_episodes_and_cuts_to_duration(tmp_path):
    generate_toy_scenarios(tmp_path / 'toy', n_demos=8, seed=4, size=(64, 64), n_frames=20,
                           progress=False, counts={'nominal': 3, 'displaced_object': 2})
    own = study_set(tmp_path / 'toy', draws=1, alpha=0.25, n_runs=3)['bands']['demonstrations']
    # the set against itself: every episode is its own namesake, nothing is cut
    crossed = cross_rate(tmp_path / 'toy', tmp_path / 'toy', same_duration=True, alpha=0.25)
    assert crossed['band'] == own['band'] and crossed['auroc'] == own['auroc']
    assert crossed['kinds']['nominal']['alarmed'] == own['kinds']['nominal']['alarmed']
    episode = load_set(tmp_path / 'toy')[1][0]
    stamps = episode.encoded.stamps_ns
    cut = cut_to_duration(episode, int(stamps[4] - stamps[0]))
    assert len(cut.encoded.features) == len(cut.anomaly) == len(cut.encoded.stamps_ns) == 5
    assert (cut.encoded.joints is None) == (episode.encoded.joints is None)


def test_why_names_the_first_alarm_the_study_counts_and_its_channels(tmp_path):
    generate_toy_scenarios(tmp_path / 'toy', n_demos=8, seed=4, size=(64, 64), n_frames=20,
                           progress=False, counts={'nominal': 2, 'displaced_object': 2})
    report = study_set(tmp_path / 'toy', draws=1, alpha=0.25, n_runs=3)
    first_alarms = report['bands']['demonstrations']['kinds']['displaced_object']['first_alarms']
    lines = why(tmp_path / 'toy', ['displaced_object'], every=4, alpha=0.25)
    band = float(lines[0].split('band ')[1].split(',')[0])
    assert band == pytest.approx(report['bands']['demonstrations']['band'], abs=0.005)
    heads = [line for line in lines[1:] if not line.startswith(' ')]
    assert len(heads) == 2 and all('(displaced_object, 20 frames)' in h for h in heads)
    for head in heads:
        name, first = head.split(' ')[0], head.rsplit('first alarm ', 1)[1]
        assert first == ('none' if first_alarms[name] is None else str(first_alarms[name]))
    starred = [line for line in lines if '* step' in line]
    assert len(starred) == sum(v is not None for v in first_alarms.values())
    for line in starred:  # the statistic there is above the band, and is its largest channel
        statistic = float(line.split('statistic ')[1].split(':')[0])
        channels = line.split(': ')[1].split(';')[0].split()
        values = [float(v) for v in channels[1::2]]
        assert statistic > band and statistic == pytest.approx(max(values), abs=0.006)
        assert 'visual' in channels and 'farthest joint' in line  # the toy has joints


def test_a_hand_path_is_judged_by_where_it_goes_not_when():
    x = np.linspace(0.0, 0.3, 31)
    demos = [np.stack([x, np.full_like(x, y), np.full_like(x, 0.2)], axis=1)
             for y in (0.00, 0.01, 0.02)]
    assert own_distances(demos) == pytest.approx([0.01, 0.01, 0.01])
    slower = np.stack([np.linspace(0.0, 0.3, 77), np.full(77, 0.01), np.full(77, 0.2)], 1)
    assert path_distances(slower, demos).max() == pytest.approx(0.0, abs=0.006)  # same path
    sagging = slower.copy()
    sagging[40:50, 2] -= 0.10                     # the hand sinks 10 cm on the way, then back
    far = path_distances(sagging, demos)
    assert far.max() == pytest.approx(0.10, abs=0.002) and far[:40].max() < 0.006


def test_the_study_tells_runs_whose_hand_went_elsewhere_from_the_others():
    x = np.linspace(0.0, 0.3, 31)
    demos = [np.stack([x, np.full_like(x, y), np.full_like(x, 0.2)], axis=1)
             for y in (0.00, 0.01, 0.02)]
    along = demos[1].copy()
    sagging = demos[1].copy()
    sagging[10:20, 2] -= 0.10
    paths = {'a': along, 'b': sagging, 'c': sagging, 'd': along}
    tests = [SimpleNamespace(name=n, kind=k) for n, k in
             (('a', 'slower'), ('b', 'slower'), ('c', 'slower'), ('d', 'faster'))]
    first = {'a': 3, 'b': 12, 'c': None, 'd': None}
    reach = hand_reach(demos, tests, paths, first)
    assert reach['envelope_m'] == pytest.approx(0.01)
    slower = reach['kinds']['slower']
    assert (slower['episodes'], slower['beyond'], slower['alarmed_beyond'], slower['within'],
            slower['alarmed_within']) == (3, 2, 1, 1, 1)
    assert reach['kinds']['faster']['alarmed_within'] == 0
    text = hand_text('set', reach, ['nominal', 'slower', 'faster'])
    assert len(text) == 3 and '2 further than any demonstration goes, 1 of them alarmed' \
        in text[1]
