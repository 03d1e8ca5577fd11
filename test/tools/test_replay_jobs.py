"""`fidel replay --jobs N`: episodes in N processes give exactly the rows of a serial run."""

import csv

from fidel_ros.tools.cli import main
from fidel_ros.io.labels import read_labels

# Wall-clock time per frame: the only column that may differ between two runs.
TIMING_COLUMNS = {'latency_ms'}


def _rows(path):
    with path.open() as handle:
        return [{k: v for k, v in row.items() if k not in TIMING_COLUMNS}
                for row in csv.DictReader(handle)]


def test_parallel_replay_equals_serial(toy_scenarios, small_memory_path, tmp_path, capsys):
    outputs = {}
    for jobs in (1, 2):
        out = tmp_path / f'jobs{jobs}'
        code = main(['replay', str(toy_scenarios / 'tests'), '--memory', str(small_memory_path),
                     '-o', str(out), '--labels', str(toy_scenarios / 'labels.csv'), '--quiet',
                     '--device', 'cpu', '--jobs', str(jobs)])
        assert code == 0
        outputs[jobs] = out
    printed = capsys.readouterr().out
    assert printed.count('replayed 5 episode(s)') == 2
    serial, parallel = (_rows(outputs[j] / 'scores.csv') for j in (1, 2))
    assert len(serial) == sum(len(lab) for lab in read_labels(toy_scenarios / 'labels.csv')
                              .values()) > 0
    assert parallel == serial  # the same rows in the same (episode) order
    for episode in read_labels(toy_scenarios / 'labels.csv'):
        assert _rows(outputs[2] / episode / 'scores.csv') == \
            _rows(outputs[1] / episode / 'scores.csv')
        assert (outputs[2] / episode / 'plot.png').stat().st_size > 1000


def test_parallel_replay_errors_are_one_line(toy_scenarios, tmp_path, capsys):
    code = main(['replay', str(toy_scenarios / 'tests'), '--memory', str(tmp_path / 'none'),
                 '-o', str(tmp_path / 'out'), '--quiet', '--jobs', '2'])
    assert code == 2
    err = capsys.readouterr().err
    assert 'Traceback' not in err and err.count('\n') == 1 and 'none' in err
    assert main(['replay', str(toy_scenarios / 'tests'), '--memory', str(tmp_path / 'none'),
                 '-o', str(tmp_path / 'out'), '--quiet', '--jobs', '0']) == 2
    assert '--jobs must be at least 1' in capsys.readouterr().err


def test_a_worker_that_dies_ends_the_run_with_an_error_not_a_hang(toy_scenarios,
                                                                  small_memory_path, tmp_path):
    """A --jobs worker killed mid-run (the OOM killer, a crash) is an error naming the
    episode, exit 2 at once; the run does not wait for the lost episode for ever."""
    import os
    from pathlib import Path
    import signal
    import subprocess
    import sys
    import time
    from fidel_ros.io.results import read_manifest
    from replay_helpers import SLOW_VLM
    out = tmp_path / 'out'
    env = {**os.environ, 'OMP_NUM_THREADS': '1', 'PYTHONUNBUFFERED': '1'}
    proc = subprocess.Popen(
        [sys.executable, '-m', 'fidel_ros.tools.cli', 'replay', str(toy_scenarios / 'tests'),
         '--memory', str(small_memory_path), '-o', str(out), '--quiet', '--device', 'cpu',
         '--jobs', '2', *SLOW_VLM], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True)
    try:
        deadline = time.monotonic() + 120
        workers: list[int] = []
        while time.monotonic() < deadline and not workers and proc.poll() is None:
            children = Path(f'/proc/{proc.pid}/task/{proc.pid}/children')
            pids = [int(p) for p in children.read_text().split()] if children.exists() else []
            # the workers run multiprocessing's spawn_main (its resource tracker does not)
            pids = [p for p in pids
                    if b'spawn_main' in Path(f'/proc/{p}/cmdline').read_bytes()]
            manifest = read_manifest(out) if (out / 'manifest.json').is_file() else None
            if manifest and manifest['status'] == 'running' and pids:
                workers = pids
            time.sleep(0.05)
        assert workers, proc.communicate(timeout=60)
        time.sleep(1.0)
        os.kill(workers[0], signal.SIGKILL)  # one worker, as the OOM killer would
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 2, err
    assert 'a --jobs worker process died while replaying' in err and 'Traceback' not in err
    assert read_manifest(out)['status'] != 'complete'
