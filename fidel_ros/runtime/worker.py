"""VlmWorker: the VLM gate, and the calls it lets through, one at a time.

Threaded (the node), it asks the semantic filter off the scoring path; synchronous
(replay), it asks within submit(). The gate is the same code in both.
"""

from __future__ import annotations

from dataclasses import dataclass
import logging
import threading
import time
from typing import Callable

from fidel_ros.runtime.settings import check_setting
from fidel_ros.semantic.backend import Verdict
from fidel_ros.semantic.filter import SemanticFilter
from fidel_ros.semantic.prompt import JudgeRequest

VerdictCallback = Callable[[JudgeRequest, Verdict], None]

_log = logging.getLogger(__name__)


@dataclass
class WorkerStats:
    """Counters of a VlmWorker (a snapshot)."""

    submitted: int = 0     # anomalous frames handed to submit()
    waiting: int = 0       # of those, not yet N in a row (min_consecutive)
    coalesced: int = 0     # pending requests replaced by a newer one before being asked
    calls: int = 0         # VLM calls finished
    errors: int = 0        # of those, with the failure policy applied (Verdict.ok False)
    failures: int = 0      # verdicts 'failure'
    benign: int = 0        # verdicts 'benign'
    stale: int = 0         # verdicts dropped because reset() came during the call
    abandoned: int = 0     # calls past their deadline: the on_error policy was applied
    late: int = 0          # answers that came after their deadline (discarded)
    last_latency_s: float = float('nan')
    in_flight: bool = False
    pending: bool = False


