"""build-memory checks before it encodes, and writes a file others can read: the
split alpha needs (its hint builds), frame sizes from first frames (named), an
existing memory only with --force, the umask's mode."""

import os
import re
import stat

import numpy as np
import pytest

import fidel_ros.tools.build as build
from fidel_ros.core.calibration import calibrate
from fidel_ros.core.conformal import CalibrationError, EpisodeScores, split_sizes
from fidel_ros.core.memory_file import load_memory
from fidel_ros.tools.build import BuildError, build_memory, check_split, split_problem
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


def _calibrates(n, alpha):
    """Whether core.conformal.calibrate accepts the split of n demonstrations at alpha."""
    _, n_a, n_b = split_sizes(n)
    heat = np.zeros((1, 4))
    one = EpisodeScores(np.array([1.0]), np.array([0]), heat)
    try:
        calibrate([one] * n_a, [one] * n_b, steps=1, alpha=alpha)
    except CalibrationError:
        return False
    return True


def test_split_check_and_its_hints_agree_with_calibration():
    for n in range(1, 60):
        for alpha in (0.02, 0.05, 0.1, 0.2, 0.25, 0.3, 1 / 3, 0.34, 0.5, 0.7, 0.9):
            problem = split_problem(n, alpha)
            assert (problem is None) == _calibrates(n, alpha), (n, alpha, problem)
            if problem is None:
                check_split(n, alpha)
                continue
            with pytest.raises(BuildError):
                check_split(n, alpha)
            more = int(re.search(r'record (\d+) more', problem).group(1))
            assert _calibrates(n + more, alpha) and not _calibrates(n + more - 1, alpha)
            hint = re.search(r'more or use alpha >= ([0-9.]+)', problem)
            if hint:
                assert _calibrates(n, float(hint.group(1))), problem
            hint = re.search(r'or (\d+) more and use alpha >= ([0-9.]+)', problem)
            if hint:
                assert _calibrates(n + int(hint.group(1)), float(hint.group(2))), problem
            assert hint or _calibrates(n, 0.99) or 'no alpha is enough' in problem


def test_too_few_demonstrations_are_refused_before_encoding(toy_scenarios, tmp_path,
                                                            capsys, no_encoder):
    # 3 demonstrations leave E_A empty: no alpha is enough (main said "alpha >= 0.5", which
    # then failed after encoding with "E_A is empty")
    for alpha in ('0.5', '0.1'):
        code = main(['build-memory', *map(str, _demos(toy_scenarios, 3)), '-o',
                     str(tmp_path / 'm.safetensors'), '--alpha', alpha, '--quiet',
                     '--device', 'cpu'])
        assert code == 2
        err = capsys.readouterr().err
        assert err.count('\n') == 1 and 'E_A 0' in err and 'no alpha is enough' in err, err
        assert re.search(r'(record|or) 1 more', err), err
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
    with pytest.raises(BuildError, match=r'or 1 more and use alpha >= 0\.5'):
        build_memory(_demos(toy_scenarios, 3), target, alpha=0.1, device='cpu',
                     progress=False)
    previous = os.umask(0o027)
    try:
        report = build_memory(_demos(toy_scenarios, 4), target, alpha=0.5, device='cpu',
                              progress=False)
        assert report.summary['split'] == {'memory': 2, 'calib_a': 1, 'calib_b': 1}
        assert stat.S_IMODE(target.stat().st_mode) == 0o640
        first = target.read_bytes()
        # an existing memory: refused before encoding without --force, one line
        code = main(['build-memory', *map(str, _demos(toy_scenarios, 4)), '-o', str(target),
                     '--alpha', '0.5', '--seed', '1', '--quiet', '--device', 'cpu'])
        assert code == 2
        err = capsys.readouterr().err
        assert err.count('\n') == 1 and '--force' in err and str(target) in err
        assert target.read_bytes() == first
        os.umask(0o002)
        code = main(['build-memory', *map(str, _demos(toy_scenarios, 4)), '-o', str(target),
                     '--alpha', '0.5', '--seed', '1', '--quiet', '--device', 'cpu',
                     '--force'])
        assert code == 0
        assert target.read_bytes() != first
        assert load_memory(target).metadata['seed'] == 1
        assert stat.S_IMODE(target.stat().st_mode) == 0o664
    finally:
        os.umask(previous)
    assert sorted(p.name for p in tmp_path.iterdir()) == ['m.safetensors']
