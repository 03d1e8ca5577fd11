"""The online pipeline: one frame set in, one scored and thresholded frame set out.

    RGB frame of each camera -> encoder (one call for all) -> patch features
              -> scorer (one phase filter, OT against each camera's memory)
              -> thresholds (conformal, one fused band for the robot) -> debounced flag

A frame set is the cameras' frames of one moment (fidel_ros.runtime.frame_sets pairs them);
a memory of one camera takes one RGB array. The VLM gate and the failure latch come after
it, in fidel_ros.runtime.decision; the live node and `fidel replay` both run frame sets
through that one decision path.
"""

from collections.abc import Mapping
import math
import time

import numpy as np

from fidel_ros.errors import DecisionError
from fidel_ros.core.detection.debounce import Debouncer
from fidel_ros.core.device import resolve_device
from fidel_ros.core.encoders.backbones import encoder_from_config
from fidel_ros.core.encoders.encoder import check_compatible, Encoder
from fidel_ros.core.memory.memory import Memory
from fidel_ros.core.choices import COMPARISON_SEARCHES, DEFAULT_RULE, SEARCHES, THRESHOLD_RULES
from fidel_ros.core.detection.scoring import scorer_for
from fidel_ros.core.memory.file import load_memory
from fidel_ros.core.detection.fusion import RobotThresholds
from fidel_ros.runtime.frame_result import CameraResult, FrameResult
from fidel_ros.core.detection.threshold_state import calibration_from_state

# Used for the semantic filter when neither the memory nor the user gives a description.
GENERIC_TASK = 'the manipulation task that the expert demonstrations show'


class PipelineError(DecisionError, ValueError):
    """A setting or a frame the pipeline cannot work with; the message says how to fix it."""


class FrameSizeError(PipelineError):
    """A frame of another size than its camera's demonstrations' (the node counts it as
    'size'); ``camera`` names the camera."""

    def __init__(self, message: str, camera: str = '') -> None:
        super().__init__(message)
        self.camera = camera


# One frame set as the pipeline takes it: each camera's RGB frame by name, or, for a memory
# of one camera, its one RGB frame.
FrameSet = np.ndarray | Mapping[str, np.ndarray]


