"""Frame sets: the cameras' frames of one moment, paired by stamp. No ROS here.

One rule, for `fidel build-memory`, `fidel calibrate`, `fidel replay` and the node
(docs/method.md, step 14): a frame of the first camera anchors a frame set, and every other
camera gives it its frame nearest in stamp within the slop (``frame_slop_s``; of two as
near, the earlier), as a frame's joint state is paired (fidel_ros.runtime.joints). A frame
set is scored when every camera has a frame within the slop of the anchor; an anchor that
lacks one is not scored, nor is a frame no set took, and both are counted per camera with
why (``CameraCounts``): never silently lost. So a frame is never paired with another
camera's frame of another moment (further than the slop from it), whatever the cameras'
rates and offsets; a frame may join two sets (a slower camera's, to two anchors), as a
joint state may pair with two frames.

``FrameSetPairing`` applies the rule to frames as they come, each camera's in stamp order
(a bag's topics read side by side, a LeRobot episode's cameras, the node's subscriptions):
an anchor is decided once every other camera has a frame stamped at or after the anchor
(its later frames are further from the anchor, so nothing nearer can come) or its stream
ended (``finish``); ``max_pending`` bounds what is held for a camera that stays silent (its
anchors are then decided without it).
``paired_frame_sets`` pairs whole streams (iterables of frames with a ``stamp_ns``), lazily.
"""

from __future__ import annotations

import bisect
import heapq
from collections import deque
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from fidel_ros.errors import DecisionError
from fidel_ros.io.stamps import CLOCKS_APART_S

# Anchors held while another camera's next frame is awaited, and frames held per camera
# while no anchor comes, before they are decided (counted) without it.
MAX_PENDING = 64


class FrameSetError(DecisionError, ValueError):
    """Cameras or a slop the pairing cannot work with."""


@dataclass(frozen=True)
class FrameSet:
    """The cameras' frames of one moment: ``frames`` by camera name, in the cameras' order;
    ``stamp_ns`` is the first camera's frame's (the frame set's time: its joint state is
    paired by it)."""

    stamp_ns: int
    frames: dict[str, Any]


@dataclass
class CameraCounts:
    """What became of one camera's frames: ``received``; ``paired``, in at least one frame
    set; ``unpaired``, in none (``last_reason`` says why the last one was not); ``missing``,
    anchors of the first camera that no frame of this camera was within the slop of."""

    received: int = 0
    paired: int = 0
    unpaired: int = 0
    missing: int = 0
    last_reason: str = ''


@dataclass
class _Held:
    stamp_ns: int
    item: Any
    used: bool = False


@dataclass
class _Stream:
    held: list[_Held] = field(default_factory=list)   # by stamp
    latest_ns: int | None = None
    ended: bool = False


