"""The study baselines and the scenario study's building blocks, on tiny generated data."""

import numpy as np
import pytest
import torch
from sklearn.neighbors import NearestNeighbors

from benchmarks.baselines import (BaselineError, padim_scores, patch_bank,
                                  patchcore_scores, phase_steps)
from benchmarks.scenarios import (CachingEncoder, score_metrics, StudyError,
                                  tmin_agreement, warp_indices, WARPS)
from benchmarks.searches import SearchScorer


class _Stats:
    """Memory statistics (T, P, F) whose steps differ clearly from each other."""

    def __init__(self, steps: int = 12, patches: int = 9, dim: int = 5, seed: int = 0):
        generator = torch.Generator().manual_seed(seed)
        self.mean = torch.cumsum(torch.randn(steps, patches, dim, generator=generator), 0)
        self.std = 0.2 + 0.1 * torch.rand(steps, patches, dim, generator=generator)
        self.joint_mean = self.joint_std = None


def _episode(stats: _Stats, noise: float = 0.05, seed: int = 1) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return stats.mean + noise * torch.randn(stats.mean.shape, generator=generator)


def test_patch_bank_keeps_all_or_a_seeded_subsample():
    episodes = [torch.randn(3, 4, 2), torch.randn(5, 4, 2)]
    assert patch_bank(episodes, size=None).shape == (32, 2)
    assert patch_bank(episodes, size=100).shape == (32, 2)
    small = patch_bank(episodes, size=10, seed=3)
    assert small.shape == (10, 2)
    assert torch.equal(small, patch_bank(episodes, size=10, seed=3))
    assert not torch.equal(small, patch_bank(episodes, size=10, seed=4))
    everything = patch_bank(episodes, size=None)
    # A subsample holds patches of the episodes, not new ones.
    assert all(bool((everything == row).all(dim=1).any()) for row in small)


