"""Per-frame results of a replay: ``scores.csv`` (one row per scored image frame).

The first columns are the stable interface other tools parse; the extra columns after
them may grow. A memory of several cameras adds each camera's columns at the end
(``<camera>/transport_cost`` and the others of CAMERA_COLUMNS, in the memory's camera
order); the single columns of the same names are then the first camera's, and ``channel``
names a camera's channel with its camera (``wrist/visual``). Booleans are written 0/1,
missing values as an empty field. Of the rule columns (``anomaly_<rule>``, raw decisions
before debouncing) only the active rule's is filled unless the replay compared the rules
(``fidel replay --compare-rules``): the others are empty, not 0.

Nothing is half-written under a final name: a CSV is written as ``<name>.partial`` and
renamed when it is complete, and a replay output folder holds ``manifest.json`` saying
which episodes are complete (``fidel evaluate`` refuses the others). One replay at a time
writes a folder: it holds ``OutputLock`` (an OS lock on ``OUT/.fidel-replay.lock``) while
it runs.
"""

from __future__ import annotations

import csv
import fcntl
import json
import math
import os
import shutil
import socket
import threading
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any, TextIO

import numpy as np

from fidel_ros.errors import DataError

BASE_COLUMNS: tuple[str, ...] = (
    'episode', 'frame', 'stamp_ns', 'score', 'memory_step', 'progress', 'threshold',
    'patch_fraction', 'anomaly_cp_time', 'anomaly_cp_space', 'anomaly_gaussian', 'anomaly',
    'failure',
)
EXTRA_COLUMNS: tuple[str, ...] = (
    'anomaly_global_quantile', 'transport_cost_mean', 'joint_score', 'vlm_verdict',
    'vlm_explanation', 'latency_ms', 'anomaly_cp_fused', 'transport_cost', 'rule',
    'phase_spread', 'regress', 'vlm_difference', 'place_score', 'channel',
)
RESULT_COLUMNS: tuple[str, ...] = BASE_COLUMNS + EXTRA_COLUMNS
# Each camera's own columns in a memory of several, as ``<camera>/<column>``.
CAMERA_COLUMNS: tuple[str, ...] = ('transport_cost', 'transport_cost_mean', 'place_score',
                                   'patch_fraction')
RULE_COLUMNS: tuple[str, ...] = (
    'anomaly_cp_time', 'anomaly_cp_space', 'anomaly_cp_fused', 'anomaly_gaussian',
    'anomaly_global_quantile', 'anomaly',
)
# The rules' raw flags: empty for the rules a replay did not decide.
COMPARED_COLUMNS = frozenset(RULE_COLUMNS) - {'anomaly'}
_INT_COLUMNS = frozenset({'frame', 'stamp_ns', 'memory_step'})
_BOOL_COLUMNS = frozenset(RULE_COLUMNS + ('failure',))
_TEXT_COLUMNS = frozenset({'episode', 'vlm_verdict', 'vlm_explanation', 'rule',
                           'vlm_difference', 'channel'})
SCORES_FILE = 'scores.csv'
MANIFEST_FILE = 'manifest.json'
MANIFEST_FORMAT = 'fidel-replay'
PARTIAL_SUFFIX = '.partial'
LOCK_FILE = '.fidel-replay.lock'
EVALUATION_FILE = 'evaluation.json'  # fidel evaluate's report, beside the results
# What a replay output folder holds besides the episodes' folders (hidden names are its
# staging folders and temporary files: .<episode>.partial, .scores.csv.tmp, ...)
OUTPUT_FILES = (SCORES_FILE, MANIFEST_FILE, EVALUATION_FILE, LOCK_FILE)


class ResultsError(DataError, ValueError):
    """A results CSV is malformed or missing."""


class OutputLockedError(ResultsError):
    """Another process holds the lock on a replay output folder."""


def _format(column: str, value: Any) -> str:
    if value is None:
        return ''
    if column in _BOOL_COLUMNS:
        return '1' if bool(value) else '0'
    if column in _INT_COLUMNS:
        return str(int(value))
    if column in _TEXT_COLUMNS:
        return str(value)
    number = float(value)
    return '' if math.isnan(number) else repr(number)


