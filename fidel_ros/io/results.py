"""Per-frame results of a replay: ``scores.csv`` (one row per scored image frame).

The first columns are the stable interface other tools parse (issue 5); the extra columns
after them may grow. Booleans are written 0/1, missing values as an empty field.

Nothing is half-written under a final name: a CSV is written as ``<name>.partial`` and
renamed when it is complete, and a replay output folder holds ``manifest.json`` saying
which episodes are complete (``fidel evaluate`` refuses the others).
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
from collections.abc import Iterable, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any, TextIO

import numpy as np

from fidel_ros.errors import DataError

BASE_COLUMNS: tuple[str, ...] = (
    'episode', 'frame', 'stamp_ns', 'score', 't_min', 'progress', 'threshold',
    'patch_fraction', 'anomaly_cp_time', 'anomaly_cp_space', 'anomaly_gaussian', 'anomaly',
    'failure',
)
EXTRA_COLUMNS: tuple[str, ...] = (
    'anomaly_global_quantile', 'mean', 'joint_score', 'vlm_verdict', 'vlm_explanation',
    'latency_ms', 'anomaly_cp_fused', 'transport_cost', 'rule', 'phase_spread', 'regress',
    'vlm_difference',
)
RESULT_COLUMNS: tuple[str, ...] = BASE_COLUMNS + EXTRA_COLUMNS
RULE_COLUMNS: tuple[str, ...] = (
    'anomaly_cp_time', 'anomaly_cp_space', 'anomaly_cp_fused', 'anomaly_gaussian',
    'anomaly_global_quantile', 'anomaly',
)
_INT_COLUMNS = frozenset({'frame', 'stamp_ns', 't_min'})
_BOOL_COLUMNS = frozenset(RULE_COLUMNS + ('failure',))
_TEXT_COLUMNS = frozenset({'episode', 'vlm_verdict', 'vlm_explanation', 'rule',
                           'vlm_difference'})
SCORES_FILE = 'scores.csv'
MANIFEST_FILE = 'manifest.json'
MANIFEST_FORMAT = 'fidel-replay'
PARTIAL_SUFFIX = '.partial'


class ResultsError(DataError, ValueError):
    """A results CSV is malformed or missing."""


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


class ResultWriter:
    """Write result rows to a CSV file; use as a context manager.

    ``write(row)`` takes a mapping or an object with the columns as attributes; the base
    columns are required, extras may be absent (written empty), other keys are ignored.
    Rows go to ``<path>.partial``; ``close()`` (and leaving the ``with`` block normally)
    renames it to ``path``. Leaving on an exception (an interrupt) flushes and closes the
    partial file but keeps it under its ``.partial`` name.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.partial_path = self.path.with_name(self.path.name + PARTIAL_SUFFIX)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._handle: TextIO | None = self.partial_path.open('w', newline='')
        self._writer = csv.writer(self._handle)
        self._writer.writerow(RESULT_COLUMNS)
        self.rows = 0

    def write(self, row: Mapping[str, Any] | Any) -> None:
        if self._handle is None:
            raise ResultsError(f'{self.path} is closed')

        def get(column: str) -> Any:
            if isinstance(row, Mapping):
                return row.get(column)
            return getattr(row, column, None)
        values = []
        for column in RESULT_COLUMNS:
            value = get(column)
            if value is None and column in BASE_COLUMNS:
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
                for name in header:
                    value = row.get(name) or ''
                    known = name in RESULT_COLUMNS
                    columns[name].append(
                        _parse(name, value, file, reader.line_num) if known else value)
    out: dict[str, np.ndarray] = {}
    for name, values in columns.items():
        if name in _TEXT_COLUMNS or name not in RESULT_COLUMNS:
            out[name] = np.array(values, dtype=object)
        elif (name in _INT_COLUMNS or name in _BOOL_COLUMNS) and not any(
                isinstance(v, float) for v in values):
            out[name] = np.array(values, dtype=np.int64)
        else:
            out[name] = np.array(values, dtype=np.float64)
    return out


def score_fields(result: Any, elapsed_s: float, latency_s: float) -> dict[str, Any]:
    """Fields of fidel_msgs/AnomalyScore (without the header), for rclpy and rosbags alike.

    ``result`` is a pipeline FrameResult: its ``score`` and ``threshold`` are what the
    active rule compares, as in the message and in scores.csv.
    """
    return dict(
        rule=str(result.rule), score=float(result.score), threshold=float(result.threshold),
        transport_cost=float(result.transport_cost),
        transport_cost_mean=float(result.mean), memory_step=int(result.t_min),
        progress=float(result.progress), patch_fraction=float(result.patch_fraction),
        patch_fraction_threshold=float(result.patch_fraction_threshold),
        joint_score=float(result.joint_score), elapsed_s=float(elapsed_s),
        anomaly=bool(result.anomaly), anomaly_cp_fused=bool(result.anomaly_cp_fused),
        anomaly_cp_time=bool(result.anomaly_cp_time),
        anomaly_cp_space=bool(result.anomaly_cp_space),
        anomaly_gaussian=bool(result.anomaly_gaussian),
        anomaly_global_quantile=bool(result.anomaly_global_quantile),
        latency_s=float(latency_s))
