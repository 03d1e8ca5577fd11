"""Empirical false-alarm and detection rates of the threshold rules on synthetic episodes.

Two studies:

- ``coverage_study`` (the rules): nominal episodes are exchangeable random time warps and
  per-patch noise around one common trajectory of patch features, scored against that
  trajectory by an exact per-step nearest distance. Each trial draws fresh calibration and
  held-out episodes (a split into E_A and E_B, or cross-fitted), so the held-out
  false-alarm rate estimates the guarantee's left-hand side.
- ``memory_coverage_study`` (the whole build): each trial draws N synthetic demonstrations
  (features, joint states, stamps), builds and cross-fits a memory exactly as
  build-memory does (``fidel_ros.core.memory.crossfit.cross_fit``: fold memories, the
  filter, the transport scorer), and scores fresh nominal episodes against the memory of all N, as
  the node does. It measures what the theory leaves open: that the memory of all N,
  which the calibration statistics never came from, keeps the false-alarm rate at alpha,
  and how often one calibration draw's rate exceeds alpha, with and without ``delta``.

- ``camera_coverage_study`` (several cameras, one band): each episode is seen by 1, 2 or 3
  cameras, each its own view of one motion (fidel_ros.sim.scores.sample_camera_episode),
  calibrated cross-fitted as build-memory does for several cameras
  (``calibrate_cameras_cross_fitted``: every camera's channels in one fused statistic, one
  band for the robot) and, beside it, one monitor per camera with its own band, the robot
  stopped when any of them alarms. The fused rule should keep alpha per nominal episode for
  the robot; the monitors side by side add up their false alarms.

Run: python -m benchmarks.coverage [--trials N] [--seed S] [--memory | --cameras 1 2 3]
"""

from __future__ import annotations

import argparse
import math
from typing import Sequence

import numpy as np

import torch

from fidel_ros.core.choices import THRESHOLD_RULES
from fidel_ros.core.detection.calibration import (calibrate, calibrate_cameras_cross_fitted,
                                                  calibrate_cross_fitted)
from fidel_ros.core.detection.scoring import scorer_for
from fidel_ros.sim.scores import (camera_tasks, Deviation, make_task, sample_camera_episode,
                                  sample_demonstration, sample_episode)
from fidel_ros.core.memory.crossfit import cross_fit, EncodedEpisode


def coverage_study(alphas: Sequence[float] = (0.05, 0.1, 0.2),
                   rules: Sequence[str] = THRESHOLD_RULES, n_trials: int = 200, seed: int = 0,
                   n_a: int = 20, n_b: int = 20, n_test: int = 10,
                   patch_fraction: float = 0.05,
                   deviation: Deviation = Deviation((7, 8), 1.5),
                   folds: int = 0) -> list[dict]:
    """Per (alpha, rule): held-out nominal episodes with any alarm, and deviated ones.

    ``folds`` 0: a split (E_A ``n_a``, E_B ``n_b`` episodes); else cross-fitted over
    ``n_a + n_b`` episodes in that many folds. Returns rows with alpha, rule,
    false_alarm_rate, false_alarm_stderr (over trials, whose rates are independent),
    detection_rate, n_trials, n_b, n_test.
    """
    task = make_task(seed)
    rng = np.random.default_rng(seed + 1)
    false_alarms = {(a, r): np.zeros(n_trials) for a in alphas for r in rules}
    detections = {(a, r): np.zeros(n_trials) for a in alphas for r in rules}
    for trial in range(n_trials):
        calib = [sample_episode(task, rng) for _ in range(n_a + n_b)]
        nominal = [sample_episode(task, rng) for _ in range(n_test)]
        deviated = [sample_episode(task, rng, deviation=deviation) for _ in range(n_test)]
        for alpha in alphas:
            if folds:
                thresholds = calibrate_cross_fitted(
                    calib, [i % folds for i in range(len(calib))], task.steps, alpha,
                    patch_fraction=patch_fraction)
            else:
                thresholds = calibrate(calib[:n_a], calib[n_a:], task.steps, alpha,
                                       patch_fraction=patch_fraction)
            nominal_dec = [thresholds.decide_episode(e) for e in nominal]
            deviated_dec = [thresholds.decide_episode(e) for e in deviated]
            for rule in rules:
                false_alarms[alpha, rule][trial] = np.mean([d.alarm(rule) for d in nominal_dec])
                detections[alpha, rule][trial] = np.mean([d.alarm(rule) for d in deviated_dec])
    rows = []
    for alpha in alphas:
        for rule in rules:
            rates = false_alarms[alpha, rule]
            rows.append({
                'alpha': alpha, 'rule': rule,
                'false_alarm_rate': float(rates.mean()),
                'false_alarm_stderr': float(rates.std(ddof=1) / np.sqrt(n_trials))
                if n_trials > 1 else float('nan'),
                'detection_rate': float(detections[alpha, rule].mean()),
                'n_trials': n_trials, 'n_b': n_b if not folds else n_a + n_b,
                'n_test': n_test,
            })
    return rows


