"""The paper's experiment (section 4) repeated: N complete tasks, each a fresh cell of separate
processes, with the robot start and the target drawn from a seed; what every run reached, read
from ground truth and from the manager's recorded fusion steps.

Planning and summarising are pure; `run_experiment` is the shell that runs the cells, in turn or
several at once.
"""

from __future__ import annotations

import threading
import time
import uuid
from collections import Counter
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from itertools import pairwise
from pathlib import Path
from typing import TypeVar

import numpy as np

from agents.cell.launcher import Cell, free_tcp_port
from agents.cell.runner import CellOutcome, Watcher, run_cell, run_tasks, write_scenario
from agents.cell.truth_ledger import TruthLedger
from agents.cell.view_health import (
    assess,
    named_target_errors,
    projector,
    recorded_steps,
    steps_by_task,
)
from agents.manager_agent import TaskSetUp
from netfusion.errors import ConfigError
from protocol import EventKind, FusionStep, ProtocolError, TaskCode, TaskResult, TaskStart, Truth
from protocol.codec import decode
from recordings import RecordingError, read_records
from sim.rigs import pose_of, with_drawn_views
from sim.scenario import CameraSpec, Scenario, TargetHint, Vec3

DEFAULT_JITTER_MM = 25.0
DEFAULT_FOUND_MM = 2.0
TARGET_FOUND_PX = 2.0
"""A target named in one view counts as found in another where the unit's pixel lies within
this of its true projection (a match elsewhere did not find it)."""
_TASK_TOPICS = ("/task", "/fusion", "/result", "/truth")  # the manager's keys read back from a recording


@dataclass(frozen=True)
class RunPlan:
    """One run's randomised set-up: its own seed (the sim's noise), start and target, and the
    drawn cameras where the scenario asks for random views (else none: the scenario's own)."""

    index: int
    seed: int
    start_mm: Vec3
    target_mm: Vec3
    cameras: tuple[CameraSpec, ...] = ()


def _box(centre: np.ndarray, jitter: np.ndarray, lo: np.ndarray, hi: np.ndarray, what: str):
    """The jitter box around `centre`, cut to [lo, hi]; ConfigError when nothing is left."""
    a, b = np.maximum(centre - jitter, lo), np.minimum(centre + jitter, hi)
    if np.any(a > b):
        raise ConfigError(f"the {what} {_vec(centre)} mm cannot be kept inside the robot workspace")
    return a, b


def plan_runs(scenario: Scenario, runs: int, seed: int, jitter_mm: float) -> list[RunPlan]:
    """`runs` set-ups: the start uniform in a box of +-`jitter_mm` around the scenario's, the
    target likewise in x and y only (it stands on the table: the rendered world keeps its height),
    the start and the goal (target plus goal offset) kept inside the workspace. Run i depends only
    on (seed, i), so a longer experiment with the same seed begins with the same runs. Where the
    scenario has `random_views`, run i's cameras are drawn for its start and target from
    (seed, i) too (`sim.rigs`); ConfigError when no rig fits."""
    if runs < 1:
        raise ConfigError(f"runs must be at least 1, got {runs}")
    if not np.isfinite(jitter_mm) or jitter_mm < 0:
        raise ConfigError(f"jitter must be a finite distance of at least 0 mm, got {jitter_mm}")
    if seed < 0:
        raise ConfigError(f"seed must be at least 0, got {seed}")
    lo = np.asarray(scenario.robot.workspace_min_mm, dtype=float)
    hi = np.asarray(scenario.robot.workspace_max_mm, dtype=float)
    offset = np.asarray(scenario.servo.goal_offset_mm, dtype=float)
    start_box = _box(
        np.asarray(scenario.robot.start_mm, dtype=float), np.full(3, jitter_mm), lo, hi, "start"
    )
    target_box = _box(
        np.asarray(scenario.target.position_mm, dtype=float),
        np.array([jitter_mm, jitter_mm, 0.0]),
        np.maximum(lo, lo - offset),
        np.minimum(hi, hi - offset),
        "target (with its goal offset)",
    )
    plans = []
    for i, child in enumerate(np.random.SeedSequence(seed).spawn(runs)):
        rng = np.random.default_rng(child)
        start, target = (rng.uniform(*box) for box in (start_box, target_box))
        plan = RunPlan(i, int(child.generate_state(1)[0]), _vec(start), _vec(target))
        if scenario.random_views is not None:
            drawn = with_drawn_views(_placed(scenario, plan), seed, i)
            plan = RunPlan(plan.index, plan.seed, plan.start_mm, plan.target_mm, drawn.cameras)
        plans.append(plan)
    return plans


