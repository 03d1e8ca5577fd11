"""The monitor's cameras without ROS processes: which topics the settings name, how they
match the memory's cameras, and how the node's live pairing makes the frame sets the offline
pairing makes (fidel_ros.runtime.frame_sets), deciding each as soon as it is certain. Over
DDS: test/ros/test_ros_cameras.py."""

from __future__ import annotations

from dataclasses import replace
import random
import time

import pytest

from fidel_ros.ros.monitor_cameras import CameraFrames, LivePairing, match_cameras
from fidel_ros.ros.monitor_settings import (image_inputs, ImageInput, joint_topics,
                                            MonitorSetupError)
from fidel_ros.runtime.frame_sets import FrameSetPairing, paired_frame_sets
from fidel_ros.runtime.frames import Received
from fidel_ros.runtime.settings import MonitorSettings

MS = 1_000_000


def _settings(**fields: object) -> MonitorSettings:
    return replace(MonitorSettings(memory='m'), **fields)


def test_one_camera_on_image_by_default_and_topics_name_their_cameras() -> None:
    assert image_inputs(_settings()) == [ImageInput('', 'image', False)]
    assert image_inputs(_settings(image_transport='compressed')) == \
        [ImageInput('', 'image', True)]
    inputs = image_inputs(_settings(
        image_topics=' /camera/image_raw, hand=/wrist/image_raw/compressed,side/image '))
    assert inputs == [ImageInput('camera', '/camera/image_raw', False),
                      ImageInput('hand', '/wrist/image_raw', True),
                      ImageInput('side', 'side/image', False)]
    # compressed for every camera but one that names its compressed stream already
    assert [i.compressed for i in image_inputs(_settings(
        image_topics='/a/image_raw,/b/image_raw/compressed',
        image_transport='compressed'))] == [True, True]
    for bad, says in (('/a/image_raw,,/b/image_raw', 'empty entry'),
                      ('/a/image_raw,/x/a/image_raw', "two cameras are named 'a'"),
                      ('/a/image_raw,/a/image_raw', 'given twice'),
                      ('b@d=/a/image_raw', 'must be 1 to 40 letters')):
        with pytest.raises(MonitorSetupError, match=says):
            image_inputs(_settings(image_topics=bad))


def test_joint_states_on_joint_states_by_default_or_on_each_of_joint_topics() -> None:
    assert joint_topics(_settings()) == ['joint_states']
    assert joint_topics(_settings(joint_topics=' /joint_states, gripper/joint_states ')) == \
        ['/joint_states', 'gripper/joint_states']
    for bad, says in (('/joint_states,,/g', 'empty entry'),
                      ('/joint_states,/joint_states', 'given twice'),
                      ('/joint states', 'is no topic name')):
        with pytest.raises(MonitorSetupError, match=says):
            joint_topics(_settings(joint_topics=bad))


def test_a_joint_topic_without_a_publisher_is_named() -> None:
    """With joint_topics, the start-up warning names the topics nobody publishes."""
    from types import SimpleNamespace
    from fidel_ros.ros.monitor_entities import Entities

    def sub(topic: str, publishers: int) -> SimpleNamespace:
        return SimpleNamespace(topic_name=topic, get_publisher_count=lambda: publishers)

    def warning(*subs: SimpleNamespace, joint_dim: int | None = 4) -> str | None:
        return Entities.missing_joints_warning(SimpleNamespace(joint_subs=subs),
                                               joint_dim)

    assert warning(sub('/joint_states', 1), sub('/gripper/joint_states', 1)) is None
    assert warning(sub('/joint_states', 0), joint_dim=None) is None
    one = warning(sub('/joint_states', 1), sub('/gripper/joint_states', 0))
    assert one is not None and one.startswith('joint state topic /gripper/joint_states has '
                                              'no publisher') and 'joint_topics' in one
    every = warning(sub('/joint_states', 0), sub('/gripper/joint_states', 0))
    assert every is not None and '/joint_states, /gripper/joint_states has no publisher' in every


def test_one_stream_under_two_camera_names_is_refused() -> None:
    """'/a/' and '/a', or a topic and its /compressed twin, once gave two cameras of the
    memory the same frames."""
    for topics in ('fixed=/a/image_raw/,wrist=/a/image_raw',
                   'fixed=/a/image_raw,wrist=/a/image_raw/compressed'):
        with pytest.raises(MonitorSetupError, match=r"fixed=/a/image_raw/? and wrist=/a/"
                                                    r".* are one camera's stream"):
            image_inputs(_settings(image_topics=topics))


