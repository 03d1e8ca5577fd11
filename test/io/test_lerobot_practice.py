"""LeRobot datasets as users have them: the memory remembers its camera and its
storage, several datasets at once, episode selection, state key, the dataset's task."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
import shutil

import numpy as np
from PIL import Image
import pytest

from fidel_ros.tools.cli import main
from fidel_ros.core.detection.conformal import CalibrationError, check_calibration_size, min_alpha
from fidel_ros.io.bags import write_episode_bag
from fidel_ros.io.episodes import dataset_tasks, find_episodes
from fidel_ros.io.lerobot import LeRobotDataset, LeRobotError, parse_episode_selection
from fidel_ros.io.storage import (InputMismatchError, image_bytes_storage, live_input_notes,
                                  resolve_input, storage_mismatch)
from fidel_ros.core.images import rgb_to_jpeg
from fidel_ros.core.encoders.backbones import build_encoder
from fidel_ros.core.encoders.errors import EncoderError
from fidel_ros.core.encoders.encoder import check_compatible
from fidel_ros.core.memory.file import load_memory
import test_lerobot
from test_lerobot import CAMERAS, H, W, write_v2, write_v3

WRIST = CAMERAS[1]


@pytest.fixture(scope='module')
def lab(tmp_path_factory):
    """Two datasets of 16 episodes (5 frames, two cameras) whose episode names clash, and a
    memory built from the wrist camera of 14 of them."""
    root = tmp_path_factory.mktemp('lerobot')
    with pytest.MonkeyPatch.context() as patch:
        # grey levels that stay in 0-255 for 16 episodes (test_lerobot's are for a few)
        patch.setattr(test_lerobot, '_level', lambda e, f, c=0: 20 + 90 * c + 6 * e + 8 * f)
        lab_a = write_v3(root / 'lab_a', [5] * 16)
    lab_b = root / 'lab_b'
    shutil.copytree(lab_a, lab_b)
    memory = root / 'memory.safetensors'
    assert main(['build-memory', str(lab_a), '-o', str(memory), '--camera', WRIST,
                 '--episodes', '0-9,12-15', '--encoder', 'random-resnet', '--alpha', '0.2',
                 '--quiet']) == 0
    return {'a': lab_a, 'b': lab_b, 'memory': memory, 'root': root}


def test_memory_remembers_camera_storage_task_and_selection(lab):
    memory = load_memory(lab['memory'])
    meta, camera = memory.metadata, memory.first.metadata  # the robot's, its camera's
    assert memory.camera_names == ('wrist',)  # named after its key
    assert camera['camera'] == WRIST
    assert camera['image_topic'] is None  # no bag was read
    assert camera['source_storage'] == {'kind': 'video', 'codec': 'h264', 'pix_fmt': 'yuv420p'}
    assert meta['task'] == 'stack the blocks'  # the dataset's task, --task not given
    names = sorted(meta['folds'])
    wanted = [f'lab_a/episode_{i:06d}' for i in [*range(10), 12, 13, 14, 15]]
    assert names == wanted


def _scores(out: Path) -> dict[str, list[float]]:
    with (out / 'scores.csv').open() as handle:
        rows = list(csv.DictReader(handle))
    scores: dict[str, list[float]] = {}
    for row in rows:
        scores.setdefault(row['episode'], []).append(float(row['score']))
    return scores


def test_replay_two_datasets_with_qualified_names(lab, tmp_path, capsys):
    out = tmp_path / 'out'
    assert main(['replay', str(lab['a']), str(lab['b']), '--memory', str(lab['memory']),
                 '-o', str(out), '--episodes', '10,11', '--quiet']) == 0
    err = capsys.readouterr().err
    assert 'warning' not in err  # the memory's camera, stored as the memory's was
    names = ['lab_a/episode_000010', 'lab_a/episode_000011', 'lab_b/episode_000010',
             'lab_b/episode_000011']
    scores = _scores(out)
    assert sorted(scores) == names and all(len(v) == 5 for v in scores.values())
    for name in names:
        assert (out / name / 'scores.csv').is_file() and (out / name / 'plot.png').is_file()
    # the wrist camera was scored: the copies score alike
    np.testing.assert_allclose(scores['lab_a/episode_000010'], scores['lab_b/episode_000010'])
    # labels use the same qualified names
    labels = tmp_path / 'labels.csv'
    with labels.open('w', newline='') as handle:
        writer = csv.writer(handle)
        writer.writerow(['episode', 'frame', 'anomaly', 'failure'])
        for name in names:
            for frame in range(5):
                writer.writerow([name, frame, int(name.endswith('11') and frame >= 2), 0])
    assert main(['evaluate', str(out), '--labels', str(labels)]) == 0
    report = json.loads((out / 'evaluation.json').read_text())
    assert report['unmatched']['label_episodes_without_results'] == []
    assert report['unmatched']['result_episodes_without_labels'] == []


def test_replay_refuses_another_camera_unless_forced(lab, tmp_path, capsys):
    args = ['replay', str(lab['a']), '--memory', str(lab['memory']), '--episodes', '10',
            '--camera', CAMERAS[0], '--quiet']
    assert main(args + ['-o', str(tmp_path / 'refused')]) == 2
    err = capsys.readouterr().err
    assert WRIST in err and '--force-camera' in err and 'Traceback' not in err
    assert not (tmp_path / 'refused' / 'scores.csv').exists()
    assert main(args + ['-o', str(tmp_path / 'forced'), '--force-camera']) == 0
    assert f'warning: the memory was built from camera {WRIST!r}' in capsys.readouterr().err
    assert main(['replay', str(lab['a']), '--memory', str(lab['memory']), '--episodes', '10',
                 '-o', str(tmp_path / 'default'), '--quiet']) == 0
    forced = _scores(tmp_path / 'forced')['lab_a/episode_000010']
    default = _scores(tmp_path / 'default')['lab_a/episode_000010']
    assert not np.allclose(forced, default)  # another camera really was read


def test_raw_bags_against_a_video_memory_warn(lab, tmp_path, capsys):
    rng = np.random.default_rng(0)
    bag = write_episode_bag(tmp_path / 'live_run', [
        (i * 100_000_000, rng.integers(0, 256, (H, W, 3), dtype=np.uint8), None)
        for i in range(3)])
    assert main(['replay', str(bag), '--memory', str(lab['memory']), '-o',
                 str(tmp_path / 'out'), '--quiet']) == 0
    err = capsys.readouterr().err
    assert 'warning: the memory was built from h264 video (yuv420p) but these frames are ' \
           'raw frames' in err and '--domain' in err


def test_episode_selection_parsing_and_errors(lab):
    assert parse_episode_selection('0-3,7, 9-9') == {0, 1, 2, 3, 7, 9}
    assert parse_episode_selection(None) is None
    for bad in ('3-1', 'a', '1,,2', '-2'):
        with pytest.raises(LeRobotError, match='episode'):
            parse_episode_selection(bad)
    with pytest.raises(LeRobotError, match=r'no episode\(s\) 16-20,40; the dataset holds 0-15'):
        find_episodes([lab['a']], episodes={*range(16, 21), 40})
    assert [s.name for s in find_episodes([lab['a'], lab['b']], episodes={3})] == \
        ['lab_a/episode_000003', 'lab_b/episode_000003']


def test_same_directory_name_twice_is_refused(lab, tmp_path):
    other = tmp_path / 'elsewhere' / 'lab_a'
    shutil.copytree(lab['a'], other)
    with pytest.raises(ValueError, match="named 'lab_a/episode_000000'.*rename one directory"):
        find_episodes([lab['a'], other])


def test_a_bag_named_like_a_dataset_beside_it_is_refused(lab, tmp_path, capsys):
    """OUT/lab_a/ would be both the bag's folder and the dataset's: publishing the bag's
    replaces it whole, the dataset's episodes included."""
    rng = np.random.default_rng(0)
    bag = write_episode_bag(tmp_path / 'runs' / 'lab_a', [
        (i * 100_000_000, rng.integers(0, 256, (H, W, 3), dtype=np.uint8), None)
        for i in range(3)])
    out = tmp_path / 'out'
    code = main(['replay', str(bag), str(lab['a']), '--episodes', '3', '--memory',
                 str(lab['memory']), '-o', str(out), '--quiet'])
    err = capsys.readouterr().err
    assert code == 2 and err.count('\n') == 1, err
    assert "episode name 'lab_a'" in err and "folder of episode 'lab_a/episode_000003'" in err
    assert not out.exists()


