"""The decision path the node and replay share: pipeline -> VLM gate -> failure latch."""

from pathlib import Path
import re
import threading

import numpy as np
import pytest

from fidel_ros.runtime.channels import crossing_channel, detector_evidence
from fidel_ros.runtime.decision import NO_VLM, DecisionPath
from fidel_ros.runtime.latch import FailureLatch
from fidel_ros.runtime.pipeline import OnlinePipeline, PipelineError
from fidel_ros.runtime.worker import VlmWorker
from fidel_ros.semantic import build_filter, build_judge_prompt
from ros_helpers import anomalous_episode, wait_for

PERIOD_NS = 100_000_000
START_NS = 1_000_000_000


@pytest.fixture(scope='module')
def pipeline(small_memory_path: Path) -> OnlinePipeline:
    return OnlinePipeline.from_memory_file(str(small_memory_path), device='cpu')


@pytest.fixture(scope='module')
def episode(small_memory_path: Path, toy_scenarios: Path) -> tuple[list[np.ndarray], list, int]:
    return anomalous_episode(small_memory_path, Path(toy_scenarios) / 'demos')


def _run(path: DecisionPath, frames: list[np.ndarray], joints: list) -> list:
    return [path.step(rgb, joint, START_NS + i * PERIOD_NS)
            for i, (rgb, joint) in enumerate(zip(frames, joints))]


def _first(flags: list[bool]) -> int | None:
    return next((i for i, flag in enumerate(flags) if flag), None)


def test_without_a_vlm_the_first_anomaly_latches(pipeline, episode):
    frames, joints, onset = episode
    failures: list[tuple[int, str]] = []
    path = DecisionPath(pipeline, on_failure=lambda stamp, reason, _: failures.append(
        (stamp, reason)))
    decisions = _run(path, frames, joints)
    first_anomaly = _first([d.result.anomaly for d in decisions])
    assert first_anomaly is not None and first_anomaly >= onset - 2
    first = decisions[first_anomaly]
    assert first.confirmed and first.failure and first.verdict is NO_VLM
    assert first.request is not None and first.request.stamp_ns == first.result.stamp_ns
    assert first.overlay is not None and first.overlay.shape == frames[0].shape
    assert failures == [(first.result.stamp_ns, 'anomaly (no VLM configured)')]
    # the VLM is told what the detector measured: each channel as a share of the band, the
    # largest one at least 1 (the frame crossed it), and it is the crossing channel
    evidence = first.request.evidence
    shares = dict(re.findall(r'(visual|place|joint|going back) (-?\d+\.\d\d)', evidence))
    assert set(shares) == {'visual', 'place', 'joint', 'going back'}, evidence
    largest = max(shares, key=lambda name: float(shares[name]))
    assert float(shares[largest]) >= 1.0 and evidence.endswith(f'The largest: {largest}.')
    assert crossing_channel(pipeline.thresholds, first.result) == largest.replace(
        'going back', 'regress')
    prompt = build_judge_prompt(first.request)
    assert evidence in ''.join(p for p in prompt.parts if isinstance(p, str))
    # latched: every later frame reports the failure, nothing more is asked or confirmed
    later = decisions[first_anomaly + 1:]
    assert all(d.failure and not d.confirmed and d.request is None for d in later)
    assert not any(d.failure for d in decisions[:first_anomaly])
    assert path.failed and path.reason == 'anomaly (no VLM configured)'


def test_reset_starts_an_episode_and_clears_the_latch_on_request(pipeline, episode):
    frames, joints, _ = episode
    path = DecisionPath(pipeline)
    first = _run(path, frames, joints)
    assert path.failed
    assert path.reset(clear_latch=False) == 1 and path.failed  # idle reset: the stop holds
    assert path.reset() == 2 and not path.failed
    again = _run(path, frames, joints)
    # a reset pipeline scores the same episode the same way
    np.testing.assert_allclose([d.result.score for d in again],
                               [d.result.score for d in first], rtol=1e-5, atol=1e-6)
    assert [d.failure for d in again] == [d.failure for d in first]


