"""Which joint state belongs to a camera frame: the nearest in stamp within a slop, by name.

Camera and joint driver publish independently, so a frame's joint state may arrive a moment
before or after it. ``JointPairing`` keeps the recent states by stamp and, for a frame,
waits at most the slop for a state stamped at or after the frame while one is expected (a
publisher exists and has not been silent through several waits), then picks the nearest.
A robot whose arm and gripper publish their joints in messages of their own (one topic, two
publishers) has states that each name some of the joints: the states are kept by the joints
they name (a *source*), and each joint of the memory takes its position from the nearest
state naming it (``merge_nearest``); a source that names every joint is today's single
state, unchanged.
A new episode forgets the states received before it began: a recording played again after
``~/reset`` repeats the previous one's stamps, and its frames must not pair with the
previous episode's states. It has no ROS in it: the node feeds it from its subscription
callback. ``pair_nearest`` is the rule itself, for a frame whose nearest state of each source
is known: `fidel replay` applies it to the states a recording holds nearest each frame, so
bag frames are paired as live ones are.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass
import threading
import time
from typing import Callable, Sequence

import numpy as np

from fidel_ros.io.joint_states import HORIZON_S, JointSample, states_cover
from fidel_ros.io.stamps import CLOCKS_APART_S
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


def nearest_sample(stamp_ns: int, samples: Sequence[JointSample]) -> JointSample | None:
    """Of ``samples``, the one nearest in stamp to ``stamp_ns``; of two as near, the first
    given (callers give them earlier first). None when there is none."""
    return min(samples, key=lambda s: abs(int(s[0]) - int(stamp_ns)), default=None)


def merge_nearest(stamp_ns: int, nearest: Sequence[JointSample],
                  names: Sequence[str] | None) -> JointSample | None:
    """The one joint state a frame stamped ``stamp_ns`` takes from ``nearest``, the state
    nearest to it of each source (a set of joints that messages name together; earliest
    first, which decides between two as near).

    One source: its state, as received. Several (an arm and a gripper that publish apart):
    each joint of ``names`` (None: every joint a source names, in the order the sources
    first name them) takes its position from the nearest of the states naming it; the
    merged state's stamp is the farthest of those from the frame, so that the slop holds for
    every joint. A joint no source names is left out (``order_joints`` then says which).
    Raises ValueError for a state whose names and positions differ in number, or that names
    a joint it is chosen for twice."""
    return _merge(stamp_ns, nearest, names)[0]


def _merge(stamp_ns: int, nearest: Sequence[JointSample], names: Sequence[str] | None
           ) -> tuple[JointSample | None, dict[str, int]]:
    """merge_nearest's state, and the stamp each joint's position came from (empty for
    one source)."""
    if len(nearest) <= 1:
        return (nearest[0] if nearest else None), {}
    named = [sample for sample in nearest if sample[2]]
    if names is None:
        wanted: list[str] = []
        for sample in named:
            wanted += [name for name in sample[2] if name not in wanted]
    else:
        wanted = [str(name) for name in names]
    stamps: dict[str, int] = {}
    positions: list[float] = []
    for joint in wanted:
        chosen = nearest_sample(stamp_ns, [s for s in named if joint in s[2]])
        if chosen is None:
            continue
        state_ns, values, state_names = chosen
        values = np.asarray(values, np.float64).reshape(-1)
        if len(state_names) != values.size:
            raise ValueError(f'joint state has {len(state_names)} names but {values.size} '
                             'positions')
        if state_names.count(joint) > 1:
            raise ValueError(f'joint state names joints {[joint]} more than once')
        stamps[joint] = int(state_ns)
        positions.append(float(values[state_names.index(joint)]))
    if not stamps:
        return nearest_sample(stamp_ns, nearest), {}
    farthest = max(stamps.values(), key=lambda stamp: abs(stamp - int(stamp_ns)))
    return (farthest, np.asarray(positions, np.float64), tuple(stamps)), stamps


def pair_nearest(stamp_ns: int, nearest: Sequence[JointSample], slop_s: float,
                 names: Sequence[str] | None, size: int) -> Paired:
    """The joint state of a frame stamped ``stamp_ns`` from the state nearest to it of each
    source (``nearest``: stamp_ns, positions, joint names each; empty when there is none;
    ``merge_nearest``): used when within ``slop_s``, in the memory's joint order
    (``names``, ``size``), with finite positions; else None and why."""
    try:
        merged, stamps = _merge(stamp_ns, nearest, names)
    except ValueError as exc:
        return Paired(None, str(exc), 'names')
    if merged is None:
        return Paired(None, 'no joint state received', 'none')
    state_ns, positions, state_names = merged
    gap_s = abs(int(state_ns) - int(stamp_ns)) / 1e9
    if gap_s > slop_s:
        far = [joint for joint, stamp in stamps.items()
               if abs(stamp - int(stamp_ns)) / 1e9 > slop_s]
        which = f' for joints {", ".join(far[:6])}{", ..." if len(far) > 6 else ""}' \
            if far else ''
        clocks = ('; are the camera and the joint states stamped by two clocks (one '
                  'driver on use_sim_time, the other not)?' if gap_s >= CLOCKS_APART_S else '')
        return Paired(None, f'no joint state within joint_slop_s ({slop_s:g} s) of the frame'
                            f'{which} (nearest {gap_s:.3g} s away{clocks})', 'slop')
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
    no frame waits for a state nobody sends. States are kept per source (the joint names a
    message gives: an arm and a gripper that publish apart are two), each by stamp.
    Thread-safe: ``add`` runs on the subscription callback, ``pair`` on the scoring thread.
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
        self._sources: dict[tuple[str, ...], _Source] = {}
        self._futile_waits = 0
        self._added = 0
        self._without_positions = 0   # states received that carried no positions

    def add(self, stamp_ns: int, positions: np.ndarray, names: Sequence[str] = ()) -> None:
        """Keep one joint state (positions as received, names as the message gives them); one
        without positions (a driver that publishes velocities or efforts only) is counted, so
        that a frame without a state says why."""
        horizon = int(HORIZON_S * 1e9)
        key = tuple(str(n) for n in names)
        with self._cond:
            if np.asarray(positions).size == 0:
                self._without_positions += 1
                return
            newest = max((src.stamps[-1] for src in self._sources.values()), default=None)
            if newest is not None and stamp_ns < newest - horizon:
                self._sources = {}   # a new time base
            source = self._sources.setdefault(key, _Source())
            source.insert(int(stamp_ns), np.asarray(positions, np.float64).reshape(-1), key)
            newest = max(src.stamps[-1] for src in self._sources.values())
            for name, src in list(self._sources.items()):
                src.forget_before(newest - horizon)
                if not src.stamps:   # a source silent for the horizon is gone
                    del self._sources[name]
            self._futile_waits = 0
            self._added += 1
            self._cond.notify_all()

    def new_episode(self, received_before: float | None = None) -> None:
        """A new episode: forget the states received before ``received_before``
        (time.monotonic(); default: every state kept), which belong to the previous
        episode, and wait again for the first state even after futile waits."""
        with self._cond:
            for name, source in list(self._sources.items()):
                source.forget_received_before(received_before)
                if not source.stamps:
                    del self._sources[name]
            self._futile_waits = 0

    def pair(self, stamp_ns: int, running: Callable[[], bool] = lambda: True) -> Paired:
        """The state nearest to ``stamp_ns`` within the slop, in the memory's joint order.

        Waits up to the slop for a state stamped at or after the frame, of every source,
        while one is expected, so a state the driver sends just after its frame is paired
        with it.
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
            nearest = [sample for source in self._sources.values()
                       if (sample := source.nearest(stamp_ns)) is not None]
        if not nearest:  # none received: every state received is kept until a newer one
            none = 'no joint state received'
            if self._without_positions:
                none = (f'no joint state with positions received ({self._without_positions} '
                        'without: the joint state topic carries velocities or efforts only?)')
            elif self._publishers() == 0:
                none += ' (the joint state topic has no publisher)'
            return Paired(None, none, 'none')
        nearest.sort(key=lambda sample: sample[0])   # of two as near, the earlier
        return pair_nearest(stamp_ns, nearest, self.slop_s, self.names, self.size)

    def shared_joints(self) -> list[str]:
        """The joints of the memory (every joint, without names) that more than one source
        kept names: two drivers publishing one joint (a joint_state_publisher left running
        beside the robot's driver), whose positions are then taken from whichever is nearer
        in stamp. A source naming the same joints in another order is the same driver."""
        with self._cond:
            joint_sets = {frozenset(names) for names in self._sources}
        seen: set[str] = set()
        shared: set[str] = set()
        for joints in joint_sets:
            shared |= seen & joints
            seen |= joints
        return [name for name in (self.names or sorted(seen)) if name in shared]

    def _expected(self) -> bool:
        return self._futile_waits < MAX_FUTILE_WAITS and self._publishers() > 0

    def _has_state_from(self, stamp_ns: int) -> bool:
        """Every joint of the memory a source names has a state stamped at or after
        ``stamp_ns`` (fidel_ros.io.joint_states.states_cover: a source of other joints
        only, or of joints another source has sent already, is not waited for)."""
        after = {names for names, source in self._sources.items()
                 if source.stamps[-1] >= stamp_ns}
        return bool(self._sources) and states_cover(self._sources, after, self.names)


