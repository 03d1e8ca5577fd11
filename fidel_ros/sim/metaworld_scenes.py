"""Meta-World tasks on MuJoCo, rendered on the CPU from a free camera, driven by the experts.

A scene renders the fixed view (the free camera, ``Camera``) and, on request, the Sawyer
model's cameras on the hand (``CAMERAS``): the gripper's own view and one from behind it.

Importing this module needs nothing beyond numpy; ``MetaWorldScene`` imports metaworld and
mujoco when it is built and raises ``SimDependencyError`` with an install hint without them.
The rendering backend is MuJoCo's ``MUJOCO_GL``; unset, this module picks ``egl`` where an
EGL vendor is installed, else ``osmesa`` (both render identical pixels with Mesa's llvmpipe).
It must be chosen before mujoco is first imported.
"""

from __future__ import annotations

import ctypes.util
import math
import os
import sys
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fidel_ros.errors import SimulationError

INSTALL_HINT = ("pip install 'metaworld==3.1.1' 'mujoco==3.3.0' gymnasium packaging "
                "(or pip install .[sim]); rendering needs Debian's libegl1 libegl-mesa0 "
                "libgl1-mesa-dri (MUJOCO_GL=egl) or libosmesa6 (MUJOCO_GL=osmesa)")
DISTRACTOR_GEOM = 'fidel_distractor'
# A person (legs, torso, arms, head: vertical capsules and a sphere) that can walk past.
# (name, type, size, offset from the feet: across the walking direction, along it, up)
PASSERBY_PARTS = (
    ('fidel_passerby_leg_l', 'capsule', (0.065, 0.4), (-0.09, 0.0, 0.45)),
    ('fidel_passerby_leg_r', 'capsule', (0.065, 0.4), (0.09, 0.0, 0.45)),
    ('fidel_passerby_torso', 'capsule', (0.16, 0.22), (0.0, 0.0, 1.2)),
    ('fidel_passerby_arm_l', 'capsule', (0.05, 0.26), (-0.23, 0.0, 1.15)),
    ('fidel_passerby_arm_r', 'capsule', (0.05, 0.26), (0.23, 0.0, 1.15)),
    ('fidel_passerby_head', 'sphere', (0.11, 0.0), (0.0, 0.0, 1.68)),
)
# Meta-World's floor plane (z of the ground the person stands on).
FLOOR_Z = -0.913
# Hidden distractor: transparent (MuJoCo skips alpha-0 geoms) and under the floor.
_HIDDEN_POS = (0.0, 0.0, -2.0)
# The views a scene can render, by name: None is the free camera (``Camera``), else the name
# of a camera of Meta-World's Sawyer model that moves with the hand (its orientation fixed).
CAMERAS: dict[str, str | None] = {
    'fixed': None,
    'wrist': 'gripperPOV',       # between the fingers: the fingers and what is under them
    'behind': 'behindGripper',   # behind the hand, looking at it and the table beyond
}
_ROBOT_JOINT_PREFIXES = ('right_j',)
_GRIPPER_JOINTS = ('r_close', 'l_close')


def headless_gl_backend() -> str:
    """'egl' where Mesa's (or a GPU's) EGL is installed, else 'osmesa' if present, else 'egl'."""
    vendors = [Path(d) for d in ('/usr/share/glvnd/egl_vendor.d', '/etc/glvnd/egl_vendor.d')]
    has_egl = ctypes.util.find_library('EGL') is not None and any(
        d.is_dir() and any(d.glob('*.json')) for d in vendors)
    if not has_egl and ctypes.util.find_library('OSMesa') is not None:
        return 'osmesa'
    return 'egl'


# mujoco picks its GL backend when first imported: choose a headless one before that.
_MUJOCO_PRELOADED = 'mujoco' in sys.modules
if not _MUJOCO_PRELOADED and not os.environ.get('MUJOCO_GL'):
    os.environ['MUJOCO_GL'] = headless_gl_backend()