def test_a_synchronous_benign_verdict_never_latches_and_the_cooldown_runs_on_stamps(
        pipeline, episode):
    frames, joints, _ = episode
    semantic = build_filter('fixed', fixed_verdict='benign')
    worker = VlmWorker(semantic, min_consecutive=1, cooldown_s=0.45, threaded=False)
    verdicts: list[tuple[int, str, bool]] = []
    path = DecisionPath(pipeline, worker=worker, on_verdict=lambda request, verdict, confirmed:
                        verdicts.append((request.stamp_ns, verdict.verdict, confirmed)))
    decisions = _run(path, frames, joints)
    asked = [d for d in decisions if d.verdict is not None]
    assert asked and not any(d.failure for d in decisions)
    assert all(d.verdict.verdict == 'benign' and not d.confirmed for d in asked)
    assert [v[0] for v in verdicts] == [d.result.stamp_ns for d in asked]
    # 0.45 s of stream time between calls at 10 frames/s: at least 5 frames apart
    gaps = np.diff([d.result.stamp_ns for d in asked])
    assert len(asked) >= 2 and (gaps >= 5 * PERIOD_NS).all(), gaps
    anomalous = sum(d.result.anomaly for d in decisions)
    assert worker.stats().calls == len(asked) < anomalous
    semantic.close()


def test_min_consecutive_asks_on_the_nth_anomalous_frame_in_a_row(pipeline, episode):
    frames, joints, _ = episode
    semantic = build_filter('fixed', fixed_verdict='failure')
    failures: list[int] = []
    path = DecisionPath(pipeline, worker=VlmWorker(semantic, min_consecutive=3, threaded=False),
                        on_failure=lambda stamp, reason, _: failures.append(stamp))
    decisions = _run(path, frames, joints)
    flags = [d.result.anomaly for d in decisions]
    run_of_three = next(i for i in range(2, len(flags)) if all(flags[i - 2:i + 1]))
    latched = _first([d.failure for d in decisions])
    assert latched == run_of_three
    assert decisions[latched].confirmed and decisions[latched].verdict.verdict == 'failure'
    assert failures == [decisions[latched].result.stamp_ns]
    assert path.reason.startswith('VLM: ')
    semantic.close()


def _slow_failure_path(pipeline):
    """A decision path with a threaded worker whose every verdict is a failure after a 2 s
    call (long enough to be seen in flight however late the test thread looks): the filter,
    the worker, the event set when the failure latches, the path."""
    semantic = build_filter('fixed', fixed_verdict='failure', fixed_delay_s=2.0)
    worker = VlmWorker(semantic, min_consecutive=1, cooldown_s=0.0)
    latched = threading.Event()
    path = DecisionPath(pipeline, worker=worker, on_failure=lambda *_: latched.set())
    return semantic, worker, latched, path


def test_a_threaded_worker_latches_later_and_drops_a_verdict_of_an_earlier_episode(
        pipeline, episode):
    frames, joints, onset = episode
    semantic, worker, latched, path = _slow_failure_path(pipeline)
    try:
        decisions = _run(path, frames[:onset + 3], joints[:onset + 3])
        asked = [d for d in decisions if d.request is not None]
        assert asked and all(d.verdict is None for d in decisions)  # nothing answered inline
        assert latched.wait(10.0) and path.failed
        assert path.latch.onset_stamp_ns == asked[0].request.stamp_ns

        # a new episode while a call is in flight: its verdict must not stop the new one
        path.reset()
        latched.clear()
        decisions = _run(path, frames[:onset + 1], joints[:onset + 1])
        assert any(d.request is not None for d in decisions)
        assert wait_for(lambda: worker.stats().in_flight, 5.0)
        path.reset()
        assert worker.wait_idle(10.0)
        assert not latched.is_set() and not path.failed
        assert worker.stats().stale >= 1
    finally:
        worker.stop()
        semantic.close()


