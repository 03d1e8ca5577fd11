"""Synthetic scored episodes for the conformal rules: exchangeable nominal episodes.

Nominal episodes are random time warps and per-patch noise around one common trajectory of
patch features, scored against that trajectory (the memory) by an exact per-step nearest
distance (D_A = min over steps of the mean patch distance, heatmap = the patch distances at
memory_step); a Deviation moves some patches from a given progress on. The tests of the
conformal rules and the coverage study (benchmarks/coverage.py) draw from it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fidel_ros.core.detection.conformal import EpisodeScores


@dataclass(frozen=True)
class SyntheticTask:
    """A common trajectory of patch features (T, P, F) with a noise level per patch (P,)."""

    trajectory: np.ndarray
    patch_noise: np.ndarray
    joint_trajectory: np.ndarray | None = None   # (T, J): the joints along the task

    @property
    def steps(self) -> int:
        return int(self.trajectory.shape[0])

    @property
    def n_patches(self) -> int:
        return int(self.trajectory.shape[1])


@dataclass(frozen=True)
class Deviation:
    """A localised anomaly: from progress `start` on, the given patches move by
    `magnitude` times their noise std in every feature."""

    patches: tuple[int, ...]
    magnitude: float
    start: float = 0.5


def make_task(seed: int, steps: int = 16, n_patches: int = 36,
              features: int = 8) -> SyntheticTask:
    rng = np.random.default_rng(seed)
    trajectory = np.cumsum(rng.normal(0.0, 0.2, (steps, n_patches, features)), axis=0)
    noise = rng.uniform(0.15, 0.45, n_patches)
    joints = np.cumsum(rng.normal(0.0, 0.3, (steps, 4)), axis=0)
    return SyntheticTask(trajectory, noise, joints)


def patch_costs(task: SyntheticTask, features: np.ndarray) -> np.ndarray:
    """Per-patch distances (N, T, P) of features (N, P, F) to every step of the trajectory."""
    traj = task.trajectory
    sq = (np.einsum('npf,npf->np', features, features)[:, None]
          + np.einsum('tpf,tpf->tp', traj, traj)[None]
          - 2 * np.matmul(features.transpose(1, 0, 2), traj.transpose(1, 2, 0)).transpose(1, 2, 0))
    return np.sqrt(np.maximum(sq, 0.0) / features.shape[-1])


def score_features(task: SyntheticTask, features: np.ndarray,
                   name: str = '') -> EpisodeScores:
    """Exact per-step nearest-distance scores of features (N, P, F) against the trajectory."""
    cost = patch_costs(task, features)  # (N, T, P)
    per_step = cost.mean(axis=-1)
    memory_step = np.argmin(per_step, axis=1)
    frames = np.arange(features.shape[0])
    return EpisodeScores(per_step[frames, memory_step], memory_step,
                         cost[frames, memory_step].astype(np.float32), name)


def _sample_pace(task: SyntheticTask, rng: np.random.Generator, length: tuple[int, int],
                 warp: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Progress (N,), the step below each frame and the fraction to the next (N,) of one
    episode: a random length and speed profile along the task."""
    n = int(rng.integers(length[0], length[1] + 1))
    speed = np.exp(warp * rng.normal(size=n - 1))
    progress = np.concatenate([[0.0], np.cumsum(speed)])
    progress = (progress / progress[-1]) ** np.exp(0.3 * rng.normal())
    position = progress * (task.steps - 1)
    lo = np.minimum(np.floor(position).astype(int), task.steps - 2)
    return progress, lo, position - lo


def _view(task: SyntheticTask, rng: np.random.Generator, progress: np.ndarray, lo: np.ndarray,
          frac: np.ndarray, deviation: Deviation | None) -> np.ndarray:
    """The features (N, P, F) of a task at a pace: the trajectory between its steps, noise,
    an optional deviation."""
    features = task.trajectory[lo] * (1 - frac[:, None, None]) \
        + task.trajectory[lo + 1] * frac[:, None, None]
    features = features + rng.normal(size=features.shape) * task.patch_noise[None, :, None]
    if deviation is not None:
        patches = list(deviation.patches)
        signs = rng.choice([-1.0, 1.0], (len(patches), features.shape[-1]))
        late = np.flatnonzero(progress >= deviation.start)
        features[np.ix_(late, np.array(patches))] += \
            deviation.magnitude * task.patch_noise[patches, None] * signs
    return features


