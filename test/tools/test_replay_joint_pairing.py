"""`fidel replay` pairs a bag's frames with joint states by the node's rule: the state
nearest in stamp within joint_slop_s, by joint name (fidel_ros.runtime.joints.pair_nearest)."""

import json

import numpy as np

from fidel_ros.io.bags import write_episode_bag
from fidel_ros.io.episodes import open_episode
from fidel_ros.io.results import read_results
from fidel_ros.sim.toy import JOINT_NAMES
from fidel_ros.tools.cli import main


def _frames(source):
    return [(f.stamp_ns, f.rgb, f.joints) for f in open_episode(source)]


def _replay(bag, memory, out, *extra):
    code = main(['replay', str(bag), '--memory', str(memory), '-o', str(out), '--quiet',
                 '--device', 'cpu', *extra])
    manifest = json.loads((out / 'manifest.json').read_text())
    return code, manifest['episodes'][bag.name], read_results(out / 'scores.csv')


def test_joint_states_in_another_order_are_paired_by_name(
        toy_scenarios, small_memory_path, tmp_path):
    source = sorted((toy_scenarios / 'tests').iterdir())[0]
    frames = _frames(source)
    same = tmp_path / 'runs' / 'same'
    write_episode_bag(same, frames, joint_names=list(JOINT_NAMES))
    reversed_bag = tmp_path / 'runs' / 'reversed'
    write_episode_bag(reversed_bag, [(s, rgb, j[::-1]) for s, rgb, j in frames],
                      joint_names=list(JOINT_NAMES)[::-1])
    _, entry, expected = _replay(same, small_memory_path, tmp_path / 'same')
    _, reversed_entry, got = _replay(reversed_bag, small_memory_path, tmp_path / 'reversed')
    assert entry['without_joints'] == reversed_entry['without_joints'] == 0
    assert np.isfinite(expected['joint_score']).all()
    # positions taken in the bag's order would be other joints' positions
    np.testing.assert_array_equal(got['joint_score'], expected['joint_score'])
    np.testing.assert_array_equal(got['score'], expected['score'])


def test_a_joint_state_beyond_the_slop_is_no_joint_state(
        toy_scenarios, small_memory_path, tmp_path, capsys):
    source = sorted((toy_scenarios / 'tests').iterdir())[0]
    frames = _frames(source)
    period_ns = int(np.median(np.diff([s for s, _, _ in frames])))
    delay_ns = int(0.4 * period_ns)  # each state 40 % of a period after its frame
    bag = tmp_path / 'runs' / 'late_joints'
    write_episode_bag(bag, frames, joint_names=list(JOINT_NAMES), joint_delay_ns=delay_ns)
    within = f'{1.5 * delay_ns / 1e9:.4f}'
    code, entry, rows = _replay(bag, small_memory_path, tmp_path / 'within',
                                '--joint-slop-s', within)
    assert code == 0 and entry['without_joints'] == 0
    assert np.isfinite(rows['joint_score']).all()
    capsys.readouterr()
    beyond = f'{0.5 * delay_ns / 1e9:.4f}'
    code, entry, rows = _replay(bag, small_memory_path, tmp_path / 'beyond',
                                '--joint-slop-s', beyond)
    err = capsys.readouterr().err
    assert code == 0
    assert entry['without_joints'] == entry['frames'] == len(frames)
    assert np.isnan(rows['joint_score']).all()
    assert 'within joint_slop_s' in err and f'of {len(frames)} frames' in err, err


def test_an_arm_and_a_gripper_publishing_apart_are_paired_joint_by_joint(
        toy_scenarios, small_memory_path, tmp_path):
    """The gripper's joint in messages of its own, 4 ms after the arm's: the same scores as
    one message naming every joint; the gripper's states half a period late, beyond the
    slop: each frame counted without joints, the reason naming the gripper's joint."""
    source = sorted((toy_scenarios / 'tests').iterdir())[0]
    frames = _frames(source)
    names = list(JOINT_NAMES)
    whole = tmp_path / 'runs' / 'whole'
    write_episode_bag(whole, frames, joint_names=names)
    apart = tmp_path / 'runs' / 'apart'
    write_episode_bag(apart, frames, joint_names=names,
                      joint_sources=[(names[:-1], 0), (names[-1:], 4_000_000)])
    _, entry, expected = _replay(whole, small_memory_path, tmp_path / 'whole')
    _, apart_entry, got = _replay(apart, small_memory_path, tmp_path / 'apart')
    assert entry['without_joints'] == apart_entry['without_joints'] == 0
    np.testing.assert_array_equal(got['joint_score'], expected['joint_score'])
    np.testing.assert_array_equal(got['score'], expected['score'])
    period_ns = int(np.median(np.diff([s for s, _, _ in frames])))
    late = tmp_path / 'runs' / 'late_gripper'
    write_episode_bag(late, frames, joint_names=names,
                      joint_sources=[(names[:-1], 0), (names[-1:], period_ns // 2)])
    code, late_entry, rows = _replay(late, small_memory_path, tmp_path / 'late',
                                     '--joint-slop-s', f'{0.4 * period_ns / 1e9:.4f}')
    assert code == 0 and late_entry['without_joints'] == len(frames)
    assert f'for joints {names[-1]}' in ' '.join(late_entry['warnings'])
