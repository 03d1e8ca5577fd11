"""VlmWorker: one call at a time, coalescing, consecutive count, cooldown, prompt stop."""

import threading
import time

import numpy as np
import pytest

from fidel_ros.runtime.worker import VlmWorker
from fidel_ros.semantic import FixedBackend, JudgeRequest, SemanticFilter


class GatedBackend(FixedBackend):
    """Answers when the test opens the gate; records how many calls overlap."""

    def __init__(self, verdict='benign'):
        super().__init__(verdict)
        self.gate = threading.Semaphore(0)
        self.started = threading.Semaphore(0)
        self.lock = threading.Lock()
        self.active = 0
        self.max_active = 0
        self.frames = []

    def complete(self, prompt, timeout):
        with self.lock:
            self.active += 1
            self.max_active = max(self.max_active, self.active)
        self.frames.append(int(prompt.images[1][0, 0, 0]))
        self.started.release()
        self.gate.acquire(timeout=10)
        with self.lock:
            self.active -= 1
        return super().complete(prompt, timeout)


def req(i: int) -> JudgeRequest:
    image = np.full((4, 4, 3), i, np.uint8)
    return JudgeRequest('pour the water', image, image, image, frame_index=i)


def wait_for(predicate, timeout=5.0):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, 'condition not reached'
        time.sleep(0.005)


@pytest.fixture
def gated():
    backend = GatedBackend()
    verdicts = []
    worker = VlmWorker(SemanticFilter(backend, timeout=20), cooldown_s=0,
                       on_verdict=lambda r, v: verdicts.append((r.frame_index, v.verdict)))
    yield backend, worker, verdicts
    worker.stop()
    backend.close()


def test_never_two_calls_at_once_and_coalesces_to_the_newest(gated):
    backend, worker, verdicts = gated
    assert worker.submit(req(0))
    assert backend.started.acquire(timeout=5)
    for i in range(1, 6):  # arrive while call 0 is in flight: only 5 is kept
        t0 = time.monotonic()
        assert worker.submit(req(i))
        # submit() never blocks (one that did would wait for the gated call, up to 10 s)
        assert time.monotonic() - t0 < 5.0
    assert worker.stats().in_flight and worker.stats().pending
    backend.gate.release()
    assert backend.started.acquire(timeout=5)
    backend.gate.release()
    assert worker.wait_idle(5)
    wait_for(lambda: len(verdicts) == 2)
    assert backend.frames == [0, 5]
    assert verdicts == [(0, 'benign'), (5, 'benign')]
    assert backend.max_active == 1
    s = worker.stats()
    assert (s.submitted, s.coalesced, s.calls, s.errors, s.benign) == (6, 4, 2, 0, 2)
    assert s.last_latency_s > 0


def test_cooldown_follows_the_given_clock():
    # the node passes its clock (ROS time, e.g. /clock from a paused simulator)
    now = [100.0]
    calls = []
    worker = VlmWorker(SemanticFilter(FixedBackend('benign')), cooldown_s=5.0,
                       on_verdict=lambda r, v: calls.append(r.frame_index),
                       clock=lambda: now[0])
    try:
        worker.submit(req(0))
        wait_for(lambda: len(calls) == 1)
        worker.submit(req(1))
        time.sleep(0.5)  # wall time passes, the clock does not: still cooling down
        assert calls == [0]
        now[0] += 5.0
        wait_for(lambda: calls == [0, 1])
    finally:
        worker.stop()


def test_cooldown_delays_the_next_call():
    backend = FixedBackend('failure')
    calls = []
    worker = VlmWorker(SemanticFilter(backend), cooldown_s=0.5,
                       on_verdict=lambda r, v: calls.append((r.frame_index, time.monotonic())))
    try:
        worker.submit(req(0))
        wait_for(lambda: len(calls) == 1)
        for i in range(1, 20):  # a lasting anomaly during the cooldown
            worker.submit(req(i))
        wait_for(lambda: len(calls) == 2)
        assert calls[1][0] == 19
        assert calls[1][1] - calls[0][1] >= 0.5
        time.sleep(0.1)
        s = worker.stats()
        assert (s.calls, s.coalesced, s.failures) == (2, 18, 2)
    finally:
        worker.stop()


