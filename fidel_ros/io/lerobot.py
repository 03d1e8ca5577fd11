"""LeRobot datasets on disk (v2.x and v3.0 layouts) as streamed episodes.

v2.x: ``meta/info.json`` with ``data_path`` / ``video_path`` templates (keys
``episode_chunk``, ``episode_index``, ``video_key``), ``meta/episodes.jsonl``, one parquet
file and one MP4 per camera per episode.
v3.0: ``meta/episodes/chunk-*/file-*.parquet`` rows give, per episode, the data file
(``data/chunk_index``, ``data/file_index``) and, per camera, the video file and the span
``videos/<key>/from_timestamp`` .. ``to_timestamp`` inside it; several episodes share files.

Frames are decoded with PyAV one at a time; ``observation.state`` (or another state key)
gives the joint states. Each parquet row is one frame; its video frame is the one nearest to
``from_timestamp + timestamp``. Rows without a decodable video frame are skipped and counted.

Episodes are named ``<dataset>/episode_000000`` (the dataset directory's name, then
LeRobot's own file stem), so that several datasets can be replayed and labelled together.

A dataset is input, not code: every file it names (its metadata files, the data and video
files its templates give) is resolved, symlinks too, and must lie inside its directory,
and every value of ``meta/info.json`` and of the episode rows the reader uses is checked
(type and range); anything else is a LeRobotError naming the value and the file.
"""

from __future__ import annotations

import io
import json
import math
import re
import string
from collections.abc import Generator, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow.parquet as pq
from PIL import Image as PILImage

from fidel_ros.errors import DataError
from fidel_ros.io.bags import Frame
from fidel_ros.io.storage import image_bytes_storage

STATE_KEY = 'observation.state'


class LeRobotError(DataError, ValueError):
    """A LeRobot dataset is malformed or does not hold what was asked for."""


def parse_episode_selection(text: str | None) -> set[int] | None:
    """'0-9,12' -> {0, ..., 9, 12} (inclusive ranges, as LeRobot's tools take them)."""
    if text is None or not str(text).strip():
        return None
    selected: set[int] = set()
    for item in str(text).split(','):
        item = item.strip()
        match = re.fullmatch(r'(\d+)(?:\s*-\s*(\d+))?', item)
        if match is None:
            raise LeRobotError(f'bad episode selection {item!r} in {text!r}: use indices and '
                               'inclusive ranges, e.g. --episodes 0-9,12')
        first = int(match.group(1))
        last = int(match.group(2)) if match.group(2) is not None else first
        if last < first:
            raise LeRobotError(f'bad episode range {item!r}: {last} < {first}')
        selected.update(range(first, last + 1))
    return selected


@dataclass(frozen=True)
class _EpisodeInfo:
    index: int
    length: int
    tasks: tuple[str, ...]
    data_file: Path
    # camera key -> (video file, offset of the episode in it in seconds)
    videos: dict[str, tuple[Path, float]]


# The fields each layout's path templates may name, and the format an index may take
# ('{episode_index:06d}'); nothing else (no attribute access, no conversions).
TEMPLATE_FIELDS = {'v2': ('episode_chunk', 'episode_index', 'video_key'),
                   'v3': ('chunk_index', 'file_index', 'video_key')}
_INDEX_FORMAT = re.compile(r'(0?[0-9]{1,2})?d?')


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise LeRobotError(f'{path} is missing: not a LeRobot dataset') from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise LeRobotError(f'{path} is not valid JSON: {err}') from None


def _format(template: str, **values: Any) -> str:
    try:
        return template.format(**values)
    except (KeyError, IndexError, ValueError) as err:
        raise LeRobotError(f'cannot fill path template {template!r}: {err}') from None


