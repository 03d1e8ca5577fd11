"""ROS 2 bags (rosbag2, sqlite3 or MCAP) as streamed episodes, read and written with rosbags."""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
from rosbags.rosbag2 import Reader, ReaderError, StoragePlugin, Writer, WriterError
from rosbags.typesys import Stores, get_typestore

from fidel_ros.core.choices import DEFAULT_IMAGE_TOPIC, DEFAULT_JOINT_TOPIC
from fidel_ros.errors import DataError
from fidel_ros.core.images import check_rgb, ImageDecodeError, rgb_to_jpeg
from fidel_ros.io.images import image_msg_to_rgb, message_kind, rgb_to_image_fields
from fidel_ros.io.joint_states import HORIZON_S, JointSample, states_cover
from fidel_ros.io.stamps import message_time

IMAGE_TYPE = 'sensor_msgs/msg/Image'
COMPRESSED_TYPE = 'sensor_msgs/msg/CompressedImage'
JOINT_TYPE = 'sensor_msgs/msg/JointState'
IMAGE_TYPES = (IMAGE_TYPE, COMPRESSED_TYPE)
BAG_SUFFIXES = ('.mcap', '.db3')
# images held back while waiting for the joint state that follows them
_MAX_PENDING = 32

_TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


TRANSPORT_SUFFIX = '/compressed'


def same_camera_topics(topic: str) -> tuple[str, str]:
    """(raw, compressed): the names image_transport gives one camera's image topic, whichever
    of them ``topic`` is (``/camera/image_raw`` and ``/camera/image_raw/compressed``)."""
    raw = topic[:-len(TRANSPORT_SUFFIX)] if topic.endswith(TRANSPORT_SUFFIX) else topic
    return raw, raw + TRANSPORT_SUFFIX


def is_same_camera(topic: str, other: str) -> bool:
    """True when the two topics are one camera: equal, or one the other's ``/compressed``."""
    return topic == other or same_camera_topics(topic) == same_camera_topics(other)


def _transport_alias(topic: str, topics: dict[str, tuple[str | None, int]]) -> str | None:
    """The other image_transport name of ``topic`` in a bag that lacks ``topic`` itself,
    when the bag holds it with the type that name implies (compressed: CompressedImage)."""
    raw, compressed = same_camera_topics(topic)
    other, kind = (compressed, COMPRESSED_TYPE) if topic == raw else (raw, IMAGE_TYPE)
    return other if topics.get(other, ('', 0))[0] == kind else None


def split_topics(topics: str | None) -> list[str]:
    """The topics of a comma-separated list (topic names hold no commas), in order, once
    each; none for None or ''."""
    return list(dict.fromkeys(t.strip() for t in (topics or '').split(',') if t.strip()))


class BagError(DataError, ValueError):
    """A bag cannot be read or written as asked."""


class EpisodeNotFoundError(DataError, FileNotFoundError):
    """A path given as an episode or a folder of episodes holds none."""


@dataclass
class Frame:
    """One image of an episode with the joint state nearest in time.

    ``joints`` are that state's positions as recorded; ``joint_stamp_ns`` its stamp (None:
    the frame's own, as in a dataset that stores one state per frame) and ``joint_names``
    its joint names (empty where the source names none), so that replay pairs a frame with
    its state by the node's rule (fidel_ros.runtime.joints.pair_nearest). Where the joint
    states come from several sources (messages naming different joints: an arm and a
    gripper publishing apart), ``joint_sources`` holds the state nearest the frame of each,
    earliest first, and ``joints`` the nearest of those; ``joint_state()`` gives them all,
    for the node's rule to merge (fidel_ros.runtime.joints.merge_nearest). ``unstamped``: the
    frame's header stamp was zero, ``stamp_ns`` is when it was recorded (the bag's log time;
    fidel_ros.io.stamps). ``kind`` and
    ``encoding``: the kind of frame its message held (colour, mono, mono16, depth;
    fidel_ros.io.images.message_kind) and its encoding as the message named it; None and ''
    where the source does not say.
    """

    index: int
    stamp_ns: int
    rgb: np.ndarray
    joints: np.ndarray | None
    frame_id: str = ''
    kind: str | None = None
    encoding: str = ''
    joint_stamp_ns: int | None = None
    joint_names: tuple[str, ...] = ()
    unstamped: bool = False
    joint_sources: tuple[JointSample, ...] = ()

    def joint_state(self) -> tuple[JointSample, ...]:
        """The recorded joint states nearest the frame, one of each source, as the node's
        pairing takes them (stamp_ns, positions, joint names each;
        fidel_ros.runtime.joints.pair_nearest); empty without one."""
        if self.joint_sources:
            return self.joint_sources
        if self.joints is None:
            return ()
        stamp = self.stamp_ns if self.joint_stamp_ns is None else self.joint_stamp_ns
        return ((stamp, self.joints, self.joint_names),)


