"""Scenario sets from the toy tabletop renderer, in the layout `fidel sim` writes.

    OUT/demos/<name>/    nominal demonstrations (MCAP bags)
    OUT/tests/<name>/    test episodes, nominal and with injected anomalies
    OUT/labels.csv       episode,frame,anomaly,failure,kind,onset

The toy scene needs no physics engine and renders in milliseconds, so CI and quick trials
use it; `fidel sim` (Meta-World on MuJoCo) is the realistic one. With ``wrist``, each bag
holds a second camera, the toy's wrist view (fidel_ros.sim.toy), on ``/wrist/image_raw``
at the fixed view's stamps, as `fidel sim --cameras fixed,wrist` writes it.
"""

import csv
import json
from collections.abc import Mapping, Sequence
from pathlib import Path

from tqdm import tqdm

from fidel_ros.io.bags import list_topics, write_cameras_bag
from fidel_ros.sim.generate import CAMERA_TOPICS
from fidel_ros.sim.plans import interleave
from fidel_ros.sim.toy import ANOMALIES, FAILURE_KINDS, JOINT_NAMES, make_episode, \
    NOMINAL_KINDS, nominal_variant, TASK, ToySceneError

# The default test cycle: nominal, then these kinds.
TEST_KINDS = (None, 'foreign_object', 'light_change', 'displaced_object', 'put_back')
RATE_HZ = 10.0
LABEL_COLUMNS = ('episode', 'frame', 'anomaly', 'failure', 'kind', 'onset')
START_NS = 1_735_689_600 * 10**9


def _write(out: Path, split: str, name: str, episode) -> Path:
    path = out / split / name
    wrist = episode.wrist_frames is not None
    if (path / 'metadata.yaml').is_file():
        if (CAMERA_TOPICS['wrist'][0] in list_topics(path)) != wrist:
            raise ToySceneError(f'{path} was written {"without" if wrist else "with"} the '
                                'wrist camera; use a new output folder or delete this one')
        return path
    period_ns = int(1e9 / RATE_HZ)
    views = [episode.frames] + ([episode.wrist_frames] if wrist else [])
    cameras = [CAMERA_TOPICS['fixed'], CAMERA_TOPICS['wrist']][:len(views)]
    frame_sets = ((START_NS + i * period_ns, images, joints)
                  for i, (images, joints) in enumerate(zip(zip(*views), episode.joints)))
    write_cameras_bag(path, frame_sets, cameras, storage='mcap', joint_names=list(JOINT_NAMES))
    return path


def _check_kinds(kinds: Sequence[str | None]) -> None:
    unknown = [k for k in kinds if k not in ANOMALIES and k not in NOMINAL_KINDS]
    if unknown:
        raise ToySceneError(f'unknown toy anomaly kind(s) {", ".join(map(str, unknown))}; '
                            f'known: {", ".join(ANOMALIES)} and the nominal kinds '
                            f'{", ".join(NOMINAL_KINDS)}')


def generate_toy_scenarios(out_dir: str | Path, n_demos: int = 12, n_tests: int = 5,
                           seed: int = 0, size: tuple[int, int] = (128, 128),
                           n_frames: int = 40, progress: bool = True,
                           kinds: Sequence[str] | None = None,
                           time_cap: float = 1.0,
                           counts: Mapping[str, int] | None = None,
                           wrist: bool = False) -> dict:
    """Write a toy scenario set (reusing episodes already written); returns its summary.

    Test episodes cycle nominal and ``kinds`` (default: foreign_object, light_change,
    displaced_object, put_back), or, with ``counts`` ({kind: episodes}, 'nominal' among
    them), are that many of each kind spread evenly over the plan (``n_tests`` and
    ``kinds`` are then unused). Kinds are the anomalies and the nominal kinds (slower,
    faster, paused: labelled anomaly=0, failure=0). Episodes of failure kinds last
    ``time_cap`` times the nominal length. Labels: anomaly=1 on the frames showing the
    anomaly, failure=1 from the onset to the end in episodes of a failure kind.
    ``wrist``: a second camera in every bag (the summary's 'image_topics').
    """
    if counts is not None:
        counts = dict(counts)
        if any(not isinstance(n, int) or n < 0 for n in counts.values()):
            raise ToySceneError(f'test counts must be whole numbers >= 0; got {counts}')
        _check_kinds([k for k in counts if k != 'nominal'])
        test_kinds = [None if k == 'nominal' else k for k in interleave(counts)]
        listed = [k for k in counts if k != 'nominal']
    else:
        cycle = TEST_KINDS if kinds is None else (None, *kinds)
        _check_kinds(cycle[1:])
        test_kinds = [cycle[i % len(cycle)] for i in range(n_tests)]
        listed = [k for k in cycle[1:] if k is not None]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows, episodes = [], []
    plan: list[tuple[str, str, str | None]] = [
        ('demos', f'demo_{i:03d}', None) for i in range(n_demos)]
    for i, kind in enumerate(test_kinds):
        plan.append(('tests', f'test_{i:03d}_{kind or "nominal"}', kind))
    for index, (split, name, kind) in enumerate(tqdm(plan, desc='toy scenes', unit='episode',
                                                     disable=not progress)):
        episode_seed = seed * 1000 + index
        variant = nominal_variant(kind, episode_seed, n_frames) if kind in NOMINAL_KINDS \
            else {}
        anomaly = kind if kind in ANOMALIES else None
        episode = make_episode(episode_seed, n_frames=n_frames, anomaly=anomaly, size=size,
                               time_cap=time_cap, wrist=wrist, **variant)
        _write(out, split, name, episode)
        failure = kind in FAILURE_KINDS
        record = {'name': name, 'split': split, 'kind': kind or 'nominal',
                  'frames': len(episode.frames), 'onset': episode.onset, 'failure': failure}
        if variant:
            record['variant'] = {'speed': variant.get('speed', 1.0), **(
                {'pause_start': episode.pause[0], 'pause_frames': episode.pause[1]}
                if episode.pause else {})}
        episodes.append(record)
        if split == 'tests':
            for frame, anomalous in enumerate(episode.anomaly_labels):
                failed = failure and episode.onset is not None and frame >= episode.onset
                rows.append({'episode': name, 'frame': frame, 'anomaly': int(anomalous),
                             'failure': int(failed),
                             'kind': kind or 'nominal',
                             'onset': -1 if episode.onset is None else episode.onset})
    # The columns fidel sim writes (the kind and onset columns too).
    with (out / 'labels.csv').open('w', newline='') as handle:
        writer = csv.DictWriter(handle, LABEL_COLUMNS, lineterminator='\n')
        writer.writeheader()
        writer.writerows(rows)
    summary = {'scenes': 'toy', 'task': TASK, 'seed': seed, 'size': list(size),
               'rate_hz': RATE_HZ, 'time_cap': time_cap, 'n_frames': n_frames,
               'kinds': listed,
               'test_counts': {k or 'nominal': sum(1 for t in test_kinds if t == k)
                               for k in dict.fromkeys([None, *listed])},
               **({'image_topics': {view: CAMERA_TOPICS[view][0]
                                    for view in ('fixed', 'wrist')}} if wrist else {}),
               'episodes': episodes}
    (out / 'scenarios.json').write_text(json.dumps(summary, indent=1))
    return summary
