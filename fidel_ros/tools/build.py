"""`fidel build-memory`: demonstrations in, a calibrated memory file out.

Steps (docs/method.md, steps 1-4, 11 and 14): check
what can be checked before encoding (an existing file at the destination without force,
too few demonstrations for alpha: core.memory.crossfit's ``demonstrations_problem``, frame
sizes that differ, cameras the options do not name), read each demonstration as frame sets
of its cameras (fidel_ros.tools.cameras: the node's pairing rule) and encode every frame,
then build and calibrate the memory from the encoded demonstrations
(fidel_ros.core.memory.crossfit: per-step statistics of each camera from every
demonstration, each fold scored against the memory of the others, the conformal thresholds
calibrated on those out-of-fold scores), and save it all in one safetensors file.
"""

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from numbers import Integral
from pathlib import Path
import sys
import time
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from fidel_ros.errors import ToolError
from fidel_ros.core.device import resolve_device
from fidel_ros.core.encoders.backbones import build_encoder, DEFAULT_ENCODER
from fidel_ros.core.encoders.encoder import Encoder
from fidel_ros.core.detection.conformal import check_fraction
from fidel_ros.core.detection.masks import load_mask
from fidel_ros.core.detection.phase import FilterSettings
from fidel_ros.core.choices import (DEFAULT_ALIGNMENT, DEFAULT_ALPHA, DEFAULT_FOLDS,
                                    DEFAULT_IMAGE_TOPIC, DEFAULT_JOINT_TOPIC,
                                    DEFAULT_PATCH_FRACTION)
from fidel_ros.core.memory.crossfit import (calibrated_memory, check_demonstrations,
                                            EncodedEpisode)
from fidel_ros.core.memory.memory import Memory
from fidel_ros.core.memory.file import check_destination, MIN_FREE_BYTES, save_memory
from fidel_ros.core.cameras import DEFAULT_CAMERA
from fidel_ros.io.bags import Frame
from fidel_ros.io.episodes import dataset_tasks, EpisodeSource, find_episodes
from fidel_ros.io.lerobot import STATE_KEY
from fidel_ros.io.storage import describe, source_metadata
from fidel_ros.runtime.frame_sets import FrameSet
from fidel_ros.io.joint_states import JointSample
from fidel_ros.runtime.joints import merge_nearest, order_joints
from fidel_ros.runtime.settings import SETTING
from fidel_ros.tools.cameras import (camera_inputs, camera_label, CameraInput, check_inputs,
                                     first_camera_frame, FrameSets)
from fidel_ros.tools.signals import StopSignals

DEFAULT_FRAME_SLOP_S = float(SETTING['frame_slop_s'].default)
DEFAULT_JOINT_SLOP_S = float(SETTING['joint_slop_s'].default)


class BuildError(ToolError, ValueError):
    """The demonstrations cannot make a memory; the message says why and what to do."""


