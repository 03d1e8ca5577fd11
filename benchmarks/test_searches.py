"""The full and tracked searches (benchmarks.searches): contract, pruning, tracking, and
detection on rendered scenes; the filter through SearchScorer is the monitor's.

The scene tests use the real default encoder (pretrained EfficientNet-Lite0) on toy episodes
rendered by the tests themselves, with a memory of 8 demonstrations.
"""

import numpy as np
import pytest
from scipy.stats import spearmanr
from sklearn.metrics import roc_auc_score
import torch

from fidel_ros.core.detection.scoring import FrameScore, Scorer, ScoringError
from fidel_ros.core.detection.transport import cost_matrices
from fidel_ros.core.encoders.backbones import build_encoder
from fidel_ros.core.memory.statistics import build_memory
from fidel_ros.sim.toy import make_episode
from benchmarks.searches import bench_search, SearchScorer

SIZE = (96, 96)
LENGTH = 30


class _Stats:
    """The attributes the scorer reads from a memory, from random tensors."""

    def __init__(self, steps: int, patches: int, dim: int, joints: int = 0, seed: int = 0):
        generator = torch.Generator().manual_seed(seed)
        drift = torch.linspace(0, 3, steps)[:, None, None]
        self.mean = torch.randn(1, patches, dim, generator=generator) + drift
        self.mean = self.mean + 0.3 * torch.randn(steps, patches, dim, generator=generator)
        self.std = 0.5 + torch.rand(steps, patches, dim, generator=generator)
        self.joint_mean: torch.Tensor | None = (
            torch.linspace(0, 1, steps)[:, None].repeat(1, joints).double())
        self.joint_std: torch.Tensor | None = torch.full((steps, joints), 0.1,
                                                         dtype=torch.float64)
        if not joints:
            self.joint_mean = self.joint_std = None


def test_frame_score_contract_and_heatmap():
    stats = _Stats(12, 9, 5, joints=2)
    query = stats.mean[7] + 0.2 * torch.randn(9, 5, generator=torch.Generator().manual_seed(1))
    for search in ('full', 'tracked'):
        result = SearchScorer(stats, search=search).score(query, np.array([7 / 11, 7 / 11]))
        assert isinstance(result, FrameScore)
        assert result.memory_step == 7 and result.progress == pytest.approx(7 / 11)
        assert result.heatmap.shape == (9,) and result.heatmap.dtype == np.float32
        expected = cost_matrices(query, stats.mean, stats.std)[7].amin(dim=0).numpy()
        np.testing.assert_allclose(result.heatmap, expected, rtol=1e-5)
        assert result.step_costs.shape == (12,)
        assert result.n_steps_evaluated == np.isfinite(result.step_costs).sum() >= 1
        assert result.score == pytest.approx(np.nanmin(result.step_costs))
        assert result.joint_score == pytest.approx(0.0, abs=1e-5)


def test_pruned_full_search_equals_exhaustive_search():
    stats = _Stats(40, 16, 8, seed=3)
    generator = torch.Generator().manual_seed(4)
    options = dict(search='full', epsilon=0.2, max_iter=200, tol=1e-4)
    pruned = SearchScorer(stats, **options)
    exhaustive = SearchScorer(stats, prune=False, **options)
    for t in (0, 13, 39):
        query = stats.mean[t] + 0.5 * torch.randn(16, 8, generator=generator)
        a, b = pruned.score(query), exhaustive.score(query)
        assert b.n_steps_evaluated == 40 > a.n_steps_evaluated
        assert (a.memory_step, a.score) == (b.memory_step, pytest.approx(b.score, rel=1e-5))
        evaluated = np.isfinite(a.step_costs)
        np.testing.assert_allclose(a.step_costs[evaluated], b.step_costs[evaluated], rtol=1e-5)


