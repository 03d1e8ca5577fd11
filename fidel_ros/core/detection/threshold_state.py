"""Calibrated thresholds as saved in a memory file: arrays and JSON-able metadata, the
reader checking that what it reads can come from calibrate().

A memory of one camera saves its camera's Thresholds with the robot's fused rule, as every
memory did before several cameras existed; a memory of several saves each camera's under
``camera.<name>.`` (its metadata in the ``cameras`` list, in order) and the robot's fused
rule (``fused.stats_b``, ``h_fused``, ``fused_scales``) once (docs/method.md, step 14).
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any, Mapping, Sequence

import numpy as np

from fidel_ros.core.cameras import DEFAULT_CAMERA
from fidel_ros.core.choices import THRESHOLD_RULES
from fidel_ros.core.detection.conformal import CalibrationError
from fidel_ros.core.detection.fusion import base_channel, RobotThresholds
from fidel_ros.core.detection.thresholds import BAND_SOURCES, FUSED_SCALE_FLOORS, Thresholds

STATE_FORMAT = 'fidel.conformal'
STATE_VERSION = 3


def thresholds_to_state(thresholds: Thresholds) -> tuple[dict[str, np.ndarray], dict]:
    """Arrays and JSON-able metadata for the memory file (see thresholds_from_state)."""
    tensors = {
        'time.mean': thresholds.time_mean,
        'time.rho': thresholds.time_rho,
        'time.stats_b': thresholds.time_stats_b,
        'space.mean': thresholds.space_mean,
        'space.rho': thresholds.space_rho,
        'space.mask': thresholds.mask.astype(np.uint8),
        'space.stats_b': thresholds.space_stats_b,
        'gaussian.upper': thresholds.gaussian_upper,
        'joint.mean': thresholds.joint_mean,
        'joint.rho': thresholds.joint_rho,
        'fused.stats_b': thresholds.fused_stats_b,
        'place.mean': thresholds.place_mean,
        'place.rho': thresholds.place_rho,
    }
    if thresholds.band_source == 'runs':
        tensors.update({'demonstrations.time_stats': thresholds.demo_time_stats,
                        'demonstrations.space_stats': thresholds.demo_space_stats,
                        'demonstrations.fused_stats': thresholds.demo_fused_stats})
    tensors = {key: np.ascontiguousarray(value) for key, value in tensors.items()}
    meta = {
        'format': STATE_FORMAT,
        'version': STATE_VERSION,
        'rules': list(THRESHOLD_RULES),
        'alpha': thresholds.alpha,
        'patch_fraction': thresholds.patch_fraction,
        'steps': thresholds.steps,
        'n_a': thresholds.n_a,
        'n_b': thresholds.n_b,
        'h_time': thresholds.h_time,
        'h_space': thresholds.h_space,
        'space_k': thresholds.space_k,
        'n_watched': thresholds.n_watched,
        'global_threshold': thresholds.global_threshold,
        'smooth_steps': thresholds.smooth_steps,
        'rho_floor_rel': thresholds.rho_floor_rel,
        'min_samples': thresholds.min_samples,
        'h_fused': thresholds.h_fused,
        'fused_scales': dict(thresholds.fused_scales),
        'delta': thresholds.delta,
        'folds': thresholds.folds,
        'level_floor': thresholds.level_floor,
        'band_source': thresholds.band_source,
    }
    return tensors, meta


def thresholds_from_state(tensors: Mapping[str, Any], meta: Mapping[str, Any]) -> Thresholds:
    """Rebuild thresholds saved with thresholds_to_state()."""
    fix = 'rebuild the memory with a current fidel build-memory'
    if meta.get('format') != STATE_FORMAT or meta.get('version') != STATE_VERSION:
        raise CalibrationError(
            f'calibration format {meta.get("format")!r} version {meta.get("version")!r} '
            f'is not {STATE_FORMAT!r} version {STATE_VERSION}; {fix}')
    keys = ('time.mean', 'time.rho', 'time.stats_b', 'space.mean', 'space.rho',
            'space.mask', 'space.stats_b', 'gaussian.upper')
    missing = [key for key in keys if key not in tensors]
    missing += [key for key in ('alpha', 'patch_fraction', 'steps', 'n_a', 'n_b', 'h_time',
                                'h_space', 'global_threshold', 'smooth_steps',
                                'rho_floor_rel', 'min_samples') if key not in meta]
    if missing:
        raise CalibrationError(f'calibration lacks {", ".join(missing)}; {fix}')
    _check_types(meta, fix)
    arr = {key: np.asarray(tensors[key]) for key in keys}
    steps = int(meta['steps'])
    thresholds = Thresholds(
        alpha=float(meta['alpha']),
        patch_fraction=float(meta['patch_fraction']),
        steps=steps,
        time_mean=arr['time.mean'].astype(np.float64),
        time_rho=arr['time.rho'].astype(np.float64),
        h_time=float(meta['h_time']),
        space_mean=arr['space.mean'].astype(np.float64),
        space_rho=arr['space.rho'].astype(np.float64),
        mask=arr['space.mask'].astype(bool),
        h_space=float(meta['h_space']),
        gaussian_upper=arr['gaussian.upper'].astype(np.float64),
        global_threshold=float(meta['global_threshold']),
        time_stats_b=arr['time.stats_b'].astype(np.float64),
        space_stats_b=arr['space.stats_b'].astype(np.float64),
        n_a=int(meta['n_a']),
        n_b=int(meta['n_b']),
        smooth_steps=int(meta['smooth_steps']),
        rho_floor_rel=float(meta['rho_floor_rel']),
        min_samples=int(meta['min_samples']),
    )
    missing = [key for key in ('joint.mean', 'joint.rho', 'fused.stats_b', 'place.mean',
                               'place.rho') if key not in tensors]
    missing += [key for key in ('h_fused', 'fused_scales', 'delta', 'folds', 'level_floor')
                if key not in meta]
    if missing:
        raise CalibrationError(f'calibration lacks {", ".join(missing)}; {fix}')
    delta = meta['delta']
    if delta is not None and not (isinstance(delta, (int, float)) and 0 < delta < 1):
        raise CalibrationError(f'calibration delta {delta!r} is not None or in (0, 1); {fix}')
    # A memory written before `fidel calibrate` existed has its band from the demonstrations.
    band_source = meta.get('band_source', BAND_SOURCES[0])
    if band_source not in BAND_SOURCES:
        raise CalibrationError(f'calibration band_source {band_source!r} is not one of '
                               f'{", ".join(BAND_SOURCES)}; {fix}')
    thresholds = replace(
        thresholds, h_fused=float(meta['h_fused']),
        fused_scales=_read_scales(meta['fused_scales'], fix),
        joint_mean=np.asarray(tensors['joint.mean'], np.float64),
        joint_rho=np.asarray(tensors['joint.rho'], np.float64),
        place_mean=np.asarray(tensors['place.mean'], np.float64),
        place_rho=np.asarray(tensors['place.rho'], np.float64),
        fused_stats_b=np.asarray(tensors['fused.stats_b'], np.float64),
        delta=None if delta is None else float(delta), folds=int(meta['folds']),
        level_floor=float(meta['level_floor']), band_source=str(band_source))
    if band_source == 'runs':
        demo_keys = ('demonstrations.time_stats', 'demonstrations.space_stats',
                     'demonstrations.fused_stats')
        missing = [key for key in demo_keys if key not in tensors]
        if missing:
            raise CalibrationError(f'calibration on runs lacks {", ".join(missing)}; '
                                   'recalibrate it with fidel calibrate')
        time_stats, space_stats, fused_stats = (np.asarray(tensors[key], np.float64)
                                                for key in demo_keys)
        thresholds = replace(thresholds, demo_time_stats=time_stats,
                             demo_space_stats=space_stats, demo_fused_stats=fused_stats)
    p = thresholds.n_patches
    shapes_ok = (
        thresholds.time_mean.shape == thresholds.time_rho.shape == (steps,)
        and thresholds.gaussian_upper.shape == (steps,)
        and thresholds.space_mean.shape == thresholds.space_rho.shape == (steps, p)
        and thresholds.time_stats_b.shape == (thresholds.n_b,)
        and thresholds.space_stats_b.shape == (thresholds.n_b, thresholds.n_watched)
        and thresholds.joint_mean.shape == thresholds.joint_rho.shape
        and thresholds.joint_mean.shape in ((0,), (steps,))
        and thresholds.place_mean.shape == thresholds.place_rho.shape
        and thresholds.place_mean.shape in ((0,), (steps,))
        and thresholds.fused_stats_b.shape == (thresholds.n_b,)
        and (thresholds.band_source == 'demonstrations' or (
            thresholds.demo_time_stats.ndim == 1 and len(thresholds.demo_time_stats) > 0
            and thresholds.demo_space_stats.shape == (len(thresholds.demo_time_stats),
                                                      thresholds.n_watched)
            and thresholds.demo_fused_stats.shape == thresholds.demo_time_stats.shape)))
    if not shapes_ok:
        raise CalibrationError(f'calibration arrays have inconsistent shapes; {fix}')
    _check_state_values(thresholds, fix)
    return thresholds


# The calibration's scalar fields, by the type thresholds_from_state reads them as.
_NUMBER_FIELDS = ('alpha', 'patch_fraction', 'h_time', 'h_space', 'global_threshold',
                  'rho_floor_rel', 'h_fused', 'level_floor')
_WHOLE_FIELDS = ('steps', 'n_a', 'n_b', 'smooth_steps', 'min_samples', 'folds')


def _check_types(meta: Mapping[str, Any], fix: str) -> None:
    """Each scalar field present is a number (a whole one where counted), before float()
    or int() would turn a wrong type into a TypeError or a silently rounded value."""
    def wrong(key: str, whole: bool) -> bool:
        value = meta[key]
        return isinstance(value, bool) or not isinstance(value, int if whole else (int, float))
    bad = [(key, 'a whole number') for key in _WHOLE_FIELDS if key in meta and wrong(key, True)]
    bad += [(key, 'a number') for key in _NUMBER_FIELDS if key in meta and wrong(key, False)]
    if bad:
        key, kind = bad[0]
        raise CalibrationError(f'calibration field {key!r} must be {kind}, got {meta[key]!r}; '
                               f'{fix}')


def _read_scales(scales: Any, fix: str) -> dict[str, float]:
    if not isinstance(scales, Mapping) or any(
            base_channel(str(name)) not in FUSED_SCALE_FLOORS
            or not isinstance(value, (int, float))
            or not math.isfinite(value) or value <= 0 for name, value in scales.items()):
        raise CalibrationError(f'calibration fused_scales {scales!r} are malformed; {fix}')
    return {str(name): float(value) for name, value in scales.items()}


def _check_state_values(t: Thresholds, fix: str) -> None:
    """Refuse loaded thresholds whose values cannot come from calibrate() (NaN, rho <= 0, ...)."""
    problems = []
    for name, values in (('time.mean', t.time_mean), ('space.mean', t.space_mean),
                         ('joint.mean', t.joint_mean), ('place.mean', t.place_mean)):
        if not np.isfinite(values).all():
            problems.append(f'{name} holds NaN or infinite values')
    for name, values in (('time.rho', t.time_rho), ('space.rho', t.space_rho),
                         ('joint.rho', t.joint_rho), ('place.rho', t.place_rho)):
        if not (np.isfinite(values) & (values > 0)).all():
            problems.append(f'{name} must be finite and > 0')
    for name, values in (('gaussian.upper', t.gaussian_upper),
                         ('time.stats_b', t.time_stats_b), ('space.stats_b', t.space_stats_b),
                         ('fused.stats_b', t.fused_stats_b)):
        if np.isnan(values).any():
            problems.append(f'{name} holds NaN')
    # h_fused is the cp_fused rule's band, the default rule's: NaN would never alarm
    for name, value in (('h_time', t.h_time), ('h_space', t.h_space), ('h_fused', t.h_fused),
                        ('global_threshold', t.global_threshold),
                        ('level_floor', t.level_floor), ('rho_floor_rel', t.rho_floor_rel)):
        if not math.isfinite(value):
            problems.append(f'{name} is {value}')
    if not 0 < t.alpha < 1:
        problems.append(f'alpha {t.alpha} is not in (0, 1)')
    if not 0 <= t.patch_fraction < 1:
        problems.append(f'patch_fraction {t.patch_fraction} is not in [0, 1)')
    if t.steps < 1 or t.n_a < 1 or t.n_b < 1:
        problems.append(f'steps {t.steps}, n_a {t.n_a}, n_b {t.n_b} must be >= 1')
    if not t.mask.any():
        problems.append('the mask watches no patch')
    if problems:
        raise CalibrationError(f'calibration is corrupt: {"; ".join(problems)}; {fix}')


WITHOUT_JOINTS = 'without_joints'
FIX = 'rebuild the memory with a current fidel build-memory'


def robot_to_state(robot: RobotThresholds) -> tuple[dict[str, np.ndarray], dict]:
    """Arrays and JSON-able metadata of the robot's thresholds (see the module docstring)."""
    if not robot.several:
        return thresholds_to_state(robot.as_one_camera())
    tensors: dict[str, np.ndarray] = {'fused.stats_b': np.ascontiguousarray(robot.fused_stats_b)}
    if robot.band_source == 'runs':
        tensors['demonstrations.fused_stats'] = np.ascontiguousarray(robot.demo_fused_stats)
    cameras = []
    for name, thresholds in robot.cameras.items():
        camera_tensors, camera_meta = thresholds_to_state(thresholds)
        tensors.update({f'camera.{name}.{key}': value for key, value in camera_tensors.items()})
        cameras.append({'name': name, **camera_meta})
    meta = {'format': STATE_FORMAT, 'version': STATE_VERSION, 'cameras': cameras,
            'h_fused': robot.h_fused, 'fused_scales': dict(robot.fused_scales),
            'band_source': robot.band_source}
    return tensors, meta