def encode_frame_sets(frame_sets: FrameSets, encoder: Encoder,
                      progress: tqdm | None = None,
                      joint_names: Sequence[str] | None = None,
                      joint_slop_s: float | None = None) -> EncodedEpisode:
    """Encode every frame set of one demonstration, each camera's frames in batches, with the
    first camera's stamps, message indices and joint states.

    ``joint_names`` (the memory's joint order, `joint_order`): each joint state is taken in
    that order, by name, as the node and replay pair them (runtime.joints.order_joints); a
    state that lacks one of them is refused (BuildError). None: as recorded. A frame whose
    nearest joint state is more than ``joint_slop_s`` away (the node's pairing rule: it
    would score that frame without joints) is refused (BuildError; None: no limit). A frame set
    with a frame of another size than that camera's first is skipped (the reader yields any
    size), one whose cameras could not all be paired is counted (``unpaired``).
    """
    source = frame_sets.source
    cameras = frame_sets.cameras
    features: dict[str, list[torch.Tensor]] = {name: [] for name in cameras}
    batches: dict[str, list[np.ndarray]] = {name: [] for name in cameras}
    joints: list[np.ndarray | None] = []
    stamps: list[int] = []
    indices: list[int] = []
    sizes: dict[str, tuple[int, int]] = {}
    first_state_size: int | None = None

    def flush(name: str) -> None:
        if batches[name]:
            features[name].append(encoder.encode(np.stack(batches[name])).cpu())
            batches[name].clear()

    size_skipped: list[str] = []
    for frame_set in frame_sets:
        first = first_camera_frame(frame_set)
        if progress is not None:
            progress.update(1)
        wrong = []
        for name, frame in frame_set.frames.items():
            size = sizes.setdefault(name, tuple(frame.rgb.shape[:2]))
            if tuple(frame.rgb.shape[:2]) != size:
                wrong.append(f'{camera_label(name, frame_sets.several)}frame {frame.index}: '
                             f'size {frame.rgb.shape[1]}x{frame.rgb.shape[0]} differs from '
                             f"the episode's {size[1]}x{size[0]}")
        if wrong:
            size_skipped += wrong
            continue
        for name, frame in frame_set.frames.items():
            batches[name].append(frame.rgb)
            if len(batches[name]) == encoder.batch_size:
                flush(name)
        recorded = _recorded_state(source.name, first, joint_names)
        _check_joint_gap(source, first, recorded, joint_slop_s,
                         stamps[-1] if stamps else None)
        state = _ordered_joints(source, first, recorded, joint_names)
        if state is not None:
            if first_state_size is None:
                first_state_size = state.size
            if state.size != first_state_size:
                raise BuildError(f'{source.name}: frame {first.index}: its joint state has '
                                 f'{state.size} positions, the demonstration\'s first '
                                 f'{first_state_size}; a memory needs the same joints in every '
                                 'frame: fix the recording or leave it out')
            if not np.isfinite(state).all():
                raise BuildError(f'{source.name}: frame {first.index}: its joint state holds '
                                 'NaN or infinite positions; a memory needs finite joint states '
                                 'in every frame: fix the recording or leave it out')
        joints.append(state)
        stamps.append(int(first.stamp_ns))
        indices.append(int(first.index))
    for name in cameras:
        flush(name)
    if not features[cameras[0]]:
        unpaired = '; '.join(frame_sets.unpaired_reasons())
        raise BuildError(f'{source.name}: no decodable image frames'
                         + (f' paired into frame sets ({unpaired}; check --frame-slop-s and '
                            'the cameras\' stamps)' if unpaired else '')
                         + f' ({frame_sets.skipped} skipped: {frame_sets.skip_reasons[:3]})')
    has_joints = all(j is not None for j in joints)
    if not has_joints and any(j is not None for j in joints):
        lacking = [int(i) for i, j in zip(indices, joints) if j is None]
        raise BuildError(f'{source.name}: frame{"s" if len(lacking) > 1 else ""} '
                         f'{", ".join(map(str, lacking[:5]))}{" ..." if len(lacking) > 5 else ""}'
                         f' of {len(joints)} {"have" if len(lacking) > 1 else "has"} no joint '
                         'state (a null state value?) where the others have: the memory would '
                         'lose its joint channel; fix the recording or leave it out')
    joint_array = (np.stack([j for j in joints if j is not None]).astype(np.float64)
                   if has_joints and joints else None)
    episode = frame_sets.episode
    return EncodedEpisode(source.name, {name: torch.cat(features[name]) for name in cameras},
                          joint_array, np.array(stamps, dtype=np.int64),
                          np.array(indices, dtype=np.int64), sizes.get(cameras[0]),
                          frame_sets.skipped + len(size_skipped),
                          list(joint_names) if joint_names is not None
                          else getattr(episode, 'joint_names', None),
                          image_sizes=dict(sizes), unpaired=frame_sets.unpaired)


def encode_episode(source: EpisodeSource, encoder: Encoder, image_topic: str,
                   joint_topic: str, camera: str | None,
                   progress: tqdm | None = None,
                   joint_names: Sequence[str] | None = None) -> EncodedEpisode:
    """Encode all frames of one episode of one camera (a bag's ``image_topic``, a LeRobot
    ``camera`` key) in batches, with their stamps and joint states (``encode_frame_sets``);
    the features are one (N, P, F) tensor."""
    frame_sets = FrameSets(source, [CameraInput(DEFAULT_CAMERA, image_topic, camera)],
                           joint_topic, 0.0)
    encoded = encode_frame_sets(frame_sets, encoder, progress, joint_names)
    return replace(encoded, features=encoded.cameras[DEFAULT_CAMERA], image_sizes=None)