def test_cameras_match_the_memorys_or_the_error_names_both() -> None:
    memory_topics = {'camera': '/camera/image_raw', 'wrist': '/wrist/image_raw'}
    # one camera: the remap decides, whatever the topic's name (as always)
    assert match_cameras([ImageInput('', 'image', False)], ['fixed'], {}, 'm.fidel') == \
        [ImageInput('fixed', 'image', False)]
    two = [ImageInput('wrist', '/w', False), ImageInput('camera', '/c', True)]
    assert [i.name for i in match_cameras(two, ['camera', 'wrist'], memory_topics, 'm')] == \
        ['camera', 'wrist']  # the memory's order: its first camera anchors a frame set
    with pytest.raises(MonitorSetupError) as error:
        match_cameras([ImageInput('camera', '/c', False), ImageInput('hand', '/h', False)],
                      ['camera', 'wrist'], memory_topics, 'm.fidel')
    message = str(error.value)
    assert 'camera=/c, hand=/h' in message and 'memory m.fidel has the camera(s) camera, ' \
        'wrist' in message
    assert 'image_topics:=camera=/camera/image_raw,wrist=/wrist/image_raw' in message
    with pytest.raises(MonitorSetupError, match='subscribes one camera .image, image_topics '
                                                'unset.'):
        match_cameras([ImageInput('', 'image', False)], ['camera', 'wrist'], memory_topics,
                      'm')


class _Frame:
    def __init__(self, camera: str, stamp_ns: int) -> None:
        self.camera, self.stamp_ns = camera, stamp_ns


def _stream(rng: random.Random, camera: str, n: int, period_ms: float, offset_ms: float,
            jitter_ms: float, drop: float) -> list[_Frame]:
    stamps = sorted(int((offset_ms + i * period_ms + rng.uniform(-jitter_ms, jitter_ms)) * MS)
                    for i in range(n) if rng.random() > drop)
    return [_Frame(camera, s) for s in stamps]


@pytest.mark.parametrize('seed', range(12))
def test_live_pairing_makes_the_offline_pairings_frame_sets(seed: int) -> None:
    """Each camera's frames in stamp order, interleaved in any order (as they arrive): the
    same frame sets, of the same frames, and the same counts as the offline pairing of the
    whole streams."""
    rng = random.Random(seed)
    cameras = ('camera', 'wrist', 'side')[:2 + seed % 2]
    streams = {name: _stream(rng, name, 40, rng.choice([33.3, 50.0, 100.0]),
                             rng.uniform(-15, 15), rng.uniform(0, 8), rng.uniform(0, 0.2))
               for name in cameras}
    slop_s = rng.choice([0.005, 0.02, 0.04])
    reference = FrameSetPairing(cameras, slop_s)
    offline = [(s.stamp_ns, {n: f.stamp_ns for n, f in s.frames.items()})
               for s in paired_frame_sets(streams, slop_s, reference)]
    pairing = LivePairing(cameras, slop_s)
    live = []
    queues = {name: list(frames) for name, frames in streams.items()}
    while any(queues.values()):  # arrival: any camera next, each in its own order
        name = rng.choice([n for n, q in queues.items() if q])
        frame = queues[name].pop(0)
        live += pairing.add(name, frame.stamp_ns, frame)
    live += pairing.finish()
    assert [(s.stamp_ns, {n: f.stamp_ns for n, f in s.frames.items()}) for s in live] == offline
    assert {n: (c.received, c.paired, c.unpaired, c.missing)
            for n, c in pairing.counts.items()} == \
        {n: (c.received, c.paired, c.unpaired, c.missing) for n, c in reference.counts.items()}


def test_an_anchor_is_decided_once_each_camera_reached_its_stamp() -> None:
    pairing = LivePairing(('camera', 'wrist'), 0.02)
    assert pairing.add('camera', 100 * MS, 'c0') == []
    # the wrist frame of the same moment: nothing nearer can come, the set is out at once
    sets = pairing.add('wrist', 101 * MS, 'w0')
    assert [(s.stamp_ns, s.frames) for s in sets] == [(100 * MS, {'camera': 'c0', 'wrist': 'w0'})]
    # a wrist frame before the anchor is not enough: a nearer one may come
    assert pairing.add('wrist', 190 * MS, 'w1') == []
    assert pairing.add('camera', 200 * MS, 'c1') == []
    assert [s.frames['wrist'] for s in pairing.add('wrist', 205 * MS, 'w2')] == ['w2']


