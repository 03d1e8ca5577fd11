"""LeRobot v2.1 and v3.0 datasets written here with pyarrow + PyAV, read back."""

from __future__ import annotations

import json
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from fidel_ros.io.episodes import find_episodes, open_episode
from fidel_ros.io.lerobot import LeRobotDataset, LeRobotError

FPS = 10
H, W = 32, 48
CAMERAS = ('observation.images.top', 'observation.images.wrist')


def _level(episode: int, frame: int, camera: int = 0) -> int:
    """A distinct grey level per (episode, frame, camera), robust to lossy coding."""
    return 20 + 60 * camera + 40 * episode + 8 * frame


def _write_mp4(path: Path, levels: list[int]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), 'w', format='mp4') as container:
        stream = container.add_stream('libx264', rate=FPS)
        stream.width, stream.height, stream.pix_fmt = W, H, 'yuv420p'
        stream.options = {'crf': '10', 'g': '2'}
        for level in levels:
            frame = av.VideoFrame.from_ndarray(np.full((H, W, 3), level, np.uint8), 'rgb24')
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def _features() -> dict:
    names = ['height', 'width', 'channels']
    features = {key: {'dtype': 'video', 'shape': [H, W, 3], 'names': names} for key in CAMERAS}
    features['observation.state'] = {'dtype': 'float32', 'shape': [2], 'names': None}
    for name in ('timestamp',):
        features[name] = {'dtype': 'float32', 'shape': [1], 'names': None}
    for name in ('frame_index', 'episode_index', 'index', 'task_index'):
        features[name] = {'dtype': 'int64', 'shape': [1], 'names': None}
    return features


def _table(episode: int, length: int, start: int) -> pa.Table:
    return pa.table({
        'observation.state': [[float(episode), float(i)] for i in range(length)],
        'timestamp': pa.array([i / FPS for i in range(length)], pa.float32()),
        'frame_index': list(range(length)),
        'episode_index': [episode] * length,
        'index': list(range(start, start + length)),
        'task_index': [0] * length,
    })


def write_v2(root: Path, lengths: list[int]) -> Path:
    (root / 'meta').mkdir(parents=True)
    info = {
        'codebase_version': 'v2.1', 'fps': FPS, 'chunks_size': 1000,
        'total_episodes': len(lengths), 'total_frames': sum(lengths),
        'data_path': 'data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet',
        'video_path': 'videos/chunk-{episode_chunk:03d}/{video_key}/'
                      'episode_{episode_index:06d}.mp4',
        'features': _features(),
    }
    (root / 'meta' / 'info.json').write_text(json.dumps(info))
    lines = [json.dumps({'episode_index': e, 'tasks': ['pick the cube'], 'length': n})
             for e, n in enumerate(lengths)]
    (root / 'meta' / 'episodes.jsonl').write_text('\n'.join(lines) + '\n')
    start = 0
    for e, n in enumerate(lengths):
        data = root / 'data' / 'chunk-000' / f'episode_{e:06d}.parquet'
        data.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(_table(e, n, start), data)
        start += n
        for c, key in enumerate(CAMERAS):
            _write_mp4(root / 'videos' / 'chunk-000' / key / f'episode_{e:06d}.mp4',
                       [_level(e, i, c) for i in range(n)])
    return root


def write_v3(root: Path, lengths: list[int]) -> Path:
    (root / 'meta' / 'episodes' / 'chunk-000').mkdir(parents=True)
    info = {
        'codebase_version': 'v3.0', 'fps': FPS, 'chunks_size': 1000,
        'data_path': 'data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet',
        'video_path': 'videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4',
        'features': _features(),
    }
    (root / 'meta' / 'info.json').write_text(json.dumps(info))
    rows, tables, start = [], [], 0
    for e, n in enumerate(lengths):
        row = {'episode_index': e, 'tasks': ['stack the blocks'], 'length': n,
               'data/chunk_index': 0, 'data/file_index': 0,
               'dataset_from_index': start, 'dataset_to_index': start + n}
        for key in CAMERAS:
            row[f'videos/{key}/chunk_index'] = 0
            row[f'videos/{key}/file_index'] = 0
            row[f'videos/{key}/from_timestamp'] = start / FPS
            row[f'videos/{key}/to_timestamp'] = (start + n) / FPS
        rows.append(row)
        tables.append(_table(e, n, start))
        start += n
    pq.write_table(pa.Table.from_pylist(rows), root / 'meta' / 'episodes' / 'chunk-000' /
                   'file-000.parquet')
    (root / 'data' / 'chunk-000').mkdir(parents=True)
    pq.write_table(pa.concat_tables(tables), root / 'data' / 'chunk-000' / 'file-000.parquet')
    for c, key in enumerate(CAMERAS):
        levels = [_level(e, i, c) for e, n in enumerate(lengths) for i in range(n)]
        _write_mp4(root / 'videos' / key / 'chunk-000' / 'file-000.mp4', levels)
    return root


