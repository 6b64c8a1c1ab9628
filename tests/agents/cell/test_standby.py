"""A standby manager takes a task over when the active manager is SIGKILLed mid-task (real
processes, a real router, the kinematic world): within a second of the liveliness loss, its
servo rebuilt from the active manager's fusion steps, no test move made again, and the task
succeeds. The recording's fusion re-runs bit for bit across the takeover.

One run under pytest; `python -m tests.agents.cell.test_standby --runs 20` repeats it and prints
the successes and the takeover times (min / median / max).
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from agents.cell.launcher import Cell
from agents.cell.runner import STANDBY, CellOutcome, Watcher
from agents.io.runtime import AgentIO
from agents.io.zenoh_session import open_session
from protocol import TaskControl, TaskControlAck
from recordings.check import check_recording
from tests.agents.cell.test_cell import cell, records, scenario_file, wait_iteration, with_changes
from tests.conftest import wait_until

pytestmark = pytest.mark.cell

SCENARIO = "four_cameras.yaml"
KILL_AT_ITERATION = 2
"""Corrections made before the kill: the test moves are behind, a few corrections are left."""
TAKEOVER_LIMIT_MS = 1000.0
MODES = ("in_flight", "after_move")
"""When the manager is killed: as soon as a step that decided a correction is heard (its move
may or may not have run: the standby must tell which), or once a move's telemetry is heard."""


@dataclass
class Takeover:
    outcome: CellOutcome
    killed: bool
    takeover_ms: float | None
    """From the liveliness loss to the standby's first accepted award or move, as it measured."""
    detail: str
    test_decisions: dict[str, int]
    """Test moves each manager's servo decided."""
    test_moves_run: int
    """Servo test moves the robot executed (distinct command ids accepted)."""
    resumed: bool
    """The standby's TaskStart says it continues the active manager's servo."""
    replay_ok: bool
    replay_mismatches: list[str]


def join_late(cell_: Cell, watcher: Watcher, scenario: str) -> bool:
    """Start the standby mid-task: once the manager's test moves are behind, pause it, start
    the standby, which hears none of the steps so far and asks for them (its log says it
    caught up), and resume (False: the task ended first)."""
    corrected, take = threading.Event(), watcher.take

    def on_message(msg) -> None:
        take(msg)
        if getattr(msg, "decision", None) == "correction":
            corrected.set()

    watcher.take = on_message
    if not corrected.wait(60.0) or watcher.done.is_set():
        return False
    with open_session(cell_.net) as session:
        io = AgentIO(session, cell_.net.keys, "inject", "test-pause")

        def control(action: str) -> None:
            got = io.ask(cell_.net.keys.manager_control("manager"),
                         io.make(TaskControl, manager_id="manager", action=action), TaskControlAck,
                         timeout_s=5.0, topic="control")
            assert got and got[0][1].paused is (action == "pause"), got

        control("pause")
        cell_.start(STANDBY, ["manager", "--scenario", scenario, "--id", STANDBY, "--standby", "manager"])
        log = cell_.log_path(STANDBY)
        wait_until(lambda: log.is_file() and "catching up with manager manager: in step" in log.read_text(),
                   20.0, "the late standby to catch up")
        control("resume")
    return True


