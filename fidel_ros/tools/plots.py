"""Figures and images of results: the score plot, heatmap overlays, heatmap videos."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
import threading
from typing import Any

import numpy as np
from PIL import Image as PILImage, ImageDraw, ImageFont

from fidel_ros.io.images import check_rgb
from fidel_ros.core.heatmap import overlay_values as overlay_heatmap  # noqa: F401 (re-exported)

# What each threshold rule compares with its threshold (the result's score; see
# Thresholds.rule_score): the legend of the per-episode plot names it.
STATISTIC_LABELS = {
    'cp_fused': 'CP-fused statistic',
    'cp_space': 'CP-time+space statistic',
    'cp_time': 'CP-time statistic',
    'gaussian': 'score $D_A$',
    'global_quantile': 'score $D_A$',
}

# matplotlib (0.6 s) and PyAV (0.1 s) are imported where they are used: most importers of
# this module (replay, the monitor) need neither before their first frame.


def preload() -> None:
    """Import matplotlib on a background thread: replay calls this before its first frame,
    so the 0.5 s import runs on the second core while the encoder (which releases the GIL)
    works, instead of delaying the first plot."""
    threading.Thread(target=_import_matplotlib, name='fidel-preload', daemon=True).start()


def _import_matplotlib() -> None:
    import matplotlib.backends.backend_agg  # noqa: F401
    import matplotlib.figure  # noqa: F401
    import matplotlib.patches  # noqa: F401


def _figure(width: float, height: float, dpi: int) -> Any:
    """A matplotlib Figure on the Agg canvas, without pyplot (no global state, no GUI)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    figure = Figure(figsize=(width, height), dpi=dpi)
    FigureCanvasAgg(figure)
    return figure


def _patch(**kwargs: Any) -> Any:
    from matplotlib.patches import Patch
    return Patch(**kwargs)


