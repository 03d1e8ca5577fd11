"""ROS 2 bags written here with rosbags (sqlite3 and MCAP), read back as episodes."""

from __future__ import annotations

import shutil
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from fidel_ros.io.bags import (BagError, Episode, EpisodeNotFoundError, iter_raw_messages,
                               list_topics, typestore, write_cameras_bag, write_episode_bag)
from fidel_ros.io.episodes import find_episodes, open_episode
from fidel_ros.core.images import compressed_to_rgb, rgb_to_jpeg

TS = typestore()
Image = TS.types['sensor_msgs/msg/Image']
Header = TS.types['std_msgs/msg/Header']
Time = TS.types['builtin_interfaces/msg/Time']
STORAGES = ('mcap', 'sqlite3')
PLUGINS = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}


def _frames(n: int, h: int = 12, w: int = 16, seed: int = 0):
    rng = np.random.default_rng(seed)
    return [(1_000_000_000 + i * 50_000_000, rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
             np.array([0.1 * i, -0.2 * i])) for i in range(n)]


def _image(stamp_ns: int, height: int, width: int, encoding: str, step: int, data,
           bigendian: int = 0):
    header = Header(stamp=Time(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9),
                    frame_id='cam')
    return Image(header=header, height=height, width=width, encoding=encoding,
                 is_bigendian=bigendian, step=step, data=np.frombuffer(bytes(data), np.uint8))


def _write_images(path: Path, images: list, storage: str = 'mcap',
                  topic: str = '/camera/image_raw') -> Path:
    with Writer(path, version=9, storage_plugin=PLUGINS[storage]) as writer:
        conn = writer.add_connection(topic, Image.__msgtype__, typestore=TS)
        for i, msg in enumerate(images):
            writer.write(conn, 1_000 + i, TS.serialize_cdr(msg, Image.__msgtype__))
    return path


@pytest.mark.parametrize('storage', STORAGES)
@pytest.mark.parametrize('compressed', [False, True])
def test_write_and_read_back(tmp_path: Path, storage: str, compressed: bool) -> None:
    frames = _frames(6)
    path = write_episode_bag(tmp_path / 'run_01', frames, storage=storage,
                             compressed=compressed, frame_id='wrist')
    episode = open_episode(path)
    assert episode.name == 'run_01' and len(episode) == 6 and episode.has_joints
    out = list(episode)
    assert [f.index for f in out] == list(range(6)) and episode.skipped == 0
    for frame, (stamp, rgb, joints) in zip(out, frames):
        expected = compressed_to_rgb(rgb_to_jpeg(rgb, 90)) if compressed else rgb
        np.testing.assert_array_equal(frame.rgb, expected)
        np.testing.assert_array_equal(frame.joints, joints)
        assert frame.stamp_ns == stamp and frame.frame_id == 'wrist'


@pytest.mark.parametrize('storage', STORAGES)
def test_bare_storage_file(tmp_path: Path, storage: str) -> None:
    frames = _frames(3)
    path = write_episode_bag(tmp_path / 'bag', frames, storage=storage)
    bare = next(p for p in path.iterdir() if p.suffix in ('.mcap', '.db3'))
    moved = shutil.move(str(bare), str(tmp_path / f'demo_7{bare.suffix}'))
    episode = open_episode(moved)
    assert episode.name == 'demo_7' and len(episode) == 3
    np.testing.assert_array_equal(next(iter(episode)).rgb, frames[0][1])


def test_encodings_padded_step_and_big_endian(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (4, 5, 3), dtype=np.uint8)
    padded = np.zeros((4, 5 * 3 + 3), np.uint8)
    padded[:, :15] = rgb[:, :, ::-1].reshape(4, 15)
    depth = np.arange(20, dtype=np.uint16).reshape(4, 5) * 3000
    images = [
        _image(10, 4, 5, 'bgr8', 18, padded.reshape(-1)),
        _image(20, 4, 5, 'mono16', 10, depth.astype('>u2').tobytes(), bigendian=1),
        _image(30, 4, 5, 'rgba8', 20, np.concatenate(
            [rgb, np.full((4, 5, 1), 255, np.uint8)], 2).reshape(-1)),
    ]
    for storage in STORAGES:
        episode = open_episode(_write_images(tmp_path / storage, images, storage))
        out = list(episode)
        assert episode.skipped == 0 and episode.has_joints is False
        np.testing.assert_array_equal(out[0].rgb, rgb)
        np.testing.assert_array_equal(out[1].rgb[:, :, 0], np.rint(depth / 257.0))
        np.testing.assert_array_equal(out[2].rgb, rgb)
        assert [f.stamp_ns for f in out] == [10, 20, 30] and out[0].joints is None


