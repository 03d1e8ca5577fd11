"""build-memory checks before it encodes, and writes a file others can read: the
demonstrations alpha (and delta) need (the check itself: test/core/test_crossfit.py), frame
sizes from first frames (named), an existing memory only with --force, the umask's mode."""

import os
import signal
import stat
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import torch

import fidel_ros.tools.build as build
from fidel_ros.core.memory.crossfit import CrossFitError
from fidel_ros.core.memory.file import load_memory
from fidel_ros.io.bags import write_episode_bag
from fidel_ros.io.episodes import open_episode
from fidel_ros.sim.toy import JOINT_NAMES
from fidel_ros.tools.build import BuildError, build_memory
from fidel_ros.tools.cli import main
from ros_helpers import write_bag


@pytest.fixture
def no_encoder(monkeypatch):
    """The checks must refuse before the encoder is even built."""
    def refuse(*args, **kwargs):
        raise AssertionError('the encoder was built before the checks refused')
    monkeypatch.setattr(build, 'build_encoder', refuse)


def _demos(toy_scenarios, n):
    return sorted((toy_scenarios / 'demos').iterdir())[:n]


def test_too_few_demonstrations_are_refused_before_encoding(toy_scenarios, tmp_path,
                                                            capsys, no_encoder):
    for alpha, shown in (('0.5', 'record 1 more'), ('0.1', 'record 6 more')):
        code = main(['build-memory', *map(str, _demos(toy_scenarios, 3)), '-o',
                     str(tmp_path / 'm.safetensors'), '--alpha', alpha, '--quiet',
                     '--device', 'cpu'])
        assert code == 2
        err = capsys.readouterr().err
        assert err.count('\n') == 1 and 'you gave 3' in err and shown in err, err
    assert not (tmp_path / 'm.safetensors').exists()


def test_frame_sizes_are_checked_before_encoding_and_named(tmp_path, no_encoder):
    rng = np.random.default_rng(0)
    bags = []
    for i, (h, w) in enumerate([(64, 64), (64, 64), (48, 80), (64, 64)]):
        frames = [rng.integers(0, 255, (h, w, 3), dtype=np.uint8) for _ in range(3)]
        bags.append(write_bag(tmp_path / f'demo_{i}', frames))
    with pytest.raises(BuildError) as info:
        build_memory(bags, tmp_path / 'm.safetensors', alpha=0.5, device='cpu',
                     progress=False)
    message = str(info.value)
    assert '64x64: demo_0, demo_1, demo_3' in message and '80x48: demo_2' in message


def test_hinted_build_works_an_existing_memory_needs_force_and_the_umask_gives_the_mode(
        toy_scenarios, tmp_path, capsys):
    target = tmp_path / 'm.safetensors'
    with pytest.raises(CrossFitError, match=r'record 2 more or use alpha >= 0\.125'):
        build_memory(_demos(toy_scenarios, 7), target, alpha=0.1, device='cpu',
                     progress=False)
    previous = os.umask(0o027)
    try:
        report = build_memory(_demos(toy_scenarios, 7), target, alpha=0.125, device='cpu',
                              progress=False)
        assert report.summary['folds'] == 7
        assert stat.S_IMODE(target.stat().st_mode) == 0o640
        first = target.read_bytes()
        # an existing memory: refused before encoding without --force, one line
        code = main(['build-memory', *map(str, _demos(toy_scenarios, 7)), '-o', str(target),
                     '--alpha', '0.125', '--seed', '1', '--quiet', '--device', 'cpu'])
        assert code == 2
        err = capsys.readouterr().err
        assert err.count('\n') == 1 and '--force' in err and str(target) in err
        assert target.read_bytes() == first
        os.umask(0o002)
        code = main(['build-memory', *map(str, _demos(toy_scenarios, 7)), '-o', str(target),
                     '--alpha', '0.125', '--seed', '1', '--quiet', '--device', 'cpu',
                     '--force'])
        assert code == 0
        assert target.read_bytes() != first
        assert load_memory(target).metadata['seed'] == 1
        assert stat.S_IMODE(target.stat().st_mode) == 0o664
    finally:
        os.umask(previous)
    assert sorted(p.name for p in tmp_path.iterdir()) == ['m.safetensors']


