"""The online pipeline decides the active rule only; comparing the rules changes nothing else."""

from dataclasses import fields, replace
import math
from pathlib import Path

import numpy as np
import pytest

from fidel_ros.core.choices import THRESHOLD_RULES
from fidel_ros.runtime.pipeline import FrameResult, OnlinePipeline, PipelineError
from fidel_ros.tools.cli import build_parser
from ros_helpers import anomalous_episode

PERIOD_NS = 100_000_000
# What each rule compares, as the all-rules decision names it (FrameDecisions fields or
# the thresholds' attributes): (statistic, threshold).
RULE_QUANTITIES = {
    'cp_time': ('time_statistic', 'h_time'),
    'cp_space': ('space_statistic', 'h_space'),
    'cp_fused': ('fused_statistic', 'h_fused'),
}
TIMING = {'latency_s', 'encode_s', 'score_s'}
FLAGS = {f'anomaly_{rule}' for rule in THRESHOLD_RULES}


@pytest.fixture(scope='module')
def loaded(small_memory_path: Path) -> OnlinePipeline:
    return OnlinePipeline.from_memory_file(str(small_memory_path), device='cpu')


@pytest.fixture(scope='module')
def episode(small_memory_path: Path, toy_scenarios: Path) -> tuple[list, list]:
    frames, joints, _ = anomalous_episode(small_memory_path, Path(toy_scenarios) / 'demos')
    # some frames without their joint state: those are decided by the other calibration
    joints = [None if i % 7 == 3 else j for i, j in enumerate(joints)]
    return frames, joints


def _run(pipeline: OnlinePipeline, frames: list, joints: list) -> list[FrameResult]:
    pipeline.reset()
    return [pipeline.process(rgb, joint, stamp_ns=1_000_000_000 + i * PERIOD_NS)
            for i, (rgb, joint) in enumerate(zip(frames, joints))]


def _same(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and np.array_equal(a, b)
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return type(a) is type(b) and a == b


@pytest.mark.parametrize('rule', THRESHOLD_RULES)
def test_comparing_the_rules_leaves_the_active_rules_results_bit_identical(
        loaded, episode, rule):
    frames, joints = episode
    lean = OnlinePipeline(loaded.memory, loaded.encoder, threshold_rule=rule, debounce=2)
    compared = OnlinePipeline(loaded.memory, loaded.encoder, threshold_rule=rule, debounce=2,
                              compare_rules=True)
    alone, beside = _run(lean, frames, joints), _run(compared, frames, joints)
    assert any(r.anomaly for r in alone) or rule in ('gaussian', 'global_quantile')
    for a, b in zip(alone, beside):
        for f in fields(FrameResult):
            if f.name not in TIMING | (FLAGS - {f'anomaly_{rule}'}):
                assert _same(getattr(a, f.name), getattr(b, f.name)), (rule, f.name)
        # without the option only the active rule is decided
        assert {name for name in FLAGS if getattr(a, name) is not None} == {f'anomaly_{rule}'}
        assert all(isinstance(getattr(b, name), bool) for name in FLAGS)


@pytest.mark.parametrize('rule', THRESHOLD_RULES)
def test_the_active_rule_alone_decides_as_all_rules_decided_together(loaded, episode, rule):
    frames, joints = episode
    lean = OnlinePipeline(loaded.memory, loaded.encoder, threshold_rule=rule)
    results = _run(lean, frames, joints)
    flags = []
    for result, joint in zip(results, joints):
        thresholds = lean.thresholds_for(joint).first  # one camera: the robot's rules
        every = thresholds.decide(result.transport_cost, result.memory_step,
                                  result.heatmap.reshape(-1), result.joint_score,
                                  result.regress, result.place_score)
        if rule in RULE_QUANTITIES:
            statistic, band = RULE_QUANTITIES[rule]
            expected = (getattr(every, statistic), getattr(thresholds, band))
        elif rule == 'gaussian':
            expected = (result.transport_cost,
                        float(thresholds.gaussian_upper[result.memory_step]))
        else:
            expected = (result.transport_cost, thresholds.global_threshold)
        assert (result.score, result.threshold) == expected
        assert getattr(result, f'anomaly_{rule}') is every.flag(rule)
        assert (result.mean, result.patch_fraction) == (every.mean, every.patch_fraction)
        flags.append(every.flag(rule))
    assert [r.anomaly for r in results] == flags  # debounce 1: the raw decision


@pytest.mark.parametrize('search, refusal', [('tracked', 'only the study compares'),
                                             ('full', 'only the study compares'),
                                             (None, 'does not say which search')])
def test_a_memory_calibrated_with_a_comparison_search_or_none_is_refused(
        loaded, search, refusal):
    metadata = {k: v for k, v in loaded.memory.metadata.items() if k != 'search'}
    if search is not None:
        metadata['search'] = search
    memory = replace(loaded.memory, metadata=metadata)
    with pytest.raises(PipelineError, match=refusal):
        OnlinePipeline(memory, loaded.encoder)
    assert loaded.memory.metadata['search'] == 'filter'  # what build-memory calibrates


@pytest.mark.parametrize('command', [['build-memory', 'demos', '-o', 'm', '--search', 'filter'],
                                     ['replay', 'e', '--memory', 'm', '-o', 'o', '--search',
                                      'tracked']])
def test_the_cli_offers_no_comparison_search_to_build_or_replay_with(command, capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(command)
    error = capsys.readouterr().err
    assert 'unrecognized arguments: --search' in error or "invalid choice: 'tracked'" in error