def _placed(scenario: Scenario, plan: RunPlan) -> Scenario:
    """The scenario with the run's name, seed, start and target (its cameras as they are)."""
    return scenario.model_copy(
        update={
            "name": f"{scenario.name}-run{plan.index:03d}",
            "seed": plan.seed,
            "robot": scenario.robot.model_copy(update={"start_mm": plan.start_mm}),
            "target": scenario.target.model_copy(update={"position_mm": plan.target_mm}),
        }
    )


def derive_scenario(scenario: Scenario, plan: RunPlan) -> Scenario:
    """The scenario of one run: its own name, seed, start and target, and its drawn cameras in
    place of `random_views` (what the run folder's scenario.yaml holds: the run repeats from it)."""
    placed = _placed(scenario, plan)
    if scenario.random_views is not None:
        if not plan.cameras:
            raise ConfigError("the scenario asks for random views but the run plan has no cameras")
        placed = placed.model_copy(update={"cameras": plan.cameras, "random_views": None})
    return named_at_truth(placed)


def named_at_truth(scenario: Scenario) -> Scenario:
    """Where the scenario names the target in one view without saying where, the run names it
    as a user clicking it would: at the true projection of its target (the hole centre)."""
    hint = scenario.target_hint
    if hint is None or hint.named():
        return scenario
    spec = next(c for c in scenario.cameras if c.id == hint.camera)
    pixel = projector(scenario, spec)(np.asarray(scenario.target.position_mm, dtype=float)[None])[0]
    named = hint.model_copy(update={"pixel": (float(pixel[0]), float(pixel[1]))})
    return scenario.model_copy(update={"target_hint": named})


@dataclass
class CameraTrack:
    """One camera's tool and target image positions at every fusion step of a run."""

    tool_px: list[tuple[float, float]] = field(default_factory=list)
    target_px: list[tuple[float, float]] = field(default_factory=list)


@dataclass
class RecordedTask:
    """What a run's recording says: per-camera tracks, the manager's task time, and the ground
    truth when the servo said done (before any insertion moves the tool down)."""

    tracks: dict[str, CameraTrack] = field(default_factory=dict)
    task_time_s: float | None = None
    fusion_steps: int = 0
    truth_at_done: Truth | None = None


def read_tasks(recording: str | Path) -> dict[str, RecordedTask]:
    """Every task of a recording by its task id, in the order they started: the manager's
    FusionStep observations (every camera's tool and target per step), the time from TaskStart
    to TaskResult, and the truth where the servo said done (joined by world and command, so a
    recording of many tasks, each in a fresh world, gives each its own); RecordingError when
    the file is unreadable."""
    tasks: dict[str, RecordedTask] = {}
    starts: dict[str, int] = {}
    done: dict[str, FusionStep] = {}
    truths = TruthLedger()
    for rec in read_records(recording):
        if rec.message_encoding != "json" or not rec.topic.endswith(_TASK_TOPICS):
            continue
        try:
            msg = decode(rec.payload, (TaskStart, FusionStep, TaskResult, Truth))
        except ProtocolError:
            continue
        if isinstance(msg, Truth):
            truths.add(msg)
            continue
        task = tasks.setdefault(msg.task_id, RecordedTask())
        if isinstance(msg, TaskStart):
            starts[msg.task_id] = rec.log_time_ns
        elif isinstance(msg, TaskResult):
            if msg.task_id in starts:
                task.task_time_s = (rec.log_time_ns - starts[msg.task_id]) / 1e9
        else:
            task.fusion_steps += 1
            if msg.decision == "done":
                done[msg.task_id] = msg
            for o in msg.observations:
                track = task.tracks.setdefault(o.camera_id, CameraTrack())
                track.tool_px.append(o.tool_px)
                track.target_px.append(o.target_px)
    for task_id, step in done.items():
        tasks[task_id].truth_at_done = truths.of_step(step)
    return tasks


