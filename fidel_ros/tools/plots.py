"""Figures and images of results: the per-episode plot (the active rule's statistic, the
channel that crossed the band at each alarm, the first alarm's frame, heatmap and reference
frame), heatmap overlays, heatmap videos."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
import threading
from typing import Any

import numpy as np
from PIL import Image as PILImage, ImageDraw, ImageFont

from fidel_ros.core.images import check_rgb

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


# Colours of the channels that cross the band (fidel_ros.runtime.channels)
CHANNEL_COLOURS = {'visual': 'tab:blue', 'patches': 'tab:cyan', 'place': 'tab:olive',
                   'joint': 'tab:purple', 'regress': 'tab:brown'}


def statistic_name(rule: str | None) -> str:
    """What the curve of scores.csv's ``score`` is for a rule (STATISTIC_LABELS)."""
    return STATISTIC_LABELS.get(rule or '', 'score')


@dataclass(frozen=True)
class AlarmFrame:
    """An episode's first alarm seen by one camera (``camera``; '' for the one camera of a
    memory): its frame, the heatmap over it and the memory's reference frame at the step
    it was aligned with (None when the memory holds none)."""

    frame: int
    step: int
    channel: str
    image: np.ndarray
    overlay: np.ndarray
    reference: np.ndarray | None
    camera: str = ''


def alarm_frame(index: int, rgb: np.ndarray, overlay: np.ndarray, memory_step: int,
                channel: str, memory: Any, camera: str = '') -> AlarmFrame:
    """The first alarm's images of one camera: the frame, its calibrated heatmap overlay
    (the one the node publishes: DecisionPath.overlay) and
    ``memory.reference_frame(memory_step)`` (``memory``: that camera's, or a memory of one
    camera)."""
    try:
        reference = memory.reference_frame(int(memory_step))
    except (ValueError, IndexError):  # a memory without reference frames
        reference = None
    return AlarmFrame(int(index), int(memory_step), str(channel), check_rgb(rgb), overlay,
                      reference, camera)


def side_by_side(images: Sequence[np.ndarray]) -> np.ndarray:
    """RGB images in one row, each scaled (nearest neighbour) to the first one's height."""
    height = images[0].shape[0]
    tiles = []
    for image in images:
        if image.shape[0] != height:
            width = max(1, round(image.shape[1] * height / image.shape[0]))
            image = np.asarray(PILImage.fromarray(check_rgb(image)).resize(
                (width, height), PILImage.Resampling.NEAREST))
        tiles.append(image)
    return np.concatenate(tiles, axis=1) if len(tiles) > 1 else tiles[0]


@dataclass(frozen=True)
class EpisodePlot:
    """What the per-episode plot draws (``episode_plot_data``): the statistic over the
    frames with its band, the flagged spans, the channel at each alarm (the first frame of
    each flagged-anomalous run) and the images of the first alarm."""

    x: np.ndarray
    scores: np.ndarray
    statistic: str
    mean: np.ndarray | None = None
    threshold: np.ndarray | None = None
    anomaly: np.ndarray | None = None
    failure: np.ndarray | None = None
    alarms: tuple[tuple[float, str], ...] = ()
    first_alarm: tuple[AlarmFrame, ...] = ()   # each camera's


def _optional(values: Any, dtype: Any, shape: tuple[int, ...], what: str) -> np.ndarray | None:
    if values is None:
        return None
    out = np.asarray(values, dtype=dtype)
    if out.shape != shape:
        raise ValueError(f'{what} ({out.shape}) and scores ({shape}) differ in length')
    return out


