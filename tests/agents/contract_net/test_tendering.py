"""Tendering that backs off: a cell nobody can serve is called again less and less often, and
the task ends at its staffing deadline with the reason, not after a tight loop of rounds."""

from __future__ import annotations

from pathlib import Path

import pytest

from agents.contract_net.common import MAX_BACKOFF, retender_wait_ms
from protocol import TaskCode
from sim.scenario import load_scenario
from tests.agents.cell.test_cell import cell, records, with_changes


def test_fruitless_rounds_double_the_wait_up_to_a_cap() -> None:
    waits = [retender_wait_ms(500.0, n) for n in range(6)]
    assert waits == [500.0, 1000.0, 2000.0, 4000.0, 4000.0, 4000.0]
    assert MAX_BACKOFF == 8 and retender_wait_ms(500.0, -3) == 500.0


@pytest.mark.cell
def test_a_cell_nobody_can_serve_is_tendered_with_back_off(tmp_path: Path) -> None:
    """Two of three cameras are dead from the start: one unit can serve, the fusion needs two.
    Over the 6 s staffing deadline the manager opens at most 6 rounds (at 0, 0.5, 1.5, 3.5 s and
    after each 4 s wait; without the back-off, one every 500 ms: 12) and ends with its reason."""
    base = load_scenario()
    dead = [{"camera": c.id, "fault": "dead", "at_iteration": 0} for c in base.cameras[1:]]
    scenario = with_changes(base, faults=dead,
                            contracts={**base.contracts.model_dump(), "staffing_timeout_s": 6.0})
    out = cell(scenario, tmp_path / "run")
    assert not out.success and out.code == TaskCode.TOO_FEW_VIEWS, (out.code, out.reason)
    rounds = records(Path(out.recording), "/cfp")
    assert 2 <= len(rounds) <= 6, len(rounds)