def _received(stamp_ns: int, received_at: float | None = None) -> Received:
    return Received(None, stamp_ns, False, stamp_ns, time.monotonic()
                    if received_at is None else received_at)


def test_camera_frames_pair_count_and_never_join_other_moments() -> None:
    frames = CameraFrames(('camera', 'wrist'), 0.02)
    now = 10**12
    for i in range(10):
        stamp = i * 100 * MS
        skew = 45 * MS if i % 2 else 0  # odd moments: the wrist frame is 45 ms off
        frames.receive('camera', f'c{i}', stamp, now + stamp)
        frames.receive('wrist', f'w{i}', stamp + skew, now + stamp + skew)
    taken = []
    while (frame_set := frames.sets.take(timeout=0.0)) is not None:
        taken.append(frame_set)
    # the mailbox keeps the newest frame set: the others were dropped, and counted
    assert len(taken) == 1 and taken[0].msg.frames['wrist'].msg == 'w8'
    assert frames.sets.mailbox.received == 5 and frames.sets.mailbox.dropped == 4
    report = frames.report(now)
    camera, wrist = report['camera'].pairing, report['wrist'].pairing
    assert (camera.received, camera.paired, camera.unpaired) == (10, 5, 5)
    assert (wrist.received, wrist.paired, wrist.missing) == (10, 5, 5)
    assert wrist.unpaired == 4  # w9 is still held: an anchor to come may take it
    assert 'no frame of camera wrist within frame_slop_s (0.02 s)' in camera.last_reason


def test_a_silent_camera_leaves_anchors_decided_missing_after_a_while() -> None:
    frames = CameraFrames(('camera', 'wrist'), 0.02)
    long_ago = time.monotonic() - 10.0
    frames.receive('wrist', 'w0', 0, 1)
    for i in range(3):
        frames.camera['camera'].receive(f'c{i}', i * 100 * MS, i * 100 * MS)
    # the anchors came long ago (as a stale pairing sees them), the wrist said nothing since
    pairing = frames._pairing
    for i in range(1, 4):
        pairing.add('camera', i * 100 * MS, _received(i * 100 * MS, long_ago))
    assert frames.sets.take(timeout=0.0) is None
    frames.decide_stale()
    assert frames.report(0)['wrist'].pairing.missing == 3
    assert frames.sets.take(timeout=0.0) is None  # nothing to score without the wrist


def test_a_camera_stamped_back_starts_the_pairing_again() -> None:
    frames = CameraFrames(('camera', 'wrist'), 0.02)
    for stamp in (0, 100 * MS):
        frames.receive('camera', 'c', stamp, stamp + 1)
        frames.receive('wrist', 'w', stamp, stamp + 1)
    assert frames.sets.mailbox.received == 2
    # a recording played again: the same stamps pair again, as frame sets of their own
    frames.receive('camera', 'c', 0, 10**9)
    frames.receive('wrist', 'w', 0, 10**9)
    assert frames.sets.mailbox.received == 3


def test_a_malformed_camera_list_is_a_bad_setting() -> None:
    """Refused with the other settings, before anything loads (the monitor exits 2)."""
    from fidel_ros.ros.monitor_settings import check_settings
    check_settings(_settings(image_topics='/camera/image_raw,/wrist/image_raw'))
    with pytest.raises(MonitorSetupError, match='/wrist/image_raw is given twice'):
        check_settings(_settings(image_topics='/wrist/image_raw,hand=/wrist/image_raw'))


def test_a_camera_silent_since_the_clock_went_back_is_named_in_the_silence() -> None:
    """The silence reason names the cameras with no frame for input_timeout_s by the node
    clock; one that went back (a simulator reset) counts from the reset."""
    cameras = CameraFrames(['camera', 'wrist'], 0.02)
    cameras.receive('camera', object(), 1000 * 10**9, 1000 * 10**9)
    cameras.receive('wrist', object(), 1000 * 10**9, 1000 * 10**9)
    assert cameras.seconds_since_frame(10 * 10**9) == {'camera': 0.0, 'wrist': 0.0}
    cameras.receive('camera', object(), 12 * 10**9, 12 * 10**9)
    reason = cameras.silence_reason({'camera': '/c', 'wrist': '/w'}, 3.0, 2.5, 13 * 10**9)
    assert 'camera wrist (/w): no frame for 3.0 s' in reason and 'camera camera' not in reason
