"""Offline, `<memory topic>/compressed` is the memory's camera under image_transport's
naming: picked by default when a bag holds only it, accepted by
--image-topic without --force-camera."""

import csv

from fidel_ros.core.memory.file import load_memory
from fidel_ros.io.bags import write_episode_bag
from fidel_ros.io.episodes import open_episode
from fidel_ros.io.storage import live_input_notes, resolve_input
from fidel_ros.sim.toy import JOINT_NAMES
from fidel_ros.tools.cli import main


def _compressed_copy(source_bag, target, topic):
    frames = [(f.stamp_ns, f.rgb, f.joints) for f in open_episode(source_bag)]
    write_episode_bag(target, frames, compressed=True, image_topic=topic, jpeg_quality=95,
                      joint_names=list(JOINT_NAMES))
    return len(frames)


def test_the_compressed_topic_of_the_memory_camera_is_that_camera(
        toy_scenarios, small_memory_path, tmp_path, capsys):
    topic = load_memory(small_memory_path).first.metadata['image_topic']
    assert topic == '/camera/image_raw'
    source = sorted((toy_scenarios / 'tests').iterdir())[0]
    bag = tmp_path / 'runs' / source.name
    n_frames = _compressed_copy(source, bag, topic + '/compressed')

    for extra in ([], ['--image-topic', topic + '/compressed']):
        out = tmp_path / f'out{len(extra)}'
        capsys.readouterr()
        code = main(['replay', str(bag), '--memory', str(small_memory_path), '-o', str(out),
                     '--quiet', '--device', 'cpu', *extra])
        err = capsys.readouterr().err
        assert code == 0, err
        assert 'another camera' not in err and '--force-camera' not in err
        assert 'JPEG' in err  # what does differ, the storage, is still said
        with (out / 'scores.csv').open(newline='') as handle:
            assert len(list(csv.DictReader(handle))) == n_frames

    # the rule both ways round, and another camera is still refused
    meta = {'image_topic': topic}
    assert resolve_input(meta, topic + '/compressed', None)[0] == topic + '/compressed'
    assert resolve_input({'image_topic': topic + '/compressed'}, topic, None)[0] == topic
    # live, the node subscribing <topic>/compressed is not told it may be another camera
    assert live_input_notes(meta, topic + '/compressed', 'compressed') == []
    assert live_input_notes(meta, '/wrist/compressed', 'compressed') != []
    code = main(['replay', str(bag), '--memory', str(small_memory_path), '-o',
                 str(tmp_path / 'other'), '--quiet', '--image-topic', '/wrist/compressed'])
    assert code == 2 and '--force-camera' in capsys.readouterr().err