def episode_plot_data(frames: Sequence[float] | np.ndarray, scores: Sequence[float] | np.ndarray,
                      mean: Sequence[float] | np.ndarray | None = None,
                      threshold: Sequence[float] | np.ndarray | None = None,
                      anomaly_flags: Sequence[bool] | np.ndarray | None = None,
                      failure_flags: Sequence[bool] | np.ndarray | None = None,
                      rule: str | None = None, channels: Sequence[str] | None = None,
                      first_alarm: AlarmFrame | Sequence[AlarmFrame] | None = None
                      ) -> EpisodePlot:
    """The plot's data: ``channels`` (per frame, as scores.csv's ``channel``) give the
    channel that crossed the band at each alarm, the first frame of each run of
    ``anomaly_flags``."""
    x = np.asarray(frames, dtype=np.float64)
    y = np.asarray(scores, dtype=np.float64)
    if x.shape != y.shape:
        raise ValueError(f'frames ({x.shape}) and scores ({y.shape}) differ in length')
    anomaly = _optional(anomaly_flags, bool, y.shape, 'anomaly flags')
    names = None if channels is None else [str(c) for c in channels]
    if names is not None and len(names) != y.size:
        raise ValueError(f'channels ({len(names)}) and scores ({y.shape}) differ in length')
    alarms = tuple((float(x[start]), names[start] if names else '')
                   for start, _ in _runs(anomaly)) if anomaly is not None else ()
    return EpisodePlot(x, y, statistic_name(rule), _optional(mean, float, y.shape, 'mean'),
                       _optional(threshold, float, y.shape, 'threshold'), anomaly,
                       _optional(failure_flags, bool, y.shape, 'failure flags'), alarms,
                       _alarms_of(first_alarm))


def _alarms_of(first_alarm: AlarmFrame | Sequence[AlarmFrame] | None
               ) -> tuple[AlarmFrame, ...]:
    if first_alarm is None:
        return ()
    return (first_alarm,) if isinstance(first_alarm, AlarmFrame) else tuple(first_alarm)


def plot_episode(path_png: str | Path, frames: Sequence[float] | np.ndarray,
                 scores: Sequence[float] | np.ndarray,
                 mean: Sequence[float] | np.ndarray | None = None,
                 threshold: Sequence[float] | np.ndarray | None = None,
                 anomaly_flags: Sequence[bool] | np.ndarray | None = None,
                 failure_flags: Sequence[bool] | np.ndarray | None = None,
                 labels: Any = None, title: str = '', xlabel: str = 'frame',
                 rule: str | None = None, channels: Sequence[str] | None = None,
                 first_alarm: AlarmFrame | Sequence[AlarmFrame] | None = None,
                 score_label: str | None = None) -> Path:
    """The active rule's statistic over time with its band, like the paper's figure.

    ``frames`` are the x values (frame indices, or times with ``xlabel``); flagged
    anomalous and failure frames are shaded; ``labels`` (an object with ``frames``,
    ``anomaly`` and optional ``failure`` arrays, e.g. labels.EpisodeLabels, frames on the
    same axis) adds the labelled spans as bars under the curve. ``rule`` names the
    statistic (STATISTIC_LABELS; ``score_label`` instead, when given); ``channels`` (per
    frame) mark the channel that crossed the band at each alarm; ``first_alarm``
    (``alarm_frame``) adds its frame, heatmap and the memory's reference frame under the
    curve. See ``episode_plot_data`` for what is drawn.
    """
    data = episode_plot_data(frames, scores, mean, threshold, anomaly_flags, failure_flags,
                             rule, channels, first_alarm)
    if score_label is not None:
        data = replace(data, statistic=score_label)
    x, y = data.x, data.scores
    half = 0.5 * (float(np.median(np.diff(x))) if x.size > 1 else 1.0)
    fig = _figure(11, 3.6, dpi=110)
    ax = fig.add_subplot()
    legend = []
    if data.anomaly is not None:
        for a, b in _spans(x, data.anomaly, half):
            ax.axvspan(a, b, color='tab:orange', alpha=0.25, lw=0)
        legend.append(_patch(color='tab:orange', alpha=0.25, label='flagged anomalous'))
    if data.failure is not None:
        for a, b in _spans(x, data.failure, half):
            ax.axvspan(a, b, color='tab:red', alpha=0.3, lw=0)
        legend.append(_patch(color='tab:red', alpha=0.3, label='failure'))
    line, = ax.plot(x, y, color='tab:blue', lw=1.4, label=data.statistic)
    legend.insert(0, line)
    if data.mean is not None:
        line, = ax.plot(x, data.mean, color='tab:green', lw=1.0, ls='--',
                        label='calibrated mean')
        legend.insert(1, line)
    if data.threshold is not None:
        line, = ax.plot(x, data.threshold, color='black', lw=1.0, label='threshold (band)')
        legend.insert(2 if data.mean is not None else 1, line)
    legend += _alarm_marks(ax, data)
    if labels is not None:
        legend += _label_bars(ax, labels, half)
        # room under the curve for the label bars
        low, high = ax.get_ylim()
        ax.set_ylim(low - 0.12 * (high - low), high)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(data.statistic)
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
    if not data.first_alarm:
        fig.savefig(path, pil_kwargs={'compress_level': 1})
        return path
    # The first alarm's images go under the curve as pixels, a row per camera: three more
    # axes would cost about 100 ms more (docs/benchmarks.md, "The plot that says why").
    fig.canvas.draw()
    curve = np.asarray(fig.canvas.buffer_rgba())[:, :, :3]
    strips = [_alarm_strip(alarm, curve.shape[1]) for alarm in data.first_alarm]
    PILImage.fromarray(np.concatenate([curve, *strips])).save(path, compress_level=1)
    return path


