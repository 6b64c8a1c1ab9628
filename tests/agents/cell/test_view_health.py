"""Ground truth judges the views: tracked points against the world's own projections."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from agents.cell.view_health import HEALTHY_PX, assess, healthy_limit_px, projector, recorded_steps
from protocol import FusionStep, Stamper, Truth, ViewObservation
from protocol.codec import encode
from recordings.writer import Recorder
from sim.rigs import tool_point_offset_mm
from sim.scenario import shipped_scenario


def _steps(scenario, offsets_px: dict[str, float], n: int = 4):
    """n steps whose views report the true images, each camera's shifted by its offset (px)."""
    sim, manager = Stamper("sim"), Stamper("manager")
    cams = {c.id: projector(scenario, c) for c in scenario.cameras}
    out = []
    for k in range(n):
        tcp = np.array(scenario.robot.start_mm) + np.array([10.0 * k, 0.0, -5.0 * k])
        target = np.array(scenario.target.position_mm)
        truth = sim.make(Truth, tcp_mm=tuple(tcp), target_mm=tuple(target), goal_mm=tuple(target),
                         peg_inserted=False, command_id=f"c{k}", world_id="w1")
        tool_pt = tcp + tool_point_offset_mm(scenario)
        obs = []
        for cid, project in cams.items():
            t, g = project(np.stack([tool_pt, target])) + offsets_px.get(cid, 0.0)
            obs.append(ViewObservation(camera_id=cid, tool_px=tuple(t), target_px=tuple(g)))
        step = manager.make(FusionStep, manager_id="m0", task_id="t0", step=k, observations=tuple(obs),
                            executed_mm=None, decision="correction", command_mm=(0.0, 0.0, 0.0),
                            command_id=f"c{k}", world_id="w1")
        out.append((step, truth))
    return out


def health_limit(s) -> float:
    return healthy_limit_px(s, s.cameras[0])


def test_true_images_are_healthy_and_a_shifted_view_is_not() -> None:
    for name in ("pybullet", "default"):
        s = shipped_scenario(name)
        bad = s.cameras[0].id
        health = assess(s, _steps(s, {bad: 2.5 * health_limit(s)}))
        assert set(health) == {c.id for c in s.cameras}
        assert not health[bad].healthy and health[bad].max_tool_error_px > 2 * health_limit(s)
        for c in s.cameras[1:]:
            assert health[c.id].healthy and health[c.id].max_tool_error_px < 1e-6, name


def test_steps_are_joined_with_their_own_truth_from_a_recording(tmp_path: Path) -> None:
    """A truth heard after a later command does not stand for an earlier step's."""
    s = shipped_scenario("pybullet")
    steps = _steps(s, {})
    path = tmp_path / "r.mcap"
    with Recorder(path) as rec:
        t = 1_000_000_000
        for _, truth in steps:  # the truths first, then the steps: order does not matter
            rec.record("nf/sim/truth", encode(truth), log_time_ns=(t := t + 1))
        for step, _ in steps:
            rec.record("nf/manager/m0/fusion", encode(step), log_time_ns=(t := t + 1))
    joined = recorded_steps(path)
    assert [(a.step, b.command_id) for a, b in joined] == [(k, f"c{k}") for k in range(len(steps))]
    assert all(v.healthy for v in assess(s, joined).values())


def test_an_experiment_counts_a_healthy_view_the_filter_cancelled(tmp_path: Path) -> None:
    """Of two views the innovation test cancelled, the one ground truth holds healthy is a false
    alarm; the one whose tracking was 7.5 px off is not."""
    from agents.cell.experiment import healthy_cancelled
    from agents.cell.runner import CellOutcome

    s = shipped_scenario("pybullet")
    good, bad = s.cameras[1].id, s.cameras[0].id
    path = tmp_path / "r.mcap"
    with Recorder(path) as rec:
        t = 1_000_000_000
        for step, truth in _steps(s, {bad: 2.5 * HEALTHY_PX}):
            rec.record("nf/sim/truth", encode(truth), log_time_ns=(t := t + 1))
            rec.record("nf/manager/m0/fusion", encode(step), log_time_ns=(t := t + 1))
    events = [{"kind": "innovation", "unit_id": f"unit-{c}", "detail": "", "iteration": 3}
              for c in (good, bad)]
    out = CellOutcome(success=True, reason="", iterations=5, final_distance_mm=1.0, wall_time_s=1.0,
                      events=events, recording=str(path))
    assert healthy_cancelled(s, out, "t0") == [good]
    assert healthy_cancelled(s, out, "another task") == []