def test_bad_frames_are_skipped_and_counted(tmp_path: Path) -> None:
    ok = np.zeros(4 * 5 * 3, np.uint8)
    images = [
        _image(10, 4, 5, 'rgb8', 15, ok),
        _image(20, 4, 5, 'yuv422', 10, np.zeros(40, np.uint8)),   # unknown encoding
        _image(30, 3, 5, 'rgb8', 15, np.zeros(45, np.uint8)),     # size change
        _image(40, 4, 5, 'rgb8', 15, ok[:-1]),                    # data/step mismatch
        _image(50, 4, 5, 'rgb8', 15, ok),
    ]
    episode = open_episode(_write_images(tmp_path / 'bad', images))
    out = list(episode)
    # a size change is not the reader's to judge: the pipeline compares each frame with the
    # memory's input size, as the node does
    assert [f.index for f in out] == [0, 2, 4]
    assert out[1].rgb.shape == (3, 5, 3)
    reasons = dict(zip(episode.skipped_frames, episode.skip_reasons))
    assert episode.skipped == 2 and episode.skipped_frames == [1, 3]
    assert reasons[1].startswith('frame 1: ')
    assert 'yuv422' in reasons[1]
    assert 'step*height' in reasons[3]


def test_missing_topic_lists_image_topics(tmp_path: Path) -> None:
    path = write_episode_bag(tmp_path / 'ep', _frames(2), image_topic='/cam/front/image')
    with pytest.raises(BagError) as err:
        open_episode(path)
    message = str(err.value)
    assert '/camera/image_raw' in message and '/cam/front/image' in message
    assert '/joint_states' not in message  # only image topics are offered
    with pytest.raises(BagError, match='not an image topic'):
        open_episode(path, image_topic='/joint_states')


def test_joints_matched_by_nearest_stamp(tmp_path: Path) -> None:
    path = tmp_path / 'joints'
    joint_type = 'sensor_msgs/msg/JointState'
    JointState = TS.types[joint_type]
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        img = writer.add_connection('/camera/image_raw', Image.__msgtype__, typestore=TS)
        js = writer.add_connection('/joint_states', joint_type, typestore=TS)
        events = [(100 * i, 'image', i) for i in range(1, 6)]
        # joint states at 3x the rate, offset by 10 ns; one at 0 before any image
        events += [(33 * k + 10, 'joint', k) for k in range(0, 18)]
        for stamp, kind, k in sorted(events):
            header = Header(stamp=Time(sec=0, nanosec=stamp), frame_id='')
            if kind == 'image':
                msg = _image(stamp, 1, 1, 'mono8', 1, [k])
                writer.write(img, stamp, TS.serialize_cdr(msg, Image.__msgtype__))
            else:
                state = JointState(header=header, name=['a'], position=np.array([float(k)]),
                                   velocity=np.zeros(0), effort=np.zeros(0))
                writer.write(js, stamp, TS.serialize_cdr(state, joint_type))
    out = list(open_episode(path))
    joint_stamps = np.array([33 * k + 10 for k in range(18)])
    for frame in out:
        nearest = int(np.argmin(np.abs(joint_stamps - frame.stamp_ns)))
        assert frame.joints[0] == nearest, frame.stamp_ns
    assert [f.index for f in out] == [0, 1, 2, 3, 4]


