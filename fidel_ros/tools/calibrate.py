"""`fidel calibrate`: a memory's bands recalibrated on successful runs of the deployed policy.

The memory (its per-step statistics, alignment, scorer settings, per-step models and
channel scales) stays the demonstrations'; each run is scored against it exactly as the
node scores frames (the same encoder and scorer, its stamps, its joint states paired by the
node's rule) and the bands become the conformal quantiles of the runs' episode statistics
(fidel_ros.core.detection.calibration.calibrate_on_runs): the false-alarm guarantee then
holds for runs of that policy (docs/guarantee.md, "Calibrated on the policy's runs").

Runs have the memory's cameras, read as frame sets by the node's pairing rule
(fidel_ros.tools.cameras); with several cameras one fused band for the robot is
recalibrated (``calibrate_cameras_on_runs``).

Refused before anything is encoded: too few runs for alpha (and delta), a run named like
one of the memory's demonstrations, runs whose labels mark an anomaly or a failure, runs
of another task (LeRobot datasets say theirs) or of another camera (frame size, kind of
frame), and an existing output without --force.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
import math
from pathlib import Path
import time

import numpy as np
import torch
from tqdm import tqdm

from fidel_ros.core.choices import DEFAULT_JOINT_TOPIC, DEFAULT_RULE
from fidel_ros.core.detection.calibration import calibrate_cameras_on_runs
from fidel_ros.core.detection.conformal import (check_alpha, check_calibration_size,
                                                check_delta, EpisodeScores, rank_from_top)
from fidel_ros.core.detection.scoring import scorer_for
from fidel_ros.core.detection.threshold_state import calibration_from_state, \
    calibration_to_state
from fidel_ros.core.detection.fusion import RobotThresholds
from fidel_ros.core.device import resolve_device
from fidel_ros.core.encoders.backbones import encoder_from_config
from fidel_ros.core.encoders.encoder import Encoder
from fidel_ros.core.memory.crossfit import EncodedEpisode, score_calibration_episode
from fidel_ros.core.memory.file import check_destination, load_memory, MIN_FREE_BYTES, \
    save_memory
from fidel_ros.core.memory.memory import CameraMemory, Memory
from fidel_ros.errors import ToolError
from fidel_ros.io.bags import Frame
from fidel_ros.io.episodes import dataset_tasks, EpisodeSource, find_episodes
from fidel_ros.io.images import kind_refusal
from fidel_ros.io.labels import read_labels
from fidel_ros.io.lerobot import STATE_KEY
from fidel_ros.io.storage import memory_frame_kind
from fidel_ros.runtime.channels import display_name
from fidel_ros.runtime.joints import pair_nearest
from fidel_ros.runtime.settings import SETTING
from fidel_ros.tools.build import check_output
from fidel_ros.tools.cameras import CameraInput, first_camera_frame, FrameSets, memory_inputs
from fidel_ros.tools.signals import StopSignals

# A band this many times the demonstrations' means the policy departs from them: said.
WIDE_BAND_RATIO = 2.0
# A band this many times theirs sees almost no failure: refused unless accepted. Runs of a
# policy at another pace measured 2.9-3.4 times (docs/benchmarks.md, "Pace"); runs of
# another scene (mirrored frames) 15.8 times.
REFUSED_BAND_RATIO = 5.0
# How many of the runs beyond WIDE_BAND_RATIO times the demonstrations' band are named.
FAR_RUNS_SHOWN = 5


class CalibrateError(ToolError, ValueError):
    """The runs cannot calibrate the memory; the message says why and what to do."""


@dataclass
class RunScores:
    """One run scored against the memory, each camera's scores: with its joint states and
    without (the path of frames that come without them; None when the memory has no
    joints)."""

    name: str
    frames: int
    with_joints: dict[str, EpisodeScores]
    without_joints: dict[str, EpisodeScores] | None


@dataclass
class CalibrateReport:
    """What `fidel calibrate` wrote and how the bands moved."""

    output: Path
    memory: Memory
    runs: list[str]
    alpha: float
    delta: float | None
    bands: dict[str, tuple[float, float]]  # path -> (demonstrations' band, runs' band)
    alarmed_before: int  # runs the demonstrations' band would have alarmed
    seconds: float
    warnings: list[str] = field(default_factory=list)
    # The run whose statistic is the runs' band, its frame and the channel largest there
    # (None when the band is the demonstrations').
    band_run: tuple[str, int, str] | None = None
    # The runs whose statistic is more than WIDE_BAND_RATIO times the demonstrations' band:
    # (run, that ratio, its frame, the channel largest there), the largest first.
    far_runs: list[tuple[str, float, int, str]] = field(default_factory=list)

    def band_source(self) -> str:
        """Which statistic is the band (of the first path): the k-th largest of the runs'
        or the demonstrations' band, and, when one run sets it, how many runs would not."""
        before, after = next(iter(self.bands.values()))
        if after <= before:
            return 'the demonstrations\' band (the runs\' is not above it)'
        n = len(self.runs)
        k = rank_from_top(n, self.alpha, self.delta) or 0  # runs too few are refused before
        where = ('' if self.band_run is None else
                 f' (run {self.band_run[0]}, frame {self.band_run[1]}, channel '
                 f'{self.band_run[2]})')
        if k != 1:
            return f'the {_ordinal(k)} largest of the {n} runs\' statistics{where}'
        more = next(m for m in range(n + 1, 100 * n + 1000)
                    if (rank_from_top(m, self.alpha, self.delta) or 0) >= 2)
        return (f'the largest of the {n} runs\' statistics{where}: one unusual run sets it; '
                f'with {more} runs it is the 2nd largest')

    def text(self) -> str:
        """The summary `fidel calibrate` prints."""
        guarantee = (f'alpha {self.alpha:g}' + (f', delta {self.delta:g} (training-'
                     'conditional)' if self.delta is not None else ' (marginal)'))
        lines = [f'memory written to {self.output}',
                 f'  calibrated on {len(self.runs)} successful runs of the policy, '
                 f'{guarantee}']
        for path, (before, after) in self.bands.items():
            lines.append(f'  band {path:14s} {before:.3f} (demonstrations) -> {after:.3f} '
                         '(runs)')
        lines.append(f'  band set by  {self.band_source()}')
        lines.append(f'  runs the demonstrations\' band alarms: {self.alarmed_before} of '
                     f'{len(self.runs)}')
        far = ', '.join(f'{name} ({ratio:.1f} times, frame {frame}, {channel})'
                        for name, ratio, frame, channel in self.far_runs[:FAR_RUNS_SHOWN])
        more = len(self.far_runs) - FAR_RUNS_SHOWN
        lines.append(f'  runs beyond {WIDE_BAND_RATIO:g} times the demonstrations\' band: '
                     f'{len(self.far_runs)} of {len(self.runs)}' + (f': {far}' if far else '')
                     + (f' and {more} more' if more > 0 else ''))
        lines.append(f'  guarantee  a new run of this policy, exchangeable with these, alarms '
                     f'with probability at most {self.alpha:g} (docs/guarantee.md)')
        lines.append(f'  time      {self.seconds:.1f} s')
        lines += [f'warning: {w}' for w in self.warnings]
        return '\n'.join(lines)


