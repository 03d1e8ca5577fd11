"""The monitor's cameras: which topics it subscribes, and, with several, how their frames
become frame sets. No ROS here (the node resolves and subscribes the topics).

``match_cameras`` puts the camera inputs the settings name
(fidel_ros.ros.monitor_settings.image_inputs) in the memory's camera order, or refuses
names that are not the memory's, naming both.

``CameraFrames`` is where several cameras' frames meet: each camera's subscription hands it
its frames (``receive``), counted by that camera's own FrameAccounting (received, lost,
gaps in its stamps, skipped, its silence), and paired into frame sets by the one rule of
fidel_ros.runtime.frame_sets (the nearest in stamp within ``frame_slop_s``; what is not
paired counted per camera); a complete frame set goes to the frame-set accounting
(``sets``, a FrameAccounting whose frames are frame sets), which the scoring thread takes
from as it takes a single camera's frames: only the newest frame set is scored, the rest
counted as dropped.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
import threading
import time
from typing import Any

from fidel_ros.ros.monitor_settings import DEFAULT_IMAGE, describe_inputs, ImageInput, \
    MonitorSetupError
from fidel_ros.runtime.frame_sets import CameraCounts, FrameSet, FrameSetPairing
from fidel_ros.runtime.frames import FrameAccounting, Received

# An anchor frame waiting this long (seconds, monotonic clock) for another camera's frame is
# decided with what has come (a silent camera's frames counted as missing), at least; with
# a larger frame_slop_s, three times the slop.
STALE_ANCHOR_S = 0.25


def match_cameras(inputs: Sequence[ImageInput], cameras: Sequence[str],
                  memory_topics: Mapping[str, str | None], memory: str) -> list[ImageInput]:
    """``inputs`` in the memory's camera order, each named as the memory names it.

    One input and a memory of one camera: that camera, whatever the topic's name (as a
    monitor of one camera always subscribed ``image``, remapped). Otherwise the inputs'
    names must be the memory's ``cameras``: MonitorSetupError naming both, and the topics
    the memory was built from (``memory_topics``) to give."""
    if len(inputs) == 1 and len(cameras) == 1:
        return [replace(inputs[0], name=cameras[0])]
    by_name = {i.name: i for i in inputs}
    if set(by_name) == set(cameras) and '' not in by_name:
        return [by_name[name] for name in cameras]
    example = ','.join(f'{name}={memory_topics.get(name) or "TOPIC"}' for name in cameras)
    given = (f'image_topics gives the camera(s) {describe_inputs(inputs)}'
             if any(i.name for i in inputs) else
             f'this monitor subscribes one camera ({DEFAULT_IMAGE}, image_topics unset)')
    raise MonitorSetupError(
        f'{given}, but memory {memory} has the camera(s) {", ".join(cameras)}: give one '
        f'topic per camera of the memory, named as the memory names it, e.g. -p '
        f'image_topics:={example}')


class LivePairing(FrameSetPairing):
    """The pairing rule of fidel_ros.runtime.frame_sets (each anchor decided once every
    other camera has a frame stamped at or after it), with ``decide_stale``: the anchors
    that waited longer than a wall-clock bound are decided with what has come (a camera
    gone silent), which offline, where every stream ends, never happens."""

    def decide_stale(self, older_than_s: float, now: float) -> list[FrameSet]:
        """Decide the anchors received more than ``older_than_s`` seconds before ``now``
        (time.monotonic) with the frames held (a camera without one: counted missing)."""
        sets: list[FrameSet] = []
        while self._anchors and now - self._anchors[0].item.received_at > older_than_s:
            sets += self._pair(self._anchors.popleft())
        if sets:
            self._forget_old()
        return sets


@dataclass(frozen=True)
class CameraReport:
    """One camera's counts at one instant: its frame accounting's report, what the pairing
    made of its frames (``pairing``) and the frames left out of any frame set since the
    previous report (``unpaired_now``)."""

    frames: Any  # runtime.frames.FrameReport
    pairing: CameraCounts
    unpaired_now: int
    missing_now: int


class CameraFrames:
    """Several cameras' frames, from their subscriptions to the scoring thread as frame sets
    (see the module docstring). ``cameras``: the memory's names, the first anchoring;
    ``slop_s``: frame_slop_s; ``idle_reset_s``: the idle-reset rule, applied to frame sets.
    Thread-safe: ``receive`` runs on the subscriptions' callbacks, ``decide_stale`` on the
    heartbeat, the rest on the scoring thread or the executor."""

    def __init__(self, cameras: Sequence[str], slop_s: float, idle_reset_s: float = 0.0
                 ) -> None:
        self.cameras = tuple(cameras)
        self.slop_s = float(slop_s)
        self.camera = {name: FrameAccounting() for name in self.cameras}
        self.sets = FrameAccounting(idle_reset_s)
        self._pairing = LivePairing(self.cameras, self.slop_s)
        self._lock = threading.Lock()
        self._last_stamp: dict[str, int] = {}
        self._last_rx_ns: dict[str, int] = {}
        self._reported: dict[str, tuple[int, int]] = {}
        self.stale_s = max(STALE_ANCHOR_S, 3 * self.slop_s)
        self.discarded = 0  # frame sets decided at a new episode or time base, not scored

    def receive(self, camera: str, msg: Any, header_ns: int, now_ns: int,
                sequence: int | None = None, publishers: int = 0) -> None:
        """A frame of ``camera`` arrived (FrameAccounting.receive's arguments)."""
        accounting = self.camera[camera]
        accounting.receive(msg, header_ns, now_ns, sequence, publishers)
        frame = accounting.take(timeout=0.0)  # the frame just received: pairing holds it
        if frame is None:
            return
        with self._lock:
            self._last_rx_ns[camera] = now_ns
            last = self._last_stamp.get(camera)
            if last is not None and frame.stamp_ns < last - self._pairing.slop_ns:
                # stamped before the camera's previous frame beyond the slop: a new time
                # base (a recording played again); what is held is of the old one
                self._restart()
            self._last_stamp[camera] = frame.stamp_ns
            sets = self._pairing.add(camera, frame.stamp_ns, frame)
        self._put(sets)

    def decide_stale(self, now: float | None = None) -> None:
        """Decide the anchors that waited too long for another camera (the heartbeat)."""
        with self._lock:
            sets = self._pairing.decide_stale(self.stale_s,
                                              time.monotonic() if now is None else now)
        self._put(sets)

    def _put(self, sets: Sequence[FrameSet]) -> None:
        """Complete frame sets to the scoring thread, stamped as their anchor frame."""
        for frame_set in sets:
            anchor: Received = frame_set.frames[self.cameras[0]]
            self.sets.receive(frame_set, 0 if anchor.unstamped else anchor.stamp_ns,
                              anchor.received_ns)

    def _restart(self) -> None:
        """Start the pairing again (under the lock): frame sets held are discarded, their
        frames counted by the pairing."""
        self.discarded += len(self._pairing.finish())
        self._pairing.new_episode()
        self._last_stamp.clear()

    # -- what the scoring thread and the node call -------------------------------------------

    def usable(self, frame_set: FrameSet) -> None:
        """Each camera's frame of a frame set fit to score: its silence restarts."""
        for name, frame in frame_set.frames.items():
            self.camera[name].usable(frame)

    def scored(self, frame_set: FrameSet) -> None:
        """A frame set was scored: each camera counts its frame's stamp (EpisodeStamps)."""
        for name, frame in frame_set.frames.items():
            self.camera[name].scored(frame.stamp_ns, frame.unstamped)

    def new_episode(self, restart_pairing: bool) -> None:
        """A new episode; ``restart_pairing`` (a reset): frames held for pairing are
        dropped, so a recording played again pairs only its own frames."""
        self.sets.new_episode()
        for accounting in self.camera.values():
            accounting.new_episode()
        if restart_pairing:
            with self._lock:
                self._restart()

    def activate(self, now_ns: int) -> None:
        """Scoring starts (again): frames and frame sets held from before are dropped."""
        with self._lock:
            self._restart()
        self.sets.activate(now_ns)
        for accounting in self.camera.values():
            accounting.activate(now_ns)

    def restart_silence(self, now_ns: int) -> None:
        self.sets.restart_silence(now_ns)
        for accounting in self.camera.values():
            accounting.restart_silence(now_ns)

    def seconds_since_frame(self, now_ns: int) -> dict[str, float | None]:
        """Each camera's seconds since its last frame arrived (None: none yet)."""
        with self._lock:
            for name, at in self._last_rx_ns.items():  # a clock that went back: from now
                self._last_rx_ns[name] = min(at, now_ns)
            last = dict(self._last_rx_ns)
        return {name: None if name not in last else (now_ns - last[name]) / 1e9
                for name in self.cameras}

    def last_unpaired(self) -> dict[str, str]:
        """Why each camera's last frame left out of a frame set was ('' for none)."""
        with self._lock:
            return {name: c.last_reason for name, c in self._pairing.counts.items()}

    def report(self, now_ns: int) -> dict[str, CameraReport]:
        """Each camera's counts now (and since the previous report)."""
        with self._lock:
            counts = {name: replace(c) for name, c in self._pairing.counts.items()}
        reports = {}
        for name in self.cameras:
            c = counts[name]
            unpaired, missing = self._reported.get(name, (c.unpaired, c.missing))
            self._reported[name] = (c.unpaired, c.missing)
            reports[name] = CameraReport(self.camera[name].report(now_ns), c,
                                         c.unpaired - unpaired, c.missing - missing)
        return reports

    def silence_reason(self, topics: Mapping[str, str], silent_s: float, timeout_s: float,
                       now_ns: int) -> str:
        """Why no frame set was usable for ``silent_s`` seconds: the cameras that fell
        silent (``topics``: each camera's topic), or, when every camera sends, why their
        frames made no frame set."""
        since = self.seconds_since_frame(now_ns)
        why = []
        for name in self.cameras:
            seconds = since[name]
            if seconds is None or seconds > timeout_s:
                heard = 'no frame yet' if seconds is None else f'no frame for {seconds:.1f} s'
                why.append(f'camera {name} ({topics[name]}): {heard}')
        if not why:
            why = [f'camera {name}: {reason}'
                   for name, reason in self.last_unpaired().items() if reason]
        return (f'no usable frame set for {silent_s:.1f} s (input_timeout_s {timeout_s}): '
                + ('; '.join(why) or 'frames received but none scored'))


def input_silence(frames: FrameAccounting, cameras: CameraFrames | None, entities: Any,
                  image_topic: str, timeout_s: float, now_ns: int) -> str | None:
    """Why the input timed out (no usable frame, or frame set, for more than ``timeout_s``
    seconds: ``frames``, the node's frame accounting), naming the camera, or with several
    (``cameras``; ``entities``, the node's subscriptions) the cameras that fell silent;
    None while it has not."""
    silent_s = frames.silent_s(now_ns)
    if silent_s is None or not silent_s > timeout_s:
        return None
    if cameras is None or entities is None:
        return (f'no usable frame on {image_topic} for {silent_s:.1f} s '
                f'(input_timeout_s {timeout_s})')
    return cameras.silence_reason({c.name: c.topic for c in entities.cameras}, silent_s,
                                  timeout_s, now_ns)
