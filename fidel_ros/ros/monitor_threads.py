"""The monitor's threads besides the executor: the one-slot mailbox between the camera
callback and the scoring thread, and the heartbeat on the steady clock."""

from __future__ import annotations

from dataclasses import dataclass
import threading
import time
from typing import Any, Callable


class Mailbox:
    """One slot holding the newest item; putting over an unread item counts it as dropped."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: Any = None
        self.received = 0
        self.dropped = 0

    def put(self, item: Any) -> None:
        with self._cond:
            self.received += 1
            if self._item is not None:
                self.dropped += 1
            self._item = item
            self._cond.notify()

    def take(self, timeout: float) -> Any:
        """The newest item (removing it), or None after ``timeout`` seconds."""
        with self._cond:
            if self._item is None:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            return item

    def clear(self) -> None:
        """Drop the unread item, if any (counted as dropped)."""
        with self._cond:
            if self._item is not None:
                self.dropped += 1
                self._item = None

    def wake(self) -> None:
        with self._cond:
            self._cond.notify_all()

    @property
    def pending(self) -> Any:
        with self._cond:
            return self._item


@dataclass
class Heartbeat:
    """Calls ``beat`` every ``period_s`` seconds (monotonic clock) on a thread of its own,
    whatever the executor is doing, until stop()."""

    def __init__(self, period_s: float, beat: Callable[[], None]) -> None:
        self._period_s, self._beat = period_s, beat
        self._stopped = threading.Event()
        self._thread = threading.Thread(target=self._run, name='fidel-heartbeat', daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stopped.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=2 * self._period_s + 1.0)

    def _run(self) -> None:
        due = time.monotonic()
        while not self._stopped.is_set():
            try:
                self._beat()
            except Exception:  # noqa: BLE001 - the context is shutting down under us
                if self._stopped.is_set():
                    return
                raise
            due += self._period_s
            self._stopped.wait(max(0.0, due - time.monotonic()))