def far_runs(thresholds: RobotThresholds, scored: Sequence[RunScores]
             ) -> list[tuple[str, float, int, str]]:
    """(run, its statistic over the demonstrations' band, the frame, the channel largest
    there) of each run whose statistic is more than WIDE_BAND_RATIO times that band (the
    demonstrations' ``thresholds``), the largest first: the runs to look at before the
    memory goes on the robot."""
    far = []
    for run in scored:
        statistic = thresholds.fused_statistic(run.with_joints)
        ratio = float(np.nanmax(statistic)) / thresholds.h_fused
        if ratio > WIDE_BAND_RATIO:
            far.append((run.name, ratio, *_largest_channel(thresholds, run, statistic)))
    return sorted(far, key=lambda item: -item[1])


def _largest_channel(thresholds: RobotThresholds, run: RunScores,
                     statistic: np.ndarray) -> tuple[int, str]:
    """The run's frame of largest fused ``statistic`` (thresholds.fused_statistic of it) and
    the channel largest over its scale there."""
    frame = int(np.nanargmax(statistic))
    channels = thresholds.channel_values(run.with_joints)
    scaled = {name: float(values[frame]) / thresholds.fused_scales[name]
              for name, values in channels.items()
              if name in thresholds.fused_scales and math.isfinite(values[frame])}
    return frame, display_name(max(scaled, key=lambda name: scaled[name]))


