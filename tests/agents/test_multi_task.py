"""Several tasks in one cell: the reset command, worlds placed at a run's set-up, units that
start tracking afresh in a new world, a manager's task list and the cell that runs it."""

from __future__ import annotations

import json
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from agents.cell.experiment import RunPlan, plan_runs, read_tasks, rig_groups, task_of
from agents.cell.launcher import Processes, free_tcp_port
from agents.cell.runner import run_tasks
from agents.io.runtime import AgentIO
from agents.manager_agent import TaskSetUp, load_tasks
from agents.sim_agent import reset_refusal
from agents.vision.frames import FrameBuffer, Seen
from netfusion.errors import ConfigError
from protocol import (
    AcceptProposal,
    Agree,
    CallForProposals,
    FeatureFrame,
    Inform,
    Keys,
    MeasureRequest,
    Propose,
    Refuse,
    ResetCommand,
    TaskCode,
    UnitDescription,
    decode_as,
)
from sim.kinematic import KinematicWorld
from sim.scenario import Scenario, shipped_scenario
from tests.conftest import wait_until


@pytest.fixture
def default() -> Scenario:
    return shipped_scenario("default")


def _reset(**fields: object) -> ResetCommand:
    return ResetCommand(v=1, sender="manager", seq=1, stamp_ns=1, command_id="r1",
                        manager_id="manager", **fields)


def test_a_reset_is_refused_where_a_fresh_cell_would_refuse_its_set_up(default: Scenario) -> None:
    plan = plan_runs(default, 1, seed=3, jitter_mm=25.0)[0]
    assert reset_refusal(default, _reset(start_mm=plan.start_mm, target_mm=plan.target_mm)) == ""
    assert reset_refusal(default, _reset()) == ""  # the scenario's own set-up
    outside = (default.robot.workspace_max_mm[0] + 1.0, 0.0, 0.0)
    why = reset_refusal(default, _reset(start_mm=outside))
    assert why.startswith("refused: robot.start_mm: the start") and "outside the workspace" in why
    beyond = np.add(default.robot.workspace_max_mm, 10.0) - default.servo.goal_offset_mm
    far = (float(beyond[0]), 0.0, 0.0)  # its goal lies beyond the box
    assert "target.position_mm: the goal" in reset_refusal(default, _reset(target_mm=far))
    with pytest.raises(ValueError, match="finite"):  # no such command is ever decoded
        _reset(start_mm=(float("nan"), 0.0, 0.0))
    rendered = shipped_scenario("pybullet")
    corner = rendered.robot.workspace_max_mm  # inside the box, out of the Puma's reach
    assert "out of the arm's reach" in reset_refusal(rendered, _reset(start_mm=corner))


def test_a_kinematic_reset_puts_tool_and_target_where_it_is_told(default: Scenario) -> None:
    world = KinematicWorld(default)
    first = world.truth()
    plan = plan_runs(default, 2, seed=4, jitter_mm=25.0)[1]
    fresh = world.reset(seed=plan.seed, start_mm=plan.start_mm, target_mm=plan.target_mm)
    assert fresh.world_id != first.world_id
    assert fresh.tool_mm == plan.start_mm and fresh.target_mm == plan.target_mm
    np.testing.assert_allclose(np.subtract(fresh.goal_mm, fresh.target_mm), default.servo.goal_offset_mm)
    # the same seed draws the same noise as a fresh world of that run's scenario would
    alone = KinematicWorld(default.model_copy(update={
        "seed": plan.seed,
        "robot": default.robot.model_copy(update={"start_mm": plan.start_mm}),
        "target": default.target.model_copy(update={"position_mm": plan.target_mm}),
    }))
    cam = default.cameras[0].id
    assert world.observe(cam) == alone.observe(cam)