def _check_episode(episode, e: int, n: int, camera: int = 0) -> None:
    frames = list(episode)
    assert len(episode) == n
    assert [f.index for f in frames] == list(range(n))
    assert episode.skipped == 0
    for i, frame in enumerate(frames):
        assert frame.rgb.shape == (H, W, 3) and frame.rgb.dtype == np.uint8
        assert abs(float(frame.rgb.mean()) - _level(e, i, camera)) < 3.0, (e, i)
        np.testing.assert_array_equal(frame.joints, [e, i])
        assert frame.stamp_ns == round(i / FPS * 1e9)


@pytest.mark.parametrize('writer', [write_v2, write_v3])
def test_read_back_both_layouts(tmp_path: Path, writer) -> None:
    lengths = [5, 7, 4]
    root = writer(tmp_path / 'ds', lengths)
    dataset = LeRobotDataset(root)
    assert dataset.episode_indices == [0, 1, 2]
    assert dataset.camera_keys == list(CAMERAS)
    for e, n in enumerate(lengths):
        _check_episode(dataset.episode(e), e, n)
    # second camera, and an episode in the middle of a shared v3 video file
    _check_episode(dataset.episode(1, camera=CAMERAS[1]), 1, 7, camera=1)
    assert dataset.episode(0).task in ('pick the cube', 'stack the blocks')


def test_find_episodes_lists_lerobot_sources(tmp_path: Path) -> None:
    root = write_v3(tmp_path / 'ds', [3, 2])
    sources = find_episodes([root])
    assert [s.name for s in sources] == ['ds/episode_000000', 'ds/episode_000001']
    episode = open_episode(sources[1], camera=CAMERAS[0])
    _check_episode(episode, 1, 2)


def test_unknown_camera_lists_cameras(tmp_path: Path) -> None:
    root = write_v2(tmp_path / 'ds', [2])
    with pytest.raises(LeRobotError, match='observation.images.top'):
        LeRobotDataset(root).episode(0, camera='observation.images.side')


def test_missing_video_and_bad_metadata(tmp_path: Path) -> None:
    root = write_v2(tmp_path / 'ds', [2])
    (root / 'videos' / 'chunk-000' / CAMERAS[0] / 'episode_000000.mp4').unlink()
    with pytest.raises(LeRobotError, match='episode_000000.mp4'):
        list(LeRobotDataset(root).episode(0))
    (root / 'meta' / 'info.json').write_text('{"codebase_version": "v1.6", "fps": 10}')
    with pytest.raises(LeRobotError, match='v1.6'):
        LeRobotDataset(root)


def test_short_video_skips_rows(tmp_path: Path) -> None:
    root = write_v2(tmp_path / 'ds', [4])
    _write_mp4(root / 'videos' / 'chunk-000' / CAMERAS[0] / 'episode_000000.mp4.new',
               [_level(0, i) for i in range(2)])
    video = root / 'videos' / 'chunk-000' / CAMERAS[0] / 'episode_000000.mp4'
    (video.parent / 'episode_000000.mp4.new').replace(video)
    episode = LeRobotDataset(root).episode(0)
    frames = list(episode)
    assert [f.index for f in frames] == [0, 1]
    assert episode.skipped == 2 and episode.skipped_frames == [2, 3]


