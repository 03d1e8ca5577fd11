"""The monitor's diagnostics: what it counts, and the values and level it reports on
/diagnostics, computed from those counts by pure functions."""

from __future__ import annotations

import collections
from dataclasses import dataclass, field
import math
from typing import Any, Sequence

from diagnostic_msgs.msg import DiagnosticStatus
import numpy as np

# A WARN when more than this fraction of the frames received in the last period were
# dropped (the camera outruns the scorer).
MAX_DROPPED_FRACTION = 0.5


@dataclass
class Counters:
    """What the node did with the frames it received (reported on /diagnostics)."""

    scored: int = 0
    skipped: int = 0
    skip_reasons: collections.Counter = field(default_factory=collections.Counter)
    anomalies: int = 0
    failures: int = 0
    resets: int = 0
    without_joints: int = 0
    lost_by_stamp: int = 0
    last_error: str = ''
    queue_age_s: float = float('nan')
    latencies: collections.deque = field(default_factory=lambda: collections.deque(maxlen=500))


class StampGaps:
    """Frames missing between received header stamps, against the camera's measured period."""

    def __init__(self, window: int = 50) -> None:
        self._gaps: collections.deque = collections.deque(maxlen=window)
        self._last_ns: int | None = None

    @property
    def period_ns(self) -> float | None:
        """Median stamp gap of the recent frames (the camera's period), once known."""
        return float(np.median(self._gaps)) if len(self._gaps) >= 3 else None

    def add(self, stamp_ns: int) -> int:
        """Record a received frame's stamp; returns how many frames are missing before it."""
        last, self._last_ns = self._last_ns, stamp_ns
        if last is None or stamp_ns <= last:
            return 0
        gap = stamp_ns - last
        period = self.period_ns
        self._gaps.append(gap)
        if period is None or period <= 0:
            return 0
        return max(0, int(round(gap / period)) - 1)

    def frames_between(self, earlier_ns: int | None, later_ns: int) -> int | None:
        """Camera frames from ``earlier_ns`` to ``later_ns`` (>= 1), or None if unknown."""
        period = self.period_ns
        if earlier_ns is None or later_ns <= earlier_ns or not period:
            return None
        return max(1, int(round((later_ns - earlier_ns) / period)))


def percentile(values: Sequence[float], q: float) -> float:
    """q-th percentile of ``values`` (NaN when empty)."""
    if not values:
        return float('nan')
    return float(np.percentile(np.asarray(values, dtype=np.float64), q))


@dataclass(frozen=True)
class FrameTally:
    """Frames received, scored, dropped and lost before the node, counted up to ``time_s``
    (monotonic clock)."""

    time_s: float
    received: int
    scored: int
    dropped: int
    lost: int


@dataclass(frozen=True)
class Rates:
    """Input and scoring rates since the previous tally, and the camera frames dropped or
    lost before the node in that window out of those the camera sent."""

    input_hz: float = math.nan
    scored_hz: float = math.nan
    dropped: int = 0
    sent: int = 0


def rates(previous: FrameTally | None, current: FrameTally) -> Rates:
    """Rates between two tallies (NaN and an empty window without an earlier one)."""
    if previous is None or current.time_s <= previous.time_s:
        return Rates()
    dt = current.time_s - previous.time_s
    lost_now = current.lost - previous.lost
    return Rates((current.received - previous.received) / dt,
                 (current.scored - previous.scored) / dt,
                 current.dropped - previous.dropped + lost_now,
                 current.received - previous.received + lost_now)


def diagnostic_values(counters: Counters, tally: FrameTally, rate: Rates, *, state: str,
                      input_topic: str, lost_before_node: int,
                      seconds_since_frame: float | None, failure_latched: bool,
                      stop_reason: str, cannot_score: str, episode: int, vlm_backend: str,
                      vlm_stats: Any, input_publishers: int = 0,
                      joint_publishers: int = 0) -> dict[str, str]:
    """The values published on /diagnostics, as strings (``vlm_stats``: the VLM worker's
    WorkerStats, None without a worker; ``*_publishers``: the publishers the image and joint
    subscriptions are matched with)."""
    c = counters
    latencies = list(c.latencies)
    values = {
        'state': state, 'input_topic': input_topic, 'input_publishers': input_publishers,
        'joint_publishers': joint_publishers,
        'received': tally.received, 'scored': tally.scored, 'dropped': tally.dropped,
        'skipped': c.skipped, 'lost_before_node': lost_before_node,
        'lost_by_stamp': c.lost_by_stamp, 'without_joints': c.without_joints,
        'input_hz': f'{rate.input_hz:.2f}', 'scored_hz': f'{rate.scored_hz:.2f}',
        'seconds_since_frame': ('never' if seconds_since_frame is None else
                                f'{seconds_since_frame:.2f}'),
        'skip_reasons': ', '.join(f'{k}: {v}' for k, v in sorted(c.skip_reasons.items())),
        'anomalies': c.anomalies, 'failures': c.failures,
        'failure_latched': failure_latched, 'stop_reason': stop_reason,
        'cannot_score': cannot_score, 'episode': episode,
        'resets': c.resets, 'queue_age_s': f'{c.queue_age_s:.4f}',
        'latency_p50_s': f'{percentile(latencies, 50):.4f}',
        'latency_p95_s': f'{percentile(latencies, 95):.4f}',
        'last_error': c.last_error,
        'vlm_backend': vlm_backend,
        'vlm_calls': vlm_stats.calls if vlm_stats else 0,
        'vlm_errors': vlm_stats.errors if vlm_stats else 0,
        'vlm_in_flight': vlm_stats.in_flight if vlm_stats else False,
        'vlm_latency_s': f'{vlm_stats.last_latency_s:.3f}' if vlm_stats else 'nan',
    }
    return {k: str(v) for k, v in values.items()}


def diagnostic_level(values: dict[str, str], rate: Rates) -> tuple[int, str]:
    """(level, message): ERROR when it cannot score; STALE/WARN when frames do not come
    or are dropped; a latched task failure is a value, not a fault of the node."""
    if values['cannot_score']:
        return DiagnosticStatus.ERROR, f'cannot score: {values["cannot_score"]}'
    if values['seconds_since_frame'] == 'never':
        return DiagnosticStatus.WARN, (
            f'no frame received on {values["input_topic"]}: check the topic name, its '
            'type (image_transport) and QoS')
    if float(values['seconds_since_frame']) > 2.0:
        return DiagnosticStatus.STALE, (
            f'no frame on {values["input_topic"]} for {values["seconds_since_frame"]} s')
    dropped, received = rate.dropped, rate.sent
    if received and dropped / received > MAX_DROPPED_FRACTION:
        return DiagnosticStatus.WARN, (
            f'cannot keep up: scoring {values["scored_hz"]} Hz of {values["input_hz"]} Hz '
            f'received ({dropped} of {received} camera frames dropped or lost before the '
            'node in the last second)')
    latched = ' (failure latched)' if values['failure_latched'] == 'True' else ''
    return DiagnosticStatus.OK, f'monitoring at {values["scored_hz"]} Hz{latched}'
