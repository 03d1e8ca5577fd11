"""`fidel build-memory`: demonstrations in, a calibrated memory file out.

Steps (DESIGN.md section 1, with cross-fitted calibration in place of its split): check
what can be checked before encoding (an existing file at the destination without force,
too few demonstrations for alpha: ``demonstrations_problem``, frame sizes that differ),
encode every frame, build the per-step statistics from every demonstration, deal the
demonstrations into folds and score each fold against the memory of the others, calibrate
the conformal thresholds on those out-of-fold scores, and save it all in one safetensors
file.
"""

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
import sys
import time
from typing import Any, Callable

import numpy as np
import torch
from tqdm import tqdm

from fidel_ros.errors import ToolError
from fidel_ros.core.calibration import calibrate_cross_fitted
from fidel_ros.core.conformal import EpisodeScores, min_alpha, min_calibration_size
from fidel_ros.core.device import resolve_device
from fidel_ros.core.backbones import build_encoder, DEFAULT_ENCODER
from fidel_ros.core.encoders import Encoder
from fidel_ros.core.masks import load_mask
from fidel_ros.core.alignment import Aligner, FilterSettings
from fidel_ros.core.choices import (ALIGNMENTS, DEFAULT_ALIGNMENT, DEFAULT_IMAGE_TOPIC,
                                    DEFAULT_JOINT_TOPIC, DEFAULT_SEARCH)
from fidel_ros.core.memory import Memory
from fidel_ros.core.memory_build import (build_memory as assemble_memory, default_steps,
                                         reference_frame_bytes, step_to_frame)
from fidel_ros.core.memory_file import check_destination, MIN_FREE_BYTES, save_memory
from fidel_ros.core.scoring import Scorer, scorer_for
from fidel_ros.core.threshold_state import calibration_to_state
from fidel_ros.core.thresholds import Thresholds
from fidel_ros.io.episodes import dataset_tasks, EpisodeSource, find_episodes
from fidel_ros.io.lerobot import STATE_KEY
from fidel_ros.io.storage import describe, source_metadata


# What a fold's memory takes from the shipped one, so its scores are the live ones'.
FOLD_METADATA = ('pace', 'search', 'filter', 'scorer', 'joint_names')
# Fewest demonstrations: each fold's memory needs a few (its per-step std and medoid).
MIN_DEMONSTRATIONS = 4
DEFAULT_FOLDS = 10


class BuildError(ToolError, ValueError):
    """The demonstrations cannot make a memory; the message says why and what to do."""


@dataclass
class EncodedEpisode:
    name: str
    features: torch.Tensor                 # (N, P, F)
    joints: np.ndarray | None              # (N, J)
    stamps_ns: np.ndarray | None = None    # (N,) header stamps of the encoded frames
    frame_indices: np.ndarray | None = None  # (N,) image message index of each row
    image_size: tuple[int, int] | None = None
    skipped: int = 0
    joint_names: list[str] | None = None


def encode_episode(source: EpisodeSource, encoder: Encoder, image_topic: str,
                   joint_topic: str, camera: str | None,
                   progress: tqdm | None = None) -> EncodedEpisode:
    """Encode all frames of one episode in batches, with their stamps and joint states."""
    episode = source.open(image_topic=image_topic, joint_topic=joint_topic, camera=camera)
    features: list[torch.Tensor] = []
    joints: list[np.ndarray | None] = []
    batch: list[np.ndarray] = []
    stamps: list[int] = []
    indices: list[int] = []
    image_size = None

    def flush() -> None:
        if batch:
            features.append(encoder.encode(np.stack(batch)).cpu())
            batch.clear()

    size_skipped: list[str] = []
    for frame in episode:
        image_size = image_size or tuple(frame.rgb.shape[:2])
        if tuple(frame.rgb.shape[:2]) != image_size:  # the reader yields any size
            size_skipped.append(f'frame {frame.index}: size {frame.rgb.shape[1]}x'
                                f'{frame.rgb.shape[0]} differs from the episode\'s '
                                f'{image_size[1]}x{image_size[0]}')
            continue
        batch.append(frame.rgb)
        joints.append(frame.joints)
        stamps.append(int(frame.stamp_ns))
        indices.append(int(frame.index))
        if len(batch) == encoder.batch_size:
            flush()
        if progress is not None:
            progress.update(1)
    flush()
    if not features:
        raise BuildError(f'{source.name}: no decodable image frames '
                         f'({episode.skipped} skipped: {episode.skip_reasons[:3]})')
    has_joints = all(j is not None for j in joints)
    joint_array = (np.stack([j for j in joints if j is not None]).astype(np.float64)
                   if has_joints and joints else None)
    return EncodedEpisode(source.name, torch.cat(features), joint_array,
                          np.array(stamps, dtype=np.int64), np.array(indices, dtype=np.int64),
                          image_size, episode.skipped + len(size_skipped),
                          getattr(episode, 'joint_names', None))