def read_task(recording: str | Path, task_id: str | None = None) -> RecordedTask:
    """One task of a recording (`read_tasks`): `task_id`'s, else the first; an empty one where
    the recording has none."""
    found = read_tasks(recording)
    if task_id is None:
        return next(iter(found.values()), RecordedTask())
    return found.get(task_id, RecordedTask())


@dataclass
class RunRecord:
    """One run of the experiment, as `--json` writes it."""

    index: int
    seed: int
    start_mm: Vec3
    target_mm: Vec3
    success: bool
    reason: str
    iterations: int
    final_distance_mm: float | None
    """3D distance of the tool to the goal (above the hole) where the servo said done."""
    axis_offset_mm: float | None
    """Lateral distance of the tool from the hole's vertical axis there: what decides an
    insertion (the paper's distance from the hole centre)."""
    end_offset_mm: Vec3 | None
    hole_found: bool
    peg_inserted: bool | None
    wall_time_s: float
    task_time_s: float | None
    s_per_iteration: float | None
    contractors: list[str]
    run_dir: str
    recording: str | None
    recording_error: str | None = None
    cancelled: list[dict[str, object]] = field(default_factory=list)
    """The contracts the manager cancelled during the task: unit, iteration and why."""
    views: list[dict[str, object]] = field(default_factory=list)
    """The drawn cameras of a random rig: pose about the aim point and the drawn optics."""
    code: str | None = None
    """The task result's code (protocol.TaskCode)."""
    stated_sigma_mm: float | None = None
    """The 1-sigma the servo stated for its final error where its criterion fired."""
    verified: bool = False
    """Whether the views left could check each other when the criterion fired."""
    healthy_cancelled: list[str] = field(default_factory=list)
    """Cameras cancelled by the filter's innovation or motion test while ground truth judged
    them healthy (agents.cell.view_health): false alarms."""
    target_errors_px: dict[str, float | None] = field(default_factory=dict)
    """With the target named in one view: each other view's found pixel against the target's
    true projection (px), None where its unit did not find it."""
    task_id: str = ""
    """The run's task in its recording (`read_task(recording, task_id)`): a shared cell's
    recording holds the tasks of all its runs."""

    @property
    def criterion_fired(self) -> bool:
        return self.stated_sigma_mm is not None

    @property
    def beyond_3_sigma(self) -> bool:
        """The criterion fired, and ground truth lies beyond 3 sigma of what the servo stated."""
        return (self.criterion_fired and self.final_distance_mm is not None
                and self.final_distance_mm > 3.0 * self.stated_sigma_mm)


def _found(distance_mm: float | None, found_mm: float) -> bool:
    """With a peg to insert, the hole is found when the tool is above it (the distance is the
    offset from the hole's axis; the hover height is the insertion's business)."""
    return distance_mm is not None and distance_mm < found_mm


