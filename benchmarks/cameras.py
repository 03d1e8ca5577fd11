"""The two-camera study: each camera alone, two monitors side by side, and one monitor of both.

A scene set rendered with a fixed and a wrist view (`fidel sim --cameras fixed,wrist`, or
``generate_scenarios(..., cameras='fixed,wrist')``; the toy tabletop with ``wrist=True``)
is run through the tools a user runs, nothing else:

    fidel build-memory SCENE/demos -o M --image-topic TOPIC [--image-topic TOPIC ...]
    fidel replay SCENE/tests --memory M -o OUT

for the fixed camera alone, the wrist camera alone and both cameras in one memory (one
fused statistic, one band for the robot). Two single-camera monitors side by side are the
join of their replays: a frame alarms when either alarms, its statistic the larger of the
two score/band ratios.

Reported per monitor, from scores.csv against the scene's labels.csv (the `anomaly` column:
the detector's debounced flag, what stops the robot once the semantic filter confirms it):

- frame AUROC of score / band against the anomaly labels, failure-label AUROC against the
  failure labels (benign anomalies as negatives), both also at the demonstrations' pace
  (the episodes of a policy at another pace, OTHER_PACE_KINDS, left out: a camera that
  alarms on every slower run ranks their frames above the anomalies);
- per nominal kind (the demonstrations' pace, slower, faster) the share of episodes with any
  alarm;
- per anomalous kind the episodes caught (an alarm at or after the onset), the median delay
  in frames from the onset, and the episodes that alarmed before their onset; the failed
  tasks flagged.

    python -m benchmarks.cameras --scene /tmp/study2/pp10 --out /tmp/study2/pp10_run
        [--cameras fixed=/camera/image_raw wrist=/wrist/image_raw] [--report REPORT.json]
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import subprocess
import sys
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from sklearn.metrics import roc_auc_score

from fidel_ros.io.labels import EpisodeLabels, read_labels
from fidel_ros.io.results import read_results

DEFAULT_CAMERAS = ('fixed=/camera/image_raw', 'wrist=/wrist/image_raw')
NOMINAL_KINDS = ('nominal', 'slower', 'faster', 'paused', 'slow')
OTHER_PACE_KINDS = ('slower', 'faster', 'paused', 'slow')


def _fidel(*args: str) -> None:
    """Run one `fidel` command as a user would (its own process, one torch thread)."""
    env = dict(os.environ, OMP_NUM_THREADS='1')
    command = [sys.executable, '-m', 'fidel_ros.tools.cli', *args]
    print('+ fidel ' + ' '.join(args), flush=True)
    subprocess.run(command, check=True, env=env)


def run_monitor(scene: Path, out: Path, name: str, topics: Sequence[str]) -> Path:
    """Build the memory of ``topics`` from the scene's demonstrations and replay its tests;
    returns the replay folder (both steps skipped where their output exists)."""
    memory = out / f'memory_{name}.safetensors'
    replay = out / f'replay_{name}'
    if not memory.exists():
        options = [part for topic in topics for part in ('--image-topic', topic)]
        _fidel('build-memory', str(scene / 'demos'), '-o', str(memory), *options,
               '--threads', '1')
    if not (replay / 'manifest.json').exists():
        _fidel('replay', str(scene / 'tests'), '--memory', str(memory), '-o', str(replay),
               '--quiet', '--threads', '1')
    return replay


def _frames(results: Mapping[str, np.ndarray]) -> dict[tuple[str, int], tuple[float, bool]]:
    """(episode, frame) -> (score / band, anomaly flag) of one replay."""
    ratio = results['score'] / results['threshold']
    return {(str(e), int(f)): (float(r), bool(a))
            for e, f, r, a in zip(results['episode'], results['frame'], ratio,
                                  results['anomaly'])}


def either(a: Mapping[tuple[str, int], tuple[float, bool]],
           b: Mapping[tuple[str, int], tuple[float, bool]]
           ) -> dict[tuple[str, int], tuple[float, bool]]:
    """Two monitors side by side: the larger ratio, an alarm where either alarms (frames
    both scored)."""
    return {key: (max(a[key][0], b[key][0]), a[key][1] or b[key][1]) for key in a if key in b}


def metrics(frames: Mapping[tuple[str, int], tuple[float, bool]],
            labels: Mapping[str, EpisodeLabels]) -> dict[str, Any]:
    """Both sides of one monitor's decisions on the labelled frames it scored."""
    ratios, anomaly, failure, demo_pace = [], [], [], []
    kinds: dict[str, dict[str, Any]] = {}
    failed_flagged = failed = 0
    for episode, label in sorted(labels.items()):
        kind = label.kind or 'all'
        scored = [(int(f), frames[(episode, int(f))]) for f in label.frames
                  if (episode, int(f)) in frames]
        if not scored:
            continue
        frame_index = np.array([f for f, _ in scored])
        flags = np.array([flag for _, (_, flag) in scored])
        values = dict(zip(label.frames.tolist(), label.anomaly.tolist()))
        fails = (dict(zip(label.frames.tolist(), label.failure.tolist()))
                 if label.failure is not None else {})
        for f, (ratio, _) in scored:
            ratios.append(ratio)
            anomaly.append(values[f])
            failure.append(fails.get(f, 0))
            demo_pace.append(kind not in OTHER_PACE_KINDS)
        row = kinds.setdefault(kind, {'episodes': 0, 'alarmed': 0, 'caught': 0, 'early': 0,
                                      'delays': []})
        row['episodes'] += 1
        anomalous = label.anomaly.astype(bool)
        if not anomalous.any():
            row['alarmed'] += int(flags.any())
            continue
        onset = label.onset if label.onset is not None else int(label.frames[anomalous][0])
        after = frame_index[(frame_index >= onset) & flags]
        row['early'] += int((flags & (frame_index < onset)).any())
        if after.size:
            row['caught'] += 1
            row['delays'].append(int(after[0] - onset))
        if label.failure is not None and label.failure.any():
            failed += 1
            failed_flagged += int(after.size > 0)
    y = np.array(anomaly)
    z = np.array(failure)
    x = np.array(ratios)
    pace = np.array(demo_pace, dtype=bool)
    for row in kinds.values():
        row['median_delay'] = float(np.median(row['delays'])) if row['delays'] else None
    anomalous_kinds = [r for k, r in kinds.items() if k not in NOMINAL_KINDS]
    return {
        'frames': int(x.size),
        'auroc': _auroc_of(y, x),
        'failure_auroc': _auroc_of(z, x),
        'auroc_demo_pace': _auroc_of(y[pace], x[pace]),
        'failure_auroc_demo_pace': _auroc_of(z[pace], x[pace]),
        'anomalies_caught': sum(r['caught'] for r in anomalous_kinds),
        'anomalies': sum(r['episodes'] for r in anomalous_kinds),
        'failed_flagged': failed_flagged, 'failed': failed,
        'kinds': kinds,
    }