def test_min_consecutive_waits_and_nominal_frames_restart_the_count():
    backend = FixedBackend('benign')
    seen = []
    worker = VlmWorker(SemanticFilter(backend), min_consecutive=3, cooldown_s=0,
                       on_verdict=lambda r, v: seen.append(r.frame_index))
    try:
        assert not worker.submit(req(0))
        assert not worker.submit(req(1))
        worker.notify_nominal()
        assert not worker.submit(req(2))
        assert not worker.submit(req(3))
        time.sleep(0.1)
        assert seen == [] and worker.stats().calls == 0
        assert worker.submit(req(4))
        wait_for(lambda: seen == [4])
        assert worker.stats().waiting == 4
    finally:
        worker.stop()


def test_stop_is_prompt_with_a_5_s_call_in_flight():
    backend = FixedBackend('failure', delay_s=5.0)
    verdicts = []
    worker = VlmWorker(SemanticFilter(backend, timeout=30), cooldown_s=0,
                       on_verdict=lambda r, v: verdicts.append(v))
    worker.submit(req(0))
    wait_for(lambda: worker.stats().in_flight)
    t0 = time.monotonic()
    finished = worker.stop(timeout=4.0)
    # at once: neither the 5 s call nor stop's own 4 s timeout is waited for
    assert time.monotonic() - t0 < 2.0
    assert finished is False
    assert not worker.submit(req(1))
    backend.close()  # the abandoned call ends now; its verdict must not be delivered
    wait_for(lambda: worker.stats().calls == 1)
    time.sleep(0.05)
    assert verdicts == []


def test_stop_when_idle_ends_the_thread():
    worker = VlmWorker(SemanticFilter(FixedBackend()), cooldown_s=0)
    assert worker.stop(timeout=1.0) is True


def test_reset_drops_the_in_flight_verdict_of_the_old_episode(gated):
    backend, worker, verdicts = gated
    worker.submit(req(0))
    assert backend.started.acquire(timeout=5)
    worker.submit(req(1))
    worker.reset()  # new episode: 0 is in flight, 1 pending: neither may be reported
    backend.gate.release()
    wait_for(lambda: worker.stats().stale == 1)
    worker.submit(req(2))
    assert backend.started.acquire(timeout=5)
    backend.gate.release()
    wait_for(lambda: len(verdicts) == 1)
    assert verdicts == [(2, 'benign')]
    assert backend.frames == [0, 2]


def test_bad_request_content_applies_the_policy_and_the_worker_goes_on():
    verdicts = []
    worker = VlmWorker(SemanticFilter(FixedBackend('benign')), cooldown_s=0,
                       on_verdict=lambda r, v: verdicts.append(v))
    try:
        worker.submit(JudgeRequest('pour', None, np.zeros((4, 4), np.uint8)))
        wait_for(lambda: len(verdicts) == 1)
        assert (verdicts[0].verdict, verdicts[0].ok) == ('failure', False)
        assert 'invalid request' in verdicts[0].error
        worker.submit(req(3))
        wait_for(lambda: len(verdicts) == 2)
        assert (verdicts[1].verdict, verdicts[1].ok) == ('benign', True)
    finally:
        worker.stop()


def test_a_clock_that_goes_back_does_not_stretch_the_cooldown():
    """The node's clock (sim time) going back after a call, by a simulator reset, leaves
    at most cooldown_s before the next call: the anomaly is still judged."""
    now = [1000.0]
    calls = []
    worker = VlmWorker(SemanticFilter(FixedBackend('benign')), cooldown_s=5.0,
                       on_verdict=lambda r, v: calls.append(r.frame_index),
                       clock=lambda: now[0])
    try:
        worker.submit(req(0))
        wait_for(lambda: len(calls) == 1)
        now[0] = 10.0  # the clock went back 990 s
        worker.submit(req(1))
        time.sleep(0.3)
        assert calls == [0]  # the cooldown still holds, from the jump
        now[0] = 15.0
        wait_for(lambda: calls == [0, 1])
    finally:
        worker.stop()


def test_stamps_that_go_back_do_not_stretch_the_synchronous_cooldown():
    """Replay's worker runs the cooldown on the stamps: a recording whose stamps go back
    (a new time base) leaves at most cooldown_s before the next call, as live."""
    calls = []
    worker = VlmWorker(SemanticFilter(FixedBackend('benign')), cooldown_s=5.0,
                       on_verdict=lambda r, v: calls.append(r.frame_index), threaded=False)

    def at(i: int, stamp_s: float) -> JudgeRequest:
        request = req(i)
        request.stamp_ns = int(stamp_s * 1e9)
        return request

    assert worker.submit(at(0, 1000.0))
    assert not worker.submit(at(1, 10.0))  # back 990 s: the cooldown holds from there
    assert worker.submit(at(2, 15.0))
    assert calls == [0, 2]