def camera_columns(cameras: Iterable[str]) -> tuple[str, ...]:
    """The columns of each camera of a memory of several (empty for none)."""
    return tuple(f'{camera}/{column}' for camera in cameras for column in CAMERA_COLUMNS)


def _is_camera_column(column: str) -> bool:
    return '/' in column and column.rsplit('/', 1)[1] in CAMERA_COLUMNS


class ResultWriter:
    """Write result rows to a CSV file; use as a context manager.

    ``write(row)`` takes a mapping or an object with the columns as attributes; the base
    columns are required (but for the rules' raw flags, empty for a rule not decided),
    extras may be absent (written empty), other keys are ignored. ``cameras`` (a memory of
    several cameras) adds each camera's columns (``camera_columns``).
    Rows go to ``<path>.partial``; ``close()`` (and leaving the ``with`` block normally)
    renames it to ``path``. Leaving on an exception (an interrupt) flushes and closes the
    partial file but keeps it under its ``.partial`` name.

    The partial file never exists without its header: the header is written, flushed and
    synced into a hidden temporary file (``.<path>.partial.tmp``) that is then renamed to
    ``<path>.partial``, and the rows follow through the same handle. A signal that lands
    while the writer is being made leaves at most that temporary file, never an empty or
    headerless partial.
    """

    def __init__(self, path: str | Path, cameras: Iterable[str] = ()) -> None:
        self.path = Path(path)
        self.columns = RESULT_COLUMNS + camera_columns(cameras)
        self.partial_path = self.path.with_name(self.path.name + PARTIAL_SUFFIX)
        self.rows = 0
        self._handle: TextIO | None = None
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.partial_path.with_name(f'.{self.partial_path.name}.tmp')
        handle = tmp.open('w', newline='')
        try:
            writer = csv.writer(handle)
            writer.writerow(self.columns)
            handle.flush()
            os.fsync(handle.fileno())
            os.replace(tmp, self.partial_path)
        except BaseException:
            handle.close()
            tmp.unlink(missing_ok=True)
            raise
        self._writer = writer
        self._handle = handle

    def write(self, row: Mapping[str, Any] | Any) -> None:
        if self._handle is None:
            raise ResultsError(f'{self.path} is closed')

        def get(column: str) -> Any:
            if isinstance(row, Mapping):
                return row.get(column)
            return getattr(row, column, None)
        values = []
        for column in self.columns:
            value = get(column)
            if value is None and column in BASE_COLUMNS and column not in COMPARED_COLUMNS:
                raise ResultsError(f'result row {self.rows} has no value for {column!r}')
            values.append(_format(column, value))
        self._writer.writerow(values)
        self.rows += 1

    def flush(self) -> None:
        if self._handle is not None:
            self._handle.flush()

    def close(self, complete: bool = True) -> None:
        """Close; when `complete`, the file takes its final name (atomically)."""
        if self._handle is None:
            return
        handle, self._handle = self._handle, None
        handle.flush()
        if complete:
            os.fsync(handle.fileno())
        handle.close()
        if complete:
            os.replace(self.partial_path, self.path)

    def __enter__(self) -> 'ResultWriter':
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close(complete=exc_type is None)


def write_json_atomic(path: str | Path, data: Any) -> None:
    """Write JSON to `path` through a temporary file and a rename."""
    path = Path(path)
    tmp = path.with_name(f'.{path.name}.tmp')
    with tmp.open('w') as handle:
        json.dump(data, handle, indent=1)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


