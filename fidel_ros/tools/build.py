"""`fidel build-memory`: demonstrations in, a calibrated memory file out.

Steps (DESIGN.md section 1): check what can be checked before encoding (an existing file
at the destination without force, a split too small for alpha: ``split_problem``, frame
sizes that differ), split the demonstrations into the memory half Y and the calibration
halves E_A and E_B, encode every frame, build the per-step statistics from Y, score E_A
and E_B against that memory, calibrate the conformal thresholds, and save it all in one
safetensors file.
"""

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
import sys
import time

import numpy as np
import torch
from tqdm import tqdm

from fidel_ros.errors import ToolError
from fidel_ros.core.calibration import calibrate
from fidel_ros.core.conformal import (EpisodeScores, min_alpha, min_calibration_size,
                                      split_sizes)
from fidel_ros.core.device import resolve_device
from fidel_ros.core.backbones import build_encoder, DEFAULT_ENCODER
from fidel_ros.core.encoders import Encoder
from fidel_ros.core.masks import load_mask
from fidel_ros.core.alignment import align_episodes, FilterSettings
from fidel_ros.core.choices import (ALIGNMENTS, DEFAULT_ALIGNMENT, DEFAULT_IMAGE_TOPIC,
                                    DEFAULT_JOINT_TOPIC, DEFAULT_SEARCH)
from fidel_ros.core.memory import Memory
from fidel_ros.core.memory_build import (build_memory as assemble_memory, default_steps,
                                         step_to_frame)
from fidel_ros.core.memory_file import check_destination, MIN_FREE_BYTES, save_memory
from fidel_ros.core.split import split_episodes
from fidel_ros.core.scoring import Scorer, scorer_for
from fidel_ros.core.threshold_state import thresholds_to_state
from fidel_ros.io.episodes import dataset_tasks, EpisodeSource, find_episodes
from fidel_ros.io.lerobot import STATE_KEY
from fidel_ros.io.storage import describe, source_metadata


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


def score_calibration_episode(scorer: Scorer, episode: EncodedEpisode) -> EpisodeScores:
    """Score a calibration episode exactly as live frames are: in order, with the elapsed
    time between frames from their stamps."""
    frames = scorer.score_episode(episode.features, episode.joints, episode.stamps_ns)
    return EpisodeScores(scores=np.array([f.score for f in frames], dtype=np.float64),
                         t_min=np.array([f.t_min for f in frames], dtype=np.int64),
                         heatmaps=np.stack([f.heatmap for f in frames]).astype(np.float32),
                         name=episode.name,
                         joint_scores=np.array([f.joint_score for f in frames], np.float64),
                         regress=np.array([f.regress for f in frames], np.float64))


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


def split_problem(n_demonstrations: int, alpha: float) -> str | None:
    """Why ``n_demonstrations`` cannot make a memory calibrated at ``alpha`` (None: they
    can), with a hint that works. THE one test of "enough demonstrations" (check_split and
    the front of build_memory use it): it states what calibration needs of the split.

    Today's split (core.memory.split_episodes): ceil(N/2) build the memory, the rest split
    into E_A (per-step statistics: at least 1 episode) and E_B (the conformal quantile: at
    least ceil(1/alpha) - 1 episodes, core.conformal.min_calibration_size).
    """
    needed_b = min_calibration_size(alpha)  # also refuses an alpha outside (0, 1)

    def enough(n: int) -> bool:
        _, n_a, n_b = split_sizes(n)
        return n_a >= 1 and n_b >= needed_b

    if enough(n_demonstrations):
        return None
    required = next(n for n in range(1, 4 * needed_b + 8) if enough(n))
    n_memory, n_a, n_b = split_sizes(n_demonstrations)
    hint = f'record {required - n_demonstrations} more'
    if n_a >= 1 and n_b >= 1:  # a larger alpha is enough for this split: the smallest one
        hint += f' or use alpha >= {min_alpha(n_b)}'
    else:  # no alpha is enough with E_A or E_B empty: the fewest that take a larger one
        fewest = next(n for n in range(n_demonstrations, 8) if min(split_sizes(n)[1:]) >= 1)
        if fewest < required:
            hint += (f', or {fewest - n_demonstrations} more and use alpha >= '
                     f'{min_alpha(split_sizes(fewest)[2])}')
        hint += ' (with E_A or E_B empty no alpha is enough)'
    return (f'alpha={alpha:g} needs at least {required} demonstrations: half build the '
            f'memory, the rest split into E_A (at least 1, for the per-step statistics) and '
            f'E_B (at least {needed_b}, for the conformal quantile); {n_demonstrations} '
            f'give memory {n_memory}, E_A {n_a}, E_B {n_b}; {hint}')


