"""Scoring against a memory by the filter: its frame score, and what the scorer refuses.

The full and tracked searches it is compared with are tested with them, in
benchmarks/test_searches.py.
"""

import numpy as np
import pytest
import torch

from fidel_ros.core.detection.scoring import FrameScore, Scorer, ScoringError
from fidel_ros.core.detection.transport import cost_matrices


class _Stats:
    """The attributes the scorer reads from a memory, from random tensors."""

    def __init__(self, steps: int, patches: int, dim: int, joints: int = 0, seed: int = 0):
        generator = torch.Generator().manual_seed(seed)
        drift = torch.linspace(0, 3, steps)[:, None, None]
        self.mean = torch.randn(1, patches, dim, generator=generator) + drift
        self.mean = self.mean + 0.3 * torch.randn(steps, patches, dim, generator=generator)
        self.std = 0.5 + torch.rand(steps, patches, dim, generator=generator)
        self.joint_mean = torch.linspace(0, 1, steps)[:, None].repeat(1, joints).double()
        self.joint_std = torch.full((steps, joints), 0.1, dtype=torch.float64)
        if not joints:
            self.joint_mean = self.joint_std = None


def test_filter_frame_score_contract_and_heatmap():
    stats = _Stats(12, 9, 5, joints=2)
    query = stats.mean[7] + 0.2 * torch.randn(9, 5, generator=torch.Generator().manual_seed(1))
    for joints in (np.array([7 / 11, 7 / 11]), None):
        result = Scorer(stats).score(query, joints)
        assert isinstance(result, FrameScore) and result.mode == 'filter'
        step = result.memory_step
        assert result.progress == pytest.approx(step / 11)
        assert result.heatmap.shape == (9,) and result.heatmap.dtype == np.float32
        expected = cost_matrices(query, stats.mean, stats.std)[step].amin(dim=0).numpy()
        np.testing.assert_allclose(result.heatmap, expected, rtol=1e-5)
        assert result.step_costs.shape == (12,)
        assert result.n_steps_evaluated == np.isfinite(result.step_costs).sum() == 1
        assert result.score == result.step_costs[step]
        assert np.isnan(result.joint_score) == (joints is None)


def test_bad_configuration_and_inputs_are_refused():
    stats = _Stats(5, 4, 3, joints=2)
    with pytest.raises(ScoringError, match='search must be one of'):
        Scorer(stats, search='nearest')
    with pytest.raises(ScoringError, match='window must be positive'):
        Scorer(stats, window=0)
    scorer = Scorer(stats)
    with pytest.raises(ScoringError, match=r'features must be \(4, 3\)'):
        scorer.score(torch.zeros(4, 7))
    with pytest.raises(ScoringError, match='joint positions'):
        scorer.score(torch.zeros(4, 3), np.zeros(5))
    with pytest.raises(ScoringError, match='joint states for'):
        scorer.score_episode(torch.zeros(3, 4, 3), np.zeros((2, 2)))


def test_the_joint_deviation_is_the_joint_farthest_from_its_path():
    """One joint far off its path (a gripper closing on nothing) is that joint's sigmas,
    not diluted by the joints on their path; 'rms', which memories from before
    joint_reduce were calibrated on, keeps the RMS; a memory's stored setting is used."""
    stats = _Stats(12, 4, 3, joints=4)  # each joint's mean t/11, std 0.1, window 1 step
    on_path = np.full(4, 7 / 11)
    gripper_off = on_path + np.array([0.0, 0.0, 0.0, 0.4 + 1 / 11])  # 4 sigma past its window
    scorer = Scorer(stats, joint_window=1)
    rms = Scorer(stats, joint_window=1, joint_reduce='rms')
    assert scorer.joint_reduce == 'max'
    assert scorer.joint_deviation(on_path, 7) == pytest.approx(0.0, abs=1e-6)
    assert scorer.joint_deviation(gripper_off, 7) == pytest.approx(4.0)
    assert rms.joint_deviation(gripper_off, 7) == pytest.approx(4.0 / 2)  # sqrt(16 / 4)
    # every joint a little off (two sigma each): the largest, not more
    assert scorer.joint_deviation(on_path + 0.2 + 1 / 11, 7) == pytest.approx(2.0)
    assert scorer.settings()['scorer']['joint_reduce'] == 'max'
    # per joint (which joint it is: benchmarks.pace why): only the gripper is off
    np.testing.assert_allclose(scorer.joint_deviations(gripper_off, 7), [0, 0, 0, 4.0],
                               atol=1e-6)
    with pytest.raises(ScoringError, match='joint positions'):
        scorer.joint_deviations(np.zeros(3), 7)
    with pytest.raises(ScoringError, match='joint_reduce must be one of max, rms'):
        Scorer(stats, joint_reduce='mean')


def test_a_memory_stored_without_joint_reduce_scores_its_joints_by_their_rms():
    from fidel_ros.core.detection.scoring import scorer_for
    stats = _Stats(12, 4, 3, joints=4)
    built = Scorer(stats).settings()
    stats.metadata = dict(built)
    assert scorer_for(stats).joint_reduce == 'max'
    stats.metadata = dict(built, scorer={k: v for k, v in built['scorer'].items()
                                         if k != 'joint_reduce'})
    assert scorer_for(stats).joint_reduce == 'rms'
