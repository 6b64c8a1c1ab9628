"""`netfusion up --live` on the kinematic cell, watched by a real WebSocket client."""

from __future__ import annotations

import json
import time
import uuid
from pathlib import Path

import pytest
import yaml
import zenoh
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.Log_pb2 import Log

from agents.cell.launcher import free_tcp_port, spawn, terminate, wait_listening
from agents.io.zenoh_session import NetworkConfig, open_session, wait_connected
from protocol import Inform, QueryLog, decode, decode_as
from sim.scenario import load_scenario
from tests.agents.live.foxglove_client import FoxgloveClient


def wait_until(condition, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True

pytestmark = pytest.mark.cell

CAMERA = "cam-xz"


def _stamp(ts) -> int:
    return ts.seconds * 1_000_000_000 + ts.nanos


def _slow_default(tmp_path: Path) -> Path:
    """The default scenario with the manager paced at 250 ms a move: the task lasts long enough
    (about 18 moves) for the client to watch it and call a fault mid-task."""
    data = load_scenario("default").model_dump(mode="json")
    data["contracts"]["min_move_interval_ms"] = 250.0
    path = tmp_path / "slow.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    return path


def test_a_viewer_sees_each_frame_with_the_units_measurement_and_injects_a_fault(tmp_path: Path) -> None:
    router_port, live_port, root = free_tcp_port(), free_tcp_port(), f"nf-{uuid.uuid4().hex[:8]}"
    up = spawn(["up", str(_slow_default(tmp_path)), "--live", "--live-port", str(live_port),
                "--port", str(router_port), "--root", root, "--run-dir", str(tmp_path / "run"),
                "--json", str(tmp_path / "out.json"), "--quiet"], log_path=tmp_path / "up.log")
    endpoint = f"tcp/127.0.0.1:{router_port}"
    informs: dict[int, Inform] = {}

    def on_measure(sample: zenoh.Sample) -> None:
        log = decode_as(sample.payload.to_bytes(), QueryLog)
        for reply in log.replies:
            msg = decode(json.dumps(reply.payload).encode()) if reply.ok else None
            if isinstance(msg, Inform) and msg.camera_id == CAMERA:
                informs[msg.capture_ns] = msg

    try:
        wait_listening("127.0.0.1", live_port, 60.0, up)
        net = NetworkConfig(connect=[endpoint], listen=[endpoint], root=root)
        with open_session(net) as session, FoxgloveClient(f"ws://127.0.0.1:{live_port}") as viewer:
            assert wait_connected(session, 10.0)
            sub = session.declare_subscriber(net.keys.log("manager", "measure"), on_measure)
            image, notes = f"/cam/{CAMERA}/image", f"/cam/{CAMERA}/annotations"
            viewer.subscribe([image, notes, "/events"])

            def stamps(topic: str, cls) -> dict[int, object]:
                out = {}
                for _, payload in list(viewer.received[topic]):
                    msg = cls()
                    msg.ParseFromString(payload)
                    out[_stamp(msg.timestamp if cls is CompressedImage else msg.circles[0].timestamp)] = msg
                return out

            def matched() -> list[int]:
                frames, marks = stamps(image, CompressedImage), stamps(notes, ImageAnnotations)
                return sorted(set(frames) & set(marks) & set(informs))

            # 1-2: frames whose annotation is the unit's measurement of that same frame
            assert viewer.wait_for(lambda: len(matched()) >= 3, 60.0), "no frame with its measurement"
            marks = stamps(notes, ImageAnnotations)
            for ns in matched():
                tool, target = marks[ns].circles[0].position, marks[ns].circles[1].position
                assert (tool.x, tool.y) == informs[ns].tool_px
                assert (target.x, target.y) == informs[ns].target_px
            # 3: the inject service's fault shows in the events
            answer = viewer.call("/netfusion/inject", {"target": CAMERA, "fault": "noisy",
                                                       "params": {"sigma_px": 2.0}})
            assert answer["exit_code"] == 0, answer
            assert answer["answers"][0]["code"] == "applied"

            def logged(text: str) -> bool:
                for _, payload in list(viewer.received["/events"]):
                    log = Log()
                    log.ParseFromString(payload)
                    if text in log.message:
                        return True
                return False

            assert viewer.wait_for(lambda: logged(f"applied noisy {{'sigma_px': 2.0}} at {CAMERA}"), 10.0)
            cleared = viewer.call("/netfusion/clear", {"target": CAMERA})
            assert cleared["exit_code"] == 0 and cleared["answers"][0]["fault"] == "clear"
            assert viewer.wait_for(lambda: logged(f"applied clear {{}} at {CAMERA}"), 10.0)
            # Pause: the manager ends the move under way and measures no more until resumed.
            paused = viewer.call("/netfusion/pause", {})
            assert paused["exit_code"] == 0 and paused["answers"][0]["paused"] is True, paused
            assert viewer.wait_for(lambda: logged("paused at iteration"), 10.0)
            heard = [len(informs), time.monotonic()]

            def quiet_for(seconds: float) -> bool:
                if len(informs) != heard[0]:
                    heard[:] = [len(informs), time.monotonic()]
                return time.monotonic() - heard[1] >= seconds

            assert wait_until(lambda: quiet_for(1.0), 10.0), "the paused manager kept measuring"
            held = len(informs)
            resumed = viewer.call("/netfusion/resume", {})
            assert resumed["answers"][0]["paused"] is False
            assert resumed["answers"][0]["iteration"] <= paused["answers"][0]["iteration"] + 1
            assert wait_until(lambda: len(informs) > held, 10.0), "the resumed manager did not measure"
            sub.undeclare()
        assert up.wait(120) in (0, 1)  # the task's outcome is not this test's matter
        outcome = json.loads((tmp_path / "out.json").read_text())
        assert outcome["exit_codes"].get("view") == 0, outcome["exit_codes"]
    finally:
        terminate(up, 10.0)