def _encoded(task, rng, name: str, deviation: Deviation | None = None) -> EncodedEpisode:
    features, joints, stamps = sample_demonstration(task, rng, deviation=deviation)
    return EncodedEpisode(name, torch.from_numpy(features), joints, stamps)


def memory_coverage_study(alpha: float = 0.1, deltas: Sequence[float | None] = (None, 0.1),
                          n_trials: int = 40, seed: int = 0, n_demos: int = 30,
                          n_test: int = 60, folds: int = 10,
                          deviation: Deviation = Deviation((7, 8, 9, 13, 14, 15), 3.0)
                          ) -> list[dict]:
    """Per delta: the false-alarm rate of memories built and cross-fitted from synthetic
    demonstrations, on fresh nominal episodes scored by the memory of all of them.

    Returns rows with delta, false_alarm_rate (mean over trials) and its stderr, the share
    of trials whose rate exceeded alpha (``above_alpha``: for a training-conditional band at
    most about delta), detection_rate, n_trials, n_demos, n_test.
    """
    task = make_task(seed)
    rng = np.random.default_rng(seed + 1)
    rates = {d: np.zeros(n_trials) for d in deltas}
    detected = {d: np.zeros(n_trials) for d in deltas}
    grid = (6, 6)
    for trial in range(n_trials):
        demos = [_encoded(task, rng, f'demo{i:03d}') for i in range(n_demos)]
        fitted = cross_fit(demos, {'name': 'synthetic'}, grid, steps=task.steps,
                           seed=trial, folds=folds)
        scorer = scorer_for(fitted.memory)
        nominal = [_encoded(task, rng, 'nominal') for _ in range(n_test)]
        deviated = [_encoded(task, rng, 'deviated', deviation) for _ in range(n_test // 4)]
        scored = [scorer.score_episode(e.features, e.joints, e.stamps_ns)
                  for e in nominal + deviated]
        for delta in deltas:
            thresholds, _ = fitted.calibrate(alpha, delta=delta)
            alarms = []
            for frames in scored:
                flags = [thresholds.decide(f).cp_fused for f in frames]
                alarms.append(any(flags))
            rates[delta][trial] = np.mean(alarms[:n_test])
            detected[delta][trial] = np.mean(alarms[n_test:])
    rows = []
    for delta in deltas:
        values = rates[delta]
        rows.append({'alpha': alpha, 'delta': delta, 'false_alarm_rate': float(values.mean()),
                     'false_alarm_stderr': float(values.std(ddof=1) / np.sqrt(n_trials))
                     if n_trials > 1 else float('nan'),
                     'above_alpha': float(np.mean(values > alpha)),
                     'detection_rate': float(detected[delta].mean()),
                     'n_trials': n_trials, 'n_demos': n_demos, 'n_test': n_test})
    return rows


def format_memory_table(rows: list[dict]) -> str:
    """Markdown table of memory_coverage_study rows."""
    lines = ['| alpha | delta | false alarms (episodes) | ± s.e. | trials above alpha | '
             'detection |', '|---|---|---|---|---|---|']
    for row in rows:
        delta = 'none' if row['delta'] is None else f"{row['delta']:g}"
        lines.append(f"| {row['alpha']:g} | {delta} | {row['false_alarm_rate']:.3f} | "
                     f"{row['false_alarm_stderr']:.3f} | {row['above_alpha']:.2f} | "
                     f"{row['detection_rate']:.3f} |")
    return '\n'.join(lines)


def camera_coverage_study(cameras: Sequence[int] = (1, 2, 3), alpha: float = 0.1,
                          n_trials: int = 100, seed: int = 0, n_calib: int = 40,
                          folds: int = 10, n_test: int = 20,
                          deviation: Deviation = Deviation((7, 8), 1.5)) -> list[dict]:
    """Per number of cameras: held-out nominal episodes with any alarm of the fused rule
    (one band for the robot) and of one monitor per camera side by side (any alarms), and
    the share of episodes deviated in one camera's view (drawn at random) each flags.

    The third way: one monitor per camera at alpha / N each (the union bound's one
    guarantee). Returns rows with cameras, alpha, {fused,separate,bonferroni}_false_alarm_rate
    and _stderr (over trials), {fused,separate,bonferroni}_detection_rate, n_trials, n_calib,
    n_test.
    """
    rows = []
    for n_cameras in cameras:
        tasks = camera_tasks(seed, n_cameras)
        names = list(tasks)
        steps = next(iter(tasks.values())).steps
        rng = np.random.default_rng(seed + 7 * n_cameras)
        fold_of = [i % folds for i in range(n_calib)]
        rates = {key: np.zeros(n_trials) for key in (
            'fused', 'separate', 'bonferroni', 'fused_detect', 'separate_detect',
            'bonferroni_detect')}
        for trial in range(n_trials):
            calib = [sample_camera_episode(tasks, rng) for _ in range(n_calib)]
            nominal = [sample_camera_episode(tasks, rng) for _ in range(n_test)]
            deviated = [sample_camera_episode(tasks, rng, deviation=deviation,
                                              deviated=names[int(rng.integers(n_cameras))])
                        for _ in range(n_test)]
            robot = calibrate_cameras_cross_fitted(calib, fold_of, steps, alpha)
            alone = {c: calibrate_cross_fitted([e[c] for e in calib], fold_of, steps, alpha)
                     for c in names}
            # The union bound's way to one guarantee: each camera's monitor at alpha / N.
            shared = {c: calibrate_cross_fitted([e[c] for e in calib], fold_of, steps,
                                                alpha / n_cameras) for c in names}

            def fused(episode: dict) -> bool:
                return bool(robot.decide_episode(episode).alarm('cp_fused'))

            def either(monitors: dict, episode: dict) -> bool:
                return any(monitors[c].decide_episode(episode[c]).alarm('cp_fused')
                           for c in names)

            rates['fused'][trial] = np.mean([fused(e) for e in nominal])
            rates['separate'][trial] = np.mean([either(alone, e) for e in nominal])
            rates['bonferroni'][trial] = np.mean([either(shared, e) for e in nominal])
            rates['fused_detect'][trial] = np.mean([fused(e) for e in deviated])
            rates['separate_detect'][trial] = np.mean([either(alone, e) for e in deviated])
            rates['bonferroni_detect'][trial] = np.mean([either(shared, e) for e in deviated])

        def stderr(values: np.ndarray) -> float:
            return float(values.std(ddof=1) / np.sqrt(n_trials)) if n_trials > 1 else math.nan

        rows.append({
            'cameras': n_cameras, 'alpha': alpha,
            'fused_false_alarm_rate': float(rates['fused'].mean()),
            'fused_false_alarm_stderr': stderr(rates['fused']),
            'separate_false_alarm_rate': float(rates['separate'].mean()),
            'separate_false_alarm_stderr': stderr(rates['separate']),
            'bonferroni_false_alarm_rate': float(rates['bonferroni'].mean()),
            'bonferroni_false_alarm_stderr': stderr(rates['bonferroni']),
            'fused_detection_rate': float(rates['fused_detect'].mean()),
            'separate_detection_rate': float(rates['separate_detect'].mean()),
            'bonferroni_detection_rate': float(rates['bonferroni_detect'].mean()),
            'n_trials': n_trials, 'n_calib': n_calib, 'n_test': n_test,
        })
    return rows


def format_camera_table(rows: list[dict]) -> str:
    """Markdown table of camera_coverage_study rows: false alarms per nominal episode (+-
    s.e. over trials) and detection of a deviation in one camera's view."""
    ways = (('fused', 'one band for the robot'), ('separate', 'a monitor per camera at alpha'),
            ('bonferroni', 'a monitor per camera at alpha / N'))
    lines = ['| cameras | ' + ' | '.join(f'false alarms, {w}' for _, w in ways) + ' | '
             + ' | '.join(f'detection, {w}' for _, w in ways) + ' |',
             '|---|' + '---|' * 2 * len(ways)]
    for row in rows:
        cells = [f"{row[k + '_false_alarm_rate']:.3f} +- {row[k + '_false_alarm_stderr']:.3f}"
                 for k, _ in ways] + [f"{row[k + '_detection_rate']:.3f}" for k, _ in ways]
        lines.append(f"| {row['cameras']} | " + ' | '.join(cells) + ' |')
    return '\n'.join(lines)


def format_table(rows: list[dict]) -> str:
    """Markdown table of coverage_study rows."""
    lines = ['| alpha | rule | false alarms (episodes) | ± s.e. | detection (local dev.) |',
             '|---|---|---|---|---|']
    for row in rows:
        lines.append(f"| {row['alpha']:g} | {row['rule']} | {row['false_alarm_rate']:.3f} | "
                     f"{row['false_alarm_stderr']:.3f} | {row['detection_rate']:.3f} |")
    return '\n'.join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--alphas', type=float, nargs='+', default=[0.05, 0.1, 0.2])
    parser.add_argument('--trials', type=int, default=200)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--n-b', type=int, default=20)
    parser.add_argument('--folds', type=int, default=0,
                        help='cross-fit the rules over 20 + N-B episodes in this many folds '
                             '(default 0: a split)')
    parser.add_argument('--memory', action='store_true',
                        help='the memory-level study: build and cross-fit memories')
    parser.add_argument('--cameras', type=int, nargs='+', default=None, metavar='N',
                        help='the several-camera study with these numbers of cameras '
                             '(alpha: the first of --alphas)')
    args = parser.parse_args(argv)
    if args.cameras:
        rows = camera_coverage_study(args.cameras, alpha=args.alphas[0],
                                     n_trials=args.trials, seed=args.seed)
        first = rows[0]
        print(f"{first['n_trials']} trials, {first['n_calib']} demonstrations cross-fitted "
              f"over 10 folds, {first['n_test']} held-out nominal and deviated episodes per "
              f"trial, alpha {first['alpha']:g}")
        print(format_camera_table(rows))
        return
    if args.memory:
        rows = memory_coverage_study(alpha=args.alphas[0], n_trials=args.trials,
                                     seed=args.seed)
        first = rows[0]
        print(f"{first['n_trials']} trials, {first['n_demos']} demonstrations, "
              f"{first['n_test']} held-out nominal episodes per trial")
        print(format_memory_table(rows))
        return
    rows = coverage_study(args.alphas, THRESHOLD_RULES, args.trials, args.seed, n_b=args.n_b,
                          folds=args.folds)
    first = rows[0]
    calibration = (f"{first['n_b']} episodes cross-fitted over {args.folds} folds"
                   if args.folds else f"|E_A| = 20, |E_B| = {first['n_b']}")
    print(f"{first['n_trials']} trials, {calibration}, "
          f"{first['n_test']} held-out nominal and deviated episodes per trial")
    print(format_table(rows))


if __name__ == '__main__':
    main()