def _recorded_state(name: str, frame: Frame,
                    joint_names: Sequence[str] | None) -> JointSample | None:
    """The frame's joint state as the node's rule takes it from the recorded states (of
    each source the nearest; merged by joint, runtime.joints.merge_nearest; None: every
    joint the states name); None without one."""
    try:
        return merge_nearest(frame.stamp_ns, frame.joint_state(), joint_names)
    except ValueError as exc:
        raise BuildError(f'{name}: frame {frame.index}: {exc}') from None


def _check_joint_gap(source: EpisodeSource, frame: Frame, state: JointSample | None,
                     joint_slop_s: float | None, previous_stamp_ns: int | None) -> None:
    """BuildError when the frame's joint state (``state``, _recorded_state's) is further
    from it in stamp than the node pairs (``joint_slop_s``; None: no limit); the message
    says when the frame's stamp is not after the previous frame's (``previous_stamp_ns``),
    the likelier cause."""
    if joint_slop_s is None or state is None or frame.joint_stamp_ns is None:
        return
    gap_s = abs(int(state[0]) - int(frame.stamp_ns)) / 1e9
    if gap_s > joint_slop_s:
        stamped = ('; its header stamp is not after the previous frame\'s: check the camera '
                   'driver\'s stamps' if previous_stamp_ns is not None
                   and frame.stamp_ns <= previous_stamp_ns else '')
        raise BuildError(f'{source.name}: frame {frame.index}: its nearest joint state is '
                         f'{gap_s:.3g} s away, more than --joint-slop-s ({joint_slop_s:g} s, '
                         "the node's joint_slop_s, which would score that frame without "
                         f'joints){stamped}; fix the recording, leave it out, or give a larger '
                         '--joint-slop-s (and the node the same joint_slop_s)')


def _ordered_joints(source: EpisodeSource, frame: Frame, state: JointSample | None,
                    joint_names: Sequence[str] | None) -> np.ndarray | None:
    """The frame's joint state (``state``, _recorded_state's) in the memory's joint order
    (None: as recorded)."""
    if state is None or joint_names is None:
        return None if state is None else state[1]
    try:
        return order_joints(np.asarray(state[1], np.float64).reshape(-1),
                            state[2], joint_names, len(joint_names))
    except ValueError as exc:
        raise BuildError(f'{source.name}: frame {frame.index}: {exc}; every joint state of a '
                         'demonstration must name the joints of the others '
                         f'({", ".join(joint_names)})') from None


def read_frames(frame_sets: FrameSets, indices: np.ndarray) -> dict[str, list[np.ndarray]]:
    """Each camera's RGB frames of the frame sets whose first camera's frame has the given
    image message indices, in the order given."""
    wanted = {int(i) for i in indices}
    found: dict[int, dict[str, np.ndarray]] = {}
    for frame_set in frame_sets:
        index = first_camera_frame(frame_set).index
        if index in wanted:
            found[index] = {name: frame.rgb for name, frame in frame_set.frames.items()}
    missing = sorted(wanted - set(found))
    if missing:
        raise BuildError(f'{frame_sets.source.name}: frames {missing[:5]} could not be read '
                         'again for the reference frames; the recording changed while '
                         'building')
    return {name: [found[int(i)][name] for i in indices] for name in frame_sets.cameras}


def check_options(*, steps: int | None, folds: int, patch_fraction: float,
                  pca: int | None) -> None:
    """The options that are only used after the encoding, checked before it (BuildError;
    the patch fraction: CalibrationError), so that a typo costs no encoding."""
    def whole(value: Any) -> bool:
        return isinstance(value, Integral) and not isinstance(value, bool)
    if steps is not None and not (whole(steps) and steps >= 1):
        raise BuildError(f'--steps must be a whole number >= 1 (memory steps), got {steps!r}')
    if not (whole(folds) and folds >= 2):
        raise BuildError(f'--folds must be a whole number >= 2, got {folds!r}')
    if pca is not None and not (whole(pca) and pca >= 1):
        raise BuildError(f'--pca must be a whole number of dimensions >= 1, got {pca!r}')
    check_fraction(patch_fraction)


