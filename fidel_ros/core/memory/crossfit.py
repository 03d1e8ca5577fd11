"""Building a memory from encoded demonstrations, calibrated by cross-fitting.

Every demonstration builds the memory (the per-step statistics, aligned by DTW onto the
medoid demonstration or by normalised progress); the demonstrations are dealt into folds,
each fold is scored against the memory of the other folds exactly as the node scores
frames, and the conformal thresholds are calibrated on those out-of-fold scores
(``calibrated_memory``; docs/method.md, steps 1 and 11). Reading and encoding the
recordings is `fidel build-memory`'s (fidel_ros.tools.build); here the demonstrations come
encoded (``EncodedEpisode``).
"""

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from decimal import Decimal
from typing import Any, Callable

import numpy as np
import torch
from tqdm import tqdm

from fidel_ros.errors import CoreError
from fidel_ros.core.cameras import DEFAULT_CAMERA
from fidel_ros.core.choices import (ALIGNMENTS, DEFAULT_ALIGNMENT, DEFAULT_FOLDS,
                                    DEFAULT_PATCH_FRACTION, DEFAULT_SEARCH)
from fidel_ros.core.detection.calibration import calibrate_cameras_cross_fitted
from fidel_ros.core.detection.fusion import RobotThresholds
from fidel_ros.core.detection.conformal import EpisodeScores, min_alpha, min_calibration_size
from fidel_ros.core.detection.phase import FilterSettings
from fidel_ros.core.detection.scoring import Scorer, scorer_for
from fidel_ros.core.detection.threshold_state import calibration_to_state
from fidel_ros.core.memory.alignment import Aligner
from fidel_ros.core.memory.memory import Memory
from fidel_ros.core.memory.statistics import (build_memory as assemble_memory, default_steps,
                                              reference_frame_bytes, step_to_frame)


# What a fold's memory takes from the shipped one, so its scores are the live ones'.
FOLD_METADATA = ('pace', 'search', 'filter', 'scorer', 'joint_names')
# Fewest demonstrations: each fold's memory needs a few (its per-step std and medoid).
MIN_DEMONSTRATIONS = 4
# More demonstrations than this are not "record N more" but an alpha (delta) to change.
MAX_PLAUSIBLE_DEMONSTRATIONS = 1_000_000


class CrossFitError(CoreError, ValueError):
    """The demonstrations cannot make a memory; the message says why and what to do."""


@dataclass
class EncodedEpisode:
    """One demonstration encoded: a row per frame set (the cameras' frames of one moment).

    ``features``: one camera's (N, P, F), or each camera's by name (``cameras``);
    ``frame_indices``: each row's image message index (of the first camera, whose frame
    anchors the frame set); ``image_size``: the first camera's (H, W) (``image_sizes``
    gives every camera's, by name, when ``features`` names them).
    """

    name: str
    features: torch.Tensor | Mapping[str, torch.Tensor]
    joints: np.ndarray | None              # (N, J)
    stamps_ns: np.ndarray | None = None    # (N,) header stamps of the encoded frame sets
    frame_indices: np.ndarray | None = None  # (N,) image message index of each row
    image_size: tuple[int, int] | None = None
    skipped: int = 0
    joint_names: list[str] | None = None
    image_sizes: Mapping[str, tuple[int, int]] | None = None
    unpaired: int = 0   # frames of the recording in no frame set (tools.cameras.FrameSets)

    @property
    def cameras(self) -> dict[str, torch.Tensor]:
        """Each camera's features (N, P, F), by name (DEFAULT_CAMERA for one tensor)."""
        if isinstance(self.features, Mapping):
            return dict(self.features)
        return {DEFAULT_CAMERA: self.features}

    def __len__(self) -> int:
        return len(next(iter(self.cameras.values())))


def score_calibration_episode(scorer: Scorer, episode: EncodedEpisode,
                              joints: bool = True) -> dict[str, EpisodeScores]:
    """Score a calibration episode exactly as live frame sets are: in order, with the
    elapsed time between frames from their stamps (and its joint states unless ``joints``
    is False: the path of frames that come without them); each camera's scores, by name in
    the memory's camera order."""
    cameras = episode.cameras
    frames = scorer.score_episode([cameras[name] for name in scorer.camera_names],
                                  episode.joints if joints else None, episode.stamps_ns)
    steps = np.array([f.memory_step for f in frames], dtype=np.int64)
    joint_scores = np.array([f.joint_score for f in frames], np.float64)
    regress = np.array([f.regress for f in frames], np.float64)
    return {name: EpisodeScores(
        scores=np.array([f.cameras[c].score for f in frames], dtype=np.float64),
        memory_step=steps,
        heatmaps=np.stack([f.cameras[c].heatmap for f in frames]).astype(np.float32),
        name=episode.name, joint_scores=joint_scores, regress=regress,
        place_scores=np.array([f.cameras[c].place for f in frames], np.float64))
        for c, name in enumerate(scorer.camera_names)}