def test_patchcore_scores_are_nearest_neighbour_distances():
    rng = np.random.default_rng(0)
    bank = torch.from_numpy(rng.normal(size=(50, 6)).astype(np.float32))
    frames = torch.from_numpy(rng.normal(size=(7, 4, 6)).astype(np.float32))
    scores, heat = patchcore_scores(frames, bank, frames_per_chunk=3)
    oracle = NearestNeighbors(n_neighbors=1).fit(bank.numpy())
    distance, _ = oracle.kneighbors(frames.reshape(-1, 6).numpy())
    np.testing.assert_allclose(heat, distance.reshape(7, 4), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(scores, heat.max(axis=1))
    np.testing.assert_allclose(scores, patchcore_scores(frames, bank, 100)[0], rtol=1e-6)
    # Frames made of bank patches score zero, up to the rounding of cdist's matmul path.
    assert patchcore_scores(bank[:8].reshape(2, 4, 6), bank)[0].max() < 0.01 * scores.min()


def test_framewise_baseline_is_blind_to_order_where_phase_indexing_is_not():
    stats = _Stats()
    memory = _episode(stats)
    bank = patch_bank([memory], size=None)
    # A late frame that looks like the start of the task (an object put back).
    late_like_start = _episode(stats, seed=2)
    late_like_start[-3:] = late_like_start[0]
    steps = phase_steps(len(late_like_start), stats.mean.shape[0])
    patchcore, _ = patchcore_scores(late_like_start, bank)
    padim, _ = padim_scores(late_like_start, stats.mean, stats.std, steps)
    nominal_padim, _ = padim_scores(_episode(stats, seed=3), stats.mean, stats.std, steps)
    assert patchcore[-3:].max() < 2 * patchcore[:-3].max()
    assert padim[-3:].min() > 5 * nominal_padim.max()


def test_phase_steps_by_length_and_by_pace():
    steps = phase_steps(25, 10)
    assert steps[0] == 0 and steps[-1] == 9
    assert np.all(np.diff(steps) >= 0)
    np.testing.assert_array_equal(phase_steps(10, 10), np.arange(10))
    # At the demos' pace a slower episode runs past the last step and stays there.
    paced = phase_steps(20, 10, pace=10)
    np.testing.assert_array_equal(paced[:10], np.arange(10))
    assert np.all(paced[10:] == 9)
    np.testing.assert_array_equal(phase_steps(1, 5), [0])
    with pytest.raises(BaselineError, match='pace'):
        phase_steps(5, 5, pace=1)
    with pytest.raises(BaselineError):
        phase_steps(0, 5)


def test_padim_scores_match_the_direct_formula_and_break_under_a_warp():
    stats = _Stats(steps=13)
    frames = _episode(stats)
    steps = np.arange(len(frames))
    scores, heat = padim_scores(frames, stats.mean, stats.std, steps)
    direct = np.sqrt((((frames - stats.mean) / stats.std) ** 2).mean(dim=2).numpy())
    np.testing.assert_allclose(heat, direct, rtol=1e-5)
    np.testing.assert_allclose(scores, direct.max(axis=1), rtol=1e-5)
    # Twice as fast (frames 0, 2, .., 12): indexing by the known length still aligns, by
    # the demos' pace not.
    fast = frames[::2]
    by_length = phase_steps(len(fast), len(frames))
    by_pace = phase_steps(len(fast), len(frames), pace=len(frames))
    aligned = padim_scores(fast, stats.mean, stats.std, by_length)[0]
    misaligned = padim_scores(fast, stats.mean, stats.std, by_pace)[0]
    assert misaligned[1:].min() > 3 * aligned.max()


def test_baselines_refuse_mismatched_inputs():
    stats = _Stats()
    with pytest.raises(BaselineError, match='memory mean and std'):
        padim_scores(torch.zeros(3, 9, 4), stats.mean, stats.std, np.zeros(3, int))
    with pytest.raises(BaselineError, match='memory steps'):
        padim_scores(torch.zeros(2, 9, 5), stats.mean, stats.std, np.array([0, 12]))
    with pytest.raises(BaselineError, match='one memory step per frame'):
        padim_scores(torch.zeros(2, 9, 5), stats.mean, stats.std, np.zeros(3, int))
    with pytest.raises(BaselineError, match='bank'):
        patchcore_scores(torch.zeros(2, 9, 5), torch.zeros(10, 4))
    with pytest.raises(BaselineError, match=r'\(N, P, F\)'):
        patchcore_scores(torch.zeros(9, 5), torch.zeros(10, 5))
    with pytest.raises(BaselineError, match='feature dims'):
        patch_bank([torch.zeros(2, 3, 4), torch.zeros(2, 3, 5)])
    assert issubclass(BaselineError, ValueError)


def test_warps():
    n = 11
    np.testing.assert_array_equal(warp_indices(n, '1x'), np.arange(n))
    np.testing.assert_array_equal(warp_indices(n, '2x'), np.arange(0, n, 2))
    np.testing.assert_array_equal(warp_indices(n, '0.5x'), np.repeat(np.arange(n), 2))
    pause = warp_indices(n, 'pause')
    assert len(pause) == n + round(0.4 * n)
    assert np.all(np.diff(pause) >= 0) and set(pause) == set(range(n))
    assert np.bincount(pause).max() == 1 + round(0.4 * n)
    for warp in WARPS:
        assert warp_indices(1, warp).max() == 0
    with pytest.raises(StudyError, match='unknown warp'):
        warp_indices(n, '3x')


def test_full_search_results_are_framewise_so_warps_can_reindex_them():
    stats = _Stats()
    frames = _episode(stats)
    scorer = SearchScorer(stats, search='full')
    base = scorer.score_episode(frames)
    for warp in ('2x', 'pause'):
        index = warp_indices(len(frames), warp)
        warped = scorer.score_episode(frames[torch.as_tensor(index)])
        np.testing.assert_allclose([f.score for f in warped], [base[i].score for i in index],
                                   rtol=1e-5)
        assert [f.memory_step for f in warped] == [base[i].memory_step for i in index]


def test_score_metrics_by_hand():
    result = score_metrics(np.array([0.1, 0.4, 0.35, 0.8]), np.array([0, 0, 1, 1]))
    assert result['auroc'] == pytest.approx(0.75)
    # Best threshold 0.35: precision 2/3, recall 1.
    assert result['f1'] == pytest.approx(0.8)
    assert score_metrics(np.arange(3.0), np.zeros(3)) == {'auroc': None, 'f1': None}


def test_tmin_agreement():
    steps = 10
    original = warp_indices(20, '2x')
    perfect = np.rint(original / 19 * (steps - 1)).astype(int)
    result = tmin_agreement(perfect, original, 20, steps)
    assert result['spearman'] == pytest.approx(1.0) and result['mean_abs_error'] == 0.0
    stuck = np.zeros(len(original), int)
    result = tmin_agreement(stuck, original, 20, steps)
    assert np.isnan(result['spearman']) and result['mean_abs_error'] > 3


def test_caching_encoder_encodes_each_frame_once():
    from fidel_ros.core.encoders.backbones import build_encoder

    encoder = CachingEncoder(build_encoder('random-resnet', input_size=32))
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (3, 24, 24, 3), dtype=np.uint8)
    first = encoder.encode(frames)
    again = encoder.encode(np.stack([frames[2], frames[0]]))
    torch.testing.assert_close(again, first[[2, 0]])
    assert len(encoder._cache) == 3
    assert encoder.grid == encoder.encoder.grid
    torch.testing.assert_close(first, encoder.encoder.encode(frames), rtol=1e-4, atol=1e-5)