# One joint source a bag is written with: its joint names, its messages' delay after the
# frame (ns), and optionally its topic (write_episode_bag's joint_sources).
JointSourceSpec = tuple[Sequence[str], int] | tuple[Sequence[str], int, str]


def typestore() -> Any:
    """The ROS 2 Jazzy typestore used for all (de)serialisation here."""
    return _TYPESTORE


def _message_time(msg: Any, log_ns: int) -> tuple[int, bool]:
    """The message's time by the node's rule (fidel_ros.io.stamps): its header stamp, else
    the bag's log time; and whether the header stamp was unset."""
    stamp = getattr(getattr(msg, 'header', None), 'stamp', None)
    header_ns = 0 if stamp is None else int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    return message_time(header_ns, log_ns)


def is_bag_path(path: Path) -> bool:
    """True for a rosbag2 directory or a bare .mcap/.db3 file."""
    if path.is_dir():
        return (path / 'metadata.yaml').is_file()
    return path.is_file() and path.suffix in BAG_SUFFIXES


def episode_name(path: str | Path) -> str:
    """Episode name of a bag: the directory's name, or a bare file's stem."""
    path = Path(path)
    return path.name if path.is_dir() else path.stem


def _open_reader(path: Path) -> Reader:
    if not path.exists():
        raise EpisodeNotFoundError(f'bag {path} does not exist')
    if not is_bag_path(path):
        raise BagError(
            f'{path} is not a ROS 2 bag: expected a directory with metadata.yaml, '
            'or a .mcap or .db3 file')
    try:
        reader = Reader(path)
        reader.open()
    except (ReaderError, OSError, ValueError, KeyError, IndexError) as err:
        raise BagError(f'cannot open bag {path}: {err} (truncated or corrupt? an MCAP file '
                       'cut short can often be repaired with `mcap recover`)') from None
    return reader