def test_state_key(lab):
    sources = find_episodes([lab['a']], state_key='observation.state', episodes={2})
    frames = list(sources[0].open(camera=WRIST))
    np.testing.assert_array_equal(frames[3].joints, [2, 3])
    missing = find_episodes([lab['a']], state_key='observation.joints', episodes={2})
    with pytest.raises(LeRobotError, match="no state key 'observation.joints'.*"
                                           "observation.state"):
        missing[0].open()


def test_task_from_the_tasks_table(tmp_path):
    root = write_v2(tmp_path / 'ds', [2, 2])
    lines = [json.dumps({'episode_index': e, 'length': 2}) for e in range(2)]
    (root / 'meta' / 'episodes.jsonl').write_text('\n'.join(lines) + '\n')
    (root / 'meta' / 'tasks.jsonl').write_text(
        json.dumps({'task_index': 0, 'task': 'fold the towel'}) + '\n')
    assert LeRobotDataset(root).tasks() == ['fold the towel']
    assert dataset_tasks(find_episodes([root])) == ['fold the towel']


def test_min_alpha_printed_is_accepted():
    for n_b in range(1, 60):
        text = min_alpha(n_b)
        check_calibration_size(n_b, float(text))  # accepted
        assert float(text) >= 1 / (n_b + 1)
    with pytest.raises(CalibrationError, match=r'alpha >= 0\.334$'):
        check_calibration_size(2, 0.1)
    with pytest.raises(CalibrationError):
        check_calibration_size(2, 0.333)