def test_a_rendered_reset_places_arm_and_cube_or_refuses_and_stays_usable() -> None:
    from sim.pybullet_backend import PybulletBackend

    scenario = shipped_scenario("pybullet")
    world = PybulletBackend(scenario)
    try:
        plan = plan_runs(scenario, 2, seed=1, jitter_mm=25.0)[1]
        fresh = world.reset(seed=plan.seed, start_mm=plan.start_mm, target_mm=plan.target_mm)
        np.testing.assert_allclose(fresh.tool_mm, plan.start_mm, atol=0.05)
        np.testing.assert_allclose(fresh.target_mm[:2], plan.target_mm[:2], atol=1e-6)
        assert fresh.target_mm[2] == scenario.target.position_mm[2]  # the cube stands on the table
        with pytest.raises(ValueError, match="outside the workspace"):  # the world's own check
            world.reset(start_mm=(100.0, 0.0, 240.0))
        after = world.truth()
        assert after.world_id != fresh.world_id  # fresh again, at the set-up it had
        np.testing.assert_allclose(after.tool_mm, plan.start_mm, atol=0.05)
    finally:
        world.close()


def test_runs_share_a_cell_unless_their_rigs_differ(default: Scenario) -> None:
    plans = plan_runs(default, 4, seed=1, jitter_mm=25.0)
    assert rig_groups(plans) == [plans]
    from agents.cli.experiment import with_random_views

    drawn = plan_runs(with_random_views(default, 3), 3, seed=1, jitter_mm=25.0)
    assert rig_groups(drawn) == [[p] for p in drawn]
    same = [RunPlan(i, i, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), drawn[0].cameras) for i in range(2)]
    assert rig_groups([*same, drawn[1]]) == [same, [drawn[1]]]
    assert task_of(plans[2]) == TaskSetUp("run002", plans[2].seed, plans[2].start_mm, plans[2].target_mm)


def test_a_task_list_is_read_or_refused_naming_the_file(tmp_path: Path) -> None:
    good = tmp_path / "tasks.json"
    good.write_text(json.dumps([{"task_id": "run000", "seed": 3, "start_mm": [1, 2, 3]},
                                {"task_id": "run001"}]))
    assert load_tasks(good) == [TaskSetUp("run000", 3, (1.0, 2.0, 3.0)), TaskSetUp("run001")]
    for bad in ([], [{"task_id": "a b"}], [{"task_id": "x"}, {"task_id": "x"}],
                [{"task_id": "x", "start_mm": [1, 2]}], {"task_id": "x"},
                [{"task_id": "x", "target_mm": [1e999, 0, 0]}]):
        path = tmp_path / "bad.json"
        path.write_text(json.dumps(bad))
        with pytest.raises(ConfigError, match=r"bad\.json"):
            load_tasks(path)
    with pytest.raises(ConfigError, match=r"missing\.json"):
        load_tasks(tmp_path / "missing.json")


def test_clearing_a_frame_buffer_keeps_its_waiter_waiting_for_new_frames() -> None:
    frames = FrameBuffer()
    frames.add(Seen(0, 10, (1.0, 1.0), (2.0, 2.0)))
    got: list[list[Seen]] = []
    waiter = threading.Thread(target=lambda: got.append(frames.wait_newer(0, 2, 10.0)))
    waiter.start()
    frames.clear()
    new = [Seen(i, 20 + i, (5.0, 5.0), (2.0, 2.0)) for i in (1, 2)]
    for s in new:
        frames.add(s)
    waiter.join(10.0)
    assert got == [new]  # the old world's frame is never handed out


