"""Run one whole cell as separate processes and watch it: the shell behind `netfusion up`.

The effective scenario is written into the run folder and every process reads that file, so a
run can be repeated from its folder alone.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import subprocess
import threading
import time
from collections.abc import Callable, Collection, Sequence
from dataclasses import asdict, dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import yaml
import zenoh
from pydantic import TypeAdapter

from agents.cell.launcher import Cell, Processes, free_tcp_port, port_in_use
from agents.cell.truth_ledger import TruthLedger
from agents.io.zenoh_session import CellEntry, open_session, wait_connected, write_cell
from agents.manager_agent import TaskSetUp
from protocol import FusionStep, TaskResult, Telemetry, Truth
from protocol.base import ProtocolError
from protocol.codec import decode
from protocol.key_rules import keys_of, refusal
from protocol.keys import default_unit_id
from sim.rigs import concrete
from sim.scenario import Scenario

if TYPE_CHECKING:
    from agents.cell.security import Profile

DEFAULT_PORT = 7447
RESULT_GRACE_S = 2.0
"""How long a result is still waited for once its manager has ended."""
STANDBY = "manager-standby"
"""The id (and process name) of the standby manager of `netfusion up --standby`."""
_log = logging.getLogger("netfusion.cell")
CELL_FILE = "cell.json"
"""In the run folder: the router's endpoint, the key root and the pid of the cell's owner."""


@dataclass
class CellOutcome:
    """What `netfusion up --json` writes."""

    success: bool
    reason: str
    iterations: int
    final_distance_mm: float | None
    """Ground-truth distance of the tool to the goal when the servo said done."""
    wall_time_s: float
    axis_offset_mm: float | None = None
    """Ground-truth distance of the tool from the target's vertical axis when the servo said
    done: what decides a peg insertion, whatever point of the tool the cameras track."""
    peg_inserted: bool | None = None
    """From ground truth, where the scenario inserts a peg."""
    contractors: list[dict[str, object]] = field(default_factory=list)
    events: list[dict[str, object]] = field(default_factory=list)
    recording: str | None = None
    run_dir: str = ""
    exit_codes: dict[str, int | None] = field(default_factory=dict)
    code: str | None = None
    """The task result's code (protocol.TaskCode); None without a result."""
    sigma_mm: float | None = None
    """The 1-sigma the servo stated for the final position error, where its criterion fired."""
    verified: bool = False
    iteration_s: float | None = None
    """Mean time between the servo's steps (measure, fuse, move), as the watcher heard them."""
    crashed: list[str] = field(default_factory=list)
    """The processes of the cell that ended on their own with an error, and how."""

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)


class Watcher:
    """Collects telemetry, the result and ground truth published by the cell."""

    def __init__(self, on_telemetry: Callable[[Telemetry], None] | None = None,
                 task_id: str | None = None) -> None:
        """`task_id` None: any task's messages (a cell of one task), else only that task's."""
        self.on_telemetry = on_telemetry
        self.task_id = task_id
        self.ended_s: float | None = None  # monotonic time the result came
        self.result: TaskResult | None = None
        self.truth: Truth | None = None  # the last heard: for watching, never for evaluation
        self.truths = TruthLedger()
        self.last_step: FusionStep | None = None  # the done step, else the last one heard
        self.step_times: list[float] = []  # monotonic arrival of each servo step
        self.contractors: list[dict[str, object]] = []
        self.alive: set[str] = set()
        self.done = threading.Event()
        self.lock = threading.Lock()

    def sample(self, sample: zenoh.Sample) -> None:
        if (msg := _decoded(sample)) is not None:
            self.take(msg)

    def take(self, msg: Telemetry | TaskResult | Truth | FusionStep) -> None:
        """Keep a message; one of another task than the watched one is not this task's."""
        if self.task_id is not None and not isinstance(msg, Truth) and msg.task_id != self.task_id:
            return
        with self.lock:
            if isinstance(msg, Truth):
                self.truth = msg
                self.truths.add(msg)
            elif isinstance(msg, FusionStep):
                self.step_times.append(time.monotonic())
                if self.last_step is None or self.last_step.decision != "done":
                    self.last_step = msg
            elif isinstance(msg, Telemetry):
                if not self.contractors or self.contractors[-1]["ids"] != list(msg.contractors):
                    self.contractors.append({"iteration": msg.iteration, "ids": list(msg.contractors)})
                if self.on_telemetry:
                    self.on_telemetry(msg)
            else:
                self.result = msg
                self.ended_s = time.monotonic()
                self.done.set()

    @property
    def truth_at_end(self) -> Truth | None:
        """The truth of the step where the servo said done (before any insertion), else of its
        last step; None when that truth was not heard."""
        with self.lock:
            return None if self.last_step is None else self.truths.of_step(self.last_step)

    @property
    def peg_inserted(self) -> bool:
        """Whether the robot that served the task reported the peg in the hole."""
        with self.lock:
            return self.last_step is not None and self.truths.any_inserted(self.last_step.world_id)

    def presence(self, sample: zenoh.Sample) -> None:
        with self.lock:
            key = str(sample.key_expr)
            (self.alive.add if sample.kind == zenoh.SampleKind.PUT else self.alive.discard)(key)