def _build_refuses(root: Path, tmp_path: Path, capsys, *expected: str) -> str:
    """`fidel build-memory` on the dataset: exit 2, one line holding ``expected``."""
    from fidel_ros.tools.cli import main
    target = tmp_path / 'memory.safetensors'
    code = main(['build-memory', str(root), '-o', str(target), '--quiet', '--device', 'cpu'])
    err = capsys.readouterr().err
    assert code == 2 and err.count('\n') == 1, err
    for text in expected:
        assert text in err, err
    assert not target.exists()
    return err


def _edit_info(root: Path, **values) -> None:
    path = root / 'meta' / 'info.json'
    info = json.loads(path.read_text())
    for key, value in values.items():
        if value is KeyError:
            del info[key]
        else:
            info[key] = value
    path.write_text(json.dumps(info))


@pytest.mark.parametrize('writer, template_key, template', [
    (write_v2, 'data_path', '../../outside/secret.parquet'),
    (write_v2, 'data_path', '/etc/passwd'),
    (write_v3, 'data_path', '../outside/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet'),
    (write_v2, 'video_path', '../../outside/{video_key}/episode_{episode_index:06d}.mp4'),
    (write_v3, 'video_path', '/tmp/{video_key}.mp4'),
])
def test_a_template_that_leads_outside_the_dataset_is_refused(tmp_path, capsys, writer,
                                                              template_key, template):
    """The files outside were once opened, scored and drawn into heatmap.mp4."""
    root = writer(tmp_path / 'data' / 'ds', [2])
    _edit_info(root, **{template_key: template})
    with pytest.raises(LeRobotError, match='outside the dataset directory'):
        LeRobotDataset(root)  # refused when indexed, before any file is read
    _build_refuses(root, tmp_path, capsys, 'resolves to', 'outside the dataset directory',
                   str(root.resolve()))


@pytest.mark.parametrize('link', ['data/chunk-000/episode_000000.parquet',
                                  f'videos/chunk-000/{CAMERAS[0]}/episode_000000.mp4',
                                  'videos', 'meta/episodes.jsonl', 'meta/info.json'])
def test_a_symlink_out_of_the_dataset_is_refused(tmp_path, capsys, link):
    root = write_v2(tmp_path / 'ds', [2])
    outside = tmp_path / 'outside'
    outside.mkdir()
    target = outside / Path(link).name
    (root / link).rename(target)  # the real file (or folder) now lies outside
    (root / link).symlink_to(target)
    with pytest.raises(LeRobotError, match='outside the dataset directory'):
        LeRobotDataset(root)
    _build_refuses(root, tmp_path, capsys, str(target), 'outside the dataset directory')


def test_symlinks_inside_the_dataset_are_followed(tmp_path):
    root = write_v2(tmp_path / 'ds', [2])
    data = root / 'data' / 'chunk-000' / 'episode_000000.parquet'
    data.rename(root / 'elsewhere.parquet')
    data.symlink_to(Path('..') / '..' / 'elsewhere.parquet')
    _check_episode(LeRobotDataset(root).episode(0), 0, 2)


@pytest.mark.parametrize('writer, values, expected', [
    (write_v2, {'chunks_size': 0}, 'chunks_size must be a whole number >= 1'),
    (write_v2, {'chunks_size': '1000'}, "chunks_size must be a whole number >= 1 (episodes "
                                        "per chunk), got '1000'"),
    (write_v2, {'chunks_size': True}, 'chunks_size must be'),
    (write_v2, {'fps': 'ten'}, "fps must be a positive number of frames per second, got 'ten'"),
    (write_v3, {'fps': 0}, 'fps must be a positive number'),
    (write_v3, {'fps': float('nan')}, 'fps must be a positive number'),
    (write_v2, {'fps': KeyError}, 'fps must be a positive number'),
    (write_v2, {'codebase_version': 2.1}, 'unsupported LeRobot codebase_version 2.1'),
    (write_v2, {'data_path': 7}, 'data_path must be a path template (text), got 7'),
    (write_v3, {'data_path': KeyError}, 'data_path must be a path template'),
    (write_v3, {'video_path': None}, 'video_path must be a path template'),
    (write_v2, {'data_path': 'data/{episode_index.__class__}.parquet'},
     'has the field {episode_index.__class__}'),
    (write_v2, {'data_path': 'data/{episode_index!r}.parquet'}, 'has the field'),
    (write_v2, {'data_path': 'data/{episode_index:999999999d}.parquet'}, 'has the field'),
    (write_v3, {'data_path': 'data/{episode_index:06d}.parquet'},
     'names only {chunk_index}, {file_index}, {video_key}'),
    (write_v2, {'data_path': 'data/{episode_index'}, 'is not a path template'),
    (write_v2, {'features': ['observation.state']}, 'has no features dict'),
])
def test_bad_info_values_are_one_line(tmp_path, capsys, writer, values, expected):
    """chunks_size 0 once divided by zero and fps "ten" raised from float(): tracebacks."""
    root = writer(tmp_path / 'ds', [2])
    _edit_info(root, **values)
    _build_refuses(root, tmp_path, capsys, expected, 'info.json')