def _alarm_marks(ax: Any, data: EpisodePlot) -> list[Any]:
    """A marker and the channel's name at each alarm; legend handles per channel."""
    if not data.alarms:
        return []
    index = {float(v): i for i, v in enumerate(data.x)}
    seen: dict[str, Any] = {}
    for x, channel in data.alarms:
        colour = CHANNEL_COLOURS.get(channel.rsplit('/', 1)[-1], 'black')
        y = float(data.scores[index[x]])
        handle = ax.scatter([x], [y], marker='v', s=46, color=colour, zorder=5,
                            label=f'alarm: {channel or "?"}')
        ax.annotate(channel or '?', (x, y), xytext=(0, 7), textcoords='offset points',
                    ha='center', fontsize=8, color=colour)
        seen.setdefault(channel, handle)
    low, high = ax.get_ylim()
    ax.set_ylim(low, high + 0.1 * (high - low))  # room for the names above the markers
    if data.first_alarm:
        ax.axvline(data.first_alarm[0].frame, color='tab:gray', lw=0.8, ls=':')
    return list(seen.values())


def _alarm_strip(alarm: AlarmFrame, width: int, height: int = 300) -> np.ndarray:
    """The first alarm's frame, its heatmap and the memory's reference frame side by side,
    each captioned, as one RGB image ``width`` pixels wide."""
    tile_w = width // 3
    band = 18
    scale = min((height - band) / alarm.image.shape[0], (tile_w - 12) / alarm.image.shape[1])
    size = (max(1, int(alarm.image.shape[1] * scale)), max(1, int(alarm.image.shape[0] * scale)))
    strip = PILImage.new('RGB', (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(strip)
    font = ImageFont.load_default(size=12)
    camera = f'{alarm.camera}: ' if alarm.camera else ''
    panels = [(alarm.image,
               f'{camera}frame {alarm.frame}: first alarm ({alarm.channel or "?"})'),
              (alarm.overlay, f'{camera}heatmap (memory step {alarm.step})'),
              (alarm.reference, f'{camera}memory reference, step {alarm.step}')]
    for column, (image, caption) in enumerate(panels):
        left = column * tile_w + (tile_w - size[0]) // 2
        draw.text((left, 2), caption, fill=(0, 0, 0), font=font)
        if image is None:
            draw.text((left, band + size[1] // 2), 'no reference frame', fill=(90, 90, 90),
                      font=font)
            continue
        tile = PILImage.fromarray(check_rgb(image))
        strip.paste(tile.resize(size, PILImage.Resampling.NEAREST), (left, band))
    return np.asarray(strip)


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
