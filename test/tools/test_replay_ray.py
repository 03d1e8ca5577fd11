"""`fidel replay --ray ADDRESS`: episodes as Ray tasks (a real local Ray instance of two
CPUs) give exactly the rows of a serial run, written into the same OUT layout."""

import csv
from pathlib import Path
import shutil
import sys
import tempfile

import ray

from fidel_ros.io.labels import read_labels
from fidel_ros.io.results import read_manifest
from fidel_ros.tools.cli import main
from replay_helpers import sigterm_replay

# Wall-clock time per frame: the only column that may differ between two runs.
TIMING_COLUMNS = {'latency_ms'}


def _rows(path):
    with path.open() as handle:
        return [{k: v for k, v in row.items() if k not in TIMING_COLUMNS}
                for row in csv.DictReader(handle)]


def test_ray_replay_equals_serial(toy_scenarios, small_memory_path, tmp_path, capsys,
                                  monkeypatch):
    labels = toy_scenarios / 'labels.csv'
    scratch = tmp_path / 'tmp'   # where the run makes its workers' scratch folders
    scratch.mkdir()
    monkeypatch.setattr(tempfile, 'tempdir', str(scratch))
    outputs = {}
    for name, extra in (('serial', []), ('ray', ['--ray', 'local', '--jobs', '2'])):
        out = tmp_path / name
        code = main(['replay', str(toy_scenarios / 'tests'), '--memory', str(small_memory_path),
                     '-o', str(out), '--labels', str(labels), '--quiet', '--device', 'cpu']
                    + extra)
        assert code == 0
        outputs[name] = out
    captured = capsys.readouterr()
    assert captured.out.count('replayed 5 episode(s)') == 2
    assert 'Traceback' not in captured.err
    assert not ray.is_initialized()  # the run shut down the instance it started
    assert not list(scratch.iterdir())  # and removed its workers' scratch folders

    serial, on_ray = outputs['serial'], outputs['ray']
    assert len(_rows(serial / 'scores.csv')) == sum(len(lab) for lab in
                                                    read_labels(labels).values()) > 0
    assert _rows(on_ray / 'scores.csv') == _rows(serial / 'scores.csv')  # same order too
    manifests = read_manifest(serial), read_manifest(on_ray)
    assert manifests[1]['status'] == 'complete'
    assert manifests[1]['episodes'] == manifests[0]['episodes']
    for episode in read_labels(labels):
        assert manifests[1]['episodes'][episode]['status'] == 'complete'
        assert _rows(on_ray / episode / 'scores.csv') == _rows(serial / episode / 'scores.csv')
        assert (on_ray / episode / 'plot.png').stat().st_size > 1000
    assert sorted(p.name for p in on_ray.iterdir()) == sorted(p.name for p in serial.iterdir())
    assert not list(on_ray.glob('.*'))  # every staging folder was published


def test_ray_replay_without_ray_is_one_line(toy_scenarios, small_memory_path, tmp_path,
                                            capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, 'ray', None)  # `import ray` raises ImportError
    code = main(['replay', str(toy_scenarios / 'tests'), '--memory', str(small_memory_path),
                 '-o', str(tmp_path / 'out'), '--quiet', '--device', 'cpu', '--ray', 'local'])
    assert code == 2
    err = capsys.readouterr().err
    assert 'Traceback' not in err and err.count('\n') == 1
    assert err.startswith('fidel replay: error: --ray needs the ray package')
    assert 'pip install -r requirements/ray.txt' in err


def test_a_ray_that_cannot_start_leaves_the_previous_result_alone(
        toy_scenarios, small_memory_path, tmp_path, capsys, monkeypatch):
    """--ray refused (no ray package, nothing at the address) had already replaced OUT's
    manifest (every episode 'pending') and emptied OUT/scores.csv of the previous run."""
    out = tmp_path / 'out'
    source = sorted((toy_scenarios / 'tests').iterdir())[0]
    assert main(['replay', str(source), '--memory', str(small_memory_path), '-o', str(out),
                 '--quiet', '--device', 'cpu']) == 0
    before = {name: (out / name).read_bytes() for name in ('manifest.json', 'scores.csv')}
    monkeypatch.setitem(sys.modules, 'ray', None)  # `import ray` raises ImportError
    capsys.readouterr()
    code = main(['replay', str(source), '--memory', str(small_memory_path), '-o', str(out),
                 '--quiet', '--device', 'cpu', '--ray', 'local'])
    assert code == 2 and '--ray needs the ray package' in capsys.readouterr().err
    assert {name: (out / name).read_bytes() for name in before} == before


def test_ray_replay_at_an_address_nothing_answers_is_one_line(toy_scenarios, small_memory_path,
                                                              tmp_path, capsys):
    for address in ('127.0.0.1:1', 'ray://127.0.0.1:1'):
        code = main(['replay', str(toy_scenarios / 'tests'), '--memory', str(small_memory_path),
                     '-o', str(tmp_path / 'out'), '--quiet', '--device', 'cpu', '--ray', address])
        assert code == 2
        err = capsys.readouterr().err
        assert 'Traceback' not in err and err.count('\n') == 1
        assert err.startswith(f'fidel replay: error: --ray {address}: nothing answers at '
                              '127.0.0.1:1') and 'ray start --head' in err
    assert not ray.is_initialized()


def test_interrupted_ray_replay_marks_the_rest(toy_scenarios, small_memory_path, tmp_path):
    """SIGTERM once an episode is published: outstanding tasks are cancelled, Ray is shut
    down, and the manifest marks every episode that did not arrive as incomplete."""
    out = tmp_path / 'out'
    names = sorted(read_labels(toy_scenarios / 'labels.csv'))
    # the run's temporary folder (short: Ray's sockets go there, and a socket path is short)
    scratch = Path(tempfile.mkdtemp(prefix='fr-'))
    try:
        # The slowed VLM keeps the tasks running; stop once one episode is published.
        sigterm_replay(toy_scenarios / 'tests', small_memory_path, out,
                       ['--ray', 'local', '--jobs', '2'],
                       lambda manifest: any(e.get('status') == 'complete'
                                            for e in manifest['episodes'].values()),
                       env={'TMPDIR': str(scratch)})
        assert not list(scratch.glob('fidel-replay-ray-*'))  # the workers' scratch: removed
    finally:
        shutil.rmtree(scratch, ignore_errors=True)

    manifest = read_manifest(out)
    assert manifest['status'] == 'interrupted'
    status = {n: e['status'] for n, e in manifest['episodes'].items()}
    complete = [n for n in names if status[n] == 'complete']
    assert complete and len(complete) < len(names)
    assert [status[n] for n in names[len(complete):]][0] == 'interrupted'
    assert all(status[n] == 'pending' for n in names[len(complete) + 1:])
    for n in names:  # only what arrived was published
        assert (out / n / 'scores.csv').is_file() == (n in complete)
    with (out / 'scores.csv').open() as handle:
        assert {row['episode'] for row in csv.DictReader(handle)} == set(complete)
