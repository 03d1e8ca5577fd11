"""The memory of expert demonstrations: per-step patch-feature statistics of each camera, and
what the cameras share (docs/method.md, steps 4 and 14).

A ``Memory`` holds one ``CameraMemory`` per camera (its per-step patch statistics, grid,
frame size, source and reference frames) and what the robot has once (the joint statistics,
the alignment, the pace, the scorer and filter settings, the folds, the calibration). Its
file format is fidel_ros.core.memory.file, how it is built from the demonstrations
fidel_ros.core.memory.statistics.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from fidel_ros.core.images import compressed_to_rgb
from fidel_ros.core.encoders.pca import PCAReducer
from fidel_ros.errors import CoreError

# Metadata fields that belong to one camera (CameraMemory.metadata); every other field is the
# robot's (Memory.metadata). A memory file of one camera keeps them all in one header.
CAMERA_FIELDS = ('grid', 'n_patches', 'feature_dim', 'encoder', 'image_size', 'image_topic',
                 'camera', 'source_storage')


class FidelMemoryError(CoreError, ValueError):
    """Base class of memory errors caused by bad input or files."""


@dataclass(eq=False)
class CameraMemory:
    """One camera's part of a memory: per-step mean and std of its patch features (T, P, F),
    its reference frames (JPEG, one per step), its PCA state (if any) and its metadata
    (CAMERA_FIELDS: grid, frame size, encoder, bag topic or LeRobot key, storage)."""

    name: str
    mean: torch.Tensor
    std: torch.Tensor
    reference_frames: list[bytes] = field(default_factory=list)
    metadata: dict[str, Any] = field(default_factory=dict)
    reduction: dict[str, torch.Tensor] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return int(self.mean.shape[0])

    @property
    def n_patches(self) -> int:
        return int(self.mean.shape[1])

    @property
    def feature_dim(self) -> int:
        return int(self.mean.shape[2])

    @property
    def grid(self) -> tuple[int, int]:
        h, w = self.metadata['grid']
        return int(h), int(w)

    @property
    def encoder_config(self) -> dict[str, Any]:
        return self.metadata.get('encoder', {})

    @property
    def image_size(self) -> tuple[int, int] | None:
        """(H, W) of the camera's demonstration frames, None when the memory does not say."""
        size = self.metadata.get('image_size')
        return (int(size[0]), int(size[1])) if size else None

    def reference_frame(self, t: int) -> np.ndarray:
        """The reference RGB frame of memory step t."""
        if not self.reference_frames:
            raise FidelMemoryError(f'camera {self.name!r} of this memory holds no reference '
                                   'frames')
        if not 0 <= t < len(self.reference_frames):
            raise IndexError(f'step {t} out of range 0..{len(self.reference_frames) - 1}')
        return compressed_to_rgb(self.reference_frames[t], 'jpeg')

    def reduce(self, features: torch.Tensor) -> torch.Tensor:
        """The camera's PCA (if any) applied to raw encoder features (..., F_raw)."""
        if not self.reduction:
            return features
        return PCAReducer.from_state(self.reduction).transform(features)

    def to(self, device: str | torch.device) -> 'CameraMemory':
        return CameraMemory(self.name, self.mean.to(device), self.std.to(device),
                            list(self.reference_frames), dict(self.metadata),
                            {k: v.to(device) for k, v in self.reduction.items()})


@dataclass(eq=False)
class Memory:
    """Per-step statistics of the memory demonstrations (docs/method.md, step 4): each
    camera's (``cameras``, in the memory's camera order) and the joint states' (T, J), with
    the robot's metadata and the calibration.

    ``mean``, ``std``, ``grid``, ``reference_frame`` and the other per-camera properties
    here are the first camera's: the only one of a memory of one camera, and the one the
    comparison rules decide on in a memory of several (docs/method.md, step 14).
    """

    cameras: list[CameraMemory]
    joint_mean: torch.Tensor | None
    joint_std: torch.Tensor | None
    metadata: dict[str, Any]
    calibration: dict[str, np.ndarray] = field(default_factory=dict)
    calibration_meta: dict[str, Any] = field(default_factory=dict)

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cameras)

    def camera(self, name: str) -> CameraMemory:
        for camera in self.cameras:
            if camera.name == name:
                return camera
        raise FidelMemoryError(f'this memory has no camera {name!r}; its cameras are '
                               f'{", ".join(self.camera_names)}')

    @property
    def first(self) -> CameraMemory:
        return self.cameras[0]

    @property
    def steps(self) -> int:
        return self.first.steps

    @property
    def task(self) -> str:
        return str(self.metadata.get('task', ''))

    @property
    def joint_dim(self) -> int | None:
        return None if self.joint_mean is None else int(self.joint_mean.shape[1])

    # -- the first camera's ------------------------------------------------------------------

    @property
    def mean(self) -> torch.Tensor:
        return self.first.mean

    @property
    def std(self) -> torch.Tensor:
        return self.first.std

    @property
    def n_patches(self) -> int:
        return self.first.n_patches

    @property
    def feature_dim(self) -> int:
        return self.first.feature_dim

    @property
    def grid(self) -> tuple[int, int]:
        return self.first.grid

    @property
    def encoder_config(self) -> dict[str, Any]:
        return self.first.encoder_config

    @property
    def reference_frames(self) -> list[bytes]:
        return self.first.reference_frames

    @property
    def reduction(self) -> dict[str, torch.Tensor]:
        return self.first.reduction

    def reference_frame(self, t: int) -> np.ndarray:
        """The first camera's reference RGB frame of memory step t."""
        return self.first.reference_frame(t)

    def reduce(self, features: Any) -> Any:
        """Apply the cameras' PCA (if any) to raw encoder features: a tensor (..., F_raw) of
        the first camera, a mapping camera -> tensor, or an object with a ``features``
        attribute of either (a dataclass: a copy with reduced features is returned)."""
        if isinstance(features, torch.Tensor):
            return self.first.reduce(features)
        if isinstance(features, Mapping):
            return {name: self.camera(name).reduce(value) for name, value in features.items()}
        if not hasattr(features, 'features'):
            raise TypeError(f'cannot reduce a {type(features).__name__}: pass a tensor')
        return dataclasses.replace(features, features=self.reduce(features.features))

    def to(self, device: str | torch.device) -> 'Memory':
        """A copy whose tensors live on ``device``."""
        def move(x: torch.Tensor | None) -> torch.Tensor | None:
            return None if x is None else x.to(device)

        return Memory([c.to(device) for c in self.cameras], move(self.joint_mean),
                      move(self.joint_std), dict(self.metadata), dict(self.calibration),
                      dict(self.calibration_meta))