def band_run(thresholds: RobotThresholds, scored: Sequence[RunScores]
             ) -> tuple[str, int, str] | None:
    """(run, frame, channel) of the run whose fused statistic is the band of the runs'
    ``thresholds``, at its largest frame and the channel largest over its scale there; None
    when no run's statistic is the band (the demonstrations' is higher)."""
    if thresholds.band_source != 'runs':
        return None
    # the runs' sups, in the order calibrate_cameras_on_runs was given them
    matches = np.flatnonzero(thresholds.fused_stats_b == thresholds.h_fused)
    if not matches.size:
        return None
    run = scored[int(matches[0])]
    return (run.name,
            *_largest_channel(thresholds, run, thresholds.fused_statistic(run.with_joints)))


def _ordinal(k: int) -> str:
    return f'{k}{"th" if 10 <= k % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(k % 10, "th")}'


def encode_run(source: EpisodeSource, encoder: Encoder, memory: Memory, *,
               cameras: Sequence[CameraInput], joint_topic: str, joint_slop_s: float,
               frame_slop_s: float = float(SETTING['frame_slop_s'].default),
               progress: tqdm | None = None) -> EncodedEpisode:
    """Encode every frame set of one run with the memory's encoder, its joint states paired
    by the node's rule; CalibrateError for a frame of another camera, a frame without a
    usable joint state (a memory with joints) or frames in no frame set (several cameras:
    a calibration run must be scored whole, as the node would score it)."""
    frame_sets = FrameSets(source, cameras, joint_topic, frame_slop_s)
    names = memory.metadata.get('joint_names') or None
    dim = memory.joint_dim or 0
    features: dict[str, list[torch.Tensor]] = {c.name: [] for c in cameras}
    batches: dict[str, list[np.ndarray]] = {c.name: [] for c in cameras}
    joints: list[np.ndarray] = []
    stamps: list[int] = []
    indices: list[int] = []
    unpaired: list[str] = []

    def flush(name: str) -> None:
        if batches[name]:
            features[name].append(encoder.encode(np.stack(batches[name])).cpu())
            batches[name].clear()

    for frame_set in frame_sets:
        first = first_camera_frame(frame_set)
        for name, frame in frame_set.frames.items():
            _check_camera_frame(source, memory.camera(name), frame, frame_sets.several)
        if dim:
            paired = pair_nearest(first.stamp_ns, first.joint_state(), joint_slop_s,
                                  names, dim)
            if paired.positions is None:
                unpaired.append(f'frame {first.index}: {paired.reason}')
            else:
                joints.append(paired.positions)
        for name, frame in frame_set.frames.items():
            batches[name].append(frame.rgb)
            if len(batches[name]) == encoder.batch_size:
                flush(name)
        stamps.append(int(first.stamp_ns))
        indices.append(int(first.index))
        if progress is not None:
            progress.update(1)
    for name in features:
        flush(name)
    first_name = cameras[0].name
    if not features[first_name]:
        why = '; '.join(frame_sets.skip_reasons[:3] + frame_sets.unpaired_reasons())
        raise CalibrateError(f'run {source.name}: no decodable image frame'
                             + (' paired into a frame set' if frame_sets.several else '')
                             + f' ({frame_sets.skipped} skipped{": " + why if why else ""}); '
                             'check --image-topic / --camera, or leave the run out')
    if frame_sets.unpaired:
        raise CalibrateError(
            f'run {source.name}: {"; ".join(frame_sets.unpaired_reasons())}; a calibration '
            'run is scored whole: check --frame-slop-s and the cameras\' stamps, or leave '
            'the run out')
    if unpaired:
        raise CalibrateError(
            f'run {source.name}: {len(unpaired)} of {len(indices)} frames have no usable '
            f'joint state ({unpaired[0]}); the memory was built with joint states, so each '
            'frame of a calibration run needs its own: check --joint-topic and '
            '--joint-slop-s, or leave the run out')
    return EncodedEpisode(source.name, {name: torch.cat(f) for name, f in features.items()},
                          np.stack(joints) if dim else None,
                          np.array(stamps, dtype=np.int64), np.array(indices, dtype=np.int64),
                          memory.first.image_size, frame_sets.skipped,
                          list(names) if names else None)


