"""One `fidel replay` writes an OUT at a time: a second run into the same
OUT is refused at once, naming the first, and the first's result stays complete; a crashed
holder leaves no stale lock."""

import csv
import json
import os
from pathlib import Path
import signal
import socket
import subprocess
import sys
import time

from fidel_ros.io.labels import read_labels
from fidel_ros.io.results import LOCK_FILE, read_manifest
from fidel_ros.tools.cli import main
from replay_helpers import SLOW_VLM


def _replay_process(episodes: Path, memory: Path, out: Path, *extra: str) -> subprocess.Popen:
    env = {**os.environ, 'OMP_NUM_THREADS': '1', 'PYTHONUNBUFFERED': '1'}
    return subprocess.Popen(
        [sys.executable, '-m', 'fidel_ros.tools.cli', 'replay', str(episodes), '--memory',
         str(memory), '-o', str(out), '--quiet', '--device', 'cpu', *extra],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_holder(out: Path, proc: subprocess.Popen, timeout: float = 60) -> dict:
    """The holder record once ``proc`` has written it into OUT's lock file."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            holder = json.loads((out / LOCK_FILE).read_text())
            if holder.get('pid') == proc.pid:
                return holder
        except (OSError, ValueError):
            pass
        time.sleep(0.02)
    raise AssertionError(f'{proc.pid} never took the lock on {out} (exit {proc.poll()})')


def _wait_for_running(out: Path, proc: subprocess.Popen, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        manifest = read_manifest(out) if (out / 'manifest.json').is_file() else None
        if manifest and manifest['status'] == 'running':
            return
        time.sleep(0.05)
    raise AssertionError(f'the replay never ran (exit {proc.poll()})')


def test_a_second_replay_into_the_same_out_is_refused(toy_scenarios, small_memory_path,
                                                      tmp_path):
    out = tmp_path / 'out'
    tests = toy_scenarios / 'tests'
    # the first run: --jobs 2 (its worker processes must not take or drop the lock) and a
    # slow VLM, so that it is still running when the second starts
    first = _replay_process(tests, small_memory_path, out, '--jobs', '2', *SLOW_VLM)
    try:
        _wait_for_running(out, first)  # it has begun writing OUT
        holder = _wait_for_holder(out, first)
        started = time.monotonic()
        second = subprocess.run(
            [sys.executable, '-m', 'fidel_ros.tools.cli', 'replay', str(tests), '--memory',
             str(small_memory_path), '-o', str(out), '--quiet', '--device', 'cpu'],
            capture_output=True, text=True, timeout=120)
        refused_after = time.monotonic() - started
        assert first.poll() is None, 'the first run ended before the second started'
        assert second.returncode == 2, second.stderr
        lines = second.stderr.strip().splitlines()
        assert len(lines) == 1, second.stderr
        assert lines[0].startswith('fidel replay: error: ')
        assert f'pid {first.pid}' in lines[0] and socket.gethostname() in lines[0]
        assert holder['started'] in lines[0] and 'Traceback' not in second.stderr
        print(f'second run refused {refused_after:.2f} s after it started')
        _, err = first.communicate(timeout=300)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    assert first.returncode == 0, err
    manifest = read_manifest(out)
    assert manifest['status'] == 'complete'
    labels = read_labels(toy_scenarios / 'labels.csv')
    assert {n: e['status'] for n, e in manifest['episodes'].items()} == \
        {n: 'complete' for n in labels}
    with (out / 'scores.csv').open(newline='') as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == sum(len(lab) for lab in labels.values()) > 0
    assert not (out / LOCK_FILE).exists()
    assert not list(out.glob('.*'))


def test_a_killed_replay_leaves_no_stale_lock(toy_scenarios, small_memory_path, tmp_path,
                                              capsys):
    out = tmp_path / 'out'
    episode = sorted((toy_scenarios / 'tests').iterdir())[0]
    first = _replay_process(episode, small_memory_path, out, *SLOW_VLM)
    try:
        _wait_for_holder(out, first)
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=30)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    assert (out / LOCK_FILE).exists()  # the file stays, the kernel dropped the lock
    assert main(['replay', str(episode), '--memory', str(small_memory_path), '-o', str(out),
                 '--quiet', '--device', 'cpu']) == 0
    assert read_manifest(out)['status'] == 'complete'
    assert not (out / LOCK_FILE).exists()


def test_a_refused_replay_leaves_no_folder(tmp_path, capsys):
    """A run that fails its checks leaves no empty OUT behind (the lock created it)."""
    out = tmp_path / 'never'
    assert main(['replay', str(tmp_path / 'no_such_bag'), '--memory', str(tmp_path / 'none'),
                 '-o', str(out), '--quiet']) == 2
    assert not out.exists()