def test_resolve_input_and_live_notes():
    meta = {'camera': WRIST, 'image_topic': '/cam/wrist/image_raw',
            'source_storage': {'kind': 'jpeg', 'quality': 80}}
    assert resolve_input(meta, None, None) == ('/cam/wrist/image_raw', WRIST, [])
    with pytest.raises(InputMismatchError, match='--force-camera'):
        resolve_input(meta, '/cam/front/image_raw', None)
    topic, camera, notes = resolve_input(meta, '/cam/front/image_raw', None, force=True)
    assert topic == '/cam/front/image_raw' and len(notes) == 1
    # old memories know neither: the defaults apply
    assert resolve_input({}, None, None) == ('/camera/image_raw', None, [])
    notes = live_input_notes(meta, '/fidel/image', 'raw')
    assert len(notes) == 2 and 'JPEG q80' in notes[1] and 'raw frames' in notes[1]
    assert live_input_notes(meta, '/cam/wrist/image_raw', 'compressed') == []


def test_storage_of_images_and_mismatch():
    rgb = np.random.default_rng(1).integers(0, 256, (32, 32, 3), dtype=np.uint8)
    for quality in (50, 75, 95):
        assert image_bytes_storage(rgb_to_jpeg(rgb, quality)) == \
            {'kind': 'jpeg', 'quality': quality}
    raw, png = {'kind': 'raw'}, {'kind': 'png'}
    video = {'kind': 'video', 'codec': 'av1', 'pix_fmt': 'yuv420p'}
    assert storage_mismatch(raw, png) is None  # both lossless
    assert storage_mismatch(video, dict(video)) is None
    assert 'av1 video' in storage_mismatch(video, raw)
    assert storage_mismatch({'kind': 'jpeg', 'quality': 75}, {'kind': 'jpeg', 'quality': 78}) \
        is None
    assert storage_mismatch({'kind': 'jpeg', 'quality': 95}, {'kind': 'jpeg', 'quality': 50})