class OnlinePipeline:
    """Scores frame sets of one episode at a time against a memory of demonstrations.

    Each frame set is decided by the active rule (``threshold_rule``) only;
    ``compare_rules`` also decides every other rule, for comparing them (their flags in
    FrameResult). ``cameras`` names the memory's cameras, in order: a frame set gives each
    of them one RGB frame.
    """

    def __init__(self, memory: Memory, encoder: Encoder, search: str | None = None,
                 threshold_rule: str = DEFAULT_RULE, patch_fraction: float | None = None,
                 debounce: int = 1, device: str = 'cpu', compare_rules: bool = False) -> None:
        calibrated = calibrated_search(memory)
        search = search or calibrated
        if search not in SEARCHES:
            raise PipelineError(f'unknown search {search!r}: use one of {SEARCHES}')
        if search != calibrated:
            raise PipelineError(
                f'the memory was calibrated with search {calibrated!r}, not {search!r}: scores '
                'of another search are not exchangeable with the calibration episodes, so the '
                'thresholds would not hold; rebuild it with `fidel build-memory` or leave the '
                'search unset')
        if threshold_rule not in THRESHOLD_RULES:
            raise PipelineError(
                f'unknown threshold rule {threshold_rule!r}: use one of {THRESHOLD_RULES}')
        if not memory.calibration:
            raise PipelineError('the memory holds no calibrated thresholds; rebuild it with '
                                '`fidel build-memory`, which calibrates on held-out demos')
        for camera in memory.cameras:  # one encoder encodes every camera
            check_compatible(camera.encoder_config, encoder.config)
        self.memory = memory
        self.encoder = encoder
        self.search = search
        self.threshold_rule = threshold_rule
        self.compare_rules = bool(compare_rules)
        # Frames with joint states and frames without are scored by different alignments
        # (the filter follows the joints, else the image): each has its own calibration.
        self.thresholds: RobotThresholds
        self.thresholds_without_joints: RobotThresholds | None
        self.thresholds, self.thresholds_without_joints = calibration_from_state(
            memory.calibration, memory.calibration_meta, memory.camera_names)
        self.calibrated_patch_fraction = self.thresholds.patch_fraction
        if patch_fraction is not None:
            self.set_patch_fraction(patch_fraction)
        self.scorer = scorer_for(memory, search=search, device=device)
        self._last_stamp_ns = 0
        self.debouncer = Debouncer(debounce)

    @classmethod
    def from_memory_file(cls, path: str, search: str | None = None, device: str = 'cpu',
                         threshold_rule: str = DEFAULT_RULE, patch_fraction: float | None = None,
                         debounce: int = 1, encoder_weights: str | None = None,
                         mask: str | None = None,
                         compare_rules: bool = False) -> 'OnlinePipeline':
        """Load a memory and the encoder that built it.

        A mask is calibrated into the memory (`fidel build-memory --mask`); `mask` here is
        checked against it, since the false-alarm guarantee holds for that mask only.
        """
        device = resolve_device(device)
        memory = load_memory(path)
        if mask:
            check_mask_matches(memory, mask)
        # The same encoder, preprocessing and PCA as the memory was built with, or a refusal
        # (every camera of a memory of several is encoded alike, without PCA).
        encoder = encoder_from_config(memory.first.encoder_config, device=device,
                                      weights=encoder_weights,
                                      reduction_state=memory.first.reduction)
        return cls(memory, encoder, search=search, threshold_rule=threshold_rule,
                   patch_fraction=patch_fraction, debounce=debounce, device=device,
                   compare_rules=compare_rules)

    @property
    def task(self) -> str:
        """The task description stored in the memory, or a generic one."""
        return self.memory.task or GENERIC_TASK

    @property
    def cameras(self) -> tuple[str, ...]:
        """The memory's camera names, in order: the keys of a frame set."""
        return self.memory.camera_names

    @property
    def expected_image_size(self) -> tuple[int, int] | None:
        """(H, W) of the first camera's demonstration frames, or None if the memory does not
        say (``image_size`` gives each camera's)."""
        return self.memory.first.image_size

    def image_size(self, camera: str) -> tuple[int, int] | None:
        """(H, W) of one camera's demonstration frames, or None if the memory does not say."""
        return self.memory.camera(camera).image_size

    @property
    def band_source(self) -> str:
        """What the bands were calibrated on, as the node says it at start-up."""
        runs = self.memory.metadata.get('calibration_runs')
        if self.thresholds.band_source == 'runs' and runs:
            return f"{len(runs['runs'])} successful runs of the policy (fidel calibrate)"
        return 'the demonstrations'

    @property
    def patch_fraction(self) -> float:
        return self.thresholds.patch_fraction

    def set_patch_fraction(self, fraction: float) -> None:
        self.thresholds = self.thresholds.with_patch_fraction(fraction)
        if self.thresholds_without_joints is not None:
            self.thresholds_without_joints = \
                self.thresholds_without_joints.with_patch_fraction(fraction)

    def set_debounce(self, min_consecutive: int) -> None:
        self.debouncer = Debouncer(min_consecutive)

    def reset(self) -> None:
        """Start a new episode: forget the temporal alignment and the debounce count."""
        self.scorer.reset()
        self.debouncer.reset()
        self._last_stamp_ns = 0

    def check_frame(self, rgb: np.ndarray, camera: str | None = None) -> None:
        """PipelineError unless ``rgb`` is an RGB uint8 frame of ``camera``'s size (default:
        the first camera); FrameSizeError, naming the camera, for another size."""
        name = camera or self.cameras[0]
        of = f' of camera {name!r}' if len(self.cameras) > 1 else ''
        if not isinstance(rgb, np.ndarray) or rgb.ndim != 3 or rgb.shape[2] != 3:
            shape = getattr(rgb, 'shape', None)
            raise PipelineError(f'expected an RGB frame{of} of shape (H, W, 3), got {shape}')
        if rgb.dtype != np.uint8:
            raise PipelineError(f'expected a uint8 RGB frame{of}, got dtype {rgb.dtype}')
        expected = self.image_size(name)
        if expected is not None and tuple(rgb.shape[:2]) != expected:
            raise FrameSizeError(
                f'frame{of} is {rgb.shape[1]}x{rgb.shape[0]} but the memory was built from '
                f'{expected[1]}x{expected[0]} frames; use the same camera resolution as the '
                'demonstrations or rebuild the memory', camera=name)

    def frame_set(self, frames: FrameSet) -> dict[str, np.ndarray]:
        """``frames`` as each camera's checked RGB frame, in the memory's camera order (a
        bare array for a memory of one camera); PipelineError for a camera missing or
        unknown, FrameSizeError for a frame of another size than its camera's."""
        if not isinstance(frames, Mapping):
            if len(self.cameras) > 1:
                raise PipelineError(f'the memory has the cameras {", ".join(self.cameras)}: '
                                    'give a frame set (camera name -> RGB frame)')
            frames = {self.cameras[0]: frames}
        if set(frames) != set(self.cameras):
            missing = [c for c in self.cameras if c not in frames]
            unknown = sorted(set(frames) - set(self.cameras))
            raise PipelineError(
                f'a frame set of the cameras {sorted(frames)}: '
                + (f'missing {", ".join(missing)}' if missing else '')
                + ('; ' if missing and unknown else '')
                + (f'unknown {", ".join(unknown)}' if unknown else '')
                + f' (the memory has {", ".join(self.cameras)})')
        for name in self.cameras:
            self.check_frame(frames[name], name)
        return {name: frames[name] for name in self.cameras}

    def process(self, frames: FrameSet, joints: np.ndarray | None = None,
                stamp_ns: int = 0, elapsed_frames: int = 1) -> FrameResult:
        """Encode, score and threshold one frame set of the current episode (FrameSet).

        ``elapsed_frames`` counts the camera frames since the previously processed one
        (1 + those dropped or skipped in between), so the temporal alignment can catch up;
        the phase filter uses the stamp difference to the previous frame instead when both
        stamps are set (the node and replay pass header stamps, calibration did the same).
        The cameras' frames are encoded in one call.
        """
        start = time.perf_counter()
        checked = self.frame_set(frames)
        if len(checked) == 1:
            features = self.encoder.encode(next(iter(checked.values()))[None])[0]
        else:
            features = self.encoder.encode(list(checked.values()))
        encoded = time.perf_counter()
        elapsed_s = None
        if stamp_ns > 0 and self._last_stamp_ns > 0:
            elapsed_s = (int(stamp_ns) - self._last_stamp_ns) * 1e-9
        self._last_stamp_ns = int(stamp_ns)
        frame = self.scorer.score(features, joints, elapsed=elapsed_frames,
                                  elapsed_s=elapsed_s)
        thresholds = self.thresholds_for(joints)
        decision = thresholds.decide_rule(self.threshold_rule, frame)
        flags: dict[str, bool | None] = {rule: None for rule in THRESHOLD_RULES}
        if self.compare_rules:
            every = thresholds.decide(frame)
            flags = {rule: every.flag(rule) for rule in THRESHOLD_RULES}
        flags[self.threshold_rule] = decision.flag
        anomaly = self.debouncer.update(decision.flag)
        parts = [CameraResult(self.cameras[0], frame.score, decision.mean,
                              decision.patch_fraction,
                              frame.heatmap.reshape(self.memory.first.grid), frame.place)]
        for name, scored in zip(self.cameras[1:], frame.cameras[1:]):
            own = thresholds.camera(name).decide_rule(
                'cp_space', scored.score, frame.memory_step, scored.heatmap,
                frame.joint_score, frame.regress, scored.place)
            parts.append(CameraResult(name, scored.score, own.mean, own.patch_fraction,
                                      scored.heatmap.reshape(self.memory.camera(name).grid),
                                      scored.place))
        done = time.perf_counter()
        return FrameResult(
            stamp_ns=int(stamp_ns), score=decision.statistic, threshold=decision.threshold,
            rule=self.threshold_rule, memory_step=frame.memory_step, progress=frame.progress,
            patch_fraction_threshold=self.thresholds.patch_fraction,
            joint_score=frame.joint_score, phase_spread=frame.spread, regress=frame.regress,
            elapsed_s=math.nan if elapsed_s is None else elapsed_s,
            anomaly=anomaly,
            anomaly_cp_time=flags['cp_time'], anomaly_cp_space=flags['cp_space'],
            anomaly_cp_fused=flags['cp_fused'], anomaly_gaussian=flags['gaussian'],
            anomaly_global_quantile=flags['global_quantile'], cameras=tuple(parts),
            latency_s=done - start, encode_s=encoded - start, score_s=done - encoded)

    def thresholds_for(self, joints: np.ndarray | None) -> RobotThresholds:
        """The thresholds calibrated for a frame set with (or without) its joint state."""
        if joints is None and self.thresholds_without_joints is not None:
            return self.thresholds_without_joints
        return self.thresholds

    def warm_up(self) -> None:
        """Run one blank frame through the pipeline, then reset.

        The first frame pays for lazy allocations and a full search; doing it at start-up
        keeps it from delaying (and dropping) the first real frames of the first episode.
        """
        blank = {name: np.zeros((*(self.image_size(name) or (224, 224)), 3), np.uint8)
                 for name in self.cameras}
        self.process(blank)
        self.reset()

    def reference_frame(self, memory_step: int, camera: str | None = None) -> np.ndarray:
        """A camera's reference frame at ``memory_step`` (default: the first camera's)."""
        return self.memory.camera(camera or self.cameras[0]).reference_frame(memory_step)


