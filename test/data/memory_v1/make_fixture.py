"""How the files of this folder were made (run from the repository root, with the code of
main at commit 32de6a8, before a memory could hold several cameras):

- ``episode_v1/``: this script (a toy episode with a displaced object, 16 frames of 64x64);
- ``memory_v1.safetensors``: ``fidel build-memory`` on 8 toy demonstrations of 64x64, 16
  frames (``generate_toy_scenarios(..., n_demos=8, n_tests=0, seed=5, size=(64, 64),
  n_frames=16)``): a memory of format version 1, one camera;
- ``scores.csv`` and ``scores_without_joints.csv``: ``fidel replay episode_v1 --memory
  memory_v1.safetensors --compare-rules`` (the second with ``--joint-topic /none``).

test/tools/test_memory_v1.py replays them with today's code: the same rows but latency.
"""

from pathlib import Path

from fidel_ros.io.bags import write_episode_bag
from fidel_ros.sim.toy import JOINT_NAMES, make_episode

OUT = Path('/tmp/fx')
START_NS = 1_735_689_600 * 10**9


def main() -> None:
    episode = make_episode(777, n_frames=16, anomaly='displaced_object', size=(64, 64))
    frames = ((START_NS + i * 100_000_000, rgb, joints)
              for i, (rgb, joints) in enumerate(zip(episode.frames, episode.joints)))
    write_episode_bag(OUT / 'episode_v1', frames, joint_names=list(JOINT_NAMES))


if __name__ == '__main__':
    main()