class Episode:
    """A bag read as a sequence of frames, streamed: iterating never loads the whole bag.

    Frames that cannot be decoded are skipped: ``skipped`` counts them, ``skipped_frames``
    lists their indices and ``skip_reasons`` says why ('frame N: ...').
    A bag without ``image_topic`` but with its image_transport twin (``<topic>/compressed``
    as CompressedImage, or the reverse) is read from that twin: ``image_topic`` then says
    which was read. Each iteration re-reads the bag from the start and resets the skip
    counters. Frames
    of any size are yielded: their consumer decides (the pipeline skips, one by one, the
    frames whose size is not the memory's; build-memory those that differ from the
    demonstrations' size).
    """

    def __init__(self, path: str | Path, image_topic: str = DEFAULT_IMAGE_TOPIC,
                 joint_topic: str | None = DEFAULT_JOINT_TOPIC) -> None:
        self.path = Path(path)
        self.name = episode_name(self.path)
        self.image_topic = image_topic
        reader = _open_reader(self.path)
        try:
            topics = {name: (info.msgtype, info.msgcount) for name, info in reader.topics.items()}
        finally:
            reader.close()
        images = sorted(name for name, (kind, _) in topics.items() if kind in IMAGE_TYPES)
        if image_topic not in topics and _transport_alias(image_topic, topics):
            # the same camera under image_transport's other name (<topic>/compressed)
            image_topic = self.image_topic = str(_transport_alias(image_topic, topics))
        if image_topic not in topics:
            listed = ', '.join(f'{t} ({topics[t][0]})' for t in images) or 'none'
            raise BagError(
                f'bag {self.path} has no topic {image_topic!r}; its image topics are: {listed}. '
                'Choose one with --image-topic.')
        self.image_type, self._count = topics[image_topic]
        if self.image_type not in IMAGE_TYPES:
            raise BagError(
                f'topic {image_topic!r} in bag {self.path} is {self.image_type}, not an image '
                f'topic; image topics are: {", ".join(images) or "none"}')
        # joint_topic: one topic, or several comma-separated (drivers publishing apart)
        asked = split_topics(joint_topic)
        self.read_joint_topics = [t for t in asked if t in topics]
        # the bag's joint state topics, for a message when joint_topic is not among them
        self.joint_topics = sorted(t for t, (kind, _) in topics.items() if kind == JOINT_TYPE)
        for topic in self.read_joint_topics:
            if topics[topic][0] != JOINT_TYPE:
                raise BagError(f'topic {topic!r} in bag {self.path} is {topics[topic][0]}, '
                               f'not {JOINT_TYPE}')
        self.skipped = 0
        self.skip_reasons: list[str] = []
        self.skipped_frames: list[int] = []
        # names of the joint state's positions, once a joint state has been read
        self.joint_names: list[str] | None = None

    @property
    def has_joints(self) -> bool:
        return bool(self.read_joint_topics)

    def __len__(self) -> int:
        return int(self._count)

    def __repr__(self) -> str:
        return f'Episode({self.name!r}, {len(self)} frames, path={str(self.path)!r})'

    def _skip(self, index: int, reason: str) -> None:
        self.skipped += 1
        self.skipped_frames.append(index)
        self.skip_reasons.append(f'frame {index}: {reason}')

    def read_joint_sources(self) -> list[tuple[str, ...]]:
        """The joint sources of the bag: each set of joint names its joint states give (one
        where a single driver publishes every joint), read ahead so that no frame is paired
        before every source's state after it was read."""
        sources: dict[tuple[str, ...], None] = {}
        for _, msgtype, _, raw in iter_raw_messages(self.path, self.read_joint_topics):
            try:
                msg: Any = _TYPESTORE.deserialize_cdr(raw, msgtype)
            except Exception:  # noqa: BLE001 - a bad joint message is ignored, as below
                continue
            sources[tuple(str(name) for name in msg.name)] = None
        return list(sources)

    def __iter__(self) -> Iterator[Frame]:
        self.skipped = 0
        self.skip_reasons = []
        self.skipped_frames = []
        topics = [self.image_topic] + self.read_joint_topics
        # Frames wait for a joint state stamped at or after them of every joint source of the
        # bag (the joint names a message gives; states_cover), at most _MAX_PENDING frames.
        sources = self.read_joint_sources()
        pending: deque[_PendingFrame] = deque()
        before: dict[tuple[str, ...], JointSample] = {}   # each source's latest state
        index = -1

        for topic, msgtype, timestamp, raw in iter_raw_messages(self.path, topics):
            if topic in self.read_joint_topics:
                try:
                    msg: Any = _TYPESTORE.deserialize_cdr(raw, msgtype)
                    names = tuple(str(name) for name in msg.name)
                    joint = (_message_time(msg, timestamp)[0],
                             np.array(msg.position, dtype=np.float64), names)
                    if self.joint_names is None and len(names) == len(msg.position):
                        self.joint_names = list(names) or None
                except Exception:  # noqa: BLE001 - a bad joint message is just ignored
                    continue
                for waiting in pending:
                    waiting.add(joint)
                before[names] = joint
                while pending and pending[0].complete(sources):
                    yield pending.popleft().frame()
                continue
            index += 1
            try:
                msg = _TYPESTORE.deserialize_cdr(raw, msgtype)
                rgb = image_msg_to_rgb(msg)
            except ImageDecodeError as err:
                self._skip(index, str(err))
                continue
            except Exception as err:  # noqa: BLE001 - corrupt CDR of one message
                self._skip(index, f'cannot deserialize {msgtype}: {err}')
                continue
            stamp, unstamped = _message_time(msg, timestamp)
            frame_id = str(getattr(getattr(msg, 'header', None), 'frame_id', ''))
            kind = message_kind(msg)
            if not self.read_joint_topics:
                yield Frame(index, stamp, rgb, None, frame_id, *kind, unstamped=unstamped)
                continue
            pending.append(_PendingFrame(Frame(index, stamp, rgb, None, frame_id, *kind,
                                               unstamped=unstamped), dict(before)))
            while len(pending) > _MAX_PENDING:
                yield pending.popleft().frame()
        while pending:
            yield pending.popleft().frame()


