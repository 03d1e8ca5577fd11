"""Per-frame anomaly scores against a memory of demonstrations (docs/method.md, steps 5-8).

For a query frame's patch features q (P, F): the ground cost C_t to every memory step t, the
entropic transport cost W_t, the score D_A = W_{memory_step} and the heatmap
H[p*] = min_p C_{memory_step}[p, p*]. The monitor's ``filter`` chooses memory_step: a
forward filter over (memory step, speed) (``fidel_ros.core.detection.phase.PhaseFilter``)
driven by the joint states (or, without joints, by a softmin of the cheap visual lower
bound over a beam of likely steps); the frame is scored by transport at the filter's most
likely step only. Elapsed time comes from the frame stamps, so dropped frames and another
camera rate are the same model. The ``full`` and ``tracked`` searches it is compared with
(``COMPARISON_SEARCHES``) are the study's, in benchmarks/searches.py.

Epsilon: unless an absolute ``epsilon`` is given, each frame uses ``epsilon_rel`` times the
median nearest-neighbour cost of its step (``relative_epsilon``), so the choice follows the
cost scale of the features without tuning.
"""

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
import math
from typing import Any

import numpy as np
import torch

from fidel_ros.errors import CoreError
from fidel_ros.core.cameras import DEFAULT_CAMERA
from fidel_ros.core.choices import DEFAULT_SEARCH, SEARCHES
from fidel_ros.core.detection.phase import FilterSettings, joint_log_likelihood, PhaseFilter
from fidel_ros.core.detection.transport import PreparedMemory, relative_epsilon, sinkhorn

# Scorer settings stored in the memory at build time and used live (the thresholds were
# calibrated on scores computed with them). window .. joint_prior are the comparison
# searches' (benchmarks/searches.py): checked and stored here all the same, so a memory's
# settings read back as they were written.
STORED_SETTINGS = ('epsilon_rel', 'max_iter', 'tol', 'window', 'back_steps', 'back_penalty',
                   'lost_ratio', 'reacquire_interval', 'joint_prior', 'joint_window',
                   'joint_reduce')
# How the joint deviation reduces its per-joint deviations (Scorer.joint_deviation): the
# largest (memories built since 2026-12-25) or their RMS (the memories before, which store
# no joint_reduce and were calibrated on it).
JOINT_REDUCTIONS = ('max', 'rms')
LEGACY_JOINT_REDUCE = 'rms'
# Half-width of the phase window of the joint deviation, as a fraction of the memory steps.
JOINT_WINDOW_REL = 0.12
# Share of the patches whose local costs make the place deviation, and how far (in
# patches) from its own place a query patch looks for its match.
PLACE_PATCHES_REL = 0.05
PLACE_RADIUS = 2
# Longest gap between two scored frames that the filter treats as elapsed time; a longer
# one (a stalled camera, stamps from another clock) counts as this much.
MAX_ELAPSED_S = 10.0


class ScoringError(CoreError, ValueError):
    """The scorer was configured wrongly or given features or joints that do not fit."""


@dataclass
class CameraScore:
    """One camera's frame scored by transport at the aligned step: D_A (``score``), the
    heatmap (P,), the place deviation, the step costs (NaN for steps not evaluated), epsilon
    and the Sinkhorn iterations."""

    score: float
    heatmap: np.ndarray
    step_costs: np.ndarray
    place: float = math.nan       # place deviation: the largest local patch costs
    epsilon: float = math.nan
    n_iter: int = 0


@dataclass
class FrameScore:
    """The score of one frame set: the aligned step and what the robot has once (the joint
    deviation, the filter's belief, the steps gone back), and each camera's transport score
    (``cameras``, in the memory's camera order). ``score``, ``heatmap``, ``place``,
    ``step_costs``, ``epsilon`` and ``n_iter`` are the first camera's (the only one, for a
    memory of one camera)."""

    memory_step: int
    progress: float
    joint_score: float
    n_steps_evaluated: int
    cameras: tuple[CameraScore, ...]
    mode: str = 'full'
    spread: float = math.nan      # filter: posterior std of the step (steps)
    surprise: float = math.nan    # filter: -log predictive likelihood of the frame
    speed: float = math.nan       # filter: posterior mean speed (x the demos' pace)
    regress: float = 0.0          # steps behind the furthest step of the episode so far

    @property
    def score(self) -> float:
        return self.cameras[0].score

    @property
    def heatmap(self) -> np.ndarray:
        return self.cameras[0].heatmap

    @property
    def place(self) -> float:
        return self.cameras[0].place

    @property
    def step_costs(self) -> np.ndarray:
        return self.cameras[0].step_costs

    @property
    def epsilon(self) -> float:
        return self.cameras[0].epsilon

    @property
    def n_iter(self) -> int:
        return self.cameras[0].n_iter


