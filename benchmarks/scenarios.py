"""Scenario study: FIDeL (full and tracked) against two baselines on rendered episodes.

For each scene set (Meta-World via ``fidel sim``, and the toy tabletop with its 'put back'
failure) it builds and cross-fits a memory with ``fidel_ros.core.memory.crossfit.cross_fit``
(what build-memory does; the full and tracked searches are benchmarks.searches'), encodes
every test episode once and scores it with FIDeL full, FIDeL tracked, the PatchCore-style
and the PaDiM-style baselines (benchmarks.baselines), at demo speed and time-warped:

- ``1x``: the episode as recorded;
- ``2x``: every second frame;
- ``0.5x``: every frame twice (frame duplication: a still robot between frames, not a
  slower motion; the Meta-World 'slow' kind is a really slower execution);
- ``pause``: at 30 % of the episode the frame is held for 40 % of its length (a robot that
  hesitates, then carries on: a non-uniform warp).

Warps re-index the encoded frames. The full search, PatchCore and the frame features are
framewise, so their warped results are the 1x results re-indexed; the tracked search and
the phase-indexed baseline are run again on each warped sequence.

Reported per scene set: frame AUROC and F1 at the optimal threshold per anomaly kind
(frames of that kind's episodes pooled with those of the nominal test episodes); TPR, TNR
and balanced accuracy of each threshold rule; episode-level false-alarm rates on nominal
test episodes against alpha; memory_step agreement on nominal frames. For the default detector
(filter search, cp_fused) also both sides of the decision: per nominal kind (demo pace
and the executions of another pace: slow, slower, faster, paused) the share of episodes
alarmed with its standard error, and per anomaly kind the detection delay from the
labelled onset to the first alarm (median and 90th percentile, frames and seconds, missed
episodes) and the channel that led at the first alarm (benchmarks.delays).

Run: python -m benchmarks.scenarios --out DIR [--demos N --tests N --size S --seed S]
     [--nominal N --speed-tests N --per-kind N] [--metaworld-dir DIR --toy-dir DIR]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence, cast

import numpy as np
import torch
from scipy.stats import spearmanr
from sklearn.metrics import confusion_matrix, precision_recall_curve, roc_auc_score
from tqdm import tqdm

from fidel_ros.errors import FidelError
from fidel_ros.tools.build import encode_episode
from fidel_ros.core.choices import (DEFAULT_IMAGE_TOPIC, DEFAULT_JOINT_TOPIC, DEFAULT_RULE,
                                    DEFAULT_SEARCH, THRESHOLD_RULES)
from fidel_ros.core.detection.conformal import EpisodeScores, min_calibration_size
from fidel_ros.core.detection.fusion import RobotThresholds
from fidel_ros.io.episodes import EpisodeSource, find_episodes
from fidel_ros.io.labels import read_labels
from fidel_ros.core.encoders.backbones import build_encoder
from fidel_ros.core.encoders.encoder import Encoder
from fidel_ros.core.memory.crossfit import cross_fit, EncodedEpisode, MIN_DEMONSTRATIONS
from fidel_ros.core.memory.memory import Memory
from fidel_ros.core.memory.statistics import align_to_steps
from fidel_ros.core.detection.scoring import Scorer, scorer_for
from fidel_ros.core.memory.file import save_memory
from fidel_ros.core.detection.threshold_state import calibration_to_state
from benchmarks.baselines import (padim_scores, patch_bank, patchcore_scores,
                                  phase_steps)
from benchmarks.delays import (CHANNEL_TITLES, detection_delay, first_alarm, format_share,
                               fused_channels, leading_channel, share, summarize_delays)
from benchmarks.searches import SearchScorer, STUDY_SEARCHES

WARPS = ('1x', '2x', '0.5x', 'pause')
METHODS = ('fidel_fused', 'fidel_filter', 'fidel_tracked', 'fidel_full', 'patchcore',
           'padim_length', 'padim_pace')
# fidel_fused scores a frame by the cp_fused statistic (the default rule) of the filter; the
# other FIDeL methods by D_A, the transport cost at their aligned step.
METHOD_TITLES = {
    'fidel_fused': 'FIDeL fused (default)', 'fidel_filter': 'FIDeL filter D_A',
    'fidel_tracked': 'FIDeL tracked', 'fidel_full': 'FIDeL full',
    'patchcore': 'PatchCore-style', 'padim_length': 'PaDiM-style (knows length)',
    'padim_pace': 'PaDiM-style (demo pace)',
}
# Test kinds without anomalous frames: the nominal episodes at the demos' pace and the
# executions at another pace (the task succeeding, labelled nominal).
NOMINAL_KINDS = ('nominal', 'slow', 'slower', 'faster', 'paused')
# The cycle of --tests (kept as it was, so that earlier sets regenerate identically).
METAWORLD_KINDS = ('distractor', 'lighting', 'drop', 'miss', 'slow', 'knocked', 'wrong_target',
                   'put_back', 'passerby', 'shake')
# With per-kind counts (--nominal, --speed-tests, --per-kind): the nominal kinds of another
# pace and the anomaly kinds.
METAWORLD_SPEED_KINDS = ('slower', 'faster', 'paused', 'slow')
METAWORLD_ANOMALY_KINDS = tuple(k for k in METAWORLD_KINDS if k not in NOMINAL_KINDS)
# Toy kinds, including the benign passerby and shake; failed tasks run to 2x the length.
TOY_KINDS = ('foreign_object', 'light_change', 'displaced_object', 'put_back', 'wrong_target',
             'passerby', 'shake')
TOY_SPEED_KINDS = ('slower', 'faster', 'paused')
SWEEP_ALPHAS = (0.05, 0.1, 0.2, 0.3)


class StudyError(FidelError, ValueError):
    """A scenario folder or setting the study cannot use; the message says what to fix."""


def warp_indices(n_frames: int, warp: str) -> np.ndarray:
    """Indices into the recorded frames that make the time-warped episode."""
    if n_frames < 1:
        raise StudyError('an episode without frames cannot be warped')
    frames = np.arange(n_frames)
    if warp == '1x':
        return frames
    if warp == '2x':
        return frames[::2]
    if warp == '0.5x':
        return np.repeat(frames, 2)
    if warp == 'pause':
        at = int(round(0.3 * (n_frames - 1)))
        hold = np.full(int(round(0.4 * n_frames)), at)
        return np.concatenate([frames[:at + 1], hold, frames[at + 1:]])
    raise StudyError(f'unknown warp {warp!r}; choose one of {", ".join(WARPS)}')


class CachingEncoder:
    """Delegates to an encoder and remembers each frame's features, so that the memory
    build and the study encode every demonstration frame only once."""

    def __init__(self, encoder: Encoder) -> None:
        self.encoder = encoder
        self._cache: dict[bytes, torch.Tensor] = {}

    def __getattr__(self, name: str) -> Any:
        return getattr(self.encoder, name)

    def encode(self, frames: np.ndarray | Sequence[np.ndarray]) -> torch.Tensor:
        keys = [hashlib.blake2b(np.ascontiguousarray(f).tobytes(), digest_size=16).digest()
                + str(f.shape).encode() for f in frames]
        missing = [i for i, key in enumerate(keys) if key not in self._cache]
        if missing:
            encoded = self.encoder.encode(np.stack([frames[i] for i in missing])).cpu()
            for i, features in zip(missing, encoded):
                self._cache[keys[i]] = features
        return torch.stack([self._cache[key] for key in keys])


@dataclass
class TestEpisode:
    name: str
    kind: str
    features: torch.Tensor      # (N, P, F), reduced like the memory
    anomaly: np.ndarray         # (N,) 0/1
    failure: np.ndarray         # (N,) 0/1: the task is failing (benign anomalies are 0)
    joints: np.ndarray | None = None   # (N, J)
    frame_period_ns: int = 50_000_000  # the camera's frame period (median stamp difference)

    def warped(self, warp: str) -> tuple[torch.Tensor, np.ndarray | None, np.ndarray]:
        """Features, joints and stamps of the time-warped episode: the robot runs at another
        speed, the camera at its own rate, so stamps stay one frame period apart."""
        index = warp_indices(len(self.features), warp)
        joints = None if self.joints is None else self.joints[index]
        stamps = np.arange(len(index), dtype=np.int64) * self.frame_period_ns + 1
        return self.features[torch.as_tensor(index)], joints, stamps


@dataclass
class WarpedScores:
    """One method's output on one warped episode."""

    scores: np.ndarray          # (n,)
    steps: np.ndarray | None    # (n,) aligned memory step (memory_step or phase), None if timeless
    heatmaps: np.ndarray | None  # (n, P)
    joint_scores: np.ndarray | None = None  # (n,) joint deviation at the aligned step
    regress: np.ndarray | None = None       # (n,) steps behind the furthest step so far
    place: np.ndarray | None = None         # (n,) same-location deviation