class _PendingFrame:
    """A frame read from a bag, waiting for the joint states stamped after it: of each
    source, the latest state stamped before it and the first stamped at or after it."""

    def __init__(self, frame: Frame, before: dict[tuple[str, ...], JointSample]) -> None:
        self.partial = frame
        self.before = before
        self.after: dict[tuple[str, ...], JointSample] = {}

    def add(self, joint: JointSample) -> None:
        """A joint state read while the frame waits."""
        names = joint[2]
        if joint[0] < self.partial.stamp_ns:
            self.before[names] = joint
        else:
            self.after.setdefault(names, joint)

    def complete(self, sources: Iterable[tuple[str, ...]]) -> bool:
        """Every state the frame waits for has been read (fidel_ros.io.joint_states)."""
        return states_cover(sources, self.after.keys())

    def frame(self) -> Frame:
        """The frame with the joint state nearest in stamp of each source, of the one
        before and the one after (of two as near, the one before)."""
        stamp = self.partial.stamp_ns
        nearest = []
        for names in dict.fromkeys([*self.before, *self.after]):
            options = [j for j in (self.before.get(names), self.after.get(names))
                       if j is not None]
            nearest.append(min(options, key=lambda j: abs(j[0] - stamp)))
        if not nearest:
            return self.partial
        # a source silent for HORIZON_S behind the newest state is gone, as the node forgets it
        newest = max(j[0] for j in nearest)
        nearest = sorted((j for j in nearest if j[0] >= newest - HORIZON_S * 1e9),
                         key=lambda j: j[0])
        state_ns, positions, names = min(nearest, key=lambda j: abs(j[0] - stamp))
        return replace(self.partial, joints=positions, joint_stamp_ns=state_ns,
                       joint_names=names,
                       joint_sources=tuple(nearest) if len(nearest) > 1 else ())


def iter_raw_messages(path: str | Path, topics: Sequence[str] | None = None
                      ) -> Iterator[tuple[str, str, int, bytes]]:
    """Yield (topic, msgtype, timestamp_ns, raw CDR bytes) in time order.

    ``topics=None`` yields every topic. Raises BagError naming the file when the bag is
    truncated or corrupt, also partway through. MCAP chunks that carry a CRC (rosbag2's
    MCAP plugin writes them, zstd and lz4 chunks included) are verified by rosbags as they
    are read; a chunk with CRC 0 (absent; rosbags' own writer, so fidel sim's bags) is not,
    and sqlite3 bags have no checksum: corruption there shows only if it breaks decoding.
    """
    path = Path(path)
    reader = _open_reader(path)
    try:
        connections = [c for c in reader.connections if topics is None or c.topic in topics]
        if not connections:
            return
        try:
            for connection, timestamp, raw in reader.messages(connections=connections):
                yield connection.topic, connection.msgtype, int(timestamp), bytes(raw)
        except (ReaderError, OSError, ValueError, KeyError, IndexError, EOFError) as err:
            raise BagError(f'cannot read bag {path}: {err} (truncated or corrupt?)') from None
        except Exception as err:  # noqa: BLE001 - storage libraries raise their own types
            if type(err).__module__.split('.')[0] in ('mcap', 'sqlite3', 'zstandard', 'lz4'):
                raise BagError(f'cannot read bag {path}: {err} (truncated or corrupt?)') \
                    from None
            raise
    finally:
        reader.close()


