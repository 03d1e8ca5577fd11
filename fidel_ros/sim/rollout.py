"""One episode of a Meta-World scene: the expert acts, an optional anomaly interferes."""

from __future__ import annotations

import time

import numpy as np

from fidel_ros.sim.anomalies import Anomaly
from fidel_ros.sim.metaworld_scenes import MetaWorldScene
from fidel_ros.sim.trace import Trace


def rollout(scene: MetaWorldScene, seed: int, anomaly: Anomaly | None = None, *,
            render: bool = True, max_frames: int = 150, tail: int = 8,
            steps_per_frame: int = 1) -> Trace:
    """Run the expert from ``scene.reset(seed)``, one frame every ``steps_per_frame``
    control steps (the expert acts at every step; a camera slower than the control loop
    sees the arm move that many steps' distance between frames).

    The episode ends ``tail`` frames after the first success or at ``max_frames`` frames.
    From ``anomaly.onset`` on, the anomaly may change the scene (once at onset, and before
    each frame), what the expert observes, and the action applied. Rendered, each frame
    holds every camera of ``scene.cameras``: the fixed one in ``frames``, the others in
    ``views``.
    """
    if max_frames < 2:
        raise ValueError(f'max_frames must be at least 2, got {max_frames}')
    if steps_per_frame < 1:
        raise ValueError(f'steps_per_frame must be at least 1, got {steps_per_frame}')
    obs = scene.reset(seed)
    goal = np.array(obs[-3:], dtype=np.float64)
    onset = anomaly.onset if anomaly is not None else None
    objs, hands, grabs, succ, joints, frames, anomalous = [], [], [], [], [], [], []
    views: dict[str, list[np.ndarray]] = {view: [] for view in scene.cameras[1:]} \
        if render else {}
    success = False
    first: int | None = None
    render_s = 0.0
    for k in range(max_frames):
        # the anomaly from its onset on, else None
        active = anomaly if anomaly is not None and onset is not None and k >= onset else None
        if active is not None and k == onset:
            active.begin(scene)
        if active is not None:
            active.update(scene, k)
        objs.append(scene.object_position())
        hands.append(np.array(obs[:3], dtype=np.float64))
        succ.append(success)
        joints.append(scene.joint_positions())
        if render:
            t0 = time.perf_counter()
            fixed, *others = scene.render_views()
            frames.append(fixed)
            for view, image in zip(views, others):
                views[view].append(image)
            render_s += time.perf_counter() - t0
        anomalous.append(active is not None and active.is_anomalous(
            scene, k, frames[-1] if render else None))
        if (first is not None and k >= first + tail) or k == max_frames - 1:
            grabs.append(np.nan)
            break
        for sub in range(steps_per_frame):
            seen = active.observe(obs.copy(), k) if active is not None else obs
            action = scene.expert_action(seen)
            if sub == 0:
                grabs.append(float(action[3]))
            if active is not None:
                action = active.act(action.copy(), k)
            obs, info = scene.step(action)
            success = bool(info['success'])
        if success and first is None:
            first = k + 1
    return Trace(seed=int(seed), obj_pos=np.array(objs), hand_pos=np.array(hands),
                 goal_pos=goal, grab=np.array(grabs), success=np.array(succ, dtype=bool),
                 joints=np.array(joints), frames=frames, views=views,
                 anomalous=np.array(anomalous, dtype=bool), render_s=render_s)
