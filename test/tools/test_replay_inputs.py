"""`fidel replay` over recordings unlike the memory's: frames of another kind of
camera are skipped by the node's rule, never scored."""

import json

import numpy as np
import pytest

from fidel_ros.io.bags import write_episode_bag
from fidel_ros.io.episodes import open_episode
from fidel_ros.io.results import read_results
from fidel_ros.sim.toy import JOINT_NAMES
from fidel_ros.tools.cli import main


def _copy(source_bag, target, **kwargs):
    frames = [(f.stamp_ns, f.rgb, f.joints) for f in open_episode(source_bag)]
    write_episode_bag(target, frames, joint_names=list(JOINT_NAMES), **kwargs)
    return len(frames)


def test_frames_of_another_kind_are_skipped_by_the_nodes_rule(
        toy_scenarios, small_memory_path, tmp_path, capsys):
    source = sorted((toy_scenarios / 'tests').iterdir())[0]
    mono = tmp_path / 'runs' / 'mono'
    n = _copy(source, mono, encoding='mono8')
    bgr = tmp_path / 'runs' / 'bgr'
    _copy(source, bgr, encoding='bgr8')
    out = tmp_path / 'out'
    code = main(['replay', str(mono), str(bgr), '--memory', str(small_memory_path),
                 '-o', str(out), '--quiet', '--device', 'cpu'])
    captured = capsys.readouterr()
    # the mono episode scores no frame: exit 1, with the reason
    assert code == 1, captured.err
    assert 'episode mono scored no frame' in captured.err
    assert 'mono8 frames are mono' in captured.err and 'colour' in captured.err
    manifest = json.loads((out / 'manifest.json').read_text())
    assert manifest['episodes']['mono']['skipped'] == n
    assert manifest['episodes']['bgr']['skipped'] == 0  # bgr8 is colour, like rgb8
    rows = read_results(out / 'scores.csv')
    assert set(rows['episode']) == {'bgr'} and len(rows['frame']) == n


def test_a_memory_with_joints_replayed_without_them_is_warned_about(
        toy_scenarios, small_memory_path, tmp_path, capsys):
    """--joint-topic naming a topic the bag lacks falls back to the image, with one line per
    episode and the count in the manifest; NaN positions are no joint state, as live."""
    from fidel_ros.core.memory.file import load_memory
    from fidel_ros.sim.toy import JOINT_NAMES
    assert load_memory(small_memory_path).joint_dim is not None
    sources = sorted((toy_scenarios / 'tests').iterdir())[:2]
    out = tmp_path / 'out'
    code = main(['replay', *map(str, sources), '--memory', str(small_memory_path), '-o',
                 str(out), '--quiet', '--device', 'cpu', '--joint-topic', '/no_such_topic'])
    err = capsys.readouterr().err
    assert code == 0, err
    lines = [line for line in err.splitlines() if "no joint state topic '/no_such_topic'"
             in line]
    assert len(lines) == 2, err  # one per episode
    assert '/joint_states' in lines[0] and '--joint-topic' in lines[0]
    manifest = json.loads((out / 'manifest.json').read_text())
    for source in sources:
        entry = manifest['episodes'][source.name]
        assert entry['without_joints'] == entry['frames'] > 0
        assert len(entry['warnings']) == 1 and '/no_such_topic' in entry['warnings'][0]
    # NaN positions in some joint states
    frames = [(f.stamp_ns, f.rgb, f.joints) for f in open_episode(sources[0])]
    nan = [(s, rgb, np.full_like(j, np.nan) if i % 4 == 1 else j)
           for i, (s, rgb, j) in enumerate(frames)]
    bag = tmp_path / 'runs' / 'nan_joints'
    write_episode_bag(bag, nan, joint_names=list(JOINT_NAMES))
    code = main(['replay', str(bag), '--memory', str(small_memory_path), '-o',
                 str(tmp_path / 'nan'), '--quiet', '--device', 'cpu'])
    err = capsys.readouterr().err
    n_nan = sum(1 for i in range(len(frames)) if i % 4 == 1)
    assert code == 0 and f'{n_nan} of {len(frames)} frames without a usable joint state' \
        in err and 'NaN' in err, err
    rows = read_results(tmp_path / 'nan' / 'scores.csv')
    lacking = rows['frame'] % 4 == 1
    assert np.isnan(rows['joint_score'][lacking]).all()
    assert np.isfinite(rows['joint_score'][~lacking]).all()


@pytest.mark.parametrize('name', ['scores.csv', 'manifest.json', 'evaluation.json',
                                  'Scores.CSV', '.fidel-replay.lock', '.hidden'])
def test_an_episode_named_like_an_output_file_is_refused_before_any_work(
        toy_scenarios, small_memory_path, tmp_path, capsys, name):
    """OUT/<episode>/ of an episode named scores.csv would be OUT/scores.csv (the run once
    scored it and failed at the end with [Errno 21], leaving no valid manifest)."""
    runs = tmp_path / 'runs'
    source = sorted((toy_scenarios / 'tests').iterdir())[0]
    _copy(source, runs / 'fine')
    _copy(source, runs / name)
    out = tmp_path / 'out'
    code = main(['replay', str(runs), '--memory', str(small_memory_path), '-o', str(out),
                 '--quiet', '--device', 'cpu'])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count('\n') == 1 and f"episode name {name!r}" in err, err
    assert 'rename the recording' in err and str(runs / name) in err, err
    assert not out.exists()  # nothing scored, nothing written, not even the lock


