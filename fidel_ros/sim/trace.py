"""What happened in one simulated episode, frame by frame."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# The object counts as lifted once it is this far (m) above its start height.
LIFT_HEIGHT = 0.02


@dataclass
class Trace:
    """What happened in an episode, one entry per frame (frame k = state after k steps)."""

    seed: int
    obj_pos: np.ndarray             # (N, 3) main object position
    hand_pos: np.ndarray            # (N, 3)
    goal_pos: np.ndarray            # (3,)
    grab: np.ndarray                # (N,) expert's gripper command after frame k (NaN: none)
    success: np.ndarray             # (N,) bool, Meta-World's success signal at frame k
    joints: np.ndarray              # (N, J)
    frames: list[np.ndarray] = field(default_factory=list)  # empty unless rendered
    # The scene's other cameras' frames (the wrist's...) by name, as ``frames`` the fixed one's
    views: dict[str, list[np.ndarray]] = field(default_factory=dict)
    # (N,) bool: frame k shows the anomaly (from the onset, as the anomaly says)
    anomalous: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    render_s: float = 0.0

    def __len__(self) -> int:
        return int(self.success.shape[0])

    @property
    def succeeded(self) -> bool:
        """Meta-World's success signal at the last frame."""
        return bool(self.success[-1])

    @property
    def first_success(self) -> int | None:
        hits = np.flatnonzero(self.success)
        return int(hits[0]) if hits.size else None

    @property
    def lift_frame(self) -> int | None:
        """First frame with the object lifted above its start height."""
        hits = np.flatnonzero(self.obj_pos[:, 2] > self.obj_pos[0, 2] + LIFT_HEIGHT)
        return int(hits[0]) if hits.size else None

    @property
    def close_frame(self) -> int | None:
        """First frame after which the expert commands the gripper closed."""
        hits = np.flatnonzero(self.grab > 0)
        return int(hits[0]) if hits.size else None