# One frame set's patch features as the scorer takes them: one camera's (P, F), or one
# (P, F) per camera (a sequence in the memory's camera order, a (C, P, F) tensor, or a
# mapping by camera name). An episode's: the same with (N, P, F) per camera.
FrameFeatures = torch.Tensor | np.ndarray | Sequence[torch.Tensor | np.ndarray] \
    | Mapping[str, torch.Tensor | np.ndarray]


@dataclass
class _Evaluation:
    """Transport at one step: the step costs (NaN elsewhere), epsilon, the Sinkhorn
    iterations and the potentials for the next frame's warm start."""

    costs: np.ndarray
    epsilon: float
    n_iter: int
    warm: dict[int, torch.Tensor]


def _as_tensor(value: Any, name: str) -> torch.Tensor:
    if isinstance(value, np.ndarray):
        value = torch.from_numpy(value)
    if not isinstance(value, torch.Tensor):
        raise ScoringError(f'{name} must be a torch.Tensor or numpy array; got {type(value)}')
    return value


class CameraTransport:
    """One camera's side of scoring (docs/method.md, steps 5-8 and 14): its memory statistics
    prepared for transport, the squared-cost buffer, its place neighbourhoods, and the
    episode's warm start and nominal visual level (``reset`` forgets them)."""

    def __init__(self, view: Any, device: torch.device) -> None:
        self.name = str(getattr(view, 'name', '') or DEFAULT_CAMERA)
        mean = _as_tensor(getattr(view, 'mean', None), 'memory.mean')
        std = _as_tensor(getattr(view, 'std', None), 'memory.std')
        self.prepared = PreparedMemory.from_stats(mean, std, device=device)
        patches = self.prepared.patches
        # Squared costs of the steps a frame looks at, reused from frame to frame.
        self.buffer = torch.empty(self.prepared.steps * patches ** 2, device=device)
        # (P, P*) True where memory patch p is within PLACE_RADIUS patches of query patch p*.
        self.near = place_neighbours(_grid(view, patches), PLACE_RADIUS).to(device)
        self.warm: dict[int, torch.Tensor] = {}
        self.visual_level = math.nan

    def reset(self) -> None:
        self.warm = {}
        self.visual_level = math.nan

    def check_features(self, features: torch.Tensor | np.ndarray) -> torch.Tensor:
        features = _as_tensor(features, 'features')
        expected = (self.prepared.patches, self.prepared.feature_dim)
        if tuple(features.shape) != expected:
            raise ScoringError(
                f'features{self._of()} must be {expected} (patches, feature dim) like the '
                f'memory; got {tuple(features.shape)}: use the encoder that built the memory')
        return features

    def _of(self) -> str:
        return '' if self.name == DEFAULT_CAMERA else f' of camera {self.name!r}'


