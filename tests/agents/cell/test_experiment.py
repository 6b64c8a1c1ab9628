"""`netfusion experiment`: seeded run plans, whole cells run in turn, JSON rows, figures, exit codes."""

from __future__ import annotations

import json
import math
import uuid
from pathlib import Path

import numpy as np
import pytest
import yaml

from agents.cell.experiment import cell_jobs, derive_scenario, plan_runs, read_task, run_experiment
from agents.cell.launcher import free_tcp_port
from agents.cell.runner import run_cell
from agents.cli import EXIT_FAILED, EXIT_OK, EXIT_USAGE, main
from netfusion.errors import ConfigError
from recordings import RecordingError
from sim.kinematic import camera_model
from sim.scenario import Scenario, ScriptedFault, load_scenario, shipped_scenario

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture
def default() -> Scenario:
    return shipped_scenario("default")


def test_the_seed_fixes_the_run_set_and_a_longer_experiment_begins_with_it(default: Scenario) -> None:
    a = plan_runs(default, 5, seed=7, jitter_mm=25.0)
    assert a == plan_runs(default, 5, seed=7, jitter_mm=25.0)
    assert a[:3] == plan_runs(default, 3, seed=7, jitter_mm=25.0)
    assert a != plan_runs(default, 5, seed=8, jitter_mm=25.0)
    assert len({p.seed for p in a}) == 5 and len({p.start_mm for p in a}) == 5


def test_starts_and_targets_stay_in_their_box_and_inside_the_workspace(default: Scenario) -> None:
    # a start 10 mm inside the workspace's corner: the box is cut there, never crossed
    robot = default.robot.model_copy(update={"start_mm": (590.0, 790.0, 0.0)})
    offset = (0.0, 0.0, -50.0)
    servo = default.servo.model_copy(update={"goal_offset_mm": offset})
    target = default.target.model_copy(update={"position_mm": (0.0, 0.0, -345.0)})
    scenario = default.model_copy(update={"robot": robot, "servo": servo, "target": target})
    lo, hi = np.array(robot.workspace_min_mm), np.array(robot.workspace_max_mm)
    plans = plan_runs(scenario, 200, seed=1, jitter_mm=40.0)
    starts = np.array([p.start_mm for p in plans])
    goals = np.array([p.target_mm for p in plans]) + offset
    for points in (starts, goals):
        assert np.all(points >= lo) and np.all(points <= hi)
    assert np.all(np.abs(starts - robot.start_mm) <= 40.0)
    assert starts[:, 0].max() > 595.0 and starts[:, 0].min() < 560.0  # the cut box is still covered
    assert np.all(goals[:, 2] == target.position_mm[2] + offset[2])  # the target keeps its height
    assert np.all(np.abs(goals[:, :2] - target.position_mm[:2]) <= 40.0)
    still = plan_runs(scenario, 2, seed=1, jitter_mm=0.0)
    assert all(p.start_mm == robot.start_mm and p.target_mm == target.position_mm for p in still)


def test_a_run_scenario_is_a_valid_scenario_with_the_plan_in_it(default: Scenario) -> None:
    plan = plan_runs(default, 3, seed=2, jitter_mm=25.0)[2]
    run = derive_scenario(default, plan)
    assert Scenario.model_validate(run.model_dump()) == run
    assert (run.robot.start_mm, run.target.position_mm, run.seed) == (
        plan.start_mm,
        plan.target_mm,
        plan.seed,
    )
    assert run.name == "default-run002" and run.cameras == default.cameras


@pytest.mark.parametrize(
    ("runs", "seed", "jitter"), [(0, 1, 5.0), (2, -1, 5.0), (2, 1, -1.0), (2, 1, math.nan)]
)
def test_bad_plans_are_config_errors(default: Scenario, runs: int, seed: int, jitter: float) -> None:
    with pytest.raises(ConfigError):
        plan_runs(default, runs, seed, jitter)


def test_a_target_whose_goal_cannot_be_in_the_workspace_is_a_config_error(default: Scenario) -> None:
    servo = default.servo.model_copy(update={"goal_offset_mm": (0.0, 0.0, 5000.0)})
    with pytest.raises(ConfigError, match="workspace"):
        plan_runs(default.model_copy(update={"servo": servo}), 1, 0, 5.0)


def test_a_recording_that_is_not_mcap_is_a_recording_error(tmp_path: Path) -> None:
    bad = tmp_path / "recording.mcap"
    bad.write_bytes(b"not an mcap file")
    with pytest.raises(RecordingError):
        read_task(bad)


