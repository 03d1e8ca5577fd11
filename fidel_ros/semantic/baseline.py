"""The paper's VLM-only baseline: the last frames and the task prompt, no detector."""

from __future__ import annotations

from collections import deque

import numpy as np

from .backend import Verdict
from .filter import SemanticFilter
from .prompt import build_baseline_prompt, check_rgb


class VlmOnlyBaseline:
    """Asks the VLM about the last `n_frames` frames (every `frame_stride`-th) of an episode.

    push() one frame at a time; every `query_every` frames, once the window is full, it
    asks and returns the Verdict (None otherwise). Calls are synchronous: this is an
    offline comparison for `fidel replay`, not a monitor.
    """

    def __init__(self, semantic_filter: SemanticFilter, task: str, n_frames: int = 5,
                 frame_stride: int = 1, query_every: int = 1) -> None:
        for what, value in (('n_frames', n_frames), ('frame_stride', frame_stride),
                            ('query_every', query_every)):
            if int(value) < 1:
                raise ValueError(f'VLM-only baseline: {what} must be >= 1, got {value}')
        self.filter = semantic_filter
        self.task = task
        self.n_frames = int(n_frames)
        self.frame_stride = int(frame_stride)
        self.query_every = int(query_every)
        self._window = (self.n_frames - 1) * self.frame_stride + 1
        self._history: deque[np.ndarray] = deque(maxlen=self._window)
        self._count = 0

    def reset(self) -> None:
        self._history.clear()
        self._count = 0

    def window(self) -> list[np.ndarray]:
        """The frames the next query shows, oldest first."""
        frames = list(self._history)
        return frames[::-1][::self.frame_stride][::-1]

    def push(self, rgb: np.ndarray) -> Verdict | None:
        """Add the newest frame; return the Verdict when this frame triggers a query."""
        self._history.append(check_rgb(rgb, 'frame').copy())
        self._count += 1
        full = len(self._history) == self._window
        if not full or (self._count - self._window) % self.query_every:
            return None
        return self.filter.ask(build_baseline_prompt(self.task, self.window()))
