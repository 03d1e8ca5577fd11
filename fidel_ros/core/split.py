"""The seeded split of the demonstrations: the memory half Y and the calibration halves A
and B of Z."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from fidel_ros.core.memory import FidelMemoryError


class SplitError(FidelMemoryError):
    """The episodes cannot be split as asked."""


@dataclass(frozen=True)
class Split:
    """Episode names of the memory half Y and the calibration halves A and B of Z."""

    memory: list[str]
    calib_a: list[str]
    calib_b: list[str]

    def to_dict(self) -> dict[str, list[str]]:
        return {'memory': list(self.memory), 'calib_a': list(self.calib_a),
                'calib_b': list(self.calib_b)}


def split_episodes(names: Sequence[str], seed: int) -> Split:
    """Seeded random split: memory gets ceil(N/2), the rest splits into A and B.

    B (which sets the conformal quantile) gets the larger half of the rest. The result
    depends only on the set of names and the seed, not on their order.
    """
    names = [str(n) for n in names]
    if not names:
        raise SplitError('no episodes to split: give at least one demonstration')
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise SplitError(f'episode names must be unique; repeated: {duplicates}')
    order = np.random.default_rng(seed).permutation(len(names))
    shuffled = [sorted(names)[i] for i in order]
    n_memory = math.ceil(len(names) / 2)
    rest = shuffled[n_memory:]
    n_a = len(rest) // 2
    return Split(memory=sorted(shuffled[:n_memory]), calib_a=sorted(rest[:n_a]),
                 calib_b=sorted(rest[n_a:]))