def _episode_scores(scorer: Scorer, features: torch.Tensor, joints: np.ndarray | None = None,
                    stamps_ns: np.ndarray | None = None) -> WarpedScores:
    frames = scorer.score_episode(features, joints, stamps_ns)
    return WarpedScores(np.array([f.score for f in frames]),
                        np.array([f.memory_step for f in frames], dtype=np.int64),
                        np.stack([f.heatmap for f in frames]),
                        np.array([f.joint_score for f in frames], dtype=np.float64),
                        np.array([f.regress for f in frames], dtype=np.float64),
                        np.array([f.place for f in frames], dtype=np.float64))


def _steps_of(result: WarpedScores) -> np.ndarray:
    """The aligned steps of a method that aligns (every method _tmin compares does)."""
    if result.steps is None:
        raise StudyError('a method without aligned steps has no phase agreement')
    return result.steps


def _as_episode_scores(result: WarpedScores, name: str = '') -> EpisodeScores:
    assert result.steps is not None and result.heatmaps is not None
    return EpisodeScores(result.scores, result.steps, result.heatmaps, name,
                         joint_scores=result.joint_scores, regress=result.regress,
                         place_scores=result.place)


def score_metrics(scores: np.ndarray, labels: np.ndarray) -> dict[str, float | None]:
    """Frame AUROC and F1 at the optimal threshold (None when undefined)."""
    labels = np.asarray(labels).astype(int)
    if np.unique(labels).size < 2:
        return {'auroc': None, 'f1': None}
    precision, recall, _ = precision_recall_curve(labels, scores)
    denom = precision + recall
    f1 = np.divide(2 * precision * recall, denom, out=np.zeros_like(denom), where=denom > 0)
    return {'auroc': float(roc_auc_score(labels, scores)), 'f1': float(f1.max())}


def rule_metrics(flags: np.ndarray, labels: np.ndarray) -> dict[str, float | None]:
    """TPR, TNR and balanced accuracy of binary decisions against labels."""
    tn, fp, fn, tp = confusion_matrix(np.asarray(labels).astype(int),
                                      np.asarray(flags).astype(int), labels=[0, 1]).ravel()
    tpr = tp / (tp + fn) if tp + fn else None
    tnr = tn / (tn + fp) if tn + fp else None
    balanced = (tpr + tnr) / 2 if tpr is not None and tnr is not None else None
    return {'tpr': None if tpr is None else float(tpr), 'tnr': None if tnr is None else
            float(tnr), 'balanced_accuracy': None if balanced is None else float(balanced)}


def tmin_agreement(steps: np.ndarray, original: np.ndarray, n_original: int,
                   memory_steps: int) -> dict[str, float]:
    """Spearman of the aligned steps vs the recorded frame index of each warped frame, and
    the mean |step - step by normalised progress of the recorded episode|."""
    aligned = align_to_steps(n_original, memory_steps)[original]
    rho = spearmanr(steps, original).statistic if np.ptp(steps) > 0 else math.nan
    return {'spearman': float(rho), 'mean_abs_error': float(np.mean(np.abs(steps - aligned)))}