class Scorer:
    """Scores frame sets against a memory; stateful per episode (call ``reset`` between).

    ``memory`` is any object with ``cameras`` (each with ``mean`` and ``std`` (T, P, F), a
    ``name`` and a ``metadata`` grid: ``fidel_ros.core.memory.memory.Memory``) or, for one
    camera, with ``mean`` and ``std`` itself; optionally ``joint_mean`` and ``joint_std``
    (T, J). One phase filter follows the robot; each camera is scored by transport at the
    filter's step (``CameraTransport``). ``searches`` are the searches it runs (a subclass
    runs more, on one camera: benchmarks/searches.py).
    """

    searches: tuple[str, ...] = SEARCHES

    def __init__(self, memory: Any, search: str = DEFAULT_SEARCH, epsilon: float | None = None,
                 epsilon_rel: float = 0.25, max_iter: int = 30, tol: float = 1e-2,
                 window: int = 6, back_steps: int = 1, back_penalty: float = 0.05,
                 lost_ratio: float = 1.5, reacquire_interval: int = 5,
                 joint_prior: float = 0.0, joint_window: int | None = None,
                 joint_reduce: str = JOINT_REDUCTIONS[0], warm_start: bool = True,
                 filter_settings: FilterSettings | None = None,
                 device: str | torch.device = 'cpu') -> None:
        if search not in self.searches:
            raise ScoringError(f'search must be one of {self.searches}; got {search!r}')
        if epsilon is not None and not epsilon > 0:
            raise ScoringError(f'epsilon must be positive (or None for relative); got {epsilon}')
        for name, value in (('epsilon_rel', epsilon_rel), ('max_iter', max_iter),
                            ('window', window), ('lost_ratio', lost_ratio),
                            ('reacquire_interval', reacquire_interval)):
            if not value > 0:
                raise ScoringError(f'{name} must be positive; got {value}')
        if tol < 0 or back_steps < 0 or back_penalty < 0 or joint_prior < 0:
            raise ScoringError('tol, back_steps, back_penalty and joint_prior must not be '
                               'negative')
        self.device = torch.device(device)
        views = list(getattr(memory, 'cameras', None) or [memory])
        self.cameras = [CameraTransport(view, self.device) for view in views]
        self.steps = self.cameras[0].prepared.steps
        if any(c.prepared.steps != self.steps for c in self.cameras):
            raise ScoringError(f'the cameras of the memory have '
                               f'{[c.prepared.steps for c in self.cameras]} steps; one '
                               'memory has one number of steps')
        self.joint_mean, self.joint_std = self._joint_stats(memory)
        self.search = search
        self.epsilon = epsilon
        self.epsilon_rel = epsilon_rel
        self.max_iter = int(max_iter)
        self.tol = tol
        self.window = int(window)
        self.back_steps = int(back_steps)
        self.back_penalty = back_penalty
        self.lost_ratio = lost_ratio
        self.reacquire_interval = int(reacquire_interval)
        self.joint_prior = joint_prior
        if joint_window is None:
            joint_window = default_joint_window(self.steps)
        if isinstance(joint_window, bool) or not isinstance(joint_window, (int, np.integer)) \
                or joint_window < 0:
            raise ScoringError(f'joint_window must be a whole number of steps >= 0; got '
                               f'{joint_window!r}')
        self.joint_window = int(joint_window)
        if joint_reduce not in JOINT_REDUCTIONS:
            raise ScoringError(f'joint_reduce must be one of {", ".join(JOINT_REDUCTIONS)}; '
                               f'got {joint_reduce!r}')
        self.joint_reduce = joint_reduce
        self.warm_start = warm_start
        self.filter_settings = filter_settings or FilterSettings()
        self.steps_per_s, self.frame_rate_hz = _pace(memory, self.steps)
        self.phase = PhaseFilter(self.steps, self.steps_per_s, self.filter_settings)
        self._furthest = 0

    def _joint_stats(self, memory: Any) -> tuple[np.ndarray | None, np.ndarray | None]:
        joint_mean = getattr(memory, 'joint_mean', None)
        joint_std = getattr(memory, 'joint_std', None)
        if joint_mean is None or joint_std is None:
            return None, None
        joint_mean = np.asarray(_as_tensor(joint_mean, 'memory.joint_mean').cpu(), np.float64)
        joint_std = np.asarray(_as_tensor(joint_std, 'memory.joint_std').cpu(), np.float64)
        if joint_mean.shape != joint_std.shape or joint_mean.shape[:1] != (self.steps,):
            raise ScoringError(
                f'memory joint_mean and joint_std must be ({self.steps}, J); got '
                f'{joint_mean.shape} and {joint_std.shape}')
        return joint_mean, np.maximum(joint_std, 1e-6)

    def settings(self) -> dict[str, Any]:
        """The settings the scores depend on, for the memory file (see ``scorer_for``)."""
        return {'search': self.search, 'scorer': {n: getattr(self, n) for n in STORED_SETTINGS},
                'filter': self.filter_settings.to_dict()}

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cameras)

    def reset(self) -> None:
        """Start a new episode: the filter starts again from the first step."""
        self.phase.reset()
        for camera in self.cameras:
            camera.reset()
        self._furthest = 0

    def per_camera(self, features: FrameFeatures, what: str = 'features'
                   ) -> list[torch.Tensor]:
        """``features`` (FrameFeatures) as one tensor per camera, in the memory's order."""
        names = self.camera_names
        if isinstance(features, Mapping):
            if set(features) != set(names):
                raise ScoringError(f'got {what} of the cameras {sorted(features)}; the memory '
                                   f'has {", ".join(names)}')
            return [_as_tensor(features[name], what) for name in names]
        if isinstance(features, (torch.Tensor, np.ndarray)):
            tensor = _as_tensor(features, what)
            if len(names) == 1:
                return [tensor]
            if tensor.ndim == 0 or tensor.shape[0] != len(names):
                raise ScoringError(f'got one tensor of {what} {tuple(tensor.shape)} for the '
                                   f'{len(names)} cameras {", ".join(names)}; give one per '
                                   'camera')
            return list(tensor)
        items = [_as_tensor(item, what) for item in features]
        if len(items) != len(names):
            raise ScoringError(f'got {what} of {len(items)} cameras; the memory has '
                               f'{len(names)} ({", ".join(names)})')
        return items

    def score_episode(self, features: FrameFeatures, joints: np.ndarray | None = None,
                      stamps_ns: np.ndarray | None = None) -> list[FrameScore]:
        """Score every frame set of one episode in order, after a reset: (N, P, F) per camera
        (one tensor for one camera); the elapsed time between frames comes from
        ``stamps_ns`` (N,) when given, as live."""
        cameras = self.per_camera(features, 'episode features')
        if any(f.ndim != 3 for f in cameras) or len({len(f) for f in cameras}) != 1:
            raise ScoringError(f'episode features must be (N, P, F), as many frames for each '
                               f'camera; got {[tuple(f.shape) for f in cameras]}')
        n = len(cameras[0])
        if joints is not None and len(joints) != n:
            raise ScoringError(
                f'got {len(joints)} joint states for {n} frames; give one per frame')
        if stamps_ns is not None and len(stamps_ns) != n:
            raise ScoringError(
                f'got {len(stamps_ns)} stamps for {n} frames; give one per frame')
        self.reset()
        out = []
        for i in range(n):
            elapsed_s = None
            if stamps_ns is not None and i > 0:
                elapsed_s = (int(stamps_ns[i]) - int(stamps_ns[i - 1])) * 1e-9
            frame = cameras[0][i] if len(cameras) == 1 else [f[i] for f in cameras]
            out.append(self.score(frame, None if joints is None else joints[i],
                                  elapsed_s=elapsed_s))
        return out

    def joint_deviation(self, joints: np.ndarray | None, step: int) -> float:
        """How far the joint state is from where the demonstrations' joints go near phase
        ``step``: per joint, the smallest |q - joint_mean| / joint_std over the steps within
        ``joint_window`` of it, then the largest over joints (``joint_reduce`` 'max'; 'rms':
        their RMS; NaN without joints).

        Each joint is judged along its own path, not at the exact phase: a policy slower
        or faster than the demonstrations shifts when a joint reaches a point (the gripper
        closes earlier or later along the arm's motion) without leaving the path, while a
        gripper that closes on nothing or an arm sent elsewhere leaves it at every phase.
        Each joint is also its own test: the RMS let many joints each a little off (an arm
        at another pace holding the object a few millimetres lower) outweigh one joint far
        off (docs/method.md, step 10: "The farthest joint, not the RMS").
        """
        if joints is None or self.joint_mean is None:
            return math.nan
        z = self.joint_deviations(joints, step)
        if self.joint_reduce == 'max':
            return float(z.max())
        return float(np.sqrt(np.mean(z ** 2)))

    def joint_deviations(self, joints: np.ndarray, step: int) -> np.ndarray:
        """Each joint's deviation of joint_deviation, (J,): its smallest |q - joint_mean| /
        joint_std over the steps within ``joint_window`` of ``step``."""
        if self.joint_mean is None or self.joint_std is None:
            raise ScoringError('the memory has no joint statistics')
        self._check_joints(joints)
        low = max(0, step - self.joint_window)
        high = min(self.steps, step + self.joint_window + 1)
        q = np.asarray(joints, np.float64).reshape(-1)
        z = np.abs(q[None, :] - self.joint_mean[low:high]) / self.joint_std[low:high]
        return z.min(axis=0)

    def score(self, features: FrameFeatures, joints: np.ndarray | None = None,
              elapsed: int = 1, elapsed_s: float | None = None) -> FrameScore:
        """Score one frame set's patch features (P, F per camera, FrameFeatures), with its
        joint positions if known.

        ``elapsed`` is the number of camera frames since the previously scored one (more than
        1 when frames were dropped). ``elapsed_s``, the stamp difference in seconds, is what
        the filter uses when given and plausible (else ``elapsed`` frames at the
        demonstrations' frame rate).
        """
        if not isinstance(elapsed, (int, np.integer)) or elapsed < 1:
            raise ScoringError(f'elapsed must be a whole number of frames >= 1; got {elapsed!r}')
        frame = self._score_frame(features, joints, elapsed, elapsed_s)
        frame.regress = float(max(self._furthest - frame.memory_step, 0))
        self._furthest = max(self._furthest, frame.memory_step)
        return frame

    def _score_frame(self, features: FrameFeatures, joints: np.ndarray | None,
                     elapsed: int, elapsed_s: float | None) -> FrameScore:
        """One frame, aligned by the filter (a subclass aligns by other searches)."""
        return self._score_filtered(features, joints, self._elapsed_seconds(elapsed, elapsed_s))

    def _elapsed_seconds(self, elapsed: int, elapsed_s: float | None) -> float:
        if elapsed_s is not None and math.isfinite(elapsed_s) and elapsed_s > 0:
            return min(float(elapsed_s), MAX_ELAPSED_S)
        return min(elapsed / self.frame_rate_hz, MAX_ELAPSED_S)

    def _score_filtered(self, features: FrameFeatures, joints: np.ndarray | None,
                        elapsed_s: float) -> FrameScore:
        """Filter the phase (on the joints, else on every camera's visual evidence: the sum
        of their log evidence), then score each camera by transport at the most likely
        step."""
        queries = [camera.prepared.query_terms(camera.check_features(f))
                   for camera, f in zip(self.cameras, self.per_camera(features))]
        prior = self.phase.predict(elapsed_s)
        use_joints = joints is not None and self.joint_mean is not None
        if use_joints:
            self._check_joints(joints)
            log_evidence = joint_log_likelihood(joints, self.joint_mean, self.joint_std,
                                                self.filter_settings.dof)
        else:
            beam = self.phase.beam(prior)
            log_evidence = self._visual_evidence(self.cameras[0], queries[0], beam)
            for camera, query in zip(self.cameras[1:], queries[1:]):
                log_evidence = log_evidence + self._visual_evidence(camera, query, beam)
        belief = self.phase.update(prior, log_evidence)
        step = belief.step
        scores = tuple(self._camera_score(camera, query, step)
                       for camera, query in zip(self.cameras, queries))
        joint_score = self.joint_deviation(joints, step) if use_joints else math.nan
        return FrameScore(
            memory_step=step, progress=step / max(self.steps - 1, 1),
            joint_score=joint_score, n_steps_evaluated=1, cameras=scores,
            mode='filter', spread=belief.spread, surprise=belief.surprise, speed=belief.speed)

    def _camera_score(self, camera: CameraTransport, query: torch.Tensor,
                      step: int) -> CameraScore:
        """One camera at ``step``: transport (warm-started), heatmap and place deviation."""
        result = self._evaluate_step(camera, query, step, camera.warm)
        camera.warm = {**camera.warm, **result.warm}
        cost_t = self._costs(camera, query, np.array([step]))[0]
        heatmap = cost_t.amin(dim=0).cpu().numpy().astype(np.float32)
        return CameraScore(score=float(result.costs[step]), heatmap=heatmap,
                           step_costs=result.costs, place=place_deviation(cost_t, camera.near),
                           epsilon=result.epsilon, n_iter=result.n_iter)

    def _visual_evidence(self, camera: CameraTransport, query: torch.Tensor,
                         beam: np.ndarray) -> np.ndarray:
        """Softmin of one camera's transport lower bound over the beam: a cost
        ``visual_temperature`` times its nominal level above the best is e times less
        likely."""
        _, bounds = camera.prepared.squared_costs(query, torch.as_tensor(beam),
                                                  out=camera.buffer)
        bounds = bounds.cpu().numpy().astype(np.float64)
        best = float(bounds.min())
        level = best if not math.isfinite(camera.visual_level) else camera.visual_level
        camera.visual_level = 0.9 * level + 0.1 * best \
            if math.isfinite(camera.visual_level) else best
        scale = self.filter_settings.visual_temperature * max(camera.visual_level, 1e-9)
        log_evidence = np.full(self.steps, -np.inf)
        log_evidence[beam] = -(bounds - best) / scale
        return log_evidence

    def _check_joints(self, joints: np.ndarray) -> None:
        size = np.asarray(joints).reshape(-1).shape[0]
        if self.joint_mean is not None and size != self.joint_mean.shape[1]:
            raise ScoringError(f'got {size} joint positions; the memory has '
                               f'{self.joint_mean.shape[1]}')

    def _costs(self, camera: CameraTransport, query: torch.Tensor,
               steps: np.ndarray) -> torch.Tensor:
        return camera.prepared.costs_from_terms(query, torch.as_tensor(steps))

    def _evaluate_step(self, camera: CameraTransport, query: torch.Tensor, step: int,
                       warm: dict[int, torch.Tensor] | None) -> _Evaluation:
        """One camera's transport cost at ``step``, warm-started from ``warm``; a step whose
        lower bound is not finite is not evaluated (its cost stays NaN)."""
        steps = np.array([step])
        squared, bounds = camera.prepared.squared_costs(query, torch.as_tensor(steps),
                                                        out=camera.buffer)
        bound = bounds.cpu().numpy().astype(np.float64)[0]
        first = np.zeros(1, dtype=np.int64)
        epsilon = self.epsilon
        if epsilon is None:
            epsilon = relative_epsilon(self._from_squared(camera, squared, first)[0].T,
                                       self.epsilon_rel)
        step_costs = np.full(self.steps, np.nan)
        new_warm: dict[int, torch.Tensor] = {}
        n_iter = 0
        if bound < math.inf:
            log_v0 = self._warm_start(steps, warm, epsilon)
            log_u0 = None if log_v0 is None else torch.zeros(
                1, camera.prepared.patches, device=self.device)
            result = sinkhorn(self._from_squared(camera, squared, first), epsilon,
                              max_iter=self.max_iter, tol=self.tol, log_u0=log_u0,
                              log_v0=log_v0)
            n_iter = result.n_iter
            step_costs[step] = result.cost.cpu().numpy().astype(np.float64)[0]
            new_warm[int(step)] = result.log_v[0] * epsilon
        return _Evaluation(costs=step_costs, epsilon=epsilon, n_iter=n_iter, warm=new_warm)

    def _from_squared(self, camera: CameraTransport, squared: torch.Tensor,
                      positions: np.ndarray) -> torch.Tensor:
        index = torch.as_tensor(positions, device=squared.device)
        return camera.prepared.costs_from_squared(squared.index_select(0, index))

    def _warm_start(self, steps: np.ndarray, warm: dict[int, torch.Tensor] | None,
                    epsilon: float) -> torch.Tensor | None:
        """Log column scalings from the previous frame's potentials per step (those of the
        nearest cached step for one not evaluated then), at this frame's epsilon."""
        if not self.warm_start or not warm:
            return None
        cached = np.array(sorted(warm))
        nearest = [int(cached[np.argmin(np.abs(cached - step))]) for step in steps]
        return torch.stack([warm[step] for step in nearest]) / epsilon