def check_output(output: str | Path, force: bool) -> None:
    """An existing memory file is replaced only with ``force`` (a folder is left to
    core.memory.file.check_destination, which says so)."""
    path = Path(output)
    if (path.exists() or path.is_symlink()) and not path.is_dir() and not force:
        raise BuildError(f'memory file {path} exists: pass --force to replace it, or choose '
                         'another -o')


def _some(names: list[str], most: int = 4) -> str:
    shown = ', '.join(names[:most])
    return shown + (f' and {len(names) - most} more' if len(names) > most else '')


def first_frames(sources: Sequence[EpisodeSource], cameras: Sequence[CameraInput],
                 joint_topic: str, frame_slop_s: float) -> dict[str, FrameSet]:
    """Each demonstration's first frame set (its cameras' first decodable frames paired, the
    first camera's with its joint state), by name: what is checked before any encoding
    (`check_image_sizes`, `joint_order`)."""
    firsts: dict[str, FrameSet] = {}
    for source in sources:
        frame_sets = FrameSets(source, cameras, joint_topic, frame_slop_s)
        reading = iter(frame_sets)
        try:
            first = next(reading, None)
        finally:
            close = getattr(reading, 'close', None)
            if close is not None:
                close()
        if first is None:
            where = ', '.join(f'camera {c.key}' if source.kind == 'lerobot' and c.key
                              else c.topic for c in cameras)
            why = '; '.join(frame_sets.unpaired_reasons()) or 'check --frame-slop-s and ' \
                'the cameras\' stamps'
            paired = f' paired into a frame set ({why})' if len(cameras) > 1 else ''
            raise BuildError(f'{source.name}: no decodable image frame ({where}){paired}; '
                             'check --image-topic / --camera, or leave it out')
        firsts[source.name] = first
    return firsts


def check_image_sizes(firsts: Mapping[str, FrameSet]) -> dict[str, tuple[int, int]]:
    """The frame size (height, width) of each camera, which the demonstrations share, from
    each one's first frame set (`first_frames`); names the demonstrations when sizes
    differ."""
    shared: dict[str, tuple[int, int]] = {}
    cameras = list(next(iter(firsts.values())).frames) if firsts else []
    for camera in cameras:
        by_size: dict[tuple[int, int], list[str]] = {}
        for name, first in firsts.items():
            height, width = first.frames[camera].rgb.shape[:2]
            by_size.setdefault((int(height), int(width)), []).append(name)
        if len(by_size) > 1:
            groups = sorted(by_size.items(), key=lambda item: (-len(item[1]), item[0]))
            listed = '; '.join(f'{w}x{h}: {_some(names)}' for (h, w), names in groups)
            of = f' of camera {camera}' if len(cameras) > 1 else ''
            raise BuildError(f'the demonstrations differ in frame size{of} (first frames; '
                             f'{listed}): record them all with the same camera resolution, '
                             'or leave the odd ones out')
        shared[camera] = next(iter(by_size))
    return shared


