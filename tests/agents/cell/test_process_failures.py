"""Processes of a running cell that freeze, die or come back: a frozen contractor, the manager,
the sim, the recorder and the router; and a unit that bids well and then reports garbage.
Real processes over a real router, the kinematic world, three contractors and one spare."""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path

import pytest
import zenoh

from agents.cell.launcher import Cell
from agents.cell.runner import Watcher
from agents.io.zenoh_session import open_session, wait_connected
from protocol import TaskCode
from tests.agents.cell.test_cell import cell, records, scenario_file, wait_iteration, with_changes
from tests.agents.cell.test_fault_matrix import SCENARIO, publish_fault, signal_unit
from tests.agents.cell.test_faults_runtime import FEWER_THAN_TWO, assert_ended_well, first_contractor
from tests.conftest import wait_until

pytestmark = pytest.mark.cell  # every test here starts processes of a cell

MID = 3
NOTICE_LIMIT_S = 2.0  # the lease (lease_ms) and the manager's measurement deadline


def deadline_s() -> float:
    return scenario_file(SCENARIO).contracts.task_deadline_s


def watch_events(watcher: Watcher, unit: str, kinds: set[str]) -> dict[str, float]:
    """Monotonic time at which telemetry first reported each of `kinds` for `unit`."""
    seen: dict[str, float] = {}
    previous = watcher.on_telemetry

    def hook(t) -> None:
        if previous:
            previous(t)
        for e in t.events:
            if e.unit_id == unit and e.kind in kinds:
                seen.setdefault(str(e.kind), time.monotonic())

    watcher.on_telemetry = hook
    return seen