class OutputLock:
    """The one writer of a replay output folder: ``fcntl.flock`` on ``OUT/LOCK_FILE``.

    ``acquire()`` creates OUT when missing and takes the lock without waiting: when another
    process holds it, ``OutputLockedError`` names that holder (pid, host, start time, as it
    wrote them into the file). The kernel drops the lock when its holder exits, however it
    exits, so a crashed run never leaves a stale lock; the file it leaves is taken over.
    The descriptor is close-on-exec, so processes a holder spawns (``--jobs``) neither hold
    nor release it. The thread that holds it may take it again (the CLI takes it before it
    imports the replay, which takes it too); the outermost ``release()`` removes the file
    (and OUT, if this lock created it and it is still empty). A context manager.
    """

    _held: dict[str, tuple[int, int]] = {}  # real path -> (holding thread, depth)
    _held_lock = threading.Lock()

    def __init__(self, out_dir: str | Path, command: str = 'fidel replay') -> None:
        self.out_dir = Path(out_dir)
        self.path = self.out_dir / LOCK_FILE
        self.command = command
        self._fd: int | None = None
        self._created_dir = False
        self._nested = False

    def acquire(self) -> 'OutputLock':
        key = os.path.realpath(self.out_dir)
        with OutputLock._held_lock:
            held = OutputLock._held.get(key)
            if held is not None and held[0] == threading.get_ident():
                OutputLock._held[key] = (held[0], held[1] + 1)
                self._nested = True
                return self
            if held is not None:
                raise OutputLockedError(f'{self.out_dir} is being written by another thread '
                                        'of this process: wait for it or write elsewhere')
            self._take()
            OutputLock._held[key] = (threading.get_ident(), 1)
        return self

    def _take(self) -> None:
        if self.out_dir.exists() and not self.out_dir.is_dir():
            raise ResultsError(f'output {self.out_dir} is a file, not a folder: give -o a '
                               'folder (new or a previous replay\'s)')
        self._created_dir = not self.out_dir.exists()
        self.out_dir.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = self._holder(fd)
                os.close(fd)
                self._remove_created_dir()
                raise OutputLockedError(
                    f'{self.out_dir} is being written by another {holder}: wait for it to '
                    'finish or write elsewhere (-o)') from None
            except BaseException:
                os.close(fd)
                raise
            # A holder that released the lock removed the file it locked; a lock on a
            # removed file locks nothing: take the one now at the path.
            try:
                current = os.path.samestat(os.fstat(fd), os.stat(self.path))
            except FileNotFoundError:
                current = False
            if current:
                break
            os.close(fd)
        self._fd = fd
        mine = {'command': self.command, 'pid': os.getpid(), 'host': socket.gethostname(),
                'started': time.strftime('%Y-%m-%dT%H:%M:%S%z')}
        data = (json.dumps(mine) + '\n').encode()
        os.ftruncate(fd, 0)
        os.pwrite(fd, data, 0)
        os.fsync(fd)

    @staticmethod
    def _holder(fd: int) -> str:
        """Who holds the lock on ``fd``'s file, from what it wrote there (it writes right
        after taking the lock: wait a moment for it)."""
        text = ''
        for _ in range(20):
            text = os.pread(fd, 4096, 0).decode(errors='replace').strip()
            if text:
                break
            time.sleep(0.05)
        try:
            holder = json.loads(text)
            return (f'{holder.get("command", "process")} (pid {holder["pid"]} on '
                    f'{holder["host"]}, started {holder["started"]})')
        except (ValueError, KeyError, TypeError, AttributeError):
            return 'process (it did not say who it is)'

    def _remove_created_dir(self) -> None:
        if self._created_dir:
            try:
                self.out_dir.rmdir()
            except OSError:
                pass  # not empty: something else was written there

    def release(self) -> None:
        key = os.path.realpath(self.out_dir)
        with OutputLock._held_lock:
            if self._nested:
                self._nested = False
                thread, depth = OutputLock._held[key]
                OutputLock._held[key] = (thread, depth - 1)
                return
            if self._fd is None:
                return
            OutputLock._held.pop(key, None)
            self._drop()

    def _drop(self) -> None:
        fd, self._fd = self._fd, None
        assert fd is not None, 'only a held lock is dropped'
        try:
            self.path.unlink()  # while still held: a waiting opener retries on the new file
        except FileNotFoundError:
            pass
        finally:
            os.close(fd)
        self._remove_created_dir()

    def __enter__(self) -> 'OutputLock':
        return self.acquire()

    def __exit__(self, *exc: Any) -> None:
        self.release()