def test_full_search_warm_starts_from_the_previous_frame_until_reset():
    stats = _Stats(20, 9, 6, seed=9)
    generator = torch.Generator().manual_seed(10)
    frames = [stats.mean[t] + 0.1 * torch.randn(9, 6, generator=generator) for t in (5, 6)]
    options = dict(search='full', epsilon=0.3, max_iter=2000, tol=1e-3)
    warm, cold = SearchScorer(stats, **options), SearchScorer(stats, warm_start=False, **options)
    warm.score(frames[0])
    cold.score(frames[0])
    second, second_cold = warm.score(frames[1]), cold.score(frames[1])
    assert second.n_iter < second_cold.n_iter
    assert second.memory_step == second_cold.memory_step
    assert second.score == pytest.approx(second_cold.score, rel=1e-3)
    warm.reset()
    assert warm.score(frames[1]).n_iter == second_cold.n_iter


def test_tracked_moves_forward_in_bounded_steps_and_resets():
    stats = _Stats(30, 9, 6, seed=5)
    generator = torch.Generator().manual_seed(6)
    # A query that jumps back to the start of the task half way through.
    order = list(range(0, 20)) + [0] * 10
    features = torch.stack([stats.mean[t] + 0.1 * torch.randn(9, 6, generator=generator)
                            for t in order])
    scorer = SearchScorer(stats, search='tracked', back_steps=1)
    results = scorer.score_episode(features)
    memory_step = np.array([r.memory_step for r in results])
    assert results[0].mode == 'full' and all(r.mode != 'full' for r in results[1:])
    assert np.all(np.diff(memory_step) >= -1)
    assert all(r.n_steps_evaluated <= 1 + scorer.window + 1 for r in results[1:20])
    assert min(r.score for r in results[20:]) > 2 * max(r.score for r in results[:20])
    full = SearchScorer(stats, search='full').score_episode(features)
    assert [r.memory_step for r in full[20:]] == [0] * 10
    again = scorer.score_episode(features)
    assert [r.memory_step for r in again] == list(memory_step)


def test_tracked_window_reaches_over_dropped_frames():
    stats = _Stats(40, 9, 6, seed=7)
    generator = torch.Generator().manual_seed(8)

    def frame(t):
        return stats.mean[t] + 0.1 * torch.randn(9, 6, generator=generator)

    scorer = SearchScorer(stats, search='tracked')
    for t in range(10):
        scorer.score(frame(t))
    # 15 frames were dropped: the robot moved 16 steps since the last scored frame.
    caught_up = scorer.score(frame(25), elapsed=16)
    assert (caught_up.mode, caught_up.memory_step) == ('tracked', 25)
    assert scorer.score(frame(26)).memory_step == 26
    with pytest.raises(ScoringError, match='elapsed must be'):
        scorer.score(frame(27), elapsed=0)


def test_the_filter_through_the_search_scorer_is_the_monitors():
    stats = _Stats(20, 9, 6, joints=2, seed=11)
    generator = torch.Generator().manual_seed(12)
    features = torch.stack([stats.mean[t] + 0.1 * torch.randn(9, 6, generator=generator)
                            for t in range(20)])
    joints = stats.joint_mean.numpy()
    for given in (joints, None):
        ours = SearchScorer(stats).score_episode(features, given)
        theirs = Scorer(stats).score_episode(features, given)
        for a, b in zip(ours, theirs):
            assert (a.score, a.memory_step, a.n_iter) == (b.score, b.memory_step, b.n_iter)
            np.testing.assert_array_equal(a.heatmap, b.heatmap)


def test_comparison_searches_are_refused_by_the_monitors_scorer_and_bad_chunks_here():
    stats = _Stats(5, 4, 3)
    for search in ('full', 'tracked'):
        with pytest.raises(ScoringError, match="search must be one of \\('filter',\\)"):
            Scorer(stats, search=search)
    with pytest.raises(ScoringError, match='chunk must be positive'):
        SearchScorer(stats, search='full', chunk=0)