def place_deviation(cost: torch.Tensor, near: torch.Tensor) -> float:
    """Where things are: per query patch, its cost to the nearest-looking memory patch
    within ``near`` (PLACE_RADIUS patches of the same place); the mean of the largest
    ``PLACE_PATCHES_REL`` of these.

    Transport matches any patch with any patch, so an object knocked or carried elsewhere in
    the image costs little as long as something like it is somewhere; near its place it is
    a large deviation twice (where it went, where it should be). The radius forgives what
    demonstrations vary by (an object a patch or two from where they had it).
    """
    local = cost.masked_fill(~near, math.inf).amin(dim=0)
    count = max(1, int(round(PLACE_PATCHES_REL * local.numel())))
    return float(torch.topk(local, count).values.mean())


def place_neighbours(grid: tuple[int, int], radius: int) -> torch.Tensor:
    """(P, P) bool: patches of a row-major ``grid`` within ``radius`` of each other
    (Chebyshev distance)."""
    rows, cols = torch.meshgrid(torch.arange(grid[0]), torch.arange(grid[1]), indexing='ij')
    rows, cols = rows.reshape(-1), cols.reshape(-1)
    return (((rows[:, None] - rows[None, :]).abs() <= radius)
            & ((cols[:, None] - cols[None, :]).abs() <= radius))


