"""The monitor's diagnostics: what it counts, and the values and level it reports on
/diagnostics, computed from those counts by pure functions."""

from __future__ import annotations

import collections
from dataclasses import dataclass, field
import math
import statistics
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
    without_joints: int = 0  # frames scored without a usable joint state (memory has joints)
    without_joints_reasons: collections.Counter = field(default_factory=collections.Counter)
    last_joint_reason: str = ''
    lost_by_stamp: int = 0
    last_error: str = ''
    last_skip: str = ''  # why the last skipped frame was skipped
    queue_age_s: float = float('nan')
    latencies: collections.deque = field(default_factory=lambda: collections.deque(maxlen=500))


# A gap in the header stamps of more than this many camera periods is a pause (the camera,
# or the robot's recording, stopped a while), not frames lost on the way; one of at least
# LOST_RATIO periods in a steady stream is lost frames once the stream is back at its period.
PAUSE_PERIODS = 10
LOST_RATIO = 1.5
# A jump in a publisher's sequence numbers larger than this is another publisher (the
# camera driver restarted), not lost frames.
MAX_SEQUENCE_GAP = 1000


class StampGaps:
    """The camera's period from the received header stamps, and the frames missing in them.

    Stamps alone cannot tell a frame that never arrived from a camera that changed its rate,
    so a gap of ``LOST_RATIO`` to ``PAUSE_PERIODS`` periods counts as frames lost only when
    the next gap is back at the period; when the next gap is long too, the camera has slowed
    down: a new period, nothing lost. A longer gap is a pause; a stamp before the previous
    one a new time base (a recording played again, a clock reset): the period is measured
    afresh. Frames a publisher sent that never reached the node are counted exactly by
    ``SequenceGaps`` and the middleware's message-lost event: those, not these, say whether
    the node keeps up.
    """

    def __init__(self, window: int = 9) -> None:
        self._gaps: collections.deque = collections.deque(maxlen=window)
        self._last_ns: int | None = None
        self._period: float | None = None
        self._pending = 0         # frames the previous gap lost, if the stream comes back
        self._pending_gap = 0
        self.pauses = 0
        self.new_periods = 0
        self.new_time_bases = 0

    @property
    def period_ns(self) -> float | None:
        """Median stamp gap of the recent frames (the camera's period), once known."""
        return self._period

    def _append(self, gap: int) -> None:
        self._gaps.append(gap)
        self._period = float(statistics.median(self._gaps)) if len(self._gaps) >= 3 else None

    def add(self, stamp_ns: int) -> int:
        """Record a received frame's stamp; returns how many frames are now known to be
        missing (those of the previous gap, confirmed by this frame's return to the
        period)."""
        last = self._last_ns
        if last is not None and stamp_ns == last:
            return 0  # the same stamp again: not a gap
        pending, self._pending = self._pending, 0
        self._last_ns = stamp_ns
        if last is None:
            return 0
        if stamp_ns < last:  # a new time base
            self._gaps.clear()
            self._period = None
            self.new_time_bases += 1
            return 0
        gap = stamp_ns - last
        period = self._period
        if period is None or period <= 0:
            self._append(gap)
            return 0
        ratio = gap / period
        if ratio < LOST_RATIO:
            self._append(gap)  # a faster camera: the median follows within a few frames
            # back at the period: the previous gap lost frames; much faster: it did not
            return pending if ratio >= 0.5 else 0
        if ratio > PAUSE_PERIODS:
            self.pauses += 1
            return 0
        if pending:  # two long gaps in a row: the camera's new period
            self._gaps.clear()
            self._append(self._pending_gap)
            self._append(gap)
            self.new_periods += 1
            return 0
        self._pending, self._pending_gap = max(1, int(round(ratio)) - 1), gap
        return 0

    def frames_between(self, earlier_ns: int | None, later_ns: int) -> int | None:
        """Camera frames from ``earlier_ns`` to ``later_ns`` (>= 1), or None if unknown."""
        period = self.period_ns
        if earlier_ns is None or later_ns <= earlier_ns or not period:
            return None
        return max(1, int(round((later_ns - earlier_ns) / period)))


