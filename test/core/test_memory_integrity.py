"""Memory files are validated and checksummed; build-memory checks its destination first."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from safetensors import safe_open
from safetensors.torch import save_file
import torch

from fidel_ros.tools.cli import main
from fidel_ros.core.memory.memory import CAMERA_FIELDS
from fidel_ros.core.memory.file import (check_destination, load_memory, MemoryFileError,
                                        save_memory, tensors_checksum)


def craft(src, dst, change, rehash=True):
    """Copy a memory file with `change(tensors)` applied; rehash keeps its checksum valid."""
    with safe_open(str(src), framework='pt') as handle:
        meta = dict(handle.metadata())
        tensors = {k: handle.get_tensor(k) for k in handle.keys()}
    change(tensors)
    if rehash:
        meta['sha256'] = tensors_checksum(tensors, meta['fidel'])
    save_file(tensors, str(dst), metadata=meta)
    return dst


def set_value(key, index, value):
    def change(tensors):
        tensors[key] = tensors[key].clone()
        tensors[key].view(-1)[index] = value
    return change


@pytest.mark.parametrize('key, value, reason', [
    ('calibration.time.rho', float('nan'), 'time.rho must be finite and > 0'),
    ('calibration.space.rho', 0.0, 'space.rho must be finite and > 0'),
    ('calibration.time.mean', float('inf'), 'time.mean holds NaN'),
    ('calibration.gaussian.upper', float('nan'), 'gaussian.upper holds NaN'),
    ('std', float('nan'), 'std holds NaN'),
])
def test_crafted_bad_calibration_is_refused_on_load(small_memory_path, toy_scenarios, tmp_path,
                                                    key, value, reason, capsys):
    bad = craft(small_memory_path, tmp_path / 'bad.safetensors', set_value(key, 3, value))
    with pytest.raises(MemoryFileError) as info:
        load_memory(bad)
    assert reason in str(info.value) and str(bad) in str(info.value)
    # the replay refuses it with one line instead of scoring with a memory that never alarms
    code = main(['replay', str(toy_scenarios / 'tests'), '--memory', str(bad), '-o',
                 str(tmp_path / 'out'), '--quiet', '--device', 'cpu'])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and reason in err


def test_tensors_changed_behind_the_checksum_are_refused(small_memory_path, tmp_path):
    assert load_memory(small_memory_path).calibration
    flipped = craft(small_memory_path, tmp_path / 'flipped.safetensors',
                    set_value('calibration.time.mean', 0, 0.125), rehash=False)
    with pytest.raises(MemoryFileError, match='checksum'):
        load_memory(flipped)
    # a changed header (e.g. a hand-edited threshold) is covered too
    with safe_open(str(small_memory_path), framework='pt') as handle:
        meta = dict(handle.metadata())
        tensors = {k: handle.get_tensor(k) for k in handle.keys()}
    header = json.loads(meta['fidel'])
    header['calibration_meta']['h_space'] = 1e9
    meta['fidel'] = json.dumps(header)
    save_file(tensors, str(tmp_path / 'header.safetensors'), metadata=meta)
    with pytest.raises(MemoryFileError, match='checksum'):
        load_memory(tmp_path / 'header.safetensors')
    del meta['sha256']
    save_file(tensors, str(tmp_path / 'old.safetensors'), metadata=meta)
    with pytest.raises(MemoryFileError, match='no checksum'):
        load_memory(tmp_path / 'old.safetensors')


def test_destination_is_checked_before_any_encoding(toy_scenarios, tmp_path, capsys,
                                                    monkeypatch):
    import fidel_ros.tools.build as build

    def no_encoding(*args, **kwargs):
        raise AssertionError('encoding started before the destination was checked')
    monkeypatch.setattr(build, 'build_memory_from_sources', no_encoding)
    blocker = tmp_path / 'a_file'
    blocker.write_text('x')
    for target in (blocker / 'memory.safetensors', tmp_path):
        code = main(['build-memory', str(toy_scenarios / 'demos'), '-o', str(target),
                     '--alpha', '0.25', '--quiet', '--device', 'cpu'])
        assert code == 2
        err = capsys.readouterr().err
        assert str(target) in err and 'memory' in err
    with pytest.raises(MemoryFileError, match='bytes free'):
        check_destination(tmp_path / 'm.safetensors', needed_bytes=1 << 62)


def test_a_write_that_fails_midway_leaves_no_file_under_the_final_name(small_memory_path,
                                                                       tmp_path):
    """A real short write (the file-size limit, like a full disk): the old file survives."""
    target = tmp_path / 'memory.safetensors'
    target.write_bytes(b'previous memory')
    script = textwrap.dedent(f'''
        import resource, signal, sys
        from fidel_ros.core.memory.file import load_memory, MemoryFileError, save_memory
        memory = load_memory({str(small_memory_path)!r})
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))
        try:
            save_memory(memory, {str(target)!r})
        except MemoryFileError as error:
            print(error)
            sys.exit(3)
    ''')
    run = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True,
                         timeout=120, env={**os.environ, 'OMP_NUM_THREADS': '1'})
    assert run.returncode == 3, run.stderr
    assert str(target) in run.stdout and 'nothing was written under that name' in run.stdout
    assert target.read_bytes() == b'previous memory'
    assert sorted(p.name for p in tmp_path.iterdir()) == ['memory.safetensors']


def test_saved_memory_round_trips_with_its_checksum(small_memory_path, tmp_path):
    memory = load_memory(small_memory_path)
    again = load_memory(save_memory(memory, tmp_path / 'copy.safetensors'))
    assert torch.equal(again.mean, memory.mean)
    for key, value in memory.calibration.items():
        np.testing.assert_array_equal(again.calibration[key], value)


def test_loading_a_memory_imports_no_backbone(small_memory_path):
    script = textwrap.dedent(f'''
        import sys
        from fidel_ros.core.memory.file import load_memory
        load_memory({str(small_memory_path)!r})
        heavy = ('efficientnet', 'transformers', 'fidel_ros.core.encoders.backbones')
        print(sorted(m for m in sys.modules if m.startswith(heavy)))
    ''')
    run = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == '[]'


def test_a_memory_overwritten_in_place_after_loading_stays_usable(small_memory_path,
                                                                  tmp_path):
    """The monitor loads its memory once; a file copied over it meanwhile (cp, not
    build-memory's rename) must not reach the loaded one: safetensors maps the file, and
    tensors backed by the mapping die with SIGBUS once it is truncated."""
    path = tmp_path / 'memory.safetensors'
    path.write_bytes(small_memory_path.read_bytes())
    script = textwrap.dedent(f'''
        from pathlib import Path
        import torch
        from fidel_ros.core.memory.file import load_memory
        memory = load_memory({str(path)!r})
        Path({str(path)!r}).write_bytes(b'garbage')  # truncated in place
        tensors = [v for c in memory.cameras for v in vars(c).values()
                   if isinstance(v, torch.Tensor)]
        print(len(tensors), float(sum(t.double().sum() for t in tensors)))
    ''')
    run = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 0, (run.returncode, run.stderr)
    assert int(run.stdout.split()[0]) > 0, run.stdout


@pytest.mark.parametrize('field, value, reason', [
    ('joint_names', 7, "'joint_names' must be a list of 4 distinct joint names"),
    ('joint_names', ['shoulder', 'elbow'], "'joint_names' must be a list of 4"),
    ('joint_names', ['shoulder', 'shoulder', 'lift', 'gripper'], "'joint_names' must be"),
    ('joint_names', [1, 2, 3, 4], "'joint_names' must be"),
    ('grid', [14.0, 14.0], "'grid' must be two whole numbers >= 1"),
    ('steps', 24.0, "'steps' must be a whole number >= 1, got 24.0 (float)"),
    ('feature_dim', '152', "'feature_dim' must be a whole number >= 1, got '152' (str)"),
    ('n_patches', 195, "'n_patches' must be the grid's patch count, 196"),
    ('pace', 'fast', "'pace' must be an object with steps_per_s and frame_rate_hz"),
    ('pace', {'steps_per_s': -1.0, 'frame_rate_hz': 10.0}, "'pace' must be an object"),
    ('image_size', [0, 96], "'image_size' must be two whole numbers >= 1 (height, width)"),
    ('image_size', '96x96', "'image_size' must be"),
    ('scorer', {'window': 'six'}, "'scorer' must be an object of numbers"),
    ('scorer', {'radius': 3}, "'scorer' must be an object of numbers, named among"),
    ('filter', {'speeds': 'fast'}, "'filter' must be an object of the phase filter"),
    ('filter', {'spread': -1.0}, "'filter' must be"),
    ('task', ['toy task'], "'task' must be text"),
    ('episode_lengths', [24, -1], "'episode_lengths' must be a list of whole numbers"),
    ('search', 3, "'search' must be text"),
    ('encoder', 'efficientnet-lite0', "'encoder' must be an object with the encoder name"),
    ('source_storage', 'raw', "'source_storage' must be an object"),
    ('camera', 5, "'camera' must be text or null"),
    ('image_topic', ['/camera/image_raw'], "'image_topic' must be text or null"),
    ('calibration_meta.alpha', [0.25], "calibration field 'alpha' must be a number"),
    ('calibration_meta.n_b', 12.5, "calibration field 'n_b' must be a whole number"),
    ('calibration_meta.without_joints', 3,
     "calibration field 'without_joints' must be an object"),
])
def test_a_malformed_header_field_with_a_valid_checksum_is_one_line(
        small_memory_path, toy_scenarios, tmp_path, capsys, field, value, reason):
    """Written by the project's own save code (so its checksum holds) after one field was
    corrupted: once a 40-line traceback in replay, and a monitor that exited 1."""
    from fidel_ros.errors import FidelError
    from fidel_ros.runtime.pipeline import OnlinePipeline
    memory = load_memory(small_memory_path)
    if field.startswith('calibration_meta.'):
        memory.calibration_meta[field.split('.', 1)[1]] = value
    elif field in CAMERA_FIELDS:  # the camera's, in the one header of one camera's file
        memory.first.metadata[field] = value
    else:
        memory.metadata[field] = value
    bad = save_memory(memory, tmp_path / 'bad.safetensors')
    with pytest.raises(MemoryFileError) as info:
        load_memory(bad)
    message = str(info.value)
    assert reason in message and str(bad) in message and '\n' not in message, message
    assert 'rebuild' in message
    # the node's load path: the project's memory error, so the monitor stays up failing closed
    with pytest.raises(MemoryFileError) as info:
        OnlinePipeline.from_memory_file(str(bad))
    assert isinstance(info.value, FidelError) and reason in str(info.value)
    code = main(['replay', str(toy_scenarios / 'tests'), '--memory', str(bad), '-o',
                 str(tmp_path / 'out'), '--quiet', '--device', 'cpu'])
    err = capsys.readouterr().err
    assert code == 2 and err.count('\n') == 1 and reason in err, err


def _with_header(src, dst, change):
    """Copy a memory file with `change(header)` applied to its JSON header, rehashed: as if
    the project's save code had written the changed header."""
    with safe_open(str(src), framework='pt') as handle:
        meta = dict(handle.metadata())
        tensors = {k: handle.get_tensor(k) for k in handle.keys()}
    header = json.loads(meta['fidel'])
    change(header)
    meta['fidel'] = json.dumps(header)  # allows NaN, as a hand edit or another writer would
    meta['sha256'] = tensors_checksum(tensors, meta['fidel'])
    save_file(tensors, str(dst), metadata=meta)
    return dst


@pytest.mark.parametrize('where, value', [
    ('calibration_meta', float('nan')), ('calibration_meta', float('inf')),
    ('without_joints', float('nan'))])
def test_a_fused_band_that_is_not_finite_is_refused_on_load(
        small_memory_path, toy_scenarios, tmp_path, capsys, where, value):
    """h_fused is the band of cp_fused, the default rule: a NaN band never alarmed (every
    score > NaN is false) and replay exited 0, the memory loaded as sound."""
    def change(header):
        calibration = header['calibration_meta']
        (calibration if where == 'calibration_meta' else calibration[where])['h_fused'] = value
    bad = _with_header(small_memory_path, tmp_path / 'bad.safetensors', change)
    with pytest.raises(MemoryFileError) as info:
        load_memory(bad)
    assert 'h_fused is' in str(info.value) and str(bad) in str(info.value)
    code = main(['replay', str(toy_scenarios / 'tests'), '--memory', str(bad), '-o',
                 str(tmp_path / 'out'), '--quiet', '--device', 'cpu'])
    err = capsys.readouterr().err
    assert code == 2 and err.count('\n') == 1 and 'h_fused' in err, err


@pytest.mark.parametrize('key, reason', [
    ('calibration.fused.stats_b', 'fused.stats_b holds NaN'),
    ('calibration.place.mean', 'place.mean holds NaN'),
    ('calibration.joint.mean', 'joint.mean holds NaN'),
])
def test_crafted_nan_fused_channels_are_refused_on_load(small_memory_path, tmp_path, key,
                                                        reason):
    bad = craft(small_memory_path, tmp_path / 'bad.safetensors',
                set_value(key, 0, float('nan')))
    with pytest.raises(MemoryFileError, match=reason):
        load_memory(bad)


def test_a_reference_frame_that_does_not_decode_is_refused_on_load(
        small_memory_path, toy_scenarios, tmp_path, capsys):
    """The decision path decodes the reference frame at the aligned step for every anomaly
    (the VLM's request): such a memory loaded, then replay stopped at the first anomaly
    blaming 'cannot decode compressed image', and the node skipped every anomalous frame
    as a scoring error, so that no failure ever latched."""
    def garble(tensors):
        blob = tensors['reference_jpeg'].clone()
        start, end = tensors['reference_offsets'][5:7].tolist()
        blob[start:end] = 7
        tensors['reference_jpeg'] = blob
    bad = craft(small_memory_path, tmp_path / 'bad.safetensors', garble)
    with pytest.raises(MemoryFileError) as info:
        load_memory(bad)
    message = str(info.value)
    assert str(bad) in message and 'reference frame at step 5' in message, message
    assert 'rebuild' in message
    code = main(['replay', str(toy_scenarios / 'tests'), '--memory', str(bad), '-o',
                 str(tmp_path / 'out'), '--quiet', '--device', 'cpu'])
    err = capsys.readouterr().err
    assert code == 2 and err.count('\n') == 1 and 'reference frame' in err, err
    assert not (tmp_path / 'out').exists()


def test_a_killed_saves_leftover_is_removed_and_a_live_ones_is_kept(
        small_memory_path, tmp_path):
    from fidel_ros.core.memory import file as memory_file
    memory = load_memory(small_memory_path)
    target = tmp_path / 'memory.safetensors'
    gone = subprocess.Popen([sys.executable, '-c', 'pass'])
    gone.wait()  # a process that has exited: its id names no process now
    host = memory_file._HOST
    leftover = tmp_path / f'.memory.safetensors.{host}.{gone.pid}.0123456789ab.tmp'
    live = tmp_path / f'.memory.safetensors.{host}.{os.getpid()}.ba9876543210.tmp'
    elsewhere = tmp_path / f'.memory.safetensors.another-host.{gone.pid}.0123456789ab.tmp'
    other = tmp_path / f'.other.safetensors.{host}.{gone.pid}.0123456789ab.tmp'
    for path in (leftover, live, elsewhere, other):
        path.write_bytes(b'half a memory')
    save_memory(memory, target)
    assert not leftover.exists()  # its writer is gone: what a SIGKILL leaves
    assert live.exists() and elsewhere.exists() and other.exists()
    assert load_memory(target).steps == memory.steps
    left = sorted(p.name for p in tmp_path.iterdir() if p.name.startswith('.memory.'))
    assert left == sorted([live.name, elsewhere.name])  # and its own temporary is gone
