"""Whole cells in real processes over a real router: `netfusion up`, Contract Net, recordings.

The helpers here (running a cell, checking its recording) are shared with test_faults_runtime.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap.writer import Writer

from agents.cell_runner import CellOutcome, Watcher, _await_result, _crashed, run_cell
from agents.launcher import Cell, Processes, free_tcp_port, netfusion_command
from agents.replay_check import check_recording
from netfusion.estimators import make_estimator
from netfusion.montecarlo import MonteCarloConfig, evaluate, simulate
from netfusion.scenario import Scenario, load_scenario, parse_scenario
from recordings import find_gaps, read_json

pytestmark = pytest.mark.cell  # every test here starts processes of a cell

SCENARIOS = Path(__file__).parent / "scenarios"
UP_SEEDS = (1, 2, 3)


def scenario_file(name: str) -> Scenario:
    return load_scenario(SCENARIOS / name)


def with_changes(scenario: Scenario, **changes: object) -> Scenario:
    """The scenario with top-level fields replaced (validated again)."""
    return parse_scenario({**scenario.model_dump(mode="json"), **changes}, "test scenario")


def cell(scenario: Scenario, run_dir: Path, **kwargs: object) -> CellOutcome:
    """A whole cell on a free port under a key root of its own."""
    return run_cell(
        scenario, run_dir, port=free_tcp_port(), root=f"nf-{uuid.uuid4().hex[:8]}", **kwargs
    )


def header_triples(path: Path) -> Iterator[tuple[str, str, int]]:
    """(stream, sender, seq) of every recorded message header, also those nested in QueryLogs.

    A sender numbers everything it sends in one sequence, whatever the key, and the replies
    it gives are only seen inside the querier's QueryLog: so the stream is the sender.
    """
    for _, msg in read_json(path):
        nested = [msg, msg.get("request")] + [r.get("payload") for r in msg.get("replies", ())]
        for m in nested:
            if isinstance(m, dict) and isinstance(m.get("sender"), str) and type(m.get("seq")) is int:
                yield "all", m["sender"], m["seq"]


def assert_recording_sound(path: Path) -> None:
    """No sender's sequence has a hole, and the fusion re-runs bit for bit from the file."""
    gaps = {k: g.missing for k, g in find_gaps(header_triples(path)).items() if g.missing}
    assert not gaps, f"sequence gaps in {path}: {gaps}"
    report = check_recording(path)
    assert report.ok, f"replay check of {path} failed: {report.mismatches[:5]}"


def records(path: Path, suffix: str) -> list[dict]:
    return [m for topic, m in read_json(path) if topic.endswith(suffix)]


def telemetry(path: Path) -> list[dict]:
    return records(path, "/telemetry")


def wait_iteration(watcher: Watcher, iteration: int, timeout_s: float = 60.0) -> bool:
    """Block until the manager reports `iteration` (False when the task ended first)."""
    import threading

    reached = threading.Event()
    previous = watcher.on_telemetry

    def hook(t) -> None:
        if previous:
            previous(t)
        if t.iteration >= iteration:
            reached.set()

    watcher.on_telemetry = hook
    while not reached.wait(0.05):
        if watcher.done.is_set() or timeout_s <= 0:
            return False
        timeout_s -= 0.05
    return True


def run_netfusion(cell_: Cell, name: str, argv: list[str], timeout_s: float = 30.0) -> int:
    """A short-lived `netfusion` verb inside the cell's network; its exit code."""
    process = cell_.start(name, argv)
    try:
        return process.wait(timeout_s)
    except subprocess.TimeoutExpired:
        return cell_.kill(name)


# --- netfusion up against the Monte Carlo ----------------------------------------------------