def robot_from_state(tensors: Mapping[str, Any], meta: Mapping[str, Any],
                     cameras: Sequence[str] | None = None) -> RobotThresholds:
    """The robot's thresholds saved with robot_to_state; ``cameras``: the memory's camera
    names, in order, which the state must be of (None: whichever it is of; a state of one
    camera then names it DEFAULT_CAMERA)."""
    listed = meta.get('cameras')
    if listed is None:
        if cameras is not None and len(cameras) != 1:
            raise CalibrationError(f'a calibration of one camera for the {len(cameras)} '
                                   f'cameras {", ".join(cameras)}; {FIX}')
        name = cameras[0] if cameras else DEFAULT_CAMERA
        return RobotThresholds.of_one_camera(name, thresholds_from_state(tensors, meta))
    if not isinstance(listed, list) or len(listed) < 2 or not all(
            isinstance(c, Mapping) and isinstance(c.get('name'), str) for c in listed):
        raise CalibrationError(f'calibration field \'cameras\' must list two or more cameras '
                               f'(objects with a name); {FIX}')
    names = [str(c['name']) for c in listed]
    if cameras is not None and list(cameras) != names:
        raise CalibrationError(f'a calibration of the cameras {names} for the memory\'s '
                               f'{list(cameras)}; {FIX}')
    by_camera = {}
    for entry in listed:
        prefix = f'camera.{entry["name"]}.'
        camera_tensors = {key[len(prefix):]: value for key, value in tensors.items()
                          if key.startswith(prefix)}
        try:
            by_camera[str(entry['name'])] = thresholds_from_state(
                camera_tensors, {k: v for k, v in entry.items() if k != 'name'})
        except CalibrationError as exc:
            raise CalibrationError(f'camera {entry["name"]!r}: {exc}') from None
    missing = [key for key in ('h_fused', 'fused_scales') if key not in meta]
    if 'fused.stats_b' not in tensors:
        missing.append('fused.stats_b')
    if missing:
        raise CalibrationError(f'calibration lacks {", ".join(missing)}; {FIX}')
    _check_types(meta, FIX)
    band_source = meta.get('band_source', BAND_SOURCES[0])
    if band_source not in BAND_SOURCES:
        raise CalibrationError(f'calibration band_source {band_source!r} is not one of '
                               f'{", ".join(BAND_SOURCES)}; {FIX}')
    fused = np.asarray(tensors['fused.stats_b'], np.float64)
    demos = np.zeros(0)
    if band_source == 'runs':
        if 'demonstrations.fused_stats' not in tensors:
            raise CalibrationError('calibration on runs lacks demonstrations.fused_stats; '
                                   'recalibrate it with fidel calibrate')
        demos = np.asarray(tensors['demonstrations.fused_stats'], np.float64)
    if fused.ndim != 1 or demos.ndim != 1 or np.isnan(fused).any() \
            or not math.isfinite(float(meta['h_fused'])):
        raise CalibrationError(f'calibration fused.stats_b or h_fused is malformed; {FIX}')
    return RobotThresholds(by_camera, _read_scales(meta['fused_scales'], FIX),
                           float(meta['h_fused']), fused, str(band_source), demos)


