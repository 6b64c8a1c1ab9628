"""The rendered cell through the real-camera path (`up --cameras http`): the sim serves its views
as MJPEG streams, the units open the URLs with OpenCV, no frame reaches them over Zenoh; and
source faults mid-task: a contracted camera's stream that stops, a unit with a wrong URL and a
unit whose video file ends. Each unit says so (its code in the manager's events), the work is
tendered again, nothing hangs, the peg goes in and the recording replays bit for bit."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from agents.cell.launcher import Cell, free_tcp_port
from agents.cell.runner import Watcher, run_cell
from agents.sources.ip_cameras import served_over_http
from agents.sources.mjpeg_server import stream_url
from protocol import EventKind, FailureCode, RefuseCode
from recordings.reader import read_json
from sim.scenario import ScriptedFault, load_scenario
from tests.conftest import wait_until

pytestmark = pytest.mark.cell  # starts the processes of a cell


def short_clip(path: Path, frames: int = 20) -> None:
    """A video of a camera's size that plays a second and ends."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 20.0, (640, 480))
    for i in range(frames):
        writer.write(np.full((480, 640, 3), 60 + i, np.uint8))
    writer.release()


def test_cameras_over_http_and_source_faults_mid_task(tmp_path: Path, key_root: str) -> None:
    http_port = free_tcp_port()
    scenario = served_over_http(load_scenario("pybullet"), http_port).model_copy(update={
        # cam0's sim camera renders nothing from the second correction on: its stream stops
        "faults": (ScriptedFault(camera="cam0", fault="dropped", at_iteration=2),)})
    clip = tmp_path / "clip.mkv"
    short_clip(clip)
    wrong = stream_url("127.0.0.1", free_tcp_port(), "cam2")  # nobody serves there

    def join_mid_task(cell: Cell, watcher: Watcher) -> None:
        wait_until(lambda: watcher.last_step is not None or watcher.done.is_set(), 90.0, "the first step")
        run_scenario = str(tmp_path / "run" / "scenario.yaml")
        for unit, source in (("unit-wrong", wrong), ("unit-file", str(clip))):
            cell.start(unit, ["sensor", "cam2", "--id", unit, "--source", source,
                              "--scenario", run_scenario])

    out = run_cell(scenario, tmp_path / "run", port=free_tcp_port(), root=key_root, timeout_s=150.0,
                   during=join_mid_task, sim_args=["--http-cameras", str(http_port)])
    logs = tmp_path / "run" / "logs"
    for cam in ("cam0", "cam1", "cam2"):  # frames came from the URLs, none over Zenoh
        text = (logs / f"sensor-{cam}.log").read_text()
        assert f"frames from {stream_url('127.0.0.1', http_port, cam)}" in text
        assert "frames from zenoh" not in text
    assert out.success, out.reason
    assert out.peg_inserted, out.reason

    # Every event of the task, from the manager's telemetry in the recording (the result keeps
    # only the newest).
    events = [e for _, m in read_json(out.recording, [f"{key_root}/manager/manager/telemetry"])
              for e in m.get("events", [])]

    def coded(kind: EventKind, unit: str, code: str) -> list[dict]:
        return [e for e in events if e["kind"] == kind and e.get("unit_id") == unit and e.get("code") == code]

    stalled = FailureCode.SOURCE_STALLED.value
    assert coded(EventKind.FAILURE, "unit-cam0", stalled), "the stopped stream is not reported"
    ended = coded(EventKind.CANCEL, "unit-cam0", stalled)
    assert ended, "the stopped stream's contract did not end"
    after = [e for e in events if e["iteration"] >= ended[0]["iteration"]]
    assert any(e["kind"] == EventKind.TENDER for e in after), "the work was not tendered again"
    assert coded(EventKind.REFUSE, "unit-wrong", RefuseCode.SOURCE_UNAVAILABLE.value)
    assert coded(EventKind.REFUSE, "unit-file", RefuseCode.SOURCE_ENDED.value)
    assert coded(EventKind.REFUSE, "unit-cam0", RefuseCode.SOURCE_STALLED.value) or \
        coded(EventKind.REFUSE, "unit-cam0", RefuseCode.SOURCE_UNAVAILABLE.value)

    check = subprocess.run([sys.executable, "-m", "agents.cli", "replay", "--check", out.recording],
                           capture_output=True, text=True, timeout=120)
    assert check.returncode == 0, check.stdout + check.stderr