def test_bench_search_times_the_search_it_is_given():
    row = bench_search(12, 4, 3, 'tracked', n_frames=3)
    assert row['search'] == 'tracked' and row['T'] == 12 and row['total_ms'] > 0
    assert bench_search(12, 4, 3, 'full', n_frames=3)['steps_evaluated'] >= 1


# Rendered scenes with the real encoder.

@pytest.fixture(scope='module')
def scene():
    torch.manual_seed(0)
    encoder = build_encoder('efficientnet-lite0', input_size=160)

    def encode(episode):
        return torch.cat([encoder.encode(episode.frames[i:i + 16])
                          for i in range(0, len(episode.frames), 16)])

    demos = [make_episode(seed, LENGTH, size=SIZE) for seed in range(8)]
    memory = build_memory([encode(d) for d in demos], [d.joints for d in demos],
                          demos[0].frames, encoder.config, encoder.grid, steps=LENGTH)
    episodes = {
        'nominal': make_episode(100, LENGTH, size=SIZE),
        'slow': make_episode(100, LENGTH, speed=0.5, size=SIZE),
        'fast': make_episode(100, LENGTH, speed=2.0, size=SIZE),
        'nominal_101': make_episode(101, LENGTH, size=SIZE),
        'put_back': make_episode(101, LENGTH, anomaly='put_back', size=SIZE),
        'foreign_object': make_episode(102, LENGTH, anomaly='foreign_object', size=SIZE),
        'displaced_object': make_episode(102, LENGTH, anomaly='displaced_object', size=SIZE),
    }
    results = {}
    for search in ('full', 'tracked'):
        scorer = SearchScorer(memory, search=search)
        for name, episode in episodes.items():
            results[search, name] = scorer.score_episode(encode(episode), episode.joints)
    return episodes, results


def _scores(results) -> np.ndarray:
    return np.array([r.score for r in results])


@pytest.mark.parametrize('search', ['full', 'tracked'])
def test_time_warped_nominal_runs_score_like_the_original(scene, search):
    _, results = scene
    original = _scores(results[search, 'nominal'])
    for name in ('nominal', 'slow', 'fast'):
        scores = _scores(results[search, name])
        assert abs(np.median(scores) - np.median(original)) < 0.05 * np.median(original)
        assert scores.max() < 1.1 * original.max()
        memory_step = [r.memory_step for r in results[search, name]]
        assert spearmanr(np.arange(len(memory_step)), memory_step)[0] > 0.9


def test_put_back_is_caught_by_tracked_but_not_by_full(scene):
    episodes, results = scene
    labels = episodes['put_back'].anomaly_labels
    margins = {}
    for search in ('full', 'tracked'):
        put_back = _scores(results[search, 'put_back'])
        nominal = _scores(results[search, 'nominal_101'])
        np.testing.assert_allclose(put_back[~labels], nominal[~labels], rtol=1e-4)
        margins[search] = put_back[labels].max() / nominal.max()
    assert margins['tracked'] > 1.15
    assert margins['full'] < 1.05
    tracked_t = [r.memory_step for r in results['tracked', 'put_back']]
    assert min(tracked_t[-5:]) > LENGTH // 2, 'tracked must not follow the scene back'
    joints = [r.joint_score for r in results['tracked', 'put_back']]
    nominal_joints = [r.joint_score for r in results['tracked', 'nominal_101']]
    assert np.mean(joints[-5:]) > 2 * np.mean(nominal_joints[-5:])


@pytest.mark.parametrize('search', ['full', 'tracked'])
@pytest.mark.parametrize('anomaly', ['foreign_object', 'displaced_object'])
def test_visible_anomalies_score_above_held_out_nominal_frames(scene, search, anomaly):
    episodes, results = scene
    nominal = np.concatenate([_scores(results[search, 'nominal']),
                              _scores(results[search, 'nominal_101'])])
    anomalous = _scores(results[search, anomaly])[episodes[anomaly].anomaly_labels]
    labels = np.r_[np.zeros(len(nominal)), np.ones(len(anomalous))]
    assert roc_auc_score(labels, np.r_[nominal, anomalous]) > 0.8
