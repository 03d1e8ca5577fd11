"""Which evidence makes a frame set's statistic: the channel of the active rule that weighs
most.

The fused rule (cp_fused) takes, per frame set, the largest of its channels each divided by
its scale (fidel_ros.core.detection.fusion: ``RobotThresholds.channel_values`` and
``fused_scales``): each camera's visual deviation at the aligned step and its place
deviation (where things are), the joint deviation there and how far the alignment went
back. When it crosses the band, the channel that was largest is the one that crossed it;
replay writes it per frame set (``channel`` in scores.csv: ``visual``, ``place``, ``joint``,
``regress``, a camera's prefixed with its name in a memory of several, ``wrist/visual``)
and the plot marks it at each alarm. The other rules look at the first camera's image
alone.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from fidel_ros.core.detection.fusion import base_channel
from fidel_ros.core.detection.thresholds import frame_scores

# The thresholds' channel names, as a person reads them
CHANNEL_NAMES = {'time': 'visual', 'space': 'patches', 'place': 'place', 'joint': 'joint',
                 'regress': 'regress'}
# What each other rule's statistic is made of
RULE_CHANNELS = {'cp_time': 'visual', 'cp_space': 'patches', 'gaussian': 'visual',
                 'global_quantile': 'visual'}


def display_name(key: str) -> str:
    """A fused channel's name as a person reads it: 'wrist/time' -> 'wrist/visual'."""
    base = base_channel(key)
    prefix = key[:-len(base)]
    return prefix + CHANNEL_NAMES.get(base, base)


def frame_channels(thresholds: Any, result: Any) -> dict[str, float]:
    """The fused rule's channels of one frame set (a pipeline FrameResult), each in units of
    its scale, by display name; NaN for a channel the frame set lacks (no joint state).
    ``thresholds``: the RobotThresholds it was decided with (``OnlinePipeline.thresholds_for``)."""
    scales = thresholds.fused_scales
    if not scales:
        return {}
    episodes = {}
    # a result of one camera may carry its camera's values itself (transport_cost, ...)
    parts = getattr(result, 'cameras', None) or (result,)
    for name, part in zip(thresholds.names, parts):
        place = float(part.place_score)
        episodes[name] = frame_scores(
            float(part.transport_cost), int(result.memory_step),
            np.asarray(part.heatmap, np.float32).reshape(-1), float(result.joint_score),
            float(result.regress), place if math.isfinite(place) else None)
    channels = thresholds.channel_values(episodes)
    return {display_name(name): float(values[0]) / float(scales[name])
            for name, values in channels.items() if name in scales}


def leading_channel(thresholds: Any, rule: str, result: Any) -> str:
    """The channel behind ``rule``'s statistic for one frame set: for cp_fused the largest of
    its channels over their scales (a camera's visual or place, the joint or the regress
    one), else the rule's own."""
    if rule != 'cp_fused':
        return RULE_CHANNELS.get(rule, 'visual')
    values = {name: value for name, value in frame_channels(thresholds, result).items()
              if math.isfinite(value)}
    return max(values, key=lambda name: values[name]) if values else 'visual'


def crossing_channel(thresholds: Any, result: Any) -> str:
    """The channel that crossed the band on a frame set the active rule flags (before
    debouncing), '' on the others (so nominal frames cost nothing: about 0.25 ms a flagged
    frame)."""
    if not getattr(result, f'anomaly_{result.rule}', False):
        return ''
    return leading_channel(thresholds, result.rule, result)


def detector_evidence(thresholds: Any, result: Any) -> str:
    """What the detector measured on one frame set, for the VLM: each channel of the active
    rule as a share of the band it is compared with (1: the band), and the largest.

    For cp_fused every channel of every camera (its value over its scale, over the band:
    'wrist/visual 1.31'); the other rules have one statistic ('visual 1.31'). A channel the
    frame set lacks (joints, without a joint state) says so. '' without a finite band."""
    band = float(result.threshold)
    if not math.isfinite(band) or band <= 0:
        return ''
    channels = frame_channels(thresholds, result) if result.rule == 'cp_fused' else {}
    if not channels:
        channels = {RULE_CHANNELS.get(result.rule, 'visual'): float(result.score)}

    def shown(name: str) -> str:
        return 'going back' if name == 'regress' else name

    shares = [f'{shown(name)} {value / band:.2f}' if math.isfinite(value)
              else f'{shown(name)}: not measured' for name, value in channels.items()]
    if result.rule == 'cp_fused' and 'joint' not in channels:  # scored without a joint state
        shares.append('joint: not measured')
    measured = {name: value for name, value in channels.items() if math.isfinite(value)}
    largest = shown(max(measured, key=lambda name: measured[name]) if measured else 'visual')
    return ('What the detector measured on the current frame, each as a share of its alarm '
            'band (1 is the band, which runs like the demonstrations rarely cross): '
            f'{", ".join(shares)}. The largest: {largest}.')
