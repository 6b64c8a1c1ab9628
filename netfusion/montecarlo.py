"""The paper's simulation (section 3), vectorised across runs: every run is a row of one array.

The trajectory of a run does not depend on the termination criterion (a criterion only says
when to stop), so each (estimator, cameras, defect) is simulated once and every criterion is read
off the same history; a run is simulated only until the last of those criteria has fired.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from functools import partial
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from netfusion.cameras import ParallelCamera, PinholeCamera
from netfusion.estimators import Estimator, FilterState
from netfusion.iteration import iterate, learn
from netfusion.termination import Criterion, fired
from netfusion.views import Views

Defect = Literal["none", "same", "constant", "noisy", "noisy-averaged", "dead", "drift"]
DEFECTS: tuple[Defect, ...] = ("same", "constant", "noisy", "noisy-averaged", "dead", "drift")


class MonteCarloConfig(BaseModel):
    """The simulation set-up of section 3; unreadable values of the paper are marked."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
    runs: int = Field(1000, ge=1, description="runs per configuration (paper: 1000)")
    seed: int = Field(0, ge=0, description="seed of the random generator (netfusion)")
    camera_model: Literal["pinhole", "parallel"] = Field(
        "pinhole", description="how images are made (paper: pinhole; the method assumes parallel)"
    )
    camera_distance_mm: float = Field(2000.0, gt=0, description="camera to scene (paper: about 2 m)")
    focal_mm: float = Field(20.0, gt=0, description="focal length (paper: 20 mm)")
    px_per_mm: float = Field(70.0, gt=0, description="sensor scaling (paper: 70 px/mm)")
    noise_var_px2: float = Field(
        5.0, ge=0, description="variance of tool and target image positions (paper: 5 px^2)"
    )
    test_move_mm: float = Field(50.0, gt=0, description="length of each test move (paper: 50 mm)")
    distance_mm: float = Field(300.0, gt=0, description="start-goal distance (reconstructed)")
    goal_spread_mm: float = Field(
        50.0, ge=0, description="goals uniform in a cube of this half-size (reconstructed)"
    )
    max_iterations: int = Field(200, ge=1, description="iteration limit (paper: 200)")
    max_step_mm: float = Field(1000.0, gt=0, description="longest correction (netfusion)")
    workspace_mm: float = Field(
        1000.0, gt=0, description="half-size of the cube the robot can reach (netfusion)"
    )
    defect_noise_var_px2: float = Field(
        500.0, ge=0, description="variance of a noisy camera, defects c, d (reconstructed)"
    )
    averaged_frames: int = Field(
        25, ge=1, description="frames averaged per test move, defect d (reconstructed)"
    )
    drift_px: float = Field(
        0.5, description="image drift per observation of a drifting camera (netfusion)"
    )


def paper_cameras(config: MonteCarloConfig, count: int) -> list[PinholeCamera | ParallelCamera]:
    """Cameras seeing the xz-, yz- and (third) xy-plane from about 2 m."""
    r = config.camera_distance_mm
    poses = [((0.0, -r, 0.0), (0.0, 0.0, 1.0)), ((r, 0.0, 0.0), (0.0, 0.0, 1.0)), ((0.0, 0.0, r), (0, 1, 0))]
    cams = [
        PinholeCamera.looking_at(
            np.array(eye), np.zeros(3), up, focal_mm=config.focal_mm, px_per_mm=config.px_per_mm
        )
        for eye, up in poses[:count]
    ]
    if config.camera_model == "parallel":
        return [c.affine(np.zeros(3)) for c in cams]
    return cams


@dataclass(frozen=True)
class FixedTask:
    """One task, the same in every run: a scenario's cameras, its start and its goal."""

    cameras: tuple[PinholeCamera | ParallelCamera, ...]
    start_mm: tuple[float, float, float]
    goal_mm: tuple[float, float, float]


@dataclass(frozen=True)
class Trajectories:
    """Per update k = 0..K (k corrections executed before it): metrics (N, K+1) and end points."""

    distance_mm: np.ndarray
    error_mm: np.ndarray  # (N, K+1, 3) tool minus goal
    image_motion_px: np.ndarray
    move_mm: np.ndarray
    estimate_mm: np.ndarray
    sigma_mm: np.ndarray
    blocked: np.ndarray  # (N, K+1) bool: the tool stands at the workspace limit


@dataclass(frozen=True)
class Outcome:
    """What a criterion made of a set of trajectories."""

    terminated: np.ndarray  # (N,) bool: fired before the iteration limit
    iterations: np.ndarray  # (N,) corrections executed
    error_mm: np.ndarray  # (N, 3) final tool minus goal
    blocked: np.ndarray  # (N,) bool: ended at the workspace limit (the run diverged)

    @property
    def distance_mm(self) -> np.ndarray:
        return np.linalg.norm(self.error_mm, axis=-1)