@pytest.mark.parametrize('options, expected', [
    (['--alpha', '1e-9'], 'alpha=1e-09 needs about 1.00e+9 demonstrations'),
    (['--alpha', '1e-7', '--delta', '0.1'],
     'alpha=1e-07 with delta=0.1 needs about 2.30e+7 demonstrations'),
    (['--alpha', '0.2', '--delta', '1e-300'],
     'alpha=0.2 with delta=1e-300 needs at least 3096 demonstrations'),
])
def test_an_alpha_or_delta_no_recordings_support_is_refused_at_once(toy_scenarios, tmp_path,
                                                                    options, expected):
    """--alpha 1e-9 once hung build-memory (the count it needs was searched for one at a
    time): a real process answers within the timeout, in one line, with the count."""
    demos = _demos(toy_scenarios, 7)
    target = tmp_path / 'm.safetensors'
    done = subprocess.run(
        [sys.executable, '-m', 'fidel_ros.tools.cli', 'build-memory', *map(str, demos),
         '-o', str(target), *options, '--quiet', '--device', 'cpu'],
        capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    assert done.stderr.count('\n') == 1 and expected in done.stderr, done.stderr
    assert 'you gave 7' in done.stderr and not target.exists()


def _rewrite(source, target, keep=None, reverse=False):
    """The demonstration again, its joint states naming ``keep`` (default: all) of its
    joints, in reversed order with ``reverse``: the same physical states."""
    frames = list(open_episode(source))
    names = list(frames[0].joint_names)
    keep = names if keep is None else keep
    order = [names.index(n) for n in keep][::-1 if reverse else 1]
    write_episode_bag(target, [(f.stamp_ns, f.rgb, np.asarray(f.joints)[order]) for f in frames],
                      joint_names=[names[i] for i in order])
    return target


def test_joint_states_in_another_order_give_the_same_memory(toy_scenarios, tmp_path):
    """Half the demonstrations list their joints in reversed order: the memory is the one
    of all in one order (build-memory once took each bag's order: the band went from 1.92
    to 7.46 and a dropped object no longer alarmed)."""
    demos = _demos(toy_scenarios, 6)
    same = [_rewrite(d, tmp_path / 'same' / d.name) for d in demos]
    mixed = [_rewrite(d, tmp_path / 'mixed' / d.name, reverse=i % 2 == 1)
             for i, d in enumerate(demos)]
    assert list(open_episode(mixed[1]))[0].joint_names[::-1] == \
        list(open_episode(same[1]))[0].joint_names
    memories = [build_memory(bags, tmp_path / f'{kind}.safetensors', alpha=0.2, device='cpu',
                             progress=False).memory
                for kind, bags in (('same', same), ('mixed', mixed))]
    expected, got = memories
    assert got.metadata['joint_names'] == expected.metadata['joint_names'] == list(JOINT_NAMES)
    for name in ('mean', 'std', 'joint_mean', 'joint_std'):
        assert torch.equal(getattr(got, name), getattr(expected, name)), name
    assert got.calibration.keys() == expected.calibration.keys()
    for key, value in expected.calibration.items():
        np.testing.assert_array_equal(got.calibration[key], value, err_msg=key)
    assert got.calibration_meta == expected.calibration_meta


def test_an_arm_and_a_gripper_publishing_apart_give_the_same_memory(toy_scenarios, tmp_path):
    """Half the demonstrations recorded with the gripper's joint in messages of its own, 4 ms
    after the arm's (two drivers on one topic): the memory is the one of the states in one
    message, joint by joint."""
    demos = _demos(toy_scenarios, 6)
    names = list(JOINT_NAMES)
    whole = [_rewrite(d, tmp_path / 'whole' / d.name) for d in demos]
    apart = []
    for i, d in enumerate(demos):
        frames = list(open_episode(d))
        sources = [(names[:-1], 0), (names[-1:], 4_000_000)] if i % 2 else None
        apart.append(write_episode_bag(tmp_path / 'apart' / d.name,
                                       [(f.stamp_ns, f.rgb, f.joints) for f in frames],
                                       joint_names=names, joint_sources=sources))
    assert len(list(open_episode(apart[1]))[0].joint_state()) == 2
    memories = [build_memory(bags, tmp_path / f'{kind}.safetensors', alpha=0.2, device='cpu',
                             progress=False).memory
                for kind, bags in (('whole', whole), ('apart', apart))]
    expected, got = memories
    assert got.metadata['joint_names'] == expected.metadata['joint_names'] == names
    for name in ('mean', 'std', 'joint_mean', 'joint_std'):
        assert torch.equal(getattr(got, name), getattr(expected, name)), name
    for key, value in expected.calibration.items():
        np.testing.assert_array_equal(got.calibration[key], value, err_msg=key)


@pytest.mark.parametrize('odd, expected', [
    (dict(keep=list(JOINT_NAMES[:-1])),
     f"demo_002 lacks {JOINT_NAMES[-1]!r} that demo_000, demo_001, demo_003, demo_004 have"),
    (dict(keep=list(JOINT_NAMES[1:]), reverse=True),
     f"demo_002 lacks {JOINT_NAMES[0]!r} that demo_000"),
])
def test_a_demonstration_lacking_a_joint_is_refused_before_encoding(
        toy_scenarios, tmp_path, capsys, no_encoder, odd, expected):
    demos = [_rewrite(d, tmp_path / d.name, **(odd if i == 2 else {}))
             for i, d in enumerate(_demos(toy_scenarios, 5))]
    code = main(['build-memory', *map(str, demos), '-o', str(tmp_path / 'm.safetensors'),
                 '--alpha', '0.25', '--quiet', '--device', 'cpu'])
    err = capsys.readouterr().err
    assert code == 2 and err.count('\n') == 1, err
    assert expected in err and 'name different joints' in err, err
    assert not (tmp_path / 'm.safetensors').exists()


def test_a_demonstration_without_joint_states_is_refused_before_encoding(
        toy_scenarios, tmp_path, capsys, no_encoder):
    """One demonstration recorded without /joint_states among others with them built a
    memory without a joint channel in its fused statistic, and said nothing."""
    demos = list(_demos(toy_scenarios, 5))
    frames = list(open_episode(demos[2]))
    bare = tmp_path / demos[2].name
    write_episode_bag(bare, [(f.stamp_ns, f.rgb, None) for f in frames])
    demos[2] = bare
    code = main(['build-memory', *map(str, demos), '-o', str(tmp_path / 'm.safetensors'),
                 '--alpha', '0.25', '--quiet', '--device', 'cpu'])
    err = capsys.readouterr().err
    assert code == 2 and err.count('\n') == 1, err
    assert 'demo_002 has no joint state' in err and 'joint channel' in err, err
    assert not (tmp_path / 'm.safetensors').exists()


def test_a_demonstration_with_nan_joint_positions_is_named(toy_scenarios, tmp_path, capsys):
    """NaN positions in two joint states of one demonstration failed the build after
    encoding with 'episode signals hold NaN or infinite values', naming nothing."""
    demos = list(_demos(toy_scenarios, 5))
    frames = list(open_episode(demos[3]))
    odd = tmp_path / demos[3].name
    write_episode_bag(odd, [(f.stamp_ns, f.rgb, np.full_like(f.joints, np.nan)
                             if i in (5, 6) else f.joints) for i, f in enumerate(frames)],
                      joint_names=list(frames[0].joint_names))
    demos[3] = odd
    code = main(['build-memory', *map(str, demos), '-o', str(tmp_path / 'm.safetensors'),
                 '--alpha', '0.25', '--quiet', '--device', 'cpu'])
    err = capsys.readouterr().err
    assert code == 2 and err.count('\n') == 1, err
    assert 'demo_003: frame 5: its joint state holds NaN' in err, err
    assert not (tmp_path / 'm.safetensors').exists()


def test_a_frame_further_from_every_joint_state_than_the_node_pairs_is_refused(
        toy_scenarios, tmp_path, capsys):
    """A demonstration whose joint states stop after frame 3: its later frames were paired
    with that stale state, however old, where the node pairs within joint_slop_s."""
    demos = list(_demos(toy_scenarios, 5))
    frames = list(open_episode(demos[3]))
    odd = tmp_path / 'odd' / demos[3].name
    write_episode_bag(odd, [(f.stamp_ns, f.rgb, f.joints if i <= 3 else None)
                            for i, f in enumerate(frames)],
                      joint_names=list(frames[0].joint_names))
    demos[3] = odd
    gap_s = (frames[4].stamp_ns - frames[3].stamp_ns) / 1e9
    assert gap_s > 0.05  # the toy scene's frame period
    code = main(['build-memory', *map(str, demos), '-o', str(tmp_path / 'm.safetensors'),
                 '--alpha', '0.25', '--quiet', '--device', 'cpu'])
    err = capsys.readouterr().err
    assert code == 2 and err.count('\n') == 1, err
    assert (f'demo_003: frame 4: its nearest joint state is {gap_s:.3g} s away, more than '
            '--joint-slop-s (0.05 s' in err), err
    assert not (tmp_path / 'm.safetensors').exists()
    # a slop as wide as the gaps pairs them, as a node given that joint_slop_s would
    code = main(['build-memory', *map(str, demos), '-o', str(tmp_path / 'm.safetensors'),
                 '--alpha', '0.25', '--quiet', '--device', 'cpu', '--joint-slop-s', '10'])
    assert code == 0, capsys.readouterr().err
    assert (tmp_path / 'm.safetensors').is_file()


def test_a_demonstration_with_repeated_stamps_is_noted(toy_scenarios, tmp_path, capsys):
    """Header stamps that repeat paired frames with joint states by a wrong stamp, silently:
    replay counts such stamps, the build said nothing. One repeated stamp (its joint state
    still within joint_slop_s) is noted; a driver stamping every frame alike leaves frames
    further from their joint states than the node pairs, and is refused saying why."""
    demos = list(_demos(toy_scenarios, 5))
    frames = list(open_episode(demos[1]))
    odd = tmp_path / 'one' / demos[1].name
    stamps = [f.stamp_ns for f in frames]
    stamps[5] = stamps[4]
    write_episode_bag(odd, [(f.stamp_ns, f.rgb, f.joints) for f in frames],
                      joint_names=list(frames[0].joint_names), header_stamps_ns=stamps)
    code = main(['build-memory', *map(str, [*demos[:1], odd, *demos[2:]]), '-o',
                 str(tmp_path / 'm.safetensors'), '--alpha', '0.25', '--quiet', '--device',
                 'cpu'])
    err = capsys.readouterr().err
    assert code == 0, err
    assert 'note: demo_001: 1 frame(s) stamped as the previous one' in err, err
    assert 'demo_000' not in err
    alike = tmp_path / 'alike' / demos[1].name
    write_episode_bag(alike, [(f.stamp_ns, f.rgb, f.joints) for f in frames],
                      joint_names=list(frames[0].joint_names),
                      header_stamps_ns=[frames[0].stamp_ns] * len(frames))
    code = main(['build-memory', *map(str, [*demos[:1], alike, *demos[2:]]), '-o',
                 str(tmp_path / 'm2.safetensors'), '--alpha', '0.25', '--quiet', '--device',
                 'cpu'])
    err = capsys.readouterr().err
    assert code == 2 and err.count('\n') == 1, err
    assert 'demo_001: frame ' in err and "header stamp is not after the previous frame's" \
        in err, err


class _Build:
    """A `fidel build-memory` process; its stderr is read as it comes (progress included)."""

    def __init__(self, demos, target, *extra):
        self.proc = subprocess.Popen(
            [sys.executable, '-m', 'fidel_ros.tools.cli', 'build-memory', *map(str, demos),
             '-o', str(target), '--device', 'cpu', '--alpha', '0.25', *extra],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
            env={**os.environ, 'OMP_NUM_THREADS': '1'})
        self.err = b''
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        while chunk := os.read(self.proc.stderr.fileno(), 4096):
            self.err += chunk

    def wait_for(self, text, timeout=180):
        deadline = time.monotonic() + timeout
        while text.encode() not in self.err:
            assert self.proc.poll() is None and time.monotonic() < deadline, self.err
            time.sleep(0.05)

    def signal(self, signum):
        self.proc.send_signal(signum)

    def wait(self, timeout=300):
        code = self.proc.wait(timeout)
        self._reader.join(10)
        return code, self.err.decode(errors='replace')

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()


def test_two_builds_into_one_output_keep_the_first_memory_and_say_so(toy_scenarios, tmp_path):
    """Both builds pass the start check (neither memory exists yet); the one that finishes
    second once replaced the other without --force, both exiting 0."""
    demos = _demos(toy_scenarios, 4)
    target = tmp_path / 'm.safetensors'
    first = _Build(demos, target, '--seed', '1')
    second = None
    try:
        first.wait_for('encoding')  # past its check of the destination
        first.signal(signal.SIGSTOP)
        second = _Build(demos, target, '--seed', '2')
        second.wait_for('encoding')
        first.signal(signal.SIGCONT)
        results = {1: first.wait(), 2: second.wait()}
    finally:
        first.kill()
        if second is not None:
            second.kill()
    codes = sorted(code for code, _ in results.values())
    assert codes == [0, 2], results
    winner = next(seed for seed, (code, _) in results.items() if code == 0)
    loser_err = results[3 - winner][1]
    last = loser_err.strip().splitlines()[-1]
    assert last.startswith('fidel build-memory: error: memory file') and str(target) in last
    assert 'was written by another process while this one ran' in last and '--force' in last
    assert 'Traceback' not in loser_err
    assert load_memory(target).metadata['seed'] == winner
    assert sorted(p.name for p in tmp_path.iterdir()) == ['m.safetensors']


@pytest.mark.parametrize('signum', [signal.SIGTERM, signal.SIGINT])
def test_a_signal_while_the_memory_is_written_leaves_no_temporary_file(toy_scenarios, tmp_path,
                                                                       signum):
    """SIGTERM while writing once left the hidden temporary file (35 MB) beside the output.
    The build is frozen (SIGSTOP) as soon as its temporary file appears, signalled, then let
    go: the signal lands while the file is being written."""
    demos = _demos(toy_scenarios, 4)
    for attempt in range(4):
        out = tmp_path / f'attempt_{attempt}'
        out.mkdir()
        build = _Build(demos, out / 'm.safetensors', '--quiet', '--steps', '240')
        try:
            seen = None
            while build.proc.poll() is None and seen is None:
                seen = next((n for n in os.listdir(out) if n.startswith('.m.safetensors.')
                             and not n.endswith('.probe')), None)
            if seen is None:
                continue  # written before the poll saw it: try again
            build.signal(signal.SIGSTOP)
            if not (out / seen).exists():  # renamed between the look and the stop
                build.signal(signal.SIGCONT)
                continue
            build.signal(signum)
            build.signal(signal.SIGCONT)
            code, err = build.wait()
        finally:
            build.kill()
        assert code == 128 + signum, err
        assert err.strip() == f'fidel build-memory: stopped by {signal.Signals(signum).name}'
        left = sorted(os.listdir(out))
        assert left in ([], ['m.safetensors']), left  # nothing hidden, nothing partial
        if left:  # the signal came after the final name was given: a complete memory
            load_memory(out / 'm.safetensors')
        return
    pytest.fail('the temporary file was never seen while the memory was written')


@pytest.mark.parametrize('mask, expected', [
    ('missing.png', 'not found'),
    ('garbage.png', 'cannot read mask image'),
    ('small.png', 'is 50x50 (WxH) but camera images are 96x96'),
    ('black.png', 'leaves no patch watched'),
])
def test_a_bad_mask_is_refused_before_encoding(toy_scenarios, tmp_path, capsys, monkeypatch,
                                               mask, expected):
    """A mask that was missing, unreadable, of another size or watching nothing was refused
    only once every demonstration had been encoded (minutes on real recordings)."""
    from PIL import Image

    def no_encoding(*args, **kwargs):
        raise AssertionError('encoding started before the mask was checked')
    monkeypatch.setattr(build, 'encode_frame_sets', no_encoding)
    (tmp_path / 'garbage.png').write_bytes(b'not a png' * 10)
    Image.fromarray(np.full((50, 50), 255, np.uint8)).save(tmp_path / 'small.png')
    Image.fromarray(np.zeros((96, 96), np.uint8)).save(tmp_path / 'black.png')
    code = main(['build-memory', *map(str, _demos(toy_scenarios, 5)), '-o',
                 str(tmp_path / 'm.safetensors'), '--alpha', '0.25', '--mask',
                 str(tmp_path / mask), '--quiet', '--device', 'cpu'])
    err = capsys.readouterr().err
    assert code == 2 and err.count('\n') == 1 and expected in err, err
    assert not (tmp_path / 'm.safetensors').exists()


@pytest.mark.parametrize('option, value, expected', [
    ('--steps', '0', '--steps must be a whole number >= 1'),
    ('--folds', '1', '--folds must be a whole number >= 2, got 1'),
    ('--pca', '0', '--pca must be a whole number of dimensions >= 1, got 0'),
    ('--pca', '99999', '--pca 99999 is more dimensions than the encoder gives'),
    ('--patch-fraction', '1.5', 'patch_fraction must be in [0, 1)'),
])
def test_options_used_after_encoding_are_checked_before_it(toy_scenarios, tmp_path, capsys,
                                                           monkeypatch, option, value,
                                                           expected):
    """Each was refused only once every demonstration had been encoded."""
    def no_encoding(*args, **kwargs):
        raise AssertionError(f'encoding started before {option} was checked')
    monkeypatch.setattr(build, 'encode_frame_sets', no_encoding)
    code = main(['build-memory', *map(str, _demos(toy_scenarios, 5)), '-o',
                 str(tmp_path / 'm.safetensors'), '--alpha', '0.25', option, value,
                 '--quiet', '--device', 'cpu'])
    err = capsys.readouterr().err
    assert code == 2 and err.count('\n') == 1 and expected in err, err
    assert not (tmp_path / 'm.safetensors').exists()


@pytest.mark.parametrize('joints, expected', [
    (['shoulder', 'wheel'], "--joints names 'wheel', which the demonstrations' joint states "
                            'do not; they name shoulder, elbow, lift, gripper'),
    (['lift', 'lift'], "--joints names 'lift' twice"),
])
def test_joints_the_demonstrations_do_not_name_are_refused_before_encoding(
        toy_scenarios, tmp_path, capsys, no_encoder, joints, expected):
    code = main(['build-memory', *map(str, _demos(toy_scenarios, 5)), '-o',
                 str(tmp_path / 'm.safetensors'), '--alpha', '0.25', '--quiet', '--device',
                 'cpu', '--joints', *joints])
    err = capsys.readouterr().err
    assert code == 2 and err.count('\n') == 1 and expected in err, err
    assert not (tmp_path / 'm.safetensors').exists()


def test_joints_picks_the_joints_the_memory_watches(toy_scenarios, tmp_path):
    """A memory of two of the four joints: it names them, holds their statistics alone, and
    replay takes them by name from joint states that carry all four."""
    memory_path = tmp_path / 'm.safetensors'
    main(['build-memory', *map(str, _demos(toy_scenarios, 6)), '-o', str(memory_path),
          '--alpha', '0.2', '--quiet', '--device', 'cpu', '--joints', 'gripper', 'shoulder'])
    memory = load_memory(memory_path)
    assert memory.metadata['joint_names'] == ['gripper', 'shoulder']
    assert tuple(memory.joint_mean.shape) == (memory.steps, 2)
    demo = list(open_episode(_demos(toy_scenarios, 1)[0]))
    first = np.asarray(demo[0].joints)[[JOINT_NAMES.index('gripper'),
                                        JOINT_NAMES.index('shoulder')]]
    np.testing.assert_allclose(memory.joint_mean[0].numpy(), first, atol=0.05)
    test = sorted((toy_scenarios / 'tests').iterdir())[0]
    assert main(['replay', str(test), '--memory', str(memory_path), '-o', str(tmp_path / 'out'),
                 '--quiet', '--device', 'cpu']) == 0
    rows = (tmp_path / 'out' / test.name / 'scores.csv').read_text().splitlines()
    header = rows[0].split(',')
    scores = [float(r.split(',')[header.index('joint_score')]) for r in rows[1:]]
    assert scores and all(np.isfinite(scores))