def run_record(
    plan: RunPlan,
    out: CellOutcome,
    truth: Truth | None,
    task: RecordedTask,
    *,
    insert_peg: bool,
    found_mm: float,
    recording_error: str | None = None,
) -> RunRecord:
    """Join a run's plan, its cell outcome, the last ground truth and its recording. The end
    point is where the servo said done (from the recording), else where the cell ended."""
    end = task.truth_at_done or truth
    offset = None if end is None else _vec(np.subtract(end.tcp_mm, end.goal_mm))
    dist = None if offset is None else float(np.linalg.norm(offset))
    axis = None if offset is None else float(np.linalg.norm(offset[:2]))
    per_it = None
    if task.task_time_s is not None and out.iterations > 0:
        per_it = task.task_time_s / out.iterations
    used = sorted({str(u) for c in out.contractors for u in c["ids"]})  # type: ignore[union-attr]
    return RunRecord(
        index=plan.index,
        seed=plan.seed,
        start_mm=plan.start_mm,
        target_mm=plan.target_mm,
        success=out.success,
        reason=out.reason,
        iterations=out.iterations,
        final_distance_mm=dist,
        axis_offset_mm=axis,
        end_offset_mm=offset,
        hole_found=_found(axis if insert_peg else dist, found_mm),
        # Any truth of the robot that served the task: the one at done precedes the insertion.
        peg_inserted=out.peg_inserted if insert_peg else None,
        wall_time_s=out.wall_time_s,
        task_time_s=task.task_time_s,
        s_per_iteration=per_it,
        contractors=used,
        run_dir=out.run_dir,
        recording=out.recording,
        recording_error=recording_error,
        cancelled=cancellations(out.events),
        views=[_view(c) for c in plan.cameras],
        code=out.code,
        stated_sigma_mm=out.sigma_mm,
        verified=out.verified,
    )


StepsOf = Callable[[str, str], list[tuple[FusionStep, Truth]]]
"""(recording, task id) -> that task's fusion steps with their truths."""


def healthy_cancelled(scenario: Scenario, out: CellOutcome, task_id: str,
                      steps_of: StepsOf | None = None) -> list[str]:
    """The cameras the filter's tests cancelled although ground truth says they were healthy:
    every tracked point within HEALTHY_PX of its true image over the task (agents.cell.view_health).
    The recording is read only where the filter cancelled someone."""
    tested = {str(e["unit_id"]).removeprefix("unit-") for e in out.events
              if e.get("kind") == EventKind.INNOVATION.value and e.get("unit_id")}
    if not tested or not out.recording:
        return []
    try:
        steps = (steps_of or recorded_steps)(out.recording, task_id)
    except RecordingError:
        return []
    health = assess(scenario, steps)
    return sorted(c for c in tested if c in health and health[c].healthy)


def _read_once() -> StepsOf:
    """`recorded_steps` reading each recording once: a shared cell's holds every run's task."""
    read: dict[str, dict[str, list[tuple[FusionStep, Truth]]]] = {}

    def steps_of(recording: str, task_id: str) -> list[tuple[FusionStep, Truth]]:
        if recording not in read:
            read[recording] = steps_by_task(recording)
        return read[recording].get(task_id, [])

    return steps_of


def cancellations(events: Sequence[dict[str, object]]) -> list[dict[str, object]]:
    """The cancel events of a task result (the manager's "task ended" cancels come after it)."""
    return [
        {"unit": e.get("unit_id"), "iteration": e.get("iteration"), "why": e.get("detail")}
        for e in events
        if e.get("kind") == EventKind.CANCEL.value
    ]


def _view(c: CameraSpec) -> dict[str, object]:
    return {"id": c.id, **pose_of(c), "width": c.width, "height": c.height,
            "fov_deg": c.fov_deg, "k1": c.k1, "blur_px": c.blur_px,
            "pixel_noise": c.pixel_noise, "noise_px": c.noise_px}