def _decoded(sample: zenoh.Sample) -> Telemetry | TaskResult | Truth | FusionStep | None:
    """The message, if it decodes and its key admits its kind and sender (a Truth put on a
    manager's key is refused and logged, not taken for the ground truth)."""
    key = str(sample.key_expr)
    try:
        msg = decode(sample.payload.to_bytes(), (Telemetry, TaskResult, Truth, FusionStep))
    except ProtocolError:
        return None
    keys = keys_of(key)
    why = refusal(keys, key, msg.kind, msg.sender) if keys else f"{key} is no key of a cell"
    if why:
        _log.warning("rejected message on %s: %s", key, why)
        return None
    return msg


class TaskWatchers:
    """One watcher per task of a cell, fed from one set of subscriptions (each sample decoded
    once); ground truth goes to every one (each joins it by its own steps' world)."""

    def __init__(self, task_ids: Sequence[str]) -> None:
        self.by_task = {t: Watcher(task_id=t) for t in task_ids}
        self.alive: set[str] = set()
        self.lock = threading.Lock()

    def sample(self, sample: zenoh.Sample) -> None:
        if (msg := _decoded(sample)) is None:
            return
        if isinstance(msg, Truth):
            for w in self.by_task.values():
                w.take(msg)
        elif (w := self.by_task.get(msg.task_id)) is not None:
            w.take(msg)

    def presence(self, sample: zenoh.Sample) -> None:
        with self.lock:
            key = str(sample.key_expr)
            (self.alive.add if sample.kind == zenoh.SampleKind.PUT else self.alive.discard)(key)


def write_scenario(scenario: Scenario, run_dir: Path) -> Path:
    path = run_dir / "scenario.yaml"
    path.write_text(yaml.safe_dump(scenario.model_dump(mode="json"), sort_keys=False), encoding="utf-8")
    return path


def pick_port(port: int | None, claimed: Collection[int] = ()) -> int:
    """The requested port, else the embedded default unless a socket holds it or a live cell
    has `claimed` it (its router may not listen yet), else any free port. Connections of an
    ended cell in TIME_WAIT do not hold a port (see `port_in_use`)."""
    if port is not None:
        return port
    if DEFAULT_PORT not in claimed and not port_in_use("127.0.0.1", DEFAULT_PORT):
        return DEFAULT_PORT
    return free_tcp_port()


SECURE_PROFILE_DIR = "profile"
"""In the run folder of a secure cell: its profile (TLS certificates, credentials, access control)."""


def secure_profile(scenario: Scenario, run_dir: Path, root: str, port: int) -> Profile:
    """A fresh secure profile for this cell on loopback: mutual TLS, one identity per role and
    one per sensor unit, deny-by-default access control generated for the cell's keys."""
    from agents.cell.security import ProfileOptions, write_profile

    units = tuple(default_unit_id(cam.id) for cam in scenario.cameras)
    opts = ProfileOptions(root=root, port=port, tls=True, mutual=True, units=units)
    return write_profile(run_dir / SECURE_PROFILE_DIR, opts, overwrite=True)


