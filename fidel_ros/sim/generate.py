"""``fidel sim``: labelled Meta-World episodes as ROS 2 bags, deterministic and resumable.

Layout of the output folder::

    demos/<name>/      nominal demonstrations (MCAP bags), successful episodes only
    tests/<name>/      test episodes: nominal ones and ones with an injected anomaly
    labels.csv         episode,frame,anomaly,failure,kind,onset (test episodes)
    scenarios.json     settings and, per episode, kind, length, onset, success
    .episodes/         one record per finished episode (what makes a rerun resume)

Every episode is a function of (seed, split, index) alone, so a rerun skips finished
episodes and regenerates only missing or unfinished ones, with identical frames.

Each bag holds ``/joint_states`` and one image topic per camera (``CAMERA_TOPICS``): the
fixed view on ``/camera/image_raw`` and, with ``cameras``, the hand's cameras (the wrist's
on ``/wrist/image_raw``), every camera's image of a frame at the frame's stamp. The labels
are the episode's, one row per frame (a passer-by is labelled while the fixed camera sees it).

Labels: ``anomaly`` is 1 on the frames that show the anomaly (from the onset to the end of
the episode, or only while it lasts for the passing kinds: a passer-by in view, a camera
shake); ``failure`` is 1 from the onset to the end in episodes whose task failed (the
expert did not succeed by the end), 0 everywhere else; ``onset`` is the first anomalous
frame (-1: none). Runs of anomalous kinds last until ``tail`` frames after the task first
succeeds, or to the time cap (``time_cap`` times the nominal run's length, more where the
kind needs it): a failed task keeps the expert trying or idle until the cap, as a real
policy would, so failures have long tails.
"""

from __future__ import annotations

import csv
import io
import json
import math
import shutil
import time
from collections.abc import Mapping, Sequence
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from fidel_ros.core.choices import DEFAULT_IMAGE_TOPIC, DEFAULT_JOINT_TOPIC
from fidel_ros.sim.anomalies import ANOMALIES, Anomaly, make_anomaly
from fidel_ros.sim.metaworld_scenes import Camera, MetaWorldScene, parse_cameras, SimError
from fidel_ros.sim.plans import interleave
from fidel_ros.sim.rollout import rollout
from fidel_ros.sim.trace import Trace

DEFAULT_TASK = 'pick-place-v3'
DEFAULT_KINDS = ('distractor', 'lighting', 'drop', 'miss')
DEFAULT_DEMOS = 10
DEFAULT_TESTS = 8
DEFAULT_SIZE = 128
DEFAULT_MAX_STEPS = 150
DEFAULT_RATE_HZ = 20.0
# Stamps start here (2025-01-01T00:00:00Z) in every episode, so that bags are reproducible.
START_NS = 1_735_689_600 * 1_000_000_000
LABEL_HEADER = ('episode', 'frame', 'anomaly', 'failure', 'kind', 'onset')
FORMAT_VERSION = 2
DEFAULT_TIME_CAP = 2.0
# Each camera's (image topic, frame_id) in the bags.
CAMERA_TOPICS = {
    'fixed': (DEFAULT_IMAGE_TOPIC, 'camera'),
    'wrist': ('/wrist/image_raw', 'wrist'),
    'behind': ('/behind/image_raw', 'behind'),
}
_SPLIT_KEYS = {'demos': 0, 'tests': 1}
_MAX_ATTEMPTS = 20
# What the semantic filter is told the robot is doing (scenarios.json 'task_description').
TASK_DESCRIPTIONS = {
    'pick-place-v3': 'pick up the red puck from the table and place it at the blue target '
                     'sphere in the air',
    'push-v3': 'push the red puck across the table to the goal',
    'reach-v3': 'move the gripper to the goal position',
    'drawer-open-v3': 'open the drawer by pulling its handle',
    'drawer-close-v3': 'close the drawer by pushing it',
    'button-press-topdown-v3': 'press the button from above',
}
_SUMMARY_KEYS = ('name', 'split', 'kind', 'env_seed', 'length', 'nominal_length', 'onset',
                 'anomaly_frames', 'success', 'first_success', 'failure', 'variant')


def _episode_seeds(seed: int, split: str, index: int, attempt: int) -> tuple[int, int]:
    """(environment seed, anomaly seed) for one attempt at one episode."""
    seq = np.random.SeedSequence(entropy=int(seed),
                                 spawn_key=(_SPLIT_KEYS[split], int(index), int(attempt)))
    env_seed, anomaly_seed = seq.generate_state(2, dtype=np.uint32)
    return int(env_seed), int(anomaly_seed)