def _check_camera_frame(source: EpisodeSource, camera: CameraMemory, frame: Frame,
                        several: bool) -> None:
    """CalibrateError for a frame of another kind of camera or another size than ``camera``'s
    demonstrations'."""
    of = f', camera {camera.name}' if several else ''
    refusal = kind_refusal(memory_frame_kind(camera), (frame.kind, frame.encoding))
    if refusal is not None:
        raise CalibrateError(f'run {source.name}{of}, frame {frame.index}: {refusal}; '
                             'calibration runs must come from the memory\'s camera')
    shape = tuple(frame.rgb.shape[:2])
    expected = camera.image_size
    if expected is not None and shape != expected:
        raise CalibrateError(
            f'run {source.name}{of}, frame {frame.index}: {shape[1]}x{shape[0]} pixels, the '
            f'memory was built from {expected[1]}x{expected[0]} frames; calibration runs '
            'must come from the memory\'s camera at its resolution')


def score_run(memory: Memory, encoded: EncodedEpisode, device: str = 'cpu') -> RunScores:
    """A run scored against the memory as the node scores frames, with and without its
    joint states."""
    scorer = scorer_for(memory, device=device)
    with_joints = score_calibration_episode(scorer, encoded)
    without = (score_calibration_episode(scorer, encoded, joints=False)
               if memory.joint_dim else None)
    return RunScores(encoded.name, len(encoded), with_joints, without)


def check_runs(sources: Sequence[EpisodeSource], memory: Memory, alpha: float,
               delta: float | None, labels: str | Path | None) -> None:
    """What can be refused before encoding: too few runs, a run that is a demonstration of
    the memory, runs the labels mark as failing, runs of another task."""
    names = [s.name for s in sources]
    if len(set(names)) != len(names):
        raise CalibrateError('two runs have the same name; episode names come from the bag '
                             'directory or file name and must be unique')
    check_calibration_size(len(names), alpha, delta, runs=True)
    demonstrations = set((memory.metadata.get('folds') or {}).keys())
    reused = sorted(set(names) & demonstrations)
    if reused:
        raise CalibrateError(
            f'{", ".join(reused[:4])}: named like demonstrations of the memory; calibration '
            'runs must be new runs of the policy, which the memory never saw')
    if labels is not None:
        by_name = read_labels(labels)
        missing = [n for n in names if n not in by_name]
        if missing:
            raise CalibrateError(f'{labels} has no labels for {", ".join(missing[:4])}; '
                                 'label every run, or leave --labels out')
        failing = [n for n in names if _marked(by_name[n].anomaly)
                   or _marked(by_name[n].failure)]
        if failing:
            raise CalibrateError(
                f'{", ".join(failing[:4])}: {labels} marks anomalous or failing frames; '
                'calibrate on successful runs only (a failed run would widen the band until '
                'failures like it pass)')
    task = memory.task
    tasks = dataset_tasks(list(sources))
    if task and tasks and task not in tasks:
        raise CalibrateError(
            f'the runs are of the task(s) {tasks}, the memory of {task!r}: runs of another '
            'task cannot calibrate it')