def list_topics(path: str | Path) -> dict[str, tuple[str | None, int]]:
    """Topics of a bag: name -> (message type, message count)."""
    reader = _open_reader(Path(path))
    try:
        return {name: (info.msgtype, info.msgcount) for name, info in reader.topics.items()}
    finally:
        reader.close()


def write_episode_bag(path: str | Path,
                      frames: Iterable[tuple[int, np.ndarray, np.ndarray | None]],
                      storage: str = 'mcap', compressed: bool = False,
                      image_topic: str = DEFAULT_IMAGE_TOPIC,
                      joint_topic: str = DEFAULT_JOINT_TOPIC,
                      joint_names: Sequence[str] | None = None,
                      frame_id: str = 'camera', encoding: str = 'rgb8',
                      jpeg_quality: int = 90, version: Literal[8, 9] = 9,
                      joint_delay_ns: int = 0,
                      header_stamps_ns: Sequence[int] | None = None,
                      joint_sources: Sequence[JointSourceSpec] | None = None) -> Path:
    """Write (stamp_ns, rgb, joint positions or None) tuples as a rosbag2 bag directory.

    Images are sensor_msgs/Image (``encoding``: rgb8, bgr8, rgba8, bgra8, mono8) or, with
    ``compressed``, sensor_msgs/CompressedImage JPEG; joint positions, when given, become
    sensor_msgs/JointState at the same stamp, or ``joint_delay_ns`` later (a joint driver
    that samples after the camera; less than the frame period). Header stamps and bag
    timestamps equal ``stamp_ns``, unless ``header_stamps_ns`` gives each image's header
    stamp (a driver that stamps zero, or repeats a stamp). ``joint_sources``: each frame's
    joint state as one message per (joint names, delay_ns[, topic]) instead (an arm and a
    gripper publishing apart: ``[(arm joints, 0), (gripper joints, 3_000_000)]``), each with
    the positions of its joints, by name, ``delay_ns`` after the frame, on ``topic``
    (default ``joint_topic``). Returns the bag directory. One camera of write_cameras_bag.
    """
    return write_cameras_bag(
        path, ((stamp_ns, (rgb,), joints) for stamp_ns, rgb, joints in frames),
        [(image_topic, frame_id)], storage=storage, compressed=compressed,
        joint_topic=joint_topic, joint_names=joint_names, encoding=encoding,
        jpeg_quality=jpeg_quality, version=version, joint_delay_ns=joint_delay_ns,
        header_stamps_ns=header_stamps_ns, joint_sources=joint_sources)


