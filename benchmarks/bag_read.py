"""What reading a bag's joint sources ahead costs: episodes read as `fidel replay` reads them
(every frame decoded, each paired with the nearest joint state of each source), and the
read-ahead alone (the joint messages' names, fidel_ros.io.bags.Episode.read_joint_sources).

    python -m benchmarks.bag_read EPISODES...
"""

from __future__ import annotations

import argparse
import time
from typing import Sequence

from fidel_ros.errors import FidelError
from fidel_ros.io.bags import Episode
from fidel_ros.io.episodes import find_episodes


def time_reads(paths: Sequence[str]) -> dict[str, float]:
    """Seconds to read every episode under ``paths`` whole, and of those the read-ahead of
    their joint sources (each episode read once before, so that neither pays for the disk);
    the episodes and frames read."""
    episodes, frames, ahead, whole = 0, 0, 0.0, 0.0
    for source in find_episodes(list(paths)):
        episode = source.open()
        for _ in episode:   # once untimed: the files in the page cache, as for both below
            pass
        started = time.perf_counter()
        if isinstance(episode, Episode):   # a LeRobot episode has one state a frame
            episode.read_joint_sources()
        ahead += time.perf_counter() - started
        started = time.perf_counter()
        frames += sum(1 for _ in episode)
        whole += time.perf_counter() - started
        episodes += 1
    return {'episodes': episodes, 'frames': frames, 'read_s': whole, 'read_ahead_s': ahead}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='python -m benchmarks.bag_read',
                                     description=__doc__.splitlines()[0])
    parser.add_argument('episodes', nargs='+', help='bags, or folders of them')
    args = parser.parse_args(argv)
    try:
        t = time_reads(args.episodes)
    except FidelError as error:
        parser.exit(2, f'{parser.prog}: error: {error}\n')
    print(f'{t["episodes"]} episodes, {t["frames"]} frames: read whole in {t["read_s"]:.2f} s '
          f'({1000 * t["read_s"] / max(t["frames"], 1):.2f} ms a frame), of which the joint '
          f'sources read ahead {t["read_ahead_s"]:.2f} s '
          f'({1000 * t["read_ahead_s"] / max(t["frames"], 1):.2f} ms a frame)')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