def alignment_signals(episodes: list[EncodedEpisode]) -> tuple[list[np.ndarray], str]:
    """What the demonstrations are aligned on: their joint states when every episode has
    them, else the image features of all their cameras pooled over patches (concatenated,
    each dimension standardised by the aligner)."""
    if all(e.joints is not None for e in episodes):
        return ([e.joints for e in episodes if e.joints is not None],
                'dtw to the medoid demonstration, on joint states')
    pooled = [np.concatenate([f.mean(dim=1).to(torch.float64).numpy()
                              for f in e.cameras.values()], axis=1) for e in episodes]
    return pooled, 'dtw to the medoid demonstration, on pooled image features'


def camera_names(episodes: Sequence[EncodedEpisode]) -> list[str]:
    """The cameras every demonstration has, in order (CrossFitError when they differ)."""
    names = list(episodes[0].cameras)
    for episode in episodes:
        if list(episode.cameras) != names:
            raise CrossFitError(f'{episode.name} has the cameras {list(episode.cameras)}, '
                                f'{episodes[0].name} {names}: every demonstration needs the '
                                'same cameras')
    return names


def measure_pace(episode: EncodedEpisode, steps: int) -> dict[str, float] | None:
    """Memory steps per second and frames per second of the reference demonstration, from
    its stamps; None when the stamps do not give a positive duration."""
    stamps = episode.stamps_ns
    if stamps is None or len(stamps) < 2:
        return None
    duration = (int(stamps[-1]) - int(stamps[0])) * 1e-9
    if not duration > 0:
        return None
    return {'steps_per_s': max(steps - 1, 1) / duration,
            'frame_rate_hz': (len(stamps) - 1) / duration}


def demonstrations_problem(n_demonstrations: int, alpha: float,
                           delta: float | None = None) -> str | None:
    """Why ``n_demonstrations`` cannot make a memory calibrated at ``alpha`` (and
    ``delta``), with a hint that works; None when they can. The one test of "enough
    demonstrations": calibration is cross-fitted, so every demonstration builds the memory
    and, scored out of fold, calibrates it; the band needs
    ``core.detection.conformal.min_calibration_size(alpha, delta)`` of them, and the folds'
    memories at least MIN_DEMONSTRATIONS in all.
    """
    needed = max(min_calibration_size(alpha, delta), MIN_DEMONSTRATIONS)
    if n_demonstrations >= needed:
        return None
    guarantee = f'alpha={alpha:g}' + (f' with delta={delta:g}' if delta is not None else '')
    if needed > MAX_PLAUSIBLE_DEMONSTRATIONS:
        hint = 'far more than any set of recordings'
        joiner = ': '
    else:
        hint = f'record {needed - n_demonstrations} more'
        joiner = ' or '
    if delta is None and n_demonstrations >= MIN_DEMONSTRATIONS:
        hint += f'{joiner}use alpha >= {min_alpha(n_demonstrations)}'
    elif delta is not None and n_demonstrations >= MIN_DEMONSTRATIONS \
            and n_demonstrations >= min_calibration_size(alpha):
        hint += f'{joiner}leave delta out (a marginal guarantee)'
    elif needed > MAX_PLAUSIBLE_DEMONSTRATIONS:
        hint += f'{joiner}use a larger alpha' + (' or delta' if delta is not None else '')
    count = (f'at least {needed}' if needed <= MAX_PLAUSIBLE_DEMONSTRATIONS
             else f'about {Decimal(needed):.3g}')
    return (f'{guarantee} needs {count} demonstrations (each one calibrates the '
            f'memory, scored by the memory of the other folds); you gave {n_demonstrations}; '
            f'{hint}')


def check_demonstrations(n_demonstrations: int, alpha: float,
                         delta: float | None = None) -> None:
    """Raise CrossFitError when ``n_demonstrations`` cannot be calibrated at alpha (delta)."""
    problem = demonstrations_problem(n_demonstrations, alpha, delta)
    if problem is not None:
        raise CrossFitError(problem)