def parse_size(value: int | str | Sequence[int]) -> tuple[int, int]:
    """128 -> (128, 128); '160x120' -> (160, 120) as (width, height)."""
    try:
        if isinstance(value, str):
            parts = value.lower().split('x')
            if len(parts) not in (1, 2):
                raise ValueError(value)
            width, height = int(parts[0]), int(parts[-1])
        elif isinstance(value, (int, np.integer)):
            width = height = int(value)
        else:
            width, height = (int(v) for v in value)
    except (ValueError, TypeError):
        raise SimError(f'image size {value!r} is not N or WxH (e.g. 128 or 160x120)') from None
    if not (16 <= width <= 2048 and 16 <= height <= 2048):
        raise SimError(f'image size {width}x{height} is out of range; use 16..2048 pixels')
    return width, height


def parse_kinds(kinds: str | Sequence[str] | None) -> tuple[str, ...]:
    """Anomaly kinds from a list or a comma-separated string ('all': every kind)."""
    if kinds is None:
        return DEFAULT_KINDS
    items = [k.strip() for k in kinds.split(',')] if isinstance(kinds, str) else list(kinds)
    items = [k for k in items if k]
    if items == ['all']:
        return tuple(ANOMALIES)
    unknown = [k for k in items if k not in ANOMALIES]
    if unknown:
        raise SimError(f'unknown anomaly kind(s) {", ".join(unknown)}; known kinds: '
                       f'{", ".join(ANOMALIES)} (or all)')
    return tuple(dict.fromkeys(items))


def episode_plan(n_demos: int, n_tests: int, kinds: Sequence[str],
                 counts: Mapping[str, int] | None = None) -> list[tuple[str, int, str, str]]:
    """(split, index, kind, name) of every episode; test kinds cycle nominal, *kinds, or,
    with ``counts`` ({kind: episodes}, 'nominal' among them), that many of each, spread
    evenly (n_tests and kinds are then unused)."""
    plan = [('demos', i, 'nominal', f'demo_{i:03d}') for i in range(n_demos)]
    if counts is not None:
        test_kinds = interleave(counts)
    else:
        cycle = ['nominal', *kinds]
        test_kinds = [cycle[i % len(cycle)] for i in range(n_tests)]
    for i, kind in enumerate(test_kinds):
        plan.append(('tests', i, kind, f'test_{i:03d}_{kind}'))
    return plan


def parse_counts(counts: str | Mapping[str, int]) -> dict[str, int]:
    """{kind: episodes} from a mapping or 'nominal=40,slower=12,drop=6'; kinds checked."""
    if isinstance(counts, str):
        items: dict[str, int] = {}
        for part in filter(None, (p.strip() for p in counts.split(','))):
            kind, _, number = part.partition('=')
            try:
                items[kind.strip()] = int(number)
            except ValueError:
                raise SimError(f'test count {part!r} is not KIND=N') from None
    else:
        items = {str(k): v for k, v in counts.items()}
    parse_kinds([k for k in items if k != 'nominal'])
    if any(not isinstance(n, int) or n < 0 for n in items.values()):
        raise SimError(f'test counts must be whole numbers >= 0; got {items}')
    return items


def _versions() -> dict[str, str]:
    found = {}
    for name in ('metaworld', 'mujoco'):
        try:
            found[name] = version(name)
        except PackageNotFoundError:
            found[name] = 'missing'
    return found


def _ended_otherwise(trace: Trace, anomaly: Anomaly) -> bool:
    """Whether the run ended otherwise than the anomaly's kind says it must."""
    if anomaly.outcome == 'succeed':
        return not trace.succeeded
    if anomaly.outcome == 'fail':
        return trace.first_success is not None
    return False