def test_bad_camera_info_is_one_line(tmp_path, capsys):
    root = write_v2(tmp_path / 'ds', [2])
    info = json.loads((root / 'meta' / 'info.json').read_text())
    info['features'][CAMERAS[1]]['info'] = 'h264'
    (root / 'meta' / 'info.json').write_text(json.dumps(info))
    _build_refuses(root, tmp_path, capsys, f"features['{CAMERAS[1]}'].info must be")


@pytest.mark.parametrize('row, expected', [
    ({'episode_index': '0', 'length': 2}, "episode_index must be a whole number >= 0, got '0'"),
    ({'episode_index': -1, 'length': 2}, 'episode_index must be a whole number >= 0, got -1'),
    ({'episode_index': 0.5, 'length': 2}, 'episode_index must be a whole number'),
    ({'episode_index': 0, 'length': 'two'}, 'length must be a whole number'),
    ({'episode_index': 0, 'length': 2, 'tasks': 'pick'}, "tasks must be a list of task "
                                                         "texts, got 'pick'"),
])
def test_bad_episode_rows_are_one_line(tmp_path, capsys, row, expected):
    root = write_v2(tmp_path / 'ds', [2])
    (root / 'meta' / 'episodes.jsonl').write_text(json.dumps(row) + '\n')
    _build_refuses(root, tmp_path, capsys, expected, 'episodes.jsonl:1')


def test_an_episode_listed_twice_is_refused(tmp_path, capsys):
    """The second row once replaced the first without a word."""
    root = write_v2(tmp_path / 'ds', [2, 3])
    rows = [{'episode_index': 0, 'length': 2}, {'episode_index': 0, 'length': 3}]
    (root / 'meta' / 'episodes.jsonl').write_text(''.join(json.dumps(r) + '\n' for r in rows))
    _build_refuses(root, tmp_path, capsys, 'episodes.jsonl:2', 'episode 0 is listed twice')


def test_bad_v3_episode_rows_are_one_line(tmp_path, capsys):
    root = write_v3(tmp_path / 'ds', [2])
    file = root / 'meta' / 'episodes' / 'chunk-000' / 'file-000.parquet'
    rows = pq.read_table(file).to_pylist()
    rows[0][f'videos/{CAMERAS[0]}/from_timestamp'] = -1.0
    pq.write_table(pa.Table.from_pylist(rows), file)
    _build_refuses(root, tmp_path, capsys, f'videos/{CAMERAS[0]}/from_timestamp must be a '
                                           'number of seconds >= 0, got -1.0', 'row 0')


def _set_states(root: Path, episode: int, states: list) -> None:
    """Replace one v2 episode's observation.state column (a None row: a null state)."""
    path = root / 'data' / 'chunk-000' / f'episode_{episode:06d}.parquet'
    table = pq.read_table(path)
    column = table.schema.get_field_index('observation.state')
    pq.write_table(table.set_column(column, 'observation.state',
                                    pa.array(states, pa.list_(pa.float64()))), path)


def _build_memory_refused(tmp_path, capsys, states) -> str:
    """build-memory on four episodes, the third's states replaced by ``states``: refused
    with one line (exit 2), nothing written; returns that line."""
    from fidel_ros.tools.cli import main
    root = write_v2(tmp_path / 'ds', [4, 4, 4, 4])
    _set_states(root, 2, states)
    target = tmp_path / 'memory.safetensors'
    code = main(['build-memory', str(root), '-o', str(target), '--alpha', '0.25',
                 '--encoder', 'random-resnet', '--quiet', '--device', 'cpu'])
    err = capsys.readouterr().err
    assert code == 2 and err.count('\n') == 1, err
    assert not target.exists()
    return err