def _read_kinds(scene_dir: Path) -> dict[str, str]:
    path = scene_dir / 'scenarios.json'
    if not path.is_file():
        raise StudyError(f'{path} is missing: give a folder written by fidel sim or '
                         'fidel_ros.sim.toy_scenarios')
    return {e['name']: e['kind'] for e in json.loads(path.read_text())['episodes']}


def auto_alpha(n_demos: int) -> float:
    """0.1 when the demonstrations calibrate it, else 0.2."""
    for alpha in (0.1, 0.2):
        if n_demos >= max(min_calibration_size(alpha), MIN_DEMONSTRATIONS):
            return alpha
    raise StudyError(f'{n_demos} demonstrations are too few even for alpha 0.2; give at '
                     f'least {max(min_calibration_size(0.2), MIN_DEMONSTRATIONS)}')


class Study:
    """Scores one scene set with every method and computes the report's numbers."""

    def __init__(self, scene_dir: str | Path, encoder: Encoder, alpha: float | None = None,
                 patch_fraction: float = 0.05, seed: int = 0, bank_size: int = 16384,
                 warps: Sequence[str] = WARPS, progress: bool = True,
                 searches: Sequence[str] = STUDY_SEARCHES, delta: float | None = None) -> None:
        self.scene_dir = Path(scene_dir)
        self.delta = delta
        # CachingEncoder stands in for the Encoder it wraps (it delegates every attribute)
        self.encoder = cast(Encoder, CachingEncoder(encoder))
        self.patch_fraction = patch_fraction
        self.seed = seed
        self.bank_size = bank_size
        self.warps = tuple(warps)
        if 'filter' not in searches or set(searches) - set(STUDY_SEARCHES):
            raise StudyError(f'searches must include filter and be among {STUDY_SEARCHES}; '
                             f'got {list(searches)}')
        self.searches = tuple(s for s in STUDY_SEARCHES if s in searches)
        self.methods = tuple(m for m in METHODS if not m.startswith('fidel_')
                             or m == 'fidel_fused' or m[len('fidel_'):] in self.searches)
        for warp in self.warps:
            warp_indices(1, warp)
        self.progress = progress
        self.demos = find_episodes([self.scene_dir / 'demos'])
        self.test_sources = find_episodes([self.scene_dir / 'tests'])
        if not self.demos or not self.test_sources:
            raise StudyError(f'{self.scene_dir} needs demos/ and tests/ folders of bags')
        self.alpha = auto_alpha(len(self.demos)) if alpha is None else alpha
        self.kinds = _read_kinds(self.scene_dir)
        self.labels = read_labels(self.scene_dir / 'labels.csv')
        self.timing: dict[str, float] = {}

    def _encode(self, source: EpisodeSource, memory: Memory) -> EncodedEpisode:
        episode = encode_episode(source, self.encoder, DEFAULT_IMAGE_TOPIC,
                                 DEFAULT_JOINT_TOPIC, None)
        return memory.reduce(episode)

    def _tick(self, stage: str, started: float) -> float:
        now = time.monotonic()
        self.timing[stage] = round(now - started, 1)
        return now

    def run(self, memory_path: Path | None = None) -> dict[str, Any]:
        started = clock = time.monotonic()
        task = json.loads((self.scene_dir / 'scenarios.json').read_text()).get(
            'task_description', '')
        by_name = {s.name: s for s in self.demos}
        encoded = [encode_episode(by_name[name], self.encoder, DEFAULT_IMAGE_TOPIC,
                                  DEFAULT_JOINT_TOPIC, None) for name in sorted(by_name)]
        # The memory and its out-of-fold scores exactly as build-memory makes them, once per
        # search (the folds and the memory are the same; the scores are the search's).
        fitted = {s: cross_fit(encoded, self.encoder.config, self.encoder.grid, steps=None,
                               seed=self.seed, search=s, scorer_type=SearchScorer,
                               progress=self.progress)
                  for s in self.searches}
        memory = fitted['filter'].memory
        clock = self._tick('build_memory_s', clock)
        steps = memory.steps
        demos = {e.name: memory.reduce(e) for e in encoded}
        pace = int(np.median([len(e.features) for e in demos.values()]))
        bank = patch_bank([e.features for e in demos.values()], self.bank_size, self.seed)
        scorers = {s: scorer_for(fitted[s].memory, scorer_type=SearchScorer)
                   for s in self.searches}
        thresholds: dict[str, dict[float, RobotThresholds]] = {s: {} for s in self.searches}
        for s in self.searches:
            for alpha in sorted({*SWEEP_ALPHAS, self.alpha}):
                if min_calibration_size(alpha, self.delta) <= len(demos):
                    thresholds[s][alpha] = fitted[s].calibrate(
                        alpha, patch_fraction=self.patch_fraction, delta=self.delta)[0]
        if memory_path is not None:
            memory.calibration, memory.calibration_meta = calibration_to_state(
                *fitted['filter'].calibrate(self.alpha, patch_fraction=self.patch_fraction,
                                            delta=self.delta))
            memory.metadata['task'] = task
            save_memory(memory, memory_path)
        clock = self._tick('calibration_s', clock)

        tests = []
        results: dict[str, dict[str, dict[str, WarpedScores]]] = {}
        bar = tqdm(self.test_sources, desc='scoring tests', unit='episode',
                   disable=not self.progress)
        for source in bar:
            episode = self._encode(source, memory)
            assert isinstance(episode.features, torch.Tensor)  # one camera
            labels = self.labels.get(source.name)
            if labels is None or len(labels) != len(episode.features):
                raise StudyError(f'{source.name}: labels.csv has '
                                 f'{0 if labels is None else len(labels)} rows for '
                                 f'{len(episode.features)} frames; regenerate the scene set')
            failure = labels.failure if labels.failure is not None else labels.anomaly
            period = int(np.median(np.diff(episode.stamps_ns))) \
                if episode.stamps_ns is not None and len(episode.stamps_ns) > 1 else 50_000_000
            test = TestEpisode(source.name, self.kinds.get(source.name, 'nominal'),
                               episode.features, labels.anomaly.astype(int),
                               failure.astype(int), episode.joints, max(period, 1))
            tests.append(test)
            results[test.name] = self._score_test(test, scorers, bank, memory, pace)
            for methods in results[test.name].values():
                filtered = methods['fidel_filter']
                decisions = thresholds['filter'][self.alpha].decide_episode(
                    _as_episode_scores(filtered, test.name))
                methods['fidel_fused'] = WarpedScores(decisions.fused_statistic,
                                                      filtered.steps, None)
        bar.close()
        clock = self._tick('test_scoring_s', clock)

        report: dict[str, Any] = {
            'scene_dir': str(self.scene_dir), 'alpha': self.alpha, 'delta': self.delta,
            'searches': list(self.searches), 'methods': list(self.methods),
            'patch_fraction': self.patch_fraction, 'seed': self.seed,
            'memory': {'steps': steps, 'grid': list(memory.grid),
                       'feature_dim': memory.feature_dim, 'encoder': self.encoder.name,
                       'demonstrations': len(demos),
                       'folds': len(set(fitted['filter'].folds)), 'pace_frames': pace,
                       'bank_patches': int(len(bank))},
            'episodes': {kind: {'count': sum(t.kind == kind for t in tests),
                                'mean_frames': float(np.mean([len(t.anomaly) for t in tests
                                                              if t.kind == kind]))}
                         for kind in sorted({t.kind for t in tests})},
        }
        report['frame_metrics'] = self._frame_metrics(tests, results)
        report['rule_metrics'] = self._rule_metrics(tests, results, thresholds)
        report['false_alarms'] = self._false_alarms(tests, results, thresholds)
        report['tmin_agreement'] = self._tmin(tests, results, steps)
        default = thresholds[DEFAULT_SEARCH][self.alpha]
        report['default_detector'] = {'search': DEFAULT_SEARCH, 'rule': DEFAULT_RULE,
                                      'alpha': self.alpha,
                                      'fused_scales': dict(default.fused_scales),
                                      'h_fused': default.h_fused}
        report['episode_alarms'] = self._episode_alarms(tests, results, default)
        report['nominal_alarms'] = self._nominal_alarms(report['episode_alarms'])
        report['delays'] = self._delays(report['episode_alarms'])
        self._tick('metrics_s', clock)
        self.timing['total_s'] = round(time.monotonic() - started, 1)
        report['timing'] = dict(self.timing)
        return report

    def _score_test(self, test: TestEpisode, scorers: dict[str, Scorer], bank: torch.Tensor,
                    memory: Memory, pace: int) -> dict[str, dict[str, WarpedScores]]:
        full = _episode_scores(scorers['full'], test.features, test.joints) \
            if 'full' in scorers else None
        patchcore, patch_heat = patchcore_scores(test.features, bank)
        n = len(test.features)
        out: dict[str, dict[str, WarpedScores]] = {}
        for warp in self.warps:
            index = warp_indices(n, warp)
            features, joints, stamps = test.warped(warp)
            by_length = phase_steps(len(index), memory.steps)
            by_pace = phase_steps(len(index), memory.steps, pace=pace)
            out[warp] = {
                'fidel_filter': _episode_scores(scorers['filter'], features, joints, stamps),

                'patchcore': WarpedScores(patchcore[index], None, patch_heat[index]),
                'padim_length': WarpedScores(
                    padim_scores(features, memory.mean, memory.std, by_length)[0], by_length,
                    None),
                'padim_pace': WarpedScores(
                    padim_scores(features, memory.mean, memory.std, by_pace)[0], by_pace,
                    None),
            }
            if 'tracked' in scorers:
                out[warp]['fidel_tracked'] = _episode_scores(scorers['tracked'], features,
                                                             joints, stamps)
            if full is not None:
                assert full.steps is not None and full.heatmaps is not None
                assert full.joint_scores is not None  # _episode_scores fills every field
                steps = full.steps[index]
                out[warp]['fidel_full'] = WarpedScores(
                    full.scores[index], steps, full.heatmaps[index], full.joint_scores[index],
                    (np.maximum.accumulate(steps) - steps).astype(np.float64),
                    None if full.place is None else full.place[index])
        return out

    def _groups(self, tests: list[TestEpisode]) -> dict[str, list[TestEpisode]]:
        """Per anomaly kind: its episodes and the nominal ones; 'all': every test episode."""
        nominal = [t for t in tests if t.kind == 'nominal']
        kinds = sorted({t.kind for t in tests} - set(NOMINAL_KINDS))
        groups = {kind: [t for t in tests if t.kind == kind] + nominal for kind in kinds}
        groups['all'] = list(tests)
        return groups

    def _frame_metrics(self, tests: list[TestEpisode],
                       results: dict[str, dict[str, dict[str, WarpedScores]]]) -> dict:
        out: dict[str, dict[str, dict[str, dict]]] = {}
        for warp in self.warps:
            out[warp] = {}
            groups = self._groups(tests)
            # Failure labels over every test episode: benign anomalies count as negatives.
            groups['failure labels'] = list(tests)
            for group, members in groups.items():
                column = 'failure' if group == 'failure labels' else 'anomaly'
                labels = np.concatenate([getattr(t, column)[warp_indices(len(t.anomaly), warp)]
                                         for t in members])
                out[warp][group] = {
                    method: score_metrics(np.concatenate(
                        [results[t.name][warp][method].scores for t in members]), labels)
                    for method in self.methods}
        return out

    def _decisions(self, results: dict[str, dict[str, dict[str, WarpedScores]]],
                   thresholds: RobotThresholds, name: str, warp: str, search: str) -> Any:
        return thresholds.decide_episode(
            _as_episode_scores(results[name][warp][f'fidel_{search}'], name))

    def _rule_metrics(self, tests: list[TestEpisode],
                      results: dict[str, dict[str, dict[str, WarpedScores]]],
                      thresholds: dict[str, dict[float, RobotThresholds]]) -> dict:
        out: dict[str, dict] = {}
        for warp in self.warps:
            out[warp] = {}
            for group, members in self._groups(tests).items():
                labels = np.concatenate([t.anomaly[warp_indices(len(t.anomaly), warp)]
                                         for t in members])
                out[warp][group] = {}
                for search in self.searches:
                    decisions = [self._decisions(results, thresholds[search][self.alpha],
                                                 t.name, warp, search) for t in members]
                    out[warp][group][search] = {
                        rule: rule_metrics(np.concatenate([d.flags(rule) for d in decisions]),
                                           labels) for rule in THRESHOLD_RULES}
        return out

    def _false_alarms(self, tests: list[TestEpisode],
                      results: dict[str, dict[str, dict[str, WarpedScores]]],
                      thresholds: dict[str, dict[float, RobotThresholds]]) -> list[dict]:
        """Per search, alpha, rule: share of nominal-kind test episodes with any alarm
        (per warp and kind), and of anomalous episodes alarmed at or after their onset."""
        rows = []
        anomalous = [t for t in tests if t.kind not in NOMINAL_KINDS]
        for search in self.searches:
            for alpha, calibrated in sorted(thresholds[search].items()):
                for rule in THRESHOLD_RULES:
                    row: dict[str, Any] = {'search': search, 'alpha': alpha, 'rule': rule}
                    for kind in NOMINAL_KINDS:
                        members = [t for t in tests if t.kind == kind]
                        if not members:
                            continue
                        for warp in self.warps:
                            alarms = [self._decisions(results, calibrated, t.name, warp,
                                                      search).alarm(rule) for t in members]
                            row[f'{kind}_{warp}'] = float(np.mean(alarms))
                            row[f'{kind}_n'] = len(members)
                    detected, failed = [], []
                    for t in anomalous:
                        flags = self._decisions(results, calibrated, t.name, '1x',
                                                search).flags(rule)
                        detected.append(bool(np.any(flags & (t.anomaly == 1))))
                        if t.failure.any():
                            failed.append(bool(np.any(flags & (t.failure == 1))))
                    row['detected_1x'] = float(np.mean(detected)) if detected else None
                    row['failed_detected_1x'] = float(np.mean(failed)) if failed else None
                    rows.append(row)
        return rows

    def _episode_alarms(self, tests: list[TestEpisode],
                        results: dict[str, dict[str, dict[str, WarpedScores]]],
                        thresholds: RobotThresholds) -> list[dict[str, Any]]:
        """Per test episode, for the default detector at 1x: its labelled onset, first alarm,
        first alarm at or after the onset, the delay between them, the channel that led
        there, and whether it alarms at each warp."""
        rows = []
        for t in tests:
            scores = _as_episode_scores(results[t.name]['1x'][f'fidel_{DEFAULT_SEARCH}'],
                                        t.name)
            flags = thresholds.decide_episode(scores).flags(DEFAULT_RULE)
            channels = fused_channels(thresholds, scores)
            onsets = np.flatnonzero(t.anomaly == 1)
            onset = int(onsets[0]) if onsets.size else None
            first = first_alarm(flags)
            after = first_alarm(flags, onset) if onset is not None else None
            at = after if onset is not None else first
            rows.append({
                'name': t.name, 'kind': t.kind, 'frames': len(t.anomaly),
                'period_s': t.frame_period_ns / 1e9, 'onset': onset,
                'failure': bool(t.failure.any()), 'first_alarm': first,
                'alarm_before_onset': bool(onset is not None and first is not None
                                           and first < onset),
                'first_alarm_after_onset': after,
                'delay_frames': detection_delay(flags, onset) if onset is not None else None,
                'channel': None if at is None else leading_channel(channels, at),
                'alarmed': {warp: self._decisions(results, thresholds, t.name, warp,
                                                  DEFAULT_SEARCH).alarm(DEFAULT_RULE)
                            for warp in self.warps},
            })
        return rows

    def _nominal_alarms(self, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """Per nominal kind: the share of its episodes the default detector alarms (each
        warp), the channels that led at the first alarms and the first alarms' frames."""
        out = []
        for kind in NOMINAL_KINDS:
            members = [r for r in rows if r['kind'] == kind]
            if not members:
                continue
            alarmed = [r for r in members if r['alarmed']['1x']]
            out.append({
                'kind': kind,
                **{warp: share(sum(r['alarmed'][warp] for r in members), len(members))
                   for warp in self.warps},
                'channels': _count(r['channel'] for r in alarmed),
                'first_alarm_median': float(np.median([r['first_alarm'] for r in alarmed]))
                if alarmed else None})
        return out

    def _delays(self, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """Per anomaly kind at 1x: detection delays, missed episodes, episodes alarmed before
        the onset, and the channel that led at the first alarm after the onset."""
        out = []
        for kind in sorted({r['kind'] for r in rows} - set(NOMINAL_KINDS)):
            members = [r for r in rows if r['kind'] == kind]
            period = float(np.median([r['period_s'] for r in members]))
            out.append({'kind': kind, 'failure': any(r['failure'] for r in members),
                        **summarize_delays([r['delay_frames'] for r in members], period),
                        'alarmed_before_onset': sum(r['alarm_before_onset'] for r in members),
                        'channels': _count(r['channel'] for r in members
                                           if r['delay_frames'] is not None),
                        'period_s': period})
        return out

    def _tmin(self, tests: list[TestEpisode],
              results: dict[str, dict[str, dict[str, WarpedScores]]], steps: int) -> list[dict]:
        rows = []
        for kind in NOMINAL_KINDS:
            members = [t for t in tests if t.kind == kind]
            if not members:
                continue
            for warp in self.warps:
                for method in [m for m in self.methods if m in (
                        'fidel_filter', 'fidel_tracked', 'fidel_full', 'padim_length',
                        'padim_pace')]:
                    values = [tmin_agreement(_steps_of(results[t.name][warp][method]),
                                             warp_indices(len(t.anomaly), warp),
                                             len(t.anomaly), steps) for t in members]
                    rows.append({
                        'kind': kind, 'warp': warp, 'method': method,
                        'spearman': float(np.nanmean([v['spearman'] for v in values])),
                        'mean_abs_error': float(np.mean([v['mean_abs_error']
                                                         for v in values])),
                        'episodes': len(members)})
        return rows


def _count(names: Any) -> dict[str, int]:
    """How often each channel name occurs (None: 'none'), most frequent first."""
    counts: dict[str, int] = {}
    for name in names:
        key = CHANNEL_TITLES.get(name, name) if name is not None else 'none'
        counts[key] = counts.get(key, 0) + 1
    return dict(sorted(counts.items(), key=lambda item: -item[1]))


def _fmt(value: Any, digits: int = 2) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return 'n/a'
    if isinstance(value, float):
        return f'{value:.{digits}f}'
    return str(value)


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> list[str]:
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    lines += ['| ' + ' | '.join(_fmt(v) for v in row) + ' |' for row in rows]
    return lines


def _channels_text(counts: dict[str, int]) -> str:
    return ', '.join(f'{name} {n}' for name, n in counts.items()) or '-'


def _decision_sides(report: dict[str, Any]) -> list[str]:
    """The default detector's two sides: nominal episodes alarmed, detection delays."""
    if 'nominal_alarms' not in report:
        return []
    d = report['default_detector']
    lines = [f"Nominal episodes alarmed by the default detector ({d['search']}, {d['rule']}, "
             f"alpha {d['alpha']}; share +- its standard error; channel: the largest scaled "
             'channel at the first alarm; first alarm: median frame):', '']
    nominal = report['nominal_alarms']
    warps = [w for w in WARPS if nominal and w in nominal[0]]
    others = [w for w in warps if w != '1x']
    rows = [[r['kind'], format_share(r['1x'])] + [_fmt(r[w]['share']) for w in others]
            + [_channels_text(r['channels']), _fmt(r['first_alarm_median'], 0)]
            for r in nominal]
    lines += _table(['kind', 'alarmed 1x'] + others
                    + ['channel at first alarm (1x)', 'first alarm'], rows) + ['']
    lines += ['Detection delay of the default detector at 1x (frames and seconds from the '
              'labelled onset to the first alarm at or after it, median and 90th percentile '
              'over the detected episodes; missed: no alarm from the onset on; early: '
              'alarmed before the onset):', '']
    rows = [[r['kind'], 'failure' if r['failure'] else 'benign',
             f"{r['detected']}/{r['episodes']}", r['missed'], r['alarmed_before_onset'],
             _fmt(r['median_frames'], 1), _fmt(r['p90_frames'], 1), _fmt(r['median_s']),
             _fmt(r['p90_s']), _channels_text(r['channels'])] for r in report['delays']]
    lines += _table(['kind', 'task', 'detected', 'missed', 'early', 'median frames',
                     'p90 frames', 'median s', 'p90 s', 'channel at first alarm'], rows) + ['']
    return lines


def format_report(title: str, report: dict[str, Any]) -> str:
    """Markdown tables of one scene set's report."""
    memory = report['memory']
    episodes = ', '.join(f"{kind} {e['count']} ({e['mean_frames']:.0f} frames)"
                         for kind, e in report['episodes'].items())
    lines = [f'### {title}', '',
             f"Memory T={memory['steps']} steps, grid {memory['grid'][0]}x{memory['grid'][1]}, "
             f"F={memory['feature_dim']} ({memory['encoder']}); {memory['demonstrations']} "
             f"demonstrations, calibration cross-fitted over {memory['folds']} folds; "
             f"alpha {report['alpha']}"
             f"{'' if report.get('delta') is None else ', delta ' + str(report['delta'])}, "
             f"patch fraction {report['patch_fraction']}; PatchCore bank "
             f"{memory['bank_patches']} patches; demo pace {memory['pace_frames']} frames.",
             f'Test episodes: {episodes}.',
             f"Time: {', '.join(f'{k} {v}' for k, v in report['timing'].items())}.", '']
    method_keys = report.get('methods', METHODS)
    searches = report.get('searches', STUDY_SEARCHES)
    methods = [METHOD_TITLES[m] for m in method_keys]
    for warp, groups in report['frame_metrics'].items():
        lines += [f'Frame AUROC / F1@opt, warp {warp}:', '']
        rows = [[group] + [f"{_fmt(v[m]['auroc'])} / {_fmt(v[m]['f1'])}" for m in method_keys]
                for group, v in groups.items()]
        lines += _table(['kind'] + methods, rows) + ['']
    lines += [f"Threshold rules at alpha {report['alpha']} (TPR / TNR / balanced accuracy), "
              'per kind at 1x and for all episodes at each warp:', '']
    rows = []
    for warp, groups in report['rule_metrics'].items():
        for group, by_search in groups.items():
            if warp != '1x' and group != 'all':
                continue
            for rule in THRESHOLD_RULES:
                rows.append([warp, group, rule] + [
                    f"{_fmt(m['tpr'])} / {_fmt(m['tnr'])} / {_fmt(m['balanced_accuracy'])}"
                    for m in (by_search[s][rule] for s in searches)])
    lines += _table(['warp', 'kind', 'rule', *searches], rows) + ['']
    fa = report['false_alarms']
    columns = [k for k in fa[0] if k.split('_')[0] in NOMINAL_KINDS and not k.endswith('_n')]
    counts = {k.split('_')[0]: fa[0][k] for k in fa[0] if k.endswith('_n')}
    lines += ['Episode-level false alarms (share of nominal test episodes with any alarm; '
              + ', '.join(f'{n} {k} episodes' for k, n in counts.items())
              + ') and anomalous / failed-task episodes alarmed after their onset at 1x:', '']
    rows = [[r['search'], r['alpha'], r['rule']] + [r[c] for c in columns]
            + [r['detected_1x'], r['failed_detected_1x']] for r in fa]
    lines += _table(['search', 'alpha', 'rule'] + columns + ['anomalous 1x', 'failed 1x'],
                    rows) + ['']
    lines += _decision_sides(report)
    lines += ['Alignment on nominal frames (Spearman of the aligned step vs recorded frame '
              'index; mean |step - step by normalised progress|):', '']
    rows = [[r['kind'], r['warp'], METHOD_TITLES[r['method']], _fmt(r['spearman'], 3),
             _fmt(r['mean_abs_error'], 1)] for r in report['tmin_agreement']]
    lines += _table(['kind', 'warp', 'method', 'Spearman', 'mean abs. step error'], rows)
    return '\n'.join(lines) + '\n'


def plan_counts(nominal: int | None, speed_tests: int | None, per_kind: int | None,
                speed_kinds: Sequence[str], anomaly_kinds: Sequence[str]
                ) -> dict[str, int] | None:
    """The per-kind test plan of --nominal / --speed-tests / --per-kind (None: none given,
    the --tests cycle); an option left out counts 6 of its kinds."""
    if nominal is None and speed_tests is None and per_kind is None:
        return None
    values = {'nominal': nominal, 'speed': speed_tests, 'per-kind': per_kind}
    bad = {k: v for k, v in values.items() if v is not None and v < 0}
    if bad:
        raise StudyError(f'episode counts must be >= 0; got {bad}')
    counts = {'nominal': 6 if nominal is None else nominal}
    counts.update({k: 6 if speed_tests is None else speed_tests for k in speed_kinds})
    counts.update({k: 6 if per_kind is None else per_kind for k in anomaly_kinds})
    if not any(counts.values()):
        raise StudyError('the test plan is empty: every count is 0')
    return counts


def run_scenarios(out: Path, scenes: Sequence[str], n_demos: int, n_tests: int, size: int,
                  seed: int, toy_demos: int, toy_tests: int, encoder_name: str,
                  bank_size: int, progress: bool = True,
                  searches: Sequence[str] = STUDY_SEARCHES, *,
                  metaworld_counts: dict[str, int] | None = None,
                  toy_counts: dict[str, int] | None = None,
                  metaworld_dir: Path | None = None, toy_dir: Path | None = None,
                  warps: Sequence[str] = WARPS, alpha: float | None = None,
                  delta: float | None = None) -> dict[str, Any]:
    """Generate (or reuse) the scene sets, run the study on each, write report.md/json.

    Test plans cycle nominal and each kind (n_tests, toy_tests), or follow
    ``metaworld_counts`` / ``toy_counts`` ({kind: episodes}). ``metaworld_dir`` /
    ``toy_dir``: an existing scene folder to study as it is (nothing generated). ``alpha``:
    None picks 0.1 where the demonstrations allow it, else 0.2."""
    out.mkdir(parents=True, exist_ok=True)
    encoder = build_encoder(encoder_name)
    reports: dict[str, Any] = {
        'machine': {'processor': platform.processor() or platform.machine(),
                    'torch_threads': torch.get_num_threads(), 'torch': torch.__version__},
        'command': {'demos': n_demos, 'tests': n_tests, 'size': size, 'seed': seed,
                    'toy_demos': toy_demos, 'toy_tests': toy_tests, 'encoder': encoder_name,
                    'bank_size': bank_size, 'metaworld_counts': metaworld_counts,
                    'toy_counts': toy_counts, 'warps': list(warps),
                    'metaworld_dir': None if metaworld_dir is None else str(metaworld_dir),
                    'toy_dir': None if toy_dir is None else str(toy_dir), 'alpha': alpha}}
    sections = []
    if 'metaworld' in scenes:
        started = time.monotonic()
        if metaworld_dir is None:
            from fidel_ros.sim.anomalies import ANOMALIES
            from fidel_ros.sim.generate import generate_scenarios

            scene_dir = out / 'metaworld'
            kinds = [k for k in METAWORLD_KINDS if k in ANOMALIES]
            generated = generate_scenarios(scene_dir, n_demos=n_demos, n_tests=n_tests,
                                           seed=seed, size=size, kinds=kinds,
                                           progress=progress, counts=metaworld_counts)
            task = generated['task']
        else:
            scene_dir = Path(metaworld_dir)
            task = _scene_summary(scene_dir).get('task', 'pick-place-v3')
        generate_s = round(time.monotonic() - started, 1)
        report = Study(scene_dir, encoder, alpha=alpha, delta=delta, seed=seed,
                       bank_size=bank_size,
                       progress=progress, searches=searches, warps=warps).run(
                           out / 'metaworld_memory.safetensors')
        report['timing']['generate_s'] = generate_s
        report['task'] = task
        reports['metaworld'] = report
        sections.append(format_report(f'Meta-World {task}', report))
    if 'toy' in scenes:
        started = time.monotonic()
        if toy_dir is None:
            from fidel_ros.sim.toy_scenarios import generate_toy_scenarios

            scene_dir = out / 'toy'
            generate_toy_scenarios(scene_dir, n_demos=toy_demos, n_tests=toy_tests,
                                   seed=seed, size=(size, size), progress=progress,
                                   kinds=TOY_KINDS, time_cap=2.0, counts=toy_counts)
        else:
            scene_dir = Path(toy_dir)
            _scene_summary(scene_dir)
        generate_s = round(time.monotonic() - started, 1)
        report = Study(scene_dir, encoder, alpha=alpha, delta=delta, seed=seed,
                       bank_size=bank_size,
                       progress=progress, searches=searches, warps=warps).run(
                           out / 'toy_memory.safetensors')
        report['timing']['generate_s'] = generate_s
        reports['toy'] = report
        sections.append(format_report('Toy tabletop (with put_back)', report))
    text = '\n'.join(sections)
    (out / 'report.md').write_text(text)
    (out / 'report.json').write_text(json.dumps(reports, indent=1) + '\n')
    return {'markdown': text, **reports}


def _scene_summary(scene_dir: Path) -> dict[str, Any]:
    path = Path(scene_dir) / 'scenarios.json'
    if not path.is_file():
        raise StudyError(f'{path} is missing: --metaworld-dir / --toy-dir take a folder '
                         'written by fidel sim or fidel_ros.sim.toy_scenarios')
    return json.loads(path.read_text())


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description='FIDeL full/tracked vs PatchCore- and PaDiM-style baselines on rendered '
                    'scenarios, at demo speed and time-warped.')
    parser.add_argument('--out', type=Path, required=True, help='output folder (resumable)')
    parser.add_argument('--demos', type=int, default=40, help='Meta-World demonstrations')
    parser.add_argument('--tests', type=int, default=66,
                        help='Meta-World test episodes (cycling nominal and each kind)')
    parser.add_argument('--nominal', type=int, default=None,
                        help='Meta-World nominal test episodes at the demos\' pace; with '
                             '--speed-tests or --per-kind it replaces the --tests cycle by '
                             'per-kind counts (an option left out counts 6)')
    parser.add_argument('--speed-tests', type=int, default=None,
                        help='Meta-World test episodes per nominal kind of another pace ('
                             + ', '.join(METAWORLD_SPEED_KINDS) + ')')
    parser.add_argument('--per-kind', type=int, default=None,
                        help='Meta-World test episodes per anomaly kind ('
                             + ', '.join(METAWORLD_ANOMALY_KINDS) + ')')
    parser.add_argument('--size', type=int, default=128, help='image size in pixels')
    parser.add_argument('--seed', type=int, default=0, help='scenario and fold seed')
    parser.add_argument('--toy-demos', type=int, default=36, help='toy demonstrations')
    parser.add_argument('--toy-tests', type=int, default=32, help='toy test episodes')
    parser.add_argument('--toy-nominal', type=int, default=None,
                        help='toy nominal test episodes (per-kind counts, as --nominal)')
    parser.add_argument('--toy-speed-tests', type=int, default=None,
                        help='toy test episodes per nominal kind of another pace ('
                             + ', '.join(TOY_SPEED_KINDS) + ')')
    parser.add_argument('--toy-per-kind', type=int, default=None,
                        help='toy test episodes per anomaly kind')
    parser.add_argument('--metaworld-dir', type=Path, default=None,
                        help='study this existing Meta-World scene folder (fidel sim\'s '
                             'layout) instead of generating one')
    parser.add_argument('--toy-dir', type=Path, default=None,
                        help='study this existing toy scene folder instead of generating one')
    parser.add_argument('--scenes', nargs='+', default=['metaworld', 'toy'],
                        choices=['metaworld', 'toy'])
    parser.add_argument('--encoder', default='efficientnet-lite0')
    parser.add_argument('--bank-size', type=int, default=16384,
                        help='PatchCore-style random coreset size (patches)')
    parser.add_argument('--threads', type=int, default=1,
                        help='torch threads (default 1: on a shared, busy CPU two threads '
                             'ran the encoder several times slower than one)')
    parser.add_argument('--searches', nargs='+', default=list(STUDY_SEARCHES),
                        choices=STUDY_SEARCHES,
                        help='FIDeL searches to compare (filter is always needed; full costs '
                             'most of the run time)')
    parser.add_argument('--warps', nargs='+', default=list(WARPS), choices=WARPS,
                        help='time warps to score (1x is always needed; each costs about '
                             'one more scoring of every test episode)')
    parser.add_argument('--delta', type=float, default=None,
                        help='calibrate training-conditionally at this delta (default: none)')
    parser.add_argument('--alpha', type=float, default=None,
                        help='target false-alarm rate (default: 0.1 where the demonstrations '
                             'allow it, else 0.2)')
    parser.add_argument('--no-progress', action='store_true')
    args = parser.parse_args(argv)
    if args.threads < 1:
        parser.error(f'--threads must be >= 1, got {args.threads}')
    if '1x' not in args.warps:
        parser.error('--warps must include 1x')
    torch.set_num_threads(args.threads)
    try:
        metaworld_counts = plan_counts(args.nominal, args.speed_tests, args.per_kind,
                                       METAWORLD_SPEED_KINDS, METAWORLD_ANOMALY_KINDS)
        toy_counts = plan_counts(args.toy_nominal, args.toy_speed_tests, args.toy_per_kind,
                                 TOY_SPEED_KINDS, TOY_KINDS)
        if 'metaworld' in args.scenes and args.metaworld_dir is None and args.alpha is None:
            auto_alpha(args.demos)
        if 'toy' in args.scenes and args.toy_dir is None and args.alpha is None:
            auto_alpha(args.toy_demos)
    except StudyError as err:
        parser.error(str(err))
    warps = [w for w in WARPS if w in args.warps]
    result = run_scenarios(args.out, args.scenes, args.demos, args.tests, args.size,
                           args.seed, args.toy_demos, args.toy_tests, args.encoder,
                           args.bank_size, progress=not args.no_progress,
                           searches=args.searches, metaworld_counts=metaworld_counts,
                           toy_counts=toy_counts, metaworld_dir=args.metaworld_dir,
                           toy_dir=args.toy_dir, warps=warps, alpha=args.alpha,
                           delta=args.delta)
    print(result['markdown'])
    print(f'written: {args.out / "report.md"}, {args.out / "report.json"}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