class _Eyes:
    """The cameras with noise and one defective view, as the sensor units would report them.

    Noise is drawn for all runs at every observation and kept for the runs asked about
    (`rows`), so a run's draws do not depend on which other runs are still simulated.
    """

    def __init__(
        self,
        config: MonteCarloConfig,
        cams: list,
        defect: Defect,
        rng: np.random.Generator,
        goal_mm: np.ndarray,
    ):
        self.config, self.cams, self.defect, self.rng = config, cams, defect, rng
        self.count = 0
        self.goal_px = np.stack([cam.project(goal_mm) for cam in cams], axis=1)  # the goal stays put
        self.seen = np.ones(len(cams), dtype=bool)
        if defect == "dead":
            self.seen[0] = False
        var = np.full(len(cams), config.noise_var_px2)
        if defect in ("noisy", "noisy-averaged"):
            var[0] = config.defect_noise_var_px2
        self._sd = np.sqrt(var)[None, :, None]
        if defect == "noisy-averaged":
            var[0] /= config.averaged_frames
        self._sd_test_move = np.sqrt(var)[None, :, None]

    def __call__(
        self, m: np.ndarray, *, test_move: bool, rows: np.ndarray | slice = slice(None)
    ) -> tuple[np.ndarray, np.ndarray]:
        """Tool and target images (n, J, 2) of the runs `rows` (all by default), tool at m (n, 3)."""
        c = self.config
        tool = np.stack([cam.project(m) for cam in self.cams], axis=1)
        target = self.goal_px[rows]
        sd = self._sd_test_move if test_move else self._sd
        noise = self.rng.standard_normal((2, *self.goal_px.shape))  # the stream of two draws
        tool = tool + sd * noise[0, rows]
        target = target + sd * noise[1, rows]
        if self.defect == "same":
            tool[:, 0] = target[:, 0] = (320.0, 240.0)
        elif self.defect == "constant":
            tool[:, 0], target[:, 0] = (300.0, 240.0), (340.0, 250.0)
        elif self.defect == "drift":
            shift = c.drift_px * self.count
            tool[:, 0, 0] += shift
            target[:, 0, 0] += shift
        self.count += 1
        return tool, target