class _Generator:
    """Holds the scene and settings while episodes are generated one by one."""

    def __init__(self, out: Path, settings: dict[str, Any], camera: Camera,
                 antialias: bool) -> None:
        self.out = out
        self.settings = settings
        self.width, self.height = settings['size']
        self.steps_per_frame = int(settings.get('steps_per_frame', 1))
        self.cameras = tuple(settings.get('cameras', ('fixed',)))
        self.scene = MetaWorldScene(settings['task'], self.width, self.height, camera=camera,
                                    max_steps=settings['max_steps'] * 3 * self.steps_per_frame,
                                    antialias=antialias, cameras=self.cameras)
        self.render_s = 0.0
        self.frames_rendered = 0

    def _cap(self, nominal: Trace, anomaly: Anomaly) -> int:
        s = self.settings
        factor = max(s['time_cap'], anomaly.length_factor)
        return min(math.ceil(len(nominal) * factor), s['max_steps'] * 3)

    def _plan(self, split: str, index: int, kind: str
              ) -> tuple[int, int, Trace, Anomaly | None, int]:
        """First attempt whose nominal run succeeds and whose anomaly can be planned and
        ends as its kind says (physics only, cheap): (env seed, anomaly seed, nominal run,
        planned anomaly, frame limit)."""
        s = self.settings
        reason = 'its expert never succeeded'
        for attempt in range(_MAX_ATTEMPTS):
            env_seed, anomaly_seed = _episode_seeds(s['seed'], split, index, attempt)
            nominal = rollout(self.scene, env_seed, render=False, max_frames=s['max_steps'],
                              tail=s['tail'], steps_per_frame=self.steps_per_frame)
            if not nominal.succeeded:
                continue
            if kind == 'nominal':
                return env_seed, anomaly_seed, nominal, None, len(nominal)
            anomaly = make_anomaly(kind, np.random.default_rng(anomaly_seed))
            try:
                anomaly.plan(nominal)
            except SimError as err:
                reason = str(err)
                continue
            limit = self._cap(nominal, anomaly)
            if anomaly.outcome is not None:
                trial = rollout(self.scene, env_seed, anomaly, render=False, max_frames=limit,
                                tail=s['tail'], steps_per_frame=self.steps_per_frame)
                # A failed task never succeeds, not even for a moment (the run would stop
                # early): it runs to the cap.
                if _ended_otherwise(trial, anomaly):
                    ended = 'failed' if anomaly.outcome == 'succeed' else 'succeeded'
                    reason = f'the task {ended} under {kind} (cap {limit} frames)'
                    continue
                # The trial used the anomaly's random draws: plan a fresh one identically.
                anomaly = make_anomaly(kind, np.random.default_rng(anomaly_seed))
                anomaly.plan(nominal)
            return env_seed, anomaly_seed, nominal, anomaly, limit
        raise SimError(f'{s["task"]}: no usable run for {split} episode {index} ({kind}) in '
                       f'{_MAX_ATTEMPTS} attempts: {reason}; try other --kinds, another '
                       f'--task or a larger --max-steps (now {s["max_steps"]})')

    def episode(self, split: str, index: int, kind: str, name: str) -> dict[str, Any]:
        s = self.settings
        env_seed, _, nominal, anomaly, limit = self._plan(split, index, kind)
        trace = rollout(self.scene, env_seed, anomaly, render=True, max_frames=limit,
                        tail=s['tail'], steps_per_frame=self.steps_per_frame)
        if anomaly is None and (len(trace) != len(nominal)
                                or not np.array_equal(trace.joints, nominal.joints)):
            raise RuntimeError(f'{name}: the rendered run differs from its physics-only '
                               'run; the simulation is not deterministic here')
        if anomaly is not None and _ended_otherwise(trace, anomaly):
            raise RuntimeError(f'{name}: the rendered {kind} run ended otherwise than its '
                               'physics-only run; the simulation is not deterministic here')
        is_anomaly = anomaly is not None and anomaly.is_anomaly
        n = len(trace)
        labelled = trace.anomalous.copy() if is_anomaly else np.zeros(n, dtype=bool)
        if is_anomaly and not labelled.any():
            raise SimError(f'{name}: the {kind} anomaly never showed in the frames')
        self.render_s += trace.render_s
        self.frames_rendered += len(trace)
        self._write_bag(split, name, trace)
        onset = int(np.flatnonzero(labelled)[0]) if is_anomaly else -1
        failed = is_anomaly and not trace.succeeded
        # What a nominal variant did: the arm's speed factor, the pause's first frame and
        # length.
        variant: dict[str, Any] = {}
        if anomaly is not None and hasattr(anomaly, 'speed'):
            variant['arm_speed'] = float(anomaly.speed)
        if anomaly is not None and hasattr(anomaly, 'pause'):
            variant['pause_start'] = int(anomaly.onset or 0)
            variant['pause_frames'] = int(anomaly.pause)
        # A failed task is a failure from the anomaly's onset to the end of the episode.
        failure_frames = (np.arange(n) >= onset) if failed else np.zeros(n, dtype=bool)
        return {
            'name': name, 'split': split, 'index': index, 'kind': kind,
            'env_seed': env_seed, 'length': n, 'nominal_length': len(nominal),
            'onset': onset, 'anomaly_frames': int(labelled.sum()), 'success': trace.succeeded,
            'first_success': trace.first_success, 'failure': failed,
            'anomaly': labelled.astype(int).tolist(),
            'failure_frames': failure_frames.astype(int).tolist(), 'variant': variant,
            'joint_names': list(self.scene.joint_names), 'settings': s,
        }

    def _write_bag(self, split: str, name: str, trace: Trace) -> None:
        # rosbags (about 0.3 s) here: the CLI imports this module to build its parser
        from fidel_ros.io.bags import write_cameras_bag
        period = round(1e9 / self.settings['rate_hz'])
        partial = self.out / '.partial' / name
        if partial.exists():
            shutil.rmtree(partial)
        partial.parent.mkdir(parents=True, exist_ok=True)
        images = zip(trace.frames, *(trace.views[view] for view in self.cameras[1:]))
        write_cameras_bag(
            partial, ((START_NS + k * period, frame_set, q)
                      for k, (frame_set, q) in enumerate(zip(images, trace.joints))),
            [CAMERA_TOPICS[view] for view in self.cameras], storage='mcap',
            joint_names=self.scene.joint_names)
        target = self.out / split / name
        target.parent.mkdir(parents=True, exist_ok=True)
        partial.rename(target)

    def close(self) -> None:
        self.scene.close()