def read_frames(source: EpisodeSource, indices: np.ndarray, image_topic: str,
                joint_topic: str, camera: str | None) -> list[np.ndarray]:
    """The RGB frames with the given image message indices, in the order given."""
    wanted = {int(i) for i in indices}
    frames: dict[int, np.ndarray] = {}
    for frame in source.open(image_topic=image_topic, joint_topic=joint_topic, camera=camera):
        if frame.index in wanted:
            frames[frame.index] = frame.rgb
    missing = sorted(wanted - set(frames))
    if missing:
        raise BuildError(f'{source.name}: frames {missing[:5]} could not be read again for the '
                         'reference frames; the recording changed while building')
    return [frames[int(i)] for i in indices]


def score_calibration_episode(scorer: Scorer, episode: EncodedEpisode,
                              joints: bool = True) -> EpisodeScores:
    """Score a calibration episode exactly as live frames are: in order, with the elapsed
    time between frames from their stamps (and its joint states unless ``joints`` is
    False: the path of frames that come without them)."""
    frames = scorer.score_episode(episode.features, episode.joints if joints else None,
                                  episode.stamps_ns)
    return EpisodeScores(scores=np.array([f.score for f in frames], dtype=np.float64),
                         memory_step=np.array([f.memory_step for f in frames], dtype=np.int64),
                         heatmaps=np.stack([f.heatmap for f in frames]).astype(np.float32),
                         name=episode.name,
                         joint_scores=np.array([f.joint_score for f in frames], np.float64),
                         regress=np.array([f.regress for f in frames], np.float64),
                         place_scores=np.array([f.place for f in frames], np.float64))


