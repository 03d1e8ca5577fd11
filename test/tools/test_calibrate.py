"""`fidel calibrate`: a memory's bands from successful runs of the policy, scored as the node
scores frames; what it refuses before encoding, in one line and exit status 2."""

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from fidel_ros.core.detection.conformal import band_quantile, rank_from_top
from fidel_ros.core.detection.scoring import scorer_for
from fidel_ros.core.detection.threshold_state import calibration_from_state
from fidel_ros.core.memory.crossfit import score_calibration_episode
from fidel_ros.core.memory.file import load_memory, MemoryFileError
from fidel_ros.io.episodes import find_episodes
from fidel_ros.runtime.pipeline import OnlinePipeline
from fidel_ros.sim.toy import JOINT_NAMES
from fidel_ros.sim.toy_scenarios import generate_toy_scenarios
import fidel_ros.tools.calibrate as calibrate
from fidel_ros.tools.calibrate import (calibrate_memory, CalibrateError, CalibrateReport,
                                       encode_run)
from fidel_ros.tools.cameras import memory_inputs
from fidel_ros.core.encoders.backbones import encoder_from_config
from fidel_ros.tools.cli import main
from ros_helpers import write_bag


@pytest.fixture(scope='module')
def toy_runs(tmp_path_factory):
    """Successful runs of a slower policy (another seed than the demonstrations) and one
    failed run, with labels."""
    out = tmp_path_factory.mktemp('toy_runs')
    generate_toy_scenarios(out, n_demos=0, seed=5, size=(96, 96), n_frames=24,
                           progress=False, counts={'slower': 4, 'displaced_object': 1})
    return out


def _runs(toy_runs, kind='slower'):
    return sorted(p for p in (toy_runs / 'tests').iterdir() if p.name.endswith(kind))


def test_the_band_is_the_runs_quantile_and_the_memory_stays_the_demonstrations(
        small_memory_path, toy_runs, tmp_path, capsys):
    out = tmp_path / 'runs.safetensors'
    code = main(['calibrate', str(small_memory_path), *map(str, _runs(toy_runs)), '-o',
                 str(out), '--quiet', '--device', 'cpu'])
    assert code == 0
    printed = capsys.readouterr().out
    assert 'calibrated on 4 successful runs of the policy, alpha 0.25 (marginal)' in printed
    before, after = load_memory(small_memory_path), load_memory(out)
    for name in ('mean', 'std', 'joint_mean', 'joint_std'):
        assert torch.equal(getattr(before, name), getattr(after, name))
    assert after.reference_frames == before.reference_frames
    assert after.metadata['calibration_runs']['runs'] == [p.name for p in _runs(toy_runs)]
    demo_band, demo_without = calibration_from_state(before.calibration,
                                                     before.calibration_meta)
    band, without = calibration_from_state(after.calibration, after.calibration_meta)
    assert (band.band_source, without.band_source, band.n_b) == ('runs', 'runs', 4)
    assert band.fused_scales == demo_band.fused_scales
    np.testing.assert_array_equal(band.first.time_mean, demo_band.first.time_mean)
    # Independently: each run scored as build-memory scores demonstrations, the band the
    # conformal quantile of their sups under the demonstrations' models.
    encoder = encoder_from_config(before.encoder_config, reduction_state=before.reduction)
    sups, sups_without, names = [], [], []
    for source in find_episodes(_runs(toy_runs)):
        names.append(source.name)
        encoded = encode_run(source, encoder, before, cameras=memory_inputs(before)[0],
                             joint_topic='/joint_states', joint_slop_s=0.05)
        scorer = scorer_for(before)
        sups.append(demo_band.decide_episode(
            score_calibration_episode(scorer, encoded)).fused_statistic.max())
        sups_without.append(demo_without.decide_episode(
            score_calibration_episode(scorer, encoded, joints=False)).fused_statistic.max())
    assert band.h_fused == pytest.approx(max(band_quantile(sups, 0.25), demo_band.h_fused))
    assert without.h_fused == pytest.approx(max(band_quantile(sups_without, 0.25),
                                                demo_without.h_fused))
    assert band_quantile(sups, 0.25) > demo_band.h_fused  # the slower policy widens it
    # 4 runs at alpha 0.25: the band is the largest run's statistic, and the report names it
    largest = names[int(np.argmax(sups))]
    assert (f"band set by  the largest of the 4 runs' statistics (run {largest}, frame "
            in printed), printed
    channel = printed.split(f'(run {largest}, frame ')[1].split('channel ')[1].split(')')[0]
    assert channel in ('visual', 'place', 'joint', 'regress'), printed
    # the runs beyond twice the demonstrations' band are named, the largest first
    far = sorted((s / demo_band.h_fused, n) for n, s in zip(names, sups)
                 if s > calibrate.WIDE_BAND_RATIO * demo_band.h_fused)[::-1]
    line = next(x for x in printed.splitlines() if 'times the demonstrations\' band:' in x)
    assert line.split(': ')[1].startswith(f'{len(far)} of 4'), line
    for ratio, name in far:
        assert f'{name} ({ratio:.1f} times, frame ' in line, line
    assert [line.index(name) for _, name in far] == sorted(line.index(n) for _, n in far)
    # The node and replay load it and decide with the runs' band.
    pipeline = OnlinePipeline.from_memory_file(str(out))
    assert pipeline.band_source == '4 successful runs of the policy (fidel calibrate)'
    assert OnlinePipeline.from_memory_file(str(small_memory_path)).band_source == \
        'the demonstrations'
    assert pipeline.thresholds.h_fused == band.h_fused
    assert pipeline.thresholds_for(None).h_fused == without.h_fused