def run_cell(
    scenario: Scenario,
    run_dir: Path,
    *,
    port: int | None = None,
    root: str = "nf",
    record: bool = True,
    timeout_s: float | None = None,
    on_telemetry: Callable[[Telemetry], None] | None = None,
    during: Callable[[Cell, Watcher], None] | None = None,
    task_id: str | None = None,
    sim_args: Sequence[str] = (),
    secure: bool = False,
    before_manager: Callable[[Cell, set[str], str], None] | None = None,
    standby: bool = False,
    cancel: threading.Event | None = None,
) -> CellOutcome:
    """Start router, recorder, sim, one sensor unit per camera and the manager (its task
    `task_id`, else the manager's default); wait for the task's result; end every process (the
    recorder last, so the recording is complete). `secure`: on a fresh secure profile written
    into the run folder (see `secure_profile`). `before_manager(cell, alive keys, scenario
    file)` may start more processes of the cell (the live view) before the task begins.
    `standby`: a standby manager (`STANDBY`) follows the manager, ready to take its task over.
    Setting `cancel` (from another thread) ends the cell without waiting for the result."""
    watcher = Watcher(on_telemetry)
    with _StandingCell(scenario, run_dir, port=port, root=root, record=record, secure=secure,
                       watch=(watcher.sample, watcher.presence, watcher.alive),
                       sim_args=sim_args) as cell:
        if before_manager is not None:
            before_manager(cell.cell, watcher.alive, cell.scenario_file)
        if standby:
            cell.start_standby()
        cell.start_manager(["--scenario", cell.scenario_file, *(["--task", task_id] if task_id else [])])
        if during is not None:
            during(cell.cell, watcher)
        awaited = _await_result(watcher, cell.cell, cell.limit(timeout_s), cancel)
        cell.stop()
    return _outcome(watcher, cell, awaited, timeout_s, cell.t0)


def run_tasks(
    scenario: Scenario,
    run_dir: Path,
    tasks: Sequence[TaskSetUp],
    *,
    port: int | None = None,
    root: str = "nf",
    timeout_s: float | None = None,
    on_task: Callable[[int, CellOutcome, Truth | None], None] | None = None,
    cancel: threading.Event | None = None,
) -> list[CellOutcome]:
    """One cell for several tasks: router, recorder, sim and units start once, and one manager
    runs the tasks in turn, resetting the robot to each one's set-up (a fresh world, a new
    world id) before it; one recording marks each task by its id. A task's wall time runs
    from the end of the one before (the first's holds the cell's start-up). A task without a
    result within its limit ends the cell: the tasks after it have none. `on_task` hears each
    task as it ends (its outcome as far as known then, and the truth where the servo said
    done); the list returned is final (how the cell's processes ended is known only then).
    Setting `cancel` (from another thread) ends the cell at once: its tasks not yet ended
    have no result."""
    if not tasks:
        raise ValueError("a cell of tasks needs at least one task")
    watchers = TaskWatchers([t.task_id for t in tasks])
    with _StandingCell(scenario, run_dir, port=port, root=root, record=True,
                       watch=(watchers.sample, watchers.presence, watchers.alive)) as cell:
        task_file = run_dir / "tasks.json"
        # The manager reads it back with the same adapter (a task may carry a target hint).
        task_file.write_bytes(TypeAdapter(list[TaskSetUp]).dump_json(list(tasks), indent=2))
        # The manager's first word is a reset: the robot must be there to take it.
        _await(cell.watch[2], cell.cell.net.keys.alive("sim", "sim"), cell.limit(timeout_s))
        cell.start_manager(["--scenario", cell.scenario_file, "--tasks", str(task_file)])
        ended: list[Awaited] = []
        since = cell.t0
        for i, task in enumerate(tasks):
            watcher = watchers.by_task[task.task_id]
            ended.append(_await_result(watcher, cell.cell, cell.limit(timeout_s), cancel))
            if on_task is not None:
                on_task(i, _outcome(watcher, cell, ended[-1], timeout_s, since), watcher.truth_at_end)
            since = watcher.ended_s or since
            if ended[-1] is not Awaited.RESULT:
                break
        cell.stop()
    outcomes, since = [], cell.t0
    for i, task in enumerate(tasks):
        w = watchers.by_task[task.task_id]
        outcomes.append(_outcome(w, cell, ended[i] if i < len(ended) else Awaited.NOT_REACHED, timeout_s,
                                 since))
        since = w.ended_s or since
    return outcomes