def test_study_on_tiny_toy_scenes(tmp_path):
    from fidel_ros.core.encoders.backbones import build_encoder
    from fidel_ros.sim.toy_scenarios import generate_toy_scenarios
    from benchmarks.scenarios import format_report, METHODS, Study

    generate_toy_scenarios(tmp_path, n_demos=4, n_tests=5, seed=1, size=(32, 32), n_frames=8,
                           progress=False)
    report = Study(tmp_path, build_encoder('random-resnet', input_size=32), alpha=0.5,
                   bank_size=200, progress=False).run(tmp_path / 'memory.safetensors')
    assert (tmp_path / 'memory.safetensors').is_file()
    from fidel_ros.core.memory.file import load_memory
    from fidel_ros.core.detection.threshold_state import calibration_from_state
    saved = load_memory(tmp_path / 'memory.safetensors')
    thresholds, _ = calibration_from_state(saved.calibration, saved.calibration_meta)
    memory = report['memory']
    assert (thresholds.n_b, thresholds.folds) == (4, 4)
    assert (memory['demonstrations'], memory['folds']) == (4, 4)
    assert set(report['frame_metrics']) == set(WARPS)
    kinds = set(report['frame_metrics']['1x'])
    assert kinds == {'foreign_object', 'light_change', 'displaced_object', 'put_back', 'all',
                     'failure labels'}
    for groups in report['frame_metrics'].values():
        for by_method in groups.values():
            assert set(by_method) == set(METHODS)
            assert all(0.0 <= m['auroc'] <= 1.0 for m in by_method.values())
    rows = report['false_alarms']
    assert {(r['search'], r['rule']) for r in rows} >= {('tracked', 'cp_space'),
                                                        ('full', 'cp_time'),
                                                        ('filter', 'cp_fused')}
    assert all(r['failed_detected_1x'] is None or 0 <= r['failed_detected_1x'] <= 1
               for r in rows)
    assert all(0.0 <= r['nominal_1x'] <= 1.0 for r in rows)
    text = format_report('tiny', report)
    assert 'Frame AUROC / F1@opt, warp pause' in text and 'PatchCore-style' in text