def test_an_output_folder_that_would_replace_a_recording_is_refused(
        toy_scenarios, small_memory_path, tmp_path, capsys):
    """-o the folder holding the bags: OUT/<episode>/ is the bag directory itself, and
    publishing the episode's results replaced it whole, deleting the recording."""
    runs = tmp_path / 'runs'
    source = sorted((toy_scenarios / 'tests').iterdir())[0]
    _copy(source, runs / 'run_a')
    before = sorted(p.name for p in (runs / 'run_a').iterdir())
    code = main(['replay', str(runs / 'run_a'), '--memory', str(small_memory_path),
                 '-o', str(runs), '--quiet', '--device', 'cpu'])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count('\n') == 1 and 'would replace the recording' in err, err
    assert sorted(p.name for p in (runs / 'run_a').iterdir()) == before  # bag intact
    assert not (runs / 'manifest.json').exists()
    # a memory file inside the folder an episode's results would take is kept too
    memory = tmp_path / 'out' / 'run_a' / 'memory.safetensors'
    memory.parent.mkdir(parents=True)
    memory.write_bytes(small_memory_path.read_bytes())
    code = main(['replay', str(runs / 'run_a'), '--memory', str(memory),
                 '-o', str(tmp_path / 'out'), '--quiet', '--device', 'cpu'])
    err = capsys.readouterr().err
    assert code == 2 and 'would replace the input' in err, err
    assert memory.is_file()


def test_an_output_that_is_a_file_is_refused_in_one_line(
        toy_scenarios, small_memory_path, tmp_path, capsys):
    """-o an existing file printed only '[Errno 17] File exists'."""
    target = tmp_path / 'results.txt'
    target.write_text('keep me')
    source = sorted((toy_scenarios / 'tests').iterdir())[0]
    code = main(['replay', str(source), '--memory', str(small_memory_path),
                 '-o', str(target), '--quiet', '--device', 'cpu'])
    err = capsys.readouterr().err
    assert code == 2 and err.count('\n') == 1, err
    assert 'is a file, not a folder' in err and str(target) in err, err
    assert target.read_text() == 'keep me'


def test_labels_that_name_no_episode_replayed_are_warned_about(
        toy_scenarios, small_memory_path, tmp_path, capsys):
    """--labels whose episode names match no episode replayed were silently unused."""
    source = sorted((toy_scenarios / 'tests').iterdir())[0]
    labels = tmp_path / 'labels.csv'
    labels.write_text('episode,frame,anomaly,failure\nother_name,0,0,0\n')
    code = main(['replay', str(source), '--memory', str(small_memory_path), '-o',
                 str(tmp_path / 'out'), '--quiet', '--device', 'cpu', '--labels', str(labels)])
    err = capsys.readouterr().err
    assert code == 0, err
    assert f'the labels name no frame of episode {source.name!r}' in err, err


def test_irregular_header_stamps_are_counted_and_a_zero_one_is_the_bag_time(
        toy_scenarios, small_memory_path, tmp_path, capsys):
    """The node's stamp rule offline (fidel_ros.io.stamps, runtime.frames.EpisodeStamps): a
    repeated and a backward stamp are scored as stamped and counted; a zero one is the
    frame's time in the bag (its log time), joint pairing included; the summary, one
    warning line and the manifest give the counts of each episode."""
    source = sorted((toy_scenarios / 'tests').iterdir())[0]
    frames = [(f.stamp_ns, f.rgb, f.joints) for f in open_episode(source)]
    logged = [stamp for stamp, _, _ in frames]
    header = list(logged)
    header[3] = header[2]                  # the previous frame's stamp again
    header[6] = header[5] - 20_000_000     # 20 ms before the previous frame's
    header[9] = header[10] = 0             # unset
    bag = tmp_path / 'runs' / 'stamps'
    write_episode_bag(bag, frames, joint_names=list(JOINT_NAMES), header_stamps_ns=header)
    out = tmp_path / 'out'
    code = main(['replay', str(bag), str(source), '--memory', str(small_memory_path),
                 '-o', str(out), '--quiet', '--device', 'cpu'])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    entries = json.loads((out / 'manifest.json').read_text())['episodes']
    counts = ('stamps_zero', 'stamps_repeated', 'stamps_backwards')
    assert [entries['stamps'][k] for k in counts] == [2, 1, 1]
    assert [entries[source.name][k] for k in counts] == [0, 0, 0]
    assert len(entries['stamps']['warnings']) == 1, entries['stamps']['warnings']
    warned = [line for line in captured.err.splitlines() if 'irregular header stamps' in line]
    assert len(warned) == 1 and '2 with a zero header stamp' in warned[0], captured.err
    assert 'stamps 2 zero 1 repeated 1 backwards' in captured.out, captured.out
    rows = read_results(out / 'stamps' / 'scores.csv')
    used = [logged[i] if header[i] == 0 else header[i] for i in range(len(frames))]
    assert [int(s) for s in rows['stamp_ns']] == used
    assert np.isfinite(rows['joint_score']).all()  # the zero-stamped frames paired too