def calibration_to_state(thresholds: RobotThresholds | Thresholds,
                         without_joints: RobotThresholds | Thresholds | None = None
                         ) -> tuple[dict[str, np.ndarray], dict]:
    """The memory's calibration: the thresholds of frames scored with joint states and,
    for a memory with joints, those of frames scored without (the filter then aligns on the
    image: another statistic, calibrated on its own). A Thresholds is a memory of one
    camera's."""
    tensors, meta = robot_to_state(_robot(thresholds))
    if without_joints is not None:
        other, other_meta = robot_to_state(_robot(without_joints))
        tensors.update({f'{WITHOUT_JOINTS}.{key}': value for key, value in other.items()})
        meta[WITHOUT_JOINTS] = other_meta
    return tensors, meta


def _robot(thresholds: RobotThresholds | Thresholds) -> RobotThresholds:
    if isinstance(thresholds, Thresholds):
        return RobotThresholds.of_one_camera(DEFAULT_CAMERA, thresholds)
    return thresholds


def calibration_from_state(tensors: Mapping[str, Any], meta: Mapping[str, Any],
                           cameras: Sequence[str] | None = None
                           ) -> tuple[RobotThresholds, RobotThresholds | None]:
    """The thresholds with and (if calibrated) without joint states, from calibration_to_state
    (``cameras``: see robot_from_state)."""
    thresholds = robot_from_state({key: value for key, value in tensors.items()
                                   if not key.startswith(f'{WITHOUT_JOINTS}.')}, meta, cameras)
    other_meta = meta.get(WITHOUT_JOINTS)
    if other_meta is None:
        return thresholds, None
    if not isinstance(other_meta, Mapping):
        raise CalibrationError(f'calibration field {WITHOUT_JOINTS!r} must be an object, got '
                               f'{other_meta!r}; {FIX}')
    prefix = f'{WITHOUT_JOINTS}.'
    other = {key[len(prefix):]: value for key, value in tensors.items()
             if key.startswith(prefix)}
    return thresholds, robot_from_state(other, other_meta, cameras)
