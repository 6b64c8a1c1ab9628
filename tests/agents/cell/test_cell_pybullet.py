"""The rendered cell end to end: peg inserted, recording with pictures and poses that replays,
no agent of the method hears ground truth, and an image fault mid-task; and the tool's image
centre, which the wrist half hides in views from above."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pybullet as p
import pytest
from mcap.reader import make_reader

from agents.cell.launcher import Cell, free_tcp_port
from agents.cell.runner import run_cell
from agents.io.zenoh_session import open_session, wait_connected
from agents.vision.circle_fit import fit_visible_circle
from agents.vision.tracking import ColourSpec
from agents.vision.view_tracker import ViewTracker, colour_spec
from protocol import FailureCode, TaskCode
from recordings import TRANSFORM_TOPIC
from sim.pybullet_backend import PybulletBackend, encode_image
from sim.render import project_mm
from sim.scenario import ScriptedFault, load_scenario
from tests.conftest import wait_until

pytestmark = pytest.mark.cell  # every test here starts processes of a cell

SPHERE_ABOVE_TIP_M = 0.0625  # the tool sphere's centre above the peg tip (sim/puma.py)
RED = ColourSpec(hue_lo=170, hue_hi=8, sat_lo=120, val_lo=60)  # the tool sphere


def _schemas(path: str) -> dict[str, set[str]]:
    topics: dict[str, set[str]] = {}
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None
        for channel in summary.channels.values():
            schema = summary.schemas[channel.schema_id]
            topics.setdefault(schema.name, set()).add(channel.topic)
    return topics


def test_pybullet_cell_inserts_the_peg_and_its_recording_replays(tmp_path: Path,
                                                                 key_root: str) -> None:
    out = run_cell(load_scenario("pybullet"), tmp_path, port=free_tcp_port(), root=key_root,
                   timeout_s=120.0)
    assert out.success, out.reason
    assert out.code == TaskCode.INSERTED, (out.code, out.reason)
    # Units that find the tool by its motion track it within frames of the reveal: none of
    # them loses its contract for it (before, all three did in every fresh cell).
    cancelled = [e for e in out.events if e.get("kind") == "cancel"]
    assert not cancelled, cancelled
    assert out.recording is not None
    schemas = _schemas(out.recording)
    images = schemas.get("foxglove.CompressedImage", set())
    assert {f"{key_root}/cam/cam{i}/frame" for i in range(3)} <= images
    assert TRANSFORM_TOPIC in schemas.get("foxglove.FrameTransform", set())
    check = subprocess.run([sys.executable, "-m", "agents.cli", "replay", "--check",
                            out.recording], capture_output=True, text=True, timeout=120)
    assert check.returncode == 0, check.stdout + check.stderr
    assert "bit for bit" in check.stdout


def test_occluded_tool_mid_task_ends_in_success_or_a_clear_reason(tmp_path: Path,
                                                                   key_root: str) -> None:
    scenario = load_scenario("pybullet").model_copy(
        update={"faults": (ScriptedFault(camera="cam0", fault="occlude_tool", at_iteration=1),)}
    )
    out = run_cell(scenario, tmp_path, port=free_tcp_port(), root=key_root, timeout_s=120.0)
    assert out.success or out.reason, out
    if not out.success:
        ends = {TaskCode.TOO_FEW_VIEWS, TaskCode.INSERT_FAILED, TaskCode.INSERT_UNANSWERED}
        assert out.code in ends, (out.code, out.reason)
    faults = [e for e in out.events if e.get("code") in {FailureCode.NO_TOOL, FailureCode.NO_TARGET}]
    assert out.success or faults or out.reason


def test_method_agents_neither_hear_truth_nor_import_the_renderer(tmp_path: Path,
                                                                  key_root: str) -> None:
    scenario_file = tmp_path / "scenario.yaml"
    scenario_file.write_text(
        (Path(__file__).parents[3] / "sim/scenarios/pybullet.yaml").read_text())
    with Cell({}, root=key_root, port=free_tcp_port(), log_dir=tmp_path / "logs") as cell:
        for cam in ("cam0", "cam1", "cam2"):
            cell.start(f"sensor-{cam}", ["sensor", cam, "--scenario", str(scenario_file)])
        cell.start("manager", ["manager", "--scenario", str(scenario_file)])
        with open_session(cell.net) as session:
            wait_connected(session, 10.0)
            seen: set[str] = set()
            token = session.liveliness().declare_subscriber(
                cell.net.keys.alive_all(), lambda s: seen.add(str(s.key_expr)), history=True)
            deadline = time.monotonic() + 20.0
            while len(seen) < 4 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert len(seen) >= 4, seen
            truth = session.declare_publisher(cell.net.keys.sim_truth())
            control = session.declare_publisher(cell.net.keys.cam_frame("cam0"))
            # First what must get through (the check can see a subscriber), then what must not.
            wait_until(lambda: control.matching_status.matching, 10.0, "a subscriber of cam0's frames")
            assert not truth.matching_status.matching
            for entity in (truth, control, token):
                entity.undeclare()
    probe = ("import sys, agents.sensor_agent, agents.manager_agent;"
             "print(sorted(m for m in sys.modules if m == 'pybullet' or m in"
             " ('sim.render', 'sim.world', 'sim.pybullet_backend', 'sim.kinematic')))")
    run = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[]"


def _disc(centre: tuple[float, float], radius: float, bite: bool) -> np.ndarray:
    """A disc drawn with sub-pixel precision; `bite`: an ellipse in front hides its top."""
    shift, scale = 4, 16
    mask = np.zeros((100, 100), np.uint8)
    cx, cy = round(centre[0] * scale), round(centre[1] * scale)
    cv2.circle(mask, (cx, cy), round(radius * scale), 255, -1, cv2.LINE_8, shift)
    if bite:
        cv2.ellipse(mask, (cx, cy - round(radius * scale)), (round(1.2 * radius * scale),
                    round(0.7 * radius * scale)), 0, 0, 360, 0, -1, cv2.LINE_8, shift)
    return mask


@pytest.mark.parametrize("bite", [False, True])
def test_visible_circle_finds_a_partly_hidden_disc_centre(bite: bool) -> None:
    mask = _disc((40.3, 50.7), 9.0, bite)
    circle = fit_visible_circle(mask)
    assert circle is not None
    assert np.hypot(circle.centre[0] - 40.3, circle.centre[1] - 50.7) < 0.3, circle
    assert abs(circle.radius - 9.0) < 0.8
    if bite:  # the centroid of what is left is pulled away from the bite
        ys, _ = np.nonzero(mask)
        assert ys.mean() - 50.7 > 1.5


def test_visible_circle_refuses_too_short_a_rim_and_sees_little_rim_in_corners() -> None:
    sliver = _disc((50.0, 50.0), 12.0, False)
    sliver[:59] = 0  # about 90 degrees of the rim left
    for mask in (sliver, np.zeros((100, 100), np.uint8)):
        assert fit_visible_circle(mask) is None
    # The one-sided fit reads a square or an ellipse as a disc mostly hidden (its corners or
    # ends on the circle, its sides inside): little of the rim is seen, so the quality is low.
    square = np.zeros((100, 100), np.uint8)
    cv2.rectangle(square, (30, 30), (50, 50), 255, -1)
    ellipse = np.zeros((100, 100), np.uint8)
    cv2.ellipse(ellipse, ((50, 50), (30, 14), 20), 255, -1)
    for mask in (square, ellipse):
        fit = fit_visible_circle(mask)
        assert fit is None or fit.visible_share < 0.3, fit


def _sphere_mm(backend: PybulletBackend) -> np.ndarray:
    w = backend.world
    state = p.getLinkState(w.arm, w.tcp_link, computeForwardKinematics=True,
                           physicsClientId=w.client)
    rot = np.reshape(p.getMatrixFromQuaternion(state[5]), (3, 3))
    return (np.asarray(state[4]) + rot @ np.array([0.0, 0.0, -SPHERE_ABOVE_TIP_M])) * 1000.0


def test_tracked_tool_is_the_sphere_centre_in_rendered_views() -> None:
    """Found from its motion, then tracked at the goal, where the wrist hides the ball's top:
    within half a pixel of the projected sphere centre in every view, far nearer than the
    plain centroid of its colour."""
    scenario = load_scenario("pybullet")
    backend = PybulletBackend(scenario)
    try:
        trackers = {c: ViewTracker(colour_spec(scenario.tracking.target_colour))
                    for c in backend.cameras}

        def frames() -> dict[str, np.ndarray]:
            return {c: cv2.imdecode(np.frombuffer(encode_image(backend.render(c), "jpeg"),
                                                  np.uint8), cv2.IMREAD_COLOR)
                    for c in backend.cameras}

        for image_by_cam in (frames(), None):
            if image_by_cam is None:
                for k in range(4):  # the IK closes the remaining error in a few moves
                    backend.move(backend.goal_mm - backend.tcp, now_s=10.0 * (k + 1))
                image_by_cam = frames()
            for cam, image in image_by_cam.items():
                trackers[cam].update(image)
        assert np.linalg.norm(backend.goal_mm - backend.tcp) < 1.0
        images = frames()
        for cam, image in images.items():
            tracks = trackers[cam].update(image)
            assert tracks.tool is not None and tracks.tool.ok, (cam, tracks)
            truth = project_mm(backend.cameras[cam], _sphere_mm(backend)[None])[0]
            error = np.hypot(*np.subtract(tracks.tool.position_px, truth))
            ys, xs = np.nonzero(RED.mask_bgr(image))
            centroid_error = np.hypot(xs.mean() - truth[0], ys.mean() - truth[1])
            assert error < 0.5, (cam, error)
            assert centroid_error > 2 * error, (cam, centroid_error, error)
    finally:
        backend.close()
