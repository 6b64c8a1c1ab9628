"""The fault matrix: every fault a camera, a sensor unit or a unit's process can show, at the
start of the task and mid-task, in a cell of three contractors and one spare (real processes,
a real router, the kinematic world). Every run must end within its deadline, with success or
with the clear reason that fewer than two usable cameras remain.

One run per cell under pytest; `python -m tests.agents.cell.test_fault_matrix --runs N` runs every cell N
times and prints the success rate per cell as a Markdown table.
"""

from __future__ import annotations

import argparse
import os
import signal
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from agents.cell.launcher import Cell
from agents.cell.runner import CellOutcome, Watcher
from agents.cli.inject import parse_params
from agents.io.zenoh_session import open_session, wait_connected
from protocol import CameraFault, SensorFault, Stamper
from protocol.codec import encode
from protocol.keys import Keys
from sim.scenario import ScriptedFault
from tests.agents.cell.test_cell import cell, records, scenario_file, wait_iteration, with_changes
from tests.agents.cell.test_faults_runtime import (
    CAMERA_FAULTS,
    FEWER_THAN_TWO,
    SENSOR_FAULTS,
    assert_ended_well,
    first_contractor,
)

pytestmark = pytest.mark.cell  # every test here starts processes of a cell

SCENARIO = "matrix_four.yaml"
AT_START_CAMERA = "cam-xz"
"""The camera hit at the start: its unit has not bid yet, so a fault there shapes the tender."""
MID_ITERATION = 3
PROCESS_SIGNALS = {"sigkill": signal.SIGKILL, "sigstop": signal.SIGSTOP, "sigterm": signal.SIGTERM}
"""SIGTERM makes a unit close its Zenoh session (its token goes at once); SIGSTOP freezes it
with the session open, noticed at the lease or the measurement deadline."""
LOST_KINDS = {"leave", "cancel", "failure", "timeout", "innovation"}


@dataclass(frozen=True)
class Case:
    level: str  # camera, sensor or process
    fault: str
    timing: str  # start or mid

    @property
    def name(self) -> str:
        return f"{self.level}-{self.fault}-{self.timing}"


def all_cases() -> list[Case]:
    faults = [("camera", f) for f in sorted(CAMERA_FAULTS) if f != "clear"]
    faults += [("sensor", f) for f in sorted(SENSOR_FAULTS)]
    faults += [("process", f) for f in PROCESS_SIGNALS]
    return [Case(level, fault, timing) for level, fault in faults for timing in ("start", "mid")]


def signal_unit(cell_: Cell, watcher: Watcher, unit: str, signum: int) -> None:
    """Signal a unit's process by PID; a stopped one is continued once the task has ended, so
    that it can be reaped."""
    process = cell_.process(f"sensor-{unit.removeprefix('unit-')}")
    os.kill(process.pid, signum)
    if signum == signal.SIGSTOP:
        def resume() -> None:
            watcher.done.wait()
            if process.poll() is None:
                os.kill(process.pid, signal.SIGCONT)

        threading.Thread(target=resume, name="sigcont", daemon=True).start()


def wait_contracted(watcher: Watcher, timeout_s: float = 60.0) -> str:
    """The first contractor as soon as telemetry names one (early telemetry may name none)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not watcher.done.is_set():
        with watcher.lock:
            if watcher.contractors and watcher.contractors[-1]["ids"]:
                return str(watcher.contractors[-1]["ids"][0])
        time.sleep(0.02)
    raise AssertionError("no contractor named before the task ended")


def publish_fault(
    session: zenoh.Session, keys: Keys, level: str, unit: str, fault: str, params: dict[str, float]
) -> None:
    """What `netfusion inject` sends, from a session already open: to the unit's camera (camera
    level) or to the unit itself (sensor level)."""
    stamper = Stamper("matrix")
    if level == "camera":
        camera = unit.removeprefix("unit-")
        msg = stamper.make(CameraFault, camera_id=camera, fault=fault, params=params)
        session.put(keys.cam_fault(camera), encode(msg))
    else:
        msg = stamper.make(SensorFault, unit_id=unit, fault=fault, params=params)
        session.put(keys.sensor_fault(unit), encode(msg))


def run_case(case: Case, run_dir: Path) -> tuple[CellOutcome, dict[str, object]]:
    """One cell with the case's fault; what was hit (unit, wall-clock stamp, exit code)."""
    scenario = scenario_file(SCENARIO)
    hit: dict[str, object] = {}
    if case.level == "camera" and case.timing == "start":
        params = parse_params(CAMERA_FAULTS[case.fault])
        scripted = ScriptedFault(camera=AT_START_CAMERA, fault=case.fault, params=params)
        scenario = with_changes(scenario, faults=[scripted.model_dump()])
        hit["unit"] = f"unit-{AT_START_CAMERA}"

    def during(cell_: Cell, watcher: Watcher) -> None:
        if case.level == "camera" and case.timing == "start":
            return
        # Opened before the wait: a fault must land at once, not after a process has started.
        with open_session(cell_.net) as session:
            assert wait_connected(session, 10.0)
            if case.timing == "mid":
                assert wait_iteration(watcher, MID_ITERATION), "the task ended before the fault"
                unit = first_contractor(watcher)
            elif case.level == "process":
                unit = wait_contracted(watcher)
            else:
                unit = f"unit-{AT_START_CAMERA}"  # before its first measurement
            hit["unit"], hit["ns"] = unit, time.time_ns()
            if case.level == "process":
                signal_unit(cell_, watcher, unit, PROCESS_SIGNALS[case.fault])
            else:
                table = CAMERA_FAULTS if case.level == "camera" else SENSOR_FAULTS
                params = parse_params(table[case.fault])
                publish_fault(session, cell_.net.keys, case.level, unit, case.fault, params)

    return cell(scenario, run_dir, during=during), hit


