"""Which cameras the offline tools read, and each recording as frame sets.

`fidel build-memory` is told the cameras (``--image-topic`` repeated for bags, ``--camera``
repeated for LeRobot camera keys, each ``NAME=SOURCE`` or ``SOURCE``); `fidel replay` and
`fidel calibrate` read the memory's cameras (their topics and keys, or the options naming
them). ``FrameSets`` reads one recording: each camera's frames (a bag's image topic, a
LeRobot camera key; the first camera's with their joint states) paired into frame sets by
the one rule of the node (fidel_ros.runtime.frame_sets), with what was not paired counted.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from fidel_ros.core.cameras import camera_name, CameraNameError, parse_camera_sources
from fidel_ros.core.choices import DEFAULT_IMAGE_TOPIC
from fidel_ros.core.memory.memory import Memory
from fidel_ros.errors import ToolError
from fidel_ros.io.bags import Frame
from fidel_ros.io.episodes import EpisodeSource
from fidel_ros.io.lerobot import LeRobotEpisode
from fidel_ros.io.storage import resolve_input
from fidel_ros.runtime.frame_sets import FrameSet, FrameSetPairing, paired_frame_sets


class CameraOptionError(ToolError, ValueError):
    """Camera options that do not name the cameras of the recordings or the memory."""


@dataclass(frozen=True)
class CameraInput:
    """Where one camera's frames are read: its bag ``topic`` and its LeRobot camera ``key``
    (None: the dataset's first video feature)."""

    name: str
    topic: str
    key: str | None = None


def camera_inputs(topics: Sequence[str] = (), keys: Sequence[str] = ()) -> list[CameraInput]:
    """The cameras `fidel build-memory` reads, from its ``--image-topic`` and ``--camera``
    values (each NAME=SOURCE or SOURCE, named by core.cameras.camera_name), in the order of
    the topics (else the keys). Neither: one camera on the default topic. Both: the same
    camera names; one of each: one camera, whatever their names."""
    try:
        by_topic = parse_camera_sources(topics, '--image-topic')
        by_key = parse_camera_sources(keys, '--camera')
    except CameraNameError as exc:
        raise CameraOptionError(str(exc)) from None
    if len(by_topic) <= 1 and len(by_key) <= 1:
        topic = next(iter(by_topic.values()), DEFAULT_IMAGE_TOPIC)
        key = next(iter(by_key.values()), None)
        explicit = _explicit_name(topics) or _explicit_name(keys)
        name = explicit or (next(iter(by_topic)) if by_topic else
                            next(iter(by_key)) if by_key else camera_name(topic))
        return [CameraInput(name, topic, key)]
    if by_topic and by_key and set(by_topic) != set(by_key):
        raise CameraOptionError(
            f'--image-topic names the cameras {", ".join(by_topic)}, --camera '
            f'{", ".join(by_key)}: name each camera alike in both (NAME=TOPIC, NAME=KEY)')
    if not by_topic:
        return [CameraInput(name, DEFAULT_IMAGE_TOPIC, key) for name, key in by_key.items()]
    return [CameraInput(name, topic, by_key.get(name)) for name, topic in by_topic.items()]


def _explicit_name(values: Sequence[str]) -> str | None:
    return values[0].partition('=')[0].strip() if values and '=' in values[0] else None


def check_inputs(inputs: Sequence[CameraInput], sources: Sequence[EpisodeSource]) -> None:
    """Several cameras of LeRobot datasets need their keys (``--camera``), of bags their
    topics (``--image-topic``): CameraOptionError naming what to give. One camera without a
    key is each LeRobot dataset's first camera, which must then be one key for them all."""
    if len(inputs) == 1 and inputs[0].key is None:
        defaults: dict[str, str] = {}  # dataset folder -> its first camera key
        for source in sources:
            if source.kind == 'lerobot' and str(source.path) not in defaults:
                opened = source.open(camera=None)
                if isinstance(opened, LeRobotEpisode):
                    defaults[str(source.path)] = opened.camera_key
        if len(set(defaults.values())) > 1:
            listed = '; '.join(f'{path}: {key}' for path, key in defaults.items())
            raise CameraOptionError(
                f'the LeRobot datasets\' first cameras differ ({listed}): the demonstrations '
                'would come from different cameras; give the camera\'s key, --camera KEY')
    if len(inputs) < 2:
        return
    if any(s.kind == 'lerobot' for s in sources) and any(c.key is None for c in inputs):
        raise CameraOptionError(
            'LeRobot datasets with several cameras: give each camera\'s key, --camera '
            + ' --camera '.join(f'{c.name}=KEY' for c in inputs))
    if any(s.kind == 'bag' for s in sources) and len({c.topic for c in inputs}) < len(inputs):
        raise CameraOptionError(
            'bags with several cameras: give each camera\'s topic, --image-topic '
            + ' --image-topic '.join(f'{c.name}=TOPIC' for c in inputs))


def memory_inputs(memory: Memory, topics: Sequence[str] = (), keys: Sequence[str] = (),
                  force: bool = False) -> tuple[list[CameraInput], list[str]]:
    """The memory's cameras as `fidel replay` and `fidel calibrate` read them (its topics and
    keys; ``topics`` and ``keys``, NAME=SOURCE or, for a memory of one camera, SOURCE,
    override them), with warnings; another camera than the memory's is refused unless
    ``force`` (fidel_ros.io.storage.resolve_input)."""
    names = memory.camera_names
    given = {}
    for what, values in (('--image-topic', topics), ('--camera', keys)):
        try:
            parsed = parse_camera_sources(values, what)
        except CameraNameError as exc:
            raise CameraOptionError(str(exc)) from None
        if len(names) == 1 and len(parsed) == 1 and '=' not in values[0]:
            parsed = {names[0]: next(iter(parsed.values()))}
        unknown = [n for n in parsed if n not in names]
        if unknown:
            raise CameraOptionError(f'{what} names the camera(s) {", ".join(unknown)}; the '
                                    f'memory has {", ".join(names)}: give NAME=SOURCE with '
                                    'one of its names')
        given[what] = parsed
    inputs, notes = [], []
    for camera in memory.cameras:
        topic, key, camera_notes = resolve_input(
            camera.metadata, given['--image-topic'].get(camera.name),
            given['--camera'].get(camera.name), force)
        of = f'camera {camera.name}: ' if len(names) > 1 else ''
        notes += [note.replace('warning: ', f'warning: {of}', 1) for note in camera_notes]
        inputs.append(CameraInput(camera.name, topic, key))
    return inputs, notes


def open_cameras(source: EpisodeSource, inputs: Sequence[CameraInput],
                 joint_topic: str | None) -> dict[str, Any]:
    """Each camera's episode of one recording (bags.Episode or lerobot.LeRobotEpisode), the
    first with its joint states."""
    return {c.name: source.open(image_topic=c.topic, camera=c.key,
                                joint_topic=joint_topic if i == 0 else None)
            for i, c in enumerate(inputs)}


class FrameSets:
    """One recording read as frame sets of io Frames (camera name -> Frame), paired by the
    node's rule within ``slop_s``; each iteration reads it again from the start.

    ``episodes``: each camera's episode (``open_cameras``); ``episode`` the first camera's
    (its joint states, its name and storage). After an iteration ``pairing`` holds the
    counts per camera, ``skipped`` and ``skip_reasons`` the frames the readers could not
    decode and those left out of any frame set, with why.
    """

    def __init__(self, source: EpisodeSource, inputs: Sequence[CameraInput],
                 joint_topic: str | None, slop_s: float) -> None:
        self.source = source
        self.inputs = list(inputs)
        self.cameras = [c.name for c in self.inputs]
        self.slop_s = float(slop_s)
        self.episodes = open_cameras(source, self.inputs, joint_topic)
        self.episode = self.episodes[self.cameras[0]]
        self.pairing = FrameSetPairing(self.cameras, self.slop_s)

    def __len__(self) -> int:
        """The first camera's frames in the recording (at most this many frame sets)."""
        return len(self.episode)

    def __iter__(self) -> Iterator[FrameSet]:
        self.pairing = FrameSetPairing(self.cameras, self.slop_s)
        yield from paired_frame_sets(self.episodes, self.slop_s, self.pairing)

    @property
    def unpaired(self) -> int:
        """Frames of any camera in no frame set (after an iteration)."""
        return sum(c.unpaired for c in self.pairing.counts.values()) if self.several else 0

    @property
    def several(self) -> bool:
        return len(self.cameras) > 1

    @property
    def skipped(self) -> int:
        return sum(int(e.skipped) for e in self.episodes.values())

    @property
    def skip_reasons(self) -> list[str]:
        reasons = []
        for name, episode in self.episodes.items():
            of = f'camera {name}, ' if self.several else ''
            reasons += [f'{of}{r}' for r in episode.skip_reasons]
        return reasons

    def unpaired_reasons(self) -> list[str]:
        """One line per camera with frames in no frame set: how many, and why the last;
        first one per camera without a single decodable frame (the cause of the others)."""
        if not self.several:
            return []
        silent = [f'camera {c.name}: no decodable frame in the recording '
                  f'({self._where(c)})'
                  for c in self.inputs if not self.pairing.counts[c.name].received]
        return silent + [f'camera {name}: {c.unpaired} of {c.received} frames in no frame '
                         f'set (last: {c.last_reason})'
                         for name, c in self.pairing.counts.items() if c.unpaired]

    def _where(self, camera: CameraInput) -> str:
        if self.source.kind == 'lerobot':
            return f'camera key {camera.key}' if camera.key else 'its first video feature'
        return f'topic {camera.topic}'


def first_camera_frame(frame_set: FrameSet) -> Frame:
    """The frame that anchors a frame set (its index, stamp and joint state are the set's)."""
    return next(iter(frame_set.frames.values()))


def camera_label(name: str, several: bool) -> str:
    """'camera wrist, ' in a message about a memory of several cameras, '' for one."""
    return f'camera {name}, ' if several else ''
