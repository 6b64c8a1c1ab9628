"""Decentralised fusion in a whole kinematic cell: each unit computes its own share of every
update and the manager sums them; the recording re-runs both ways (`replay --check`)."""

from __future__ import annotations

from pathlib import Path

import pytest

from recordings import read_json
from recordings.check import CENTRAL_TOLERANCE, check_recording
from sim.scenario import load_scenario
from tests.agents.cell.test_cell import cell, with_changes


@pytest.mark.cell
def test_a_decentralised_kinematic_cell_succeeds_and_agrees_with_central_fusion(tmp_path: Path) -> None:
    scenario = with_changes(load_scenario(), fusion="decentralised", seed=4)
    outcome = cell(scenario, tmp_path / "run", timeout_s=60.0)
    assert outcome.success, outcome.reason
    steps = [m for topic, m in read_json(Path(outcome.recording)) if topic.endswith("/fusion")]
    fused = [s for s in steps if s["decision"] != "test" and s["shares"]]
    # Every fusion after the test moves summed the units' own shares, not the manager's figures.
    assert fused and all(set(s["supplied"]) == {s_["camera_id"] for s_ in s["shares"]} for s in fused)
    report = check_recording(Path(outcome.recording))
    assert report.ok, report.mismatches[:5]
    assert report.decentralised_steps == len([s for s in steps if s["shares"]])
    assert report.central_xi_diff <= CENTRAL_TOLERANCE