def check_episode_names(sources: Mapping[str, Any]) -> None:
    """Refuse, before any work, episode names whose folder OUT/<name> would be one of the
    output folder's own files or another episode's folder.

    ``sources`` maps each episode name to where it comes from (named in the message). A
    name (each part of a LeRobot ``<dataset>/episode_000000``) may not be one of
    OUTPUT_FILES, nor hidden (a staging folder or temporary file has a leading dot, and
    `fidel evaluate` skips hidden folders), nor the folder of another episode (a bag
    named like a LeRobot dataset beside it).
    """
    fix = 'rename the recording (its directory or file) or the dataset directory'
    names = set(sources)
    for name, source in sources.items():
        parts = name.split('/')
        problem = None
        if parts[0].casefold() in {f.casefold() for f in OUTPUT_FILES}:
            problem = f'is also the name of the output file OUT/{parts[0]}'
        elif any(part in ('', '.', '..') or part.startswith('.') for part in parts):
            problem = ("is hidden or not a folder name (OUT/<episode> would be a hidden "
                       "staging name, or outside OUT)")
        else:
            inner = next((other for other in sorted(names)
                          if other.startswith(f'{name}/')), None)
            if inner is not None:
                problem = (f'is also the folder of episode {inner!r}: writing one would '
                           'replace the other')
        if problem is not None:
            raise ResultsError(f'episode name {name!r} (from {source}) {problem}; {fix}; '
                               'nothing was replayed')


def check_output_overlap(out_dir: str | Path, sources: Mapping[str, Any],
                         inputs: Iterable[str | Path | None] = ()) -> None:
    """Refuse, before any work, an OUT whose episode folder OUT/<name> is, or holds, one of
    the recordings (or another input file: the memory, the labels): publishing the
    episode replaces that folder whole, which would delete the input (`-o` the folder of
    the bags replayed).

    ``sources`` maps each episode name to its recording's path.
    """
    out = Path(os.path.realpath(out_dir))
    named = [(f'recording of episode {name!r}', path) for name, path in sources.items()]
    named += [('input', path) for path in inputs if path]
    for name in sources:
        final = out / name
        for what, path in named:
            real = Path(os.path.realpath(path))
            if real == final or final in real.parents:
                raise ResultsError(
                    f'output {final} of episode {name!r} would replace the {what} {path}; '
                    'give -o a folder of its own (not the one holding the recordings); '
                    'nothing was replayed')


def staging_dir(out_dir: Path, name: str) -> Path:
    """Where an episode is written until it is complete: a hidden sibling of its final
    folder (names of LeRobot episodes hold their dataset: OUT/<dataset>/.<episode>.partial)."""
    final = out_dir / name
    return final.parent / f'.{final.name}.partial'


def publish_episode(staging: Path, final: Path) -> None:
    """Move a complete episode folder to its final name, replacing an older one whole."""
    old = final.with_name(f'.{final.name}.old')
    if old.exists():
        shutil.rmtree(old)
    if final.exists():
        os.replace(final, old)
    final.parent.mkdir(parents=True, exist_ok=True)
    os.replace(staging, final)
    if old.exists():
        shutil.rmtree(old)


def read_manifest(out_dir: str | Path) -> dict | None:
    """The replay manifest of an output folder, or None when it has none."""
    path = Path(out_dir) / MANIFEST_FILE
    if not path.is_file():
        return None
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ResultsError(f'{path} is unreadable ({exc}); rerun fidel replay') from None
    if not isinstance(manifest, dict) or manifest.get('format') != MANIFEST_FORMAT or \
            not isinstance(manifest.get('episodes'), dict):
        raise ResultsError(f'{path} is not a fidel replay manifest; rerun fidel replay')
    for name, entry in manifest['episodes'].items():
        if not isinstance(entry, dict):  # every reader does entry.get(...)
            shown = repr(entry) if len(repr(entry)) <= 40 else repr(entry)[:37] + '...'
            raise ResultsError(f'{path}: the entry of episode {name!r} is {shown}, not an '
                               'object with its status; rerun fidel replay')
    return manifest


def incomplete_episodes(manifest: Mapping[str, Any]) -> dict[str, str]:
    """Episode name -> status, for the episodes of a manifest that are not complete."""
    return {name: str(entry.get('status')) for name, entry in manifest['episodes'].items()
            if entry.get('status') != 'complete'}