def _auroc_of(labels: np.ndarray, values: np.ndarray) -> float | None:
    """ROC AUC of ``values`` against 0/1 ``labels``; None without both classes."""
    return float(roc_auc_score(labels, values)) if 0 < labels.sum() < labels.size else None


def study(scene: Path, out: Path, cameras: Sequence[str]) -> dict[str, Any]:
    """Run every monitor of the study on one scene set; returns the report."""
    out.mkdir(parents=True, exist_ok=True)
    named = [c.split('=', 1) for c in cameras]
    labels = read_labels(scene / 'labels.csv')
    frames = {}
    for name, topic in named:
        frames[name] = _frames(read_results(run_monitor(scene, out, name, [topic])))
    fused = '+'.join(name for name, _ in named)
    frames[fused] = _frames(read_results(run_monitor(scene, out, 'fused', cameras)))
    report = {name: metrics(f, labels) for name, f in frames.items()}
    if len(named) == 2:
        a, b = (name for name, _ in named)
        report[f'{a} or {b} (two monitors)'] = metrics(either(frames[a], frames[b]), labels)
    return report


def _auroc(value: float | None) -> str:
    return '-' if value is None else f'{value:.3f}'


def format_report(report: Mapping[str, Any]) -> str:
    """Markdown tables of a report."""
    kinds = sorted({k for r in report.values() for k in r['kinds']},
                   key=lambda k: (NOMINAL_KINDS.index(k) if k in NOMINAL_KINDS else 99, k))
    nominal = [k for k in kinds if k in NOMINAL_KINDS]
    anomalous = [k for k in kinds if k not in NOMINAL_KINDS]
    lines = ['| monitor | frame AUROC | failure AUROC | at the demonstrations\' pace: frame / '
             'failure AUROC | anomalies caught | failed tasks flagged | '
             + ' | '.join(f'{k} alarmed' for k in nominal) + ' |',
             '|---|---|---|---|---|---|' + '---|' * len(nominal)]
    for name, r in report.items():
        cells = [f"{r['kinds'][k]['alarmed']}/{r['kinds'][k]['episodes']}"
                 if k in r['kinds'] else '-' for k in nominal]
        lines.append(f"| {name} | {_auroc(r['auroc'])} | {_auroc(r['failure_auroc'])} | "
                     f"{_auroc(r['auroc_demo_pace'])} / "
                     f"{_auroc(r['failure_auroc_demo_pace'])} | "
                     f"{r['anomalies_caught']}/{r['anomalies']} | "
                     f"{r['failed_flagged']}/{r['failed']} | " + ' | '.join(cells) + ' |')
    lines += ['', '| monitor | ' + ' | '.join(anomalous) + ' |',
              '|---|' + '---|' * len(anomalous)]
    for name, r in report.items():
        cells = []
        for k in anomalous:
            row = r['kinds'].get(k)
            if row is None:
                cells.append('')
                continue
            delay = '-' if row['median_delay'] is None else f"{row['median_delay']:.0f}"
            early = f", {row['early']} early" if row['early'] else ''
            cells.append(f"{delay} ({row['caught']}/{row['episodes']}{early})")
        lines.append(f'| {name} | ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--scene', required=True, type=Path,
                        help='a scene set with demos/, tests/ and labels.csv')
    parser.add_argument('--out', required=True, type=Path, help='folder for memories and replays')
    parser.add_argument('--cameras', nargs='+', default=list(DEFAULT_CAMERAS),
                        metavar='NAME=TOPIC')
    parser.add_argument('--report', type=Path, default=None, help='write the report as JSON')
    args = parser.parse_args(argv)
    report = study(args.scene, args.out, args.cameras)
    if args.report:
        args.report.write_text(json.dumps(report, indent=1))
    print(format_report(report))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
