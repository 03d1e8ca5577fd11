"""The pace study: demonstrations at one pace, policies at others, on tasks tuned on and held out.

Scene sets (``SCENE_SETS``, fixed on 2026-12-24 before any tuning of this study): Meta-World
pick-place at 20 Hz (the task earlier issues tuned on) and at 10 Hz (a camera that sees
every second control step: the arm moves twice as far between frames), assembly and
peg-insert-side at 10 Hz (held out: nothing was tuned on them; their scripted experts come
with Meta-World), and the toy tabletop (10 Hz). Each: 30 demonstrations; test episodes at
the demonstrations' pace (nominal), of a slower (0.5-0.8x) and a faster (1.15-1.3x)
policy, paused, and the failure and benign kinds.

For each set the memory is cross-fitted from the demonstrations exactly as `fidel
build-memory` does (fidel_ros.core.memory.crossfit.cross_fit) and every test episode is
scored against it exactly as the node scores frames, with its joint states. Both sides of
the decision of the monitor's rule (cp_fused, alpha 0.1), with two bands:

- ``demonstrations``: the memory's band. Per nominal kind the share of episodes with any
  alarm; frame AUROC (anomalous frames against every frame of the nominal kinds) and
  failure-label AUROC; per failure kind the delay from the labelled onset to the first alarm
  (median, frames), how many were caught; episodes that alarmed before their onset.
- ``runs:<kind>`` (`fidel calibrate`: fidel_ros.core.detection.calibration's
  calibrate_cameras_on_runs):
  the band from ``N_RUNS`` successful runs of the slower or the faster policy, over
  ``DRAWS`` random draws of those runs from the kind's episodes; each draw decides the
  kind's other episodes (the guarantee's target: at most alpha on average over draws), the
  demonstrations' pace and the anomalies. Shares and caught counts are means over draws.

And for a Meta-World set, ``hand``: where each test episode's hand went against the
demonstrations' (hand_reach; the ``hand`` command below), so a nominal run that alarms can
be told from a run whose hand went where no demonstration's did.

The frame features are encoded once per set and kept in ``<set>/pace_features.safetensors``.

    python -m benchmarks.pace generate --study DIR [--sets ...]     # the scene sets
    python -m benchmarks.pace run --study DIR [--sets ...] --out REPORT.json
    python -m benchmarks.pace grasp --study DIR [--sets ...]        # how each pace holds it
    python -m benchmarks.pace rate --study DIR --memory-set pp20 --sets pp10 [--same-duration]
    python -m benchmarks.pace why --study DIR --sets hole10 --kinds slower [--every N]
    python -m benchmarks.pace hand --study DIR --sets hole10 --kinds nominal slower faster
    python -m benchmarks.pace summary --reports REPORT.json [...]   # one row per set

``rate`` scores one set's test episodes against the memory of another set's demonstrations
(the same task and seeds at another camera rate: pp20 and pp10): a camera faster or slower
than the demonstrations were recorded at. ``--same-duration`` cuts each nominal-kind episode
to the duration of its namesake in the memory's set (the generator's tail after success is
counted in frames, so a 10 Hz episode holds twice as long as its 20 Hz namesake).

``grasp`` re-runs the physics (no rendering) of a Meta-World set's demonstrations and of its
slower and faster runs, from the seeds and speeds scenarios.json records, and reports where
the carried object sits below the hand (``carry_offset``) and how far the object ends turned
from the demonstrations' mean orientation: a policy at another pace can grasp another way,
which no demonstration at one pace shows.

``why`` says why each test episode of the given kinds (``--kinds``, default slower and
faster) alarms where it does: its first alarm, each channel of the fused rule over its scale
there, and the joint farthest from the demonstrations' path (``--every N``: also every N
frames from the onset), so a late or a false alarm can be traced to a channel and a joint.

``hand`` (a Meta-World set) says where each test episode's hand went against the
demonstrations': the hand's position in every frame by forward kinematics of the recorded
joints through the scene's model, each episode's largest distance from every
demonstration's hand path at any time (so pace does not enter), and per kind how many
episodes go further than any demonstration goes from the others' paths and how many of
those and of the rest alarm: whether an alarm on a run at another pace is where the hand
went or what the cameras saw.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from sklearn.metrics import roc_auc_score

from fidel_ros.core.choices import DEFAULT_IMAGE_TOPIC, DEFAULT_JOINT_TOPIC, DEFAULT_RULE
from fidel_ros.core.detection.calibration import calibrate_cameras_on_runs
from fidel_ros.core.detection.conformal import EpisodeScores
from fidel_ros.core.detection.scoring import Scorer, scorer_for
from fidel_ros.core.detection.fusion import CameraEpisodes, RobotThresholds
from fidel_ros.core.encoders.backbones import build_encoder
from fidel_ros.core.memory.crossfit import cross_fit, EncodedEpisode, score_calibration_episode
from fidel_ros.io.episodes import find_episodes
from fidel_ros.io.labels import read_labels
from fidel_ros.runtime.channels import display_name
from fidel_ros.runtime.settings import set_threads
from fidel_ros.tools.build import encode_episode

ALPHA = 0.1
N_RUNS = 10
DRAWS = 20
NOMINAL_KINDS = ('nominal', 'slower', 'faster', 'paused')
RUN_KINDS = ('slower', 'faster')
FAILURE_ORDER = ('drop', 'miss', 'knocked', 'wrong_target', 'put_back')
METAWORLD_COUNTS = ('nominal=20,slower=24,faster=24,paused=6,drop=5,miss=5,knocked=5,'
                    'wrong_target=5,put_back=4,distractor=4,lighting=3,passerby=4')
TOY_COUNTS = {'nominal': 60, 'slower': 24, 'faster': 24, 'paused': 6, 'foreign_object': 5,
              'light_change': 4, 'displaced_object': 5, 'put_back': 5, 'wrong_target': 5,
              'passerby': 4, 'shake': 3}
# name: (task, rate in Hz, control steps per frame, tuned on); 'toy' is the toy tabletop.
SCENE_SETS: dict[str, tuple[str, float, int, bool]] = {
    'pp20': ('pick-place-v3', 20.0, 1, True),
    'pp10': ('pick-place-v3', 10.0, 2, True),
    'asm10': ('assembly-v3', 10.0, 2, False),
    'peg10': ('peg-insert-side-v3', 10.0, 2, False),
    'toy': ('toy', 10.0, 1, True),
    # added 2026-12-24 after assembly had informed the choice of a floor (docs/benchmarks.md):
    # a task nothing was looked at on before the final run (its expert cannot carry the
    # object to a wrong bin, so no wrong_target episodes)
    'bin10': ('bin-picking-v3', 10.0, 2, False),
    # added 2026-12-25, held out for the joint deviation's largest joint against its RMS
    # (chosen on the sets above): their scripted experts, nothing looked at before the run.
    # On hammer a wrong target still drives the nail (the generator found no wrong-target
    # run whose task fails) and the hammer lifts before the fingers have closed (the
    # put-back's plan needs a grasp first): neither kind.
    'ham10': ('hammer-v3', 10.0, 2, False),
    'dis10': ('disassemble-v3', 10.0, 2, False),
    'hole10': ('pick-out-of-hole-v3', 10.0, 2, False),
    # added 2026-12-25 (session 9), held out: chosen before anything was scored on them,
    # among the tasks whose scripted expert the generator can run every kind on (a probe of
    # one episode a kind: pick-place-wall all; peg-unplug-side lifts nothing, so no drop,
    # wrong target or put-back); nothing is tuned on them. Stick-pull was dropped before
    # anything was scored: its expert fails the task at the faster pace on some layouts
    # (no successful faster run for test 48 in 20 tries).
    'wall10': ('pick-place-wall-v3', 10.0, 2, False),
    'unplug10': ('peg-unplug-side-v3', 10.0, 2, False),
    # added 2026-12-25 (session 11), held out: two of the tasks above seen every control step
    # (20 Hz, the arm moving half as far between frames), as pick-place is in pp20 and pp10;
    # chosen before anything was scored at 20 Hz, nothing tuned on them.
    'ham20': ('hammer-v3', 20.0, 1, False),
    'wall20': ('pick-place-wall-v3', 20.0, 1, False),
}
# The test episodes of a set whose task lacks a kind (disassemble succeeds wherever the nut
# is carried once it is off the peg: no wrong_target).
COUNTS_WITHOUT = {'bin10': ('wrong_target',), 'ham10': ('wrong_target', 'put_back'),
                  'dis10': ('wrong_target',), 'unplug10': ('drop', 'wrong_target', 'put_back'),
                  'ham20': ('wrong_target', 'put_back')}


def generate(study: Path, sets: Sequence[str]) -> None:
    """Write the scene sets (resumable: fidel sim reuses finished episodes)."""
    from fidel_ros.sim.generate import generate_scenarios
    from fidel_ros.sim.toy_scenarios import generate_toy_scenarios
    for name in sets:
        task, rate, steps_per_frame, _ = SCENE_SETS[name]
        started = time.monotonic()
        if task == 'toy':
            generate_toy_scenarios(study / name, n_demos=30, seed=0, progress=False,
                                   counts=TOY_COUNTS)
        else:
            counts = ','.join(part for part in METAWORLD_COUNTS.split(',')
                              if part.split('=')[0] not in COUNTS_WITHOUT.get(name, ()))
            generate_scenarios(study / name, task=task, n_demos=30, seed=0, size=128,
                               counts=counts, rate_hz=rate,
                               steps_per_frame=steps_per_frame, progress=False)
        print(f'{name}: {time.monotonic() - started:.0f} s', flush=True)


# Meta-World's finger joints (fidel_ros.sim.metaworld_scenes): a missed grasp shows when
# they close on nothing, several frames after its labelled onset (the moment the policy's
# perception goes wrong); the study reports the delay from both.
FINGER_JOINTS = ('r_close', 'l_close')
FINGER_CLOSING_M = 0.005


@dataclass
class Episode:
    """One encoded episode of a scene set, with what the set says of it."""

    encoded: EncodedEpisode
    kind: str
    anomaly: np.ndarray  # (N,) 0/1
    failure: np.ndarray  # (N,) 0/1
    onset: int           # first anomalous frame, -1 for none

    @property
    def name(self) -> str:
        return self.encoded.name

    @property
    def grasp(self) -> int | None:
        """A missed grasp's first frame with the fingers closing (None for other kinds, or
        without finger joints)."""
        names = self.encoded.joint_names or []
        joints = self.encoded.joints
        if self.kind != 'miss' or joints is None or FINGER_JOINTS[0] not in names:
            return None
        finger = joints[:, names.index(FINGER_JOINTS[0])]
        closing = np.flatnonzero(np.abs(finger[self.onset:] - finger[self.onset])
                                 > FINGER_CLOSING_M)
        return self.onset + int(closing[0]) if closing.size else None


# An object counts as carried once it is this far above where it started, fingers closed.
LIFTED_M = 0.02


def carry_offset(obj_pos: np.ndarray, hand_pos: np.ndarray, grab: np.ndarray) -> float | None:
    """The median height of the object below the hand (m, negative: below) over the frames it
    is carried (the expert's gripper command closed, the object LIFTED_M above its start);
    None if it never is."""
    carried = (np.nan_to_num(grab) > 0) & (obj_pos[:, 2] > obj_pos[0, 2] + LIFTED_M)
    if not carried.any():
        return None
    return float(np.median(obj_pos[carried, 2] - hand_pos[carried, 2]))


@dataclass
class Grip:
    """How one re-simulated run held its object: ``offset`` its carry_offset (None: never
    carried) and ``end_quaternion`` the object's orientation (w, x, y, z) at the run's end,
    as the expert observes it (Meta-World's observation after the object's position)."""

    offset: float | None
    end_quaternion: np.ndarray


def turned_degrees(quaternions: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """The rotation (degrees) from ``reference`` to each of ``quaternions`` (N, 4)."""
    dots = np.abs(np.asarray(quaternions, np.float64) @ np.asarray(reference, np.float64))
    return np.degrees(2.0 * np.arccos(np.clip(dots, 0.0, 1.0)))


def mean_orientation(quaternions: np.ndarray) -> np.ndarray:
    """The normalised mean of unit quaternions (N, 4), each signed as the first (q and -q
    are one rotation): close to the mean rotation when they are close together."""
    q = np.asarray(quaternions, np.float64)
    q = q * np.where(q @ q[0] < 0, -1.0, 1.0)[:, None]
    mean = q.mean(axis=0)
    return mean / np.linalg.norm(mean)


def grasp_offsets(directory: Path, per_kind: int = 20) -> dict[str, list[Grip]]:
    """How up to ``per_kind`` demonstrations and slower and faster runs of a Meta-World set
    held their object (Grip), re-simulated without rendering from what scenarios.json
    records."""
    from fidel_ros.sim.anomalies import Faster, make_anomaly, Slower
    from fidel_ros.sim.metaworld_scenes import MetaWorldScene
    from fidel_ros.sim.rollout import rollout
    scenarios = json.loads((directory / 'scenarios.json').read_text())
    steps_per_frame = int(scenarios.get('steps_per_frame', 1))
    grips: dict[str, list[Grip]] = {'demonstrations': [], 'slower': [], 'faster': []}
    with MetaWorldScene(scenarios['task'], 32, 32) as scene:
        for record in scenarios['episodes']:
            kind = 'demonstrations' if record['split'] == 'demos' else record['kind']
            if kind not in grips or len(grips[kind]) >= per_kind:
                continue
            anomaly = None
            if kind != 'demonstrations':
                # the recorded speed from the first frame, as the generator planned it
                anomaly = make_anomaly(kind, np.random.default_rng(0))
                assert isinstance(anomaly, (Faster, Slower))
                anomaly.speed, anomaly.onset = float(record['variant']['arm_speed']), 0
            trace = rollout(scene, int(record['env_seed']), anomaly, render=False,
                            max_frames=int(record['length']), tail=int(scenarios['tail']),
                            steps_per_frame=steps_per_frame)
            grips[kind].append(Grip(carry_offset(trace.obj_pos, trace.hand_pos, trace.grab),
                                    np.array(scene.obs[7:11], dtype=np.float64)))
    return grips


def load_set(directory: Path) -> tuple[list[Episode], list[Episode], dict, tuple[int, int]]:
    """(demonstrations, tests, encoder config, grid) of a scene set, encoded once."""
    cache, index = directory / 'pace_features.safetensors', directory / 'pace_features.json'
    if not cache.is_file() or not index.is_file():
        encoder = build_encoder('efficientnet-lite0', device='cpu')
        tensors, meta = {}, {}
        for split in ('demos', 'tests'):
            for source in find_episodes([directory / split]):
                e = encode_episode(source, encoder, DEFAULT_IMAGE_TOPIC, DEFAULT_JOINT_TOPIC,
                                   None)
                assert isinstance(e.features, torch.Tensor)  # one camera
                tensors[f'{e.name}/features'] = e.features.contiguous()
                tensors[f'{e.name}/stamps'] = torch.from_numpy(e.stamps_ns)
                if e.joints is not None:
                    tensors[f'{e.name}/joints'] = torch.from_numpy(e.joints)
                meta[e.name] = {'split': split, 'joint_names': e.joint_names,
                                'image_size': list(e.image_size or ())}
        save_file(tensors, str(cache))
        index.write_text(json.dumps({'episodes': meta, 'config': encoder.config,
                                     'grid': list(encoder.grid)}))
    tensors = load_file(str(cache))
    index_data = json.loads(index.read_text())
    records = {e['name']: e for e in json.loads(
        (directory / 'scenarios.json').read_text())['episodes']}
    labels = read_labels(directory / 'labels.csv')
    demos: list[Episode] = []
    tests: list[Episode] = []
    for name, meta in sorted(index_data['episodes'].items()):
        joints = tensors.get(f'{name}/joints')
        encoded = EncodedEpisode(name, tensors[f'{name}/features'],
                                 None if joints is None else joints.numpy(),
                                 tensors[f'{name}/stamps'].numpy(),
                                 np.arange(len(tensors[f'{name}/features'])),
                                 tuple(meta['image_size']) or None, 0, meta['joint_names'])
        n = len(encoded.features)
        label = labels.get(name)
        anomaly = label.anomaly.astype(int) if label is not None else np.zeros(n, int)
        failure = (label.failure.astype(int) if label is not None and label.failure is not None
                   else anomaly)
        onset = records.get(name, {}).get('onset')
        episode = Episode(encoded, records.get(name, {}).get('kind', 'nominal'), anomaly,
                          failure, -1 if onset is None else int(onset))
        (demos if meta['split'] == 'demos' else tests).append(episode)
    return demos, tests, index_data['config'], tuple(index_data['grid'])


def decide(thresholds: RobotThresholds, scored: Mapping[str, CameraEpisodes],
           tests: Sequence[Episode]) -> dict[str, Any]:
    """Both sides of the decision of the monitor's rule on ``tests``."""
    kinds: dict[str, dict[str, Any]] = {}
    statistics, anomalies, failures = [], [], []
    for test in tests:
        statistic = thresholds.decide_episode(scored[test.name]).fused_statistic
        flags = statistic > thresholds.h_fused
        statistics.append(statistic)
        anomalies.append(test.anomaly)
        failures.append(test.failure)
        row = kinds.setdefault(test.kind, {'episodes': 0, 'alarmed': 0, 'delays': [],
                                           'missed': 0, 'early': 0, 'failed': 0,
                                           'failed_flagged': 0, 'from_grasp': [],
                                           'first_alarms': {}})
        hits = np.flatnonzero(flags)
        row['first_alarms'][test.name] = int(hits[0]) if hits.size else None
        row['episodes'] += 1
        if test.kind in NOMINAL_KINDS:
            row['alarmed'] += int(flags.any())
            continue
        row['early'] += int(flags[:test.onset].any())
        after = np.flatnonzero(flags[test.onset:])
        if after.size:
            row['delays'].append(int(after[0]))
            grasp = test.grasp
            if grasp is not None:
                row['from_grasp'].append(int(test.onset + after[0] - grasp))
        else:
            row['missed'] += 1
        if test.failure.any():
            row['failed'] += 1
            row['failed_flagged'] += int(flags.any())
    values = np.concatenate(statistics)
    return {'band': float(thresholds.h_fused),
            'auroc': float(roc_auc_score(np.concatenate(anomalies), values)),
            'failure_auroc': float(roc_auc_score(np.concatenate(failures), values)),
            'kinds': kinds}


def first_alarms(decision: dict[str, Any]) -> dict[str, int | None]:
    """Each test episode's first alarm (frame, None: never) of a ``decide`` result."""
    return {name: alarm for row in decision['kinds'].values()
            for name, alarm in row['first_alarms'].items()}


def _mean_over_draws(draws: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Shares, caught counts and median delays averaged over calibration draws."""
    kinds = {}
    for kind in draws[0]['kinds']:
        rows = [d['kinds'][kind] for d in draws]
        n = rows[0]['episodes']
        out: dict[str, Any] = {'episodes': n}
        if kind in NOMINAL_KINDS:
            out['alarmed_share'] = float(np.mean([r['alarmed'] / n for r in rows]))
        else:
            out['caught'] = float(np.mean([len(r['delays']) for r in rows]))
            medians = [np.median(r['delays']) for r in rows if r['delays']]
            out['median_delay'] = float(np.mean(medians)) if medians else None
            out['early'] = float(np.mean([r['early'] for r in rows]))
            grasps = [np.median(r['from_grasp']) for r in rows if r['from_grasp']]
            out['median_from_grasp'] = float(np.mean(grasps)) if grasps else None
            out['failed'] = rows[0]['failed']
            out['failed_flagged'] = float(np.mean([r['failed_flagged'] for r in rows]))
        kinds[kind] = out
    return {'band': float(np.mean([d['band'] for d in draws])),
            'band_range': [float(min(d['band'] for d in draws)),
                           float(max(d['band'] for d in draws))],
            'kinds': kinds}


def fit_and_score(demos: Sequence[Episode], tests: Sequence[Episode], config: dict,
                  grid: tuple[int, int], alpha: float
                  ) -> tuple[Scorer, RobotThresholds, dict[str, dict[str, EpisodeScores]]]:
    """The memory cross-fitted from ``demos`` as `fidel build-memory` does: its scorer, its
    thresholds at ``alpha`` and every test episode scored against it as the node scores."""
    fitted = cross_fit([d.encoded for d in demos], config, grid, steps=None, seed=0)
    thresholds, _ = fitted.calibrate(alpha)
    scorer = scorer_for(fitted.memory)
    return (scorer, thresholds,
            {t.name: score_calibration_episode(scorer, t.encoded) for t in tests})


def study_set(directory: Path, draws: int = DRAWS, seed: int = 0, alpha: float = ALPHA,
              n_runs: int = N_RUNS) -> dict[str, Any]:
    """The report of one scene set (see the module docstring)."""
    started = time.monotonic()
    demos, tests, config, grid = load_set(directory)
    scorer, thresholds, scored = fit_and_score(demos, tests, config, grid, alpha)
    kinds = sorted({t.kind for t in tests})
    report: dict[str, Any] = {
        'set': directory.name, 'alpha': alpha, 'rule': DEFAULT_RULE,
        'demonstrations': len(demos), 'steps': scorer.steps,
        'episodes': {k: sum(t.kind == k for t in tests) for k in kinds},
        'bands': {'demonstrations': decide(thresholds, scored, tests)}}
    paths = scene_hands(directory, [*demos, *tests])
    if paths is not None:
        report['hand'] = hand_reach([paths[d.name] for d in demos], tests, paths,
                                    first_alarms(report['bands']['demonstrations']))
    rng = np.random.default_rng(seed)
    for kind in RUN_KINDS:
        pool = sorted((t for t in tests if t.kind == kind), key=lambda t: t.name)
        if len(pool) <= n_runs:
            continue
        results = []
        for _ in range(draws):
            chosen = set(rng.choice(len(pool), n_runs, replace=False).tolist())
            runs = [scored[pool[i].name] for i in sorted(chosen)]
            held = [t for t in tests if t.name not in {pool[i].name for i in chosen}]
            results.append(decide(calibrate_cameras_on_runs(thresholds, runs), scored, held))
        report['bands'][f'runs:{kind}'] = _mean_over_draws(results)
    report['seconds'] = round(time.monotonic() - started, 1)
    return report


def cut_to_duration(episode: Episode, duration_ns: int) -> Episode:
    """The episode's frames stamped at most ``duration_ns`` after its first."""
    e = episode.encoded
    assert e.stamps_ns is not None and e.frame_indices is not None
    assert isinstance(e.features, torch.Tensor)  # one camera
    n = int(np.searchsorted(e.stamps_ns - e.stamps_ns[0], duration_ns, side='right'))
    encoded = replace(e, features=e.features[:n], stamps_ns=e.stamps_ns[:n],
                      joints=None if e.joints is None else e.joints[:n],
                      frame_indices=e.frame_indices[:n])
    return replace(episode, encoded=encoded, anomaly=episode.anomaly[:n],
                   failure=episode.failure[:n])


def cross_rate(memory_set: Path, test_set: Path, same_duration: bool = False,
               alpha: float = ALPHA) -> dict[str, Any]:
    """Both sides of the decision on ``test_set``'s episodes of the memory cross-fitted from
    ``memory_set``'s demonstrations (see the module docstring, ``rate``)."""
    demos, memory_tests, config, grid = load_set(memory_set)
    tests = memory_tests if test_set == memory_set else load_set(test_set)[1]
    if same_duration:
        durations = {t.name: int(t.encoded.stamps_ns[-1] - t.encoded.stamps_ns[0])
                     for t in memory_tests if t.encoded.stamps_ns is not None}
        tests = [cut_to_duration(t, durations[t.name])
                 if t.kind in NOMINAL_KINDS and t.name in durations else t for t in tests]
    _, thresholds, scored = fit_and_score(demos, tests, config, grid, alpha)
    return decide(thresholds, scored, tests)


def why(directory: Path, kinds: Sequence[str], every: int = 0,
        alpha: float = ALPHA) -> list[str]:
    """Why each test episode of ``kinds`` alarms where it does, against the memory of the
    set's demonstrations (fit_and_score): its onset and first alarm, and on that frame (with
    ``every``, also on every that many frames from the onset, or from the start for a
    nominal kind) each channel of the fused rule over its scale and the joint farthest from
    the demonstrations' path (Scorer.joint_deviations) with its position and the
    demonstrations' mean and std at the aligned step."""
    demos, tests, config, grid = load_set(directory)
    scorer, thresholds, scored = fit_and_score(demos, tests, config, grid, alpha)
    names = demos[0].encoded.joint_names or []
    scales = thresholds.fused_scales
    lines = [f'{directory.name}: band {thresholds.h_fused:.2f}, scales '
             + ', '.join(f'{display_name(k)} {v:.2f}' for k, v in scales.items())
             + f', {scorer.steps} steps, joint window {scorer.joint_window}']
    for test in tests:
        if test.kind not in kinds:
            continue
        episodes = thresholds.by_camera(scored[test.name])
        steps = next(iter(episodes.values())).memory_step
        channels = {display_name(k): v / scales[k]
                    for k, v in thresholds.channel_values(episodes).items() if k in scales}
        statistic = thresholds.fused_statistic(episodes)
        hits = np.flatnonzero(statistic > thresholds.h_fused)
        first = int(hits[0]) if hits.size else None
        lines.append(f'{test.name} ({test.kind}, {len(statistic)} frames): onset '
                     f'{test.onset if test.onset >= 0 else "none"}, first alarm '
                     f'{"none" if first is None else first}')
        frames = set() if first is None else {first}
        if every > 0:
            frames |= set(range(max(test.onset, 0), len(statistic), every))
        for i in sorted(frames):
            step = int(steps[i])
            values = ' '.join(f'{k} {v[i]:.2f}' for k, v in channels.items())
            line = (f'  {i:4d}{"*" if i == first else " "} step {step:3d} statistic '
                    f'{statistic[i]:.2f}: {values}')
            joints = test.encoded.joints
            if (joints is not None and scorer.joint_mean is not None
                    and scorer.joint_std is not None):
                z = scorer.joint_deviations(joints[i], step)
                j = int(np.nanargmax(z))
                line += (f'; farthest joint {names[j] if j < len(names) else j} z {z[j]:.1f} '
                         f'(at {joints[i][j]:.3f}, demonstrations {scorer.joint_mean[step, j]:.3f}'
                         f' +- {scorer.joint_std[step, j]:.3f})')
            lines.append(line)
    return lines


def path_distances(hand: np.ndarray, paths: Sequence[np.ndarray]) -> np.ndarray:
    """(N,): each of the hand's positions' distance (m) to the nearest position on any of
    ``paths`` (each (M, 3)), at any time: how far the hand goes from where those hands went,
    whatever the pace."""
    points = np.concatenate(list(paths))
    return np.sqrt(((hand[:, None, :] - points[None, :, :]) ** 2).sum(-1)).min(axis=1)


def own_distances(paths: Sequence[np.ndarray]) -> list[float]:
    """Each path's largest distance (m) from the other paths (path_distances): how far one
    demonstration's hand goes from where the others' went."""
    return [float(path_distances(path, [*paths[:i], *paths[i + 1:]]).max())
            for i, path in enumerate(paths)]


def hand_reach(demo_paths: Sequence[np.ndarray], tests: Sequence[Episode],
               test_paths: Mapping[str, np.ndarray],
               first_alarms: Mapping[str, int | None]) -> dict[str, Any]:
    """Where the hands went against the alarms: the furthest any demonstration's hand goes
    from the other demonstrations' paths (``envelope_m``, own_distances) and per kind of
    ``tests`` each episode's furthest from every demonstration's path (path_distances), how
    many go beyond the envelope, and how many of those and of the rest alarmed."""
    own = own_distances(demo_paths)
    envelope = max(own)
    kinds: dict[str, dict[str, Any]] = {}
    for test in tests:
        far = float(path_distances(test_paths[test.name], demo_paths).max())
        row = kinds.setdefault(test.kind, {'episodes': 0, 'furthest_m': [], 'beyond': 0,
                                           'alarmed_beyond': 0, 'within': 0,
                                           'alarmed_within': 0})
        side = 'beyond' if far > envelope else 'within'
        row['episodes'] += 1
        row['furthest_m'].append(far)
        row[side] += 1
        row[f'alarmed_{side}'] += int(first_alarms[test.name] is not None)
    return {'envelope_m': envelope, 'median_own_m': float(np.median(own)), 'kinds': kinds}


def scene_hands(directory: Path, episodes: Sequence[Episode]) -> dict[str, np.ndarray] | None:
    """Each episode's hand path (MetaWorldScene.hand_positions of its recorded joints), by
    name; None for a set without an arm to follow (the toy tabletop)."""
    scenarios = json.loads((directory / 'scenarios.json').read_text())
    if 'metaworld' not in scenarios.get('versions', {}):  # fidel sim's toy tabletop
        return None
    from fidel_ros.sim.metaworld_scenes import MetaWorldScene
    paths = {}
    with MetaWorldScene(scenarios['task'], 32, 32) as scene:
        for episode in episodes:
            e = episode.encoded
            if e.joints is None or list(e.joint_names or []) != scene.joint_names:
                raise ValueError(f'{e.name}: its joint states are not the scene\'s joints '
                                 f'({", ".join(scene.joint_names)})')
            paths[e.name] = scene.hand_positions(e.joints)
    return paths


def hand_text(name: str, reach: dict[str, Any], kinds: Sequence[str]) -> list[str]:
    """hand_reach in lines, the given kinds in that order."""
    lines = [f"{name}: the demonstrations' hands go at most "
             f"{100 * reach['envelope_m']:.1f} cm from the others' paths (median "
             f"{100 * reach['median_own_m']:.1f} cm)"]
    for kind in kinds:
        row = reach['kinds'].get(kind)
        if row is None:
            continue
        far = np.array(row['furthest_m'])
        lines.append(
            f"  {kind}: {row['episodes']} episodes, the hand's furthest from the "
            f"demonstrations' paths {100 * np.median(far):.1f} cm (median; largest "
            f"{100 * far.max():.1f}); {row['beyond']} further than any demonstration goes, "
            f"{row['alarmed_beyond']} of them alarmed; of the other {row['within']}, "
            f"{row['alarmed_within']} alarmed")
    return lines


def hand_paths(directory: Path, kinds: Sequence[str], alpha: float = ALPHA) -> list[str]:
    """Where the hand goes, against the alarms (a Meta-World set): the hand's position in
    each frame by forward kinematics of the recorded joints through the scene's model
    (scene_hands), hand_reach against the study's first alarms (the demonstrations' band),
    in lines."""
    demos, tests, config, grid = load_set(directory)
    paths = scene_hands(directory, [*demos, *tests])
    if paths is None:
        return [f'{directory.name}: the toy tabletop has no arm to follow']
    _, thresholds, scored = fit_and_score(demos, tests, config, grid, alpha)
    reach = hand_reach([paths[d.name] for d in demos], tests, paths,
                       first_alarms(decide(thresholds, scored, tests)))
    return hand_text(directory.name, reach, kinds)


def _delay_text(row: dict[str, Any], draws: bool) -> str:
    """'median delay (caught/episodes)', and a missed grasp's median from the fingers
    closing after a slash."""
    if draws:
        delay, grasp = row['median_delay'], row.get('median_from_grasp')
        text = (f"{'-' if delay is None else f'{delay:.0f}'} "
                f"({row['caught']:.1f}/{row['episodes']})")
    else:
        grasp = np.median(row['from_grasp']) if row.get('from_grasp') else None
        delay = f"{np.median(row['delays']):.0f}" if row['delays'] else '-'
        text = f"{delay} ({len(row['delays'])}/{row['episodes']})"
    return text + ('' if grasp is None else f' / {grasp:.0f}')


def format_report(report: dict[str, Any]) -> str:
    """Markdown tables of one set's report: nominal alarms, then detection."""
    lines = [f"### {report['set']} ({report['demonstrations']} demonstrations, "
             f"T={report['steps']}, alpha {report['alpha']})", '']
    bands = report['bands']
    nominal = [k for k in NOMINAL_KINDS if k in report['episodes']]
    failures = [k for k in report['episodes'] if k not in NOMINAL_KINDS]
    lines.append('| band | value | ' + ' | '.join(f'{k} alarmed' for k in nominal)
                 + ' | frame AUROC | failure AUROC |')
    lines.append('|' + '---|' * (len(nominal) + 4))
    for source, result in bands.items():
        draws = source != 'demonstrations'
        cells = []
        for kind in nominal:
            row = result['kinds'][kind]
            cells.append(f"{row['alarmed_share']:.2f} of {row['episodes']}" if draws else
                         f"{row['alarmed']}/{row['episodes']}")
        band = f"{result['band']:.2f}" + (
            f" ({result['band_range'][0]:.2f}-{result['band_range'][1]:.2f})" if draws else '')
        auroc = bands['demonstrations']
        lines.append(f"| {source} | {band} | " + ' | '.join(cells)
                     + f" | {auroc['auroc']:.3f} | {auroc['failure_auroc']:.3f} |")
    lines += ['', 'Median frames from the labelled onset to the first alarm (caught of episodes); '
              "for a missed grasp also from the fingers' closing, after a slash.", '',
              '| band | ' + ' | '.join(failures) + ' |',
              '|' + '---|' * (len(failures) + 1)]
    for source, result in bands.items():
        draws = source != 'demonstrations'
        lines.append(f'| {source} | ' + ' | '.join(
            _delay_text(result['kinds'][k], draws) for k in failures) + ' |')
    if 'hand' in report:
        lines += ['', 'Where the hands went (forward kinematics of the recorded joints), '
                  "against the demonstrations' band's alarms:", '']
        lines += hand_text(report['set'], report['hand'], nominal)
    return '\n'.join(lines)


def _share_text(result: dict[str, Any], kind: str) -> str:
    """A runs band's mean share of its policy's other runs alarmed, '-' without that band."""
    row = result.get(f'runs:{kind}', {}).get('kinds', {}).get(kind)
    return '-' if row is None else f"{row['alarmed_share']:.2f}"


def _flagged_text(result: dict[str, Any], kind: str) -> str:
    """A runs band's failed tasks flagged (mean over draws), '-' without that band or in a
    report written before the count was kept."""
    rows = [row for row in result.get(f'runs:{kind}', {}).get('kinds', {}).values()
            if 'caught' in row]  # the anomalous kinds
    if not rows or any('failed_flagged' not in row for row in rows):
        return '-'
    return f"{sum(row['failed_flagged'] for row in rows):.1f}"


def summary_table(reports: Sequence[dict[str, Any]]) -> str:
    """One row per set of ``run`` reports: both sides of the demonstrations' band (nominal
    runs alarmed per pace, frame and failure-label AUROC, failed tasks flagged, each failure
    kind's median delay from its onset with caught of episodes) and the share of the slower
    and the faster policy's other runs alarmed when calibrated on its runs."""
    failed = {kind for r in reports for kind, row in r['bands']['demonstrations']['kinds'].items()
              if row['failed']}
    failure_kinds = sorted(failed, key=lambda kind: (FAILURE_ORDER.index(kind)
                                                     if kind in FAILURE_ORDER else 99, kind))
    lines = ['| set | task | Hz | demo pace | slower | faster | frame AUROC | failure AUROC | '
             'failed tasks flagged | calibrated on runs: slower / faster | '
             'failed tasks flagged, calibrated: slower / faster | '
             + ' | '.join(failure_kinds) + ' |',
             '|' + '---|' * (11 + len(failure_kinds))]
    for report in reports:
        name = report['set']
        task, rate = SCENE_SETS[name][:2] if name in SCENE_SETS else ('?', float('nan'))
        result = report['bands']['demonstrations']
        kinds = result['kinds']

        def alarmed(kind: str) -> str:
            return (f"{kinds[kind]['alarmed']}/{kinds[kind]['episodes']}" if kind in kinds
                    else '-')

        failed = sum(row['failed'] for row in kinds.values())
        flagged = sum(row['failed_flagged'] for row in kinds.values())
        delays = [_delay_text(kinds[kind], False) if kind in kinds else '-'
                  for kind in failure_kinds]
        lines.append(f"| {name} | {task} | {rate:.0f} | {alarmed('nominal')} | "
                     f"{alarmed('slower')} | {alarmed('faster')} | {result['auroc']:.3f} | "
                     f"{result['failure_auroc']:.3f} | {flagged} of {failed} | "
                     f"{_share_text(report['bands'], 'slower')} / "
                     f"{_share_text(report['bands'], 'faster')} | "
                     f"{_flagged_text(report['bands'], 'slower')} / "
                     f"{_flagged_text(report['bands'], 'faster')} | " + ' | '.join(delays) + ' |')
    return '\n'.join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='python -m benchmarks.pace', description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('command',
                        choices=('generate', 'run', 'grasp', 'rate', 'why', 'hand', 'summary'))
    parser.add_argument('--study', type=Path, default=None,
                        help='folder of the scene sets (every command but summary)')
    parser.add_argument('--reports', type=Path, nargs='+', default=[],
                        help='summary: report JSONs written by run --out')
    parser.add_argument('--sets', nargs='+', default=list(SCENE_SETS), choices=SCENE_SETS)
    parser.add_argument('--out', type=Path, default=None, help='report JSON (run)')
    parser.add_argument('--draws', type=int, default=DRAWS)
    parser.add_argument('--runs', type=int, default=N_RUNS,
                        help='successful runs of a policy per calibration draw')
    parser.add_argument('--threads', type=int, default=1)
    parser.add_argument('--memory-set', choices=SCENE_SETS, default=None,
                        help="rate: the set whose demonstrations build the memory")
    parser.add_argument('--same-duration', action='store_true',
                        help="rate: cut nominal-kind episodes to their namesake's duration")
    parser.add_argument('--kinds', nargs='+', default=['slower', 'faster'],
                        help='why, hand: the kinds of test episode to explain')
    parser.add_argument('--every', type=int, default=0,
                        help='why: also every N frames from the onset (0: the first alarm)')
    args = parser.parse_args(argv)
    if args.command == 'summary':
        if not args.reports:
            parser.error('summary needs --reports (the JSONs of run --out)')
        print(summary_table([r for path in args.reports for r in json.loads(path.read_text())]))
        return 0
    if args.study is None:
        parser.error(f'{args.command} needs --study (the folder of the scene sets)')
    set_threads(args.threads)
    if args.command == 'generate':
        generate(args.study, args.sets)
        return 0
    if args.command == 'grasp':
        for name in args.sets:
            if SCENE_SETS[name][0] == 'toy':
                print(f'{name}: the toy tabletop has no grasp physics to re-run; skipped')
                continue
            grips = grasp_offsets(args.study / name)
            reference = mean_orientation(np.stack([g.end_quaternion
                                                   for g in grips['demonstrations']]))
            for kind, held in grips.items():
                values = [g.offset for g in held if g.offset is not None]
                if values:
                    print(f'{name} {kind}: the object {1000 * np.mean(values):.1f} mm below the '
                          f'hand (sd {1000 * np.std(values):.1f}, range '
                          f'{1000 * min(values):.1f} to {1000 * max(values):.1f}, '
                          f'{len(values)} episodes)', flush=True)
                if held:
                    turned = turned_degrees(np.stack([g.end_quaternion for g in held]),
                                            reference)
                    print(f"{name} {kind}: at the end the object turned {np.median(turned):.1f}"
                          f" degrees from the demonstrations' mean orientation (median; range "
                          f'{turned.min():.1f} to {turned.max():.1f}, {len(held)} episodes)',
                          flush=True)
        return 0
    if args.command == 'hand':
        for name in args.sets:
            print('\n'.join(hand_paths(args.study / name, args.kinds)), flush=True)
        return 0
    if args.command == 'why':
        for name in args.sets:
            print('\n'.join(why(args.study / name, args.kinds, args.every)), '\n', flush=True)
        return 0
    if args.command == 'rate':
        if args.memory_set is None:
            parser.error('rate needs --memory-set (the set whose demonstrations build the '
                         'memory)')
        for name in args.sets:
            result = cross_rate(args.study / args.memory_set, args.study / name,
                                args.same_duration)
            shares = ', '.join(f"{kind} {row['alarmed']}/{row['episodes']}"
                               for kind, row in result['kinds'].items()
                               if kind in NOMINAL_KINDS)
            print(f"memory of {args.memory_set}, episodes of {name}: band "
                  f"{result['band']:.2f}, frame AUROC {result['auroc']:.3f}, alarmed: {shares}",
                  flush=True)
        return 0
    reports = []
    for name in args.sets:
        report = study_set(args.study / name, draws=args.draws, n_runs=args.runs)
        reports.append(report)
        print(format_report(report), '\n', flush=True)
    if args.out is not None:
        args.out.write_text(json.dumps(reports, indent=1))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