def alignment_signals(episodes: list[EncodedEpisode]) -> tuple[list[np.ndarray], str]:
    """What the demonstrations are aligned on: their joint states when every episode has
    them, else their image features pooled over patches."""
    if all(e.joints is not None for e in episodes):
        return ([e.joints for e in episodes if e.joints is not None],
                'dtw to the medoid demonstration, on joint states')
    return ([e.features.mean(dim=1).to(torch.float64).numpy() for e in episodes],
            'dtw to the medoid demonstration, on pooled image features')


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
    ``core.conformal.min_calibration_size(alpha, delta)`` of them, and each fold's memory
    at least MIN_FOLD_MEMORY.
    """
    needed = max(min_calibration_size(alpha, delta), MIN_DEMONSTRATIONS)
    if n_demonstrations >= needed:
        return None
    guarantee = f'alpha={alpha:g}' + (f' with delta={delta:g}' if delta is not None else '')
    hint = f'record {needed - n_demonstrations} more'
    if delta is None and n_demonstrations >= MIN_DEMONSTRATIONS:
        hint += f' or use alpha >= {min_alpha(n_demonstrations)}'
    elif delta is not None and n_demonstrations >= MIN_DEMONSTRATIONS \
            and n_demonstrations >= min_calibration_size(alpha):
        hint += ' or leave delta out (a marginal guarantee)'
    return (f'{guarantee} needs at least {needed} demonstrations (each one calibrates the '
            f'memory, scored by the memory of the other folds); you gave {n_demonstrations}; '
            f'{hint}')


def check_demonstrations(n_demonstrations: int, alpha: float,
                         delta: float | None = None) -> None:
    """Raise BuildError when ``n_demonstrations`` cannot be calibrated at alpha (delta)."""
    problem = demonstrations_problem(n_demonstrations, alpha, delta)
    if problem is not None:
        raise BuildError(problem)


def assign_folds(names: Sequence[str], folds: int, seed: int) -> dict[str, int]:
    """Fold of each demonstration: a seeded shuffle dealt round-robin into ``folds`` folds
    (as even as can be); it depends only on the set of names and the seed."""
    if isinstance(folds, bool) or not isinstance(folds, int) or folds < 2:
        raise BuildError(f'folds must be a whole number >= 2, got {folds!r}')
    ordered = sorted(str(n) for n in names)
    order = np.random.default_rng(seed).permutation(len(ordered))
    return {ordered[i]: position % folds for position, i in enumerate(order)}


def check_output(output: str | Path, force: bool) -> None:
    """An existing memory file is replaced only with ``force`` (a folder is left to
    core.memory.check_destination, which says so)."""
    path = Path(output)
    if (path.exists() or path.is_symlink()) and not path.is_dir() and not force:
        raise BuildError(f'memory file {path} exists: pass --force to replace it, or choose '
                         'another -o')


def _some(names: list[str], most: int = 4) -> str:
    shown = ', '.join(names[:most])
    return shown + (f' and {len(names) - most} more' if len(names) > most else '')


def check_image_sizes(sources: Sequence[EpisodeSource], image_topic: str, joint_topic: str,
                      camera: str | None) -> tuple[int, int]:
    """The frame size (height, width) the demonstrations share, from each one's first
    frame, before any encoding; names the demonstrations when sizes differ."""
    by_size: dict[tuple[int, int], list[str]] = {}
    for source in sources:
        frames = iter(source.open(image_topic=image_topic, joint_topic=joint_topic,
                                  camera=camera))
        try:
            first = next(frames, None)
        finally:
            close = getattr(frames, 'close', None)
            if close is not None:
                close()
        if first is None:
            where = f'camera {camera}' if camera else image_topic
            raise BuildError(f'{source.name}: no decodable image frame ({where}); check '
                             '--image-topic / --camera, or leave it out')
        height, width = first.rgb.shape[:2]
        by_size.setdefault((int(height), int(width)), []).append(source.name)
    if len(by_size) > 1:
        groups = sorted(by_size.items(), key=lambda item: (-len(item[1]), item[0]))
        listed = '; '.join(f'{w}x{h}: {_some(names)}' for (h, w), names in groups)
        raise BuildError(f'the demonstrations differ in frame size (first frames; {listed}): '
                         'record them all with the same camera resolution, or leave the '
                         'odd ones out')
    return next(iter(by_size))


def build_memory_from_sources(sources: list[EpisodeSource], encoder: Encoder, *,
                              steps: int | None, alpha: float, patch_fraction: float,
                              mask_path: str | None, seed: int, task: str,
                              image_topic: str = DEFAULT_IMAGE_TOPIC,
                              joint_topic: str = DEFAULT_JOINT_TOPIC, camera: str | None = None,
                              pca_dims: int | None = None,
                              alignment: str = DEFAULT_ALIGNMENT,
                              filter_settings: FilterSettings | None = None,
                              folds: int = DEFAULT_FOLDS, delta: float | None = None,
                              progress: bool = True) -> tuple[Memory, dict]:
    """Encode the demonstrations, then build and calibrate a memory from them
    (``calibrated_memory``); returns it with a summary of what was done."""
    started = time.monotonic()
    names = sorted(s.name for s in sources)
    if len(set(names)) != len(names):
        raise BuildError('two demonstrations have the same name; episode names come from the '
                         'bag directory or file name and must be unique')
    check_demonstrations(len(names), alpha, delta)
    by_name = {s.name: s for s in sources}
    lengths = {name: len(by_name[name].open(image_topic=image_topic, joint_topic=joint_topic,
                                            camera=camera)) for name in names}
    bar = tqdm(total=sum(lengths.values()), desc='encoding', unit='frame',
               disable=not progress)
    encoded = [encode_episode(by_name[name], encoder, image_topic, joint_topic, camera, bar)
               for name in names]
    bar.close()
    sizes = {e.image_size for e in encoded if e.image_size is not None}
    if len(sizes) != 1:
        raise BuildError(f'demonstrations have different frame sizes {sorted(sizes)}; record '
                         'them all with the same camera resolution')
    image_size = sizes.pop()
    assert image_size is not None
    mask = load_mask(mask_path, encoder.grid, image_size) if mask_path else None

    def reference_frames(episode: EncodedEpisode, rows: np.ndarray) -> list[np.ndarray]:
        assert episode.frame_indices is not None
        return read_frames(by_name[episode.name], episode.frame_indices[rows], image_topic,
                           joint_topic, camera)

    memory, summary = calibrated_memory(
        encoded, encoder.config, encoder.grid, steps=steps, alpha=alpha,
        patch_fraction=patch_fraction, mask=mask, seed=seed, pca_dims=pca_dims,
        alignment=alignment, filter_settings=filter_settings, folds=folds,
        delta=delta, reference_frames=reference_frames, device=str(encoder.device),
        progress=progress)
    memory.metadata.update({
        'task': task, 'image_size': list(image_size), 'image_topic': image_topic,
        'joint_topic': joint_topic, **source_metadata(sources, image_topic, joint_topic, camera)})
    summary.update({'encoder': encoder.name, 'seconds': round(time.monotonic() - started, 1)})
    return memory, summary


@dataclass
class CrossFit:
    """A memory of every demonstration (not yet calibrated) and each demonstration scored
    out of fold: by the memory of the other folds, exactly as the node scores frames."""

    memory: Memory
    names: list[str]
    folds: list[int]                       # fold of each demonstration, as ``names``
    with_joints: list[EpisodeScores]       # scored with its joint states (if any)
    without_joints: list[EpisodeScores] | None  # scored without (memories with joints)
    alignment: str
    reference: str

    def calibrate(self, alpha: float, patch_fraction: float = 0.05,
                  mask: np.ndarray | None = None, delta: float | None = None
                  ) -> tuple[Thresholds, Thresholds | None]:
        """The cross-fitted thresholds with and (if the memory has joints) without joints."""
        def calibrated(episodes: list[EpisodeScores]) -> Thresholds:
            return calibrate_cross_fitted(episodes, self.folds, self.memory.steps, alpha,
                                          patch_fraction=patch_fraction, mask=mask,
                                          delta=delta)

        thresholds = calibrated(self.with_joints)
        without = None if self.without_joints is None else calibrated(self.without_joints)
        return thresholds, without


def cross_fit(encoded: Sequence[EncodedEpisode], encoder_config: dict[str, Any],
              grid: tuple[int, int], *, steps: int | None, seed: int = 0,
              pca_dims: int | None = None, search: str = DEFAULT_SEARCH,
              alignment: str = DEFAULT_ALIGNMENT,
              filter_settings: FilterSettings | None = None, folds: int = DEFAULT_FOLDS,
              reference_frames: Callable[[EncodedEpisode, np.ndarray],
                                         list[np.ndarray]] | None = None,
              device: str = 'cpu', progress: bool = False) -> CrossFit:
    """The memory of every encoded demonstration and their out-of-fold scores.

    The demonstrations are dealt into ``folds`` folds (seeded); each fold is scored by the
    memory built from the other folds, with the pace and scorer settings of the memory of
    all (so its scores are the ones live frames get), with its joint states and, for a
    memory with joints, also without them. ``reference_frames(episode, rows)`` reads the
    reference episode's frames at those rows (None: the memory keeps no reference frames).

    ``alignment``: 'dtw' (each demonstration warped onto the medoid one, whose frames
    become the reference frames) or 'progress' (uniform time scaling).
    """
    if alignment not in ALIGNMENTS:
        raise BuildError(f'unknown alignment {alignment!r}: use one of {ALIGNMENTS}')
    encoded = sorted(encoded, key=lambda e: e.name)
    names = [e.name for e in encoded]
    if len(names) < MIN_DEMONSTRATIONS:
        raise BuildError(f'cross-fitting needs at least {MIN_DEMONSTRATIONS} '
                         f'demonstrations; got {len(names)}')
    fold_of = assign_folds(names, min(folds, len(names)), seed)
    settings = filter_settings or FilterSettings()
    if steps is None:
        steps = default_steps([len(e.features) for e in encoded])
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
            reference, rows = chosen[0], step_to_frame(len(chosen[0].features), steps)
        built = assemble_memory(
            features=[e.features for e in chosen], joints=[e.joints for e in chosen],
            reference_frames=None, encoder_config=config, grid=grid, steps=steps,
            alignment=method, **extra)
        return built, reference, rows

    # The memory that ships, from every demonstration (its PCA, if any, reduces all folds).
    memory, reference, reference_rows = memory_of(encoded, list(range(len(names))),
                                                  encoder_config, pca_dims=pca_dims)
    if reference_frames is not None:
        memory.reference_frames = reference_frame_bytes(
            reference_frames(reference, reference_rows), steps)
    memory.metadata.update({
        'seed': seed, 'folds': {name: fold_of[name] for name in names}, 'search': search,
        'reference_episode': reference.name, 'pace': measure_pace(reference, steps),
        'filter': settings.to_dict(),
        # the live node reorders joint states by these names
        'joint_names': reference.joint_names if reference.joints is not None else None})
    memory.metadata.update(scorer_for(memory).settings())
    reduced = [memory.reduce(e) for e in encoded]

    with_joints: dict[int, EpisodeScores] = {}
    without_joints: dict[int, EpisodeScores] = {}
    has_joints = memory.joint_mean is not None
    labels = sorted(set(fold_of.values()))
    for label in tqdm(labels, desc='calibrating', unit='fold', disable=not progress):
        inside = [i for i, name in enumerate(names) if fold_of[name] == label]
        outside = [i for i, name in enumerate(names) if fold_of[name] != label]
        fold_memory, _, _ = memory_of(reduced, outside, memory.encoder_config,
                                      reduction_state=memory.reduction or None)
        fold_memory.metadata.update({key: memory.metadata[key] for key in FOLD_METADATA
                                     if key in memory.metadata})
        scorer = scorer_for(fold_memory, device=device)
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
                      patch_fraction: float = 0.05, mask: np.ndarray | None = None,
                      delta: float | None = None, **fit: Any) -> tuple[Memory, dict]:
    """A memory of every encoded demonstration, calibrated on their out-of-fold scores
    (``cross_fit``, which takes the other keywords); returns it with a summary."""
    check_demonstrations(len(encoded), alpha, delta)
    fitted = cross_fit(encoded, encoder_config, grid, steps=steps, **fit)
    thresholds, without = fitted.calibrate(alpha, patch_fraction, mask, delta)
    memory = fitted.memory
    memory.calibration, memory.calibration_meta = calibration_to_state(thresholds, without)
    summary = {
        'episodes': len(fitted.names), 'frames': sum(len(e.features) for e in encoded),
        'skipped_frames': sum(e.skipped for e in encoded),
        'folds': len(set(fitted.folds)), 'steps': memory.steps, 'grid': list(grid),
        'feature_dim': memory.feature_dim, 'search': memory.metadata['search'],
        'alpha': alpha, 'delta': delta, 'alignment': fitted.alignment,
        'reference_episode': fitted.reference, 'patch_fraction': patch_fraction,
        'thresholds': thresholds.summary(),
        'thresholds_without_joints': None if without is None else without.summary(),
    }
    return memory, summary


@dataclass
class BuildReport:
    """What `build_memory` wrote: the memory file, the memory, and a summary of the build."""

    output: Path
    memory: Memory
    summary: dict

    def text(self) -> str:
        """The summary `fidel build-memory` prints."""
        summary, metadata = self.summary, self.memory.metadata
        domain = self.memory.encoder_config.get('domain')
        return (
            f"memory written to {self.output}\n"
            f"  episodes  {summary['episodes']} ({summary['frames']} frames, "
            f"{summary['skipped_frames']} skipped)\n"
            f"  calibration cross-fitted over {summary['folds']} folds (seed "
            f"{metadata['seed']}): every demonstration in the memory and, out of fold, in "
            f"the calibration\n"
            f"  memory    T={summary['steps']} steps, grid {summary['grid'][0]}x"
            f"{summary['grid'][1]}, F={summary['feature_dim']} ({summary['encoder']}), "
            f"calibrated for {summary['search']} search\n"
            f"  alpha     {summary['alpha']}"
            f"{'' if summary['delta'] is None else ', delta ' + str(summary['delta'])}"
            f", patch fraction {summary['patch_fraction']}\n"
            f"  source    {describe(metadata.get('source_storage'))}"
            f"{', camera ' + metadata['camera'] if metadata.get('camera') else ''}"
            f"{', domain step ' + domain if domain else ''}"
            f"\n  task      {self.memory.task!r}\n"
            f"  thresholds {summary['thresholds']}\n"
            f"  time      {summary['seconds']} s")


def build_memory(demos: Sequence[str | Path], output: str | Path, *,
                 image_topic: str = DEFAULT_IMAGE_TOPIC, joint_topic: str = DEFAULT_JOINT_TOPIC,
                 camera: str | None = None, episodes: set[int] | None = None,
                 state_key: str = STATE_KEY, encoder: str = DEFAULT_ENCODER,
                 encoder_weights: str | None = None, steps: int | None = None,
                 alpha: float = 0.1, patch_fraction: float = 0.05, mask: str | None = None,
                 seed: int = 0, task: str | None = None, domain: str | None = None,
                 alignment: str = DEFAULT_ALIGNMENT, pca: int | None = None,
                 device: str = 'auto', force: bool = False,
                 folds: int = DEFAULT_FOLDS, delta: float | None = None,
                 progress: bool = True) -> BuildReport:
    """`fidel build-memory`: encode the demonstrations, build and calibrate a memory, and
    write it to `output`.

    `demos`: bags, folders of bags or LeRobot dataset directories; `episodes` selects
    LeRobot episode indices and `state_key` their joint-state feature; `task` defaults to
    the datasets' task text. An existing file at `output` is replaced only with `force`.
    Calibration is cross-fitted over `folds` folds; `delta` asks for a training-conditional
    guarantee (README, "The guarantee"). Whatever can be checked before encoding is (the
    destination, the number of demonstrations alpha and delta need, the frame sizes).
    Raises a FidelError (BuildError, CalibrationError, ...) saying what to change.
    """
    check_output(output, force)
    sources = find_episodes(demos, state_key=state_key, episodes=episodes)
    if not sources:
        raise BuildError(f'no recordings found in {list(map(str, demos))}: give bag '
                         'directories, .mcap or .db3 files, folders of bags, or LeRobot '
                         'dataset directories')
    check_demonstrations(len(sources), alpha, delta)
    check_image_sizes(sources, image_topic, joint_topic, camera)
    if task is None:
        tasks = dataset_tasks(sources)
        task = tasks[0] if tasks else ''
        if len(tasks) > 1:
            print(f'note: the demonstrations carry {len(tasks)} tasks; the memory keeps the '
                  f'most frequent, {task!r}; give --task to choose', file=sys.stderr)
    patch_encoder = build_encoder(encoder, device=resolve_device(device),
                                  weights=encoder_weights, domain=domain)
    # Before hours of encoding: the mean and std tensors (float32) are the bulk of the file.
    grid_h, grid_w = patch_encoder.grid
    check_destination(output, 2 * 4 * (steps or 300) * grid_h * grid_w
                      * patch_encoder.feature_dim + MIN_FREE_BYTES)
    memory, summary = build_memory_from_sources(
        sources, patch_encoder, steps=steps, alpha=alpha, patch_fraction=patch_fraction,
        mask_path=mask, seed=seed, task=task, image_topic=image_topic,
        joint_topic=joint_topic, camera=camera, pca_dims=pca, alignment=alignment,
        folds=folds, delta=delta, progress=progress)
    save_memory(memory, output)
    return BuildReport(Path(output), memory, summary)
