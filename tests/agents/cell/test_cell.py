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

from agents.cell.launcher import Cell, Processes, free_tcp_port, netfusion_command
from agents.cell.runner import Awaited, CellOutcome, Watcher, _await_result, _crashed, run_cell
from netfusion.montecarlo import FixedTask, MonteCarloConfig, evaluate, simulate
from protocol import RefuseCode
from recordings import find_gaps, read_json
from recordings.check import check_recording
from sim.kinematic import camera_model
from sim.scenario import Scenario, load_scenario, parse_scenario

pytestmark = pytest.mark.cell  # every test here starts processes of a cell

SCENARIOS = Path(__file__).parents[2] / "scenarios"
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


MC_RUNS = 20_000
TAIL = 2e-5
"""Chance that a correct cell's median of three runs falls below (or above) its band, per
statistic and side: 4 x 2e-5 < 1e-4 for the whole test."""


def median_of_three_band(samples: np.ndarray, tail: float) -> tuple[float, float]:
    """[lo, hi] such that the median of three independent draws from `samples`' law lies below
    lo, or above hi, with chance at most `tail` each.

    The median of three is <= x with chance G(F) = F^3 + 3 F^2 (1 - F) = 3F^2 - 2F^3, F the law's
    CDF at x; so the band is the samples' quantiles at the p with G(p) = tail (p = 0.26 % for
    2e-5). A median's tail needs only the 0.26 % quantile, which 20,000 runs estimate well
    (about 50 samples lie beyond it), where a single run's 1e-5 quantile would need millions.
    """
    lo, hi = 0.0, 0.5
    for _ in range(60):  # G is increasing on [0, 1/2]: bisect G(p) = tail
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if 3 * mid**2 - 2 * mid**3 < tail else (lo, mid)
    p = lo
    # method="lower"/"higher" keep the band on observed values (iterations are integers).
    return (float(np.quantile(samples, p, method="lower")),
            float(np.quantile(samples, 1 - p, method="higher")))


def test_median_of_three_band_holds_its_tail() -> None:
    """The band's promise, checked by drawing: medians of three from the same law leave it at
    about the stated rate (here with a coarse tail, so that the check is sharp)."""
    rng = np.random.default_rng(3)
    samples = rng.normal(size=200_000)
    lo, hi = median_of_three_band(samples, 0.01)
    medians = np.median(rng.normal(size=(200_000, 3)), axis=1)
    # Binomial(200,000, 0.01): mean 2,000, sd 44.5; +-300 is 6.7 sd (false failure < 1e-10).
    assert abs(np.sum(medians < lo) - 2000) < 300 and abs(np.sum(medians > hi) - 2000) < 300


def test_up_default_agrees_with_montecarlo(up_runs: list[dict]) -> None:
    """The networked cell behaves like the Monte Carlo of the same task.

    The reference is netfusion.montecarlo's `simulate` + `evaluate` (what `netfusion
    montecarlo` runs) on the default scenario's own task: its three cameras, its start and
    goal, its camera noise, estimator, criterion and largest step; only the noise is drawn,
    20,000 times. The cell differs in what a network adds (which frames a measurement takes,
    the units' measured noise), which a correct cell must not show. So the median of the three
    networked runs, of iterations and of the final distance, must lie in the band a median of
    three Monte Carlo runs leaves with chance 2e-5 per side: a correct cell fails this test
    less than once in 10,000 runs.
    """
    s = load_scenario()
    cam = s.cameras[0]
    goal = np.add(s.target.position_mm, s.servo.goal_offset_mm)
    task = FixedTask(tuple(camera_model(c) for c in s.cameras), s.robot.start_mm, tuple(goal))
    config = MonteCarloConfig(
        runs=MC_RUNS,
        seed=7,
        noise_var_px2=cam.noise_px**2,
        max_step_mm=s.servo.max_step_mm,
        max_iterations=60,  # every run ends by about 30; 60 keeps the simulation quick
    )
    simulated = simulate(s.servo.estimator.build(), config, cameras=3, task=task)
    mc = evaluate(simulated, s.servo.criterion)
    assert mc.terminated.all(), f"{np.sum(~mc.terminated)} Monte Carlo runs did not end"
    for run in up_runs:
        assert run["success"], run["reason"]
    for name, values, reference in (
        ("iterations", [r["iterations"] for r in up_runs], mc.iterations),
        ("final distance (mm)", [r["final_distance_mm"] for r in up_runs], mc.distance_mm),
    ):
        lo, hi = median_of_three_band(reference, TAIL)
        median = float(np.median(values))
        assert lo <= median <= hi, f"{name}: median {median} of {values} outside [{lo}, {hi}]"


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
    # Units may also refuse while they have no frame yet (code "tracking"); only the blind one
    # refuses for not seeing the target.
    # Which of the two codes the blind unit gives depends on whether a frame reached it before
    # the call; either way it refuses, and it is the only one that says it sees no target.
    refusals = [p for p in replies if p["kind"] == "refuse"]
    no_target = {RefuseCode.NO_TARGET, RefuseCode.NO_TOOL_OR_TARGET}
    assert {p["sender"] for p in refusals if p["code"] in no_target} <= {"unit-cam-blind"}
    assert "unit-cam-blind" in {p["sender"] for p in refusals}
    assert {p["sender"] for p in replies if p["kind"] == "propose"} == {
        "unit-cam-xz", "unit-cam-yz", "unit-cam-xy"
    }
    kinds = {(e["kind"], e["unit_id"]) for e in out.events}
    assert ("refuse", "unit-cam-blind") in kinds
    assert any(kind == "spare" for kind, _ in kinds), out.events
    # The spare is auditioned too (contracts.audition): contracted for the test moves, then
    # released as a spare again, with the figures that chose the two kept.
    accepts = [log["request"] for log in records(rec, "/log/manager/contract")]
    assert len({a["unit_id"] for a in accepts if a["kind"] == "accept_proposal"}) == 3
    released = [e for e in out.events if e["kind"] == "spare" and "audition over" in e["detail"]]
    assert len(released) == 1 and "mm" in released[0]["detail"], out.events
    assert released[0]["unit_id"] not in tel[-1]["contractors"]
    assert_recording_sound(rec)


def test_up_says_why_a_contract_ended(tmp_path: Path) -> None:
    """`netfusion up` prints, under the contractors, why each contract ended: here the spare's
    audition, released with the figures that chose the two kept."""
    command = netfusion_command(
        ["up", str(SCENARIOS / "four_one_blind.yaml"), "--run-dir", str(tmp_path / "run"),
         "--quiet", "--no-record", "--port", str(free_tcp_port()), "--root", f"nf-{uuid.uuid4().hex[:8]}"]
    )
    done = subprocess.run(command, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stdout + done.stderr
    ended = [line for line in done.stdout.splitlines() if " ended: audition over: " in line]
    assert len(ended) == 1, done.stdout
    assert ended[0].lstrip().startswith("unit-cam-") and " mm" in ended[0], ended[0]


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
        assert _await_result(Watcher(), procs, 60.0) is Awaited.SIM_CRASHED
        assert time.monotonic() - t0 < 10.0
        assert _crashed(procs) == ["sim exited with code 1:\n  sim: scenario broke the sim"]