class SimError(SimulationError, ValueError):
    """A simulation request that cannot be satisfied (unknown task, impossible anomaly...)."""


class SimDependencyError(SimulationError, ImportError):
    """Meta-World, MuJoCo or an OpenGL backend for offscreen rendering is missing."""


@dataclass(frozen=True)
class Camera:
    """A free MuJoCo camera (no model camera: Meta-World's corner cameras render upside down)."""

    lookat: tuple[float, float, float] = (0.0, 0.72, 0.12)
    distance: float = 0.9
    azimuth: float = -120.0
    elevation: float = -35.0


def parse_cameras(cameras: str | Sequence[str]) -> tuple[str, ...]:
    """Camera names from a list or 'fixed,wrist', in ``CAMERAS``' order; 'fixed' (what the
    labels describe and the one-camera topic shows) must be among them."""
    items = [c.strip() for c in cameras.split(',')] if isinstance(cameras, str) \
        else [str(c) for c in cameras]
    items = [c for c in items if c]
    unknown = [c for c in items if c not in CAMERAS]
    if unknown:
        raise SimError(f'unknown camera(s) {", ".join(unknown)}; cameras: '
                       f'{", ".join(CAMERAS)} (fixed among them)')
    if 'fixed' not in items:
        raise SimError(f'cameras {",".join(items) or "(none)"}: fixed, the view the labels '
                       'describe, must be among them (e.g. fixed,wrist)')
    return tuple(c for c in CAMERAS if c in items)


def _import_sim() -> tuple[Any, Any, Any]:
    try:
        import mujoco
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS
        from metaworld.policies import ENV_POLICY_MAP
    except ImportError as err:
        raise SimDependencyError(f'fidel sim needs Meta-World and MuJoCo ({err}); '
                                 f'install them with: {INSTALL_HINT}') from None
    return mujoco, ALL_V3_ENVIRONMENTS, ENV_POLICY_MAP


def available_tasks() -> list[str]:
    """Meta-World v3 task names that have a scripted expert policy."""
    _, envs, policies = _import_sim()
    return sorted(name for name in envs if name in policies)


def _env_class_with_distractor(base: type, mujoco: Any) -> type:
    """Subclass of a Meta-World env whose model has one extra, collision-free, hidden geom."""

    def _initialize_simulation(self: Any) -> tuple[Any, Any]:
        spec = mujoco.MjSpec.from_file(self.fullpath)
        spec.worldbody.add_geom(
            name=DISTRACTOR_GEOM, type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.03, 0.03, 0.03],
            pos=list(_HIDDEN_POS), rgba=[0.1, 0.7, 0.2, 0.0], contype=0, conaffinity=0,
            group=1)
        for name, kind, size, _ in PASSERBY_PARTS:
            geom_type = (mujoco.mjtGeom.mjGEOM_CAPSULE if kind == 'capsule'
                         else mujoco.mjtGeom.mjGEOM_SPHERE)
            spec.worldbody.add_geom(
                name=name, type=geom_type, size=[size[0], size[1], 0.0], pos=list(_HIDDEN_POS),
                rgba=[0.5, 0.5, 0.5, 0.0], contype=0, conaffinity=0, group=1)
        model = spec.compile()
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        return model, mujoco.MjData(model)

    return type(base.__name__ + 'WithDistractor', (base,), {
        '_initialize_simulation': _initialize_simulation})