def test_a_fault_on_the_command_line_is_a_scripted_fault() -> None:
    assert ScriptedFault.parse("cam1:occlude_tool@4") == ScriptedFault(
        camera="cam1", fault="occlude_tool", at_iteration=4)
    assert ScriptedFault.parse("cam1:black").at_iteration == 0
    with pytest.raises(ConfigError, match="CAMERA:FAULT"):
        ScriptedFault.parse("frozen")


@pytest.mark.parametrize(("jobs", "sizes"), [(1, [8]), (2, [4, 4]), (3, [3, 2, 3]), (20, [1] * 8)])
def test_jobs_cut_one_rigs_runs_into_consecutive_shares(default: Scenario, jobs: int,
                                                        sizes: list[int]) -> None:
    plans = plan_runs(default, 8, seed=2, jitter_mm=20.0)
    cells = cell_jobs(plans, jobs, fresh_cells=False)
    assert [len(c) for c in cells] == sizes
    assert [p.index for c in cells for p in c] == list(range(8))  # every run once, in order
    assert cell_jobs(plans, jobs, fresh_cells=True) == [[p] for p in plans]


def test_drawn_rigs_are_a_cell_each_whatever_the_jobs(default: Scenario) -> None:
    from agents.cli.experiment import with_random_views

    plans = plan_runs(with_random_views(default, 3), 4, seed=2, jitter_mm=20.0)
    for jobs in (1, 2, 8):
        assert cell_jobs(plans, jobs, fresh_cells=False) == [[p] for p in plans]
    with pytest.raises(ConfigError, match="jobs"):
        cell_jobs(plans, 0, fresh_cells=False)


@pytest.mark.parametrize(
    "argv",
    [
        ["--runs", "0"],
        ["--seed", "-3"],
        ["--jitter-mm", "-1"],
        ["--jitter-mm", "nan"],
        ["--found-mm", "0"],
        ["--timeout", "-5"],
        ["--scenario", "no-such-scenario"],
        ["--json", "."],
        ["--fault", "cam0:melted@2"],
        ["--fault", "cam0:frozen@soon"],
        ["--fault", "cam9:frozen@2"],
        ["--views", "random:1"],
        ["--views", "random"],
        ["--views", "fixed:3"],
        ["--views", "random:3", "--fault", "cam3:frozen@2"],
        ["--jobs", "0"],
        ["--jobs", "17"],
    ],
)
def test_bad_arguments_exit_2_before_any_cell_starts(tmp_path: Path, argv: list[str]) -> None:
    assert main(["experiment", "--quiet", "--out", str(tmp_path / "runs"), *argv]) == EXIT_USAGE
    assert not (tmp_path / "runs").exists()


@pytest.mark.cell
@pytest.mark.parametrize(("fresh", "jobs"), [(False, 1), (True, 1), (False, 2)],
                         ids=["shared-cell", "fresh-cells", "two-cells-at-once"])
def test_three_runs_of_the_default_give_rows_figures_and_exit_0(tmp_path: Path, fresh: bool,
                                                                  jobs: int) -> None:
    out, plots = tmp_path / "exp.json", tmp_path / "plots"
    argv = ["experiment", "--runs", "3", "--seed", "5", "--jitter-mm", "20", "--quiet",
            "--jobs", str(jobs), *(["--fresh-cells"] if fresh else [])]
    rc = main([*argv, "--out", str(tmp_path / "runs"), "--json", str(out), "--plot", str(plots)])
    assert rc == EXIT_OK
    data = json.loads(out.read_text())
    plans = plan_runs(shipped_scenario("default"), 3, seed=5, jitter_mm=20.0)
    rows = data["runs"]
    assert [(tuple(r["start_mm"]), tuple(r["target_mm"])) for r in rows] == [
        (p.start_mm, p.target_mm) for p in plans
    ]
    for row in rows:
        assert row["success"] and row["iterations"] > 0
        assert math.isclose(row["final_distance_mm"], float(np.linalg.norm(row["end_offset_mm"])))
        assert row["hole_found"] == (row["final_distance_mm"] < 2.0)
        assert row["peg_inserted"] is None and row["recording_error"] is None
        assert 0 < row["s_per_iteration"] < row["wall_time_s"]
        run_file = yaml.safe_load((Path(row["run_dir"]) / "scenario.yaml").read_text())
        assert tuple(run_file["robot"]["start_mm"]) == tuple(row["start_mm"])
        task = read_task(row["recording"], row["task_id"])
        assert sorted(task.tracks) == ["cam-xy", "cam-xz", "cam-yz"]
        assert all(len(t.tool_px) == task.fusion_steps > 0 for t in task.tracks.values())
        end = task.truth_at_done
        assert end is not None
        assert np.allclose(np.subtract(end.tcp_mm, end.goal_mm), row["end_offset_mm"])
    # one cell served the three runs (one recording, a task for each), or one cell each, or two
    # cells side by side (runs 0 and 1 in one, 2 in the other); every run in a world of its own
    assert len({r["recording"] for r in rows}) == (3 if fresh else jobs)
    if jobs == 2:
        assert rows[0]["recording"] == rows[1]["recording"] != rows[2]["recording"]
    assert len({r["run_dir"] for r in rows}) == 3
    worlds = {read_task(r["recording"], r["task_id"]).truth_at_done.world_id for r in rows}
    assert len(worlds) == 3
    summary = data["summary"]
    assert (summary["runs"], summary["succeeded"]) == (3, 3)
    dists = [r["final_distance_mm"] for r in rows]
    assert math.isclose(summary["mean_distance_mm"], float(np.mean(dists)))
    assert summary["max_distance_mm"] == max(dists)
    assert summary["holes_found"] == sum(r["hole_found"] for r in rows)
    assert set(summary["contractors"]) == {"unit-cam-xy", "unit-cam-xz", "unit-cam-yz"}
    for name in ("end_points.png", "view_paths.png"):
        assert (plots / name).read_bytes()[:8] == PNG_MAGIC