@pytest.mark.cell
def test_a_unit_forgets_the_old_world_when_frames_of_a_new_one_come(
    agents: Processes, session, net,
) -> None:
    """A unit fed features of world A, then of world B: a measurement of five frames has only
    B's three (it waits, then averages what B gave), never A's mixed in. (Without the reset it
    averages two of A's frames with B's three.)"""
    cam = "cam-xy"
    agents.start("sensor", ["sensor", cam, "--scenario", "default"])
    keys = Keys(net.root)
    io = AgentIO(session, keys, "manager", "tester")
    unit = "unit-cam-xy"
    wait_until(lambda: _alive(session, keys, unit), 15.0, "the unit's token")

    stamp = [1_000]

    # One session publishes and asks, so the unit takes the frames before the query after them.
    def feed(world: str, x: float, count: int) -> None:
        for i in range(count):
            stamp[0] += 1
            io.publish(keys.cam_features(cam), FeatureFrame, camera_id=cam, frame_seq=stamp[0],
                       capture_ns=stamp[0], width=640, height=480, world_id=world,
                       tool_px=(x + 0.1 * i, 100.0 + 0.1 * i), target_px=(320.0 + 0.1 * i, 240.0))

    def sees_both() -> bool:
        feed("world-a", 100.0, 12)  # the first ones may go before the unit's interest is known
        for reply in session.get(keys.sensor_describe(unit), timeout=2.0):
            if reply.ok is not None:
                d = decode_as(reply.ok.payload.to_bytes(), UnitDescription)
                return d.sees_tool and d.sees_target
        return False

    wait_until(sees_both, 15.0, "the unit to track world A")
    cfp = io.make(CallForProposals, conversation_id="tester.r1", manager_id="tester", task_id="t1",
                  reply_by_ns=time.time_ns() + 10**9, max_contractors=1)
    bids = io.ask(keys.sensor_cfp(unit), cfp, (Propose, Refuse), timeout_s=3.0, topic="cfp")
    assert bids and isinstance(bids[0][1], Propose), bids
    award = io.make(AcceptProposal, conversation_id="tester.r1", contract_id="tester.c1",
                    manager_id="tester", unit_id=unit)
    assert io.ask(keys.sensor_contract(unit), award, Agree, timeout_s=3.0, topic="contract")[0][1].accepted
    feed("world-b", 300.0, 3)

    def measured() -> Inform:
        req = io.make(MeasureRequest, contract_id="tester.c1", unit_id=unit, newer_than_ns=0,
                      frames=5, timeout_ms=1000)
        return io.ask(keys.sensor_measure(unit), req, Inform, timeout_s=3.0, topic="measure")[0][1]

    # Publications and queries need not arrive in the order sent: measure until B's last
    # frame is in the answer, then it holds B's frames alone.
    answers: list[Inform] = []
    wait_until(lambda: answers.append(measured()) or answers[-1].frame_seq == stamp[0], 15.0,
               "a measurement that has world B's last frame")
    got = answers[-1]
    assert got.frames_used == 3 and abs(got.tool_px[0] - 300.1) < 1e-6, got


def _alive(session, keys: Keys, unit: str) -> bool:
    return any(r.ok is not None for r in session.liveliness().get(keys.alive("sensor", unit),
                                                                  timeout=1.0))


@pytest.mark.cell
def test_one_cell_runs_tasks_in_turn_each_in_its_own_world(tmp_path: Path, default: Scenario) -> None:
    """Three tasks, the middle one's start outside the workspace: it fails with the robot's
    refusal and changes nothing; the others start where their set-up says and succeed."""
    plans = plan_runs(default, 3, seed=2, jitter_mm=25.0)
    tasks = [task_of(p) for p in plans]
    outside = (default.robot.workspace_max_mm[0] + 50.0, 0.0, 0.0)
    tasks[1] = TaskSetUp("run001", plans[1].seed, outside, plans[1].target_mm)
    outs = run_tasks(default, tmp_path / "cell", tasks, port=free_tcp_port(),
                     root=f"nft{uuid.uuid4().hex[:8]}")
    assert [o.success for o in outs] == [True, False, True]
    assert outs[1].code == TaskCode.ROBOT_FAILED.value and "refused the reset" in outs[1].reason
    recorded = read_tasks(outs[0].recording)
    assert list(recorded) == ["run000", "run001", "run002"]
    worlds = set()
    for i in (0, 2):
        end = recorded[f"run{i:03d}"].truth_at_done
        assert end is not None and end.target_mm == plans[i].target_mm
        assert np.linalg.norm(np.subtract(end.tcp_mm, end.goal_mm)) < 3.0
        worlds.add(end.world_id)
    assert len(worlds) == 2
    assert recorded["run001"].fusion_steps == 0
