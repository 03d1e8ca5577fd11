"""What the pipeline makes of one frame set: the robot's decision and each camera's part
(fidel_ros.runtime.pipeline.OnlinePipeline.process; docs/method.md, step 14)."""

from dataclasses import dataclass
import math

import numpy as np


@dataclass(eq=False)
class CameraResult:
    """One camera's part of a scored frame set: D_A (``transport_cost``) at the aligned step
    and its calibrated level there (``mean``), the fraction of its watched patches above
    their bound, its heatmap (grid) and its place deviation. Two are equal when every value
    is the same (NaN as NaN, the heatmaps of one dtype and the same values)."""

    camera: str
    transport_cost: float
    mean: float
    patch_fraction: float
    heatmap: np.ndarray
    place_score: float = math.nan

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CameraResult):
            return NotImplemented
        return (self.camera == other.camera
                and all(_same(getattr(self, n), getattr(other, n))
                        for n in ('transport_cost', 'mean', 'patch_fraction', 'place_score'))
                and self.heatmap.dtype == other.heatmap.dtype
                and np.array_equal(self.heatmap, other.heatmap))

    __hash__ = None  # type: ignore[assignment]


def _same(a: float, b: float) -> bool:
    return a == b or (math.isnan(a) and math.isnan(b))


@dataclass
class FrameResult:
    """Everything the monitor knows about one frame set.

    ``score`` is the anomaly statistic of the active threshold rule (``rule``) and
    ``threshold`` what it is compared with: the frame set is anomalous when score >
    threshold (before debouncing); for cp_fused one statistic over every camera's channels
    and one band for the robot. ``cameras`` holds each camera's part (CameraResult), in
    the memory's camera order; ``transport_cost`` (the paper's D_A, the transport cost to
    the memory at the aligned step ``memory_step``), ``mean`` (its calibrated nominal level
    there), ``patch_fraction``, ``heatmap`` and ``place_score`` are the first camera's:
    the only one of a memory of one camera, the one the comparison rules decide on.

    ``anomaly_<rule>`` are the rules' raw decisions (not debounced): the active rule's is
    always set; the other rules are decided only when the pipeline compares them
    (``compare_rules``), else they are None.
    """

    stamp_ns: int
    score: float
    threshold: float
    rule: str
    memory_step: int
    progress: float
    patch_fraction_threshold: float
    joint_score: float
    anomaly: bool
    anomaly_cp_time: bool | None
    anomaly_cp_space: bool | None
    anomaly_cp_fused: bool | None
    anomaly_gaussian: bool | None
    anomaly_global_quantile: bool | None
    cameras: tuple[CameraResult, ...]
    latency_s: float
    encode_s: float
    score_s: float
    phase_spread: float = math.nan  # filter: posterior std of the aligned step (steps)
    regress: float = 0.0            # steps the alignment went back from its furthest
    # seconds of camera time since the episode's previous frame (header stamps; NaN for
    # an episode's first frame or without stamps): what the phase filter advanced by
    elapsed_s: float = math.nan

    @property
    def transport_cost(self) -> float:
        return self.cameras[0].transport_cost

    @property
    def mean(self) -> float:
        return self.cameras[0].mean

    @property
    def patch_fraction(self) -> float:
        return self.cameras[0].patch_fraction

    @property
    def heatmap(self) -> np.ndarray:
        return self.cameras[0].heatmap

    @property
    def place_score(self) -> float:
        return self.cameras[0].place_score

    def camera(self, name: str) -> CameraResult:
        for part in self.cameras:
            if part.camera == name:
                return part
        raise KeyError(f'no camera {name!r} in this frame set; its cameras are '
                       f'{", ".join(c.camera for c in self.cameras)}')