def simulate(
    estimator: Estimator,
    config: MonteCarloConfig,
    *,
    cameras: int,
    defect: Defect = "none",
    seed: int | None = None,
    task: FixedTask | None = None,
    stop_when: Iterable[Criterion] = (),
) -> Trajectories:
    """Run `config.runs` tasks at once for the full iteration budget.

    With `task`, every run has that task's cameras, start and goal, and only the noise is
    drawn (`cameras` must be its camera count); otherwise the paper's set-up is drawn.

    With `stop_when`, a run is simulated only until every one of these criteria has fired or
    reached its iteration limit; its later updates are nan (distance, metrics) and unblocked.
    `evaluate` with any of these criteria then finds exactly what it finds on the full
    trajectories: a run's figures do not depend on the others (its noise is drawn as if all
    ran), and a criterion reads nothing after it first fires. Other criteria need the full run.
    """
    rng = np.random.default_rng(config.seed if seed is None else seed)
    N, K = config.runs, config.max_iterations
    D = config.test_move_mm * np.eye(3)
    if task is None:
        cams = paper_cameras(config, cameras)
        goal = rng.uniform(-config.goal_spread_mm, config.goal_spread_mm, (N, 3))
        direction = rng.standard_normal((N, 3))
        m = goal + config.distance_mm * direction / np.linalg.norm(direction, axis=1, keepdims=True)
    else:
        if len(task.cameras) != cameras:
            raise ValueError(f"the task has {len(task.cameras)} cameras, not {cameras}")
        cams = list(task.cameras)
        goal = np.broadcast_to(np.asarray(task.goal_mm, float), (N, 3)).copy()
        m = np.broadcast_to(np.asarray(task.start_mm, float), (N, 3)).copy()
    eyes = _Eyes(config, cams, defect, rng, goal)
    seen = np.broadcast_to(eyes.seen, (N, cameras))

    views = Views.empty((N,), cameras, estimator.config.views)
    tool, target = eyes(m, test_move=True)
    views = views.observe_target(target, seen)
    for i in range(3):
        m = m + D[:, i]
        prev = tool
        tool, target = eyes(m, test_move=True)
        moved = np.broadcast_to(np.eye(3)[i], (N, 3))
        views = learn(estimator, views, moved_xi=moved, image_motion=tool - prev, seen=seen, test_move=True)
        views = views.observe_target(target, seen)

    state = estimator.initial((N,))
    shape = (N, K + 1)
    # The criteria's inputs, in one array so that a look at the last updates is one copy.
    metrics = np.full((4, *shape), np.nan)
    out = dict(zip(("image_motion_px", "move_mm", "estimate_mm", "sigma_mm"), metrics, strict=True))
    error = np.full((N, K + 1, 3), np.nan)
    blocked = np.zeros((N, K + 1), dtype=bool)
    moved_xi: np.ndarray | None = None
    motion: np.ndarray | None = None
    zero_goal = np.zeros(3)
    stops = _Stops(tuple(stop_when), N, K)
    for k in range(K + 1):
        it = iterate(
            estimator,
            state,
            views,
            D=D,
            tool_px=tool,
            target_px=target,
            usable=views.usable(seen),
            moved_xi=moved_xi,
            image_motion=motion,
            goal_offset_xi=zero_goal,
            max_step_mm=config.max_step_mm,
        )
        state, views = it.filter, it.views
        error[stops.rows, k] = m - goal
        blocked[stops.rows, k] = np.any(np.abs(m) >= config.workspace_mm, axis=-1)
        out["image_motion_px"][stops.rows, k] = it.image_motion_px
        out["estimate_mm"][stops.rows, k] = it.estimate_mm
        out["sigma_mm"][stops.rows, k] = it.sigma_mm
        if k == K:
            break
        going = stops.going(k, out.keys(), metrics)
        if not going.any():
            break
        if np.count_nonzero(going) <= (1.0 - _DROP_SHARE) * len(going):
            # Enough runs have finished to be worth copying the others' state out: simulate
            # only those from here (finished runs kept a little longer cost a little work).
            stops.keep(going)
            m, goal, tool, command = m[going], goal[going], tool[going], it.command_mm[going]
            state, views, seen = _take(state, going), views.take(going), seen[going]
        else:
            command = it.command_mm
        # The robot stops at its workspace (which keeps the tool in front of every camera) and
        # reports what it executed, as a real robot's odometry would.
        reached = np.clip(m + command, -config.workspace_mm, config.workspace_mm)
        step, m = reached - m, reached
        out["move_mm"][stops.rows, k + 1] = np.linalg.norm(step, axis=-1)
        moved_xi = step / config.test_move_mm
        prev = tool
        tool, target = eyes(m, test_move=False, rows=stops.rows)
        motion = tool - prev
        views = learn(estimator, views, moved_xi=moved_xi, image_motion=motion, seen=seen, test_move=False)
        views = views.observe_target(target, seen)
    # What finished runs did after they finished is not part of the result.
    after = np.arange(K + 1) > stops.finished[:, None]
    error[after] = np.nan
    blocked[after] = False
    metrics[:, after] = np.nan
    return Trajectories(
        distance_mm=np.linalg.norm(error, axis=-1), error_mm=error, blocked=blocked, **out
    )


_DROP_SHARE = 0.1  # of the simulated runs; 0.05 to 0.2 cost the same on the default command


class _Stops:
    """The runs still simulated (`rows`, full-run indices) and which of them each `stop_when`
    criterion is done with, update by update (`simulate`)."""

    def __init__(self, criteria: tuple[Criterion, ...], runs: int, max_iterations: int):
        self.criteria = criteria
        self.limits = [min(max_iterations, c.max_iterations) for c in criteria]
        self.rows: np.ndarray | slice = slice(None)
        self.done = np.zeros((len(criteria), runs), dtype=bool)  # of the runs simulated
        self.finished = np.full(runs, max_iterations)  # per run, the last update it is needed for

    def going(self, k: int, names: Iterable[str], metrics: np.ndarray) -> np.ndarray:
        """After update k: which of the simulated runs some criterion still needs (all of them
        without criteria); `metrics` (M, N, K+1) holds the criteria's inputs, named `names`."""
        if not self.criteria:
            return np.ones(self.done.shape[1], dtype=bool)
        # The criteria look back at most three updates (d3: the last three moves).
        window = dict(zip(names, metrics[:, self.rows, max(0, k - 2) : k + 1], strict=True))
        going = np.zeros(self.done.shape[1], dtype=bool)
        for done, crit, limit in zip(self.done, self.criteria, self.limits, strict=True):
            done |= fired(crit, **window)[:, -1] | (k >= limit)
            going |= ~done
        now = self.finished[self.rows]
        self.finished[self.rows] = np.where(going, now, np.minimum(now, k))
        return going

    def keep(self, going: np.ndarray) -> None:
        """Simulate only the runs `going` of those simulated now."""
        self.rows = np.arange(len(self.finished))[self.rows][going]
        self.done = self.done[:, going]


def _take(state: FilterState, keep: np.ndarray) -> FilterState:
    """The filter state of the runs `keep` only."""
    return FilterState(xi=state.xi[keep], P=state.P[keep])


