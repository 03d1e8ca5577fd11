"""Study: how many E_A frames the per-step statistics of the conformal rules need.

    python -m benchmarks.calibration_window --out DIR [--demos 18 --tests 8]

Renders a Meta-World scenario set, builds a memory (alpha 0.2), scores the calibration
and test episodes once, then calibrates with several `min_samples` (the per-step window
widens until it holds that many E_A frames) and prints, per test episode and rule, whether
an alarm came before the labelled onset and the frame TPR after it.
"""

import argparse
from pathlib import Path

from fidel_ros.tools.build import (build_memory_from_sources, encode_episode,
                                   score_calibration_episode)
from fidel_ros.core.choices import DEFAULT_IMAGE_TOPIC, DEFAULT_JOINT_TOPIC
from fidel_ros.core.calibration import calibrate
from fidel_ros.io.episodes import find_episodes
from fidel_ros.io.labels import read_labels
from fidel_ros.core.backbones import build_encoder
from fidel_ros.core.scoring import Scorer
from fidel_ros.sim.generate import generate_scenarios


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='calibration_window', description=__doc__)
    parser.add_argument('--out', type=Path, required=True)
    parser.add_argument('--demos', type=int, default=18)
    parser.add_argument('--tests', type=int, default=8)
    parser.add_argument('--min-samples', type=int, nargs='+', default=[1, 10, 20, 40])
    args = parser.parse_args(argv)
    generate_scenarios(args.out, n_demos=args.demos, n_tests=args.tests, seed=0, size=128,
                       progress=False)
    encoder = build_encoder('efficientnet-lite0')
    sources = find_episodes([args.out / 'demos'])
    memory, _ = build_memory_from_sources(sources, encoder, steps=None, alpha=0.2,
                                          patch_fraction=0.05, mask_path=None, seed=0,
                                          task='', progress=False)
    scorer = Scorer(memory, search='tracked')

    def scored(source):
        episode = encode_episode(source, encoder, None, DEFAULT_IMAGE_TOPIC,
                                 DEFAULT_JOINT_TOPIC, None)
        return score_calibration_episode(scorer, episode)

    by_name = {s.name: s for s in sources}
    calib_a = [scored(by_name[n]) for n in memory.metadata['split']['calib_a']]
    calib_b = [scored(by_name[n]) for n in memory.metadata['split']['calib_b']]
    labels = read_labels(args.out / 'labels.csv')
    tests = {s.name: scored(s) for s in find_episodes([args.out / 'tests'])}
    print(f'E_A {len(calib_a)} episodes, E_B {len(calib_b)}, T={memory.steps}')
    print('| min_samples | h_time | h_space | episode | CP-time early alarm / TPR | '
          'CP-space early alarm / TPR |')
    print('|---|---|---|---|---|---|')
    for min_samples in args.min_samples:
        thresholds = calibrate(calib_a, calib_b, steps=memory.steps, alpha=0.2,
                               patch_fraction=0.05, min_samples=min_samples)
        for name, episode in sorted(tests.items()):
            decisions = thresholds.decide_episode(episode)
            anomalous = labels[name].anomaly.astype(bool)
            cells = []
            for rule in ('cp_time', 'cp_space'):
                flags = decisions.flags(rule)
                tpr = f'{flags[anomalous].mean():.2f}' if anomalous.any() else '-'
                cells.append(f'{"yes" if flags[~anomalous].any() else "no"} / {tpr}')
            print(f'| {min_samples} | {thresholds.h_time:.2f} | {thresholds.h_space:.2f} | '
                  f'{name} | {cells[0]} | {cells[1]} |')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