def _parse(column: str, text: str, path: Path, line: int) -> Any:
    text = text.strip()
    if column in _TEXT_COLUMNS:
        return text
    if text == '':
        return np.nan
    try:
        if column in _INT_COLUMNS or column in _BOOL_COLUMNS:
            return int(text)
        return float(text)
    except ValueError:
        raise ResultsError(f'{path}:{line}: column {column!r} holds {text!r}, '
                           'not a number') from None


def results_files(path: str | Path, episodes: Iterable[str] | None = None) -> list[Path]:
    """The scores CSV(s) behind a replay output folder or a CSV path.

    A folder gives ``OUT/scores.csv`` if present, else every ``OUT/*/scores.csv`` and
    ``OUT/*/*/scores.csv``; `episodes` restricts a folder to those episodes' own files.
    """
    path = Path(path)
    if path.is_file():
        return [path]
    if episodes is not None and path.is_dir():
        return [path / name / SCORES_FILE for name in sorted(episodes)
                if (path / name / SCORES_FILE).is_file()]
    if not path.is_dir():
        raise FileNotFoundError(f'results {path} do not exist: give the output folder of '
                                'fidel replay or a scores.csv')
    if (path / SCORES_FILE).is_file():
        return [path / SCORES_FILE]
    # LeRobot episodes sit one level deeper: OUT/<dataset>/episode_000000/scores.csv;
    # hidden folders are a replay's staging area (.<episode>.partial), never results
    files = sorted(f for f in [*path.glob(f'*/{SCORES_FILE}'), *path.glob(f'*/*/{SCORES_FILE}')]
                   if not any(part.startswith('.') for part in f.relative_to(path).parts))
    if not files:
        raise FileNotFoundError(f'no {SCORES_FILE} in {path} or its subfolders; run '
                                'fidel replay -o that folder first')
    return files


def read_results(path: str | Path, episodes: Iterable[str] | None = None
                 ) -> dict[str, np.ndarray]:
    """Read results as columns: name -> array (text columns as object arrays).

    Integer and 0/1 columns become int64 arrays, other numbers float64 (NaN where empty);
    columns beyond the known ones are kept as text.
    """
    columns: dict[str, list[Any]] = {}
    for file in results_files(path, episodes):
        with file.open(newline='') as handle:
            reader = csv.DictReader(handle)
            header = list(reader.fieldnames or [])
            missing = [c for c in BASE_COLUMNS if c not in header]
            if missing:
                raise ResultsError(f'{file}: missing column(s) {", ".join(missing)}; is it a '
                                   'scores.csv written by fidel replay?')
            if columns and set(header) != set(columns):
                raise ResultsError(f'{file}: columns differ from those of the other files')
            for name in header:
                columns.setdefault(name, [])
            for row in reader:
                if None in row or None in row.values():
                    count = len(header) + len(row.get(None) or ()) - sum(
                        v is None for v in row.values())
                    raise ResultsError(
                        f'{file}:{reader.line_num}: {count} fields where the header has '
                        f'{len(header)}: the file is cut short or malformed; rerun fidel '
                        'replay')
                for name in header:
                    value = row.get(name) or ''
                    known = name in RESULT_COLUMNS or _is_camera_column(name)
                    columns[name].append(
                        _parse(name, value, file, reader.line_num) if known else value)
    out: dict[str, np.ndarray] = {}
    for name, values in columns.items():
        if _is_camera_column(name):
            out[name] = np.array(values, dtype=np.float64)
        elif name in _TEXT_COLUMNS or name not in RESULT_COLUMNS:
            out[name] = np.array(values, dtype=object)
        elif (name in _INT_COLUMNS or name in _BOOL_COLUMNS) and not any(
                isinstance(v, float) for v in values):
            out[name] = np.array(values, dtype=np.int64)
        else:
            out[name] = np.array(values, dtype=np.float64)
    return out