@pytest.mark.cell
def test_a_run_that_fails_makes_the_experiment_exit_1(tmp_path: Path, default: Scenario) -> None:
    contracts = default.contracts.model_copy(update={"task_deadline_s": 0.05})
    scenario = tmp_path / "hurried.yaml"
    scenario.write_text(
        yaml.safe_dump(default.model_copy(update={"contracts": contracts}).model_dump(mode="json"))
    )
    out = tmp_path / "exp.json"
    argv = ["experiment", "--scenario", str(scenario), "--runs", "1", "--quiet", "--json", str(out)]
    assert main([*argv, "--out", str(tmp_path / "runs")]) == EXIT_FAILED
    row = json.loads(out.read_text())["runs"][0]
    assert not row["success"] and "deadline" in row["reason"]


class _StopError(Exception):
    pass


def _processes_under(folder: Path) -> list[int]:
    """PIDs whose command line names a path under `folder` (a cell's agents name their scenario
    file there, forked ones by their process title)."""
    pids = []
    for proc in Path("/proc").iterdir():
        try:
            line = (proc / "cmdline").read_bytes().decode(errors="replace")
            if proc.name.isdigit() and str(folder) in line:
                pids.append(int(proc.name))
        except OSError:
            continue
    return pids


@pytest.mark.cell
def test_stopping_an_experiment_of_two_cells_at_once_ends_both_and_leaves_no_process(
    tmp_path: Path, default: Scenario
) -> None:
    """The first run heard raises (as Ctrl-C would in the waiting thread): the other cell is
    mid-task then. The exception comes out, and no agent of either cell outlives the call."""
    heard: list[int] = []

    def on_run(record) -> None:
        heard.append(record.index)
        if len(heard) == 1:
            raise _StopError

    with pytest.raises(_StopError):
        run_experiment(default, tmp_path / "runs", runs=8, seed=3, jobs=2, on_run=on_run)
    assert len(heard) < 8  # the other cell did not go on with its runs
    assert _processes_under(tmp_path) == []
    assert len(list((tmp_path / "runs").glob("cell*/recording.mcap"))) == 2


def test_a_rig_no_view_can_fit_exits_2_naming_the_ranges(tmp_path: Path, default: Scenario) -> None:
    data = default.model_dump(mode="json")
    data.update(cameras=[], random_views={"count": 3, "fov_deg": [1.0, 1.2], "max_tries": 20})
    scenario = tmp_path / "blind.yaml"
    scenario.write_text(yaml.safe_dump(data))
    argv = ["experiment", "--scenario", str(scenario), "--runs", "2", "--quiet"]
    assert main([*argv, "--out", str(tmp_path / "runs")]) == EXIT_USAGE
    assert not (tmp_path / "runs").exists()


def test_random_views_replace_the_cameras_in_each_runs_scenario(default: Scenario) -> None:
    from agents.cli.experiment import with_random_views

    s = with_random_views(default, 3)
    plans = plan_runs(s, 3, seed=4, jitter_mm=25.0)
    assert [(p.start_mm, p.target_mm) for p in plans] == [
        (p.start_mm, p.target_mm) for p in plan_runs(default, 3, seed=4, jitter_mm=25.0)
    ]  # drawing a rig leaves the run's start and target as they were
    runs = [derive_scenario(s, p) for p in plans]
    assert all(r.random_views is None and r.cameras == p.cameras for r, p in zip(runs, plans, strict=True))
    assert len({r.cameras for r in runs}) == 3


