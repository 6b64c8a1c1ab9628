"""Moves a user can trust: a rate refusal is waited out, never the end of a task; the ground
truth of a servo step is the one of its command, never the last one heard."""

from __future__ import annotations

from pathlib import Path

import pytest

from agents.cell.truth_ledger import TruthLedger
from protocol import FusionStep, Stamper, Truth
from sim.scenario import load_scenario
from tests.agents.cell.test_cell import cell, records, with_changes

STAMP = Stamper("sim")


def truth(command: str, world: str = "w1", x: float = 0.0, inserted: bool = False) -> Truth:
    return STAMP.make(Truth, tcp_mm=(x, 0.0, 0.0), target_mm=(0.0, 0.0, 0.0), goal_mm=(0.0, 0.0, 0.0),
                      peg_inserted=inserted, command_id=command, world_id=world)


def step(command: str, world: str = "w1") -> FusionStep:
    return Stamper("manager").make(
        FusionStep, manager_id="manager", task_id="t", step=0, observations=(), executed_mm=None,
        decision="done", command_mm=None, command_id=command, world_id=world,
    )


def test_the_truth_of_a_step_is_that_of_its_command_not_the_last_heard() -> None:
    ledger = TruthLedger()
    ledger.add(truth("m1", x=1.0))
    ledger.add(truth("m2", x=2.0))
    ledger.add(truth("m1", world="w2", x=9.0))  # another sim's command of the same name
    assert ledger.of_step(step("m1")).tcp_mm == (1.0, 0.0, 0.0)
    assert ledger.of_step(step("m1", world="w2")).tcp_mm == (9.0, 0.0, 0.0)
    assert ledger.of_step(step("m3")) is None  # not heard: unknown, never a neighbour's
    ledger.add(truth("m2", x=2.5))  # an idle repeat after the same command is the newest
    assert ledger.of_step(step("m2")).tcp_mm == (2.5, 0.0, 0.0)
    assert not ledger.any_inserted("w1")
    ledger.add(truth("insert", inserted=True))
    assert ledger.any_inserted("w1") and not ledger.any_inserted("w2")


def test_the_ledger_is_bounded_and_drops_the_oldest_command() -> None:
    ledger = TruthLedger(limit=3)
    for i in range(5):
        ledger.add(truth(f"m{i}"))
    assert ledger.dropped == 2
    assert ledger.of("w1", "m0") is None and ledger.of("w1", "m1") is None
    assert ledger.of("w1", "m4") is not None


@pytest.mark.cell
def test_a_robot_that_refuses_moves_as_too_fast_is_waited_for(tmp_path: Path) -> None:
    """The manager does not pace its moves (0 ms) and the robot takes 4 moves a second: every
    move that comes too soon is refused with its code and sent again after the robot's wait,
    and the task succeeds; its end is judged on the truth of its last command."""
    base = load_scenario()
    scenario = with_changes(
        base,
        robot={**base.robot.model_dump(), "max_rate_hz": 4.0},
        contracts={**base.contracts.model_dump(), "min_move_interval_ms": 0.0},
    )
    out = cell(scenario, tmp_path / "run")
    assert out.success, out.reason
    replies = [r["payload"] for log in records(Path(out.recording), "/move") for r in log["replies"]]
    refused = [r for r in replies if not r["accepted"]]
    assert refused, "the robot never refused a move as too soon: the test proves nothing"
    assert all(r["refusal"] == "rate" and r["retry_after_s"] > 0 for r in refused), refused
    executed = [r["command_id"] for r in replies if r["accepted"]]
    assert {r["command_id"] for r in refused} <= set(executed)  # each was sent again and ran
    done = [s for s in records(Path(out.recording), "/fusion") if s["decision"] == "done"]
    assert done and done[-1]["command_id"] == executed[-1]
    assert out.final_distance_mm is not None and out.final_distance_mm < 5.0