def annotate(rgb: np.ndarray, text: str, color: tuple[int, int, int] = (255, 255, 255)
             ) -> np.ndarray:
    """A copy of the frame with a line of text on a dark band at the top."""
    image = PILImage.fromarray(check_rgb(rgb).copy())
    draw = ImageDraw.Draw(image)
    band = max(12, image.height // 14)
    draw.rectangle((0, 0, image.width, band), fill=(0, 0, 0))
    draw.text((3, 1), text, fill=color, font=ImageFont.load_default(size=band - 2))
    return np.asarray(image)


def write_heatmap_video(path: str | Path, frames: Iterable[np.ndarray], fps: float = 10.0,
                        captions: Iterable[str] | None = None, crf: int = 23) -> Path:
    """Write RGB frames (e.g. overlays) as an H.264 MP4, streaming; returns the path.

    Odd widths/heights are padded by one pixel (yuv420p needs even sizes). ``captions``,
    when given, are drawn on the frames one by one.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    captions_iter = iter(captions) if captions is not None else None
    written = 0
    import av
    with av.open(str(path), 'w', format='mp4') as container:
        stream: Any = None
        size: tuple[int, ...] = ()  # of the first frame
        for rgb in frames:
            rgb = check_rgb(rgb)
            if captions_iter is not None:
                rgb = annotate(rgb, next(captions_iter, ''))
            if stream is None:
                size = rgb.shape[:2]
                stream = container.add_stream('libx264', rate=max(1, round(fps)))
                stream.height, stream.width = size[0] + size[0] % 2, size[1] + size[1] % 2
                stream.pix_fmt = 'yuv420p'
                stream.options = {'crf': str(crf)}
            if rgb.shape[:2] != size:
                raise ValueError(f'video frame {written} is {rgb.shape[1]}x{rgb.shape[0]}, '
                                 f'the first was {size[1]}x{size[0]}')
            padded = np.pad(rgb, ((0, stream.height - rgb.shape[0]),
                                  (0, stream.width - rgb.shape[1]), (0, 0)), mode='edge')
            for packet in stream.encode(av.VideoFrame.from_ndarray(padded, format='rgb24')):
                container.mux(packet)
            written += 1
        if stream is None:
            raise ValueError(f'no frames to write to {path}')
        for packet in stream.encode():
            container.mux(packet)
    return path


def _runs(flags: np.ndarray) -> list[tuple[int, int]]:
    """(start, end) index pairs, inclusive, of the runs of True in ``flags``."""
    flags = np.asarray(flags, dtype=bool)
    if flags.size == 0:
        return []
    edges = np.diff(np.concatenate([[0], flags.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    return list(zip(starts.tolist(), ends.tolist()))


def _spans(x: np.ndarray, flags: np.ndarray, half: float) -> list[tuple[float, float]]:
    return [(float(x[a]) - half, float(x[b]) + half) for a, b in _runs(flags)]


def plot_episode(path_png: str | Path, frames: Sequence[float] | np.ndarray,
                 scores: Sequence[float] | np.ndarray,
                 mean: Sequence[float] | np.ndarray | None = None,
                 threshold: Sequence[float] | np.ndarray | None = None,
                 anomaly_flags: Sequence[bool] | np.ndarray | None = None,
                 failure_flags: Sequence[bool] | np.ndarray | None = None,
                 labels: Any = None, title: str = '', xlabel: str = 'frame',
                 score_label: str = 'score') -> Path:
    """Score over time with the calibrated mean and the threshold, like the paper's figure.

    ``score_label`` names the statistic drawn (see STATISTIC_LABELS) in the legend.
    ``frames`` are the x values (frame indices, or times with ``xlabel``); flagged
    anomalous and failure frames are shaded; ``labels`` (an object with ``frames``,
    ``anomaly`` and optional ``failure`` arrays, e.g. labels.EpisodeLabels, frames on the
    same axis) adds the labelled spans as bars under the curve.
    """
    x = np.asarray(frames, dtype=np.float64)
    y = np.asarray(scores, dtype=np.float64)
    if x.shape != y.shape:
        raise ValueError(f'frames ({x.shape}) and scores ({y.shape}) differ in length')
    half = 0.5 * (float(np.median(np.diff(x))) if x.size > 1 else 1.0)
    fig = _figure(11, 3.6, dpi=110)
    ax = fig.add_subplot()
    legend = []
    if anomaly_flags is not None:
        for a, b in _spans(x, np.asarray(anomaly_flags, bool), half):
            ax.axvspan(a, b, color='tab:orange', alpha=0.25, lw=0)
        legend.append(_patch(color='tab:orange', alpha=0.25, label='flagged anomalous'))
    if failure_flags is not None:
        for a, b in _spans(x, np.asarray(failure_flags, bool), half):
            ax.axvspan(a, b, color='tab:red', alpha=0.3, lw=0)
        legend.append(_patch(color='tab:red', alpha=0.3, label='failure'))
    line, = ax.plot(x, y, color='tab:blue', lw=1.4, label=score_label)
    legend.insert(0, line)
    if mean is not None:
        line, = ax.plot(x, np.asarray(mean, float), color='tab:green', lw=1.0, ls='--',
                        label='calibrated mean')
        legend.insert(1, line)
    if threshold is not None:
        line, = ax.plot(x, np.asarray(threshold, float), color='black', lw=1.0,
                        label='threshold')
        legend.insert(2 if mean is not None else 1, line)
    if labels is not None:
        legend += _label_bars(ax, labels, half)
        # room under the curve for the label bars
        low, high = ax.get_ylim()
        ax.set_ylim(low - 0.12 * (high - low), high)
    ax.set_xlabel(xlabel)
    ax.set_ylabel('anomaly score')
    if title:
        ax.set_title(title)
    if x.size:
        ax.set_xlim(float(x.min()) - half, float(x.max()) + half)
    ax.grid(alpha=0.3)
    ax.legend(handles=legend, loc='upper left', bbox_to_anchor=(1.01, 1.0), fontsize=8,
              frameon=False)
    # Fixed margins, room for the legend on the right: tight_layout took longer than
    # drawing the figure (docs/benchmarks.md, "Replay end to end").
    fig.subplots_adjust(left=0.06, right=0.85, bottom=0.14, top=0.9 if title else 0.95)
    path = Path(path_png)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, pil_kwargs={'compress_level': 1})
    return path


def _label_bars(ax: Any, labels: Any, half: float) -> list[Any]:
    """Labelled spans as bars along the bottom of the axes (axes-fraction heights)."""
    frames = np.asarray(labels.frames, dtype=np.float64)
    transform = ax.get_xaxis_transform()
    handles = []
    rows = [('labelled anomaly', getattr(labels, 'anomaly', None), 'tab:purple', 0.0)]
    rows.append(('labelled failure', getattr(labels, 'failure', None), 'tab:brown', 0.04))
    for name, flags, color, bottom in rows:
        if flags is None:
            continue
        for a, b in _runs(np.asarray(flags, bool)):
            ax.fill_between([frames[a] - half, frames[b] + half], bottom, bottom + 0.035,
                            transform=transform, color=color, lw=0)
        handles.append(_patch(color=color, label=name))
    return handles