class MetaWorldScene:
    """One Meta-World task with its expert policy and an offscreen renderer.

    ``reset(seed)`` draws the task's random object and goal positions from ``seed`` alone
    and restores every model property an anomaly may have changed, so an episode depends
    only on its seed, not on the episodes run before it. ``cameras``: the views rendered
    per frame, each at the same size (names of ``CAMERAS``, fixed among them; kept in
    ``CAMERAS``' order, so fixed first).
    """

    def __init__(self, task: str = 'pick-place-v3', width: int = 128, height: int = 128,
                 camera: Camera | None = None, max_steps: int = 500,
                 antialias: bool = False, cameras: str | Sequence[str] = ('fixed',)) -> None:
        if width < 16 or height < 16 or width > 2048 or height > 2048:
            raise SimError(f'image size {width}x{height} is out of range; use 16..2048 pixels')
        self.cameras = parse_cameras(cameras)
        mujoco, envs, policies = _import_sim()
        if task not in envs or task not in policies:
            known = ', '.join(available_tasks())
            raise SimError(f'unknown Meta-World task {task!r}; tasks with an expert: {known}')
        self.mujoco = mujoco
        self.task = task
        self.width, self.height = int(width), int(height)
        self.camera = camera or Camera()
        self.antialias = bool(antialias)
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')
            env_class = _env_class_with_distractor(envs[task], mujoco)
            env = env_class(width=self.width, height=self.height)
        # What metaworld's goal-observable constructor does, but seeded per episode
        # through env.np_random instead of the global numpy state.
        env._partially_observable = False
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        del env.sawyer_observation_space
        env._set_task_called = True
        env.max_path_length = int(max_steps) + 1
        self.env = env
        self.policy = policies[task]()
        self.model = env.model
        self.data = env.data
        self.distractor_id = int(mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM,
                                                   DISTRACTOR_GEOM))
        self.passerby_ids = [int(mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, name))
                             for name, *_ in PASSERBY_PARTS]
        self.joint_names, self._qpos_index = self._robot_joints()
        self._object_dof = self._object_joint_dof()
        # Camera shake: offsets added to (lookat x, y, z, azimuth, elevation) when rendering.
        self.camera_offset = np.zeros(5)
        # Meta-World clips the action to [-1, 1], then moves the mocap by action *
        # action_scale per step: the arm's commanded speed is this scale.
        self._default_action_scale = float(env.action_scale)
        self._defaults = self._snapshot()
        self._renderer: Any = None
        self._cam: Any = None
        self.obs: np.ndarray = np.zeros(0)

    def _robot_joints(self) -> tuple[list[str], np.ndarray]:
        names, index = [], []
        for j in range(self.model.njnt):
            name = self.model.joint(j).name
            if name.startswith(_ROBOT_JOINT_PREFIXES) or name in _GRIPPER_JOINTS:
                names.append(name)
                index.append(int(self.model.jnt_qposadr[j]))
        return names, np.array(index, dtype=np.int64)

    def _object_joint_dof(self) -> int | None:
        """First velocity index of the task object's free joint (None: the task has none)."""
        free = self.mujoco.mjtJoint.mjJNT_FREE
        for j in range(self.model.njnt):
            if int(self.model.jnt_type[j]) == int(free):
                return int(self.model.jnt_dofadr[j])
        return None

    def _snapshot(self) -> dict[str, np.ndarray]:
        m = self.model
        return {
            'light_diffuse': m.light_diffuse.copy(), 'light_ambient': m.light_ambient.copy(),
            'light_specular': m.light_specular.copy(),
            'headlight_ambient': np.array(m.vis.headlight.ambient),
            'headlight_diffuse': np.array(m.vis.headlight.diffuse),
            'geom_pos': m.geom_pos.copy(), 'geom_rgba': m.geom_rgba.copy(),
            'geom_size': m.geom_size.copy(),
        }

    def restore_model(self) -> None:
        """Undo every model change (lights, geoms, arm speed) made since construction."""
        self.set_arm_speed(1.0)
        m, d = self.model, self._defaults
        m.light_diffuse[:] = d['light_diffuse']
        m.light_ambient[:] = d['light_ambient']
        m.light_specular[:] = d['light_specular']
        m.vis.headlight.ambient[:] = d['headlight_ambient']
        m.vis.headlight.diffuse[:] = d['headlight_diffuse']
        m.geom_pos[:] = d['geom_pos']
        m.geom_rgba[:] = d['geom_rgba']
        m.geom_size[:] = d['geom_size']

    def reset(self, seed: int) -> np.ndarray:
        """Start an episode whose object and goal positions are drawn from ``seed``."""
        self.restore_model()
        self.camera_offset[:] = 0.0
        self.env.seed(int(seed))
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')
            self.obs, _ = self.env.reset()
        return self.obs

    def expert_action(self, obs: np.ndarray | None = None) -> np.ndarray:
        """The scripted expert's action for ``obs`` (default: the current observation)."""
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')
            action = self.policy.get_action(self.obs if obs is None else obs)
        return np.asarray(action, dtype=np.float64)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        """Apply one control step; returns the new observation and Meta-World's info."""
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')
            self.obs, _, _, _, info = self.env.step(np.asarray(action, dtype=np.float32))
        return self.obs, info

    @property
    def arm_speed(self) -> float:
        """The arm's commanded speed as a factor of Meta-World's default (1: the demos')."""
        return float(self.env.action_scale) / self._default_action_scale

    def set_arm_speed(self, factor: float) -> None:
        """Command the arm at ``factor`` times the default speed: every position action moves
        the hand ``factor`` times as far, saturated ones too (Meta-World clips the action
        before scaling it, so scaling the action itself does nothing where it saturates).
        ``reset`` and ``restore_model`` set it back to 1."""
        if not (math.isfinite(factor) and factor > 0):
            raise SimError(f'arm speed factor must be positive, got {factor}')
        self.env.action_scale = self._default_action_scale * float(factor)

    def forward(self) -> None:
        """Recompute positions after a model change, so the next render shows it."""
        # Kinematics only: mj_forward would also touch the solver's warm start, and then
        # a purely visual change would perturb the physics in the last bits.
        self.mujoco.mj_kinematics(self.model, self.data)

    def joint_positions(self) -> np.ndarray:
        """Arm joints right_j0..6 then the two gripper fingers, in ``joint_names`` order."""
        return self.data.qpos[self._qpos_index].astype(np.float64)

    def hand_positions(self, joints: np.ndarray) -> np.ndarray:
        """(N, 3): where the hand is (its body's origin, the observation's first three
        values, Trace.hand_pos) for each row of recorded ``joints`` (N, J) in
        ``joint_names`` order: forward kinematics through the scene's model, on data of its
        own, so the episode's state is not touched."""
        joints = np.asarray(joints, dtype=np.float64)
        if joints.ndim != 2 or joints.shape[1] != len(self.joint_names):
            raise SimError(f'joints must be (N, {len(self.joint_names)}) in the order '
                           f'{", ".join(self.joint_names)}; got {joints.shape}')
        data = self.mujoco.MjData(self.model)
        hand = data.body('hand')
        out = np.empty((len(joints), 3))
        for i, q in enumerate(joints):
            data.qpos[self._qpos_index] = q
            self.mujoco.mj_kinematics(self.model, data)
            out[i] = hand.xpos
        return out

    def object_position(self) -> np.ndarray:
        """Position of the task's main object, as the expert sees it."""
        return np.array(self.obs[4:7], dtype=np.float64)

    def render(self, view: str = 'fixed') -> np.ndarray:
        """RGB uint8 (height, width, 3) from the free camera ('fixed') or a camera of
        ``CAMERAS`` on the hand, shadows and reflections off."""
        if view not in CAMERAS:
            raise SimError(f'unknown camera {view!r}; cameras: {", ".join(CAMERAS)}')
        if self._renderer is None:
            mj = self.mujoco
            # 4x multisampling costs about 3x the render time on llvmpipe.
            self.model.vis.quality.offsamples = 4 if self.antialias else 0
            try:
                self._renderer = mj.Renderer(self.model, self.height, self.width)
            except Exception as err:  # noqa: BLE001 - GL backends fail in many ways
                early = ('; mujoco was imported before fidel_ros.sim could choose a headless '
                         'backend: export MUJOCO_GL=egl (or osmesa) before starting Python'
                         if _MUJOCO_PRELOADED else '')
                raise SimDependencyError(
                    f'cannot create an offscreen OpenGL context with '
                    f'MUJOCO_GL={os.environ.get("MUJOCO_GL", "")!r} ({err}){early}; '
                    f'{INSTALL_HINT}') from None
            self._renderer.scene.flags[mj.mjtRndFlag.mjRND_SHADOW] = False
            self._renderer.scene.flags[mj.mjtRndFlag.mjRND_REFLECTION] = False
            cam = mj.MjvCamera()
            cam.type = mj.mjtCamera.mjCAMERA_FREE
            cam.lookat[:] = self.camera.lookat
            cam.distance = self.camera.distance
            cam.azimuth = self.camera.azimuth
            cam.elevation = self.camera.elevation
            self._cam = cam
        model_camera = CAMERAS[view]
        if model_camera is not None:
            # The model's camera moves with the hand; a camera shake is the free camera's.
            self._renderer.update_scene(self.data, model_camera)
        else:
            cam, c, off = self._cam, self.camera, self.camera_offset
            cam.lookat[:] = np.asarray(c.lookat) + off[:3]
            cam.azimuth = c.azimuth + off[3]
            cam.elevation = c.elevation + off[4]
            self._renderer.update_scene(self.data, cam)
        return np.ascontiguousarray(self._renderer.render(), dtype=np.uint8)

    def render_views(self) -> list[np.ndarray]:
        """One image per camera of ``cameras``, in that order, of the current state."""
        return [self.render(view) for view in self.cameras]

    def show_distractor(self, pos: np.ndarray, rgba: np.ndarray, half_size: float) -> None:
        """Place the distractor box at ``pos`` (its base on the table) with colour ``rgba``."""
        g = self.distractor_id
        self.model.geom_size[g] = half_size
        self.model.geom_pos[g] = (float(pos[0]), float(pos[1]), float(pos[2]) + half_size)
        self.model.geom_rgba[g] = rgba
        self.forward()

    def show_passerby(self, feet: np.ndarray, heading: float, stride: float,
                      colours: dict[str, np.ndarray]) -> None:
        """Stand the person with its feet at ``feet`` (x, y) facing ``heading`` (radians);
        ``stride`` in [-1, 1] swings legs and arms; ``colours``: 'shirt', 'trousers', 'skin'."""
        along = np.array([np.cos(heading), np.sin(heading)])
        across = np.array([-along[1], along[0]])
        for g, (name, _, _, (dx, dy, dz)) in zip(self.passerby_ids, PASSERBY_PARTS):
            swing = 0.0
            if '_leg_' in name or '_arm_' in name:
                sign = 1.0 if name.endswith('_l') else -1.0
                swing = (0.12 if '_leg_' in name else -0.08) * sign * stride
            xy = np.asarray(feet, dtype=np.float64) + dx * across + (dy + swing) * along
            self.model.geom_pos[g] = (xy[0], xy[1], FLOOR_Z + dz)
            part = ('trousers' if '_leg_' in name else 'skin' if '_head' in name else 'shirt')
            self.model.geom_rgba[g] = np.array([*colours[part][:3], 1.0])
            # A world geom's world position is its model position; setting it directly
            # (instead of forward()) leaves every other body exactly as the physics left it.
            self.data.geom_xpos[g] = self.model.geom_pos[g]

    def hide_passerby(self) -> None:
        for g in self.passerby_ids:
            self.model.geom_pos[g] = _HIDDEN_POS
            self.model.geom_rgba[g, 3] = 0.0
            self.data.geom_xpos[g] = _HIDDEN_POS

    def set_object_velocity(self, linear: np.ndarray) -> None:
        """Set the task object's linear velocity (m/s) and stop its rotation."""
        if self._object_dof is None:
            raise SimError(f'{self.task} has no free object to move')
        d = self._object_dof
        self.data.qvel[d:d + 3] = linear
        self.data.qvel[d + 3:d + 6] = 0.0

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.env.close()

    def __enter__(self) -> MetaWorldScene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