def _record_path(out: Path, name: str) -> Path:
    return out / '.episodes' / f'{name}.json'


def _finished(out: Path, split: str, name: str, settings: dict[str, Any]
              ) -> dict[str, Any] | None:
    """The record of a finished episode, None if it must be (re)generated."""
    bag = out / split / name
    record_path = _record_path(out, name)
    if not record_path.is_file() or not (bag / 'metadata.yaml').is_file():
        return None
    try:
        record = json.loads(record_path.read_text())
    except (OSError, ValueError):
        return None
    if record.get('settings') != settings:
        before = record.get('settings', {})
        diff = sorted(k for k in settings.keys() | before.keys()
                      if before.get(k) != settings.get(k))
        raise SimError(f'{bag} was generated with other settings ({", ".join(diff)} differ); '
                       'use a new output folder or delete this one')
    return record


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + '.tmp')
    tmp.write_text(text)
    tmp.replace(path)


def _labels_text(records: list[dict[str, Any]]) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator='\n')
    writer.writerow(LABEL_HEADER)
    for r in records:
        if r['split'] != 'tests':
            continue
        for frame, (anomaly, failure) in enumerate(zip(r['anomaly'], r['failure_frames'])):
            writer.writerow([r['name'], frame, anomaly, failure, r['kind'], r['onset']])
    return buffer.getvalue()