def _whole(value: Any, what: str, where: str) -> int:
    """``value`` as an index or count (a whole number >= 0), else a LeRobotError."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise LeRobotError(f'{where}: {what} must be a whole number >= 0, got {value!r}')
    return value


def _task_list(value: Any, where: str) -> tuple[str, ...]:
    if value is None:
        return ()
    if not isinstance(value, (list, tuple)) or not all(isinstance(t, str) for t in value):
        raise LeRobotError(f'{where}: tasks must be a list of task texts, got {value!r}')
    return tuple(value)


class LeRobotDataset:
    """Index of a LeRobot dataset directory (metadata only; frames stream on demand)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise LeRobotError(f'{self.root} is not a directory')
        self._real_root = self.root.resolve()
        self._info_path = self._inside('meta/info.json', 'metadata file')
        info = _read_json(self._info_path)
        if not isinstance(info, dict):
            raise LeRobotError(f'{self._info_path} is not a JSON object')
        self.info: dict[str, Any] = info
        version = self.info.get('codebase_version')
        if not isinstance(version, str) or not version.startswith(('v2', 'v3')):
            raise LeRobotError(
                f'{self._info_path}: unsupported LeRobot codebase_version {version!r} '
                '(supported: v2.x, v3.0)')
        self.version = version
        fps = self.info.get('fps')
        if isinstance(fps, bool) or not isinstance(fps, (int, float)) \
                or not math.isfinite(fps) or fps <= 0:
            raise LeRobotError(f'{self._info_path}: fps must be a positive number of frames '
                               f'per second, got {fps!r}')
        self.fps = float(fps)
        features = self.info.get('features')
        if not isinstance(features, dict):
            raise LeRobotError(f'{self._info_path} has no features dict')
        self.features: dict[str, Any] = features
        self.camera_keys = [k for k, v in features.items()
                            if isinstance(v, dict) and v.get('dtype') in ('video', 'image')]
        for key in self.camera_keys:
            info_ = features[key].get('info')
            if info_ is not None and not (isinstance(info_, dict) and all(
                    isinstance(info_.get(f), (str, type(None)))
                    for f in ('video.codec', 'video.pix_fmt'))):
                raise LeRobotError(f'{self._info_path}: features[{key!r}].info must be an '
                                   f'object with text video.codec and video.pix_fmt, got '
                                   f'{info_!r}')
        layout = 'v2' if self.version.startswith('v2') else 'v3'
        self._data_template = self._template('data_path', TEMPLATE_FIELDS[layout])
        has_video = any(features[k]['dtype'] == 'video' for k in self.camera_keys)
        self._video_template = self._template('video_path', TEMPLATE_FIELDS[layout]) \
            if has_video else ''
        if layout == 'v2':
            self._episodes = self._index_v2()
        else:
            self._episodes = self._index_v3()

    def _inside(self, relative: str | Path, what: str) -> Path:
        """``root / relative`` resolved (symlinks too); a LeRobotError unless it lies inside
        the dataset directory (a dataset names its own files, never others)."""
        path = self.root / relative
        try:
            resolved = path.resolve()
        except (OSError, RuntimeError) as err:  # a symlink loop
            raise LeRobotError(f'{self.root}: {what} {path} cannot be resolved: {err}') \
                from None
        if not resolved.is_relative_to(self._real_root):
            raise LeRobotError(
                f'{self.root}: {what} {path} resolves to {resolved}, outside the dataset '
                f'directory {self._real_root}: refused (a dataset may only name files inside '
                'it; copy linked files in, e.g. cp -rL, or fix meta/info.json)')
        return resolved

    def _template(self, key: str, fields: tuple[str, ...]) -> str:
        """info.json's path template ``key``, checked: text naming only ``fields``."""
        template = self.info.get(key)
        where = f'{self._info_path}: {key}'
        if not isinstance(template, str) or not template.strip():
            raise LeRobotError(f'{where} must be a path template (text), got {template!r}')
        try:
            parts = list(string.Formatter().parse(template))
        except ValueError as err:
            raise LeRobotError(f'{where} {template!r} is not a path template: {err}') \
                from None
        for _, name, spec, conversion in parts:
            if name is None:
                continue
            allowed = '' if name == 'video_key' else _INDEX_FORMAT
            if name not in fields or conversion or not re.fullmatch(allowed, spec or ''):
                raise LeRobotError(
                    f'{where} {template!r} has the field {{{name}'
                    f'{"!" + conversion if conversion else ""}{":" + spec if spec else ""}}}; '
                    f'a template names only {", ".join("{" + f + "}" for f in fields)} '
                    '(indices with a width, e.g. {episode_index:06d})')
        return template

    @property
    def name(self) -> str:
        """The dataset's name in episode names: its directory's name."""
        return self.root.resolve().name

    def tasks(self) -> list[str]:
        """Task texts of the dataset's episodes, most frequent first (ties by first seen)."""
        counts: dict[str, int] = {}
        for index in self.episode_indices:
            for task in self._episodes[index].tasks:
                counts[task] = counts.get(task, 0) + 1
        if not counts:
            counts = {t: 1 for t in self._tasks_table()}
        return sorted(counts, key=lambda t: -counts[t])

    def episode_tasks(self, index: int) -> tuple[str, ...]:
        """Task texts of episode ``index``; the dataset's first task when it names none."""
        return self._episodes[index].tasks or tuple(self.tasks()[:1])

    def _tasks_table(self) -> list[str]:
        """meta/tasks.jsonl (v2) or meta/tasks.parquet (v3), in task_index order."""
        meta = self.root / 'meta'
        jsonl = self._inside('meta/tasks.jsonl', 'tasks table')
        table_file = self._inside('meta/tasks.parquet', 'tasks table')
        rows: list[tuple[int, str]] = []
        try:
            if jsonl.is_file():
                for line in jsonl.read_text().splitlines():
                    if line.strip():
                        row = json.loads(line)
                        rows.append((int(row.get('task_index', len(rows))), str(row['task'])))
            elif table_file.is_file():
                # LeRobot v3 writes the task text as the (pandas) index of the table
                table = pq.read_table(table_file).to_pylist()
                for n, row in enumerate(table):
                    text = row.get('task', row.get('__index_level_0__'))
                    if text is not None:
                        rows.append((int(row.get('task_index', n)), str(text)))
        except Exception as err:  # noqa: BLE001 - json and pyarrow raise several types
            raise LeRobotError(f'{meta}: cannot read the tasks table: {err}') from None
        return [text for _, text in sorted(rows)]

    def camera_storage(self, camera_key: str | None = None) -> dict[str, Any]:
        """How a camera's frames are stored: video (codec, pixel format) or images (format)."""
        key = self._camera(camera_key)
        feature = self.features[key]
        if feature['dtype'] == 'image':
            for index in self.episode_indices[:1]:
                row = next(iter(self.episode(index, key)._rows()), None)
                value = row.get(key) if row else None
                data = value.get('bytes') if isinstance(value, dict) else value
                if data:
                    return image_bytes_storage(bytes(data))
            return {'kind': 'image'}
        info = feature.get('info') or {}
        codec = info.get('video.codec')
        storage: dict[str, Any] = {'kind': 'video', 'codec': codec,
                                   'pix_fmt': info.get('video.pix_fmt')}
        if not codec:
            for index in self.episode_indices[:1]:
                file = self._episodes[index].videos.get(key, (None, 0.0))[0]
                if file is not None and file.is_file():
                    try:
                        with av.open(str(file)) as container:
                            stream = container.streams.video[0]
                            storage.update(codec=stream.codec_context.name,
                                           pix_fmt=stream.codec_context.pix_fmt)
                    except av.FFmpegError:
                        pass
        return storage

    @property
    def episode_indices(self) -> list[int]:
        return sorted(self._episodes)

    def _camera(self, camera_key: str | None) -> str:
        if camera_key is None:
            videos = [k for k in self.camera_keys if self.features[k]['dtype'] == 'video']
            if not (videos or self.camera_keys):
                raise LeRobotError(f'{self.root}: the dataset has no video or image feature')
            return (videos or self.camera_keys)[0]
        if camera_key not in self.camera_keys:
            raise LeRobotError(
                f'{self.root}: no camera {camera_key!r}; cameras are: '
                f'{", ".join(self.camera_keys) or "none"}')
        return camera_key

    def _video_keys(self) -> list[str]:
        return [k for k in self.camera_keys if self.features[k]['dtype'] == 'video']

    def _add(self, episodes: dict[int, _EpisodeInfo], episode: _EpisodeInfo,
             where: str) -> None:
        if episode.index in episodes:
            raise LeRobotError(f'{where}: episode {episode.index} is listed twice')
        episodes[episode.index] = episode

    def _index_v2(self) -> dict[int, _EpisodeInfo]:
        path = self._inside('meta/episodes.jsonl', 'episode table')
        chunks_size = self.info.get('chunks_size', 1000)
        if isinstance(chunks_size, bool) or not isinstance(chunks_size, int) \
                or chunks_size < 1:
            raise LeRobotError(f'{self._info_path}: chunks_size must be a whole number >= 1 '
                               f'(episodes per chunk), got {chunks_size!r}')
        episodes: dict[int, _EpisodeInfo] = {}
        try:
            lines = path.read_text().splitlines()
        except FileNotFoundError:
            raise LeRobotError(f'{path} is missing (LeRobot {self.version} layout)') from None
        for number, line in enumerate(lines, start=1):
            if not line.strip():
                continue
            where = f'{path}:{number}'
            try:
                row = json.loads(line)
                index = _whole(row['episode_index'], 'episode_index', where)
                length = _whole(row['length'], 'length', where)
            except (json.JSONDecodeError, KeyError, TypeError) as err:
                raise LeRobotError(f'{where}: bad episode line ({err})') from None
            chunk = index // chunks_size
            data = _format(self._data_template, episode_chunk=chunk, episode_index=index)
            data_file = self._inside(data, f'data file of episode {index}')
            videos = {}
            for key in self._video_keys():
                video = _format(self._video_template, episode_chunk=chunk, episode_index=index,
                                video_key=key)
                videos[key] = (self._inside(video, f'video of episode {index}'), 0.0)
            tasks = _task_list(row.get('tasks'), where)
            self._add(episodes, _EpisodeInfo(index, length, tasks, data_file, videos), where)
        return episodes

    def _index_v3(self) -> dict[int, _EpisodeInfo]:
        files = [self._inside(file.relative_to(self.root), 'episode table') for file in
                 sorted((self.root / 'meta' / 'episodes').glob('chunk-*/file-*.parquet'))]
        if not files:
            raise LeRobotError(
                f'{self.root}/meta/episodes/chunk-*/file-*.parquet is missing '
                f'(LeRobot {self.version} layout)')
        episodes: dict[int, _EpisodeInfo] = {}
        for file in files:
            try:
                table = pq.read_table(file).to_pylist()
            except Exception as err:  # noqa: BLE001 - pyarrow raises several types
                raise LeRobotError(f'cannot read {file}: {err}') from None
            for number, row in enumerate(table):
                where = f'{file}, row {number}'
                try:
                    index = _whole(row['episode_index'], 'episode_index', where)
                    data_file = self._inside(_format(
                        self._data_template,
                        chunk_index=_whole(row['data/chunk_index'], 'data/chunk_index', where),
                        file_index=_whole(row['data/file_index'], 'data/file_index', where)),
                        f'data file of episode {index}')
                    videos = {}
                    for key in self._video_keys():
                        field = f'videos/{key}/'
                        rel = _format(self._video_template, video_key=key, chunk_index=_whole(
                            row[field + 'chunk_index'], field + 'chunk_index', where),
                            file_index=_whole(row[field + 'file_index'],
                                              field + 'file_index', where))
                        offset = row[field + 'from_timestamp']
                        if isinstance(offset, bool) or not isinstance(offset, (int, float)) \
                                or not math.isfinite(offset) or offset < 0:
                            raise LeRobotError(f'{where}: {field}from_timestamp must be a '
                                               f'number of seconds >= 0, got {offset!r}')
                        videos[key] = (self._inside(rel, f'video of episode {index}'),
                                       float(offset))
                    length = _whole(row['length'], 'length', where)
                except KeyError as err:
                    raise LeRobotError(f'{where}: episode row lacks field {err}') from None
                tasks = _task_list(row.get('tasks'), where)
                self._add(episodes, _EpisodeInfo(index, length, tasks, data_file, videos),
                          where)
        return episodes

    def select(self, episodes: set[int] | None = None) -> list[int]:
        """The episode indices of the dataset (or the selected ones, each of which must
        exist), in index order."""
        if episodes is not None:
            missing = sorted(episodes - set(self._episodes))
            if missing:
                raise LeRobotError(
                    f'{self.root}: no episode(s) {_ranges(missing)}; the dataset holds '
                    f'{_ranges(self.episode_indices)}')
        return [i for i in self.episode_indices if episodes is None or i in episodes]

    def episode(self, index: int, camera: str | None = None,
                state_key: str = STATE_KEY) -> 'LeRobotEpisode':
        """Open one episode; ``camera`` (a feature key) defaults to the first video."""
        if index not in self._episodes:
            raise LeRobotError(f'{self.root}: no episode {index}; episodes are '
                               f'{_ranges(self.episode_indices)}')
        if state_key != STATE_KEY and state_key not in self.features:
            numeric = [k for k, v in self.features.items() if isinstance(v, dict)
                       and v.get('dtype') in ('float32', 'float64')]
            raise LeRobotError(f'{self.root}: no state key {state_key!r}; numeric features '
                               f'are: {", ".join(numeric) or "none"}')
        return LeRobotEpisode(self, self._episodes[index], self._camera(camera), state_key)


