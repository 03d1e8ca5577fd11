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


@pytest.mark.parametrize('option, value', [('--steps', '0'), ('--steps', '-5'),
                                           ('--patches', '0'), ('--features', '0'),
                                           ('--frames', '0'), ('--frames', '-1')])
def test_bench_refuses_a_size_or_count_below_one_in_one_line(capsys, option, value):
    """Each was a traceback after the set-up: ZeroDivisionError, IndexError, or a
    RuntimeError creating a tensor with a negative dimension."""
    with pytest.raises(SystemExit) as refused:
        main(['bench', '--encoder', option, value])
    assert refused.value.code == 2
    err = capsys.readouterr().err
    assert f'argument {option}' in err and f"'{value}' is not a whole number >= 1" in err, err
    assert 'Traceback' not in err


def test_bench_json_into_a_new_folder_is_written_and_a_folder_refused_before_timing(
        tmp_path, capsys, monkeypatch):
    """--json into a folder that did not exist failed with [Errno 2] after every timing
    (minutes at the default sizes), the results lost."""
    out = tmp_path / 'new' / 'deeper' / 'bench.json'
    assert main(['bench', '--steps', '4', '--patches', '4', '--features', '4', '--frames',
                 '1', '--encoder', '--json', str(out)]) == 0
    assert json.loads(out.read_text())['results']
    import fidel_ros.tools.bench as bench

    def no_timing(*args, **kwargs):
        raise AssertionError('timed before the --json destination was checked')
    monkeypatch.setattr(bench, 'matmul_gflops', no_timing)
    capsys.readouterr()
    assert main(['bench', '--encoder', '--json', str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and str(tmp_path) in err and 'folder' in err, err