class FrameSetPairing:
    """Pairs the cameras' frames into frame sets by the rule of the module docstring.

    ``cameras``: the names, the first anchoring; ``slop_s``: the largest stamp gap of a
    frame set's frames. ``add`` takes one camera's next frame and returns the frame sets it
    completed, oldest first; ``finish`` ends every stream. Not thread-safe: one caller.
    """

    def __init__(self, cameras: Sequence[str], slop_s: float,
                 max_pending: int = MAX_PENDING) -> None:
        if not cameras or len(set(cameras)) != len(cameras):
            raise FrameSetError(f'a frame set needs cameras of distinct names; got '
                                f'{list(cameras)}')
        if not slop_s >= 0:
            raise FrameSetError(f'the frame slop must be >= 0 s; got {slop_s!r}')
        self.cameras = tuple(cameras)
        self.slop_ns = int(round(float(slop_s) * 1e9))
        self.slop_s = float(slop_s)
        self.max_pending = int(max_pending)
        self.counts = {name: CameraCounts() for name in self.cameras}
        self._anchors: deque[_Held] = deque()
        self._last_anchor_ns: int | None = None  # the last anchor decided
        self._streams = {name: _Stream() for name in self.cameras[1:]}

    def add(self, camera: str, stamp_ns: int, item: Any) -> list[FrameSet]:
        """One frame of ``camera`` stamped ``stamp_ns``; the frame sets now decided."""
        if camera not in self.counts:
            raise FrameSetError(f'no camera {camera!r}; the cameras are '
                                f'{", ".join(self.cameras)}')
        self.counts[camera].received += 1
        held = _Held(int(stamp_ns), item)
        if camera == self.cameras[0]:
            self._anchors.append(held)
        else:
            stream = self._streams[camera]
            bisect.insort(stream.held, held, key=lambda h: h.stamp_ns)
            stream.latest_ns = held.stamp_ns if stream.latest_ns is None \
                else max(stream.latest_ns, held.stamp_ns)
        return self._decide(final=False)

    def finish(self) -> list[FrameSet]:
        """Every stream ended: decide what is held (frames no set took are counted)."""
        for stream in self._streams.values():
            stream.ended = True
        sets = self._decide(final=True)
        for name, stream in self._streams.items():
            for held in stream.held:
                self._drop(name, held)
            stream.held = []
        return sets

    def new_episode(self) -> None:
        """Start again (a new episode): what is held is decided, the counts kept."""
        self.finish()
        self._last_anchor_ns = None
        self._streams = {name: _Stream() for name in self.cameras[1:]}

    def _ready(self, anchor: _Held) -> bool:
        """Whether no frame nearer to ``anchor`` than those held can still come: every other
        camera has one stamped at or after it (a camera's frames come in stamp order)."""
        return all(s.ended or (s.latest_ns is not None and s.latest_ns >= anchor.stamp_ns)
                   for s in self._streams.values())

    def _decide(self, final: bool) -> list[FrameSet]:
        sets = []
        while self._anchors and (final or self._ready(self._anchors[0])
                                 or len(self._anchors) > self.max_pending):
            sets += self._pair(self._anchors.popleft())
        self._forget_old()
        return sets

    def _pair(self, anchor: _Held) -> list[FrameSet]:
        self._last_anchor_ns = anchor.stamp_ns
        chosen: dict[str, _Held] = {}
        lacking = []
        for name, stream in self._streams.items():
            near = self._nearest(stream.held, anchor.stamp_ns)
            if near is None:
                lacking.append(name)
            else:
                chosen[name] = near
        if lacking:
            for name in lacking:
                self.counts[name].missing += 1
            first = self.counts[self.cameras[0]]
            first.unpaired += 1
            first.last_reason = (f'no frame of camera {", ".join(lacking)} within '
                                 f'frame_slop_s ({self.slop_s:g} s) of it'
                                 f'{self._clocks_apart(anchor.stamp_ns, lacking)}')
            return []
        self.counts[self.cameras[0]].paired += 1
        for name, held in chosen.items():
            if not held.used:
                held.used = True
                self.counts[name].paired += 1
        return [FrameSet(anchor.stamp_ns, {self.cameras[0]: anchor.item,
                                           **{name: chosen[name].item
                                              for name in self.cameras[1:]}})]

    def _clocks_apart(self, stamp_ns: int, cameras: Sequence[str]) -> str:
        """'' or, where a camera's newest frame is CLOCKS_APART_S or more from the anchor,
        what that likely means (one camera's driver on use_sim_time, the other's not)."""
        gaps = {name: abs(stamp_ns - latest) / 1e9 for name in cameras
                if (latest := self._streams[name].latest_ns) is not None}
        name = max(gaps, key=lambda n: gaps[n], default=None)
        if name is None or gaps[name] < CLOCKS_APART_S:
            return ''
        return (f' (the newest frame of camera {name} is {gaps[name]:.3g} s from it: are the '
                'cameras stamped by two clocks, one driver on use_sim_time, the other not?)')

    def _nearest(self, held: list[_Held], stamp_ns: int) -> _Held | None:
        """The held frame nearest to ``stamp_ns`` within the slop (of two as near, the
        earlier), None when none is."""
        i = bisect.bisect_left(held, stamp_ns, key=lambda h: h.stamp_ns)
        near = [held[j] for j in (i - 1, i) if 0 <= j < len(held)
                and abs(held[j].stamp_ns - stamp_ns) <= self.slop_ns]
        return min(near, key=lambda h: (abs(h.stamp_ns - stamp_ns), h.stamp_ns), default=None)

    def _forget_old(self) -> None:
        """Drop the frames no anchor to come can take: stamped more than the slop before the
        oldest undecided anchor (or, with none, the last one decided: anchors come in stamp
        order), or beyond max_pending while no anchor comes."""
        horizon = self._anchors[0].stamp_ns if self._anchors else self._last_anchor_ns
        for name, stream in self._streams.items():
            keep_from = 0
            while keep_from < len(stream.held):
                held = stream.held[keep_from]
                behind = horizon is not None and held.stamp_ns < horizon - self.slop_ns
                too_many = len(stream.held) - keep_from > self.max_pending
                if not (behind or too_many):
                    break
                self._drop(name, held)
                keep_from += 1
            del stream.held[:keep_from]

    def _drop(self, name: str, held: _Held) -> None:
        if not held.used:
            counts = self.counts[name]
            counts.unpaired += 1
            counts.last_reason = (f'no frame of camera {self.cameras[0]} within frame_slop_s '
                                  f'({self.slop_s:g} s) of it')


def paired_frame_sets(streams: Mapping[str, Iterable[Any]], slop_s: float,
                      pairing: FrameSetPairing | None = None) -> Iterator[FrameSet]:
    """The frame sets of whole streams (camera name -> its frames in stamp order, each with a
    ``stamp_ns``), read side by side in stamp order; ``pairing`` (made from the streams'
    cameras and ``slop_s`` when None) keeps the counts. One camera: each frame is a set."""
    pairing = pairing or FrameSetPairing(list(streams), slop_s)
    tagged = [_tagged(order, name, frames) for order, (name, frames) in enumerate(streams.items())]
    for stamp_ns, _, name, frame in heapq.merge(*tagged, key=lambda t: (t[0], t[1])):
        yield from pairing.add(name, stamp_ns, frame)
    yield from pairing.finish()


def _tagged(order: int, name: str, frames: Iterable[Any]) -> Iterator[tuple[int, int, str, Any]]:
    for frame in frames:
        yield int(frame.stamp_ns), order, name, frame
