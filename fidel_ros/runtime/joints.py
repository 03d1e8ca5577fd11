"""Which joint state belongs to a camera frame: the nearest in stamp within a slop, by name.

Camera and joint driver publish independently, so a frame's joint state may arrive a moment
before or after it. ``JointPairing`` keeps the recent states by stamp and, for a frame,
waits at most the slop for a state stamped at or after the frame while one is expected (a
publisher exists and has not been silent through several waits), then picks the nearest.
A new episode forgets the states received before it began: a recording played again after
``~/reset`` repeats the previous one's stamps, and its frames must not pair with the
previous episode's states. It has no ROS in it: the node feeds it from its subscription
callback.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass
import math
import threading
import time
from typing import Callable, Sequence

import numpy as np

# States older than this behind the newest are forgotten; a state stamped further back than
# this starts a new time base (a recording played again, a clock reset): the rest are dropped.
HORIZON_S = 2.0
# Waits in a row that saw no state at all before the pairing stops waiting for one (a
# publisher that exists but does not publish); any state re-arms it, as does a new episode.
MAX_FUTILE_WAITS = 3


@dataclass(frozen=True)
class Paired:
    """The joint state of one frame in the memory's joint order, or None and why not.

    ``kind`` names the reason for counting: 'none' (no joint state received at all),
    'slop' (none within joint_slop_s of the frame), 'names' (the state lacks joints of the
    memory, or its sizes differ) or 'nan' (NaN or infinite positions).
    """

    positions: np.ndarray | None
    reason: str = ''
    kind: str = ''


def finite_joints(positions: np.ndarray | None, names: Sequence[str] | None = None
                  ) -> Paired:
    """``positions`` as a usable joint state, or None when they hold NaN or infinite values
    (a frame with such a state is scored without one, live and in replay alike)."""
    if positions is None:
        return Paired(None, 'no joint state', 'none')
    positions = np.asarray(positions, np.float64).reshape(-1)
    bad = ~np.isfinite(positions)
    if not bad.any():
        return Paired(positions)
    indices = [int(i) for i in np.flatnonzero(bad)]
    which = ([str(names[i]) for i in indices] if names and len(names) == positions.size
             else [f'#{i}' for i in indices])
    return Paired(None, f'joint state holds NaN or infinite positions (joints '
                        f'{", ".join(which[:6])}{", ..." if len(which) > 6 else ""})', 'nan')


def order_joints(positions: np.ndarray, names: Sequence[str],
                 expected: Sequence[str] | None, size: int) -> np.ndarray:
    """Positions in the memory's joint order (by name when both sides name them).

    Raises ValueError saying which joints are missing or why the sizes differ.
    """
    if expected and names:
        if len(names) != positions.size:
            raise ValueError(f'joint state has {len(names)} names but {positions.size} '
                             'positions')
        index = {name: i for i, name in enumerate(names)}
        missing = [name for name in expected if name not in index]
        if missing:
            raise ValueError(f'joint state lacks joints {missing} of the memory')
        return positions[[index[name] for name in expected]]
    if positions.size != size:
        raise ValueError(f'joint state has {positions.size} positions, the memory {size}')
    return positions


class JointPairing:
    """Recent joint states by stamp; ``pair`` gives the one that belongs to a frame.

    ``names``/``size``: the memory's joint names (or None) and joint count. ``publishers``
    says how many publishers the joint topic has (the node's subscription count), so that
    no frame waits for a state nobody sends. Thread-safe: ``add`` runs on the subscription
    callback, ``pair`` on the scoring thread.
    """

    def __init__(self, slop_s: float, names: Sequence[str] | None, size: int,
                 publishers: Callable[[], int] = lambda: 1,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.slop_ns = int(round(slop_s * 1e9))
        self.names = list(names) if names else None
        self.size = int(size)
        self._publishers = publishers
        self._clock = clock
        self._cond = threading.Condition()
        self._stamps: list[int] = []
        self._states: list[tuple[np.ndarray, tuple[str, ...]]] = []
        self._arrivals: list[float] = []   # time.monotonic() when each state was added
        self._futile_waits = 0
        self._added = 0

    def add(self, stamp_ns: int, positions: np.ndarray, names: Sequence[str] = ()) -> None:
        """Keep one joint state (positions as received, names as the message gives them)."""
        horizon = int(HORIZON_S * 1e9)
        with self._cond:
            if self._stamps and stamp_ns < self._stamps[-1] - horizon:
                self._stamps, self._states, self._arrivals = [], [], []   # a new time base
            i = bisect.bisect_right(self._stamps, stamp_ns)
            self._stamps.insert(i, int(stamp_ns))
            self._states.insert(i, (np.asarray(positions, np.float64).reshape(-1),
                                    tuple(str(n) for n in names)))
            self._arrivals.insert(i, time.monotonic())
            old = bisect.bisect_left(self._stamps, self._stamps[-1] - horizon)
            if old:
                del self._stamps[:old], self._states[:old], self._arrivals[:old]
            self._futile_waits = 0
            self._added += 1
            self._cond.notify_all()

    def new_episode(self, received_before: float | None = None) -> None:
        """A new episode: forget the states received before ``received_before``
        (time.monotonic(); default: every state kept), which belong to the previous
        episode, and wait again for the first state even after futile waits."""
        with self._cond:
            keep = [] if received_before is None else [
                i for i, arrived in enumerate(self._arrivals) if arrived >= received_before]
            self._stamps = [self._stamps[i] for i in keep]
            self._states = [self._states[i] for i in keep]
            self._arrivals = [self._arrivals[i] for i in keep]
            self._futile_waits = 0

    def pair(self, stamp_ns: int, running: Callable[[], bool] = lambda: True) -> Paired:
        """The state nearest to ``stamp_ns`` within the slop, in the memory's joint order.

        Waits up to the slop for a state stamped at or after the frame while one is
        expected, so a state the driver sends just after its frame is paired with it.
        """
        with self._cond:
            if self._expected() and not self._has_state_from(stamp_ns):
                deadline = self._clock() + self.slop_ns / 1e9
                added = self._added
                while not self._has_state_from(stamp_ns) and running():
                    left = deadline - self._clock()
                    if left <= 0:
                        break
                    self._cond.wait(left)
                if self._added == added:
                    self._futile_waits += 1
            nearest = self._nearest(stamp_ns)
            gap_s = self._gap_s(stamp_ns)
            received = self._added
        if nearest is None:
            if not received:
                none = 'no joint state received'
                if self._publishers() == 0:
                    none += ' (the joint state topic has no publisher)'
                return Paired(None, none, 'none')
            return Paired(None, f'no joint state within joint_slop_s '
                                f'({self.slop_ns / 1e9:g} s) of the frame (nearest '
                                f'{gap_s:.3g} s away)', 'slop')
        positions, names = nearest
        try:
            ordered = order_joints(positions, names, self.names, self.size)
        except ValueError as exc:
            return Paired(None, str(exc), 'names')
        return finite_joints(ordered, self.names)

    def _expected(self) -> bool:
        return self._futile_waits < MAX_FUTILE_WAITS and self._publishers() > 0

    def _has_state_from(self, stamp_ns: int) -> bool:
        return bool(self._stamps) and self._stamps[-1] >= stamp_ns

    def _gap_s(self, stamp_ns: int) -> float:
        """Seconds from the frame to the nearest state kept (inf when none is)."""
        if not self._stamps:
            return math.inf
        i = bisect.bisect_left(self._stamps, stamp_ns)
        return min(abs(self._stamps[j] - stamp_ns) for j in (i - 1, i)
                   if 0 <= j < len(self._stamps)) / 1e9

    def _nearest(self, stamp_ns: int) -> tuple[np.ndarray, tuple[str, ...]] | None:
        i = bisect.bisect_left(self._stamps, stamp_ns)
        best, best_gap = None, math.inf
        for j in (i - 1, i):
            if 0 <= j < len(self._stamps):
                gap = abs(self._stamps[j] - stamp_ns)
                if gap < best_gap:
                    best, best_gap = j, gap
        if best is None or best_gap > self.slop_ns:
            return None
        return self._states[best]
