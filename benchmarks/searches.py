"""The searches the monitor's filter is compared with, by the study only: ``full`` and
``tracked`` (``COMPARISON_SEARCHES``).

- ``full``: the paper's argmin over all T steps. Steps whose lower bound (``lower_bounds``)
  already exceeds the best cost found cannot be the argmin and are skipped (``prune``), so the
  result is that of the exhaustive search while Sinkhorn runs on a few steps only.
- ``tracked``: a temporally consistent alignment by a window ratchet. After
  a reset the first frame is acquired by a full search; each later frame evaluates only the steps
  from ``back_steps`` behind the previous memory_step to ``window`` ahead of it (further when the
  estimated pace is faster, and as many times further as frames were dropped since the last
  scored one), with a penalty for going back. Progress is therefore bounded and mostly forward,
  which keeps the speed invariance of the min over steps while a frame that looks like an
  *earlier* time of the task (an object put back where it started) no longer matches that earlier
  time. Loss of track: when the tracked cost exceeds ``lost_ratio`` times its running level,
  the search is widened to every step ahead of the previous memory_step (the robot may have
  moved faster than the window allows) and the better match is kept. It is never widened
  backwards: a scene that returns to an earlier-looking state is exactly what this strategy
  must report.

All steps of a frame share one epsilon (that of its best step by lower bound), so the min
over steps is fair; the full and tracked searches get the same epsilon whenever they agree
on that step.

``SearchScorer`` is the monitor's Scorer (fidel_ros.core.detection.scoring) with these two
searches beside the filter, which it runs unchanged. The study calibrates and scores
memories with them through ``cross_fit(..., search=s, scorer_type=SearchScorer)`` and
``scorer_for(memory, scorer_type=SearchScorer)`` (benchmarks/scenarios.py --searches);
``bench_search`` times them as `fidel bench` times the filter (the table of
fidel_ros/tools/bench_core.py's former ``__main__``):

    python -m benchmarks.searches [--steps 100 300] [--patches 196] [--features 128]
        [--search tracked full] [--frames 20] [--reference] [--threads 1] [--device cpu]
        [--json FILE]
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
import json
import math
from typing import Any, Sequence

import numpy as np
import torch

from fidel_ros.core.choices import COMPARISON_SEARCHES, DEFAULT_SEARCH, SEARCHES
from fidel_ros.core.detection.scoring import (CameraScore, CameraTransport, FrameFeatures,
                                              FrameScore, place_deviation, Scorer, ScoringError)
from fidel_ros.core.detection.transport import relative_epsilon, sinkhorn
from fidel_ros.core.device import resolve_device
from fidel_ros.runtime.settings import set_threads
from fidel_ros.tools.bench_core import bench_detector, bench_reference_emd, matmul_gflops

# The monitor's search and those the study compares it with.
STUDY_SEARCHES = SEARCHES + COMPARISON_SEARCHES


@dataclass
class _Track:
    t: int
    speed: float = 1.0
    level: float = math.nan
    frames_lost: int = 0
    warm: dict[int, torch.Tensor] = field(default_factory=dict)


@dataclass
class _Search:
    costs: np.ndarray
    objective: np.ndarray
    epsilon: float
    n_iter: int
    warm: dict[int, torch.Tensor]


class SearchScorer(Scorer):
    """The Scorer with the full and tracked searches besides the filter.

    ``prune`` skips the steps whose lower bound cannot win, ``chunk`` at a time (the full
    and tracked searches evaluate many steps a frame); the other options are the Scorer's.
    """

    searches = STUDY_SEARCHES

    def __init__(self, memory: Any, search: str = DEFAULT_SEARCH, *, prune: bool = True,
                 chunk: int = 8, **options: Any) -> None:
        super().__init__(memory, search=search, **options)
        if not chunk > 0:
            raise ScoringError(f'chunk must be positive; got {chunk}')
        self.prune = prune
        self.chunk = int(chunk)
        self._track: _Track | None = None
        # Sinkhorn potentials of the previous frame per step, to warm-start the full search.
        self._full_warm: dict[int, torch.Tensor] = {}

    def reset(self) -> None:
        """Start a new episode: the next frame is acquired by a full search."""
        super().reset()
        self._track = None
        self._full_warm = {}

    def joint_distances(self, joints: np.ndarray | None, steps: np.ndarray) -> np.ndarray:
        """RMS over joints of (q - joint_mean[t]) / joint_std[t] for the given steps; NaN if
        there are no joints or the memory has no joint statistics."""
        if joints is None or self.joint_mean is None or self.joint_std is None:
            return np.full(len(steps), np.nan)
        joints = np.asarray(joints, np.float64).reshape(-1)
        if joints.shape[0] != self.joint_mean.shape[1]:
            raise ScoringError(
                f'got {joints.shape[0]} joint positions; the memory has '
                f'{self.joint_mean.shape[1]}')
        z = (joints[None, :] - self.joint_mean[steps]) / self.joint_std[steps]
        return np.sqrt(np.mean(z * z, axis=1))

    def _score_frame(self, features: FrameFeatures, joints: np.ndarray | None,
                     elapsed: int, elapsed_s: float | None) -> FrameScore:
        if self.search == 'filter':
            return super()._score_frame(features, joints, elapsed, elapsed_s)
        return self._score_searched(features, joints, int(elapsed))

    def _score_searched(self, features: FrameFeatures, joints: np.ndarray | None,
                        elapsed: int) -> FrameScore:
        """The full or tracked search (the min over a set of steps)."""
        camera = self._one_camera()
        query = camera.prepared.query_terms(camera.check_features(self.per_camera(features)[0]))
        joint_dist = self.joint_distances(joints, np.arange(self.steps))
        track = self._track
        if self.search == 'full' or track is None:
            steps = np.arange(self.steps)
            warm = self._full_warm if self.search == 'full' else None
            result = self._evaluate(query, steps, np.ones(self.steps), joint_dist, warm)
            mode = 'full'
        else:
            result, steps, mode = self._tracked(query, track, joint_dist, elapsed)
        memory_step = int(np.nanargmin(result.objective))
        cost_t = self._costs(camera, query, np.array([memory_step]))[0]
        heatmap = cost_t.amin(dim=0).cpu().numpy().astype(np.float32)
        place = place_deviation(cost_t, camera.near)
        score = float(result.costs[memory_step])
        self._update_track(track, memory_step, score, mode, result.warm, elapsed)
        scored = CameraScore(score=score, heatmap=heatmap, step_costs=result.costs, place=place,
                             epsilon=result.epsilon, n_iter=result.n_iter)
        return FrameScore(
            memory_step=memory_step, progress=memory_step / max(self.steps - 1, 1),
            joint_score=self.joint_deviation(joints, memory_step),
            n_steps_evaluated=int(np.isfinite(result.costs).sum()), cameras=(scored,),
            mode=mode)

    def _one_camera(self) -> CameraTransport:
        """The searches compared with the filter run on a memory of one camera."""
        if len(self.cameras) != 1:
            raise ScoringError('the comparison searches score a memory of one camera')
        return self.cameras[0]

    def _tracked(self, query: torch.Tensor, track: _Track, joint_dist: np.ndarray,
                 elapsed: int) -> tuple[_Search, np.ndarray, str]:
        ahead = max(self.window, int(math.ceil(2.0 * track.speed)) + 1) * elapsed
        low = max(0, track.t - self.back_steps)
        high = min(self.steps - 1, track.t + ahead)
        steps = np.arange(low, high + 1)
        penalty = 1.0 + self.back_penalty * np.maximum(track.t - steps, 0)
        result = self._evaluate(query, steps, penalty, joint_dist, track.warm)
        best = float(np.nanmin(result.costs))
        lost = math.isfinite(track.level) and best > self.lost_ratio * track.level
        if not lost:
            return result, steps, 'tracked'
        track.frames_lost += 1
        if high >= self.steps - 1 or (track.frames_lost - 1) % self.reacquire_interval:
            return result, steps, 'lost'
        # Widen forwards only, with the epsilon of the tracked window so costs compare.
        wider = np.arange(low, self.steps)
        penalty = 1.0 + self.back_penalty * np.maximum(track.t - wider, 0)
        widened = self._evaluate(query, wider, penalty, joint_dist, track.warm,
                                 epsilon=result.epsilon)
        if np.nanmin(widened.objective) < np.nanmin(result.objective):
            return widened, wider, 'reacquired'
        return result, steps, 'lost'

    def _update_track(self, track: _Track | None, memory_step: int, score: float, mode: str,
                      warm: dict[int, torch.Tensor], elapsed: int) -> None:
        if self.search == 'full':
            self._full_warm = warm
            return
        if track is None:
            self._track = _Track(t=memory_step, level=score, warm=warm)
            return
        if mode in ('tracked', 'reacquired'):
            step = min(max(memory_step - track.t, 0), 2 * self.window * elapsed) / elapsed
            track.speed = 0.8 * track.speed + 0.2 * step
            track.level = score if mode == 'reacquired' else 0.9 * track.level + 0.1 * score
            track.frames_lost = 0
        track.t = memory_step
        track.warm = warm

    def _evaluate(self, query: torch.Tensor, steps: np.ndarray, penalty: np.ndarray,
                  joint_dist: np.ndarray, warm: dict[int, torch.Tensor] | None,
                  epsilon: float | None = None) -> _Search:
        """Transport costs for ``steps``, skipping those that cannot win when pruning.

        The objective is cost * penalty (+ joint_prior * joint distance); its lower bound is
        the same expression with the cost's lower bound.
        """
        camera = self._one_camera()
        squared, bound_costs = camera.prepared.squared_costs(query, torch.as_tensor(steps),
                                                             out=camera.buffer)
        bounds = bound_costs.cpu().numpy().astype(np.float64)
        prior = np.zeros(len(steps))
        if self.joint_prior > 0 and np.isfinite(joint_dist).all():
            prior = self.joint_prior * joint_dist[steps]
        bound_objective = bounds * penalty + prior
        order = np.argsort(bound_objective, kind='stable')
        if epsilon is None:
            epsilon = self.epsilon
        if epsilon is None:
            epsilon = relative_epsilon(self._from_squared(camera, squared, order[:1])[0].T,
                                       self.epsilon_rel)
        step_costs = np.full(self.steps, np.nan)
        objective = np.full(self.steps, np.nan)
        new_warm: dict[int, torch.Tensor] = {}
        best = math.inf
        n_iter = 0
        for start in range(0, len(order), self.chunk if self.prune else len(order)):
            chunk = order[start:start + (self.chunk if self.prune else len(order))]
            if self.prune:
                chunk = chunk[bound_objective[chunk] < best]
                if len(chunk) == 0:
                    break
            log_v0 = self._warm_start(steps[chunk], warm, epsilon)
            log_u0 = None if log_v0 is None else torch.zeros(
                len(chunk), camera.prepared.patches, device=self.device)
            result = sinkhorn(self._from_squared(camera, squared, chunk), epsilon,
                              max_iter=self.max_iter, tol=self.tol, log_u0=log_u0,
                              log_v0=log_v0)
            n_iter = max(n_iter, result.n_iter)
            values = result.cost.cpu().numpy().astype(np.float64)
            step_costs[steps[chunk]] = values
            objective[steps[chunk]] = values * penalty[chunk] + prior[chunk]
            best = min(best, float(np.nanmin(objective[steps[chunk]])))
            for i, step in enumerate(steps[chunk]):
                new_warm[int(step)] = result.log_v[i] * epsilon
        return _Search(costs=step_costs, objective=objective, epsilon=epsilon, n_iter=n_iter,
                       warm=new_warm)


def bench_search(T: int, P: int, F: int, search: str = 'tracked', n_frames: int = 20,
                 device: str = 'cpu', **scorer_options: Any) -> dict[str, Any]:
    """fidel_ros.tools.bench_core.bench_detector for a search of the study: ``cost_ms`` is
    the cost matrices of all T steps for ``full``, of the tracking window for ``tracked``."""
    def looked_at(scorer: Scorer) -> int:
        if search == 'full':
            return T
        if search == 'filter':
            return 1
        return min(T, scorer.window + scorer.back_steps + 1)

    return bench_detector(T, P, F, n_frames, device, scorer_type=SearchScorer, search=search,
                          looked_at=looked_at, **scorer_options)


def format_table(rows: list[dict[str, Any]]) -> str:
    """A markdown table of benchmark rows."""
    columns = ('T', 'P', 'F', 'search', 'cost_ms', 'sinkhorn_ms', 'total_ms', 'acquisition_ms',
               'steps_evaluated', 'sinkhorn_iterations', 'cost_ms_at_matmul_peak')
    lines = ['| ' + ' | '.join(columns) + ' |', '|' + '---|' * len(columns)]
    for row in rows:
        cells = []
        for column in columns:
            value = row.get(column, '')
            cells.append(f'{value:.1f}' if isinstance(value, float) else str(value))
        lines.append('| ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog='python -m benchmarks.searches',
        description='Per-frame latency of the searches the filter is compared with (cost, '
                    'Sinkhorn, whole scorer) on a random memory, as `fidel bench` times the '
                    'filter; --reference also times the published exact-EMD loop.')
    parser.add_argument('--steps', type=int, nargs='+', default=[100, 300],
                        help='memory steps T')
    parser.add_argument('--patches', type=int, nargs='+', default=[196], help='patches P')
    parser.add_argument('--features', type=int, nargs='+', default=[128],
                        help='feature dims F')
    parser.add_argument('--search', nargs='+', default=list(COMPARISON_SEARCHES),
                        choices=list(STUDY_SEARCHES),
                        help='searches to time (default: %(default)s)')
    parser.add_argument('--frames', type=int, default=20, help='frames timed per setting')
    parser.add_argument('--reference', action='store_true',
                        help='also time the published way (ot.emd2 in a loop over t)')
    parser.add_argument('--threads', type=int, default=1, help='torch threads')
    parser.add_argument('--device', default='cpu', help='cpu, cuda, ... (default: cpu)')
    parser.add_argument('--json', default=None, metavar='FILE', help='write results as JSON')
    args = parser.parse_args(argv)
    set_threads(args.threads)
    device = resolve_device(args.device)
    grid = [(T, P, F) for T in args.steps for P in args.patches for F in args.features]
    rows = [bench_search(T, P, F, search, args.frames, device)
            for T, P, F in grid for search in args.search]
    if args.reference:
        rows += [bench_reference_emd(T, P, F, max(2, args.frames // 10)) for T, P, F in grid]
    print(f'matmul GFLOP/s: {matmul_gflops(device=device):.1f}, '
          f'threads {torch.get_num_threads()}')
    print(format_table(rows))
    if args.json:
        with open(args.json, 'w') as handle:
            json.dump({'results': rows}, handle, indent=1)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