def calibrated_search(memory: Memory) -> str:
    """The alignment the memory's thresholds were calibrated with, one the monitor runs."""
    search = memory.metadata.get('search')
    if search is None:
        raise PipelineError('the memory does not say which search it was calibrated with; '
                            'rebuild it with `fidel build-memory`')
    if search in COMPARISON_SEARCHES:
        raise PipelineError(
            f'the memory was calibrated with the {search!r} search, which only the study '
            'compares with the filter (benchmarks/scenarios.py --searches); the monitor '
            'and replay run the filter: rebuild the memory with `fidel build-memory`')
    return str(search)


def check_mask_matches(memory: Memory, mask_path: str) -> None:
    """Refuse a patch mask other than the one the memory's thresholds were calibrated with
    (a memory of one camera: a mask is the camera's)."""
    from fidel_ros.core.detection.masks import load_mask
    if len(memory.cameras) > 1:
        raise PipelineError(f'a patch mask applies to a memory of one camera; this one has '
                            f'{", ".join(memory.camera_names)}: leave the mask unset')
    thresholds = calibration_from_state(memory.calibration, memory.calibration_meta,
                                        memory.camera_names)[0].first
    wanted = load_mask(mask_path, memory.first.grid, memory.first.image_size)
    if not np.array_equal(wanted, thresholds.mask):
        raise PipelineError(
            f'mask {mask_path} watches {int(wanted.sum())} of {wanted.size} patches but the '
            f'memory was calibrated watching {int(thresholds.mask.sum())}: the thresholds '
            'hold for the calibrated mask only; rebuild the memory with '
            f'`fidel build-memory ... --mask {mask_path}`')