def generate_scenarios(out_dir: str | Path, task: str = DEFAULT_TASK,
                       n_demos: int = DEFAULT_DEMOS, n_tests: int = DEFAULT_TESTS,
                       seed: int = 0, size: int | str | Sequence[int] = DEFAULT_SIZE,
                       kinds: str | Sequence[str] | None = DEFAULT_KINDS,
                       max_steps: int = DEFAULT_MAX_STEPS, progress: bool = True, *,
                       rate_hz: float = DEFAULT_RATE_HZ, tail: int = 8,
                       time_cap: float = DEFAULT_TIME_CAP, camera: Camera | None = None,
                       antialias: bool = False, steps_per_frame: int = 1,
                       counts: str | Mapping[str, int] | None = None,
                       cameras: str | Sequence[str] = ('fixed',)) -> dict[str, Any]:
    """Generate (or complete) a scenario set in ``out_dir``; returns its summary.

    ``cameras`` ('fixed,wrist' or a list; fixed among them): the views each frame holds,
    each on its own image topic (``CAMERA_TOPICS``; the summary's 'image_topics').

    Test episodes cycle nominal and ``kinds`` (``n_tests`` of them), or, with ``counts``
    ({kind: episodes} or 'nominal=40,slower=12,drop=6'), are that many of each kind spread
    evenly over the plan.

    Episodes end ``tail`` frames after the task first succeeds. Nominal ones must succeed
    within ``max_steps`` frames; anomalous ones stop at the latest at ``time_cap`` times the
    length of their nominal run (or the kind's ``length_factor`` times, if larger), and
    never later than 3 * ``max_steps``: episodes whose task fails run to that cap.
    The summary is what scenarios.json holds plus 'timing' and 'generated'/'reused' names.
    """
    if n_demos < 0 or n_tests < 0 or n_demos + n_tests == 0:
        raise SimError(f'nothing to generate: {n_demos} demos and {n_tests} tests')
    if max_steps < 10:
        raise SimError(f'max_steps {max_steps} is too short for a task; use at least 10')
    if not rate_hz > 0:
        raise SimError(f'rate_hz must be positive, got {rate_hz}')
    if tail < 0:
        raise SimError(f'tail must be >= 0, got {tail}')
    if isinstance(steps_per_frame, bool) or not isinstance(steps_per_frame, int) \
            or steps_per_frame < 1:
        raise SimError(f'steps_per_frame must be a whole number >= 1, got {steps_per_frame!r}')
    if not time_cap >= 1.0:
        raise SimError(f'time_cap must be at least 1 (times the nominal length), got {time_cap}')
    if counts is not None:
        counts = parse_counts(counts)
        kinds = tuple(k for k in counts if k != 'nominal')
        n_tests = sum(counts.values())
        if n_demos < 0 or n_demos + n_tests == 0:
            raise SimError(f'nothing to generate: {n_demos} demos and {n_tests} tests')
    kinds = parse_kinds(kinds)
    width, height = parse_size(size)
    cameras = parse_cameras(cameras)
    camera = camera or Camera()
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise SimError(f'output {out} exists and is not a folder')
    settings = {
        'format': FORMAT_VERSION, 'task': task, 'seed': int(seed), 'size': [width, height],
        'max_steps': int(max_steps), 'rate_hz': float(rate_hz), 'tail': int(tail),
        'time_cap': float(time_cap), 'antialias': bool(antialias),
        # Only when not 1, so that sets generated before it existed resume unchanged.
        **({'steps_per_frame': int(steps_per_frame)} if steps_per_frame != 1 else {}),
        **({'cameras': list(cameras)} if cameras != ('fixed',) else {}),
        'camera': {'lookat': list(camera.lookat), 'distance': camera.distance,
                   'azimuth': camera.azimuth, 'elevation': camera.elevation},
        'versions': _versions(),
    }
    plan = episode_plan(n_demos, n_tests, kinds, counts)
    # A folder fidel sim did not write (no .episodes: recordings of a robot, the toy
    # generator's) would have the episodes named like the plan's replaced and its labels.csv
    # overwritten: refused.
    ours = [out / split / name for split, _, _, name in plan] + [out / 'labels.csv']
    clash = [p for p in ours if p.exists()]
    if clash and not (out / '.episodes').is_dir():
        raise SimError(f'{out} holds {", ".join(str(p.relative_to(out)) for p in clash[:3])}'
                       f'{" and more" if len(clash) > 3 else ""}, not written by fidel sim '
                       '(no .episodes folder): they would be replaced; give -o a new folder')
    out.mkdir(parents=True, exist_ok=True)
    (out / '.episodes').mkdir(exist_ok=True)
    shutil.rmtree(out / '.partial', ignore_errors=True)

    t0 = time.perf_counter()
    records, generated, reused = [], [], []
    generator: _Generator | None = None
    bar = tqdm(plan, desc='fidel sim', unit='episode', disable=not progress)
    try:
        for split, index, kind, name in bar:
            bar.set_postfix_str(name)
            record = _finished(out, split, name, settings)
            if record is not None:
                records.append(record)
                reused.append(name)
                continue
            shutil.rmtree(out / split / name, ignore_errors=True)
            if generator is None:
                generator = _Generator(out, settings, camera, antialias)
            record = generator.episode(split, index, kind, name)
            _write_atomic(_record_path(out, name), json.dumps(record))
            records.append(record)
            generated.append(name)
    finally:
        bar.close()
        if generator is not None:
            generator.close()
        shutil.rmtree(out / '.partial', ignore_errors=True)
    elapsed = time.perf_counter() - t0

    _write_atomic(out / 'labels.csv', _labels_text(records))
    summary: dict[str, Any] = {
        **{k: v for k, v in settings.items() if k != 'format'},
        'task_description': TASK_DESCRIPTIONS.get(
            task, f'the Meta-World task {task.rsplit("-v", 1)[0].replace("-", " ")}'),
        'format': FORMAT_VERSION, 'kinds': list(kinds), 'n_demos': n_demos,
        'n_tests': n_tests, 'joint_names': records[0]['joint_names'],
        'image_topic': DEFAULT_IMAGE_TOPIC, 'joint_topic': DEFAULT_JOINT_TOPIC,
        **({'image_topics': {view: CAMERA_TOPICS[view][0] for view in cameras}}
           if cameras != ('fixed',) else {}),
        'test_counts': {kind: sum(1 for split, _, k, _ in plan
                                  if split == 'tests' and k == kind)
                        for kind in ('nominal', *kinds)},
        'episodes': [{k: r.get(k) for k in _SUMMARY_KEYS} for r in records],
    }
    _write_atomic(out / 'scenarios.json', json.dumps(summary, indent=2) + '\n')
    planned = {name for *_, name in plan}
    stale = sorted(p.name for split in _SPLIT_KEYS for p in (out / split).glob('*')
                   if p.is_dir() and p.name not in planned)
    frames = generator.frames_rendered if generator is not None else 0
    render_s = generator.render_s if generator is not None else 0.0
    summary['generated'] = generated
    summary['reused'] = reused
    summary['stale'] = stale
    # A frame is every camera's image of one moment: its render time is theirs together.
    summary['timing'] = {
        'seconds': elapsed, 'frames_rendered': frames, 'views_per_frame': len(cameras),
        'render_s_per_frame': render_s / frames if frames else None,
        'seconds_per_episode': elapsed / len(generated) if generated else None,
    }
    return summary