def calibrate_memory(memory_path: str | Path, runs: Sequence[str | Path],
                     output: str | Path, *, alpha: float | None = None,
                     delta: float | None = None, labels: str | Path | None = None,
                     image_topic: str | Sequence[str] | None = None,
                     joint_topic: str | None = None,
                     camera: str | Sequence[str] | None = None,
                     episodes: set[int] | None = None,
                     state_key: str = STATE_KEY,
                     joint_slop_s: float = float(SETTING['joint_slop_s'].default),
                     frame_slop_s: float = float(SETTING['frame_slop_s'].default),
                     encoder_weights: str | None = None, device: str = 'auto',
                     force: bool = False, force_camera: bool = False,
                     accept_wide_band: bool = False, progress: bool = True
                     ) -> CalibrateReport:
    """`fidel calibrate`: score successful runs of the deployed policy against a memory and
    write the memory with its bands calibrated on them to ``output``.

    ``alpha`` defaults to the memory's; the cameras' topics and keys to those it was built
    from (``image_topic`` and ``camera``: NAME=SOURCE, or SOURCE for a memory of one
    camera); another topic or key than the memory's is refused unless ``force_camera``
    (the same camera recorded under another name: the frames' size and kind are still
    checked). A band more than REFUSED_BAND_RATIO times the demonstrations' is refused
    (nothing written) unless ``accept_wide_band``: runs that unlike the demonstrations are
    of another task, scene or camera, or not successes, and would leave a monitor that sees
    almost no failure. Raises a FidelError (CalibrateError, CalibrationError,
    MemoryFileError, ...) saying what to change. Without ``force`` a file another process
    wrote to ``output`` meanwhile is never replaced (MemoryExistsError); SIGINT and SIGTERM
    raise tools.signals.Interrupted and leave no temporary file.
    """
    started = time.monotonic()
    with StopSignals():
        check_output(output, force)
        memory = load_memory(memory_path)
        # before the runs are encoded: the output is about the memory's size
        check_destination(output, Path(memory_path).stat().st_size + MIN_FREE_BYTES)
        if not memory.calibration:
            raise CalibrateError(f'{memory_path} holds no calibration; build it with '
                                 '`fidel build-memory`')
        thresholds, without = calibration_from_state(memory.calibration, memory.calibration_meta,
                                                     memory.camera_names)
        alpha = thresholds.alpha if alpha is None else check_alpha(alpha)
        delta = check_delta(delta)
        cameras, camera_notes = memory_inputs(
            memory, [image_topic] if isinstance(image_topic, str) else image_topic or [],
            [camera] if isinstance(camera, str) else camera or [], force_camera)
        joint_topic = joint_topic or memory.metadata.get('joint_topic') or DEFAULT_JOINT_TOPIC
        sources = find_episodes(runs, state_key=state_key, episodes=episodes)
        if not sources:
            raise CalibrateError(f'no recordings found in {list(map(str, runs))}: give bag '
                                 'directories, .mcap or .db3 files, folders of bags, or LeRobot '
                                 'dataset directories')
        check_runs(sources, memory, alpha, delta, labels)
        device = resolve_device(device)
        encoder = encoder_from_config(memory.first.encoder_config, device=device,
                                      weights=encoder_weights,
                                      reduction_state=memory.first.reduction)
        lengths = {s.name: len(FrameSets(s, cameras, joint_topic, frame_slop_s))
                   for s in sources}
        if labels is not None:
            _check_labels_cover(lengths, read_labels(labels), labels)
        total = sum(lengths.values())
        bar = tqdm(total=total, desc='encoding runs', unit='frame', disable=not progress)
        scored = []
        for source in sorted(sources, key=lambda s: s.name):
            encoded = encode_run(source, encoder, memory, cameras=cameras,
                                 joint_topic=joint_topic, joint_slop_s=joint_slop_s,
                                 frame_slop_s=frame_slop_s, progress=bar)
            scored.append(score_run(memory, encoded, device=device))
        bar.close()
        recalibrated = calibrate_cameras_on_runs(thresholds, [r.with_joints for r in scored],
                                                 alpha, delta)
        bands = {'with joints' if without is not None else 'cp_fused':
                 (thresholds.h_fused, recalibrated.h_fused)}
        recalibrated_without = None
        if without is not None:
            runs_without = [r.without_joints for r in scored if r.without_joints is not None]
            recalibrated_without = calibrate_cameras_on_runs(without, runs_without, alpha, delta)
            bands['without joints'] = (without.h_fused, recalibrated_without.h_fused)
        check_band_ratios(bands, accept_wide_band)
        alarmed = sum(_alarms(thresholds, r.with_joints) for r in scored)
        memory.calibration, memory.calibration_meta = calibration_to_state(recalibrated,
                                                                           recalibrated_without)
        memory.metadata['calibration_runs'] = {
            'runs': [r.name for r in scored], 'frames': sum(r.frames for r in scored),
            'alpha': alpha, 'delta': delta,
            'demonstration_bands': {path: before for path, (before, _) in bands.items()}}
        save_memory(memory, output, replace=force)
        warnings = [note.removeprefix('warning: ') for note in camera_notes]
        far = far_runs(thresholds, scored)
        if far:
            warnings.append(
                f'{len(far)} of the {len(scored)} runs go beyond {WIDE_BAND_RATIO:g} times the '
                'demonstrations\' band (named above): look at them before the memory goes on '
                'the robot; a run whose task succeeds can still do what no demonstration did '
                '(retry, chase its object), and calibrating on it lets runs like it pass')
        for path, before, after in _widened(bands, WIDE_BAND_RATIO):
            warnings.append(
                f'the runs\' band ({path}) is {after / before:.1f} times the '
                'demonstrations\': the policy departs from the demonstrations, and a '
                'failure must depart further to be seen; demonstrations recorded at the '
                'policy\'s pace would keep more of the detection')
        return CalibrateReport(Path(output), memory, [r.name for r in scored], alpha, delta, bands,
                               alarmed, time.monotonic() - started, warnings,
                               band_run(recalibrated, scored), far)


