"""Anomalies injected into simulated episodes, looked up by kind in ``ANOMALIES``.

An anomaly plans its onset on the nominal run of the same episode seed (the anomalous run
is identical to it up to the onset), then may change the scene once at the onset
(``begin``) and at every frame from it (``update``), what the expert observes (``observe``)
and the action applied (``act``). Its frames are anomalous from the onset to ``end`` (None:
to the end of the episode), or where ``is_anomalous`` says so (a passer-by only while in
view). ``outcome`` says what the task must do under it: 'fail', 'succeed' or None (either);
the generator draws another episode seed when a run does otherwise.
Adding a kind: subclass ``Anomaly``, set ``kind``, override what it needs, decorate it with
``@register``.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from fidel_ros.sim.metaworld_scenes import MetaWorldScene, SimError
from fidel_ros.sim.trace import Trace

ANOMALIES: dict[str, type[Anomaly]] = {}


def register(cls: type[Anomaly]) -> type[Anomaly]:
    """Class decorator adding an anomaly kind to ``ANOMALIES``."""
    if not cls.kind or cls.kind in ANOMALIES or cls.kind == 'nominal':
        raise ValueError(f'anomaly kind {cls.kind!r} is empty, reserved or registered twice')
    ANOMALIES[cls.kind] = cls
    return cls


def make_anomaly(kind: str, rng: np.random.Generator) -> Anomaly:
    """An unplanned anomaly of ``kind``; raises SimError naming the known kinds."""
    if kind not in ANOMALIES:
        raise SimError(f'unknown anomaly kind {kind!r}; known kinds: '
                       f'{", ".join(sorted(ANOMALIES))}')
    return ANOMALIES[kind](rng)


class Anomaly:
    """Base class: does nothing; subclasses override ``plan`` and the hooks they need."""

    kind: ClassVar[str] = ''
    description: ClassVar[str] = ''
    # False for kinds that change the execution but are nominal (their frames are
    # labelled anomaly=0 and the episode must still succeed).
    is_anomaly: ClassVar[bool] = True
    # 'fail': the task must fail under this anomaly; 'succeed': it must still succeed.
    outcome: ClassVar[str | None] = None
    # The run is capped at max(this, the generator's time cap) times the nominal length.
    length_factor: ClassVar[float] = 1.0

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.onset: int | None = None
        # First frame after the anomaly (None: it lasts to the end of the episode).
        self.end: int | None = None

    def plan(self, nominal: Trace) -> int:
        """Choose and return the onset frame from the nominal run; sets ``self.onset``."""
        raise NotImplementedError

    def begin(self, scene: MetaWorldScene) -> None:
        """Change the scene once, before the onset frame is rendered."""

    def update(self, scene: MetaWorldScene, step: int) -> None:
        """Change the scene before frame ``step`` (>= onset) is rendered and stepped."""

    def is_anomalous(self, scene: MetaWorldScene, step: int,
                     frame: np.ndarray | None) -> bool:
        """Whether frame ``step`` (>= onset) is anomalous; ``frame``: its image if rendered."""
        return self.end is None or step < self.end

    def observe(self, obs: np.ndarray, step: int) -> np.ndarray:
        """What the expert sees at ``step`` (>= onset)."""
        return obs

    def act(self, action: np.ndarray, step: int) -> np.ndarray:
        """The action actually applied at ``step`` (>= onset)."""
        return action

    def _between(self, low: int, high: int) -> int:
        self.onset = int(self.rng.integers(low, max(low, high) + 1))
        return self.onset

    def _in_middle(self, nominal: Trace, start: float = 0.2, stop: float = 0.7) -> int:
        n = len(nominal)
        return self._between(max(1, round(start * n)), max(1, round(stop * n)))


@register
class Distractor(Anomaly):
    kind = 'distractor'
    description = 'a box of another colour appears on the table, away from the task (benign)'
    outcome = 'succeed'
    colours = ((0.1, 0.7, 0.2), (0.95, 0.8, 0.1), (0.15, 0.3, 0.9), (0.95, 0.95, 0.95),
               (1.0, 0.5, 0.0), (0.6, 0.2, 0.8))

    def plan(self, nominal: Trace) -> int:
        self._start = nominal.obj_pos[0, :2]
        self._goal = nominal.goal_pos[:2]
        return self._in_middle(nominal)

    def _clear_of_task(self, xy: np.ndarray, margin: float) -> bool:
        a, b = self._start, self._goal
        t = np.clip(np.dot(xy - a, b - a) / max(np.dot(b - a, b - a), 1e-9), 0.0, 1.0)
        return bool(np.linalg.norm(xy - (a + t * (b - a))) > margin)

    def begin(self, scene: MetaWorldScene) -> None:
        # Somewhere on the table in the default camera's view, clear of the object's path.
        for _ in range(200):
            xy = self.rng.uniform((-0.22, 0.5), (0.22, 0.92))
            if self._clear_of_task(xy, 0.1):
                break
        colour = self.colours[int(self.rng.integers(len(self.colours)))]
        half = float(self.rng.uniform(0.02, 0.035))
        scene.show_distractor(np.array([xy[0], xy[1], 0.0]), np.array([*colour, 1.0]), half)


@register
class Lighting(Anomaly):
    kind = 'lighting'
    description = 'the lights dim or brighten and change colour (benign)'
    outcome = 'succeed'

    def plan(self, nominal: Trace) -> int:
        return self._in_middle(nominal)

    def begin(self, scene: MetaWorldScene) -> None:
        dim = bool(self.rng.integers(2))
        factor = self.rng.uniform(0.25, 0.5) if dim else self.rng.uniform(1.8, 2.6)
        tint = self.rng.uniform(0.65, 1.0, size=3)
        m = scene.model
        m.light_diffuse[:] = np.clip(m.light_diffuse * factor * tint, 0.0, 1.0)
        m.vis.headlight.ambient[:] = np.clip(np.array(m.vis.headlight.ambient) * factor * tint,
                                             0.0, 1.0)


def _lift_frame(anomaly: Anomaly, nominal: Trace) -> int:
    lift = nominal.lift_frame
    if lift is None:
        raise SimError(f'anomaly {anomaly.kind!r} needs a task whose expert lifts the object')
    return lift


@register
class Drop(Anomaly):
    kind = 'drop'
    description = 'the gripper opens after the grasp and stays open: the object falls (failure)'
    outcome: ClassVar[str | None] = 'fail'

    def plan(self, nominal: Trace) -> int:
        lift = _lift_frame(self, nominal)
        done = nominal.first_success
        # The gripper is forced open up to this step (None: to the end).
        self._until: int | None = None
        return self._between(lift + 1, (done - 3) if done is not None else len(nominal) - 1)

    def act(self, action: np.ndarray, step: int) -> np.ndarray:
        if self._until is None or step < self._until:
            action[3] = -1.0
        return action


@register
class Slip(Drop):
    kind = 'slip'
    description = ('the gripper opens for 4-8 steps just after the grasp; the expert may pick '
                   'the object up again (a failure only if it does not)')
    outcome = None
    # Regrasping takes the expert long; about a third of these drops are recovered.
    length_factor = 2.5

    def plan(self, nominal: Trace) -> int:
        lift = _lift_frame(self, nominal)
        # Dropped from low, the object usually lands upright and can be picked up again.
        onset = self._between(lift + 1, lift + 3)
        self._until = onset + int(self.rng.integers(4, 9))
        return onset


@register
class Miss(Anomaly):
    kind = 'miss'
    description = ('the expert sees the object a few cm off while approaching: the grasp '
                   'closes beside it (failure)')
    outcome = 'fail'

    def plan(self, nominal: Trace) -> int:
        close = nominal.close_frame
        if close is None or close < 2:
            raise SimError(f'anomaly {self.kind!r} needs a task whose expert closes the '
                           'gripper on an object')
        angle = self.rng.uniform(0.0, 2.0 * np.pi)
        radius = self.rng.uniform(0.035, 0.05)
        self._offset = radius * np.array([np.cos(angle), np.sin(angle), 0.0])
        return self._between(max(1, close - 12), close - 1)

    def update(self, scene: MetaWorldScene, step: int) -> None:
        """Change the scene before frame ``step`` (>= onset) is rendered and stepped."""

    def is_anomalous(self, scene: MetaWorldScene, step: int,
                     frame: np.ndarray | None) -> bool:
        """Whether frame ``step`` (>= onset) is anomalous; ``frame``: its image if rendered."""
        return self.end is None or step < self.end

    def observe(self, obs: np.ndarray, step: int) -> np.ndarray:
        obs[4:7] += self._offset
        return obs


@register
class Slow(Anomaly):
    kind = 'slow'
    description = ('nominal, but the arm moves at half speed from the start (a time-warped '
                   'execution: labelled anomaly=0)')
    is_anomaly = False
    outcome = 'succeed'
    length_factor = 2.5
    speed = 0.5

    def plan(self, nominal: Trace) -> int:
        self.onset = 0
        return 0

    def act(self, action: np.ndarray, step: int) -> np.ndarray:
        action[:3] *= self.speed
        return action


class _ArmSpeed(Anomaly):
    """Nominal: the arm commanded at a speed drawn per episode from ``speeds`` times the
    demonstrations', from the first step (the scene's action scale, so saturated actions
    are scaled too: another motion, not a time warp of the nominal one)."""

    is_anomaly = False
    outcome = 'succeed'
    speeds: ClassVar[tuple[float, float]] = (1.0, 1.0)

    def plan(self, nominal: Trace) -> int:
        self.speed = float(self.rng.uniform(*self.speeds))
        self.onset = 0
        return 0

    def begin(self, scene: MetaWorldScene) -> None:
        scene.set_arm_speed(self.speed)

    def is_anomalous(self, scene: MetaWorldScene, step: int,
                     frame: np.ndarray | None) -> bool:
        return False


@register
class Slower(_ArmSpeed):
    kind = 'slower'
    description = ("nominal: the arm is commanded at 0.5-0.8x the demonstrations' speed "
                   '(drawn per episode) from the start; the task succeeds (anomaly=0)')
    speeds = (0.5, 0.8)
    # A run at 0.5x lasts about twice the nominal one, plus the gripper's fixed time.
    length_factor = 2.5


@register
class Faster(_ArmSpeed):
    kind = 'faster'
    description = ("nominal: the arm is commanded at 1.15-1.3x the demonstrations' speed "
                   '(drawn per episode) from the start; the task succeeds (anomaly=0)')
    speeds = (1.15, 1.3)


@register
class Paused(Anomaly):
    kind = 'paused'
    description = ('nominal: the arm holds still (no position command, the gripper as '
                   'commanded) for 15-30 % of the nominal length, starting in 20-70 % of the '
                   'task, then carries on; the task succeeds (anomaly=0)')
    is_anomaly = False
    outcome = 'succeed'
    # The nominal length, the pause (at most 30 %) and the arm settling after it.
    length_factor = 1.6

    def plan(self, nominal: Trace) -> int:
        n = len(nominal)
        onset = self._in_middle(nominal, 0.2, 0.7)
        self.pause = max(1, round(float(self.rng.uniform(0.15, 0.3)) * n))
        self.end = onset + self.pause
        return onset

    def is_anomalous(self, scene: MetaWorldScene, step: int,
                     frame: np.ndarray | None) -> bool:
        return False

    def act(self, action: np.ndarray, step: int) -> np.ndarray:
        assert self.end is not None
        if step < self.end:
            action[:3] = 0.0
        return action


def _close_frame(anomaly: Anomaly, nominal: Trace) -> int:
    close = nominal.close_frame
    if close is None or close < 4:
        raise SimError(f'anomaly {anomaly.kind!r} needs a task whose expert closes the '
                       'gripper on an object')
    return close


def _success_frame(anomaly: Anomaly, nominal: Trace) -> int:
    done = nominal.first_success
    if done is None:
        raise SimError(f'anomaly {anomaly.kind!r} needs a nominal run that succeeds')
    return done


def _segment_distance(a: np.ndarray, b: np.ndarray, point: np.ndarray) -> float:
    """Distance of ``point`` from the segment a-b."""
    ab = b - a
    t = np.clip(np.dot(point - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(point - (a + t * ab)))


@register
class Knocked(Anomaly):
    kind = 'knocked'
    description = ('while the gripper approaches, the object is knocked across the table out '
                   "of the arm's reach; the expert keeps reaching for it (failure)")
    outcome = 'fail'
    # Where a knocked object ends (x, y ranges): in front of the robot's base or at the
    # table's left side, on the table and in the default camera's view, more than 2 cm
    # outside the hand's workspace (x >= -0.5, y >= 0.4), so the expert never descends.
    _REGIONS = (((-0.45, 0.25), (0.25, 0.34)), ((-0.63, -0.56), (0.3, 0.62)))

    def plan(self, nominal: Trace) -> int:
        close = _close_frame(self, nominal)
        start = nominal.obj_pos[0, :2]
        for _ in range(100):
            (x0, x1), (y0, y1) = self._REGIONS[int(self.rng.integers(len(self._REGIONS)))]
            dest = self.rng.uniform((x0, y0), (x1, y1))
            if np.linalg.norm(dest - start) > 0.2:
                break
        self._dest = dest
        # The push lasts this many frames; then the object stops where it was sent.
        self._push = int(self.rng.integers(6, 11))
        return self._between(max(2, close - 12), close - 2)

    def update(self, scene: MetaWorldScene, step: int) -> None:
        assert self.onset is not None
        k = step - self.onset
        if k > self._push:
            return
        if k == self._push:
            scene.set_object_velocity(np.zeros(3))
            return
        remaining = (self._push - k) * scene.env.dt
        pos = scene.object_position()
        scene.set_object_velocity(np.array([*(self._dest - pos[:2]) / remaining, 0.0]))


@register
class WrongTarget(Anomaly):
    kind = 'wrong_target'
    description = ('after the grasp the expert carries the object to a wrong place, 15-25 cm '
                   'from the goal, and holds it there (failure)')
    outcome = 'fail'

    def plan(self, nominal: Trace) -> int:
        lift = _lift_frame(self, nominal)
        done = _success_frame(self, nominal)
        goal = nominal.goal_pos
        for _ in range(300):
            onset = int(self.rng.integers(lift + 1, max(lift + 1, done - 5) + 1))
            angle = self.rng.uniform(0.0, 2.0 * np.pi)
            radius = self.rng.uniform(0.15, 0.25)
            wrong = goal + radius * np.array([np.cos(angle), np.sin(angle), 0.0])
            wrong[:2] = np.clip(wrong[:2], (-0.4, 0.45), (0.4, 0.9))
            # Far from the goal, and the way there passes no closer than 10 cm to it (the
            # success radius is 7 cm).
            if (np.linalg.norm(wrong[:2] - goal[:2]) >= 0.13
                    and _segment_distance(nominal.obj_pos[onset], wrong, goal) > 0.1):
                self._offset = wrong - goal
                self.onset = onset
                return onset
        raise SimError(f'anomaly {self.kind!r}: no wrong target clear of the goal')

    def observe(self, obs: np.ndarray, step: int) -> np.ndarray:
        obs[-3:] += self._offset
        return obs


@register
class PutBack(Anomaly):
    kind = 'put_back'
    description = ('the object is grasped and carried, then put back down where it started '
                   'and the arm returns home: late frames look like the start (failure)')
    outcome = 'fail'

    def plan(self, nominal: Trace) -> int:
        lift = _lift_frame(self, nominal)
        close = _close_frame(self, nominal)
        done = _success_frame(self, nominal)
        if lift < close:
            raise SimError(f'anomaly {self.kind!r}: the object lifts (frame {lift}) before the '
                           f'fingers close (frame {close}); this task has no grasp to undo')
        # The hand's pose when it held the object on the table: where it puts it back.
        grasp = close + int(np.argmin(nominal.hand_pos[close:lift + 1, 2]))
        place = nominal.hand_pos[grasp].copy()
        above = place + np.array([0.0, 0.0, 0.06])
        home = nominal.hand_pos[0].copy()
        # (target, gripper command, tolerance in m or a number of frames to hold)
        self._phases: list[tuple[np.ndarray, float, float]] = [
            (above, 1.0, 0.02), (place, 1.0, 0.01), (place, -1.0, 6),
            (above, -1.0, 0.02), (home, -1.0, 0.015), (home, -1.0, np.inf)]
        self._phase = 0
        self._held = 0
        self._hand = nominal.hand_pos[0]
        # Carried for a while, in the first half of the way to the goal.
        return self._between(lift + 3, max(lift + 3, lift + (done - lift) // 2))

    def observe(self, obs: np.ndarray, step: int) -> np.ndarray:
        self._hand = np.array(obs[:3], dtype=np.float64)
        return obs

    def act(self, action: np.ndarray, step: int) -> np.ndarray:
        target, grab, until = self._phases[self._phase]
        error = target - self._hand
        frames_phase = self._phase == 2 or self._phase == len(self._phases) - 1
        done = (self._held >= until) if frames_phase else (np.linalg.norm(error) < until)
        # A phase that cannot settle (the arm's dynamics) moves on after 40 frames.
        if (done or self._held >= 40) and self._phase < len(self._phases) - 1:
            self._phase += 1
            self._held = 0
            target, grab, _ = self._phases[self._phase]
            error = target - self._hand
        self._held += 1
        action[:3] = np.clip(25.0 * error, -1.0, 1.0)
        action[3] = grab
        return action


@register
class Passerby(Anomaly):
    kind = 'passerby'
    description = ('a person walks past behind the table, through the top of the view; '
                   'anomalous while in view (benign)')
    outcome = 'succeed'
    shirts = ((0.15, 0.3, 0.75), (0.8, 0.15, 0.15), (0.2, 0.55, 0.25), (0.9, 0.9, 0.85),
              (0.95, 0.6, 0.1), (0.35, 0.35, 0.4))
    skins = ((0.96, 0.8, 0.69), (0.87, 0.67, 0.5), (0.62, 0.42, 0.3), (0.4, 0.27, 0.2))

    def plan(self, nominal: Trace) -> int:
        # Walks along the table's far side (x < -0.7), from out of view on one side to out
        # of view on the other, at about 1 m/s of stamp time, within the nominal run.
        self._frames = int(self.rng.integers(32, 46))
        n = len(nominal)
        self._frames = min(self._frames, max(4, n - 4))
        onset = self._between(max(1, round(0.1 * n)), max(1, n - self._frames - 2))
        self._x = float(self.rng.uniform(-1.15, -0.85))
        ys = (1.0, -1.0) if self.rng.integers(2) else (-1.0, 1.0)
        self._y = np.array(ys) + self.rng.uniform(-0.1, 0.1, size=2)
        self.end = onset + self._frames
        self._colours = {
            'shirt': np.array(self.shirts[int(self.rng.integers(len(self.shirts)))]),
            'trousers': self.rng.uniform(0.1, 0.35, size=3),
            'skin': np.array(self.skins[int(self.rng.integers(len(self.skins)))])}
        return onset

    def update(self, scene: MetaWorldScene, step: int) -> None:
        assert self.onset is not None and self.end is not None
        if step >= self.end:
            if step == self.end:
                scene.hide_passerby()
            return
        t = (step - self.onset) / (self._frames - 1)
        y = float(self._y[0] + t * (self._y[1] - self._y[0]))
        heading = np.pi / 2 if self._y[1] > self._y[0] else -np.pi / 2
        stride = float(np.sin(2 * np.pi * abs(y - self._y[0]) / 0.9))
        scene.show_passerby(np.array([self._x, y]), heading, stride, self._colours)

    def is_anomalous(self, scene: MetaWorldScene, step: int,
                     frame: np.ndarray | None) -> bool:
        assert self.end is not None
        if step >= self.end or frame is None:
            return step < self.end
        # In view when some pixel changes without the person.
        scene.hide_passerby()
        without = scene.render()
        self.update(scene, step)
        return bool(np.any(without != frame))


@register
class Shake(Anomaly):
    kind = 'shake'
    description = ('the camera shakes: its pose jitters randomly for 10-20 frames, then '
                   'returns (benign)')
    outcome = 'succeed'

    def plan(self, nominal: Trace) -> int:
        onset = self._in_middle(nominal, 0.15, 0.7)
        frames = int(self.rng.integers(10, 21))
        self.end = onset + frames
        degrees = self.rng.uniform(1.0, 2.0)
        # (lookat x, y, z in m, azimuth, elevation in degrees) per frame of the shake.
        sigma = np.array([0.008, 0.008, 0.006, degrees, 0.7 * degrees])
        self._offsets = self.rng.standard_normal((frames, 5)) * sigma
        return onset

    def update(self, scene: MetaWorldScene, step: int) -> None:
        assert self.onset is not None and self.end is not None
        if step < self.end:
            scene.camera_offset[:] = self._offsets[step - self.onset]
        else:
            scene.camera_offset[:] = 0.0