def test_frozen_contractor_is_noticed_within_the_lease(tmp_path: Path) -> None:
    """SIGSTOP a contractor mid-task: its token goes at the 2 s lease; the manager cancels its
    contract sooner, after two measurement deadlines of 500 ms (the default 1000 ms makes that
    2 s too); the spare takes over and the task succeeds. SIGCONT at the end."""
    timings: dict[str, float] = {}
    base = scenario_file(SCENARIO)
    scenario = with_changes(base, contracts={**base.contracts.model_dump(), "measure_timeout_ms": 500})

    def during(cell_: Cell, watcher: Watcher) -> None:
        assert wait_iteration(watcher, MID)
        unit = first_contractor(watcher)
        gone = threading.Event()

        def on_token(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.DELETE:
                timings.setdefault("token_gone", time.monotonic())
                gone.set()

        with open_session(cell_.net) as s:
            assert wait_connected(s, 10.0)
            token = s.liveliness().declare_subscriber(cell_.net.keys.alive("sensor", unit), on_token)
            seen = watch_events(watcher, unit, {"cancel", "leave"})
            stopped = time.monotonic()
            signal_unit(cell_, watcher, unit, signal.SIGSTOP)
            gone.wait(NOTICE_LIMIT_S + 5.0)
            deadline = time.monotonic() + 5.0
            while not seen and time.monotonic() < deadline and not watcher.done.is_set():
                time.sleep(0.02)
            token.undeclare()
        timings.update({k: v - stopped for k, v in seen.items()})
        timings["token_gone"] = timings.get("token_gone", float("inf")) - stopped

    out = cell(scenario, tmp_path / "run", during=during)
    print("SIGSTOP to notice (s):", {k: round(v, 3) for k, v in timings.items()})
    assert out.success, out.reason
    assert timings["token_gone"] < NOTICE_LIMIT_S + 0.5, timings  # the lease, checked at 1/4 of it
    first = min((v for k, v in timings.items() if k in ("cancel", "leave")), default=float("inf"))
    assert first < NOTICE_LIMIT_S, timings
    assert all(code is not None for code in out.exit_codes.values()), out.exit_codes


def test_manager_restarted_mid_task(tmp_path: Path) -> None:
    """SIGKILL the manager: the robot stands still (truth stops changing); a new manager with
    the same scenario and id re-tenders, the units bid again (their old contract went with the
    old manager's token) and the task ends, here with success."""
    truths: list[tuple[float, ...]] = []
    old: dict[str, list[str]] = {}

    def during(cell_: Cell, watcher: Watcher) -> None:
        assert wait_iteration(watcher, MID)
        with watcher.lock:
            old["ids"] = list(watcher.contractors[-1]["ids"])
        cell_.kill("manager")
        # A move already sent may still be executed: wait until two truths in a row agree.
        heard: list = []

        def standing() -> bool:
            with watcher.lock:
                t = watcher.truth
            if t is not None and (not heard or t.seq != heard[-1].seq):
                heard.append(t)
            return len(heard) >= 2 and heard[-1].tcp_mm == heard[-2].tcp_mm

        wait_until(standing, 10.0, "the robot to stand still after the manager's death")
        truths.append(tuple(heard[-1].tcp_mm))
        time.sleep(1.0)  # the time the robot must not move in: part of what is tested
        # Then a truth from after that time: one that should get through, or the check is empty.
        with watcher.lock:
            mark = watcher.truth.seq
        wait_until(lambda: watcher.truth.seq > mark, 10.0, "a truth from after that second")
        with watcher.lock:
            truths.append(tuple(watcher.truth.tcp_mm))
        cell_.start("manager", ["manager", "--scenario", str(tmp_path / "run" / "scenario.yaml")])

    out = cell(scenario_file(SCENARIO), tmp_path / "run", during=during)
    assert truths[0] == truths[1], f"the robot moved without a manager: {truths}"
    assert_ended_well(out, deadline_s())
    assert out.success, out.reason
    awarded = {e["unit_id"] for e in out.events if e["kind"] == "award"}
    assert awarded & set(old["ids"]), (old, out.events)  # old contractors could bid again
    assert out.exit_codes["manager"] == 0


def test_sim_restarted_mid_task(tmp_path: Path) -> None:
    """SIGKILL the sim and start it again: the manager's move query fails, so the task ends with
    a reason naming the robot, or a move reaches the new sim and the task goes on."""

    def during(cell_: Cell, watcher: Watcher) -> None:
        assert wait_iteration(watcher, MID)
        cell_.kill("sim")
        time.sleep(1.0)
        cell_.start("sim", ["sim", "--scenario", str(tmp_path / "run" / "scenario.yaml")])

    out = cell(scenario_file(SCENARIO), tmp_path / "run", during=during)
    print("sim restarted:", out.success, out.reason, out.iterations)
    assert out.iterations is not None and out.code is not None, out.reason  # a result came
    assert out.success or out.code in {TaskCode.ROBOT_FAILED, FEWER_THAN_TWO}, (out.code, out.reason)
    assert out.wall_time_s < deadline_s() + 30.0


def test_recorder_killed_task_succeeds(tmp_path: Path) -> None:
    def during(cell_: Cell, watcher: Watcher) -> None:
        assert wait_iteration(watcher, MID)
        cell_.kill("recorder")

    out = cell(scenario_file(SCENARIO), tmp_path / "run", during=during)
    assert out.success, out.reason
    assert out.exit_codes["recorder"] == -signal.SIGKILL


def test_router_restarted_mid_task(tmp_path: Path) -> None:
    """SIGKILL the router and start it again on the same port: every client reconnects and the
    task resumes (or ends with a reason)."""

    def during(cell_: Cell, watcher: Watcher) -> None:
        assert wait_iteration(watcher, MID)
        cell_.kill(Cell.ROUTER)
        time.sleep(0.5)
        cell_.start(Cell.ROUTER, ["router"])

    out = cell(scenario_file(SCENARIO), tmp_path / "run", during=during)
    print("router restarted:", out.success, out.reason, out.iterations, f"{out.wall_time_s:.1f} s")
    assert out.code is not None, out.reason  # a task result came (the router's loss did not eat it)
    assert_ended_well(out, deadline_s())


@pytest.mark.parametrize("garbage", ["constant", "same"])
def test_rogue_contractor_loses_its_contract_by_the_innovation_test(
    tmp_path: Path, garbage: str
) -> None:
    """A contractor that bid well starts reporting garbage mid-task (fixed positions whatever
    the robot does, or the tool on the target): the filter's innovation test or its motion test
    marks it (its tool jumps and then stands still while the robot moves; the residual of the
    tool on the target is zero, which the innovation test alone takes for a camera at the goal),
    its contract is cancelled, and the others finish the task. Both tests report the same
    innovation event. (An offset of tool and target together leaves their difference, which is
    all the fusion uses, unchanged: not garbage, though the motion test sees it jump.)"""
    hit: dict[str, object] = {}

    def during(cell_: Cell, watcher: Watcher) -> None:
        with open_session(cell_.net) as session:
            assert wait_connected(session, 10.0)
            assert wait_iteration(watcher, MID)
            hit["unit"] = unit = first_contractor(watcher)
            publish_fault(session, cell_.net.keys, "sensor", unit, garbage, {})

    out = cell(scenario_file(SCENARIO), tmp_path / "run", during=during)
    unit = hit["unit"]
    faults = records(Path(str(out.recording)), f"/sensor/{unit}/fault")
    assert faults and faults[0]["stamp_ns"] < records(Path(str(out.recording)), "/result")[0]["stamp_ns"]
    assert out.success, out.reason
    about = [(e["kind"], e["detail"]) for e in out.events if e["unit_id"] == unit]
    assert ("innovation", "failed the filter's innovation test") in about, about
    assert any(k == "cancel" for k, _ in about), about
    assert unit not in out.contractors[-1]["ids"], out.contractors