@dataclass
class Summary:
    """The experiment's figures over all runs (None where no run gave the value)."""

    runs: int
    succeeded: int
    holes_found: int
    found_below_mm: float
    pegs_inserted: int | None
    mean_distance_mm: float | None
    max_distance_mm: float | None
    mean_axis_offset_mm: float | None
    max_axis_offset_mm: float | None
    mean_iterations: float
    mean_s_per_iteration: float | None
    mean_wall_time_s: float
    total_wall_time_s: float
    contractors: dict[str, int]
    runs_with_cancel: int = 0
    """Runs in which the manager cancelled at least one contract during the task."""
    criterion_fired: int = 0
    unverified: int = 0
    """Runs whose criterion fired with views that could not check each other."""
    beyond_3_sigma: int = 0
    """Runs whose criterion fired while ground truth lay beyond 3 sigma of the stated error."""
    runs_with_healthy_cancelled: int = 0
    """Runs in which the filter's tests cancelled a view that ground truth judged healthy."""
    claimed_beyond_3mm: int = 0
    """Runs whose criterion fired verified (claimed) while the tool was more than 3 mm from the
    goal: what the servo must never do."""
    target_searches: int = 0
    """With the target named in one view: (run, other view) cases of searching for it."""
    targets_found: int = 0
    """Those whose unit's pixel lies within TARGET_FOUND_PX of the true projection."""
    runs_all_found: int = 0
    """Runs in which every other view found it."""
    target_median_px: float | None = None
    """Median error of the found pixels against the true projection."""
    target_max_px: float | None = None


def _mean(values: Sequence[float | None]) -> float | None:
    got = [v for v in values if v is not None]
    return float(np.mean(got)) if got else None


def summarise(records: Sequence[RunRecord], found_mm: float, total_wall_time_s: float) -> Summary:
    """Counts and means over the runs; `contractors` counts in how many runs each unit served."""
    dists = [r.final_distance_mm for r in records if r.final_distance_mm is not None]
    axes = [r.axis_offset_mm for r in records if r.axis_offset_mm is not None]
    inserting = [r.peg_inserted for r in records if r.peg_inserted is not None]
    return Summary(
        runs=len(records),
        succeeded=sum(r.success for r in records),
        holes_found=sum(r.hole_found for r in records),
        found_below_mm=found_mm,
        pegs_inserted=sum(inserting) if inserting else None,
        mean_distance_mm=_mean(dists),
        max_distance_mm=max(dists) if dists else None,
        mean_axis_offset_mm=_mean(axes),
        max_axis_offset_mm=max(axes) if axes else None,
        mean_iterations=float(np.mean([r.iterations for r in records])) if records else 0.0,
        mean_s_per_iteration=_mean([r.s_per_iteration for r in records]),
        mean_wall_time_s=float(np.mean([r.wall_time_s for r in records])) if records else 0.0,
        total_wall_time_s=total_wall_time_s,
        contractors=dict(sorted(Counter(u for r in records for u in r.contractors).items())),
        runs_with_cancel=sum(bool(r.cancelled) for r in records),
        criterion_fired=sum(r.criterion_fired for r in records),
        unverified=sum(r.criterion_fired and not r.verified for r in records),
        beyond_3_sigma=sum(r.beyond_3_sigma for r in records),
        runs_with_healthy_cancelled=sum(bool(r.healthy_cancelled) for r in records),
        claimed_beyond_3mm=sum(r.verified and (r.final_distance_mm or 0.0) > 3.0 for r in records),
        **_target_summary(records),
    )


def _target_summary(records: Sequence[RunRecord]) -> dict[str, object]:
    """How often the other views found a target named in one, and how precisely."""
    def found(e: float | None) -> bool:
        return e is not None and e <= TARGET_FOUND_PX

    errors = [e for r in records for e in r.target_errors_px.values()]
    hits = [e for e in errors if found(e)]
    return {
        "target_searches": len(errors),
        "targets_found": len(hits),
        "runs_all_found": sum(bool(r.target_errors_px) and all(map(found, r.target_errors_px.values()))
                              for r in records),
        "target_median_px": float(np.median(hits)) if hits else None,
        "target_max_px": float(max(hits)) if hits else None,
    }


