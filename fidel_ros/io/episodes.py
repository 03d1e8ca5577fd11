"""Where episodes come from: ROS 2 bags and LeRobot dataset episodes behind one source type.

`find_episodes` expands the paths a command is given (bags, folders of bags, LeRobot dataset
directories) into `EpisodeSource`s; `EpisodeSource.open` reads one as a stream of
`Frame`s, a bag through fidel_ros.io.bags, a LeRobot episode through fidel_ros.io.lerobot.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from fidel_ros.io.bags import (BagError, DEFAULT_IMAGE_TOPIC, DEFAULT_JOINT_TOPIC, Episode,
                               episode_name, EpisodeNotFoundError, is_bag_path)
from fidel_ros.io.lerobot import episode_name_for, LeRobotDataset, LeRobotEpisode, STATE_KEY


@dataclass(frozen=True)
class EpisodeSource:
    """Where one episode comes from: a bag, or one episode of a LeRobot dataset."""

    name: str
    path: Path
    kind: str = 'bag'  # 'bag' or 'lerobot'
    episode_index: int | None = None
    state_key: str = STATE_KEY  # LeRobot: the feature holding the joint states

    def open(self, image_topic: str = DEFAULT_IMAGE_TOPIC,
             joint_topic: str | None = DEFAULT_JOINT_TOPIC,
             camera: str | None = None) -> Episode | LeRobotEpisode:
        """Open as an episode (``Episode`` or ``LeRobotEpisode``)."""
        if self.kind == 'lerobot':
            assert self.episode_index is not None
            return LeRobotDataset(self.path).episode(self.episode_index, camera=camera,
                                                     state_key=self.state_key)
        return Episode(self.path, image_topic=image_topic, joint_topic=joint_topic)

    def __fspath__(self) -> str:
        # lets bag sources be passed where a path is expected
        if self.kind != 'bag':
            raise TypeError(f'LeRobot episode {self.name!r} is not a single file or directory')
        return str(self.path)


def open_episode(path: Any, image_topic: str = DEFAULT_IMAGE_TOPIC,
                 joint_topic: str | None = DEFAULT_JOINT_TOPIC,
                 camera: str | None = None) -> Episode | LeRobotEpisode:
    """Open a bag (directory, .mcap, .db3) or an ``EpisodeSource`` as an episode.

    ``camera`` (a LeRobot camera key) only applies to LeRobot sources. A missing joint
    topic is not an error: the frames then carry ``joints=None``.
    """
    if isinstance(path, EpisodeSource):
        return path.open(image_topic=image_topic, joint_topic=joint_topic,
                         camera=camera)
    return Episode(path, image_topic=image_topic, joint_topic=joint_topic)


def lerobot_sources(root: str | Path, episodes: set[int] | None = None
                    ) -> list[EpisodeSource]:
    """The episodes of a LeRobot dataset (or the selected ones) as sources, in index order."""
    dataset = LeRobotDataset(root)
    return [EpisodeSource(episode_name_for(i, dataset.name), dataset.root, 'lerobot', i)
            for i in dataset.select(episodes)]


def _is_lerobot(path: Path) -> bool:
    return (path / 'meta' / 'info.json').is_file()


def find_episodes(paths: Iterable[str | Path], episodes: set[int] | None = None,
                  state_key: str | None = None) -> list[EpisodeSource]:
    """Expand bag directories, bare .mcap/.db3 files, folders of bags and LeRobot datasets.

    Folders are searched one level deep (sorted by name). LeRobot episodes are named
    ``<dataset directory>/episode_000000``; ``episodes`` selects episode indices of every
    LeRobot dataset given (see lerobot.parse_episode_selection) and ``state_key`` is their
    joint-state feature. Raises EpisodeNotFoundError for a path that does not exist or holds
    no episode, BagError for duplicate episode names (results and labels are keyed by name).
    """
    found = _find(paths, episodes)
    if episodes is not None and not any(s.kind == 'lerobot' for s in found):
        raise BagError('--episodes selects episodes of LeRobot datasets, but none was given; '
                       'name the bags to use instead')
    if state_key is not None:
        found = [replace(s, state_key=state_key) if s.kind == 'lerobot' else s
                 for s in found]
    names: dict[str, Path] = {}
    for source in found:
        if source.name in names:
            what = ('two LeRobot datasets in directories of the same name both have an '
                    'episode' if source.kind == 'lerobot' else 'two episodes are both')
            raise BagError(
                f'{what} named {source.name!r} ({names[source.name]} and {source.path}); '
                'rename one directory, results and labels are keyed by episode name')
        names[source.name] = source.path
    return found


def _find(paths: Iterable[str | Path], episodes: set[int] | None) -> list[EpisodeSource]:
    found: list[EpisodeSource] = []
    for raw in paths:
        path = Path(raw)
        if not path.exists():
            raise EpisodeNotFoundError(f'{path} does not exist')
        if is_bag_path(path):
            found.append(EpisodeSource(episode_name(path), path))
        elif path.is_dir() and _is_lerobot(path):
            found.extend(lerobot_sources(path, episodes))
        elif path.is_dir():
            inner = [p for p in sorted(path.iterdir()) if is_bag_path(p) or
                     (p.is_dir() and _is_lerobot(p))]
            if not inner:
                raise EpisodeNotFoundError(
                    f'{path} holds no ROS 2 bag (directory with metadata.yaml, .mcap or .db3 '
                    'file) and is not a LeRobot dataset (meta/info.json)')
            found.extend(_find(inner, episodes))
        else:
            raise BagError(f'{path} is not a bag: expected a .mcap or .db3 file, a bag '
                           'directory, a folder of bags or a LeRobot dataset')
    return found


def dataset_tasks(sources: Sequence[EpisodeSource]) -> list[str]:
    """Task texts of the LeRobot episodes among ``sources``, most frequent first."""
    counts: dict[str, int] = {}
    datasets: dict[Path, LeRobotDataset] = {}
    for source in sources:
        if source.kind != 'lerobot' or source.episode_index is None:
            continue
        if source.path not in datasets:
            datasets[source.path] = LeRobotDataset(source.path)
        for task in datasets[source.path].episode_tasks(source.episode_index):
            counts[task] = counts.get(task, 0) + 1
    return sorted(counts, key=lambda t: -counts[t])