def _check_labels_cover(lengths: dict[str, int], by_name: dict, labels: str | Path) -> None:
    """Refuse runs whose labels miss some of their frames or name frames they lack: an
    unlabelled frame may be a failure, and labels of another length another recording."""
    for name, n in sorted(lengths.items()):
        frames = set(by_name[name].frames.tolist())
        if frames != set(range(n)):
            lacking = n - len(frames & set(range(n)))
            beyond = len(frames - set(range(n)))
            raise CalibrateError(
                f'{name}: {labels} labels {len(frames)} frame(s) of its {n} ({lacking} '
                f'unlabelled, {beyond} past its end): label every frame of each run (frames '
                '0 to its last), or leave --labels out')


def _widened(bands: dict[str, tuple[float, float]], ratio: float
             ) -> list[tuple[str, float, float]]:
    """(path, demonstrations' band, runs' band) of each band the runs made more than
    ``ratio`` times the demonstrations'."""
    return [(path, before, after) for path, (before, after) in bands.items()
            if math.isfinite(before) and before > 0 and after > ratio * before]


def check_band_ratios(bands: dict[str, tuple[float, float]], accept_wide_band: bool) -> None:
    """Refuse (CalibrateError) a runs' band more than REFUSED_BAND_RATIO times the
    demonstrations' (``bands``: path -> (demonstrations', runs')) unless accepted."""
    widened = _widened(bands, REFUSED_BAND_RATIO)
    if widened and not accept_wide_band:
        path, before, after = widened[0]
        raise CalibrateError(
            f'the runs\' band ({path}) would be {after / before:.1f} times the '
            f'demonstrations\' ({before:.3g} -> {after:.3g}): runs this unlike the '
            'demonstrations are of another task, scene or camera, or not successes, and '
            'a monitor with that band sees almost no failure; check the runs, or pass '
            '--accept-wide-band if they are right; nothing was written')


def _marked(flags: np.ndarray | None) -> bool:
    return flags is not None and bool(flags.any())


def _alarms(thresholds: RobotThresholds, run: dict[str, EpisodeScores]) -> bool:
    """Whether the monitor's rule alarms anywhere in the run under these thresholds."""
    return thresholds.decide_episode(run).alarm(DEFAULT_RULE)