def assign_folds(names: Sequence[str], folds: int, seed: int) -> dict[str, int]:
    """Fold of each demonstration: a seeded shuffle dealt round-robin into ``folds`` folds
    (as even as can be); it depends only on the set of names and the seed."""
    if isinstance(folds, bool) or not isinstance(folds, int) or folds < 2:
        raise CrossFitError(f'folds must be a whole number >= 2, got {folds!r}')
    ordered = sorted(str(n) for n in names)
    order = np.random.default_rng(seed).permutation(len(ordered))
    return {ordered[i]: position % folds for position, i in enumerate(order)}


@dataclass
class CrossFit:
    """A memory of every demonstration (not yet calibrated) and each demonstration scored
    out of fold: by the memory of the other folds, exactly as the node scores frames."""

    memory: Memory
    names: list[str]
    folds: list[int]                       # fold of each demonstration, as ``names``
    with_joints: list[dict[str, EpisodeScores]]   # each camera's, with its joint states
    without_joints: list[dict[str, EpisodeScores]] | None  # without (memories with joints)
    alignment: str
    reference: str

    def calibrate(self, alpha: float, patch_fraction: float = DEFAULT_PATCH_FRACTION,
                  mask: np.ndarray | None = None, delta: float | None = None
                  ) -> tuple[RobotThresholds, RobotThresholds | None]:
        """The cross-fitted thresholds with and (if the memory has joints) without joints;
        ``mask``: the first camera's patch mask (a memory of one camera's)."""
        masks = None if mask is None else {self.memory.camera_names[0]: mask}

        def calibrated(episodes: list[dict[str, EpisodeScores]]) -> RobotThresholds:
            return calibrate_cameras_cross_fitted(episodes, self.folds, self.memory.steps,
                                                  alpha, patch_fraction=patch_fraction,
                                                  masks=masks, delta=delta)

        thresholds = calibrated(self.with_joints)
        without = None if self.without_joints is None else calibrated(self.without_joints)
        return thresholds, without