def joint_order(firsts: Mapping[str, FrameSet]) -> list[str] | None:
    """The memory's joint order: the joint names of the first demonstration (by name)
    whose joint states name their joints, None when none does. Every demonstration's
    joint states are then taken in that order by name (`encode_frame_sets`), as the node and
    replay pair them; demonstrations whose first states name other joints are refused,
    named with the joints they lack (BuildError)."""
    frames = {name: first_camera_frame(first) for name, first in firsts.items()}
    with_joints = sorted(name for name, frame in frames.items() if frame.joints is not None)
    without = sorted(name for name, frame in frames.items() if frame.joints is None)
    if with_joints and without:
        # the joint channel is calibrated only when every frame has joints: these would
        # drop it from the memory, silently, for every demonstration (LeRobot states name
        # no joints, so this cannot wait for the names)
        raise BuildError(f'{_some(without)} {"has" if len(without) == 1 else "have"} no joint '
                         'state (first frame; no joint state topic, or no --state-key value?) '
                         f'where {_some(with_joints)} {"has" if len(with_joints) == 1 else "have"}'
                         ': the memory would lose its joint channel; record joint states in '
                         'every demonstration, or leave those out')
    # every joint the first states name, merged by joint where they come from several
    # sources (an arm and a gripper publishing apart), as the node pairs them
    recorded = {name: _recorded_state(name, frames[name], None)
                for name in with_joints}
    named = {name: tuple(state[2]) for name, state in recorded.items()
             if state is not None and state[2]}
    if not named:  # states without names (LeRobot's): only their sizes can be compared
        sizes: dict[int, list[str]] = {}
        for name in with_joints:
            sizes.setdefault(np.asarray(frames[name].joints).size, []).append(name)
        if len(sizes) > 1:
            listed = '; '.join(f'{_some(names)}: {size}' for size, names in sorted(sizes.items()))
            raise BuildError(f'the demonstrations\' joint states have different numbers of '
                             f'positions (first states; {listed}): a memory needs the same '
                             'joints in every demonstration; record them alike, or leave the '
                             'odd ones out')
        return None
    for name, joints in named.items():
        twice = _named_twice(joints)
        if twice:
            raise BuildError(f'{name}: its joint state names {", ".join(map(repr, twice))} '
                             'more than once')
    every: list[str] = []
    for joints in named.values():
        every += [j for j in joints if j not in every]
    lacking: dict[tuple[str, ...], list[str]] = {}
    for name, joints in named.items():
        missing = tuple(j for j in every if j not in joints)
        if missing:
            lacking.setdefault(missing, []).append(name)
    if lacking:
        def lack(missing: tuple[str, ...], names: list[str]) -> str:
            having = [n for n, joints in named.items() if set(missing) <= set(joints)]
            others = (f'{_some(having)} {"has" if len(having) == 1 else "have"}' if having
                      else 'other demonstrations have')
            return (f'{_some(names)} {"lacks" if len(names) == 1 else "lack"} '
                    f'{", ".join(map(repr, missing))} that {others}')
        listed = '; '.join(lack(missing, names) for missing, names in lacking.items())
        raise BuildError(f'the demonstrations\' joint states name different joints (first '
                         f'states; {listed}): a memory pairs joint states by name, so every '
                         'demonstration needs the same joints; record them alike, or leave '
                         'the odd ones out')
    return list(next(iter(named.values())))


def _named_twice(names: Sequence[str]) -> list[str]:
    """The names that appear more than once, sorted."""
    return sorted({name for name in names if names.count(name) > 1})


def select_joints(order: list[str] | None, joints: Sequence[str] | None) -> list[str] | None:
    """The memory's joints: ``joints`` (`--joints`) by name from the demonstrations' joint
    order (`joint_order`), else every joint they name (BuildError for a name they lack, a
    name given twice, or joint states that name no joints)."""
    if joints is None:
        return order
    joints = list(joints)
    if order is None:
        raise BuildError('--joints picks joints by name, and the demonstrations\' joint states '
                         'name none (no joint states, or LeRobot states, which name no '
                         'joints): leave --joints out')
    twice = _named_twice(joints)
    unknown = [j for j in joints if j not in order]
    if not joints or twice or unknown:
        what = ('names no joint' if not joints else
                f'names {", ".join(map(repr, twice))} twice' if twice else
                f'names {", ".join(map(repr, unknown))}, which the demonstrations\' joint '
                'states do not')
        raise BuildError(f'--joints {what}; they name {", ".join(order)}')
    return joints