@pytest.mark.parametrize('storage', STORAGES)
def test_an_arm_and_a_gripper_publishing_apart_are_read_as_two_sources(
        tmp_path: Path, storage: str) -> None:
    """Each frame's arm state and gripper state in messages of their own, the gripper's 30 ms
    after the frame (logged after the next arm message would come): every frame holds the
    nearest state of each, the first frame too (the bag's sources are read ahead), and the
    node's rule merges them into the state written."""
    from fidel_ros.runtime.joints import pair_nearest
    frames = [(stamp, rgb, np.array([j[0], j[1], 0.5 + i]))
              for i, (stamp, rgb, j) in enumerate(_frames(5))]   # 50 ms apart
    names = ['shoulder', 'elbow', 'finger']
    bag = write_episode_bag(tmp_path / 'apart', frames, storage=storage, joint_names=names,
                            joint_sources=[(names[:2], 0), (names[2:], 30_000_000)])
    out = list(open_episode(bag))
    assert [f.index for f in out] == list(range(5))
    for i, (frame, (stamp, _, joints)) in enumerate(zip(out, frames)):
        sources = frame.joint_state()
        assert sorted(s[2] for s in sources) == [('finger',), ('shoulder', 'elbow')]
        # the gripper's nearest: its own 30 ms after, or (from the second frame on) the
        # previous frame's 20 ms before
        gripper = next(s for s in sources if s[2] == ('finger',))
        assert gripper[0] == (stamp + 30_000_000 if i == 0 else stamp - 20_000_000)
        paired = pair_nearest(frame.stamp_ns, sources, 0.05, names, 3)
        expected = [joints[0], joints[1], 0.5 + max(i - 1, 0)]
        assert paired.positions is not None and paired.positions.tolist() == expected
    # one message per frame naming every joint: no sources, the state as before
    whole = list(open_episode(write_episode_bag(tmp_path / 'whole', frames, storage=storage,
                                                joint_names=names)))
    assert all(f.joint_sources == () and len(f.joint_state()) == 1 for f in whole)
    # the gripper on a topic of its own: read when the joint topics name both
    own = write_episode_bag(tmp_path / 'own_topic', frames, storage=storage, joint_names=names,
                            joint_sources=[(names[:2], 0), (names[2:], 0, '/gripper/joints')])
    both = list(open_episode(own, joint_topic='/joint_states,/gripper/joints'))
    assert all(sorted(s[2] for s in f.joint_state()) == [('finger',), ('shoulder', 'elbow')]
               for f in both)
    assert pair_nearest(both[3].stamp_ns, both[3].joint_state(), 0.05, names, 3
                        ).positions.tolist() == frames[3][2].tolist()
    arm_only = list(open_episode(own))
    assert all([s[2] for s in f.joint_state()] == [('shoulder', 'elbow')] for f in arm_only)
    with pytest.raises(BagError, match="joint_sources name joints \\['wrist'\\]"):
        write_episode_bag(tmp_path / 'bad', frames, joint_names=names,
                          joint_sources=[(['wrist'], 0)])


