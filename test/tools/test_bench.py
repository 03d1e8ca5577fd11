"""`fidel bench --cameras`: a frame set of several cameras timed end to end."""

import json

import pytest

from fidel_ros.tools.cli import main


def test_bench_times_a_frame_set_of_two_cameras(tmp_path, capsys):
    out = tmp_path / 'bench.json'
    assert main(['bench', '--steps', '12', '--patches', '16', '--features', '8',
                 '--frames', '4', '--encoder', 'random-resnet', '--cameras', '1', '2',
                 '--threads', '1', '--json', str(out)]) == 0
    printed = capsys.readouterr().out
    assert '| cameras | T | encoder | encode ms p50 |' in printed
    rows = [r for r in json.loads(out.read_text())['results'] if r['stage'] == 'frame_set']
    assert [(r['cameras'], r['T'], r['encoder']) for r in rows] == \
        [(1, 12, 'random-resnet'), (2, 12, 'random-resnet')]
    for row in rows:
        assert 0 < row['ms_per_frame_set_p50'] <= row['ms_per_frame_set_p95']
        assert row['encode_ms_p50'] > 0 and row['score_ms_p50'] > 0
    with pytest.raises(SystemExit) as refused:
        main(['bench', '--cameras', '0'])
    assert refused.value.code == 2
    assert 'not a number of cameras from 1 to 8' in capsys.readouterr().err
