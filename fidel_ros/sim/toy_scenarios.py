"""Scenario sets from the toy tabletop renderer, in the layout `fidel sim` writes.

    OUT/demos/<name>/    nominal demonstrations (MCAP bags)
    OUT/tests/<name>/    test episodes, nominal and with injected anomalies
    OUT/labels.csv       episode,frame,anomaly,failure,kind,onset

The toy scene needs no physics engine and renders in milliseconds, so CI and quick trials
use it; `fidel sim` (Meta-World on MuJoCo) is the realistic one.
"""

import csv
import json
from collections.abc import Sequence
from pathlib import Path

from tqdm import tqdm

from fidel_ros.io.bags import write_episode_bag
from fidel_ros.sim.toy import ANOMALIES, FAILURE_KINDS, JOINT_NAMES, make_episode, TASK, \
    ToySceneError

# The default test cycle: nominal, then these kinds.
TEST_KINDS = (None, 'foreign_object', 'light_change', 'displaced_object', 'put_back')
RATE_HZ = 10.0
LABEL_COLUMNS = ('episode', 'frame', 'anomaly', 'failure', 'kind', 'onset')
START_NS = 1_735_689_600 * 10**9


def _write(out: Path, split: str, name: str, episode) -> Path:
    path = out / split / name
    if (path / 'metadata.yaml').is_file():
        return path
    period_ns = int(1e9 / RATE_HZ)
    frames = ((START_NS + i * period_ns, rgb, joints)
              for i, (rgb, joints) in enumerate(zip(episode.frames, episode.joints)))
    write_episode_bag(path, frames, storage='mcap', joint_names=list(JOINT_NAMES))
    return path


def generate_toy_scenarios(out_dir: str | Path, n_demos: int = 12, n_tests: int = 5,
                           seed: int = 0, size: tuple[int, int] = (128, 128),
                           n_frames: int = 40, progress: bool = True,
                           kinds: Sequence[str] | None = None,
                           time_cap: float = 1.0) -> dict:
    """Write a toy scenario set (reusing episodes already written); returns its summary.

    Test episodes cycle nominal and ``kinds`` (default: foreign_object, light_change,
    displaced_object, put_back); episodes of failure kinds last ``time_cap`` times the
    nominal length. Labels: anomaly=1 on the frames showing the anomaly, failure=1 from
    the onset to the end in episodes of a failure kind.
    """
    cycle = TEST_KINDS if kinds is None else (None, *kinds)
    unknown = [k for k in cycle[1:] if k not in ANOMALIES]
    if unknown:
        raise ToySceneError(f'unknown toy anomaly kind(s) {", ".join(map(str, unknown))}; '
                            f'known: {", ".join(ANOMALIES)}')
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows, episodes = [], []
    plan = [('demos', f'demo_{i:03d}', None, 1.0) for i in range(n_demos)]
    for i in range(n_tests):
        kind = cycle[i % len(cycle)]
        plan.append(('tests', f'test_{i:03d}_{kind or "nominal"}', kind, 1.0))
    for index, (split, name, kind, speed) in enumerate(tqdm(plan, desc='toy scenes',
                                                            unit='episode',
                                                            disable=not progress)):
        episode = make_episode(seed * 1000 + index, n_frames=n_frames, speed=speed,
                               anomaly=kind, size=size, time_cap=time_cap)
        _write(out, split, name, episode)
        failure = kind in FAILURE_KINDS
        episodes.append({'name': name, 'split': split, 'kind': kind or 'nominal',
                         'frames': len(episode.frames), 'onset': episode.onset,
                         'failure': failure})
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
               'rate_hz': RATE_HZ, 'time_cap': time_cap,
               'kinds': [k for k in cycle[1:]], 'episodes': episodes}
    (out / 'scenarios.json').write_text(json.dumps(summary, indent=1))
    return summary