@pytest.fixture(scope="module")
def up_runs(tmp_path_factory: pytest.TempPathFactory) -> list[dict]:
    """`netfusion up` on the default scenario with a few seeds, each its own port and root."""
    outcomes = []
    for seed in UP_SEEDS:
        base = tmp_path_factory.mktemp(f"up-seed{seed}")
        scenario = with_changes(load_scenario(), seed=seed)
        path = base / "scenario.yaml"
        path.write_text(yaml.safe_dump(scenario.model_dump(mode="json")), encoding="utf-8")
        out = base / "outcome.json"
        command = netfusion_command(
            ["up", str(path), "--json", str(out), "--run-dir", str(base / "run"), "--quiet",
             "--port", str(free_tcp_port()), "--root", f"nf-up{seed}"]
        )
        done = subprocess.run(command, capture_output=True, text=True, timeout=180)
        assert done.returncode == 0, done.stdout + done.stderr
        outcomes.append(json.loads(out.read_text(encoding="utf-8")))
    return outcomes


def test_up_default_agrees_with_montecarlo(up_runs: list[dict]) -> None:
    """The networked cell behaves like the Monte Carlo of the same set-up.

    The reference is netfusion.montecarlo's `simulate` + `evaluate` (what `netfusion
    montecarlo` runs) with the default scenario's settings: its estimator and criterion, its
    camera intrinsics and noise, its largest step, and its start-goal distance (273 mm). The
    geometry is the Monte Carlo's own (three cameras 2 m away on the axes, goals spread in a
    cube): the scenario's cameras see the same three planes from the same distance, only
    centred on the scene. So each networked run must lie inside the Monte Carlo's spread
    (0.5th to 99.5th percentile of iterations and final distance over 1000 runs).
    """
    s = load_scenario()
    cam = s.cameras[0]
    config = MonteCarloConfig(
        runs=1000,
        seed=7,
        distance_mm=float(np.linalg.norm(np.subtract(s.robot.start_mm, s.target.position_mm))),
        focal_mm=cam.focal_mm,
        px_per_mm=cam.px_per_mm,
        noise_var_px2=cam.noise_px**2,
        max_step_mm=s.servo.max_step_mm,
    )
    mc = evaluate(simulate(make_estimator(s.servo.estimator), config, cameras=3), s.servo.criterion)
    assert mc.terminated.mean() > 0.99
    it_lo, it_hi = np.percentile(mc.iterations, [0.5, 99.5])
    d_lo, d_hi = np.percentile(mc.distance_mm, [0.5, 99.5])
    for run in up_runs:
        assert run["success"], run["reason"]
        assert it_lo <= run["iterations"] <= it_hi, (run["iterations"], it_lo, it_hi)
        assert d_lo <= run["final_distance_mm"] <= d_hi, (run["final_distance_mm"], d_lo, d_hi)
    cells_median = float(np.median([r["iterations"] for r in up_runs]))
    assert abs(cells_median - float(np.median(mc.iterations))) <= float(np.std(mc.iterations)) * 2


def test_up_recordings_have_no_gaps_and_replay(up_runs: list[dict]) -> None:
    for run in up_runs:
        assert_recording_sound(Path(run["recording"]))


def test_replay_check_cli_passes_then_fails_on_tampered_recording(
    up_runs: list[dict], tmp_path: Path
) -> None:
    """One fused observation moved by a tenth of a pixel is enough to fail `replay --check`."""
    original = Path(up_runs[0]["recording"])
    passed = subprocess.run(
        netfusion_command(["replay", "--check", str(original)]), capture_output=True, text=True
    )
    assert passed.returncode == 0, passed.stdout + passed.stderr
    tampered = tmp_path / "tampered.mcap"
    assert tamper_one_observation(original, tampered) == 1
    failed = subprocess.run(
        netfusion_command(["replay", "--check", str(tampered)]), capture_output=True, text=True
    )
    assert failed.returncode == 1, failed.stdout + failed.stderr
    assert "mismatch" in failed.stdout


