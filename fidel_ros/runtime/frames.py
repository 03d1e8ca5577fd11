"""Frame accounting: what became of every camera frame the monitor received. No ROS here.

One ``FrameAccounting`` per camera (the node has one camera; each camera of a node with
several gets its own). The subscription's callback hands it each frame (``receive``: the
frame's time by the stamp rule, the camera's period, the frames lost before the node) and
it keeps the newest in a one-slot mailbox; the scoring thread takes that frame (``take``; a
frame overwritten before it was taken is dropped) and says what became of it: skipped (why),
usable (the idle-reset rule), how many camera frames elapsed since the last scored one (what
the temporal alignment is told), scored, with or without its joint state. ``report`` gives
the counts /diagnostics shows. ``EpisodeStamps`` counts the stamps of an episode that were
zero, repeated or went backwards: `fidel replay` applies it to a recording's frames too.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field, replace
import math
import threading
import time
from typing import Any

from fidel_ros.io.stamps import message_time
from fidel_ros.runtime.gaps import SequenceGaps, StampGaps


class Mailbox:
    """One slot holding the newest item; putting over an unread item counts it as dropped."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: Any = None
        self.received = 0
        self.dropped = 0

    def put(self, item: Any) -> None:
        with self._cond:
            self.received += 1
            if self._item is not None:
                self.dropped += 1
            self._item = item
            self._cond.notify()

    def take(self, timeout: float) -> Any:
        """The newest item (removing it), or None after ``timeout`` seconds."""
        with self._cond:
            if self._item is None:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            return item

    def clear(self) -> None:
        """Drop the unread item, if any (counted as dropped)."""
        with self._cond:
            if self._item is not None:
                self.dropped += 1
                self._item = None

    def wake(self) -> None:
        with self._cond:
            self._cond.notify_all()


class EpisodeStamps:
    """Header stamps of an episode's scored frames that were zero (unset: the frame has its
    receive time instead, fidel_ros.io.stamps), the previous frame's again, or before it.

    The rule the node and `fidel replay` share: such a frame is scored like any other, on
    the time the stamp rule gives it, and counted here. A repeated or backward stamp gives
    the temporal alignment no time to advance by, so it advances by the camera frames that
    elapsed instead (fidel_ros.core.detection.scoring); joint states pair by that time.
    """

    def __init__(self) -> None:
        self.zero = 0
        self.repeated = 0
        self.backwards = 0
        self._last_ns: int | None = None

    def add(self, stamp_ns: int, unstamped: bool) -> str:
        """Count one scored frame's stamp; returns what was wrong with it ('zero',
        'repeated', 'backwards'), '' when nothing was."""
        last, self._last_ns = self._last_ns, int(stamp_ns)
        if unstamped:
            self.zero += 1
            return 'zero'
        if last is not None and stamp_ns == last:
            self.repeated += 1
            return 'repeated'
        if last is not None and stamp_ns < last:
            self.backwards += 1
            return 'backwards'
        return ''


# What each kind of EpisodeStamps is, for a log line ("scoring a frame with ...")
STAMP_PROBLEMS = {
    'zero': 'a zero header stamp (unset): the time it was received stands in; have the camera '
            'driver stamp its frames',
    'repeated': "the previous frame's header stamp again",
    'backwards': "a header stamp before the previous frame's",
}


@dataclass(frozen=True)
class Received:
    """A frame as the subscription received it: the message, its time by the stamp rule
    (and whether its stamp was unset), and when it came (node clock; time.monotonic)."""

    msg: Any
    stamp_ns: int
    unstamped: bool
    received_ns: int
    received_at: float


@dataclass
class FrameCounts:
    """What became of the frames received: scored, skipped (by kind), scored without a
    joint state (by kind), and the frames missing in the stamps."""

    scored: int = 0
    skipped: int = 0
    skip_reasons: collections.Counter = field(default_factory=collections.Counter)
    last_skip: str = ''
    without_joints: int = 0
    without_joints_reasons: collections.Counter = field(default_factory=collections.Counter)
    last_joint_reason: str = ''
    lost_by_stamp: int = 0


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


