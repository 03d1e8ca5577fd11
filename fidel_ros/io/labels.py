"""Per-frame labels: CSV ``episode,frame,anomaly,failure`` (more columns allowed).

``episode`` is the episode name (bag directory name or file stem), ``frame`` the 0-based
index of the image message in the episode, ``anomaly`` and ``failure`` 0 or 1. The
``failure`` column may be left out; failure metrics are then not computed.

Two optional per-episode columns, as `fidel sim` and the toy scenes write them: ``kind``
(the episode's anomaly kind, or a nominal kind such as ``nominal`` or ``slower``) and
``onset`` (the labelled onset frame, -1 or empty: none). Every row of an episode must give
the same value.
"""

from __future__ import annotations

import csv
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fidel_ros.errors import DataError

LABEL_COLUMNS = ('episode', 'frame', 'anomaly', 'failure')
REQUIRED_COLUMNS = ('episode', 'frame', 'anomaly')


class LabelsError(DataError, ValueError):
    """A labels CSV is malformed."""


@dataclass
class EpisodeLabels:
    """Labels of one episode, sorted by frame."""

    frames: np.ndarray            # (n,) int64
    anomaly: np.ndarray           # (n,) int8, 0/1
    failure: np.ndarray | None    # (n,) int8, 0/1; None without a failure column
    kind: str | None = None       # the kind column's value; None without one (or empty)
    onset: int | None = None      # the onset column's value if >= 0; else None

    def __len__(self) -> int:
        return int(self.frames.size)


def _binary(value: str, column: str, path: Path, line: int) -> int:
    text = value.strip()
    if text not in ('0', '1'):
        raise LabelsError(f'{path}:{line}: column {column!r} must be 0 or 1, got {value!r}')
    return int(text)


def _onset(value: str, path: Path, line: int) -> int | None:
    text = value.strip()
    if not text:
        return None
    try:
        onset = int(text)
    except ValueError:
        raise LabelsError(f'{path}:{line}: column \'onset\' must be a frame index (-1: '
                          f'none), got {value!r}') from None
    return onset if onset >= 0 else None


def _episode_value(seen: dict[str, tuple[Any, int]], episode: str, value: Any,
                   column: str, path: Path, line: int) -> None:
    """Record an episode's per-episode column value; every row must give the same."""
    if episode not in seen:
        seen[episode] = (value, line)
    elif seen[episode][0] != value:
        first, first_line = seen[episode]
        raise LabelsError(f'{path}:{line}: episode {episode!r} has {column} {value!r} here '
                          f'but {first!r} on line {first_line}; {column} is per episode')


def read_labels(path: str | Path) -> dict[str, EpisodeLabels]:
    """Read and validate a labels CSV; returns episode name -> labels."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f'labels file {path} does not exist')
    rows: dict[str, list[tuple[int, int, int]]] = {}
    # utf-8-sig: spreadsheet programs often save CSV with a byte-order mark
    with path.open(newline='', encoding='utf-8-sig') as handle:
        reader = csv.DictReader(handle)
        header = [h.strip() for h in (reader.fieldnames or [])]
        missing = [c for c in REQUIRED_COLUMNS if c not in header]
        if missing:
            raise LabelsError(
                f'{path}: missing column(s) {", ".join(missing)}; the header must hold '
                f'{",".join(LABEL_COLUMNS)} (failure optional), found '
                f'{",".join(header) or "none"}')
        reader.fieldnames = header
        has_failure = 'failure' in header
        has_kind, has_onset = 'kind' in header, 'onset' in header
        kinds: dict[str, tuple[Any, int]] = {}
        onsets: dict[str, tuple[Any, int]] = {}
        seen: dict[tuple[str, int], int] = {}
        for row in reader:
            line = reader.line_num
            episode = (row.get('episode') or '').strip()
            if not episode:
                raise LabelsError(f'{path}:{line}: empty episode name')
            try:
                frame = int((row.get('frame') or '').strip())
            except ValueError:
                raise LabelsError(f'{path}:{line}: frame must be a non-negative integer, '
                                  f'got {row.get("frame")!r}') from None
            if frame < 0:
                raise LabelsError(f'{path}:{line}: frame must be >= 0, got {frame}')
            if (episode, frame) in seen:
                raise LabelsError(f'{path}:{line}: episode {episode!r} frame {frame} is '
                                  f'already labelled on line {seen[(episode, frame)]}')
            seen[(episode, frame)] = line
            anomaly = _binary(row.get('anomaly') or '', 'anomaly', path, line)
            failure = _binary(row.get('failure') or '', 'failure', path, line) \
                if has_failure else 0
            if has_kind:
                _episode_value(kinds, episode, (row.get('kind') or '').strip() or None,
                               'kind', path, line)
            if has_onset:
                _episode_value(onsets, episode, _onset(row.get('onset') or '', path, line),
                               'onset', path, line)
            rows.setdefault(episode, []).append((frame, anomaly, failure))
    if not rows:
        raise LabelsError(f'{path}: no label rows')
    labels = {}
    for episode, items in rows.items():
        items.sort()
        array = np.array(items, dtype=np.int64)
        labels[episode] = EpisodeLabels(
            frames=array[:, 0], anomaly=array[:, 1].astype(np.int8),
            failure=array[:, 2].astype(np.int8) if has_failure else None,
            kind=kinds[episode][0] if episode in kinds else None,
            onset=onsets[episode][0] if episode in onsets else None)
    return labels


def write_labels(path: str | Path, rows: Iterable[Mapping[str, Any] | tuple]) -> Path:
    """Write label rows (mappings with the label columns, or (episode, frame, anomaly,
    failure) tuples) as a labels CSV."""
    path = Path(path)
    with path.open('w', newline='') as handle:
        writer = csv.writer(handle)
        writer.writerow(LABEL_COLUMNS)
        for n, row in enumerate(rows):
            values = [row[c] for c in LABEL_COLUMNS] if isinstance(row, Mapping) \
                else list(row)
            if len(values) != 4:
                raise LabelsError(f'label row {n}: expected 4 values '
                                  f'({",".join(LABEL_COLUMNS)}), got {len(values)}')
            episode, frame, anomaly, failure = values
            for name, value in (('anomaly', anomaly), ('failure', failure)):
                if int(value) not in (0, 1):
                    raise LabelsError(f'label row {n}: {name} must be 0 or 1, got {value!r}')
            writer.writerow([str(episode), int(frame), int(anomaly), int(failure)])
    return path