def result_row(episode: str, frame: int, result: Any, failure: bool, verdict: Any,
               channel: str) -> dict[str, Any]:
    """One row of scores.csv (RESULT_COLUMNS): a FrameResult by the names of the
    AnomalyScore fields it shares with the message (score_fields), with the episode and
    frame, the failure latch, the VLM's verdict on this frame (or None) and the crossing
    channel; with several cameras each camera's columns (``camera_columns``)."""
    cameras = getattr(result, 'cameras', ())
    own = {f'{part.camera}/{column}': value for part in cameras if len(cameras) > 1
           for column, value in (('transport_cost', part.transport_cost),
                                 ('transport_cost_mean', part.mean),
                                 ('place_score', part.place_score),
                                 ('patch_fraction', part.patch_fraction))}
    return {
        **own,
        'episode': episode, 'frame': frame, 'stamp_ns': result.stamp_ns,
        'score': result.score, 'memory_step': result.memory_step, 'progress': result.progress,
        'threshold': result.threshold, 'patch_fraction': result.patch_fraction,
        'anomaly_cp_time': result.anomaly_cp_time, 'anomaly_cp_space': result.anomaly_cp_space,
        'anomaly_gaussian': result.anomaly_gaussian, 'anomaly': result.anomaly,
        'failure': failure, 'anomaly_global_quantile': result.anomaly_global_quantile,
        'transport_cost_mean': result.mean, 'joint_score': result.joint_score,
        'transport_cost': result.transport_cost, 'rule': result.rule,
        'phase_spread': result.phase_spread, 'regress': result.regress,
        'place_score': result.place_score, 'anomaly_cp_fused': result.anomaly_cp_fused,
        'vlm_verdict': verdict.verdict if verdict else '',
        'vlm_explanation': verdict.explanation if verdict else '',
        'vlm_difference': verdict.difference if verdict else '',
        'latency_ms': result.latency_s * 1e3, 'channel': channel,
    }


def score_fields(result: Any, latency_s: float) -> dict[str, Any]:
    """Fields of fidel_msgs/AnomalyScore (without the header), for rclpy and rosbags alike.

    ``result`` is a pipeline FrameResult: its ``score`` and ``threshold`` are what the
    active rule compares, as in the message and in scores.csv. A rule it did not decide
    (without compare_rules: every rule but the active one) has its flag false. ``elapsed_s``
    is the result's, 0 where it is not a positive number (an episode's first frame, a stamp
    gone back).
    """
    elapsed_s = float(result.elapsed_s)
    return dict(
        rule=str(result.rule), score=float(result.score), threshold=float(result.threshold),
        transport_cost=float(result.transport_cost),
        transport_cost_mean=float(result.mean), memory_step=int(result.memory_step),
        progress=float(result.progress), patch_fraction=float(result.patch_fraction),
        patch_fraction_threshold=float(result.patch_fraction_threshold),
        joint_score=float(result.joint_score), place_score=float(result.place_score),
        elapsed_s=elapsed_s if math.isfinite(elapsed_s) and elapsed_s > 0 else 0.0,
        anomaly=bool(result.anomaly), anomaly_cp_fused=bool(result.anomaly_cp_fused),
        anomaly_cp_time=bool(result.anomaly_cp_time),
        anomaly_cp_space=bool(result.anomaly_cp_space),
        anomaly_gaussian=bool(result.anomaly_gaussian),
        anomaly_global_quantile=bool(result.anomaly_global_quantile),
        latency_s=float(latency_s))


def camera_score_fields(result: Any, channels: Mapping[str, float]) -> list[dict[str, Any]]:
    """Each camera's part of a scored frame set (a pipeline FrameResult) as the fields of
    fidel_msgs/CameraScore, in the memory's camera order, for rclpy and rosbags alike.
    ``channels``: the fused rule's channels over their scales by display name
    (runtime.channels.frame_channels: ``visual`` for a memory of one camera,
    ``wrist/visual`` for several); a channel it lacks is NaN."""
    several = len(result.cameras) > 1
    out = []
    for part in result.cameras:
        prefix = f'{part.camera}/' if several else ''
        out.append(dict(
            camera=str(part.camera), transport_cost=float(part.transport_cost),
            transport_cost_mean=float(part.mean), patch_fraction=float(part.patch_fraction),
            place_score=float(part.place_score),
            visual=float(channels.get(f'{prefix}visual', math.nan)),
            place=float(channels.get(f'{prefix}place', math.nan))))
    return out