def evaluate(trajectories: Trajectories, criterion: Criterion) -> Outcome:
    """First update at which the criterion fires, per run; the iteration limit otherwise."""
    t = trajectories
    K = t.distance_mm.shape[1] - 1
    hit = fired(
        criterion,
        image_motion_px=t.image_motion_px,
        move_mm=t.move_mm,
        estimate_mm=t.estimate_mm,
        sigma_mm=t.sigma_mm,
    )[:, : min(K, criterion.max_iterations) + 1]
    terminated = hit.any(axis=1)
    k = np.where(terminated, hit.argmax(axis=1), min(K, criterion.max_iterations))
    rows = np.arange(len(k))
    return Outcome(
        terminated=terminated, iterations=k, error_mm=t.error_mm[rows, k], blocked=t.blocked[rows, k]
    )


@dataclass(frozen=True)
class Row:
    """One figure of the tables; `paper_*` hold the paper's own value where it gives one."""

    estimator: str
    cameras: int
    criterion: str
    defect: str
    runs: int
    terminated: int
    mean_iterations: float
    mean_distance_mm: float
    mean_distance_at_limit_mm: float | None
    sd_distance_mm: float
    blocked: int
    paper_terminated: int | None = None
    paper_mean_iterations: float | None = None
    paper_mean_distance_mm: float | None = None


def summarise(
    outcome: Outcome, *, estimator: str, cameras: int, criterion: str, defect: str
) -> Row:
    d = outcome.distance_mm
    done = outcome.terminated
    return Row(
        estimator=estimator,
        cameras=cameras,
        criterion=criterion,
        defect=defect,
        runs=len(d),
        terminated=int(done.sum()),
        mean_iterations=float(outcome.iterations.mean()),
        mean_distance_mm=float(d[done].mean()) if done.any() else float("nan"),
        mean_distance_at_limit_mm=float(d[~done].mean()) if (~done).any() else None,
        sd_distance_mm=float(d.std()),
        blocked=int(outcome.blocked.sum()),
    )


@dataclass(frozen=True)
class Pass:
    """One simulation of a sweep: an estimator with a camera count and a defect, read with
    every criterion."""

    name: str
    estimator: Estimator
    cameras: int
    defect: Defect
    criteria: dict[str, Criterion]


Results = tuple[list[Row], dict[tuple[str, int, str, str], Outcome]]
Mapper = Callable[[Callable[[Pass], Results], Iterable[Pass]], Iterable[Results]]


def passes(
    estimators: dict[str, Estimator],
    *,
    cameras: Iterable[int],
    criteria: dict[str, Criterion],
    defects: Iterable[Defect] = ("none",),
) -> list[Pass]:
    """Every (estimator, cameras, defect), in the order of the tables."""
    cameras, defects = list(cameras), list(defects)
    return [
        Pass(name, est, J, defect, criteria)
        for name, est in estimators.items()
        for J in cameras
        for defect in defects
    ]


def run_pass(config: MonteCarloConfig, p: Pass) -> Results:
    """Simulate one pass, each run only as long as some criterion needs it, and read every criterion."""
    traj = simulate(p.estimator, config, cameras=p.cameras, defect=p.defect, stop_when=p.criteria.values())
    rows: list[Row] = []
    outcomes: dict[tuple[str, int, str, str], Outcome] = {}
    for crit_name, crit in p.criteria.items():
        o = evaluate(traj, crit)
        outcomes[(p.name, p.cameras, crit_name, p.defect)] = o
        rows.append(summarise(o, estimator=p.name, cameras=p.cameras, criterion=crit_name, defect=p.defect))
    return rows, outcomes


def run_passes(
    config: MonteCarloConfig,
    todo: Iterable[Pass],
    *,
    progress: Callable[[str], None] | None = None,
    mapper: Mapper = map,
) -> Results:
    """All passes' rows and outcomes in the order given. Passes are independent (each draws
    from its own generator, seeded alike), so `mapper` may run them anywhere, e.g. a process
    pool's map, and the figures stay the same."""
    rows: list[Row] = []
    outcomes: dict[tuple[str, int, str, str], Outcome] = {}
    todo = list(todo)
    for p, (more_rows, more) in zip(todo, mapper(partial(run_pass, config), todo), strict=True):
        rows += more_rows
        outcomes |= more
        if progress:
            progress(f"{p.name} {p.cameras} cameras {p.defect}")
    return rows, outcomes


def sweep(
    estimators: dict[str, Estimator],
    config: MonteCarloConfig,
    *,
    cameras: Iterable[int],
    criteria: dict[str, Criterion],
    defects: Iterable[Defect] = ("none",),
    progress: Callable[[str], None] | None = None,
    mapper: Mapper = map,
) -> Results:
    """Every (estimator, cameras, defect), each simulated once, read with every criterion."""
    todo = passes(estimators, cameras=cameras, criteria=criteria, defects=defects)
    return run_passes(config, todo, progress=progress, mapper=mapper)