def check_split(n_demonstrations: int, alpha: float) -> None:
    """Raise BuildError when ``n_demonstrations`` cannot be calibrated at ``alpha``."""
    problem = split_problem(n_demonstrations, alpha)
    if problem is not None:
        raise BuildError(problem)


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
                              pca_dims: int | None = None, search: str = DEFAULT_SEARCH,
                              alignment: str = DEFAULT_ALIGNMENT,
                              filter_settings: FilterSettings | None = None,
                              progress: bool = True) -> tuple[Memory, dict]:
    """Build and calibrate a memory; returns it with a summary of what was done.

    ``alignment``: 'dtw' (each memory demonstration warped onto the medoid one, whose frames
    become the reference frames) or 'progress' (uniform time scaling).
    """
    if alignment not in ALIGNMENTS:
        raise BuildError(f'unknown alignment {alignment!r}: use one of {ALIGNMENTS}')
    started = time.monotonic()
    names = [s.name for s in sources]
    if len(set(names)) != len(names):
        raise BuildError('two demonstrations have the same name; episode names come from the '
                         'bag directory or file name and must be unique')
    split = split_episodes(names, seed)
    check_split(len(names), alpha)
    by_name = {s.name: s for s in sources}
    settings = filter_settings or FilterSettings()

    lengths = {name: len(by_name[name].open(image_topic=image_topic, joint_topic=joint_topic,
                                            camera=camera)) for name in names}
    if steps is None:
        steps = default_steps([lengths[n] for n in split.memory])
    total_frames = sum(lengths.values())
    bar = tqdm(total=total_frames, desc='encoding', unit='frame', disable=not progress)
    encoded = {}
    for name in split.memory + split.calib_a + split.calib_b:
        encoded[name] = encode_episode(by_name[name], encoder, image_topic, joint_topic,
                                       camera, bar)
    bar.close()

    sizes = {e.image_size for e in encoded.values() if e.image_size is not None}
    if len(sizes) != 1:
        raise BuildError(f'demonstrations have different frame sizes {sorted(sizes)}; record '
                         'them all with the same camera resolution')
    image_size = sizes.pop()
    grid = encoder.grid
    mask = load_mask(mask_path, grid, image_size) if mask_path else None

    memory_episodes = [encoded[n] for n in split.memory]
    if alignment == 'dtw':
        signals, method = alignment_signals(memory_episodes)
        aligned = align_episodes(signals, steps)
        frame_steps, reference = aligned.pairs, memory_episodes[aligned.medoid]
        reference_rows = aligned.reference_frames
    else:
        method, frame_steps = 'normalised progress', None
        reference = memory_episodes[0]
        reference_rows = step_to_frame(len(reference.features), steps)
    assert reference.frame_indices is not None
    reference_frames = read_frames(by_name[reference.name],
                                   reference.frame_indices[reference_rows], image_topic,
                                   joint_topic, camera)
    pace = measure_pace(reference, steps)
    memory = assemble_memory(
        features=[e.features for e in memory_episodes],
        joints=[e.joints for e in memory_episodes],
        reference_frames=reference_frames, encoder_config=encoder.config, grid=grid,
        steps=steps, pca_dims=pca_dims, frame_steps=frame_steps, alignment=method,
        metadata={'task': task, 'seed': seed, 'image_size': list(image_size),
                  'split': {'memory': split.memory, 'calib_a': split.calib_a,
                            'calib_b': split.calib_b},
                  'image_topic': image_topic, 'joint_topic': joint_topic, 'search': search,
                  'reference_episode': reference.name, 'pace': pace,
                  'filter': settings.to_dict(),
                  # the live node reorders joint states by these names
                  'joint_names': reference.joint_names if reference.joints is not None
                  else None,
                  **source_metadata(sources, image_topic, joint_topic, camera)})

    # Calibration episodes are scored exactly as the pipeline will score live frames.
    scorer = scorer_for(memory, device=str(encoder.device))
    memory.metadata.update(scorer.settings())
    calib_a = [score_calibration_episode(scorer, memory.reduce(encoded[n]))
               for n in tqdm(split.calib_a, desc='calibrating E_A', disable=not progress)]
    calib_b = [score_calibration_episode(scorer, memory.reduce(encoded[n]))
               for n in tqdm(split.calib_b, desc='calibrating E_B', disable=not progress)]
    thresholds = calibrate(calib_a, calib_b, steps=steps, alpha=alpha,
                           patch_fraction=patch_fraction, mask=mask)
    memory.calibration, memory.calibration_meta = thresholds_to_state(thresholds)
    summary = {
        'episodes': len(names), 'frames': total_frames,
        'skipped_frames': sum(e.skipped for e in encoded.values()),
        'split': {k: len(v) for k, v in
                  (('memory', split.memory), ('calib_a', split.calib_a),
                   ('calib_b', split.calib_b))},
        'steps': steps, 'grid': list(grid), 'feature_dim': memory.feature_dim,
        'encoder': encoder.name, 'search': search, 'alpha': alpha,
        'alignment': method, 'reference_episode': reference.name,
        'patch_fraction': patch_fraction,
        'thresholds': thresholds.summary(), 'seconds': round(time.monotonic() - started, 1),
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
        split = summary['split']
        domain = self.memory.encoder_config.get('domain')
        return (
            f"memory written to {self.output}\n"
            f"  episodes  {summary['episodes']} ({summary['frames']} frames, "
            f"{summary['skipped_frames']} skipped)\n"
            f"  split     memory {split['memory']}, calibration E_A {split['calib_a']}, "
            f"E_B {split['calib_b']} (seed {metadata['seed']})\n"
            f"  memory    T={summary['steps']} steps, grid {summary['grid'][0]}x"
            f"{summary['grid'][1]}, F={summary['feature_dim']} ({summary['encoder']}), "
            f"calibrated for {summary['search']} search\n"
            f"  alpha     {summary['alpha']}, patch fraction {summary['patch_fraction']}\n"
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
                 search: str = DEFAULT_SEARCH, alignment: str = DEFAULT_ALIGNMENT,
                 pca: int | None = None, device: str = 'auto', force: bool = False,
                 progress: bool = True) -> BuildReport:
    """`fidel build-memory`: encode the demonstrations, build and calibrate a memory, and
    write it to `output`.

    `demos`: bags, folders of bags or LeRobot dataset directories; `episodes` selects
    LeRobot episode indices and `state_key` their joint-state feature; `task` defaults to
    the datasets' task text. An existing file at `output` is replaced only with `force`.
    Whatever can be checked before encoding is (the destination, the split alpha needs,
    the frame sizes). Raises a FidelError (BuildError, CalibrationError, ...) saying what
    to change.
    """
    check_output(output, force)
    sources = find_episodes(demos, state_key=state_key, episodes=episodes)
    if not sources:
        raise BuildError(f'no recordings found in {list(map(str, demos))}: give bag '
                         'directories, .mcap or .db3 files, folders of bags, or LeRobot '
                         'dataset directories')
    check_split(len(sources), alpha)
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
        joint_topic=joint_topic, camera=camera, pca_dims=pca, search=search,
        alignment=alignment, progress=progress)
    save_memory(memory, output)
    return BuildReport(Path(output), memory, summary)
