"""`netfusion montecarlo`: tables on stdout, JSON and PNG files, exit codes for bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from agents.cli import main
from netfusion.report import PAPER_TABLE_1

FAST = ["montecarlo", "--runs", "20", "--max-iterations", "40", "--no-progress"]


def test_tables_json_and_figures(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "mc.json"
    code = main([*FAST, "--defects", "same,noisy", "--json", str(out), "--plot", str(tmp_path / "png")])
    assert code == 0
    text = capsys.readouterr().out
    for heading in ("Table 1", "Table 2", "Camera defects", "(a) same", "(c) noisy", "est1.5mm"):
        assert heading in text
    doc = json.loads(out.read_text())
    assert doc["config"]["runs"] == 20 and set(doc["estimators"]) == {"paper", "netfusion"}
    rows = doc["rows"]
    keys = {"estimator", "cameras", "criterion", "defect", "runs", "terminated"}
    assert all(keys | {"mean_iterations", "mean_distance_mm"} <= set(r) for r in rows)
    combos = {(r["estimator"], r["cameras"], r["criterion"], r["defect"]) for r in rows}
    assert ("netfusion", 3, "est1.5mm", "noisy") in combos and ("paper", 2, "2px", "none") in combos
    paper_2px = next(r for r in rows if (r["estimator"], r["cameras"], r["criterion"]) == ("paper", 2, "2px"))
    assert paper_2px["paper_terminated"] == PAPER_TABLE_1["2px"].terminated
    assert all(r["runs"] == 20 and 0 <= r["terminated"] <= 20 for r in rows)
    for name in ("fig1_2_cameras.png", "fig3_defects.png"):
        assert (tmp_path / "png" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_set_up_flags_reach_the_simulation(tmp_path: Path) -> None:
    out = tmp_path / "mc.json"
    args = [*FAST, "--defects", "", "--estimators", "paper", "--cameras", "2", "--criteria", "5px"]
    assert main([*args, "--noise-var-px2", "0", "--camera-model", "parallel", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["config"]["noise_var_px2"] == 0.0 and doc["config"]["camera_model"] == "parallel"
    assert {r["estimator"] for r in doc["rows"]} == {"paper"}
    assert {r["criterion"] for r in doc["rows"]} == {"5px"}  # est1.5mm belongs to netfusion


def test_worker_processes_give_the_same_figures(tmp_path: Path) -> None:
    docs = []
    for workers in ("1", "2"):
        out = tmp_path / f"mc{workers}.json"
        assert main([*FAST, "--defects", "noisy,drift", "--workers", workers, "--json", str(out)]) == 0
        docs.append(json.loads(out.read_text()))
    assert docs[0]["rows"] == docs[1]["rows"]


@pytest.mark.parametrize(
    "bad",
    [
        ["--runs", "0"],
        ["--estimators", "kalman"],
        ["--cameras", "1"],
        ["--cameras", "two"],
        ["--criteria", "5parsec"],
        ["--defects", "broken"],
        ["--paper-gain", "1.5"],
        ["--nf-gate", "-1"],
        ["--workers", "0"],
    ],
)
def test_bad_flags_exit_2_with_a_message(bad: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert main([*FAST, *bad]) == 2
    assert "netfusion montecarlo:" in capsys.readouterr().err


def test_a_real_process_reports_argument_errors_and_unwritable_output(tmp_path: Path) -> None:
    run = [sys.executable, "-m", "agents.cli", *FAST]
    wrong = subprocess.run([*run, "--camera-model", "fisheye"], capture_output=True, text=True, timeout=60)
    assert wrong.returncode == 2 and "fisheye" in wrong.stderr
    blocker = tmp_path / "file"
    blocker.write_text("")
    args = ["--estimators", "paper", "--cameras", "2", "--defects", "", "--json", str(blocker / "x.json")]
    unwritable = subprocess.run([*run, *args], capture_output=True, text=True, timeout=60)
    assert unwritable.returncode == 2 and "cannot write --json" in unwritable.stderr