def print_kinds() -> None:
    """`fidel sim --list-kinds`: each scenario kind with its description, nominal kinds
    (another execution of the task, labelled anomaly=0) marked."""
    for kind, cls in ANOMALIES.items():
        mark = ' [nominal]' if not cls.is_anomaly else ''
        print(f'{kind:13s} {cls.description}{mark}')


def simulate(out: str | Path = 'scenarios', *, task: str = DEFAULT_TASK,
             demos: int = DEFAULT_DEMOS, tests: int = DEFAULT_TESTS, seed: int = 0,
             size: int | str | Sequence[int] = DEFAULT_SIZE,
             kinds: str | Sequence[str] = DEFAULT_KINDS, max_steps: int = DEFAULT_MAX_STEPS,
             rate: float = DEFAULT_RATE_HZ, time_cap: float = DEFAULT_TIME_CAP,
             antialias: bool = False, steps_per_frame: int = 1,
             counts: str | None = None, cameras: str | Sequence[str] = ('fixed',),
             progress: bool = True) -> dict[str, Any]:
    """`fidel sim`: generate (or complete) the scenario set in `out` and print what it
    holds; returns its summary (generate_scenarios'). Raises SimError for a request that
    cannot be met, SimDependencyError without the simulator."""
    summary = generate_scenarios(
        out, task=task, n_demos=demos, n_tests=tests, seed=seed, size=size, kinds=kinds,
        max_steps=max_steps, progress=progress, rate_hz=rate, time_cap=time_cap,
        antialias=antialias, steps_per_frame=steps_per_frame, counts=counts, cameras=cameras)
    timing = summary['timing']
    episodes = summary['episodes']
    test_episodes = [e for e in episodes if e['split'] == 'tests']
    print(f'{out}: {len(episodes) - len(test_episodes)} demos, {len(test_episodes)} tests '
          f'({len(summary["generated"])} generated, {len(summary["reused"])} reused) '
          f'in {timing["seconds"]:.1f} s')
    if timing['render_s_per_frame'] is not None:
        views = timing['views_per_frame']
        print(f'  {timing["frames_rendered"]} frames, '
              f'{1000 * timing["render_s_per_frame"]:.1f} ms/frame rendering'
              + (f' ({views} views: {", ".join(summary["cameras"])})' if views > 1 else ''))
    for e in test_episodes:
        outcome = 'success' if e['success'] else 'FAILED'
        onset = f'onset {e["onset"]:3d}' if e['onset'] >= 0 else 'no anomaly'
        print(f'  {e["name"]:24s} {e["length"]:4d} frames  {onset:11s} {outcome}')
    if summary['stale']:
        print(f'  not in this plan (left in place): {", ".join(summary["stale"])}')
    print(f'  labels: {Path(out) / "labels.csv"}')
    return summary