class SequenceGaps:
    """Frames a publisher sent that never reached the subscription's callback, from the
    publication sequence number the middleware gives each message (rmw_fastrtps and
    rmw_cyclonedds do): lost on the network or overwritten in the subscription's queue.
    Only with one publisher (several interleave their numbers); a restart of the numbers
    is another publisher."""

    def __init__(self) -> None:
        self._last: int | None = None
        self.lost = 0

    def add(self, sequence: int | None, publishers: int) -> int:
        """Record a message's sequence number; returns the messages missing before it."""
        if sequence is None or publishers != 1:
            self._last = None
            return 0
        last, self._last = self._last, int(sequence)
        if last is None or sequence <= last or sequence - last - 1 > MAX_SEQUENCE_GAP:
            return 0
        missing = int(sequence) - last - 1
        self.lost += missing
        return missing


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
    skipped: int = 0
    without_joints: int = 0


@dataclass(frozen=True)
class Rates:
    """Input and scoring rates since the previous tally, and the camera frames dropped or
    lost before the node in that window out of those the camera sent."""

    input_hz: float = math.nan
    scored_hz: float = math.nan
    dropped: int = 0
    sent: int = 0
    received: int = 0
    skipped: int = 0
    scored: int = 0
    without_joints: int = 0


def rates(previous: FrameTally | None, current: FrameTally) -> Rates:
    """Rates between two tallies (NaN and an empty window without an earlier one)."""
    if previous is None or current.time_s <= previous.time_s:
        return Rates()
    dt = current.time_s - previous.time_s
    lost_now = current.lost - previous.lost
    received, scored = current.received - previous.received, current.scored - previous.scored
    return Rates(received / dt, scored / dt,
                 current.dropped - previous.dropped + lost_now, received + lost_now,
                 received, current.skipped - previous.skipped, scored,
                 current.without_joints - previous.without_joints)


def diagnostic_values(counters: Counters, tally: FrameTally, rate: Rates, *, state: str,
                      input_topic: str, lost_before_node: int, stamps: StampGaps,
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
        'lost_by_stamp': c.lost_by_stamp,
        'camera_period_s': ('unknown' if stamps.period_ns is None else
                            f'{stamps.period_ns / 1e9:.4f}'),
        'camera_pauses': stamps.pauses, 'camera_new_periods': stamps.new_periods,
        'camera_new_time_bases': stamps.new_time_bases,
        'without_joints': c.without_joints,
        'without_joints_reasons': ', '.join(f'{k}: {v}' for k, v in
                                            sorted(c.without_joints_reasons.items())),
        'last_joint_reason': c.last_joint_reason,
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
        'last_error': c.last_error, 'last_skip_reason': c.last_skip,
        'vlm_backend': vlm_backend,
        'vlm_calls': vlm_stats.calls if vlm_stats else 0,
        'vlm_errors': vlm_stats.errors if vlm_stats else 0,
        'vlm_in_flight': vlm_stats.in_flight if vlm_stats else False,
        'vlm_latency_s': f'{vlm_stats.last_latency_s:.3f}' if vlm_stats else 'nan',
    }
    return {k: str(v) for k, v in values.items()}


def diagnostic_level(values: dict[str, str], rate: Rates) -> tuple[int, str]:
    """(level, message): ERROR when it cannot score; STALE/WARN when frames do not come,
    are dropped or are skipped (while they last: in the window ``rate`` covers); a latched
    task failure is a value, not a fault of the node."""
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
    if rate.skipped > 0:
        return DiagnosticStatus.WARN, (
            f'skipping frames: {rate.skipped} of {rate.received} received in the last '
            f'second not scored ({values["skip_reasons"]}); last: {values["last_skip_reason"]}')
    if rate.without_joints > 0:
        return DiagnosticStatus.WARN, (
            f'{rate.without_joints} of {rate.scored} frames scored in the last second without '
            f'a joint state (the memory was built with them): {values["last_joint_reason"]}')
    latched = ' (failure latched)' if values['failure_latched'] == 'True' else ''
    return DiagnosticStatus.OK, f'monitoring at {values["scored_hz"]} Hz{latched}'