def test_study_reports_both_sides_of_the_decision(tmp_path):
    from fidel_ros.core.encoders.backbones import build_encoder
    from fidel_ros.sim.toy_scenarios import generate_toy_scenarios
    from benchmarks.scenarios import format_report, NOMINAL_KINDS, run_scenarios

    counts = {'nominal': 3, 'slower': 1, 'faster': 1, 'paused': 1, 'put_back': 2,
              'shake': 1}
    scenes = tmp_path / 'scenes'
    generate_toy_scenarios(scenes, n_demos=4, seed=1, size=(32, 32), n_frames=8,
                           progress=False, counts=counts, time_cap=2.0)
    assert build_encoder('random-resnet').name
    result = run_scenarios(tmp_path / 'out', ['toy'], 0, 0, 32, 1, 4, 0, 'random-resnet',
                           200, progress=False, searches=['filter'], toy_dir=scenes,
                           warps=['1x', 'pause'], alpha=0.5)
    # Nothing generated beside the given folder; the memory and the report are written.
    assert not (tmp_path / 'out' / 'toy').exists()
    assert (tmp_path / 'out' / 'toy_memory.safetensors').is_file()
    report = result['toy']
    assert set(report['frame_metrics']) == {'1x', 'pause'}
    assert set(report['frame_metrics']['1x']) == {'put_back', 'shake', 'all', 'failure labels'}
    nominal = {r['kind']: r for r in report['nominal_alarms']}
    assert set(nominal) == {'nominal', 'slower', 'faster', 'paused'} <= set(NOMINAL_KINDS)
    assert nominal['nominal']['1x']['n'] == 3 and nominal['slower']['1x']['n'] == 1
    for r in nominal.values():
        assert 0 <= r['1x']['hits'] <= r['1x']['n'] and 'pause' in r
        assert sum(r['channels'].values()) == r['1x']['hits']
    delays = {r['kind']: r for r in report['delays']}
    assert set(delays) == {'put_back', 'shake'}
    assert delays['put_back']['failure'] and not delays['shake']['failure']
    assert delays['put_back']['episodes'] == 2
    assert delays['put_back']['detected'] + delays['put_back']['missed'] == 2
    rows = {r['name']: r for r in report['episode_alarms']}
    assert len(rows) == sum(counts.values())
    for r in rows.values():
        if r['kind'] in NOMINAL_KINDS:
            assert r['onset'] is None and r['delay_frames'] is None
        else:
            assert r['onset'] is not None and r['period_s'] == pytest.approx(0.1)
            if r['delay_frames'] is not None:
                assert r['first_alarm_after_onset'] == r['onset'] + r['delay_frames']
                assert r['channel'] in ('time', 'place', 'joint', 'regress', 'space')
    text = format_report('tiny', report)
    assert 'Nominal episodes alarmed by the default detector' in text
    assert 'Detection delay of the default detector' in text
    assert f"/{nominal['nominal']['1x']['n']} = " in text
    assert (tmp_path / 'out' / 'report.md').read_text() == result['markdown']


def test_plan_counts():
    from benchmarks.scenarios import (METAWORLD_ANOMALY_KINDS, METAWORLD_SPEED_KINDS,
                                      plan_counts)

    assert plan_counts(None, None, None, ('slower',), ('drop',)) is None
    counts = plan_counts(50, None, 0, METAWORLD_SPEED_KINDS, METAWORLD_ANOMALY_KINDS)
    assert counts['nominal'] == 50 and counts['slower'] == counts['slow'] == 6
    assert all(counts[k] == 0 for k in METAWORLD_ANOMALY_KINDS)
    assert 'slow' not in METAWORLD_ANOMALY_KINDS and 'drop' in METAWORLD_ANOMALY_KINDS
    with pytest.raises(StudyError, match='>= 0'):
        plan_counts(-1, None, None, (), ())
    with pytest.raises(StudyError, match='empty'):
        plan_counts(0, 0, 0, ('slower',), ('drop',))


def test_bag_read_times_every_frame_and_the_read_ahead(tmp_path):
    """benchmarks.bag_read reads every frame of every episode and times the read-ahead."""
    from benchmarks.bag_read import time_reads
    from fidel_ros.io.bags import write_episode_bag
    frames = [(1_000_000_000 + k * 50_000_000, np.zeros((4, 4, 3), np.uint8),
               np.array([0.1 * k, 0.2])) for k in range(6)]
    for name in ('a', 'b'):
        write_episode_bag(tmp_path / name, frames, joint_names=['j1', 'j2'],
                          joint_sources=[(['j1'], 0), (['j2'], 2_000_000)])
    timed = time_reads([str(tmp_path)])
    assert (timed['episodes'], timed['frames']) == (2, 12)
    assert timed['read_ahead_s'] > 0 and timed['read_s'] > 0