def test_an_idle_reset_keeps_the_vlm_judgement_in_flight(pipeline, episode):
    """idle_reset_s starts a new episode of the alignment only: a VLM call on an anomaly
    of the episode before it, in flight when the camera paused, still latches its failure
    (a ~/reset drops it, the test above)."""
    frames, joints, onset = episode
    semantic, worker, latched, path = _slow_failure_path(pipeline)
    try:
        decisions = _run(path, frames[:onset + 3], joints[:onset + 3])
        assert any(d.request is not None for d in decisions)
        assert wait_for(lambda: worker.stats().in_flight, 5.0)
        assert path.reset(clear_latch=False) == 1  # the camera paused: an idle reset
        path.step(frames[0], joints[0], START_NS)  # the camera is back
        assert latched.wait(10.0) and path.failed
        assert path.reason.startswith('VLM: ')
    finally:
        worker.stop()
        semantic.close()


class _LatchOnSubmit(VlmWorker):
    """A worker whose verdict thread latches a failure just as the next frame, decided
    before the latch, hands over its request (the race, made to happen every time)."""

    path: DecisionPath | None = None

    def submit(self, request, *args, **kwargs) -> bool:
        if self.path is not None and not self.path.failed:
            self.path.confirm(int(request.stamp_ns), 'VLM: an earlier frame', episode=0)
        return super().submit(request, *args, **kwargs)


def test_no_vlm_call_after_the_failure_latched(pipeline, episode):
    """A request decided before the failure latched, handed over after it: refused, not
    kept past the worker's reset as the pending request (a stray VLM call, 12 s in flight
    after the stop in a test on a loaded machine)."""
    frames, joints, onset = episode
    semantic = build_filter('fixed', fixed_verdict='benign')
    worker = _LatchOnSubmit(semantic, min_consecutive=1, cooldown_s=0.0)
    path = DecisionPath(pipeline, worker=worker)
    worker.path = path
    try:
        decisions = _run(path, frames[:onset + 3], joints[:onset + 3])
        assert sum(d.request is not None for d in decisions) == 1 and path.failed
        assert worker.wait_idle(5.0)
        stats = worker.stats()
        assert (stats.submitted, stats.calls, stats.pending) == (0, 0, False), stats
    finally:
        worker.stop()
        semantic.close()


def test_a_frame_the_pipeline_refuses_raises_and_changes_nothing(pipeline, episode):
    frames, joints, _ = episode
    path = DecisionPath(pipeline)
    with pytest.raises(PipelineError, match='expected a uint8 RGB frame'):
        path.step(frames[0].astype(np.float32), joints[0], START_NS)
    assert not path.failed


def test_confirm_of_an_earlier_episode_is_ignored_and_latches_once(pipeline):
    edges: list[str] = []
    path = DecisionPath(pipeline, on_failure=lambda stamp, reason, _: edges.append(reason))
    earlier = path.episode
    path.reset()
    assert not path.confirm(5, 'late verdict', episode=earlier) and not path.failed
    assert path.confirm(6, 'no usable frame') and not path.confirm(7, 'again')
    assert edges == ['no usable frame'] and path.latch.onset_stamp_ns == 6
    path.reset(clear_latch=True)
    assert not path.failed and isinstance(path.latch, FailureLatch)


def test_the_evidence_says_when_a_frame_had_no_joint_state_and_names_other_rules(
        pipeline, episode):
    frames, _, _ = episode
    path = DecisionPath(pipeline)
    result = path.step(frames[0], None, START_NS).result
    evidence = detector_evidence(pipeline.thresholds_for(None), result)
    assert 'joint: not measured' in evidence and 'visual ' in evidence
    # another rule has one statistic, its share of its own threshold
    other = type(result)(**{**vars(result), 'rule': 'cp_time', 'score': 2.0, 'threshold': 4.0})
    assert 'visual 0.50, going' not in detector_evidence(pipeline.thresholds, other)
    assert ': visual 0.50. The largest: visual.' in detector_evidence(pipeline.thresholds, other)
    assert detector_evidence(pipeline.thresholds,
                             type(result)(**{**vars(result), 'threshold': float('inf')})) == ''
