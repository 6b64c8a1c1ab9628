"""The scenario check refuses, when the file is read, what a process of the cell would refuse at
start-up: camera geometry, too few cameras, a goal outside the workspace, unreachable poses."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from netfusion.errors import ConfigError
from sim.puma import PumaSpec, forward_kinematics, reach_refusal, wrist_reach_m
from sim.scenario import load_scenario, parse_scenario, shipped_names, view_refusal

XZ = {"id": "cam-xz", "eye_mm": [0.0, -1700.0, 80.0], "look_at_mm": [50.0, 300.0, 80.0]}
YZ = {"id": "cam-yz", "eye_mm": [2050.0, 300.0, 80.0], "look_at_mm": [50.0, 300.0, 80.0]}
AT_ITSELF = {"id": "cam-a", "eye_mm": [50.0, 300.0, 80.0], "look_at_mm": [50.0, 300.0, 80.0]}


def _with(name: str = "default", **changes: object) -> dict:
    data = load_scenario(name).model_dump(mode="json")
    data.update(changes)
    return data


def _refused(data: dict) -> str:
    with pytest.raises(ConfigError) as e:
        parse_scenario(data, "test.yaml")
    return str(e.value)


@pytest.mark.parametrize("name", shipped_names())
def test_shipped_scenarios_pass(name: str) -> None:
    load_scenario(name)


@pytest.mark.parametrize(
    ("cameras", "field", "why"),
    [
        ([AT_ITSELF, XZ], "cameras.0.look_at_mm", "look-at point equals the position"),
        ([XZ, {**YZ, "up": [1.0, 0.0, 0.0]}], "cameras.1.up", "parallel to the view direction"),
        ([XZ, {**YZ, "up": [0.0, 0.0, 0.0]}], "cameras.1.up", "up vector is zero"),
        ([XZ], "cameras", "at least 2 cameras that see the target, got 1"),
        ([XZ, {**YZ, "sees_target": False}], "cameras", "got 1 (cam-xz of 2)"),
    ],
)
def test_camera_refusals_name_the_field(cameras: list, field: str, why: str) -> None:
    text = _refused(_with(cameras=cameras))
    assert text.startswith("test.yaml: invalid scenario")
    assert f"  {field}: " in text and why in text


def test_a_field_of_view_the_renderer_refuses_is_refused() -> None:
    text = _refused(_with(cameras=[XZ, {**YZ, "fov_deg": 175.0}]))
    assert "cameras.1.fov_deg" in text


def test_the_renderer_and_the_scenario_share_one_camera_rule() -> None:
    from sim.render import CameraConfig

    for eye, at, up in [((1, 2, 3), (1, 2, 3), (0, 0, 1)), ((0, 0, 1000), (0, 0, 0), (0, 0, 1))]:
        why = view_refusal(eye, at, up)
        assert why
        with pytest.raises(ValueError, match=why):
            CameraConfig("c", eye, at, up)
    assert view_refusal((1000, 0, 0), (0, 0, 0), (0, 0, 1)) == ""


def test_contracts_and_servo_settings_that_cannot_staff_the_fusion_are_refused() -> None:
    cams = [XZ, YZ, {**XZ, "id": "cam-3"}]
    text = _refused(_with(cameras=cams, contracts={"max_contractors": 2}, servo={"min_cameras": 3}))
    assert "  contracts.max_contractors: 2 is below servo.min_cameras (3)" in text
    text = _refused(_with(servo={"test_moves_mm": [[0, 0, 50], [0, 0, 100], [50, 0, 0]]}))
    assert "  servo.test_moves_mm: test moves are not linearly independent" in text


def test_a_goal_outside_the_workspace_is_refused() -> None:
    text = _refused(_with(target={"position_mm": [-50.0, 340.0, 590.0]},
                          servo={"goal_offset_mm": [0.0, 0.0, 20.0]}))
    assert "  target.position_mm: the goal [-50.0, 340.0, 610.0] mm lies outside the workspace" in text


def test_a_jittered_start_must_stay_inside_the_workspace() -> None:
    render = {**load_scenario("pybullet").render.model_dump(), "randomise": True, "start_jitter_mm": 240.0}
    text = _refused(_with("pybullet", render=render))
    assert "  robot.start_mm: the start [230.0, -300.0, 0.0]..[710.0, 180.0, 480.0] mm (jittered)" in text


@pytest.mark.parametrize(
    ("start", "why"),
    [([1200.0, 0.0, 240.0], "out of the arm's reach"), ([50.0, 0.0, 400.0], "base axis")],
)
def test_a_start_the_puma_cannot_reach_is_refused(start: list, why: str) -> None:
    robot = {**load_scenario("pybullet").robot.model_dump(), "start_mm": start,
             "workspace_min_mm": [-1500.0, -1500.0, 5.0], "workspace_max_mm": [1500.0, 1500.0, 650.0]}
    text = _refused(_with("pybullet", robot=robot))
    assert "  robot.start_mm: " in text and why in text


def test_the_reach_rule_holds_for_every_posture_of_the_arm() -> None:
    """Every wrist position forward kinematics gives (elbow within its limits) passes the rule:
    it refuses only what the arm cannot reach, whatever the orientation."""
    spec = PumaSpec()
    near, far = wrist_reach_m(spec)
    rng = np.random.default_rng(4)
    for _ in range(2000):
        q = rng.uniform(spec.lower_rad, spec.upper_rad)
        pose = forward_kinematics(spec, q)
        wrist = pose[:3, 3] - spec.tool_length * pose[:3, 2]
        # The peg-down tool point whose wrist is here:
        tcp_mm = (wrist - np.array([0.0, 0.0, spec.tool_length])) / 1e-3
        assert reach_refusal(tuple(tcp_mm), spec=spec) == "", q
        d = np.sqrt(np.sum((wrist - (0, 0, spec.d[0])) ** 2) - spec.d[2] ** 2)
        assert near - 1e-9 <= d <= far + 1e-9


def test_what_the_reach_rule_refuses_the_pybullet_world_refuses() -> None:
    from sim.envelope import SafetyEnvelope
    from sim.world import PybulletWorld, WorldConfig

    start = (1200.0, 0.0, 240.0)
    assert reach_refusal(start)
    wide = SafetyEnvelope(300.0, (-1500.0, -1500.0, 5.0), (1500.0, 1500.0, 650.0))
    with pytest.raises(ValueError, match="not reachable"):
        PybulletWorld(WorldConfig(start_tcp_mm=start, envelope=wide, renderer="tiny"))


def test_up_refuses_a_bad_scenario_before_any_process_starts(tmp_path: Path) -> None:
    """One camera at its own look-at point: exit 2 naming the file and the fields, at once; no
    run folder, so no process of the cell was started (each writes its log there)."""
    bad = tmp_path / "one-camera.yaml"
    bad.write_text(yaml.safe_dump({"name": "bad", "cameras": [AT_ITSELF]}), encoding="utf-8")
    run_dir = tmp_path / "run"
    before = os.times()
    started = time.monotonic()
    run = subprocess.run([sys.executable, "-m", "agents.cli", "up", str(bad), "--run-dir", str(run_dir)],
                         capture_output=True, text=True, timeout=60, check=False)
    wall = time.monotonic() - started
    after = os.times()
    cpu = (after.children_user - before.children_user) + (after.children_system - before.children_system)
    assert run.returncode == 2, run.stderr
    assert str(bad) in run.stderr
    assert "cameras.0.look_at_mm: camera cam-a: look-at point equals the position" in run.stderr
    assert "cameras: the fusion needs at least 2 cameras" in run.stderr
    assert not run_dir.exists()
    # The work is the check alone: well under 2 s of CPU (about 0.8 s, most of it imports). The
    # wall time on a loaded machine is several times that, and far below a cell's start.
    assert cpu < 2.0, cpu
    assert wall < 15.0, wall