def _sample_features(task: SyntheticTask, rng: np.random.Generator, length: tuple[int, int],
                     warp: float, deviation: Deviation | None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Progress (N,), the step below each frame and the fraction to the next (N,), and the
    features (N, P, F) of one episode: a random length and speed profile along the task,
    noise, an optional deviation."""
    progress, lo, frac = _sample_pace(task, rng, length, warp)
    return progress, lo, frac, _view(task, rng, progress, lo, frac, deviation)


def sample_demonstration(task: SyntheticTask, rng: np.random.Generator,
                         length: tuple[int, int] = (24, 40), warp: float = 0.5,
                         deviation: Deviation | None = None, joint_noise: float = 0.05
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Features (N, P, F), joint states (N, J) and 10 Hz stamps (N,) of one episode (as
    sample_episode draws them), for the memory-level coverage study, which builds memories
    from such episodes."""
    _, lo, frac, features = _sample_features(task, rng, length, warp, deviation)
    assert task.joint_trajectory is not None
    joints = task.joint_trajectory[lo] * (1 - frac[:, None]) \
        + task.joint_trajectory[lo + 1] * frac[:, None]
    joints = joints + rng.normal(0.0, joint_noise, joints.shape)
    stamps = 1_000_000_000 + np.arange(len(lo), dtype=np.int64) * 100_000_000
    return features.astype(np.float32), joints, stamps


def sample_episode(task: SyntheticTask, rng: np.random.Generator,
                   length: tuple[int, int] = (24, 40), warp: float = 0.5,
                   deviation: Deviation | None = None, name: str = '') -> EpisodeScores:
    """One scored episode: random length and speed profile, noise, optional deviation."""
    _, _, _, features = _sample_features(task, rng, length, warp, deviation)
    scored = score_features(task, features, name)
    scored.joint_scores, scored.regress = _robot_channels(scored.memory_step, task.steps, rng)
    return scored


def _robot_channels(memory_step: np.ndarray, steps: int, rng: np.random.Generator
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The joint deviation and regress of an episode aligned at ``memory_step``."""
    # Joint deviation at the aligned step: RMS of 7 standard normals, wider mid-task.
    spread = 1.0 + 0.5 * np.sin(np.pi * memory_step / max(steps - 1, 1))
    joint = np.sqrt(np.mean(rng.normal(size=(len(memory_step), 7)) ** 2, axis=1)) * spread
    return joint, (np.maximum.accumulate(memory_step) - memory_step).astype(np.float64)


def camera_tasks(seed: int, cameras: int) -> dict[str, SyntheticTask]:
    """One synthetic task per camera (``camera0``, ``camera1``, ...): each camera sees the
    motion as its own trajectory of patch features with its own noise."""
    return {f'camera{k}': make_task(seed + 101 * k) for k in range(cameras)}


def sample_camera_episode(tasks: dict[str, SyntheticTask], rng: np.random.Generator,
                          length: tuple[int, int] = (24, 40), warp: float = 0.5,
                          deviation: Deviation | None = None, deviated: str | None = None,
                          name: str = '') -> dict[str, EpisodeScores]:
    """One episode seen by several cameras (camera -> its scores): one random pace, each
    camera's view along its own task with its own noise, ``deviation`` in camera
    ``deviated``'s view only (default: the first's); every camera scored at one aligned
    step, the step nearest over all cameras together (one filter aligns a frame set), with
    the robot's one joint deviation and regress."""
    first = next(iter(tasks.values()))
    if any(t.steps != first.steps for t in tasks.values()):
        raise ValueError('every camera\'s task must have the same steps')
    deviated = deviated if deviated is not None else next(iter(tasks))
    progress, lo, frac = _sample_pace(first, rng, length, warp)
    costs = {camera: patch_costs(task, _view(task, rng, progress, lo, frac,
                                             deviation if camera == deviated else None))
             for camera, task in tasks.items()}
    memory_step = np.argmin(sum(c.mean(axis=-1) for c in costs.values()), axis=1)
    frames = np.arange(len(memory_step))
    joint, regress = _robot_channels(memory_step, first.steps, rng)
    episode = {}
    for camera, cost in costs.items():
        at_step = cost[frames, memory_step]
        episode[camera] = EpisodeScores(at_step.mean(axis=-1), memory_step,
                                        at_step.astype(np.float32), name, joint_scores=joint,
                                        regress=regress)
    return episode
