"""Empirical false-alarm and detection rates of the threshold rules on synthetic episodes.

Nominal episodes are exchangeable: random time warps and per-patch noise around one common
trajectory of patch features, scored against that trajectory (the memory) by an exact
per-step nearest distance (D_A = min over steps of the mean patch distance, heatmap = the
patch distances at t_min). Each trial draws fresh E_A, E_B and held-out episodes, so the
held-out false-alarm rate estimates the conformal guarantee's left-hand side.

Run: python -m benchmarks.coverage [--trials N] [--seed S]
"""

from __future__ import annotations

import argparse
from typing import Sequence

import numpy as np

from fidel_ros.core.choices import THRESHOLD_RULES
from fidel_ros.core.calibration import calibrate
from fidel_ros.sim.scores import Deviation, make_task, sample_episode


def coverage_study(alphas: Sequence[float] = (0.05, 0.1, 0.2),
                   rules: Sequence[str] = THRESHOLD_RULES, n_trials: int = 200, seed: int = 0,
                   n_a: int = 20, n_b: int = 20, n_test: int = 10,
                   patch_fraction: float = 0.05,
                   deviation: Deviation = Deviation((7, 8), 1.5)) -> list[dict]:
    """Per (alpha, rule): held-out nominal episodes with any alarm, and deviated ones.

    Returns rows with alpha, rule, false_alarm_rate, false_alarm_stderr (over trials, whose
    rates are independent), detection_rate, n_trials, n_b, n_test.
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
                'n_trials': n_trials, 'n_b': n_b, 'n_test': n_test,
            })
    return rows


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
    args = parser.parse_args(argv)
    rows = coverage_study(args.alphas, THRESHOLD_RULES, args.trials, args.seed, n_b=args.n_b)
    first = rows[0]
    print(f"{first['n_trials']} trials, |E_A| = 20, |E_B| = {first['n_b']}, "
          f"{first['n_test']} held-out nominal and deviated episodes per trial")
    print(format_table(rows))


if __name__ == '__main__':
    main()