def _refused(capsys, *args):
    code = main(['calibrate', *map(str, args), '--quiet', '--device', 'cpu'])
    err = capsys.readouterr().err
    assert code == 2 and err.count('\n') == 1, err
    return err


def test_what_cannot_calibrate_is_refused_in_one_line(small_memory_path, toy_runs,
                                                      toy_scenarios, tmp_path, capsys):
    out = tmp_path / 'out.safetensors'
    runs = _runs(toy_runs)
    err = _refused(capsys, small_memory_path, runs[0], runs[1], '-o', out)
    assert 'alpha=0.25 needs at least 3 successful runs of the policy; you gave 2' in err
    demos = sorted((toy_scenarios / 'demos').iterdir())[:4]
    err = _refused(capsys, small_memory_path, *demos, '-o', out)
    assert 'named like demonstrations of the memory' in err
    failed = _runs(toy_runs, 'displaced_object')
    err = _refused(capsys, small_memory_path, *runs[:3], *failed, '-o', out, '--labels',
                   toy_runs / 'labels.csv')
    assert failed[0].name in err and 'anomalous or failing frames' in err
    err = _refused(capsys, small_memory_path, *runs[:3], '-o', out, '--labels',
                   toy_scenarios / 'labels.csv')
    assert 'has no labels for' in err
    out.write_bytes(b'')
    err = _refused(capsys, small_memory_path, *runs, '-o', out)
    assert 'exists: pass --force' in err
    assert not list(tmp_path.glob('*.tmp*'))


def test_labels_that_miss_frames_of_a_run_are_refused(small_memory_path, toy_runs,
                                                      tmp_path, capsys, monkeypatch):
    """Labels of only a run's first frames passed as labels of a successful run: its
    unlabelled frames, which may be a failure, widened the band."""
    runs = _runs(toy_runs)[:3]
    rows = [line for line in (toy_runs / 'labels.csv').read_text().splitlines()[1:]
            if line.split(',')[0] in {r.name for r in runs}]
    header = (toy_runs / 'labels.csv').read_text().splitlines()[0]
    short = [row for row in rows if not (row.split(',')[0] == runs[1].name
                                         and int(row.split(',')[1]) >= 10)]
    labels = tmp_path / 'short.csv'
    labels.write_text('\n'.join([header, *short]) + '\n')
    monkeypatch.setattr(calibrate, 'encode_run', lambda *a, **k: pytest.fail('encoded'))
    err = _refused(capsys, small_memory_path, *runs, '-o', tmp_path / 'out.safetensors',
                   '--labels', labels)
    assert f'{runs[1].name}: ' in err and 'labels 10 frame(s) of its' in err, err
    assert 'label every frame' in err and not (tmp_path / 'out.safetensors').exists()


