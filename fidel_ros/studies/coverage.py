"""Empirical false-alarm and detection rates of the threshold rules on synthetic episodes.

Nominal episodes are exchangeable: random time warps and per-patch noise around one common
trajectory of patch features, scored against that trajectory (the memory) by an exact
per-step nearest distance (D_A = min over steps of the mean patch distance, heatmap = the
patch distances at t_min). Each trial draws fresh E_A, E_B and held-out episodes, so the
held-out false-alarm rate estimates the conformal guarantee's left-hand side.

Run: python -m fidel_ros.studies.coverage [--trials N] [--seed S]
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from fidel_ros.conformal import RULES, EpisodeScores, calibrate


@dataclass(frozen=True)
class SyntheticTask:
    """A common trajectory of patch features (T, P, F) with a noise level per patch (P,)."""

    trajectory: np.ndarray
    patch_noise: np.ndarray

    @property
    def steps(self) -> int:
        return int(self.trajectory.shape[0])

    @property
    def n_patches(self) -> int:
        return int(self.trajectory.shape[1])


@dataclass(frozen=True)
class Deviation:
    """A localised anomaly: from progress `start` on, the given patches move by
    `magnitude` times their noise std in every feature."""

    patches: tuple[int, ...]
    magnitude: float
    start: float = 0.5


def make_task(seed: int, steps: int = 16, n_patches: int = 36,
              features: int = 8) -> SyntheticTask:
    rng = np.random.default_rng(seed)
    trajectory = np.cumsum(rng.normal(0.0, 0.2, (steps, n_patches, features)), axis=0)
    return SyntheticTask(trajectory, rng.uniform(0.15, 0.45, n_patches))


def score_features(task: SyntheticTask, features: np.ndarray,
                   name: str = '') -> EpisodeScores:
    """Exact per-step nearest-distance scores of features (N, P, F) against the trajectory."""
    traj = task.trajectory
    sq = (np.einsum('npf,npf->np', features, features)[:, None]
          + np.einsum('tpf,tpf->tp', traj, traj)[None]
          - 2 * np.matmul(features.transpose(1, 0, 2), traj.transpose(1, 2, 0)).transpose(1, 2, 0))
    cost = np.sqrt(np.maximum(sq, 0.0) / features.shape[-1])  # (N, T, P)
    per_step = cost.mean(axis=-1)
    t_min = np.argmin(per_step, axis=1)
    frames = np.arange(features.shape[0])
    return EpisodeScores(per_step[frames, t_min], t_min,
                         cost[frames, t_min].astype(np.float32), name)


def sample_episode(task: SyntheticTask, rng: np.random.Generator,
                   length: tuple[int, int] = (24, 40), warp: float = 0.5,
                   deviation: Deviation | None = None, name: str = '') -> EpisodeScores:
    """One scored episode: random length and speed profile, noise, optional deviation."""
    n = int(rng.integers(length[0], length[1] + 1))
    speed = np.exp(warp * rng.normal(size=n - 1))
    progress = np.concatenate([[0.0], np.cumsum(speed)])
    progress = (progress / progress[-1]) ** np.exp(0.3 * rng.normal())
    position = progress * (task.steps - 1)
    lo = np.minimum(np.floor(position).astype(int), task.steps - 2)
    frac = (position - lo)[:, None, None]
    features = task.trajectory[lo] * (1 - frac) + task.trajectory[lo + 1] * frac
    features = features + rng.normal(size=features.shape) * task.patch_noise[None, :, None]
    if deviation is not None:
        patches = list(deviation.patches)
        signs = rng.choice([-1.0, 1.0], (len(patches), features.shape[-1]))
        offset = deviation.magnitude * task.patch_noise[patches, None] * signs
        late = progress >= deviation.start
        features[np.ix_(late, patches)] += offset
    scored = score_features(task, features, name)
    # Joint deviation at the aligned step: RMS of 7 standard normals, wider mid-task (the
    # fused rule's second channel).
    spread = 1.0 + 0.5 * np.sin(np.pi * scored.t_min / max(task.steps - 1, 1))
    scored.joint_scores = np.sqrt(np.mean(rng.normal(size=(n, 7)) ** 2, axis=1)) * spread
    scored.regress = (np.maximum.accumulate(scored.t_min) - scored.t_min).astype(np.float64)
    return scored


def coverage_study(alphas: Sequence[float] = (0.05, 0.1, 0.2),
                   rules: Sequence[str] = RULES, n_trials: int = 200, seed: int = 0,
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
    rows = coverage_study(args.alphas, RULES, args.trials, args.seed, n_b=args.n_b)
    first = rows[0]
    print(f"{first['n_trials']} trials, |E_A| = 20, |E_B| = {first['n_b']}, "
          f"{first['n_test']} held-out nominal and deviated episodes per trial")
    print(format_table(rows))


if __name__ == '__main__':
    main()
