"""Run one whole cell as separate processes and watch it: the shell behind `netfusion up`.

The effective scenario is written into the run folder and every process reads that file, so a
run can be repeated from its folder alone.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import threading
import time
from collections.abc import Callable, Collection
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import yaml
import zenoh

from agents.launcher import Cell, Processes, free_tcp_port, port_in_use
from agents.truth_ledger import TruthLedger
from agents.zenoh_session import CellEntry, open_session, wait_connected, write_cell
from netfusion.rigs import concrete
from netfusion.scenario import Scenario
from protocol import FusionStep, TaskResult, Telemetry, Truth
from protocol.base import ProtocolError
from protocol.codec import decode

DEFAULT_PORT = 7447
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

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)


class Watcher:
    """Collects telemetry, the result and ground truth published by the cell."""

    def __init__(self, on_telemetry: Callable[[Telemetry], None] | None = None) -> None:
        self.on_telemetry = on_telemetry
        self.result: TaskResult | None = None
        self.truth: Truth | None = None  # the last heard: for watching, never for evaluation
        self.truths = TruthLedger()
        self.last_step: FusionStep | None = None  # the done step, else the last one heard
        self.contractors: list[dict[str, object]] = []
        self.alive: set[str] = set()
        self.done = threading.Event()
        self.lock = threading.Lock()

    def sample(self, sample: zenoh.Sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), (Telemetry, TaskResult, Truth, FusionStep))
        except ProtocolError:
            return
        with self.lock:
            if isinstance(msg, Truth):
                self.truth = msg
                self.truths.add(msg)
            elif isinstance(msg, FusionStep):
                if self.last_step is None or self.last_step.decision != "done":
                    self.last_step = msg
            elif isinstance(msg, Telemetry):
                if not self.contractors or self.contractors[-1]["ids"] != list(msg.contractors):
                    self.contractors.append({"iteration": msg.iteration, "ids": list(msg.contractors)})
                if self.on_telemetry:
                    self.on_telemetry(msg)
            else:
                self.result = msg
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
) -> CellOutcome:
    """Start router, recorder, sim, one sensor unit per camera and the manager; wait for the
    task's result; end every process (the recorder last, so the recording is complete)."""
    # One cell, one rig: random views are drawn from the scenario's seed and written into the
    # run's scenario as concrete cameras, so the run repeats from its folder.
    scenario = concrete(scenario)
    run_dir.mkdir(parents=True, exist_ok=True)
    scenario_file = str(write_scenario(scenario, run_dir))
    recording = run_dir / "recording.mcap" if record else None
    watcher = Watcher(on_telemetry)
    t0 = time.monotonic()
    limit = timeout_s or scenario.contracts.task_deadline_s + 30.0
    exit_codes: dict[str, int | None] = {}
    with Cell({}, root=root, port=pick_port(port), log_dir=run_dir / "logs") as cell:
        # where the cell listens, for whoever reads the run folder (the router is up now)
        write_cell(run_dir / CELL_FILE, CellEntry(
            endpoint=cell.endpoint, root=root, pid=os.getpid(), started=time.time(), run_dir=str(run_dir)
        ))
        k = cell.net.keys
        with open_session(cell.net) as session:
            wait_connected(session, 10.0)
            subs = [
                session.declare_subscriber(k.pattern("manager_telemetry"), watcher.sample),
                session.declare_subscriber(k.pattern("manager_result"), watcher.sample),
                session.declare_subscriber(k.sim_truth(), watcher.sample),
                session.declare_subscriber(k.pattern("manager_fusion"), watcher.sample),
                session.liveliness().declare_subscriber(k.alive_all(), watcher.presence, history=True),
            ]
            if recording is not None:
                cell.start("recorder", ["record", "--out", str(recording), "--overwrite"])
                _await(watcher, k.alive("recorder", "recorder"), 15.0)
            cell.start("sim", ["sim", "--scenario", scenario_file])
            for cam in scenario.cameras:
                cell.start(f"sensor-{cam.id}", ["sensor", cam.id, "--scenario", scenario_file])
            cell.start("manager", ["manager", "--scenario", scenario_file])
            if during is not None:
                during(cell, watcher)
            finished = _await_result(watcher, cell, limit)
            crashed = _crashed(cell)
            with contextlib.suppress(subprocess.TimeoutExpired):
                cell.process("manager").wait(5.0)  # let it cancel its contracts
            for name in cell.names:
                if name not in ("recorder", Cell.ROUTER):
                    exit_codes[name] = cell.stop(name)
            if "recorder" in cell.names:
                exit_codes["recorder"] = cell.stop("recorder")
            for s in subs:
                s.undeclare()
    result, truth = watcher.result, watcher.truth_at_end
    distance = axis = None
    if truth is not None:
        distance = float(np.linalg.norm(np.subtract(truth.tcp_mm, truth.goal_mm)))
        axis = float(np.linalg.norm(np.subtract(truth.tcp_mm, truth.goal_mm)[:2]))
    if result is None:
        timed_out = not finished and not crashed
        reason = f"no task result within {limit:g} s" if timed_out else "no task result"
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
        wall_time_s=time.monotonic() - t0,
        axis_offset_mm=axis,
        peg_inserted=watcher.peg_inserted if scenario.insert_peg else None,
        contractors=watcher.contractors,
        events=events,
        recording=None if recording is None else str(recording),
        run_dir=str(run_dir),
        exit_codes=exit_codes,
        code=None if code is None else str(code),
        sigma_mm=sigma,
        verified=verified,
    )


def _await_result(watcher: Watcher, cell: Processes, limit_s: float) -> bool:
    """Wait for the task's result; give up early when the sim crashed (not when it was
    stopped by a signal): without the robot no task can end well, and waiting for the
    manager's deadlines would only hide why."""
    deadline = time.monotonic() + limit_s
    while not watcher.done.wait(min(0.2, max(deadline - time.monotonic(), 0.0))):
        code = cell.process("sim").poll() if "sim" in cell.names else None
        if (code is not None and code > 0) or time.monotonic() >= deadline:
            return False
    return True


def _crashed(cell: Processes) -> list[str]:
    """Agents that ended on their own with an error code before the cell was stopped, each
    with the last line of its log (a manager that failed its task exits 1 after its result)."""
    out = []
    for name in cell.names:
        code = cell.process(name).poll()
        if name not in ("manager", Cell.ROUTER) and code is not None and code > 0:
            out.append(f"{name} exited with code {code}:{cell.log_tail(name, 1)}")
    return out


def _await(watcher: Watcher, key: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while key not in watcher.alive and time.monotonic() < deadline:
        time.sleep(0.02)