class _Source:
    """The kept states of one source (the messages naming one set of joints), by stamp."""

    def __init__(self) -> None:
        self.stamps: list[int] = []
        self.states: list[JointSample] = []
        self.arrivals: list[float] = []   # time.monotonic() when each state was added

    def insert(self, stamp_ns: int, positions: np.ndarray, names: tuple[str, ...]) -> None:
        i = bisect.bisect_right(self.stamps, stamp_ns)
        self.stamps.insert(i, stamp_ns)
        self.states.insert(i, (stamp_ns, positions, names))
        self.arrivals.insert(i, time.monotonic())

    def forget_before(self, stamp_ns: int) -> None:
        old = bisect.bisect_left(self.stamps, stamp_ns)
        if old:
            del self.stamps[:old], self.states[:old], self.arrivals[:old]

    def forget_received_before(self, received_before: float | None) -> None:
        keep = [] if received_before is None else [
            i for i, arrived in enumerate(self.arrivals) if arrived >= received_before]
        self.stamps = [self.stamps[i] for i in keep]
        self.states = [self.states[i] for i in keep]
        self.arrivals = [self.arrivals[i] for i in keep]

    def nearest(self, stamp_ns: int) -> JointSample | None:
        """The state kept nearest in stamp to ``stamp_ns`` (None when none is kept): of
        states with one stamp, the newest; of two as near, the earlier (as the bag reader
        picks, fidel_ros.io.bags)."""
        i = bisect.bisect_right(self.stamps, stamp_ns)
        near = [j for j in (i - 1, i) if 0 <= j < len(self.stamps)]
        if not near:
            return None
        return self.states[min(near, key=lambda j: abs(self.stamps[j] - stamp_ns))]