def run_takeover(run_dir: Path, mode: str = "in_flight", *, late: bool = False) -> Takeover:
    """One cell with a standby; the manager SIGKILLed after KILL_AT_ITERATION corrections, at
    the moment `mode` names. `late`: the standby starts mid-task (`join_late`), and the manager
    is killed at the first correction after it caught up."""
    scenario = with_changes(scenario_file(SCENARIO), contracts={
        **scenario_file(SCENARIO).contracts.model_dump(), "min_move_interval_ms": 10})
    killed: list[bool] = []
    written: list[str] = []

    def kill(cell_: Cell, watcher: Watcher) -> None:
        if late and not join_late(cell_, watcher, written[0]):
            return
        if mode == "after_move":
            if wait_iteration(watcher, KILL_AT_ITERATION):
                cell_.kill("manager")
                killed.append(True)
            return
        pid, heard, take = cell_.process("manager").pid, threading.Event(), watcher.take

        def on_message(msg) -> None:  # on the subscriber's thread: the kill follows the step
            take(msg)
            due = getattr(msg, "decision", None) == "correction" and (
                late or msg.step >= 3 + KILL_AT_ITERATION)
            if due and not heard.is_set():
                os.kill(pid, signal.SIGKILL)
                heard.set()

        watcher.take = on_message
        if heard.wait(60.0) and not watcher.done.is_set():
            killed.append(True)

    out = cell(scenario, run_dir, during=kill, standby=not late,
               before_manager=lambda _cell, _alive, path: written.append(path))
    assert out.recording is not None
    path = Path(out.recording)
    events = [e for e in out.events if e["kind"] == "takeover"]
    timed = [e["elapsed_ms"] for e in events if e.get("elapsed_ms") is not None]
    steps = records(path, "/fusion")
    decisions: dict[str, int] = {}
    for s in steps:
        decisions[s["manager_id"]] = decisions.get(s["manager_id"], 0) + (s["decision"] == "test")
    run: set[str] = set()
    for log in records(path, "/move"):
        request = log.get("request") or {}
        accepted = any(isinstance(r.get("payload"), dict) and r["payload"].get("accepted")
                       for r in log.get("replies", ()))
        if accepted and request.get("test_move") and request.get("step") is not None:
            run.add(request["command_id"])
    starts = records(path, "/task")
    report = check_recording(path)
    return Takeover(
        outcome=out,
        killed=bool(killed),
        takeover_ms=timed[0] if timed else None,
        detail="; ".join(e["detail"] for e in events),
        test_decisions=decisions,
        test_moves_run=len(run),
        resumed=any(s["manager_id"] == STANDBY and s.get("resumes") == "manager" for s in starts),
        replay_ok=report.ok,
        replay_mismatches=report.mismatches[:3],
    )


def assert_taken_over(t: Takeover) -> None:
    out = t.outcome
    assert t.killed, "the task ended before the manager could be killed"
    assert out.success, f"{out.reason} ({t.detail})"
    assert t.resumed, f"the standby did not resume the manager's servo: {t.detail}"
    assert t.takeover_ms is not None and t.takeover_ms < TAKEOVER_LIMIT_MS, t.detail
    assert t.test_decisions.get(STANDBY, 0) == 0, f"test moves made again: {t.test_decisions}"
    assert t.test_moves_run == t.test_decisions.get("manager", 0) == 3, (
        f"test moves run {t.test_moves_run}, decided {t.test_decisions}")
    assert t.replay_ok, t.replay_mismatches


def test_standby_started_mid_task_catches_up_and_takes_over_a_killed_manager(tmp_path: Path) -> None:
    """The standby starts after the test moves (the manager paused meanwhile): it catches up
    from the manager's history, and takes over with no test move made again."""
    t = run_takeover(tmp_path / "run", "in_flight", late=True)
    print(f"takeover {t.takeover_ms} ms; {t.detail}; {t.outcome.reason}; "
          f"{t.outcome.wall_time_s:.1f} s")
    assert_taken_over(t)


def main() -> None:
    parser = argparse.ArgumentParser(description="SIGKILL the active manager mid-task N times.")
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--late", action="store_true", help="the standby starts mid-task")
    args = parser.parse_args()
    good, times, failures = 0, [], []
    with tempfile.TemporaryDirectory() as tmp:
        for n in range(args.runs):
            t0 = time.monotonic()
            mode = MODES[n % len(MODES)]
            t = run_takeover(Path(tmp) / f"run-{n}", mode, late=args.late)
            try:
                assert_taken_over(t)
                good += 1
            except AssertionError as e:
                failures.append(f"run {n}: {e}")
            if t.takeover_ms is not None:
                times.append(t.takeover_ms)
            print(f"run {n} ({mode}): success {t.outcome.success}, takeover {t.takeover_ms} ms, "
                  f"test decisions {t.test_decisions}, test moves run {t.test_moves_run}, "
                  f"replay {t.replay_ok}; {t.detail} ({time.monotonic() - t0:.1f} s)", flush=True)
    print(f"{good}/{args.runs} runs taken over well")
    if times:
        print(f"takeover ms: min {min(times):.0f}, median {statistics.median(times):.0f}, "
              f"max {max(times):.0f}")
    for line in failures:
        print(line)


if __name__ == "__main__":
    main()
