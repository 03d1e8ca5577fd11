"""One table of the ranges of the monitor's settings, shared by the node and the `fidel` CLI.

The live node declares its parameters with these ranges and `fidel replay` validates its
options with the same functions, so a value refused live is refused offline too, and each
range is exactly what the code behind it accepts. No ROS here.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
import os
from typing import Any

from fidel_ros.errors import CoreError


class SettingError(CoreError, ValueError):
    """A setting is outside its range; the message names it, the range and the value."""


@dataclass(frozen=True)
class Range:
    """A numeric range: low/high None means unbounded; the flags say whether they count."""

    kind: type          # int or float
    low: float | None
    high: float | None = None
    low_inclusive: bool = True
    high_inclusive: bool = True
    description: str = ''

    def text(self) -> str:
        lo = '-inf' if self.low is None else f'{self.low:g}'
        hi = 'inf' if self.high is None else f'{self.high:g}'
        left = '[' if self.low_inclusive and self.low is not None else '('
        right = ']' if self.high_inclusive and self.high is not None else ')'
        return f'{left}{lo}, {hi}{right}'

    def contains(self, value: float) -> bool:
        if not math.isfinite(value):
            return False
        if self.low is not None and (value < self.low or
                                     (value == self.low and not self.low_inclusive)):
            return False
        if self.high is not None and (value > self.high or
                                      (value == self.high and not self.high_inclusive)):
            return False
        return True


# name (the node's parameter name) -> range. The node declares each with these bounds.
RANGES: dict[str, Range] = {
    'patch_fraction': Range(float, 0.0, 1.0, True, False,
                            'fraction of watched patches above their bound that flags a '
                            'frame (CP-time+space)'),
    'debounce': Range(int, 1, None, description='anomalous frames in a row before the '
                      'anomaly is raised'),
    'torch_threads': Range(int, 1, None, description='torch CPU threads'),
    'vlm.timeout': Range(float, 0.0, None, False, description='seconds one judgement may '
                         'take, retries included'),
    'vlm.max_new_tokens': Range(int, 1, None, description='longest answer, in tokens'),
    'vlm.min_consecutive': Range(int, 1, None, description='anomalous frames in a row before '
                                 'the VLM is asked'),
    'vlm.cooldown': Range(float, 0.0, None, description='seconds after a VLM call before the '
                          'next one'),
    'vlm.fixed_delay': Range(float, 0.0, None, description='fixed backend: seconds before '
                             'answering'),
}


def check_setting(name: str, value: Any) -> int | float:
    """`value` converted to the setting's kind, or SettingError naming the range."""
    spec = RANGES[name]
    if isinstance(value, bool):
        raise SettingError(f'{name} must be a number in {spec.text()}, got {value!r}')
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise SettingError(f'{name} must be a number in {spec.text()}, got {value!r}') from None
    if spec.kind is int:
        if not math.isfinite(number) or number != int(number):
            raise SettingError(f'{name} must be an integer in {spec.text()}, got {value!r}')
        number = int(number)
    if not spec.contains(number):
        raise SettingError(f'{name} must be in {spec.text()}, got {value!r}')
    return number


def default_threads(cores: int | None = None) -> int:
    """torch threads by default: 1 on machines with <= 4 cores, else half the cores, <= 8.

    On small machines a second thread gains little and collapses when another process
    takes the other core (docs/benchmarks.md); on larger ones half the cores leaves room
    for the camera driver, the robot's controller and the VLM.
    """
    if cores is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') \
            else (os.cpu_count() or 1)
    return 1 if cores <= 4 else min(8, cores // 2)


def set_threads(threads: int | None, flush_denormal: bool = True) -> int:
    """torch.set_num_threads(threads or default_threads()) and flush denormal floats to
    zero; returns the count used. Every command that encodes or scores (build-memory,
    replay, bench, demo, the monitor node) calls it before it builds an encoder: ONNX
    Runtime sessions take their thread count from torch's when they are created.

    Denormals (below 1e-38 in float32) take a slow path on x86 CPUs; the encoder's
    activations produce some, and flushing them measured up to 1.5x faster for torch's
    EfficientNet-Lite0 (docs/benchmarks.md). Nothing this project computes depends on them.
    """
    import torch  # lazily: `fidel --help` must not pay for torch

    count = default_threads() if threads is None else int(check_setting('torch_threads',
                                                                        threads))
    torch.set_num_threads(count)
    torch.set_flush_denormal(flush_denormal)
    return count
