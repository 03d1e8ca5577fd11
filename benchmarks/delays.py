"""Both sides of the decision, per episode: which channel raised an alarm and how late.

Pure functions over the calibrated thresholds and one episode's scorer outputs, so that the
study, ``fidel evaluate`` or a notebook can share them:

- ``fused_channels``: the fused rule's evidence per frame and channel, in units of each
  channel's scale (the fused statistic is their largest, NaN left out);
- ``leading_channel``: the channel with the largest scaled value at a frame;
- ``first_alarm``, ``detection_delay``: the first flagged frame (at or after a frame);
- ``summarize_delays``, ``share``: the report's figures.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from fidel_ros.core.cameras import DEFAULT_CAMERA
from fidel_ros.core.detection.thresholds import Thresholds
from fidel_ros.core.detection.fusion import CameraEpisodes, RobotThresholds

# What each channel of the fused rule measures, for reports.
CHANNEL_TITLES = {'time': 'visual', 'place': 'place', 'space': 'space', 'joint': 'joint',
                  'regress': 'regress'}


def fused_channels(thresholds: Thresholds | RobotThresholds, episode: CameraEpisodes,
                   scaled: bool = True) -> dict[str, np.ndarray]:
    """Per-frame values (N,) of every channel the fused rule uses, by name ('time' the visual
    deviation, 'joint', 'regress', 'space' where calibrated), divided by its scale unless
    ``scaled`` is False. Their NaN-ignoring maximum is the rule's statistic (a frame scored
    without joints has NaN in 'joint'). Thresholds without fused scales (a memory of an
    older format) fuse nothing: the statistic is the visual one, returned alone.

    Computed by the thresholds' own code (``channel_values``: a camera's Thresholds, or the
    robot's over its cameras, whose channels of a camera are named 'wrist/time' with
    several), so it follows whatever calibration made them."""
    robot = (thresholds if isinstance(thresholds, RobotThresholds)
             else RobotThresholds.of_one_camera(DEFAULT_CAMERA, thresholds))
    if not robot.fused_scales:
        decisions = robot.decide_episode(episode)
        return {'time': np.asarray(decisions.time_statistic, dtype=np.float64)}
    return {name: np.asarray(values, dtype=np.float64)
            / (robot.fused_scales[name] if scaled else 1.0)
            for name, values in robot.channel_values(episode).items()
            if name in robot.fused_scales}


def leading_channel(channels: Mapping[str, np.ndarray], frame: int) -> str | None:
    """The channel whose value is largest at ``frame`` (NaN ignored; None if all are NaN)."""
    best, name = -math.inf, None
    for key, values in channels.items():
        value = float(values[frame])
        if not math.isnan(value) and value > best:
            best, name = value, key
    return name


def first_alarm(flags: np.ndarray, start: int = 0) -> int | None:
    """Index of the first flagged frame at or after ``start`` (None: none)."""
    hits = np.flatnonzero(np.asarray(flags, dtype=bool)[max(int(start), 0):])
    return int(hits[0]) + max(int(start), 0) if hits.size else None


def detection_delay(flags: np.ndarray, onset: int) -> int | None:
    """Frames from the labelled onset to the first alarm at or after it (None: missed)."""
    alarm = first_alarm(flags, onset)
    return None if alarm is None else alarm - int(onset)


def share(hits: int, n: int) -> dict[str, Any]:
    """hits / n with its binomial standard error sqrt(p (1 - p) / n)."""
    p = hits / n if n else math.nan
    se = math.sqrt(p * (1.0 - p) / n) if n else math.nan
    return {'hits': int(hits), 'n': int(n), 'share': p, 'se': se}


def format_share(s: Mapping[str, Any]) -> str:
    """'3/50 = 0.06 +- 0.03'."""
    if not s['n']:
        return 'n/a'
    return f"{s['hits']}/{s['n']} = {s['share']:.2f} +- {s['se']:.2f}"


def summarize_delays(delays: Sequence[int | None], period_s: float) -> dict[str, Any]:
    """Median and 90th percentile (linear interpolation) of the detected episodes' delays,
    in frames and in seconds (one frame = ``period_s``), and how many were missed."""
    found = np.array([d for d in delays if d is not None], dtype=np.float64)
    out: dict[str, Any] = {'episodes': len(delays), 'detected': int(found.size),
                           'missed': len(delays) - int(found.size)}
    for key, q in (('median', 50), ('p90', 90)):
        frames = float(np.percentile(found, q)) if found.size else None
        out[f'{key}_frames'] = frames
        out[f'{key}_s'] = None if frames is None else frames * period_s
    return out
