"""`fidel replay` over recordings unlike the memory's (issue 21): frames of another kind of
camera are skipped by the node's rule, never scored."""

import json

from fidel_ros.io.bags import write_episode_bag
from fidel_ros.io.episodes import open_episode
from fidel_ros.io.results import read_results
from fidel_ros.tools.cli import main


def _copy(source_bag, target, **kwargs):
    frames = [(f.stamp_ns, f.rgb, f.joints) for f in open_episode(source_bag)]
    write_episode_bag(target, frames, **kwargs)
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