def write_cameras_bag(path: str | Path,
                      frame_sets: Iterable[tuple[int, Sequence[np.ndarray], np.ndarray | None]],
                      cameras: Sequence[tuple[str, str]],
                      storage: str = 'mcap', compressed: bool = False,
                      joint_topic: str = DEFAULT_JOINT_TOPIC,
                      joint_names: Sequence[str] | None = None, encoding: str = 'rgb8',
                      jpeg_quality: int = 90, version: Literal[8, 9] = 9,
                      joint_delay_ns: int = 0,
                      header_stamps_ns: Sequence[int] | None = None,
                      joint_sources: Sequence[JointSourceSpec] | None = None
                      ) -> Path:
    """Write frame sets (stamp_ns, one image per camera, joint positions or None) as a
    rosbag2 bag directory: ``cameras`` lists each camera's (image topic, frame_id), in the
    order of a frame set's images; every camera's image of a set has the set's stamp.

    Per set, the images in camera order, then the joint state. Read back one camera at a
    time (``Episode(path, image_topic=...)``). The options are write_episode_bag's.
    """
    path = Path(path)
    plugins = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}
    if storage not in plugins:
        raise BagError(f'unknown bag storage {storage!r}; use mcap or sqlite3')
    topics = [topic for topic, _ in cameras]
    if not topics or len(set(topics)) != len(topics) or joint_topic in topics:
        raise BagError(f'image topics {topics} must be one or more, distinct and other than '
                       f'the joint topic {joint_topic!r}')
    if path.exists():
        raise BagError(f'{path} exists already; rosbag2 bags are never overwritten')
    Image = _TYPESTORE.types[IMAGE_TYPE]
    CompressedImage = _TYPESTORE.types[COMPRESSED_TYPE]
    JointState = _TYPESTORE.types[JOINT_TYPE]
    Header = _TYPESTORE.types['std_msgs/msg/Header']
    Time = _TYPESTORE.types['builtin_interfaces/msg/Time']
    empty = np.zeros(0, np.float64)
    try:
        writer = Writer(path, version=version, storage_plugin=plugins[storage])
    except WriterError as err:
        raise BagError(f'cannot write bag {path}: {err}') from None
    with writer:
        image_type = COMPRESSED_TYPE if compressed else IMAGE_TYPE
        image_conns = [writer.add_connection(topic, image_type, typestore=_TYPESTORE)
                       for topic in topics]
        joint_conns: dict[str, Any] = {}
        for n, (stamp_ns, images, joints) in enumerate(frame_sets):
            stamp_ns = int(stamp_ns)
            if stamp_ns < 0:
                raise BagError(f'frame {n}: negative stamp {stamp_ns}')
            if len(images) != len(cameras):
                raise BagError(f'frame {n}: {len(images)} images for {len(cameras)} cameras')
            stamped = stamp_ns if header_stamps_ns is None else int(header_stamps_ns[n])
            for conn, (_, frame_id), rgb in zip(image_conns, cameras, images):
                header = Header(stamp=Time(sec=stamped // 1_000_000_000,
                                           nanosec=stamped % 1_000_000_000), frame_id=frame_id)
                if compressed:
                    data = np.frombuffer(rgb_to_jpeg(check_rgb(rgb), jpeg_quality), np.uint8)
                    msg: Any = CompressedImage(header=header, format='jpeg', data=data)
                else:
                    msg = Image(header=header, **rgb_to_image_fields(rgb, encoding))
                writer.write(conn, stamp_ns, _TYPESTORE.serialize_cdr(msg, image_type))
            if joints is None:
                continue
            position = np.ascontiguousarray(joints, dtype=np.float64).reshape(-1)
            names = list(joint_names) if joint_names is not None else [
                f'joint_{i}' for i in range(position.size)]
            if len(names) != position.size:
                raise BagError(f'frame {n}: {position.size} joint positions but '
                               f'{len(names)} joint names')
            by_name = dict(zip(names, position))
            for source, delay_ns, *on in joint_sources or [(names, int(joint_delay_ns))]:
                topic = str(on[0]) if on else joint_topic
                if topic not in joint_conns:
                    joint_conns[topic] = writer.add_connection(topic, JOINT_TYPE,
                                                               typestore=_TYPESTORE)
                unknown = [name for name in source if name not in by_name]
                if unknown:
                    raise BagError(f'joint_sources name joints {unknown} that are not among '
                                   f'the joint names {names}')
                joint_ns = stamp_ns + int(delay_ns)
                joint_time = Time(sec=joint_ns // 1_000_000_000,
                                  nanosec=joint_ns % 1_000_000_000)
                state = JointState(header=Header(stamp=joint_time, frame_id=''),
                                   name=list(source),
                                   position=np.array([by_name[name] for name in source],
                                                     np.float64),
                                   velocity=empty, effort=empty)
                writer.write(joint_conns[topic], joint_ns,
                             _TYPESTORE.serialize_cdr(state, JOINT_TYPE))
    return path