@dataclass
class Experiment:
    """Every run, its recorded tracks, and the summary."""

    scenario: str
    seed: int
    jitter_mm: float
    records: list[RunRecord]
    tasks: list[RecordedTask]
    summary: Summary
    random_views: dict[str, object] | None = None
    """The ranges the rigs were drawn from (None: the scenario's own cameras in every run)."""

    def to_json(self) -> dict[str, object]:
        return {
            "scenario": self.scenario,
            "seed": self.seed,
            "jitter_mm": self.jitter_mm,
            "random_views": self.random_views,
            "summary": asdict(self.summary),
            "runs": [asdict(r) for r in self.records],
        }


def rig_groups(plans: Sequence[RunPlan]) -> list[list[RunPlan]]:
    """The runs that can share one cell: consecutive runs with the same cameras. A cell's
    cameras are fixed (the sim renders them, one unit serves each), so every drawn rig is a
    cell of its own; runs on the scenario's cameras all share one."""
    groups: list[list[RunPlan]] = []
    for plan in plans:
        if groups and groups[-1][0].cameras == plan.cameras:
            groups[-1].append(plan)
        else:
            groups.append([plan])
    return groups


def task_of(plan: RunPlan, hint: TargetHint | None = None) -> TaskSetUp:
    """The run as a task of a cell: its id, the set-up the robot is reset to before it, and
    where its target is named in one view (`hint`, of its derived scenario) if it is."""
    return TaskSetUp(task_id=f"run{plan.index:03d}", seed=plan.seed, start_mm=plan.start_mm,
                     target_mm=plan.target_mm, target_hint=hint)


def cell_jobs(plans: Sequence[RunPlan], jobs: int, fresh_cells: bool) -> list[list[RunPlan]]:
    """The cells an experiment runs, each a list of the runs it serves in turn: with
    `fresh_cells` one per run, else one per rig (`rig_groups`). Where fewer rigs than `jobs`
    would leave cells idle, a rig's runs are cut into up to `jobs` consecutive shares, a cell
    each (the shipped scene's 64 runs on two cells: runs 0-31 and 32-63)."""
    if jobs < 1:
        raise ConfigError(f"jobs must be at least 1, got {jobs}")
    if fresh_cells:
        return [[plan] for plan in plans]
    groups = rig_groups(plans)
    if len(groups) >= jobs:
        return groups
    out: list[list[RunPlan]] = []
    for group in groups:
        shares = min(jobs, len(group))
        bounds = [round(i * len(group) / shares) for i in range(shares + 1)]
        out += [list(group[a:b]) for a, b in pairwise(bounds)]
    return out