@pytest.mark.parametrize('states, expected', [
    ([None, [2.0, 1.0], [2.0, 2.0], [2.0, 3.0]],
     'ds/episode_000002 has no joint state (first frame'),
    ([[2.0, 0.0], [2.0, 1.0], None, [2.0, 3.0]],
     'ds/episode_000002: frame 2 of 4 has no joint state'),
])
def test_a_demonstration_with_a_null_state_is_refused(tmp_path, capsys, states, expected):
    """A LeRobot state names no joints, so the check for a demonstration without joint
    states among others (made on the joint names) never ran: a null state in one episode
    silently built a memory whose fused statistic had lost its joint channel."""
    err = _build_memory_refused(tmp_path, capsys, states)
    assert expected in err and 'lose its joint channel' in err, err


@pytest.mark.parametrize('states, expected', [
    ([[2.0, 0.0, 9.0], [2.0, 1.0, 9.0], [2.0, 2.0, 9.0], [2.0, 3.0, 9.0]],
     'different numbers of positions (first states; ds/episode_000000, ds/episode_000001, '
     'ds/episode_000003: 2; ds/episode_000002: 3)'),
    ([[2.0, 0.0], [2.0, 1.0], [2.0], [2.0, 3.0]],
     "ds/episode_000002: frame 2: its joint state has 1 positions, the demonstration's "
     'first 2'),
])
def test_a_demonstration_with_states_of_another_length_is_named(tmp_path, capsys, states,
                                                                expected):
    """A state of another length in one row was a traceback (np.stack: all input arrays
    must have the same shape); in a whole episode, 'episode signals must be non-empty
    (N_i, D) arrays with one D', naming no demonstration, after every one was encoded."""
    err = _build_memory_refused(tmp_path, capsys, states)
    assert expected in err, err


def test_datasets_whose_first_cameras_differ_are_refused_without_a_camera_key(
        tmp_path, capsys):
    """Without --camera each dataset gave its own first camera: a dataset without the top
    camera gave its wrist view, and the memory (which says observation.images.top) mixed
    the two cameras' demonstrations without a word."""
    from fidel_ros.tools.cli import main
    first = write_v2(tmp_path / 'a', [4, 4])
    second = write_v2(tmp_path / 'b', [4, 4])
    _edit_info(second, features={key: value for key, value in _features().items()
                                 if key != CAMERAS[0]})
    target = tmp_path / 'memory.safetensors'
    args = ['-o', str(target), '--alpha', '0.25', '--encoder', 'random-resnet', '--quiet',
            '--device', 'cpu']
    code = main(['build-memory', str(first), str(second), *args])
    err = capsys.readouterr().err
    assert code == 2 and err.count('\n') == 1, err
    assert f'{first}: {CAMERAS[0]}; {second}: {CAMERAS[1]}' in err and '--camera' in err, err
    assert not target.exists()
    # one key for both: the wrist camera, which both have
    assert main(['build-memory', str(first), str(second), '--camera', CAMERAS[1], *args]) == 0


@pytest.mark.parametrize('writer', [write_v2, write_v3])
def test_rows_missing_from_the_data_file_are_counted(tmp_path: Path, writer) -> None:
    # meta/episodes lists 5 frames of episode 0; its data file lost frames 1 and 3
    root = writer(tmp_path / 'ds', [5, 3])
    data = sorted((root / 'data').rglob('*.parquet'))[0]  # episode 0's (v2) or the one (v3)
    table = pq.read_table(data)
    keep = [not (row['episode_index'] == 0 and row['frame_index'] in (1, 3))
            for row in table.select(['episode_index', 'frame_index']).to_pylist()]
    pq.write_table(table.filter(pa.array(keep)), data)
    episode = LeRobotDataset(root).episode(0)
    assert [f.index for f in episode] == [0, 2, 4]
    assert episode.skipped == 2 and episode.skipped_frames == [1, 3]
    assert 'no row in' in episode.skip_reasons[0] and '5 frames' in episode.skip_reasons[0]
    other = LeRobotDataset(root).episode(1)
    assert [f.index for f in other] == [0, 1, 2] and other.skipped == 0