@dataclass(frozen=True)
class FrameReport:
    """The counts of one camera at one instant, for /diagnostics."""

    tally: FrameTally
    rate: Rates
    counts: FrameCounts
    camera_period_ns: float | None
    camera_pauses: int
    camera_new_periods: int
    camera_new_time_bases: int
    stamps_zero: int            # in the current episode
    stamps_repeated: int
    stamps_backwards: int
    seconds_since_frame: float | None


class FrameAccounting:
    """One camera's frames, from the subscription to the scoring thread (see the module
    docstring). Thread-safe: ``receive`` and ``message_lost`` run on the subscription's
    callbacks, the rest on the scoring thread but ``new_episode`` (a reset) and ``report``.
    ``idle_reset_s``: a usable frame after more than this many seconds without one starts
    a new episode (0: never)."""

    def __init__(self, idle_reset_s: float = 0.0) -> None:
        self.idle_reset_s = float(idle_reset_s)
        self.mailbox = Mailbox()
        self._lock = threading.Lock()
        self._counts = FrameCounts()
        self._gaps = StampGaps()
        self._sequence = SequenceGaps()
        self._stamps = EpisodeStamps()
        self._lost_in_transport = 0
        self._last_rx_ns: int | None = None       # node clock: the last frame received
        self._last_usable_ns: int | None = None   # the last frame that decoded
        self._last_scored_rx_ns: int | None = None  # node clock: the last frame scored
        self._active_since_ns: int | None = None
        self._last_scored_ns: int | None = None   # stamp of the episode's last scored frame
        self._missed_at_score: int | None = None  # None: no frame scored in this episode
        self._in_episode = 0
        self._tally: FrameTally | None = None

    # -- the subscription's callbacks ------------------------------------------------------

    def receive(self, msg: Any, header_ns: int, now_ns: int, sequence: int | None = None,
                publishers: int = 0) -> None:
        """A frame arrived at ``now_ns`` (node clock) with header stamp ``header_ns`` and,
        when the middleware gives one, its publication ``sequence`` number (``publishers``:
        how many publishers the subscription has)."""
        stamp, unstamped = message_time(header_ns, now_ns)
        with self._lock:
            self._counts.lost_by_stamp += self._gaps.add(stamp)
            self._sequence.add(sequence, publishers)
            self._last_rx_ns = now_ns
        self.mailbox.put(Received(msg, stamp, unstamped, now_ns, time.monotonic()))

    def message_lost(self, count: int) -> None:
        """The middleware lost ``count`` frames before the callback (its queue was full)."""
        with self._lock:
            self._lost_in_transport += int(count)

    # -- the scoring thread ----------------------------------------------------------------

    def take(self, timeout: float) -> Received | None:
        """The newest frame received, or None after ``timeout`` seconds."""
        return self.mailbox.take(timeout)

    def skip(self, kind: str, reason: str) -> None:
        """A frame that is not scored: ``kind`` (encoding, size, empty, corrupt, invalid,
        error) and why."""
        with self._lock:
            self._counts.skipped += 1
            self._counts.skip_reasons[kind] += 1
            self._counts.last_skip = reason

    def usable(self, frame: Received) -> float | None:
        """A frame decoded and fit to score. The idle-reset rule: returns the seconds
        without a usable frame before it when they start a new episode (more than
        ``idle_reset_s``), else None."""
        with self._lock:
            last, self._last_usable_ns = self._last_usable_ns, frame.received_ns
        silence_ns = None if last is None else frame.received_ns - last
        if self.idle_reset_s > 0 and silence_ns is not None and \
                silence_ns > self.idle_reset_s * 1e9:
            return silence_ns / 1e9
        return None

    def elapsed(self, stamp_ns: int) -> int:
        """Camera frames since the episode's previous scored frame, for the frame stamped
        ``stamp_ns`` about to be scored: from the stamps against the camera's measured
        period when both are known, else 1 plus the frames dropped, lost or skipped in
        between (1 for an episode's first frame)."""
        with self._lock:
            missed = self.mailbox.dropped + self._lost_before_node() + self._counts.skipped
            previous, self._missed_at_score = self._missed_at_score, missed
            counted = 1 if previous is None else 1 + max(0, missed - previous)
            last, self._last_scored_ns = self._last_scored_ns, stamp_ns
            by_stamp = None if previous is None else self._gaps.frames_between(last, stamp_ns)
        return by_stamp if by_stamp is not None else counted

    def scored(self, stamp_ns: int, unstamped: bool) -> tuple[int, str]:
        """The frame last found ``usable`` was scored, and the silence of ``silent_s``
        restarts at its arrival. Returns its number in the episode (1 for the first) and
        what was wrong with its stamp (EpisodeStamps.add) when it is the episode's first
        stamp wrong so ('' otherwise: the node says each kind once per episode)."""
        with self._lock:
            self._last_scored_rx_ns = self._last_usable_ns
            self._counts.scored += 1
            self._in_episode += 1
            kind = self._stamps.add(stamp_ns, unstamped)
            first = kind and getattr(self._stamps, kind) == 1
            return self._in_episode, kind if first else ''

    def without_joints(self, kind: str, reason: str) -> None:
        """A frame scored without a usable joint state (fidel_ros.runtime.joints.Paired)."""
        with self._lock:
            self._counts.without_joints += 1
            self._counts.without_joints_reasons[kind or 'other'] += 1
            self._counts.last_joint_reason = reason

    # -- episodes and activity ---------------------------------------------------------------

    def new_episode(self) -> None:
        """A new episode: elapsed frames, frame numbers and stamp counts start again."""
        with self._lock:
            self._missed_at_score = None
            self._in_episode = 0
            self._stamps = EpisodeStamps()

    def activate(self, now_ns: int) -> None:
        """Scoring starts (again) at ``now_ns``: a frame left from before is dropped, and the
        silence (``silent_s``) is counted from now."""
        self.mailbox.clear()
        with self._lock:
            self._active_since_ns = now_ns
            self._last_usable_ns = self._last_scored_rx_ns = None

    def restart_silence(self, now_ns: int) -> None:
        """Count the silence from ``now_ns`` (a reset while active)."""
        with self._lock:
            if self._active_since_ns is not None:
                self._active_since_ns = now_ns
                self._last_usable_ns = self._last_scored_rx_ns = None

    def silent_s(self, now_ns: int) -> float | None:
        """Seconds since the last frame scored (or since scoring started), None before: a
        frame that decodes but fails in the decision path is no usable frame. On the node
        clock: one that had not started (sim time before the first /clock reads 0) or that
        went back (a simulator reset) counts the silence from now."""
        with self._lock:
            since = self._last_scored_rx_ns or self._active_since_ns
            if since is not None and (since == 0 or since > now_ns):
                since = self._active_since_ns = now_ns
                self._last_scored_rx_ns = None
        return None if since is None else (now_ns - since) / 1e9

    # -- reports -----------------------------------------------------------------------------

    def _lost_before_node(self) -> int:
        """Frames the camera sent that never reached the callback: the middleware's count
        (its message-lost event, the publication sequence numbers; the larger)."""
        return max(self._lost_in_transport, self._sequence.lost)

    def report(self, now_ns: int) -> FrameReport:
        """The counts now, and the rates since the previous report."""
        with self._lock:
            # Frames the camera sent that never reached the callback (the middleware says
            # so) are frames the node could not keep up with, too; gaps in the stamps are
            # not (a slower or paused camera leaves them as well).
            counts = replace(self._counts, skip_reasons=collections.Counter(
                self._counts.skip_reasons), without_joints_reasons=collections.Counter(
                self._counts.without_joints_reasons))
            tally = FrameTally(time.monotonic(), self.mailbox.received, counts.scored,
                               self.mailbox.dropped, self._lost_before_node(),
                               counts.skipped, counts.without_joints)
            previous, self._tally = self._tally, tally
            if self._last_rx_ns is not None and self._last_rx_ns > now_ns:
                self._last_rx_ns = now_ns  # the clock went back: count from now
            since = self._last_rx_ns
            gaps, stamps = self._gaps, self._stamps
            return FrameReport(
                tally, rates(previous, tally), counts, gaps.period_ns, gaps.pauses,
                gaps.new_periods, gaps.new_time_bases, stamps.zero, stamps.repeated,
                stamps.backwards, None if since is None else (now_ns - since) / 1e9)