def _grid(view: Any, patches: int) -> tuple[int, int]:
    """A camera's patch grid (rows, columns), from its metadata; one that does not say is
    square, or one row when its patch count is not a square."""
    grid = (getattr(view, 'metadata', None) or {}).get('grid')
    if grid and int(grid[0]) * int(grid[1]) == patches:
        return int(grid[0]), int(grid[1])
    side = int(round(math.sqrt(patches)))
    return (side, side) if side * side == patches else (1, patches)


def default_joint_window(steps: int) -> int:
    """The joint deviation's phase window for a memory of ``steps`` steps."""
    return max(1, int(round(JOINT_WINDOW_REL * steps)))


def _pace(memory: Any, steps: int) -> tuple[float, float]:
    """(memory steps per second, camera frames per second) of the demonstrations.

    From the memory's ``pace`` metadata (build-memory measures it from the stamps); a memory
    without it is taken to advance (T - 1) / (median length - 1) steps per frame at 1 frame/s.
    """
    metadata = getattr(memory, 'metadata', None) or {}
    pace = metadata.get('pace') or {}
    steps_per_s = float(pace.get('steps_per_s') or 0.0)
    frame_rate = float(pace.get('frame_rate_hz') or 0.0)
    if steps_per_s > 0 and frame_rate > 0:
        return steps_per_s, frame_rate
    lengths = metadata.get('episode_lengths') or [steps]
    frames = max(float(np.median(lengths)), 2.0)
    return max(steps - 1, 1) / (frames - 1), 1.0


