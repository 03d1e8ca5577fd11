"""Which joint state belongs to a camera frame: the nearest in stamp within a slop, by name.

Camera and joint driver publish independently, so a frame's joint state may arrive a moment
before or after it. ``JointPairing`` keeps the recent states by stamp and, for a frame,
waits at most the slop for a state stamped at or after the frame while one is expected (a
publisher exists and has not been silent through several waits), then picks the nearest.
A new episode forgets the states received before it began: a recording played again after
``~/reset`` repeats the previous one's stamps, and its frames must not pair with the
previous episode's states. It has no ROS in it: the node feeds it from its subscription
callback. ``pair_nearest`` is the rule itself, for a frame whose nearest state is known:
`fidel replay` applies it to the state a recording holds nearest each frame, so bag frames
are paired as live ones are.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass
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
        # a name whose last index is not this one is named again later
        twice = sorted({name for i, name in enumerate(names) if index[name] != i}
                       & set(expected))
        if twice:  # which of the two positions is the joint's? neither is taken
            raise ValueError(f'joint state names joints {twice} more than once')
        missing = [name for name in expected if name not in index]
        if missing:
            raise ValueError(f'joint state lacks joints {missing} of the memory')
        return positions[[index[name] for name in expected]]
    if positions.size != size:
        raise ValueError(f'joint state has {positions.size} positions, the memory {size}')
    return positions


def pair_nearest(stamp_ns: int, nearest: tuple[int, np.ndarray, Sequence[str]] | None,
                 slop_s: float, names: Sequence[str] | None, size: int) -> Paired:
    """The joint state of a frame stamped ``stamp_ns`` from the state nearest to it in stamp
    (``nearest``: stamp_ns, positions, joint names; None when there is none): used when
    within ``slop_s``, in the memory's joint order (``names``, ``size``), with finite
    positions; else None and why."""
    if nearest is None:
        return Paired(None, 'no joint state received', 'none')
    state_ns, positions, state_names = nearest
    gap_s = abs(int(state_ns) - int(stamp_ns)) / 1e9
    if gap_s > slop_s:
        return Paired(None, f'no joint state within joint_slop_s ({slop_s:g} s) of the frame '
                            f'(nearest {gap_s:.3g} s away)', 'slop')
    try:
        ordered = order_joints(np.asarray(positions, np.float64).reshape(-1),
                               list(state_names), names, size)
    except ValueError as exc:
        return Paired(None, str(exc), 'names')
    return finite_joints(ordered, names)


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
        self.slop_s = float(slop_s)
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
        self._without_positions = 0   # states received that carried no positions

    def add(self, stamp_ns: int, positions: np.ndarray, names: Sequence[str] = ()) -> None:
        """Keep one joint state (positions as received, names as the message gives them); one
        without positions (a driver that publishes velocities or efforts only) is counted, so
        that a frame without a state says why."""
        horizon = int(HORIZON_S * 1e9)
        with self._cond:
            if np.asarray(positions).size == 0:
                self._without_positions += 1
                return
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
                deadline = self._clock() + self.slop_s
                added = self._added
                while not self._has_state_from(stamp_ns) and running():
                    left = deadline - self._clock()
                    if left <= 0:
                        break
                    self._cond.wait(left)
                if self._added == added:
                    self._futile_waits += 1
            nearest = self._nearest(stamp_ns)
        if nearest is None:  # none received: every state received is kept until a newer one
            none = 'no joint state received'
            if self._without_positions:
                none = (f'no joint state with positions received ({self._without_positions} '
                        'without: the joint state topic carries velocities or efforts only?)')
            elif self._publishers() == 0:
                none += ' (the joint state topic has no publisher)'
            return Paired(None, none, 'none')
        return pair_nearest(stamp_ns, nearest, self.slop_s, self.names, self.size)

    def _expected(self) -> bool:
        return self._futile_waits < MAX_FUTILE_WAITS and self._publishers() > 0

    def _has_state_from(self, stamp_ns: int) -> bool:
        return bool(self._stamps) and self._stamps[-1] >= stamp_ns

    def _nearest(self, stamp_ns: int) -> tuple[int, np.ndarray, tuple[str, ...]] | None:
        """The state kept nearest in stamp to ``stamp_ns`` (None when none is kept): of
        states with one stamp, the newest; of two as near, the earlier (as the bag reader
        picks, fidel_ros.io.bags)."""
        i = bisect.bisect_right(self._stamps, stamp_ns)
        near = [j for j in (i - 1, i) if 0 <= j < len(self._stamps)]
        if not near:
            return None
        best = min(near, key=lambda j: abs(self._stamps[j] - stamp_ns))
        return (self._stamps[best], *self._states[best])