def test_domain_step_is_part_of_the_encoder_config():
    frames = np.random.default_rng(2).integers(0, 256, (2, 40, 40, 3), dtype=np.uint8)
    plain = build_encoder('random-resnet')
    blur = build_encoder('random-resnet', domain='blur:1.5')
    jpeg = build_encoder('random-resnet', domain='jpeg:75')
    assert 'domain' not in plain.config and blur.config['domain'] == 'blur:1.5'
    assert not np.allclose(plain.encode(frames), blur.encode(frames))
    assert not np.allclose(plain.encode(frames), jpeg.encode(frames))
    # a frame already stored at that quality barely changes under the JPEG step
    stored = np.stack([np.asarray(Image.open(io.BytesIO(rgb_to_jpeg(f, 75))).convert('RGB'))
                       for f in frames])
    assert (jpeg.encode(stored) - plain.encode(stored)).abs().mean() < \
        (jpeg.encode(frames) - plain.encode(frames)).abs().mean()
    with pytest.raises(EncoderError, match='another encoder or preprocessing'):
        check_compatible(blur.config, plain.config)
    for bad in ('blur:0', 'jpeg:101', 'sharpen:1', 'jpeg:7.5'):
        with pytest.raises(EncoderError, match='bad domain step'):
            build_encoder('random-resnet', domain=bad)


@pytest.mark.parametrize('fmt, storage', [('PNG', {'kind': 'png'}),
                                          ('JPEG', {'kind': 'jpeg', 'quality': 80})])
def test_image_dataset_storage(tmp_path, fmt, storage):
    """LeRobot image storage (PNG bytes in the parquet, as LeRobot writes it, or JPEG)."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    root = tmp_path / 'images'
    (root / 'meta').mkdir(parents=True)
    key = 'observation.images.cam'
    features = {key: {'dtype': 'image', 'shape': [H, W, 3], 'names': None},
                'timestamp': {'dtype': 'float32', 'shape': [1], 'names': None}}
    for name in ('frame_index', 'episode_index', 'index', 'task_index'):
        features[name] = {'dtype': 'int64', 'shape': [1], 'names': None}
    (root / 'meta' / 'info.json').write_text(json.dumps({
        'codebase_version': 'v2.1', 'fps': 10, 'chunks_size': 1000,
        'data_path': 'data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet',
        'features': features}))
    (root / 'meta' / 'episodes.jsonl').write_text(
        json.dumps({'episode_index': 0, 'tasks': ['wipe'], 'length': 3}) + '\n')
    rng = np.random.default_rng(3)
    images = []
    for _ in range(3):
        buf = io.BytesIO()
        Image.fromarray(rng.integers(0, 256, (H, W, 3), dtype=np.uint8)).save(
            buf, format=fmt, **({'quality': 80} if fmt == 'JPEG' else {}))
        images.append({'bytes': buf.getvalue(), 'path': None})
    (root / 'data' / 'chunk-000').mkdir(parents=True)
    pq.write_table(pa.table({key: images, 'timestamp': pa.array([0.0, 0.1, 0.2], pa.float32()),
                             'frame_index': [0, 1, 2], 'episode_index': [0, 0, 0],
                             'index': [0, 1, 2], 'task_index': [0, 0, 0]}),
                   root / 'data' / 'chunk-000' / 'episode_000000.parquet')
    episode = find_episodes([root])[0].open()
    assert len(list(episode)) == 3 and episode.storage == storage
    assert episode.has_joints is False


def test_a_memory_of_two_camera_keys_remembers_both(lab, tmp_path):
    """Several cameras of a LeRobot dataset: `--camera` once per key; replay reads the keys
    the memory remembers, and scores each camera."""
    from fidel_ros.io.results import read_results
    memory_path = tmp_path / 'two.safetensors'
    assert main(['build-memory', str(lab['a']), '-o', str(memory_path), '--camera', CAMERAS[0],
                 '--camera', WRIST, '--episodes', '0-9,12-15', '--encoder', 'random-resnet',
                 '--alpha', '0.2', '--quiet']) == 0
    memory = load_memory(memory_path)
    assert memory.camera_names == ('top', 'wrist')
    assert [c.metadata['camera'] for c in memory.cameras] == list(CAMERAS)
    assert [c.image_size for c in memory.cameras] == [(H, W), (H, W)]
    out = tmp_path / 'out'
    assert main(['replay', str(lab['a']), '--episodes', '10,11', '--memory', str(memory_path),
                 '-o', str(out), '--quiet']) == 0
    rows = read_results(out / 'scores.csv')
    assert len(rows['frame']) == 10
    top, wrist = rows['top/transport_cost'], rows['wrist/transport_cost']
    np.testing.assert_array_equal(top, rows['transport_cost'])  # the first camera's
    assert not np.array_equal(top, wrist)