def scorer_for(memory: Any, search: str | None = None, device: str | torch.device = 'cpu',
               scorer_type: type[Scorer] = Scorer) -> Scorer:
    """The scorer a memory was calibrated with: its search and filter settings, as stored.

    Build-memory calibrates with this scorer and the pipeline scores live frames with it,
    so the thresholds apply to exactly the scores they were calibrated on. ``scorer_type``
    is Scorer or a subclass (the study's searches: benchmarks/searches.py).
    """
    metadata = getattr(memory, 'metadata', None) or {}
    if not search and 'search' not in metadata:
        raise ScoringError('the memory does not say which search it was calibrated with; '
                           'rebuild it with fidel build-memory')
    search = search or str(metadata['search'])
    stored = dict(metadata.get('scorer') or {})
    if 'scorer' in metadata:  # a memory from before joint_reduce was stored
        stored.setdefault('joint_reduce', LEGACY_JOINT_REDUCE)
    unknown = sorted(set(stored) - set(STORED_SETTINGS))
    try:
        if unknown:
            raise ValueError(f'unknown scorer settings {unknown}')
        settings = FilterSettings.from_dict(metadata.get('filter'))
        return scorer_type(memory, search=search, filter_settings=settings, device=device,
                           **stored)
    except ValueError as exc:
        raise ScoringError(f'the memory stores invalid scorer settings: {exc}; rebuild it '
                           'with fidel build-memory') from exc