def test_a_gripper_driver_that_stops_is_paired_as_the_node_pairs_it(tmp_path: Path) -> None:
    """The arm's states every frame, the gripper's only for the first five: frame by frame,
    the bag's states paired by the node's rule give what the node's own pairing, fed the
    same messages, gives (positions and reasons: the gripper too far, then, HORIZON_S
    after its last state, gone)."""
    from fidel_ros.runtime.joints import HORIZON_S, JointPairing, pair_nearest
    joint_type = 'sensor_msgs/msg/JointState'
    JointState = TS.types[joint_type]
    names = ['shoulder', 'elbow', 'finger']
    period, n = 50_000_000, 70            # 3.5 s of frames
    messages = []                         # (stamp, positions, names) in log order
    path = tmp_path / 'gripper_stops'
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        img = writer.add_connection('/camera/image_raw', Image.__msgtype__, typestore=TS)
        js = writer.add_connection('/joint_states', joint_type, typestore=TS)
        for k in range(n):
            stamp = 1_000_000_000 + k * period
            msg = _image(stamp, 1, 1, 'mono8', 1, [k])
            writer.write(img, stamp, TS.serialize_cdr(msg, Image.__msgtype__))
            states = [(stamp, [0.1 * k, -0.1 * k], names[:2])]
            if k < 5:
                states.append((stamp + 3_000_000, [0.5 + k], names[2:]))
            for at, positions, named in states:
                header = Header(stamp=Time(sec=at // 10**9, nanosec=at % 10**9), frame_id='')
                state = JointState(header=header, name=named, position=np.array(positions),
                                   velocity=np.zeros(0), effort=np.zeros(0))
                writer.write(js, at, TS.serialize_cdr(state, joint_type))
                messages.append((at, np.array(positions), tuple(named)))
    frames = list(open_episode(path))
    live = JointPairing(0.04, names, 3, publishers=lambda: 0)
    fed = 0
    kinds = []
    for frame in frames:
        while fed < len(messages) and messages[fed][0] <= frame.stamp_ns + 10_000_000:
            live.add(*messages[fed])
            fed += 1
        offline = pair_nearest(frame.stamp_ns, frame.joint_state(), 0.04, names, 3)
        online = live.pair(frame.stamp_ns)
        assert (offline.kind, offline.reason) == (online.kind, online.reason), frame.index
        if offline.positions is not None:
            np.testing.assert_array_equal(offline.positions, online.positions)
        kinds.append(offline.kind)
    last_gripper = 1_000_000_000 + 4 * period + 3_000_000
    gone = [f.stamp_ns > last_gripper + HORIZON_S * 1e9 for f in frames]
    assert kinds[:5] == [''] * 5                                   # paired
    assert all(k == ('names' if g else 'slop') for k, g in zip(kinds[5:], gone[5:]))
    assert any(gone) and not all(gone[5:])


def _random_drivers_bag(path: Path, seed: int) -> list[tuple[int, np.ndarray, tuple]]:
    """A bag of 3 s: a camera at 20-60 ms and joint drivers of their own joints, each at its
    own period (5-120 ms, jittered), starting off the camera's time and some stopping early;
    returns the joint messages (stamp, positions, names) in the order written."""
    rng = np.random.default_rng(seed)
    joint_type = 'sensor_msgs/msg/JointState'
    JointState = TS.types[joint_type]
    groups = ([['a', 'b'], ['c'], ['d']] if seed % 2 else [['a', 'b', 'c'], ['d']])
    start, span = 1_000_000_000, 3_000_000_000
    camera_period = int(rng.integers(20, 60)) * 1_000_000
    events = [(start + k * camera_period, -1) for k in range(span // camera_period)]
    for g in range(len(groups)):
        period = int(rng.integers(5, 120)) * 1_000_000
        stamp = start + int(rng.integers(-30, 30)) * 1_000_000
        stop = start + (span if rng.random() < 0.7 else int(rng.integers(0, span)))
        while stamp < stop:
            events.append((stamp, g))
            stamp += period + int(rng.integers(-2, 3)) * 1_000_000
    messages = []
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        image = writer.add_connection('/camera/image_raw', Image.__msgtype__, typestore=TS)
        joints = writer.add_connection('/joint_states', joint_type, typestore=TS)
        for stamp, g in sorted(events, key=lambda e: (e[0], e[1] < 0)):
            if g < 0:
                msg = _image(stamp, 1, 1, 'mono8', 1, [0])
                writer.write(image, stamp, TS.serialize_cdr(msg, Image.__msgtype__))
                continue
            positions = stamp / 1e9 + np.arange(len(groups[g]), dtype=np.float64)
            header = Header(stamp=Time(sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id='')
            state = JointState(header=header, name=groups[g], position=positions,
                               velocity=np.zeros(0), effort=np.zeros(0))
            writer.write(joints, stamp, TS.serialize_cdr(state, joint_type))
            messages.append((stamp, positions, tuple(groups[g])))
    return messages


@pytest.mark.parametrize('seed', range(8))
def test_drivers_at_their_own_rates_are_paired_offline_as_live(tmp_path: Path,
                                                               seed: int) -> None:
    """Joint drivers at random rates, some stopping: each frame's state from the bag, by the
    node's rule, is the one the node's own pairing gives from the same messages received up
    to the slop after the frame (the node waits no longer): the same positions and the same
    reason (of a state beyond the slop, the distance named may differ: the bag knows the
    state after the slop, the node not yet)."""
    from fidel_ros.runtime.joints import JointPairing, pair_nearest
    names, slop_s = ['a', 'b', 'c', 'd'], 0.03
    messages = _random_drivers_bag(tmp_path / 'drivers', seed)
    live = JointPairing(slop_s, names, len(names), publishers=lambda: 0)
    received = 0
    kinds = set()
    for frame in open_episode(tmp_path / 'drivers'):
        while received < len(messages) and \
                messages[received][0] <= frame.stamp_ns + slop_s * 1e9:
            live.add(*messages[received])
            received += 1
        offline = pair_nearest(frame.stamp_ns, frame.joint_state(), slop_s, names, len(names))
        online = live.pair(frame.stamp_ns)
        assert offline.kind == online.kind, (frame.index, offline, online)
        assert offline.kind == 'slop' or offline.reason == online.reason, frame.index
        if offline.positions is not None:
            np.testing.assert_array_equal(offline.positions, online.positions)
        kinds.add(offline.kind)
    assert '' in kinds   # frames whose every joint was within the slop were met


@pytest.mark.parametrize('storage', STORAGES)
def test_truncated_bag_names_the_file(tmp_path: Path, storage: str) -> None:
    path = write_episode_bag(tmp_path / 'cut', _frames(20), storage=storage)
    file = next(p for p in path.iterdir() if p.suffix in ('.mcap', '.db3'))
    file.write_bytes(file.read_bytes()[: file.stat().st_size // 2])
    with pytest.raises(BagError, match=str(path)):
        list(open_episode(path))


def test_find_episodes_folder_and_errors(tmp_path: Path) -> None:
    folder = tmp_path / 'demos'
    folder.mkdir()
    write_episode_bag(folder / 'b', _frames(2), storage='sqlite3')
    write_episode_bag(folder / 'a', _frames(2))
    extra = write_episode_bag(tmp_path / 'x', _frames(2))
    bare = shutil.move(str(next(extra.glob('*.mcap'))), str(folder / 'c.mcap'))
    (folder / 'notes.txt').write_text('ignored')
    sources = find_episodes([folder])
    assert [s.name for s in sources] == ['a', 'b', 'c']
    assert Path(sources[2]) == Path(bare)
    assert len(open_episode(sources[1])) == 2
    with pytest.raises(EpisodeNotFoundError, match='does not exist'):
        find_episodes([tmp_path / 'nope'])
    empty = tmp_path / 'empty'
    empty.mkdir()
    with pytest.raises(EpisodeNotFoundError, match='holds no ROS 2 bag'):
        find_episodes([empty])
    with pytest.raises(BagError, match='not a bag'):
        find_episodes([folder / 'notes.txt'])
    # the same name twice is refused: results are keyed by name
    other = tmp_path / 'other'
    other.mkdir()
    write_episode_bag(other / 'a', _frames(1))
    with pytest.raises(BagError, match="named 'a'"):
        find_episodes([folder, other])


def test_iter_raw_messages_in_time_order(tmp_path: Path) -> None:
    path = write_episode_bag(tmp_path / 'raw', _frames(4), storage='sqlite3')
    messages = list(iter_raw_messages(path))
    assert len(messages) == 8
    stamps = [m[2] for m in messages]
    assert stamps == sorted(stamps)
    topic, msgtype, stamp, raw = messages[0]
    assert isinstance(raw, bytes) and msgtype in ('sensor_msgs/msg/Image',
                                                  'sensor_msgs/msg/JointState')
    only = list(iter_raw_messages(path, ['/joint_states']))
    assert [m[0] for m in only] == ['/joint_states'] * 4
    assert TS.deserialize_cdr(only[2][3], only[2][1]).position[0] == pytest.approx(0.2)


def test_write_refuses_bad_arguments(tmp_path: Path) -> None:
    path = write_episode_bag(tmp_path / 'ep', _frames(1))
    with pytest.raises(BagError, match='exists already'):
        write_episode_bag(path, _frames(1))
    with pytest.raises(BagError, match='unknown bag storage'):
        write_episode_bag(tmp_path / 'ep2', _frames(1), storage='rosbag1')
    with pytest.raises(BagError, match='joint names'):
        write_episode_bag(tmp_path / 'ep3', _frames(1), joint_names=['only_one'])


CAMERAS = [('/camera/image_raw', 'camera'), ('/wrist/image_raw', 'wrist')]


def _frame_sets(n: int):
    """(stamp, (fixed image, wrist image), joints) of n frame sets."""
    wrist = _frames(n, h=10, w=14, seed=1)
    return [(stamp, (rgb, other), joints)
            for (stamp, rgb, joints), (_, other, _) in zip(_frames(n), wrist)]


@pytest.mark.parametrize('storage', STORAGES)
@pytest.mark.parametrize('compressed', [False, True])
def test_several_cameras_read_back_one_topic_at_a_time(
        tmp_path: Path, storage: str, compressed: bool) -> None:
    sets = _frame_sets(5)
    path = write_cameras_bag(tmp_path / 'two', sets, CAMERAS, storage=storage,
                             compressed=compressed, joint_names=['a', 'b'])
    kind = 'sensor_msgs/msg/CompressedImage' if compressed else 'sensor_msgs/msg/Image'
    assert list_topics(path) == {'/camera/image_raw': (kind, 5), '/wrist/image_raw': (kind, 5),
                                 '/joint_states': ('sensor_msgs/msg/JointState', 5)}
    for camera, (topic, frame_id) in enumerate(CAMERAS):
        # Each camera alone, as write_episode_bag writes one camera.
        alone = write_episode_bag(tmp_path / f'alone_{camera}',
                                  [(stamp, images[camera], joints)
                                   for stamp, images, joints in sets],
                                  storage=storage, compressed=compressed, image_topic=topic,
                                  frame_id=frame_id, joint_names=['a', 'b'])
        read = list(Episode(path, image_topic=topic))
        expected = list(Episode(alone, image_topic=topic))
        assert len(read) == len(expected) == 5
        for frame, same, (stamp, images, joints) in zip(read, expected, sets):
            assert frame.stamp_ns == same.stamp_ns == stamp
            assert frame.frame_id == same.frame_id == frame_id
            np.testing.assert_array_equal(frame.rgb, same.rgb)
            np.testing.assert_array_equal(frame.joints, joints)
            assert frame.joint_stamp_ns == stamp and frame.joint_names == ('a', 'b')
            if not compressed:
                np.testing.assert_array_equal(frame.rgb, images[camera])
        # The same messages, byte for byte, as the one-camera bag's.
        for topic_ in (topic, '/joint_states'):
            assert [m[2:] for m in iter_raw_messages(path, [topic_])] == \
                [m[2:] for m in iter_raw_messages(alone, [topic_])]


def test_several_cameras_refuse_bad_arguments(tmp_path: Path) -> None:
    with pytest.raises(BagError, match='frame 1: 1 images for 2 cameras'):
        write_cameras_bag(tmp_path / 'a', [(0, (np.zeros((4, 4, 3), np.uint8),) * 2, None),
                                           (1, (np.zeros((4, 4, 3), np.uint8),), None)],
                          CAMERAS)
    for cameras in ([], [CAMERAS[0], CAMERAS[0]], [CAMERAS[0], ('/joint_states', 'x')]):
        with pytest.raises(BagError, match='distinct and other than the joint topic'):
            write_cameras_bag(tmp_path / 'b', [], cameras)
    assert not (tmp_path / 'b').exists()


@pytest.mark.parametrize('storage', STORAGES)
def test_streaming_keeps_memory_small(tmp_path: Path, storage: str) -> None:
    # MCAP is read a chunk at a time (about 2 MB here): the bag must be much larger
    n, h, w = 800, 96, 128
    rng = np.random.default_rng(5)
    frame = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    path = write_episode_bag(tmp_path / 'long', ((i * 10**7, frame, np.zeros(6))
                                                 for i in range(n)), storage=storage)
    total = n * frame.nbytes
    tracemalloc.start()
    try:
        count = 0
        for item in open_episode(path):
            count += int(item.rgb.shape[0] == h)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert count == n
    assert peak < total / 4, f'peak {peak} bytes for {total} bytes of frames'