def cross_fit(encoded: Sequence[EncodedEpisode], encoder_config: dict[str, Any],
              grid: tuple[int, int], *, steps: int | None, seed: int = 0,
              pca_dims: int | None = None, search: str = DEFAULT_SEARCH,
              scorer_type: type[Scorer] = Scorer, alignment: str = DEFAULT_ALIGNMENT,
              filter_settings: FilterSettings | None = None, folds: int = DEFAULT_FOLDS,
              reference_frames: Callable[[EncodedEpisode, np.ndarray],
                                         Mapping[str, list[np.ndarray]]] | None = None,
              camera_metadata: Mapping[str, Mapping[str, Any]] | None = None,
              device: str = 'cpu', progress: bool = False) -> CrossFit:
    """The memory of every encoded demonstration and their out-of-fold scores.

    The demonstrations are dealt into ``folds`` folds (seeded); each fold is scored by the
    memory built from the other folds, with the pace and scorer settings of the memory of
    all (so its scores are the ones live frames get), with its joint states and, for a
    memory with joints, also without them. ``reference_frames(episode, rows)`` reads the
    reference episode's frames of each camera at those rows, by camera name (None: the
    memory keeps no reference frames); ``camera_metadata`` adds each camera's fields (its
    frame size, topic, storage: docs/method.md, step 14). Every camera of a frame set is
    aligned by the one alignment, so the cameras' per-step statistics are of one moment.

    ``alignment``: 'dtw' (each demonstration warped onto the medoid one, whose frames
    become the reference frames) or 'progress' (uniform time scaling). ``search`` is the
    one the memory is calibrated with, scored by ``scorer_type`` (a Scorer subclass offers
    the searches the study compares the filter with: benchmarks/searches.py).
    """
    if alignment not in ALIGNMENTS:
        raise CrossFitError(f'unknown alignment {alignment!r}: use one of {ALIGNMENTS}')
    encoded = sorted(encoded, key=lambda e: e.name)
    names = [e.name for e in encoded]
    if not encoded:
        raise CrossFitError(f'cross-fitting needs at least {MIN_DEMONSTRATIONS} '
                            'demonstrations; got 0')
    cameras = camera_names(encoded)
    if len(names) < MIN_DEMONSTRATIONS:
        raise CrossFitError(f'cross-fitting needs at least {MIN_DEMONSTRATIONS} '
                            f'demonstrations; got {len(names)}')
    fold_of = assign_folds(names, min(folds, len(names)), seed)
    settings = filter_settings or FilterSettings()
    if steps is None:
        steps = default_steps([len(e) for e in encoded])
    signals, method = alignment_signals(list(encoded))
    aligner = Aligner(signals) if alignment == 'dtw' else None
    if aligner is None:
        method = 'normalised progress'

    def memory_of(episodes: Sequence[EncodedEpisode], members: list[int], config: dict,
                  **extra: Any) -> tuple[Memory, EncodedEpisode, np.ndarray]:
        """The memory of ``episodes[members]``, its reference episode and frame rows."""
        chosen = [episodes[i] for i in members]
        if aligner is not None:
            aligned = aligner.align(members, steps)
            extra['frame_steps'] = aligned.pairs
            reference, rows = chosen[aligned.medoid], aligned.reference_frames
        else:
            reference, rows = chosen[0], step_to_frame(len(chosen[0]), steps)
        built = assemble_memory(
            features=[e.cameras for e in chosen], joints=[e.joints for e in chosen],
            reference_frames=None, encoder_config=config, grid=grid, steps=steps,
            alignment=method, camera=cameras[0], camera_metadata=camera_metadata, **extra)
        return built, reference, rows

    # The memory that ships, from every demonstration (its PCA, if any, reduces all folds).
    memory, reference, reference_rows = memory_of(encoded, list(range(len(names))),
                                                  encoder_config, pca_dims=pca_dims)
    if reference_frames is not None:
        frames = reference_frames(reference, reference_rows)
        for camera in memory.cameras:
            camera.reference_frames = reference_frame_bytes(frames[camera.name], steps)
    memory.metadata.update({
        'seed': seed, 'folds': {name: fold_of[name] for name in names}, 'search': search,
        'reference_episode': reference.name, 'pace': measure_pace(reference, steps),
        'filter': settings.to_dict(),
        # the live node reorders joint states by these names
        'joint_names': reference.joint_names if reference.joints is not None else None})
    memory.metadata.update(scorer_for(memory, scorer_type=scorer_type).settings())
    reduced = [memory.reduce(e) for e in encoded]

    with_joints: dict[int, dict[str, EpisodeScores]] = {}
    without_joints: dict[int, dict[str, EpisodeScores]] = {}
    has_joints = memory.joint_mean is not None
    labels = sorted(set(fold_of.values()))
    for label in tqdm(labels, desc='calibrating', unit='fold', disable=not progress):
        inside = [i for i, name in enumerate(names) if fold_of[name] == label]
        outside = [i for i, name in enumerate(names) if fold_of[name] != label]
        fold_memory, _, _ = memory_of(reduced, outside, memory.first.encoder_config,
                                      reduction_state=memory.first.reduction or None)
        fold_memory.metadata.update({key: memory.metadata[key] for key in FOLD_METADATA
                                     if key in memory.metadata})
        scorer = scorer_for(fold_memory, device=device, scorer_type=scorer_type)
        for i in inside:
            with_joints[i] = score_calibration_episode(scorer, reduced[i])
            if has_joints:
                without_joints[i] = score_calibration_episode(scorer, reduced[i],
                                                              joints=False)
    order = range(len(names))
    return CrossFit(memory=memory, names=names, folds=[fold_of[n] for n in names],
                    with_joints=[with_joints[i] for i in order],
                    without_joints=[without_joints[i] for i in order] if has_joints else None,
                    alignment=method, reference=reference.name)


def calibrated_memory(encoded: Sequence[EncodedEpisode], encoder_config: dict[str, Any],
                      grid: tuple[int, int], *, steps: int | None, alpha: float,
                      patch_fraction: float = DEFAULT_PATCH_FRACTION,
                      mask: np.ndarray | None = None,
                      delta: float | None = None, **fit: Any) -> tuple[Memory, dict]:
    """A memory of every encoded demonstration, calibrated on their out-of-fold scores
    (``cross_fit``, which takes the other keywords); returns it with a summary."""
    check_demonstrations(len(encoded), alpha, delta)
    fitted = cross_fit(encoded, encoder_config, grid, steps=steps, **fit)
    thresholds, without = fitted.calibrate(alpha, patch_fraction, mask, delta)
    memory = fitted.memory
    memory.calibration, memory.calibration_meta = calibration_to_state(thresholds, without)
    summary = {
        'episodes': len(fitted.names), 'frames': sum(len(e) for e in encoded),
        'skipped_frames': sum(e.skipped for e in encoded),
        'folds': len(set(fitted.folds)), 'steps': memory.steps, 'grid': list(grid),
        'feature_dim': memory.first.feature_dim, 'search': memory.metadata['search'],
        'cameras': list(memory.camera_names),
        'alpha': alpha, 'delta': delta, 'alignment': fitted.alignment,
        'reference_episode': fitted.reference, 'patch_fraction': patch_fraction,
        'thresholds': thresholds.summary(),
        'thresholds_without_joints': None if without is None else without.summary(),
    }
    return memory, summary