def test_runs_of_another_camera_or_without_joint_states_are_refused(small_memory_path,
                                                                    tmp_path):
    rng = np.random.default_rng(0)
    other = [write_bag(tmp_path / f'run_{i}', [rng.integers(0, 255, (64, 80, 3), np.uint8)
                                               for _ in range(3)]) for i in range(3)]
    with pytest.raises(CalibrateError, match='80x64 pixels, the memory was built from 96x96'):
        calibrate_memory(small_memory_path, other, tmp_path / 'a.safetensors', device='cpu',
                         progress=False)
    blind = [write_bag(tmp_path / f'blind_{i}', [rng.integers(0, 255, (96, 96, 3), np.uint8)
                                                 for _ in range(3)]) for i in range(3)]
    with pytest.raises(CalibrateError, match='3 of 3 frames have no usable joint state'):
        calibrate_memory(small_memory_path, blind, tmp_path / 'b.safetensors', device='cpu',
                         progress=False)
    assert not (tmp_path / 'a.safetensors').exists()


def test_an_output_folder_is_refused_before_any_run_is_encoded(small_memory_path, toy_runs,
                                                               tmp_path, monkeypatch):
    """A folder as OUT was once refused by the final write, after every run was encoded."""
    def no_encoding(*args, **kwargs):
        raise AssertionError('a run was encoded')
    monkeypatch.setattr(calibrate, 'encode_run', no_encoding)
    with pytest.raises(MemoryFileError, match='is a folder; give a file name'):
        calibrate_memory(small_memory_path, _runs(toy_runs), tmp_path, device='cpu',
                         progress=False)
    assert list(tmp_path.iterdir()) == []


def test_runs_of_the_memorys_camera_on_another_topic_need_force_camera(
        small_memory_path, tmp_path, capsys):
    """The error once told to pass --force-camera, which fidel calibrate did not have."""
    rng = np.random.default_rng(1)
    runs = [write_bag(tmp_path / f'robot1_{i}',
                      [rng.integers(0, 255, (96, 96, 3), np.uint8) for _ in range(3)],
                      joints=[rng.normal(size=len(JOINT_NAMES)) for _ in range(3)],
                      image_topic='/robot1/camera/image_raw') for i in range(3)]
    out = tmp_path / 'out.safetensors'
    err = _refused(capsys, small_memory_path, *runs, '-o', out, '--image-topic',
                   '/robot1/camera/image_raw')
    assert "not '/robot1/camera/image_raw'" in err and '--force-camera' in err
    # (random frames: a band far wider than the demonstrations', accepted here)
    assert main(['calibrate', str(small_memory_path), *map(str, runs), '-o', str(out),
                 '--image-topic', '/robot1/camera/image_raw', '--force-camera', '--quiet',
                 '--device', 'cpu', '--accept-wide-band']) == 0
    printed = capsys.readouterr().out
    assert "warning: the memory was built from image topic '/camera/image_raw', not " \
        "'/robot1/camera/image_raw'" in printed and '(--force-camera given)' in printed
    assert load_memory(out).metadata['calibration_runs']['runs'] == [r.name for r in runs]


@pytest.mark.parametrize('signum', [signal.SIGTERM, signal.SIGINT])
def test_a_signal_while_the_memory_is_written_leaves_neither_out_nor_a_temporary_file(
        small_memory_path, toy_runs, tmp_path, signum):
    """SIGTERM while OUT was written once killed fidel calibrate at once: its hidden
    temporary file stayed beside OUT. The signal here arrives once the temporary file is
    written, before it is renamed to OUT."""
    out = tmp_path / 'out' / 'runs.safetensors'
    script = textwrap.dedent(f"""
        import os, sys
        import fidel_ros.core.memory.file as file
        from fidel_ros.tools.cli import main
        written = file.save_file
        def save_then_signal(*args, **kwargs):
            written(*args, **kwargs)
            os.kill(os.getpid(), {int(signum)})
        file.save_file = save_then_signal
        sys.exit(main(['calibrate', {str(small_memory_path)!r},
                       *{[str(r) for r in _runs(toy_runs)]!r}, '-o', {str(out)!r},
                       '--quiet', '--device', 'cpu', '--threads', '1']))
        """)
    done = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True,
                          timeout=300, env={**os.environ, 'OMP_NUM_THREADS': '1'})
    assert done.returncode == 128 + signum, done.stderr
    assert done.stderr.strip() == f'fidel calibrate: stopped by {signal.Signals(signum).name}'
    assert os.listdir(out.parent) == []


