"""`fidel demo --small`: the main job end to end, at reduced size, in a real subprocess."""

import json
import re
import subprocess
import sys

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.ros]


def test_small_demo_runs_end_to_end(tmp_path, ros_env):
    out = tmp_path / 'demo'
    result = subprocess.run(
        [sys.executable, '-m', 'fidel_ros.tools.cli', 'demo', '--small', '-o', str(out)],
        env=ros_env, capture_output=True, text=True, timeout=1500)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    text = result.stdout
    live = [line for line in text.splitlines() if line.startswith('  live ')]
    assert len(live) == 2, text[-3000:]
    nominal_line, failure_line = live
    assert 'stop service calls: 0' in nominal_line, 'the nominal episode must not stop'
    assert re.search(r'failure latched: at frame \d+', failure_line), failure_line
    assert 'stop service calls: 1' in failure_line
    scored, played = map(int, re.search(r'(\d+)/(\d+) frames scored live',
                                        failure_line).groups())
    assert 0 < scored <= played
    assert re.search(r'first anomaly at frame \d+ \(labelled onset: frame \d+\)',
                     failure_line)
    # beside each live episode, replay's decision on it: the same when no frame was dropped
    # live (frames dropped at the recorded rate are said on the live line)
    offline = [line for line in text.splitlines() if line.startswith('  offline ')]
    assert len(offline) == 2, text[-3000:]
    for live_line, offline_line in zip(live, offline):
        if '(0 dropped)' in live_line:
            assert 'the same decision as live' in offline_line, (live_line, offline_line)
    report = json.loads((out / 'replay' / 'evaluation.json').read_text())
    assert report['overall']['score']['auroc'] > 0.6
    assert (out / 'memory.safetensors').is_file()
    assert list((out / 'replay').glob('*/plot.png'))
    assert list((out / 'replay').glob('*/heatmap.mp4'))