def assert_fault_landed(case: Case, out: CellOutcome, hit: dict[str, object]) -> None:
    """The fault really reached the cell, and mid-task faults came before the result."""
    unit = str(hit["unit"])
    run_dir = Path(out.run_dir)
    if case.level == "camera" and case.timing == "start":
        sim_log = (run_dir / "logs" / "sim.log").read_text(encoding="utf-8")
        assert f"scripted fault {case.fault} on {AT_START_CAMERA} at 0" in sim_log, sim_log[-500:]
        return
    rec = Path(str(out.recording))
    if case.level == "process":
        code = out.exit_codes[f"sensor-{unit.removeprefix('unit-')}"]
        expected = {"sigkill": -signal.SIGKILL, "sigterm": 0}.get(case.fault)
        assert expected is None or code == expected, code
        lost = {e["unit_id"] for e in out.events if e["kind"] in LOST_KINDS}
        assert unit in lost or not out.success, (unit, out.events)
    else:
        key = f"/cam/{unit.removeprefix('unit-')}/fault" if case.level == "camera" else (
            f"/sensor/{unit}/fault"
        )
        faults = records(rec, key)
        assert [f["fault"] for f in faults] == [case.fault], faults
        hit["ns"] = faults[0]["stamp_ns"]
    if case.timing == "mid":
        result = records(rec, "/result")
        assert result and result[0]["stamp_ns"] > int(str(hit["ns"])), "the fault came after the task"


# The whole matrix takes several minutes; by default the suite runs the faults at the start
# (faults mid-task are also covered one by one in test_faults_runtime.py) for the failures that
# need the spare or a dropped view. NETFUSION_FULL_MATRIX=1 runs every cell.
DEFAULT_CASES = {"camera-drift-start", "camera-noisy-start", "camera-dead-start", "process-sigstop-start"}
CASES = [
    c for c in all_cases() if os.environ.get("NETFUSION_FULL_MATRIX") == "1" or c.name in DEFAULT_CASES
]
KNOWN_BUGS: dict[str, pytest.MarkDecorator] = {}
"""Cases that fail for a known reason, marked xfail with it (none at present)."""


@pytest.mark.parametrize(
    "case", [pytest.param(c, id=c.name, marks=KNOWN_BUGS.get(c.name, ())) for c in CASES]
)
def test_fault_matrix(tmp_path: Path, case: Case) -> None:
    out, hit = run_case(case, tmp_path / "run")
    print(case.name, out.success, out.reason, out.iterations, f"{out.wall_time_s:.1f} s")
    assert_ended_well(out, scenario_file(SCENARIO).contracts.task_deadline_s)
    assert_fault_landed(case, out, hit)


def matrix_table(results: dict[Case, list[CellOutcome]]) -> str:
    """Markdown: successes per (fault, timing); clear 'fewer than two cameras' ends counted apart."""
    def cell_text(outs: list[CellOutcome]) -> str:
        ok = sum(o.success for o in outs)
        clear = sum(not o.success and o.code == FEWER_THAN_TWO for o in outs)
        text = f"{ok}/{len(outs)}"
        return text + (f" (+{clear} fewer than two cameras)" if clear else "")

    rows = ["| level | fault | at start | mid-task |", "|---|---|---|---|"]
    for level, fault in dict.fromkeys((c.level, c.fault) for c in results):
        by_timing = {c.timing: o for c, o in results.items() if (c.level, c.fault) == (level, fault)}
        start, mid = cell_text(by_timing["start"]), cell_text(by_timing["mid"])
        rows.append(f"| {level} | {fault} | {start} | {mid} |")
    return "\n".join(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description="Run the fault matrix N times per cell.")
    parser.add_argument("--runs", type=int, default=2)
    parser.add_argument("--only", default="", help="run the cases whose name contains this")
    args = parser.parse_args()
    results: dict[Case, list[CellOutcome]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for case in (c for c in all_cases() if args.only in c.name):
            for n in range(args.runs):
                try:
                    out, _ = run_case(case, Path(tmp) / f"{case.name}-{n}")
                except AssertionError as e:  # the task ended before a mid-task fault could land
                    print(f"{case.name} run {n}: {e}", flush=True)
                    continue
                results.setdefault(case, []).append(out)
                print(f"{case.name} run {n}: {out.success} {out.reason} ({out.wall_time_s:.1f} s)",
                      flush=True)
            if case.timing == "mid":  # a table so far, so that a cut-short run still reports
                print(matrix_table(complete_rows(results)), flush=True)


def complete_rows(results: dict[Case, list[CellOutcome]]) -> dict[Case, list[CellOutcome]]:
    """The results of faults run at both timings."""
    return {c: o for c, o in results.items()
            if {Case(c.level, c.fault, t) for t in ("start", "mid")} <= results.keys()}


if __name__ == "__main__":
    main()