def run_experiment(
    scenario: Scenario,
    out_dir: Path,
    *,
    runs: int,
    seed: int,
    jitter_mm: float = DEFAULT_JITTER_MM,
    found_mm: float = DEFAULT_FOUND_MM,
    timeout_s: float | None = None,
    fresh_cells: bool = False,
    jobs: int = 1,
    on_run: Callable[[RunRecord], None] | None = None,
) -> Experiment:
    """Run the planned tasks. By default the runs that share a rig share a cell (`cell_jobs`):
    its processes start once, and the robot is reset to each run's start and target before its
    task (`run_tasks`); the cell's folder holds the recording of all its tasks, and each run's
    folder its scenario. With `fresh_cells` every run is a fresh cell on a fresh port and key
    root, recorded into its own folder. `jobs` cells run at once, each on its own port and key
    root (1: one after another). `on_run` hears each run as it ends, from one thread at a time
    (a shared cell's recording is read once the cell has ended: the records returned are the
    final ones, in run order)."""
    if not np.isfinite(found_mm) or found_mm <= 0:
        raise ConfigError(f"the hole-found distance must be above 0 mm, got {found_mm}")
    plans = plan_runs(scenario, runs, seed, jitter_mm)
    cells = cell_jobs(plans, jobs, fresh_cells)
    t0 = time.monotonic()
    steps_of = _read_once()
    heard_lock, read_lock = threading.Lock(), threading.Lock()
    cancel = threading.Event()

    def tell(record: RunRecord) -> None:
        if on_run is not None:
            with heard_lock:
                on_run(record)

    def record_of(plan: RunPlan, out: CellOutcome, truth: Truth | None, task: RecordedTask,
                  error: str | None, run_dir: Path, *, judged: bool = True) -> RunRecord:
        """`judged`: with the views' health, from the recording (not while the cell still
        writes it: progress reports leave it out)."""
        r = run_record(plan, out, truth, task, insert_peg=scenario.insert_peg, found_mm=found_mm,
                       recording_error=error)
        r.run_dir, r.task_id = str(run_dir), task_of(plan).task_id
        if judged:
            with read_lock:  # one reading of each recording, shared by its runs
                r.healthy_cancelled = healthy_cancelled(derive_scenario(scenario, plan), out,
                                                        r.task_id, steps_of)
                if scenario.target_hint is not None and out.recording:
                    try:
                        steps = steps_of(out.recording, r.task_id)
                    except RecordingError:
                        steps = []
                    r.target_errors_px = named_target_errors(derive_scenario(scenario, plan),
                                                             steps, scenario.target_hint.camera)
        return r

    def fresh(plan: RunPlan) -> list[tuple[RunRecord, RecordedTask]]:
        run_dir = out_dir / f"run{plan.index:03d}"
        out, truth = _fresh_cell(derive_scenario(scenario, plan), run_dir, task_of(plan).task_id,
                                 timeout_s, cancel)
        found, error = _recorded(out.recording)
        task = found.get(task_of(plan).task_id, RecordedTask())
        record = record_of(plan, out, truth, task, error, run_dir)
        tell(record)
        return [(record, task)]

    def shared(k: int, group: list[RunPlan]) -> list[tuple[RunRecord, RecordedTask]]:
        cell_dir = out_dir / f"cell{k:03d}"
        for plan in group:  # each run repeats from its own folder, as a fresh cell
            (out_dir / f"run{plan.index:03d}").mkdir(parents=True, exist_ok=True)
            write_scenario(derive_scenario(scenario, plan), out_dir / f"run{plan.index:03d}")
        cell = derive_scenario(scenario, group[0]).model_copy(
            update={"name": f"{scenario.name}-cell{k:03d}"})
        truths: dict[int, Truth | None] = {}

        def heard(i: int, out: CellOutcome, truth: Truth | None) -> None:
            truths[i] = truth
            plan = group[i]
            tell(record_of(plan, out, truth, RecordedTask(), None,
                           out_dir / f"run{plan.index:03d}", judged=False))

        tasks_of = [task_of(p, derive_scenario(scenario, p).target_hint) for p in group]
        done: list[tuple[RunRecord, RecordedTask]] = []
        first, attempt = 0, 0
        while first < len(group):
            # A task without a result in time ends its cell; the runs after it go on in a
            # fresh one (`cell007`, then `cell007-1`, ...) instead of ending without a result.
            where = cell_dir if attempt == 0 else cell_dir.with_name(f"{cell_dir.name}-{attempt}")
            offset = first
            outs = run_tasks(cell, where, tasks_of[first:], port=_fresh_port(),
                             root=f"nfx{uuid.uuid4().hex[:8]}", timeout_s=timeout_s,
                             on_task=lambda i, out, truth, at=offset: heard(at + i, out, truth),
                             cancel=cancel)
            recorded, error = _recorded(outs[0].recording)
            # A run is settled when it ended in its cell, or its result came all the same while
            # the cell stopped (the manager goes on meanwhile), other than its being stopped.
            settled = [first + i in truths or o.code not in (None, TaskCode.STOPPED)
                       for i, o in enumerate(outs)]
            kept = runs_kept(settled, cancel.is_set(), attempt)
            for i, out in enumerate(outs[:kept]):
                plan = group[first + i]
                task = recorded.get(task_of(plan).task_id, RecordedTask())
                run_dir = out_dir / f"run{plan.index:03d}"
                done.append((record_of(plan, out, truths.get(first + i), task, error, run_dir), task))
            first += kept
            attempt += 1
        return done

    def job(k: int) -> list[tuple[RunRecord, RecordedTask]]:
        return fresh(cells[k][0]) if fresh_cells else shared(k, cells[k])

    if jobs == 1:
        results = [job(k) for k in range(len(cells))]
    else:
        results = _in_parallel(job, len(cells), jobs, cancel)
    pairs = sorted((pair for done in results for pair in done), key=lambda p: p[0].index)
    records, tasks = [r for r, _ in pairs], [t for _, t in pairs]
    summary = summarise(records, found_mm, time.monotonic() - t0)
    rv = None if scenario.random_views is None else scenario.random_views.model_dump(mode="json")
    return Experiment(scenario.name, seed, jitter_mm, records, tasks, summary, rv)