class VlmWorker:
    """Judges the newest anomalous frame; with a thread (default), submit() never blocks.

    With min_consecutive=N a request is only taken once N anomalous frames came in a row
    (notify_nominal() restarts the count); after each call a cooldown of cooldown_s
    passes before the next. Threaded: at most one call is in flight; requests that arrive
    meanwhile (or during the cooldown) replace the pending one, so only the newest is
    asked; the cooldown runs on ``clock`` (seconds; the node passes its clock, sim time
    included); on_verdict(request, verdict) runs on the worker thread, never after stop()
    has returned. Synchronous (threaded=False): submit() asks at once when the gate is
    open and calls on_verdict before it returns; the cooldown runs on the requests' stamps
    (stream time), and a request during the cooldown is not asked.
    """

    def __init__(self, semantic_filter: SemanticFilter, min_consecutive: int = 1,
                 cooldown_s: float = 5.0, on_verdict: VerdictCallback | None = None,
                 name: str = 'vlm-worker', clock: Callable[[], float] | None = None,
                 threaded: bool = True) -> None:
        min_consecutive = int(check_setting('vlm.min_consecutive', min_consecutive))
        cooldown_s = float(check_setting('vlm.cooldown', cooldown_s))
        self.filter = semantic_filter
        self.min_consecutive = int(min_consecutive)
        self.cooldown_s = float(cooldown_s)
        self.on_verdict = on_verdict
        self.last_verdict: Verdict | None = None
        self._stats = WorkerStats()
        self._cond = threading.Condition()
        self._callback_lock = threading.Lock()
        self._pending: JudgeRequest | None = None
        self._consecutive = 0
        self._ready_at = 0.0
        self._clock = clock or time.monotonic
        # another clock may run faster than the wall: re-check it at least every 0.1 s
        self._max_wait = None if clock is None else 0.1
        self._generation = 0
        self._stopped = threading.Event()
        self._thread: threading.Thread | None = None
        if threaded:
            self._thread = threading.Thread(target=self._run, name=name, daemon=True)
            self._thread.start()

    def submit(self, request: JudgeRequest,
               wanted: Callable[[], bool] | None = None) -> bool:
        """Hand over an anomalous frame; True if it is now the pending request.

        ``wanted`` (optional) is asked under the lock that ``reset()`` takes: a request whose
        reason went away after the caller decided to send it (the failure latched, a new
        episode began, each followed by ``reset()``) is refused instead of outliving that
        reset as the pending request.
        """
        with self._cond:
            if self._stopped.is_set() or (wanted is not None and not wanted()):
                return False
            self._stats.submitted += 1
            self._consecutive += 1
            if self._consecutive < self.min_consecutive:
                self._stats.waiting += 1
                return False
            if self._thread is not None:
                if self._pending is not None:
                    self._stats.coalesced += 1
                self._pending = request
                self._cond.notify()
                return True
            now = (request.stamp_ns or 0) * 1e-9
            self._ready_at = min(self._ready_at, now + self.cooldown_s)  # stamps went back
            if now < self._ready_at:
                self._stats.coalesced += 1  # a later frame is asked once the cooldown ends
                return False
            self._stats.in_flight = True
            generation = self._generation
        self._call(request, generation, lambda: now)
        return True

    def notify_nominal(self) -> None:
        """A nominal frame: restart the count of consecutive anomalous frames."""
        with self._cond:
            self._consecutive = 0

    def reset(self) -> None:
        """New episode: forget pending work, counts and cooldown; drop the in-flight verdict."""
        with self._cond:
            self._pending = None
            self._consecutive = 0
            self._ready_at = 0.0
            self._generation += 1
            self.last_verdict = None

    def stats(self) -> WorkerStats:
        with self._cond:
            snapshot = WorkerStats(**vars(self._stats))
            snapshot.pending = self._pending is not None
        snapshot.abandoned = int(getattr(self.filter, 'abandoned', 0))
        snapshot.late = int(getattr(self.filter, 'late', 0))
        return snapshot

    @property
    def busy(self) -> bool:
        """A call is in flight or a request is pending."""
        with self._cond:
            return self._stats.in_flight or self._pending is not None

    def wait_idle(self, timeout: float) -> bool:
        """Block until nothing is pending or in flight (cooldown aside); False on timeout."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._stats.in_flight or self._pending is not None:
                left = deadline - time.monotonic()
                if left <= 0 or self._stopped.is_set():
                    return False
                self._cond.wait(left)
            return True

    def stop(self, timeout: float = 1.0) -> bool:
        """Stop taking requests; returns at once if a call is in flight (it is abandoned).

        True if the thread has ended, False if an abandoned call still runs (its verdict is
        dropped). The filter is not closed: its owner calls filter.close().
        """
        deadline = time.monotonic() + timeout
        with self._cond:
            self._stopped.set()
            self._pending = None
            in_flight = self._stats.in_flight
            self._cond.notify_all()
        # Wait for a callback that is running right now; never for a VLM call.
        if self._callback_lock.acquire(timeout=max(deadline - time.monotonic(), 0.0)):
            self._callback_lock.release()
        if self._thread is None:
            return True
        if not in_flight:
            self._thread.join(max(deadline - time.monotonic(), 0.0))
        return not self._thread.is_alive()

    def _take(self) -> tuple[JudgeRequest, int] | None:
        with self._cond:
            while not self._stopped.is_set():
                now = self._clock()
                # a clock that went back (sim time, a simulator reset) cannot stretch it
                self._ready_at = min(self._ready_at, now + self.cooldown_s)
                wait = self._ready_at - now
                if self._pending is not None and wait <= 0:
                    request, self._pending = self._pending, None
                    self._stats.in_flight = True
                    return request, self._generation
                if self._pending is not None and self._max_wait is not None:
                    wait = min(wait, self._max_wait)
                self._cond.wait(wait if self._pending is not None else None)
            return None

    def _run(self) -> None:
        while not self._stopped.is_set():
            taken = self._take()
            if taken is None:
                return
            self._call(*taken, self._clock)

    def _call(self, request: JudgeRequest, generation: int, clock: Callable[[], float]
              ) -> None:
        """Ask the filter, count the answer, start the cooldown, hand the verdict on."""
        try:
            verdict = self.filter.judge(request)
        except Exception as exc:  # bad request content: apply the policy, keep running
            verdict = Verdict(self.filter.on_error, f'invalid request: {exc}',
                              self.filter.name, ok=False, error=f'invalid request: {exc}')
        with self._cond:
            s = self._stats
            s.in_flight = False
            s.calls += 1
            s.errors += not verdict.ok
            s.failures += verdict.verdict == 'failure'
            s.benign += verdict.verdict == 'benign'
            s.last_latency_s = verdict.latency_s
            stale = generation != self._generation
            s.stale += stale
            if not stale:
                self.last_verdict = verdict
                self._ready_at = clock() + self.cooldown_s
            self._cond.notify_all()
        if stale:
            return
        with self._callback_lock:
            if self._stopped.is_set():
                return
            if self.on_verdict is not None:
                try:
                    self.on_verdict(request, verdict)
                except Exception:
                    _log.exception('VLM verdict callback failed')
