"""Replay never loses or half-writes results, and judges frames one at a time."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from fidel_ros.tools.cli import build_parser, main
from fidel_ros.io.bags import Episode, write_episode_bag
from fidel_ros.io.labels import read_labels
from fidel_ros.io.results import read_manifest
from fidel_ros.sim.toy import JOINT_NAMES
from fidel_ros.runtime.worker import VlmWorker
from fidel_ros.semantic import SemanticFilter, build_filter
from fidel_ros.runtime.settings import (SETTING, SettingError, check_setting, default_threads,
                                        set_threads)
from replay_helpers import sigterm_replay


def rows(path):
    with Path(path).open(newline='') as handle:
        return list(csv.DictReader(handle))


def test_interrupted_replay_keeps_complete_episodes_and_marks_the_rest(
        toy_scenarios, small_memory_path, tmp_path, capsys):
    """A first full run with videos, then a rerun into the same OUT sent SIGTERM midway."""
    out = tmp_path / 'out'
    labels = toy_scenarios / 'labels.csv'
    names = sorted(read_labels(labels))
    assert main(['replay', str(toy_scenarios / 'tests'), '--memory', str(small_memory_path),
                 '-o', str(out), '--video', '--quiet', '--device', 'cpu']) == 0
    assert all((out / n / 'heatmap.mp4').is_file() for n in names)
    first = {n: (out / n / 'scores.csv').read_bytes() for n in names}

    # The rerun, slowed by the VLM, is stopped inside an episode.
    def inside_an_episode(manifest: dict) -> bool:
        done = [e for e in manifest['episodes'].values() if e.get('status') == 'complete']
        return bool(done) and bool(list(out.glob('.*.partial/scores.csv.partial')))

    sigterm_replay(toy_scenarios / 'tests', small_memory_path, out, [], inside_an_episode)

    manifest = read_manifest(out)
    assert manifest['status'] == 'interrupted'
    status = {n: e['status'] for n, e in manifest['episodes'].items()}
    complete = [n for n in names if status[n] == 'complete']
    interrupted = [n for n in names if status[n] == 'interrupted']
    assert complete and len(interrupted) == 1
    assert all(status[n] in ('complete', 'interrupted', 'pending') for n in names)
    for n in complete:  # replaced whole: new rows, and the old video is gone
        assert not (out / n / 'heatmap.mp4').exists()
        assert (out / n / 'vlm_baseline.csv').is_file()
        assert [int(r['frame']) for r in rows(out / n / 'scores.csv')] == \
            list(range(len(read_labels(labels)[n])))
    name = interrupted[0]
    assert (out / name / 'scores.csv').read_bytes() == first[name]  # earlier run untouched
    partial = out / f'.{name}.partial' / 'scores.csv.partial'
    assert partial.read_text().startswith('episode,frame,'), 'the partial rows were flushed'
    assert not [p for p in out.glob('*/scores.csv.partial') if p.parent.name[0] != '.']
    combined = {r['episode'] for r in rows(out / 'scores.csv')}
    assert combined == set(complete)

    capsys.readouterr()
    assert main(['evaluate', str(out), '--labels', str(labels)]) == 2
    err = capsys.readouterr().err
    assert 'incomplete' in err and name in err and '--allow-incomplete' in err
    assert main(['evaluate', str(out), '--labels', str(labels), '--allow-incomplete']) == 0
    captured = capsys.readouterr()
    assert 'WARNING' in captured.err and name in captured.err
    report = json.loads((out / 'evaluation.json').read_text())
    assert set(report['episodes']) == set(complete)

    # a complete rerun makes OUT whole again
    assert main(['replay', str(toy_scenarios / 'tests'), '--memory', str(small_memory_path),
                 '-o', str(out), '--quiet', '--device', 'cpu']) == 0
    assert read_manifest(out)['status'] == 'complete'
    assert not list(out.glob('.*'))
    assert main(['evaluate', str(out), '--labels', str(labels)]) == 0


def _frames(bag):
    return [(f.stamp_ns, f.rgb, f.joints) for f in Episode(bag)]


def test_a_wrong_size_first_frame_is_skipped_alone(toy_scenarios, small_memory_path,
                                                   tmp_path, capsys):
    source = sorted((toy_scenarios / 'tests').iterdir())[0]
    frames = _frames(source)
    odd = np.zeros((64, 80, 3), np.uint8)
    bag = write_episode_bag(tmp_path / 'bags' / 'odd_first', [(frames[0][0], odd, frames[0][2])]
                            + frames[1:], joint_names=list(JOINT_NAMES))
    out = tmp_path / 'out'
    assert main(['replay', str(bag), '--memory', str(small_memory_path), '-o', str(out),
                 '--quiet', '--device', 'cpu']) == 0
    scored = [int(r['frame']) for r in rows(out / 'odd_first' / 'scores.csv')]
    assert scored == list(range(1, len(frames)))
    entry = read_manifest(out)['episodes']['odd_first']
    assert entry['skipped'] == 1 and entry['skip_reasons'][0].startswith('frame 0: ')
    assert '80x64' in entry['skip_reasons'][0]


@pytest.mark.parametrize('extra', [[], ['--video']])
def test_an_episode_that_scores_nothing_fails_the_replay(toy_scenarios, small_memory_path,
                                                         tmp_path, capsys, extra):
    """With --video such an episode stopped the whole run with a traceback (ValueError:
    no frames to write), the episodes after it never replayed."""
    source = sorted((toy_scenarios / 'tests').iterdir())[0]
    frames = _frames(source)
    small = [(stamp, rgb[:48, :48].copy(), joints) for stamp, rgb, joints in frames]
    bag = write_episode_bag(tmp_path / 'bags' / 'all_small', small,
                            joint_names=list(JOINT_NAMES))
    good = tmp_path / 'bags' / source.name
    write_episode_bag(good, frames, joint_names=list(JOINT_NAMES))
    code = main(['replay', str(tmp_path / 'bags'), '--memory', str(small_memory_path), '-o',
                 str(tmp_path / 'out'), '--quiet', '--device', 'cpu', *extra])
    captured = capsys.readouterr()
    err = captured.err
    assert code == 1 and 'Traceback' not in err, err
    assert 'episode all_small scored no frame' in err and '48x48' in err
    assert source.name not in err
    summary = next(line for line in captured.out.splitlines() if 'all_small:' in line)
    assert '0 frames scored' in summary and 'no latency' in summary and 'nan' not in summary
    episodes = read_manifest(tmp_path / 'out')['episodes']
    assert episodes[bag.name]['status'] == episodes[source.name]['status'] == 'complete'


@pytest.mark.parametrize('option, value', [
    ('--vlm-cooldown', '-1'), ('--vlm-min-consecutive', '0'), ('--vlm-timeout', '0'),
    ('--patch-fraction', '1.0'), ('--debounce', '0'), ('--threads', '0'),
    ('--vlm-max-tokens', '0'), ('--vlm-cooldown', 'nan'), ('--joint-slop-s', '11'),
])
def test_replay_options_are_validated_like_the_node_parameters(option, value, capsys):
    with pytest.raises(SystemExit) as info:
        build_parser().parse_args(['replay', 'x', '--memory', 'm', '-o', 'o', option, value])
    assert info.value.code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith(f'fidel replay: error: argument {option}: ') and 'must be' in last
    # the node's message: the same check
    name = {'--threads': 'torch_threads', '--vlm-max-tokens': 'vlm.max_new_tokens'}.get(
        option, option.removeprefix('--').replace('vlm-', 'vlm.').replace('-', '_'))
    with pytest.raises(SettingError) as refused:
        check_setting(name, value)
    assert last.endswith(str(refused.value))


def test_one_table_of_ranges():
    assert check_setting('patch_fraction', 0.0) == 0.0
    assert check_setting('vlm.min_consecutive', '3') == 3
    assert check_setting('vlm.cooldown', 0) == 0.0
    for name, value in (('patch_fraction', 1.0), ('vlm.cooldown', -1), ('debounce', 1.5),
                        ('vlm.min_consecutive', 0), ('vlm.timeout', 0), ('debounce', True)):
        with pytest.raises(SettingError, match=name.replace('.', r'\.')):
            check_setting(name, value)
    assert SETTING['patch_fraction'].range.text() == '[0, 1)'
    assert SETTING['vlm.timeout'].range.text() == '(0, inf)'
    # the live worker applies the same table
    semantic_filter = build_filter('none')
    with pytest.raises(SettingError):
        VlmWorker(semantic_filter, min_consecutive=0)
    with pytest.raises(SettingError):
        VlmWorker(semantic_filter, cooldown_s=-1)
    assert isinstance(semantic_filter, SemanticFilter)


def test_threads_default_and_setting():
    assert [default_threads(n) for n in (1, 2, 4, 6, 16, 64)] == [1, 1, 1, 3, 8, 8]
    before = torch.get_num_threads()
    try:
        assert set_threads(2) == 2 and torch.get_num_threads() == 2
        assert set_threads(None) == default_threads()
        assert torch.get_num_threads() == default_threads()
    finally:
        torch.set_num_threads(before)
    commands = (['build-memory', 'd', '-o', 'm'], ['replay', 'e', '--memory', 'm', '-o', 'o'],
                ['bench'])
    for command in commands:
        args = build_parser().parse_args(command + ['--threads', '3'])
        assert args.threads == 3


def test_labels_with_a_byte_order_mark_and_out_of_range_frames(tmp_path, capsys):
    from fidel_ros.io.labels import write_labels
    from fidel_ros.io.results import ResultWriter
    out = tmp_path / 'out'
    with ResultWriter(out / 'ep' / 'scores.csv') as writer:
        for i in range(4):
            writer.write({'episode': 'ep', 'frame': i, 'stamp_ns': i, 'score': 0.1 * i,
                          'memory_step': i, 'progress': 0.0, 'threshold': 0.5,
                          'patch_fraction': 0.0, 'anomaly_cp_time': i > 1,
                          'anomaly_cp_space': i > 1, 'anomaly_gaussian': 0,
                          'anomaly': i > 1, 'failure': i > 2})
    plain = write_labels(tmp_path / 'plain.csv', [('ep', i, int(i > 1), int(i > 2))
                                                  for i in range(4)] + [('ep', 9, 1, 1)])
    bom = tmp_path / 'labels.csv'
    bom.write_bytes(b'\xef\xbb\xbf' + plain.read_bytes())  # as spreadsheets save CSV
    labels = read_labels(bom)
    assert list(labels) == ['ep'] and labels['ep'].frames.tolist() == [0, 1, 2, 3, 9]
    assert main(['evaluate', str(out), '--labels', str(bom)]) == 0
    err = capsys.readouterr().err
    assert "episode 'ep' frame 9" in err and 'has 4 frames' in err
    report = json.loads((out / 'evaluation.json').read_text())
    assert report['unmatched']['label_frames_out_of_range']['examples'] == [['ep', 9]]