class _StandingCell:
    """The processes of one cell but its manager, started on entering, with the watcher's
    subscriptions; `stop` ends the manager, the agents, then the recorder."""

    def __init__(self, scenario: Scenario, run_dir: Path, *, port: int | None, root: str,
                 record: bool, watch: tuple[Callable, Callable, set[str]],
                 sim_args: Sequence[str] = (), secure: bool = False) -> None:
        # One cell, one rig: random views are drawn from the scenario's seed and written into the
        # run's scenario as concrete cameras, so the run repeats from its folder.
        self.scenario = concrete(scenario)
        self.run_dir, self.root, self.port, self.watch = run_dir, root, port, watch
        self.sim_args = list(sim_args)  # e.g. its views served as IP cameras
        self.recording = run_dir / "recording.mcap" if record else None
        self.exit_codes: dict[str, int | None] = {}
        self.crashed: list[str] = []
        self.t0 = time.monotonic()
        self.secure = secure

    def __enter__(self) -> _StandingCell:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.scenario_file = str(write_scenario(self.scenario, self.run_dir))
        port = pick_port(self.port)
        profile = secure_profile(self.scenario, self.run_dir, self.root, port) if self.secure else None
        self._cell = Cell({}, root=self.root, port=port, log_dir=self.run_dir / "logs",
                          profile=profile)
        self.cell = self._cell.__enter__()
        try:
            self._start()
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def _start(self) -> None:
        cell, (on_sample, on_presence, alive) = self.cell, self.watch
        # where the cell listens, for whoever reads the run folder (the router is up now)
        write_cell(self.run_dir / CELL_FILE, CellEntry(
            endpoint=cell.endpoint, root=self.root, pid=os.getpid(), started=time.time(),
            run_dir=str(self.run_dir)))
        k = cell.net.keys
        self._session_cm = open_session(cell.net)
        self.session = self._session_cm.__enter__()
        wait_connected(self.session, 10.0)
        self.subs = [
            self.session.declare_subscriber(k.pattern("manager_telemetry"), on_sample),
            self.session.declare_subscriber(k.pattern("manager_result"), on_sample),
            self.session.declare_subscriber(k.sim_truth(), on_sample),
            self.session.declare_subscriber(k.pattern("manager_fusion"), on_sample),
            self.session.liveliness().declare_subscriber(k.alive_all(), on_presence, history=True),
        ]
        if self.recording is not None:
            cell.start("recorder", ["record", "--out", str(self.recording), "--overwrite"])
            _await(alive, k.alive("recorder", "recorder"), 15.0)
        cell.start("sim", ["sim", "--scenario", self.scenario_file, *self.sim_args])
        for cam in self.scenario.cameras:
            cell.start(f"sensor-{cam.id}", ["sensor", cam.id, "--scenario", self.scenario_file])

    def start_manager(self, args: list[str]) -> None:
        self.cell.start("manager", ["manager", *args])

    def start_standby(self) -> None:
        """The standby manager, once it follows (its token is up): it hears the task from its
        start."""
        self.cell.start(STANDBY, ["manager", "--scenario", self.scenario_file, "--id", STANDBY,
                                  "--standby", "manager"])
        _await(self.watch[2], self.cell.net.keys.alive("manager", STANDBY), 15.0)

    def limit(self, timeout_s: float | None) -> float:
        """How long one task's result is waited for."""
        return timeout_s or self.scenario.contracts.task_deadline_s + 30.0

    def stop(self) -> None:
        cell = self.cell
        self.crashed = _crashed(cell)
        for name in _managers(cell):
            with contextlib.suppress(subprocess.TimeoutExpired):
                # let it cancel its contracts (a standby that never took over waits on)
                cell.process(name).wait(5.0 if name == "manager" else 0.0)
        self.exit_codes.update(cell.stop_together(
            [n for n in cell.names if n not in ("recorder", Cell.ROUTER)]))
        if "recorder" in cell.names:
            self.exit_codes["recorder"] = cell.stop("recorder")

    def __exit__(self, *exc: object) -> None:
        for sub in getattr(self, "subs", []):
            sub.undeclare()
        if hasattr(self, "_session_cm"):
            self._session_cm.__exit__(None, None, None)
        self._cell.__exit__(None, None, None)