def _ranges(indices: list[int]) -> str:
    """[0, 1, 2, 5] -> '0-2,5'."""
    runs: list[list[int]] = []
    for i in sorted(indices):
        if runs and runs[-1][1] == i - 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return ','.join(str(a) if a == b else f'{a}-{b}' for a, b in runs) or 'none'


def episode_name_for(index: int, dataset: str | None = None) -> str:
    """Name of a LeRobot episode in results and labels: ``<dataset>/episode_000000``."""
    stem = f'episode_{index:06d}'
    return f'{dataset}/{stem}' if dataset else stem


def _decode_frame(frame: Any) -> np.ndarray:
    return frame.to_ndarray(format='rgb24')


class LeRobotEpisode:
    """One LeRobot episode, iterated as ``Frame`` objects (same interface as bags.Episode)."""

    def __init__(self, dataset: LeRobotDataset, info: _EpisodeInfo, camera_key: str,
                 state_key: str = STATE_KEY) -> None:
        self.dataset = dataset
        self.info = info
        self.camera_key = camera_key
        self.state_key = state_key
        self.name = episode_name_for(info.index, dataset.name)
        self.path = dataset.root
        self.task = info.tasks[0] if info.tasks else ''
        self.skipped = 0
        self.skip_reasons: list[str] = []
        self.skipped_frames: list[int] = []
        self.has_joints = state_key in dataset.features

    @property
    def storage(self) -> dict[str, Any]:
        """How this episode's camera frames are stored (see LeRobotDataset.camera_storage)."""
        return self.dataset.camera_storage(self.camera_key)

    def __len__(self) -> int:
        return self.info.length

    def __repr__(self) -> str:
        return f'LeRobotEpisode({self.name!r}, {len(self)} frames, camera={self.camera_key!r})'

    def _rows(self) -> Iterator[dict[str, Any]]:
        """Parquet rows of this episode, streamed in batches."""
        file = self.info.data_file
        if not file.is_file():
            raise LeRobotError(f'data file {file} of episode {self.info.index} is missing')
        columns = ['episode_index', 'frame_index', 'timestamp']
        if self.has_joints:
            columns.append(self.state_key)
        if self.dataset.features[self.camera_key]['dtype'] == 'image':
            columns.append(self.camera_key)
        try:
            parquet = pq.ParquetFile(file)
            for batch in parquet.iter_batches(batch_size=256, columns=columns):
                for row in batch.to_pylist():
                    if int(row['episode_index']) == self.info.index:
                        yield row
        except LeRobotError:
            raise
        except Exception as err:  # noqa: BLE001 - pyarrow raises several types
            raise LeRobotError(f'cannot read {file}: {err}') from None

    def _video_frames(self) -> Generator[tuple[float, np.ndarray], None, None]:
        """(time relative to the episode start, rgb) of the episode's video frames."""
        file, offset = self.info.videos[self.camera_key]
        if not file.is_file():
            raise LeRobotError(f'video {file} of episode {self.info.index} is missing')
        half = 0.5 / self.dataset.fps
        try:
            with av.open(str(file)) as container:
                stream = container.streams.video[0]
                if offset > 0 and stream.time_base is not None:
                    container.seek(int(offset / stream.time_base), stream=stream,
                                   backward=True, any_frame=False)
                for frame in container.decode(stream):
                    if frame.time is None:
                        continue
                    t = float(frame.time) - offset
                    if t < -half:
                        continue
                    yield t, _decode_frame(frame)
        except av.FFmpegError as err:
            raise LeRobotError(f'cannot decode video {file}: {err}') from None

    def __iter__(self) -> Iterator[Frame]:
        self.skipped = 0
        self.skip_reasons = []
        self.skipped_frames = []
        image_feature = self.dataset.features[self.camera_key]['dtype'] == 'image'
        video = None if image_feature else self._video_frames()
        try:
            yield from self._frames(video, image_feature)
        finally:
            if video is not None:
                video.close()

    def _frames(self, video: Generator[tuple[float, np.ndarray], None, None] | None,
                image_feature: bool) -> Iterator[Frame]:
        half = 0.5 / self.dataset.fps
        current: tuple[float, np.ndarray] | None = None
        seen: set[int] = set()
        for row in self._rows():
            index = int(row['frame_index'])
            seen.add(index)
            ts = float(row['timestamp'])
            joints = None
            if self.has_joints and row.get(self.state_key) is not None:
                joints = np.asarray(row[self.state_key], dtype=np.float64).reshape(-1)
            if image_feature:
                rgb = self._image_from_row(row, index)
                if rgb is None:
                    continue
            else:
                assert video is not None
                while current is None or current[0] < ts - half:
                    current = next(video, None)
                    if current is None:
                        break
                if current is None or abs(current[0] - ts) > half:
                    self._skip(index, f'no video frame at t={ts:.3f}s in '
                                      f'{self.info.videos[self.camera_key][0].name}')
                    continue
                rgb = current[1]
            # The frame size is judged by whoever consumes the frame (the memory's
            # expected input), one frame at a time: not locked to the first frame here.
            # LeRobot stores float32 seconds: keep microseconds, drop the float noise below
            yield Frame(index, int(round(ts * 1e6)) * 1000, rgb, joints, self.camera_key)
        # Frames the episode's metadata lists that its data file lacks (a truncated or
        # mislabelled parquet) are counted, not silently absent.
        for index in range(self.info.length):
            if index not in seen:
                self._skip(index, f'listed (the episode has {self.info.length} frames in '
                                  f'meta/episodes) but no row in {self.info.data_file.name}')

    def _image_from_row(self, row: dict[str, Any], index: int) -> np.ndarray | None:
        value = row.get(self.camera_key)
        data = value.get('bytes') if isinstance(value, dict) else value
        if not data:
            self._skip(index, f'no image bytes in column {self.camera_key!r}')
            return None
        try:
            with PILImage.open(io.BytesIO(data)) as img:
                return np.asarray(img.convert('RGB'), dtype=np.uint8)
        except (OSError, ValueError) as err:
            self._skip(index, f'cannot decode image: {err}')
            return None

    def _skip(self, index: int, reason: str) -> None:
        self.skipped += 1
        self.skipped_frames.append(index)
        self.skip_reasons.append(f'frame {index}: {reason}')