def build_memory_from_sources(sources: list[EpisodeSource], encoder: Encoder, *,
                              steps: int | None, alpha: float, patch_fraction: float,
                              mask_path: str | None, seed: int, task: str,
                              image_topic: str = DEFAULT_IMAGE_TOPIC,
                              joint_topic: str = DEFAULT_JOINT_TOPIC, camera: str | None = None,
                              cameras: Sequence[CameraInput] | None = None,
                              frame_slop_s: float = DEFAULT_FRAME_SLOP_S,
                              joint_slop_s: float | None = DEFAULT_JOINT_SLOP_S,
                              pca_dims: int | None = None,
                              alignment: str = DEFAULT_ALIGNMENT,
                              filter_settings: FilterSettings | None = None,
                              folds: int = DEFAULT_FOLDS, delta: float | None = None,
                              progress: bool = True,
                              firsts: Mapping[str, FrameSet] | None = None,
                              joints: Sequence[str] | None = None
                              ) -> tuple[Memory, dict]:
    """Encode the demonstrations, then build and calibrate a memory from them
    (``calibrated_memory``, which refuses an alpha or delta the demonstrations cannot
    support; ``build_memory`` checks that before it builds the encoder); returns it with a
    summary of what was done. ``cameras`` (default: one, from ``image_topic`` and
    ``camera``) are read as frame sets within ``frame_slop_s``. Joint states are taken by
    name in `joint_order` (from ``firsts``, the demonstrations' first frame sets when
    already read: `first_frames`), each within ``joint_slop_s`` of its frame (None: no
    limit); ``joints`` picks the joints the memory watches, by name (`select_joints`)."""
    started = time.monotonic()
    inputs = list(cameras) if cameras else camera_inputs([image_topic],
                                                         [camera] if camera else [])
    check_inputs(inputs, sources)
    if len(inputs) > 1 and (pca_dims is not None or mask_path):
        raise BuildError('--pca and --mask apply to a memory of one camera; build a memory of '
                         f'the cameras {", ".join(c.name for c in inputs)} without them')
    names = sorted(s.name for s in sources)
    if len(set(names)) != len(names):
        raise BuildError('two demonstrations have the same name; episode names come from the '
                         'bag directory or file name and must be unique')
    joint_names = select_joints(joint_order(firsts if firsts is not None else
                                            first_frames(sources, inputs, joint_topic,
                                                         frame_slop_s)), joints)
    by_name = {name: FrameSets(source, inputs, joint_topic, frame_slop_s)
               for name, source in ((s.name, s) for s in sources)}
    bar = tqdm(total=sum(len(by_name[name]) for name in names), desc='encoding',
               unit='frame set' if len(inputs) > 1 else 'frame', disable=not progress)
    encoded = [encode_frame_sets(by_name[name], encoder, bar, joint_names, joint_slop_s)
               for name in names]
    bar.close()
    image_sizes = {}
    for camera_input in inputs:
        sizes = {e.image_sizes[camera_input.name] for e in encoded if e.image_sizes}
        if len(sizes) != 1:
            of = f' of camera {camera_input.name}' if len(inputs) > 1 else ''
            raise BuildError(f'demonstrations have different frame sizes{of} {sorted(sizes)}; '
                             'record them all with the same camera resolution')
        image_sizes[camera_input.name] = sizes.pop()
    first_size = image_sizes[inputs[0].name]
    mask = load_mask(mask_path, encoder.grid, first_size) if mask_path else None
    for note in _unpaired_notes(by_name, encoded) + _stamp_notes(encoded):
        print(f'note: {note}', file=sys.stderr)

    def reference_frames(episode: EncodedEpisode, rows: np.ndarray
                         ) -> dict[str, list[np.ndarray]]:
        assert episode.frame_indices is not None
        return read_frames(by_name[episode.name], episode.frame_indices[rows])

    camera_metadata = {}
    for camera_input in inputs:
        camera_metadata[camera_input.name] = {
            'image_size': list(image_sizes[camera_input.name]),
            'image_topic': camera_input.topic,
            **source_metadata(sources, camera_input.topic, joint_topic, camera_input.key)}
    memory, summary = calibrated_memory(
        encoded, encoder.config, encoder.grid, steps=steps, alpha=alpha,
        patch_fraction=patch_fraction, mask=mask, seed=seed, pca_dims=pca_dims,
        alignment=alignment, filter_settings=filter_settings, folds=folds,
        delta=delta, reference_frames=reference_frames, camera_metadata=camera_metadata,
        device=str(encoder.device), progress=progress)
    memory.metadata.update({'task': task, 'joint_topic': joint_topic})
    summary.update({'encoder': encoder.name, 'seconds': round(time.monotonic() - started, 1),
                    'unpaired_frames': sum(e.unpaired for e in encoded)})
    return memory, summary