def _done_pixels_fit(recording: str, scenario: Scenario, task_id: str | None = None) -> None:
    """Where the servo said done, every camera's tool point is the drawn camera's projection of
    the true tool position, within its tracking noise: the cell ran with the drawn rig (of
    which the manager contracts at least two; a unit late to bid may not serve)."""
    task = read_task(recording, task_id)
    served = [c for c in scenario.cameras if c.id in task.tracks]
    assert len(served) >= 2 and len(served) == len(task.tracks)
    end = task.truth_at_done
    assert end is not None
    for cam in served:
        seen = np.array(task.tracks[cam.id].tool_px[-1])
        assert np.linalg.norm(seen - camera_model(cam).project(np.array(end.tcp_mm))) < 6 * cam.noise_px


@pytest.mark.cell
def test_random_rig_runs_hold_their_cameras_and_repeat_from_their_folder(tmp_path: Path) -> None:
    out = tmp_path / "exp.json"
    argv = ["experiment", "--views", "random:3", "--runs", "2", "--seed", "9", "--quiet"]
    assert main([*argv, "--out", str(tmp_path / "runs"), "--json", str(out)]) == EXIT_OK
    data = json.loads(out.read_text())
    assert data["random_views"]["count"] == 3
    # a running cell's cameras are fixed: every drawn rig had a cell (and a recording) of its own
    assert len({r["recording"] for r in data["runs"]}) == 2
    from agents.cli.experiment import with_random_views

    plans = plan_runs(with_random_views(shipped_scenario("default"), 3), 2, seed=9, jitter_mm=25.0)
    for row, plan in zip(data["runs"], plans, strict=True):
        folder = Path(row["run_dir"])
        written = load_scenario(folder / "scenario.yaml")
        assert written.random_views is None and written.cameras == plan.cameras
        assert [v["id"] for v in row["views"]] == ["cam0", "cam1", "cam2"]
        _done_pixels_fit(row["recording"], written, row["task_id"])
    # the first run again, from its folder's scenario alone: the same cameras serve
    first = load_scenario(Path(data["runs"][0]["run_dir"]) / "scenario.yaml")
    again = run_cell(first, tmp_path / "again", port=free_tcp_port(), root=f"nfr{uuid.uuid4().hex[:8]}")
    assert again.success and again.recording is not None
    assert load_scenario(tmp_path / "again" / "scenario.yaml").cameras == plans[0].cameras
    _done_pixels_fit(again.recording, first)


def test_a_peg_inserted_after_done_counts_and_the_stated_error_is_judged() -> None:
    """The truth at done precedes the insertion: whether the peg went in is the cell's answer
    (the robot's truths over the whole task), and 'beyond 3 sigma' compares ground truth at done
    with the error the servo stated."""
    from agents.cell.experiment import RecordedTask, RunPlan, run_record, summarise
    from agents.cell.runner import CellOutcome
    from protocol import Truth

    at_done = Truth(v=1, sender="sim", seq=1, stamp_ns=1, tcp_mm=(0.0, 0.0, 3.0),
                    target_mm=(0.0, 0.0, 0.0), goal_mm=(0.0, 0.0, 0.0), peg_inserted=False)
    plan = RunPlan(index=0, seed=1, start_mm=(0.0, 0.0, 0.0), target_mm=(0.0, 0.0, 0.0))
    records = []
    for sigma, verified in ((0.5, True), (2.0, False)):
        out = CellOutcome(success=True, reason="criterion fired", iterations=5,
                          final_distance_mm=3.0, wall_time_s=1.0, peg_inserted=True,
                          code="inserted", sigma_mm=sigma, verified=verified)
        task = RecordedTask(truth_at_done=at_done)
        records.append(run_record(plan, out, at_done, task, insert_peg=True, found_mm=2.0))
    assert [r.peg_inserted for r in records] == [True, True]
    assert [r.beyond_3_sigma for r in records] == [True, False]
    s = summarise(records, 2.0, 2.0)
    assert (s.pegs_inserted, s.criterion_fired, s.unverified, s.beyond_3_sigma) == (2, 2, 1, 1)
    assert s.claimed_beyond_3mm == 0  # 3.0 mm is not more than 3 mm


def test_the_runs_a_cell_never_reached_start_again_in_a_fresh_one() -> None:
    from agents.cell.experiment import MAX_CELL_RESTARTS, runs_kept

    y, n = True, False
    assert runs_kept([y, y, y], cancelled=False, restarts=0) == 3  # every run settled
    assert runs_kept([y, y, n, n, n], cancelled=False, restarts=0) == 2  # run 1 ended the cell
    assert runs_kept([y, y, n, y, n], cancelled=False, restarts=0) == 2
    assert runs_kept([n, n, n], cancelled=False, restarts=0) == 3  # the cell never came up
    assert runs_kept([y, n, n], cancelled=True, restarts=0) == 3  # stopped by the user
    assert runs_kept([y, n, n], cancelled=False, restarts=MAX_CELL_RESTARTS) == 3

