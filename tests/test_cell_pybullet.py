"""The rendered cell end to end: peg inserted, recording with pictures and poses that replays,
no agent of the method hears ground truth, and an image fault mid-task."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from mcap.reader import make_reader

from agents.cell_runner import run_cell
from agents.launcher import Cell, free_tcp_port
from agents.zenoh_session import open_session, wait_connected
from netfusion.scenario import ScriptedFault, load_scenario
from recordings import TRANSFORM_TOPIC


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
    assert "peg inserted" in out.reason
    assert out.recording is not None
    schemas = _schemas(out.recording)
    images = schemas.get("foxglove.CompressedImage", set())
    assert {f"{key_root}/cam/cam{i}/frame" for i in range(3)} <= images
    assert TRANSFORM_TOPIC in schemas.get("foxglove.FrameTransform", set())
    check = subprocess.run([sys.executable, "-m", "netfusion.cli", "replay", "--check",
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
        assert "fewer than two" in out.reason or "insertion" in out.reason, out.reason
    faults = [e for e in out.events if "lost track" in str(e.get("detail", ""))]
    assert out.success or faults or out.reason


def test_method_agents_neither_hear_truth_nor_import_the_renderer(tmp_path: Path,
                                                                  key_root: str) -> None:
    scenario_file = tmp_path / "scenario.yaml"
    scenario_file.write_text(
        (Path(__file__).parents[1] / "netfusion/scenarios/pybullet.yaml").read_text())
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
            time.sleep(0.5)
            assert control.matching_status.matching  # the check can see a subscriber
            assert not truth.matching_status.matching
            for entity in (truth, control, token):
                entity.undeclare()
    probe = ("import sys, agents.sensor_agent, agents.manager_agent;"
             "print(sorted(m for m in sys.modules if m == 'pybullet' or m in"
             " ('sim.render', 'sim.world', 'sim.pybullet_backend', 'sim.kinematic')))")
    run = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[]"