def _outcome(watcher: Watcher, cell: _StandingCell, awaited: Awaited, timeout_s: float | None,
             since_s: float) -> CellOutcome:
    """A task's outcome from what its watcher heard and how the cell ended."""
    result, truth = watcher.result, watcher.truth_at_end
    distance = axis = None
    if truth is not None:
        distance = float(np.linalg.norm(np.subtract(truth.tcp_mm, truth.goal_mm)))
        axis = float(np.linalg.norm(np.subtract(truth.tcp_mm, truth.goal_mm)[:2]))
    crashed = cell.crashed
    if result is None:
        if crashed or awaited in (Awaited.RESULT, Awaited.SIM_CRASHED):
            reason = "no task result"
        elif awaited is Awaited.NOT_REACHED:
            reason = "no task result: an earlier task of its cell ended the cell"
        elif awaited is Awaited.CANCELLED:
            reason = "no task result: the cell was stopped before it came"
        elif awaited is Awaited.MANAGER_ENDED:
            reason = f"no task result heard; the manager ended (waited {RESULT_GRACE_S:g} s more)"
        else:
            reason = f"no task result within {cell.limit(timeout_s):g} s"
        success, iterations, events = False, 0, []
        code, sigma, verified = None, None, False
    else:
        code, sigma, verified = result.code, result.sigma_mm, result.verified
        reason, success, iterations = result.reason, result.success, result.iterations
        events = [e.model_dump(mode="json") for e in result.events]
    if crashed:
        reason = f"{reason}; {'; '.join(crashed)}"
    return CellOutcome(
        success=success,
        reason=reason,
        iterations=iterations,
        final_distance_mm=distance,
        wall_time_s=(watcher.ended_s or time.monotonic()) - since_s,
        axis_offset_mm=axis,
        peg_inserted=watcher.peg_inserted if cell.scenario.insert_peg else None,
        contractors=watcher.contractors,
        events=events,
        recording=None if cell.recording is None else str(cell.recording),
        run_dir=str(cell.run_dir),
        exit_codes=cell.exit_codes,
        code=None if code is None else str(code),
        sigma_mm=sigma,
        verified=verified,
        iteration_s=_mean_interval(watcher.step_times),
        crashed=list(crashed),
    )


def _mean_interval(times: Sequence[float]) -> float | None:
    """The mean spacing of `times`; None for fewer than two."""
    return (times[-1] - times[0]) / (len(times) - 1) if len(times) >= 2 else None


class Awaited(StrEnum):
    """How the wait for a task's result ended."""

    RESULT = "result"
    TIMEOUT = "timeout"
    SIM_CRASHED = "sim crashed"
    MANAGER_ENDED = "manager ended"
    """Every manager ended and no result reached the watcher."""
    NOT_REACHED = "not reached"
    """A task of a cell of tasks after one that ended the cell."""
    CANCELLED = "cancelled"
    """Whoever ran the cell stopped it before the result came."""


def _await_result(watcher: Watcher, cell: Processes, limit_s: float,
                  cancel: threading.Event | None = None) -> Awaited:
    """Wait for the task's result; give up early when the sim crashed (not when it was
    stopped by a signal): without the robot no task can end well, and waiting for the
    manager's deadlines would only hide why. A manager that ended has sent every result it
    will: its last one is waited for a moment (it may still be on its way). `cancel` set ends
    the wait within 0.2 s."""
    deadline = time.monotonic() + limit_s
    while not watcher.done.wait(min(0.2, max(deadline - time.monotonic(), 0.0))):
        if cancel is not None and cancel.is_set():
            return Awaited.CANCELLED
        code = cell.process("sim").poll() if "sim" in cell.names else None
        if code is not None and code > 0:
            return Awaited.SIM_CRASHED
        if time.monotonic() >= deadline:
            return Awaited.TIMEOUT
        managers = _managers(cell)
        if managers and all(cell.process(n).poll() is not None for n in managers):
            return Awaited.RESULT if watcher.done.wait(RESULT_GRACE_S) else Awaited.MANAGER_ENDED
    return Awaited.RESULT


def _crashed(cell: Processes) -> list[str]:
    """Agents that ended on their own with an error code before the cell was stopped, each
    with the last line of its log (a manager that failed its task exits 1 after its result)."""
    out = []
    for name in cell.names:
        code = cell.process(name).poll()
        if name not in (*_managers(cell), Cell.ROUTER) and code is not None and code > 0:
            out.append(f"{name} exited with code {code}:{cell.log_tail(name, 1)}")
    return out


def _managers(cell: Processes) -> list[str]:
    """The cell's manager processes: the manager, and its standby if one runs."""
    return [n for n in cell.names if n in ("manager", STANDBY)]


def _await(alive: set[str], key: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while key not in alive and time.monotonic() < deadline:
        time.sleep(0.02)