MAX_CELL_RESTARTS = 3
"""Fresh cells one group of runs may start after a run without a result ended its cell."""


def runs_kept(settled: list[bool], cancelled: bool, restarts: int) -> int:
    """How many of the runs a shared cell was given count as they are: those before the first
    that is not `settled` (it neither ended in the cell nor has a result); the rest start
    again in a fresh cell. All count where the first is not settled (the cell itself did not
    come up: another would not either), where it was cancelled, or after MAX_CELL_RESTARTS."""
    kept = next((i for i, done in enumerate(settled) if not done), len(settled))
    again = 0 < kept < len(settled) and not cancelled and restarts < MAX_CELL_RESTARTS
    return kept if again else len(settled)


_T = TypeVar("_T")


def _in_parallel(job: Callable[[int], _T], count: int, jobs: int, cancel: threading.Event) -> list[_T]:
    """job(0) ... job(count - 1), `jobs` at a time, in that order. Whatever ends this thread's
    wait (Ctrl-C, SIGTERM's SystemExit, a job's error) sets `cancel`, which ends every running
    cell within a moment; the jobs not yet begun never begin, and the exception goes on once
    every cell has ended (their processes are gone then)."""
    with ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="cell") as pool:
        futures = [pool.submit(job, k) for k in range(count)]
        try:
            for f in as_completed(futures):  # the first error, not the first job's
                f.result()
            return [f.result() for f in futures]
        except BaseException:
            cancel.set()
            for f in futures:
                f.cancel()
            raise


_port_lock = threading.Lock()
_ports_given: set[int] = set()


def _fresh_port() -> int:
    """A free port no other cell of this process was given (cells start side by side)."""
    with _port_lock:
        while (port := free_tcp_port()) in _ports_given:
            pass
        _ports_given.add(port)
        return port


def _fresh_cell(
    scenario: Scenario, run_dir: Path, task_id: str, timeout_s: float | None,
    cancel: threading.Event | None = None,
) -> tuple[CellOutcome, Truth | None]:
    """One run as a cell of its own processes; its outcome and the truth where it ended."""
    watchers: list[Watcher] = []

    def keep(_cell: Cell, watcher: Watcher) -> None:
        watchers.append(watcher)

    out = run_cell(scenario, run_dir, port=_fresh_port(), root=f"nfx{uuid.uuid4().hex[:8]}",
                   timeout_s=timeout_s, during=keep, task_id=task_id, cancel=cancel)
    return out, watchers[0].truth_at_end if watchers else None


def _recorded(recording: str | None) -> tuple[dict[str, RecordedTask], str | None]:
    """The tasks of a recording by task id, and the error where it is unreadable."""
    if recording is None:
        return {}, None
    try:
        return read_tasks(recording), None
    except RecordingError as e:
        return {}, str(e)


def _vec(v: object) -> Vec3:
    a = np.asarray(v, dtype=float)
    return (float(a[0]), float(a[1]), float(a[2]))