def tamper_one_observation(src: Path, dst: Path) -> int:
    """Copy a recording, shifting the tool of the first fused observation of step 3."""
    changed = 0
    with src.open("rb") as f_in, dst.open("wb") as f_out:
        writer = Writer(f_out)
        writer.start()
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in make_reader(f_in).iter_messages(log_time_order=False):
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, schemas.get(channel.schema_id, 0),
                    dict(channel.metadata),
                )
            data = message.data
            if channel.topic.endswith("/fusion") and not changed:
                body = json.loads(data)
                if body.get("step") == 3 and body["observations"]:
                    u, v = body["observations"][0]["tool_px"]
                    body["observations"][0]["tool_px"] = [u + 0.1, v]
                    data, changed = json.dumps(body).encode(), 1
            writer.add_message(channels[channel.id], message.log_time, data, message.publish_time,
                               message.sequence)
        writer.finish()
    return changed


# --- Contract Net with a unit that cannot see the target ------------------------------------


def test_blind_unit_refuses_spare_is_kept(tmp_path: Path) -> None:
    scenario = scenario_file("four_one_blind.yaml")
    out = cell(scenario, tmp_path / "run")
    assert out.success, out.reason
    rec = Path(out.recording)
    tel = telemetry(rec)
    assert tel and all(len(t["contractors"]) == 2 for t in tel if t["phase"] != "test" or t["iteration"])
    assert "unit-cam-blind" not in {u for t in tel for u in t["contractors"]}

    replies = [
        r["payload"] for log in records(rec, "/log/manager/cfp") for r in log["replies"]
        if isinstance(r["payload"], dict)
    ]
    # Units may also refuse while they have no frame yet ("tracking is not healthy"); only the
    # blind one refuses for not seeing the target.
    # Which of the two reasons the blind unit gives depends on whether a frame reached it before
    # the call; either way it refuses, and it is the only one that says it sees no target.
    refusals = [p for p in replies if p["kind"] == "refuse"]
    assert {p["sender"] for p in refusals if "target" in p["reason"]} <= {"unit-cam-blind"}
    assert "unit-cam-blind" in {p["sender"] for p in refusals}
    assert {p["sender"] for p in replies if p["kind"] == "propose"} == {
        "unit-cam-xz", "unit-cam-yz", "unit-cam-xy"
    }
    kinds = {(e["kind"], e["unit_id"]) for e in out.events}
    assert ("refuse", "unit-cam-blind") in kinds
    assert any(kind == "spare" for kind, _ in kinds), out.events
    accepts = [log["request"] for log in records(rec, "/log/manager/contract")]
    assert len({a["unit_id"] for a in accepts if a["kind"] == "accept_proposal"}) == 2
    assert_recording_sound(rec)


def test_run_folder_alone_repeats_the_run(up_runs: list[dict], tmp_path: Path) -> None:
    """A run folder holds everything to repeat the run: scenario, logs and a checkable file."""
    run = Path(up_runs[0]["run_dir"])
    copy = tmp_path / "copy"
    shutil.copytree(run, copy)
    assert load_scenario(copy / "scenario.yaml").seed == UP_SEEDS[0]
    assert {p.name for p in (copy / "logs").iterdir()} >= {"manager.log", "sim.log", "router.log"}
    assert check_recording(copy / "recording.mcap").ok


def test_a_crashed_sim_ends_the_wait_and_is_named_in_the_reason(tmp_path: Path) -> None:
    """A sim that dies of an error is not waited for until the manager's deadlines: the cell
    stops waiting at once and says which process ended and its last words."""
    with Processes(log_dir=tmp_path) as procs:
        procs.start_command("sim", [sys.executable, "-c", "raise SystemExit('scenario broke the sim')"])
        procs.start_command("sensor-cam0", [sys.executable, "-c", "import time; time.sleep(30)"])
        t0 = time.monotonic()
        assert _await_result(Watcher(), procs, 60.0) is False
        assert time.monotonic() - t0 < 10.0
        assert _crashed(procs) == ["sim exited with code 1:\n  sim: scenario broke the sim"]