def _stamp_notes(encoded: Sequence[EncodedEpisode]) -> list[str]:
    """A line per demonstration whose header stamps repeat or go backwards: its frames
    and joint states are paired by stamp, so they may be paired wrongly."""
    notes = []
    for e in encoded:
        steps = np.diff(e.stamps_ns) if e.stamps_ns is not None else np.zeros(0)
        repeated, backwards = int((steps == 0).sum()), int((steps < 0).sum())
        if (repeated or backwards) and e.joints is not None:
            notes.append(f'{e.name}: {repeated} frame(s) stamped as the previous one, '
                         f'{backwards} before it: its joint states are paired with frames by '
                         'stamp and may belong to other frames; check the camera driver\'s '
                         'stamps, or leave it out')
    return notes


def _unpaired_notes(frame_sets: Mapping[str, FrameSets],
                    encoded: Sequence[EncodedEpisode]) -> list[str]:
    """One line per demonstration with frames in no frame set (said, never dropped
    silently)."""
    return [f'{e.name}: ' + '; '.join(frame_sets[e.name].unpaired_reasons())
            for e in encoded if e.unpaired]


@dataclass
class BuildReport:
    """What `build_memory` wrote: the memory file, the memory, and a summary of the build."""

    output: Path
    memory: Memory
    summary: dict

    def text(self) -> str:
        """The summary `fidel build-memory` prints."""
        summary, metadata = self.summary, self.memory.metadata
        cameras = self.memory.cameras
        domain = self.memory.first.encoder_config.get('domain')
        several = len(cameras) > 1
        frames = 'frame sets' if several else 'frames'
        unpaired = (f", {summary['unpaired_frames']} frames in no frame set"
                    if summary.get('unpaired_frames') else '')
        sources = '; '.join(
            (f'{camera.name}: ' if several else '')
            + describe(camera.metadata.get('source_storage'))
            + (f", camera {camera.metadata['camera']}" if camera.metadata.get('camera') else '')
            + (f", topic {camera.metadata['image_topic']}"
               if several and camera.metadata.get('image_topic') else '')
            for camera in cameras)
        return (
            f"memory written to {self.output}\n"
            f"  episodes  {summary['episodes']} ({summary['frames']} {frames}, "
            f"{summary['skipped_frames']} skipped{unpaired})\n"
            + (f"  cameras   {', '.join(self.memory.camera_names)}: one band for the robot\n"
               if several else '') +
            f"  calibration cross-fitted over {summary['folds']} folds (seed "
            f"{metadata['seed']}): every demonstration in the memory and, out of fold, in "
            f"the calibration\n"
            f"  memory    T={summary['steps']} steps, grid {summary['grid'][0]}x"
            f"{summary['grid'][1]}, F={summary['feature_dim']} ({summary['encoder']}), "
            f"calibrated for {summary['search']} search\n"
            f"  alpha     {summary['alpha']}"
            f"{'' if summary['delta'] is None else ', delta ' + str(summary['delta'])}"
            f", patch fraction {summary['patch_fraction']}\n"
            f"  source    {sources}"
            f"{', domain step ' + domain if domain else ''}"
            f"\n  task      {self.memory.task!r}\n"
            f"  thresholds {summary['thresholds']}\n"
            f"  time      {summary['seconds']} s")