def test_the_report_says_which_statistic_is_the_band():
    """Ten runs at alpha 0.1: the band is the largest run's statistic, and the report says
    one unusual run sets it and how many runs would not (19: the 2nd largest); twenty:
    the 2nd largest; a runs' band not above the demonstrations': theirs."""
    def report(n, bands, delta=None):
        return CalibrateReport(Path('out.safetensors'), None, [f'run{i}' for i in range(n)],
                               0.1, delta, {'with joints': bands}, 0, 1.0)

    ten = report(10, (1.0, 2.5)).text()
    assert 'band set by  the largest of the 10 runs\' statistics: one unusual run sets it; ' \
        'with 19 runs it is the 2nd largest' in ten
    assert 'the 2nd largest of the 20 runs\' statistics' in report(20, (1.0, 1.4)).text()
    assert 'the demonstrations\' band' in report(20, (1.0, 1.0)).band_source()
    assert rank_from_top(10, 0.1, None) == 1 and rank_from_top(40, 0.1, None) == 4
    # training-conditional: delta 0.1 needs 22 runs for a finite band at alpha 0.1
    assert rank_from_top(22, 0.1, 0.1) == 1
    assert 'the largest of the 22 runs' in report(22, (1.0, 2.0), delta=0.1).text()
    # the runs far from the demonstrations: at most five named, the rest counted
    far = report(10, (1.0, 2.5))
    far.far_runs = [(f'run{i}', 9.0 - i, i, 'joint') for i in range(7)]
    line = next(x for x in far.text().splitlines() if 'times the demonstrations\' band:' in x)
    assert line.endswith("7 of 10: run0 (9.0 times, frame 0, joint), run1 (8.0 times, frame "
                         "1, joint), run2 (7.0 times, frame 2, joint), run3 (6.0 times, frame "
                         "3, joint), run4 (5.0 times, frame 4, joint) and 2 more"), line
    assert "band: 0 of 20" in report(20, (1.0, 1.0)).text()


def test_runs_that_would_blind_the_monitor_are_refused_unless_accepted(
        small_memory_path, toy_runs, tmp_path, capsys):
    """Runs of another scene (the policy's runs, mirrored) widen the band so far that the
    monitor would see almost no failure: refused, nothing written; --accept-wide-band
    writes it, with the warning."""
    from fidel_ros.io.bags import Episode
    mirrored = []
    for run in _runs(toy_runs):
        frames = list(Episode(run))
        mirrored.append(write_bag(tmp_path / 'mirrored' / run.name,
                                  [np.ascontiguousarray(f.rgb[:, ::-1]) for f in frames],
                                  joints=[f.joints for f in frames]))
    out = tmp_path / 'wide.safetensors'
    err = _refused(capsys, small_memory_path, *mirrored, '-o', out)
    ratio = float(err.split(' times the ')[0].rsplit(' ', 1)[1])
    assert ratio > calibrate.REFUSED_BAND_RATIO, err
    assert 'nothing was written' in err and '--accept-wide-band' in err, err
    assert not out.exists()
    code = main(['calibrate', str(small_memory_path), *map(str, mirrored), '-o', str(out),
                 '--quiet', '--device', 'cpu', '--accept-wide-band'])
    assert code == 0 and out.is_file()
    printed = capsys.readouterr().out
    assert f'is {ratio:.1f} times the demonstrations' in printed
    # every mirrored run is far from the demonstrations: named, and said to look at
    assert "runs beyond 2 times the demonstrations' band: 4 of 4: " in printed, printed
    assert 'warning: 4 of the 4 runs go beyond 2 times' in printed, printed
    # the option's help states the ratio the code refuses at
    help_text = subprocess.run([sys.executable, '-m', 'fidel_ros.tools.cli', 'calibrate', '-h'],
                               capture_output=True, text=True, check=True).stdout
    assert f'more than {calibrate.REFUSED_BAND_RATIO:g} times' in ' '.join(help_text.split())
