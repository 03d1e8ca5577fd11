"""A `fidel replay` process that a test stops with SIGTERM once OUT looks a given way."""

import os
from pathlib import Path
import signal
import subprocess
import sys
import time
from typing import Callable

from fidel_ros.io.results import read_manifest

# A VLM of 0.4 s per call (the VLM-only baseline asks every 5th frame) slows the replay, so
# that the signal lands while episodes are still being scored.
SLOW_VLM = ['--vlm-baseline', '--vlm', 'fixed', '--vlm-fixed-verdict', 'benign',
            '--vlm-fixed-delay', '0.4', '--vlm-cooldown', '0', '--vlm-timeout', '5']


def sigterm_replay(episodes: Path, memory: Path, out: Path, extra: list[str],
                   ready: Callable[[dict], bool], timeout: float = 240,
                   env: dict[str, str] | None = None) -> str:
    """Run `fidel replay EPISODES --memory MEMORY -o OUT *extra` with the slow VLM (and
    the variables ``env`` besides ours), send SIGTERM once ``ready(manifest)`` holds, and
    return its stderr after checking that it stopped as a SIGTERM should (status 143, one
    message, no traceback)."""
    env = {**os.environ, 'OMP_NUM_THREADS': '1', 'PYTHONUNBUFFERED': '1', **(env or {})}
    proc = subprocess.Popen(
        [sys.executable, '-m', 'fidel_ros.tools.cli', 'replay', str(episodes),
         '--memory', str(memory), '-o', str(out), '--quiet', '--device', 'cpu', *extra,
         *SLOW_VLM],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and proc.poll() is None:
            manifest = read_manifest(out)
            if manifest and manifest['status'] == 'running' and ready(manifest):
                break
            time.sleep(0.05)
        assert proc.poll() is None, 'the replay ended before it could be interrupted'
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert 'stopped by SIGTERM' in err and 'Traceback' not in err
    return err