def build_memory(demos: Sequence[str | Path], output: str | Path, *,
                 image_topic: str | Sequence[str] = (),
                 joint_topic: str = DEFAULT_JOINT_TOPIC,
                 camera: str | Sequence[str] | None = None,
                 frame_slop_s: float = DEFAULT_FRAME_SLOP_S, episodes: set[int] | None = None,
                 joint_slop_s: float = DEFAULT_JOINT_SLOP_S,
                 state_key: str = STATE_KEY, encoder: str = DEFAULT_ENCODER,
                 encoder_weights: str | None = None, steps: int | None = None,
                 alpha: float = DEFAULT_ALPHA, patch_fraction: float = DEFAULT_PATCH_FRACTION,
                 mask: str | None = None,
                 seed: int = 0, task: str | None = None, domain: str | None = None,
                 alignment: str = DEFAULT_ALIGNMENT, pca: int | None = None,
                 device: str = 'auto', force: bool = False,
                 folds: int = DEFAULT_FOLDS, delta: float | None = None,
                 joints: Sequence[str] | None = None,
                 progress: bool = True) -> BuildReport:
    """`fidel build-memory`: encode the demonstrations, build and calibrate a memory, and
    write it to `output`.

    `demos`: bags, folders of bags or LeRobot dataset directories; `image_topic` (bags) and
    `camera` (LeRobot keys): the cameras, each NAME=SOURCE or SOURCE (tools.cameras:
    camera_inputs; default: one, on the default topic), paired into frame sets within
    `frame_slop_s`, each frame's joint state within `joint_slop_s` (the node's rule; a frame
    without one is refused); `episodes` selects LeRobot episode indices and `state_key` their
    joint-state feature; `joints` the joints the memory watches (by name; default: every
    joint the demonstrations name); `task` defaults to the datasets' task text. An existing file at
    `output` is replaced only with `force`. Calibration is cross-fitted over `folds`
    folds; `delta` asks for a training-conditional guarantee (docs/guarantee.md).
    Whatever can be checked before encoding is (the destination, the number of
    demonstrations alpha and delta need, the cameras, the frame sizes).
    Raises a FidelError (BuildError, CrossFitError, CalibrationError, ...) saying what to
    change. Without `force` a memory another process wrote to `output` meanwhile is never
    replaced (MemoryExistsError); SIGINT and SIGTERM raise tools.signals.Interrupted and
    leave no temporary file.
    """
    with StopSignals():
        check_output(output, force)
        sources = find_episodes(demos, state_key=state_key, episodes=episodes)
        if not sources:
            raise BuildError(f'no recordings found in {list(map(str, demos))}: give bag '
                             'directories, .mcap or .db3 files, folders of bags, or LeRobot '
                             'dataset directories')
        check_demonstrations(len(sources), alpha, delta)
        check_options(steps=steps, folds=folds, patch_fraction=patch_fraction, pca=pca)
        cameras = camera_inputs([image_topic] if isinstance(image_topic, str) else image_topic,
                                [camera] if isinstance(camera, str) else camera or [])
        check_inputs(cameras, sources)
        if len(cameras) > 1 and (pca is not None or mask):
            raise BuildError('--pca and --mask apply to a memory of one camera; build a '
                             f'memory of the cameras {", ".join(c.name for c in cameras)} '
                             'without them')
        firsts = first_frames(sources, cameras, joint_topic, frame_slop_s)
        sizes = check_image_sizes(firsts)
        select_joints(joint_order(firsts), joints)
        if task is None:
            tasks = dataset_tasks(sources)
            task = tasks[0] if tasks else ''
            if len(tasks) > 1:
                print(f'note: the demonstrations carry {len(tasks)} tasks; the memory keeps '
                      f'the most frequent, {task!r}; give --task to choose', file=sys.stderr)
        patch_encoder = build_encoder(encoder, device=resolve_device(device),
                                      weights=encoder_weights, domain=domain)
        # Before hours of encoding: the mean and std tensors (float32) are the file's bulk.
        grid_h, grid_w = patch_encoder.grid
        check_destination(output, 2 * 4 * (steps or 300) * grid_h * grid_w
                          * patch_encoder.feature_dim + MIN_FREE_BYTES)
        if pca is not None and pca > patch_encoder.feature_dim:
            raise BuildError(f'--pca {pca} is more dimensions than the encoder gives '
                             f'({encoder}: {patch_encoder.feature_dim}); give at most that')
        if mask:  # a mask is of one camera (refused above for several)
            load_mask(mask, patch_encoder.grid, next(iter(sizes.values()), None))
        memory, summary = build_memory_from_sources(
            sources, patch_encoder, steps=steps, alpha=alpha, patch_fraction=patch_fraction,
            mask_path=mask, seed=seed, task=task, joint_topic=joint_topic, cameras=cameras,
            frame_slop_s=frame_slop_s, joint_slop_s=joint_slop_s, pca_dims=pca,
            alignment=alignment, folds=folds, delta=delta, progress=progress, firsts=firsts,
            joints=joints)
        save_memory(memory, output, replace=force)
        return BuildReport(Path(output), memory, summary)
