"""`netfusion up --live` on the kinematic cell, watched by real WebSocket clients: Python
`websockets`, and the npm client `@foxglove/ws-protocol` where node and npm are installed (the
client's packages are installed for the run where `npm install` was not run in
tests/agents/live/node)."""

from __future__ import annotations

import base64
import contextlib
import json
import shutil
import subprocess
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
import zenoh
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from agents.cell.launcher import free_tcp_port, spawn, terminate, wait_listening
from agents.io.zenoh_session import NetworkConfig, open_session, wait_connected
from agents.live.access import Listening
from agents.live.server import LiveServer
from protocol import Inform, Keys, QueryLog, decode, decode_as
from sim.scenario import load_scenario
from tests.agents.live.foxglove_client import FoxgloveClient
from tests.conftest import wait_until

pytestmark = pytest.mark.cell

CAMERA = "cam-xz"
IMAGE, NOTES = f"/cam/{CAMERA}/image", f"/cam/{CAMERA}/annotations"
NODE_CLIENT = Path(__file__).with_name("node")
NOISY = {"target": CAMERA, "fault": "noisy", "params": {"sigma_px": 2.0}}
NOISY_LOGGED = f"applied noisy {{'sigma_px': 2.0}} at {CAMERA}"


def _slow_default(tmp_path: Path) -> Path:
    """The default scenario with the manager paced at 250 ms a move: the task lasts long enough
    (about 18 moves) for a client to watch it and call a fault mid-task."""
    data = load_scenario("default").model_dump(mode="json")
    data["contracts"]["min_move_interval_ms"] = 250.0
    path = tmp_path / "slow.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    return path


class LiveCell:
    """A running `netfusion up --live`, and the unit's measurements of CAMERA heard over Zenoh
    (the manager's measure log) by capture stamp."""

    def __init__(self, live_port: int) -> None:
        self.url = f"ws://127.0.0.1:{live_port}"
        self.informs: dict[int, Inform] = {}
        self.session: zenoh.Session | None = None  # the test's own, on the cell's router
        self.keys = Keys()

    def on_measure(self, sample: zenoh.Sample) -> None:
        log = decode_as(sample.payload.to_bytes(), QueryLog)
        for reply in log.replies:
            msg = decode(json.dumps(reply.payload).encode()) if reply.ok else None
            if isinstance(msg, Inform) and msg.camera_id == CAMERA:
                self.informs[msg.capture_ns] = msg

    def matched(self, images: list[bytes], notes: list[bytes]) -> dict[int, ImageAnnotations]:
        """The annotations of frames the client received, by stamp, that the unit measured."""
        stamps = set()
        for payload in images:
            img = CompressedImage()
            img.ParseFromString(payload)
            stamps.add(img.timestamp.seconds * 1_000_000_000 + img.timestamp.nanos)
        out = {}
        for payload in notes:
            a = ImageAnnotations()
            a.ParseFromString(payload)
            ts = a.circles[0].timestamp
            ns = ts.seconds * 1_000_000_000 + ts.nanos
            if ns in stamps and ns in self.informs:
                out[ns] = a
        return out

    def check_matches(self, matched: dict[int, ImageAnnotations]) -> None:
        for ns, a in matched.items():
            tool, target = a.circles[0].position, a.circles[1].position
            assert (tool.x, tool.y) == self.informs[ns].tool_px
            assert (target.x, target.y) == self.informs[ns].target_px


def logged(payloads: list[bytes], text: str) -> bool:
    for payload in payloads:
        log = Log()
        log.ParseFromString(payload)
        if text in log.message:
            return True
    return False


@contextlib.contextmanager
def live_cell(tmp_path: Path, *, finish: bool = True) -> Iterator[LiveCell]:
    """With `finish`, the task runs to its end and the view must then end cleanly (exit 0);
    without, the cell is stopped as soon as the test is done."""
    router_port, live_port, root = free_tcp_port(), free_tcp_port(), f"nf-{uuid.uuid4().hex[:8]}"
    up = spawn(["up", str(_slow_default(tmp_path)), "--live", "--live-port", str(live_port),
                "--port", str(router_port), "--root", root, "--run-dir", str(tmp_path / "run"),
                "--json", str(tmp_path / "out.json"), "--quiet"], log_path=tmp_path / "up.log")
    endpoint = f"tcp/127.0.0.1:{router_port}"
    cell = LiveCell(live_port)
    try:
        wait_listening("127.0.0.1", live_port, 60.0, up)
        net = NetworkConfig(connect=[endpoint], listen=[endpoint], root=root)
        with open_session(net) as session:
            assert wait_connected(session, 10.0)
            cell.session, cell.keys = session, net.keys
            sub = session.declare_subscriber(net.keys.log("manager", "measure"), cell.on_measure)
            try:
                yield cell
            finally:
                sub.undeclare()
        if not finish:
            return
        assert up.wait(120) in (0, 1)  # the task's outcome is not these tests' matter
        outcome = json.loads((tmp_path / "out.json").read_text())
        assert outcome["exit_codes"].get("view") == 0, outcome["exit_codes"]
    finally:
        terminate(up, 10.0)


def test_a_viewer_sees_each_frame_with_the_units_measurement_and_injects_a_fault(tmp_path: Path) -> None:
    with live_cell(tmp_path) as cell, FoxgloveClient(cell.url) as viewer:
        viewer.subscribe([IMAGE, NOTES, "/events", "/bridge", "/filter"])

        def matched() -> dict[int, ImageAnnotations]:
            return cell.matched([p for _, p in list(viewer.received[IMAGE])],
                                [p for _, p in list(viewer.received[NOTES])])

        def events() -> list[bytes]:
            return [p for _, p in list(viewer.received["/events"])]

        # 1-2: frames whose annotation is the unit's measurement of that same frame
        assert viewer.wait_for(lambda: len(matched()) >= 3, 60.0), "no frame with its measurement"
        cell.check_matches(matched())
        # 3: the inject service's fault shows in the events
        answer = viewer.call("/netfusion/inject", NOISY)
        assert answer["exit_code"] == 0 and answer["answers"][0]["code"] == "applied", answer
        assert viewer.wait_for(lambda: logged(events(), NOISY_LOGGED), 10.0)
        cleared = viewer.call("/netfusion/clear", {"target": CAMERA})
        assert cleared["exit_code"] == 0 and cleared["answers"][0]["fault"] == "clear"
        assert viewer.wait_for(lambda: logged(events(), f"applied clear {{}} at {CAMERA}"), 10.0)
        # Pause: the manager ends the move under way and measures no more until resumed.
        paused = viewer.call("/netfusion/pause", {})
        assert paused["exit_code"] == 0 and paused["answers"][0]["paused"] is True, paused
        assert viewer.wait_for(lambda: logged(events(), "paused at iteration"), 10.0)
        # the manager's own word, in its Telemetry, while the pause lasts
        assert viewer.wait_for(lambda: logged(events(), "pause: paused: no new move until resumed"), 10.0)
        heard = [len(cell.informs), time.monotonic()]

        def quiet_for(seconds: float) -> bool:
            if len(cell.informs) != heard[0]:
                heard[:] = [len(cell.informs), time.monotonic()]
            return time.monotonic() - heard[1] >= seconds

        wait_until(lambda: quiet_for(1.0), 10.0, "the paused manager to stop measuring")
        held = len(cell.informs)
        # A second view joins mid-task (in this process, on the test's session): at the next
        # step it asks the manager for the task so far, and mirrors its filter bit for bit.
        late_at = Listening("127.0.0.1", free_tcp_port())
        with LiveServer(cell.session, cell.keys, late_at, viewer_id="view-late") as late, \
                FoxgloveClient(late_at.url) as late_viewer:
            late_viewer.subscribe(["/filter"])
            resumed = viewer.call("/netfusion/resume", {})
            assert resumed["answers"][0]["paused"] is False
            assert resumed["answers"][0]["iteration"] <= paused["answers"][0]["iteration"] + 1
            wait_until(lambda: len(cell.informs) > held, 10.0, "the resumed manager to measure")
            assert viewer.wait_for(lambda: logged(events(), "resume: resumed after"), 10.0)
            assert late_viewer.wait_for(lambda: late_viewer.received["/filter"], 10.0), "no late filter"
            first = json.loads(late_viewer.received["/filter"][0][1])
            # Its first step heard live comes after steps it never heard (the pause lands during
            # the test moves or later): those came from the history, which it no longer wants.
            assert first["step"] >= 1 and late.model.wanted == [] and not late.model.given_up

            def same_step() -> dict | None:
                return next((f for f in (json.loads(p) for _, p in list(viewer.received["/filter"]))
                             if f["step"] == first["step"]), None)

            assert viewer.wait_for(lambda: same_step() is not None, 10.0)
            mirrored = ("xi", "xi_sigma", "remaining_mm", "distance_sigma_mm", "nis", "iteration", "phase")
            assert {k: first[k] for k in mirrored} == {k: same_step()[k] for k in mirrored}
        # Subscription-driven: the unwatched cameras' channels were never encoded, only skipped.
        assert viewer.wait_for(lambda: len(viewer.received["/bridge"]) >= 2, 10.0)
        stats = json.loads(viewer.received["/bridge"][-1][1])
        assert stats["encoded"][IMAGE] > 0 and stats["encoded"][NOTES] > 0
        for other in ("cam-xy", "cam-yz"):
            assert f"/cam/{other}/image" not in stats["encoded"] | stats["skipped_unwatched"]  # not decoded
            assert f"/cam/{other}/annotations" not in stats["encoded"]
            assert stats["skipped_unwatched"][f"/cam/{other}/annotations"] > 0
    _replay_decodes(tmp_path / "run" / "recording.mcap", tmp_path)


PROTOBUF = {"foxglove.CompressedImage": CompressedImage, "foxglove.ImageAnnotations": ImageAnnotations,
            "foxglove.Log": Log, "foxglove.FrameTransforms": FrameTransforms,
            "foxglove.SceneUpdate": SceneUpdate}


def _replay_decodes(recording: Path, tmp_path: Path) -> None:
    """`replay --live` serves the cell's recording; Foxglove's own schemas decode every message
    the view sends (protobuf channels), the rest is JSON."""
    live_port = free_tcp_port()
    replay = spawn(["replay", "--live", "--live-port", str(live_port), "--speed", "4", str(recording)],
                   log_path=tmp_path / "replay.log")
    try:
        wait_listening("127.0.0.1", live_port, 60.0, replay)
        with FoxgloveClient(f"ws://127.0.0.1:{live_port}") as viewer:
            assert viewer.wait_for(lambda: {IMAGE, "/filter", "/events"} <= set(viewer.channels), 20.0)
            viewer.subscribe(sorted(viewer.channels))
            assert replay.wait(60) == 0
            got = {t: list(items) for t, items in viewer.received.items()}
        # Frames are subscribed per camera once a client watches it, and the replay starts with
        # the first subscriber: a camera whose watch is routed late misses the replay's first
        # seconds at 4x (seen once, at load 4, for one of four cameras). Every camera's frames
        # need not arrive; some camera's must, and every message must decode.
        images = [t for t, items in got.items() if t.startswith("/cam/") and t.endswith("/image") and items]
        assert images and got.get("/filter") and got.get("/tf"), {t: len(v) for t, v in got.items()}
        for topic, items in got.items():
            channel = viewer.channels[topic]
            for _, payload in items:
                if channel["encoding"] == "json":
                    assert isinstance(json.loads(payload), dict)
                else:
                    PROTOBUF[channel["schemaName"]]().ParseFromString(payload)  # raises if not
    finally:
        terminate(replay, 10.0)


@pytest.fixture(scope="session")
def node_client(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The npm client's folder with its packages: tests/agents/live/node where `npm install` was
    run there, else a copy of it installed now (4 s: six packages from the npm registry, which
    the suite's machines reach). Skipped only where node or npm is not installed."""
    if shutil.which("node") is None:
        pytest.skip("needs node")
    if (NODE_CLIENT / "node_modules" / "@foxglove").is_dir():
        return NODE_CLIENT
    npm = shutil.which("npm")
    if npm is None:
        pytest.skip("needs npm to install the client's packages")
    folder = tmp_path_factory.mktemp("node-client")
    for name in ("package.json", "client.js"):
        shutil.copy(NODE_CLIENT / name, folder / name)
    run = subprocess.run([npm, "install", "--no-audit", "--no-fund", "--loglevel=error"], cwd=folder,
                         capture_output=True, text=True, timeout=300, check=False)
    assert run.returncode == 0, f"npm install of the client failed: {run.stdout}{run.stderr}"
    return folder


def test_the_npm_ws_protocol_client_sees_the_same_and_injects_a_fault(tmp_path: Path,
                                                                       node_client: Path) -> None:
    with live_cell(tmp_path, finish=False) as cell:
        argv = ["node", str(node_client / "client.js"), cell.url, CAMERA, "3", json.dumps(NOISY)]
        node = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True, cwd=node_client)
        seen: dict[str, list] = {IMAGE: [], NOTES: [], "/events": [], "response": []}

        def read() -> None:
            for line in node.stdout:
                item = json.loads(line)
                if item["kind"] == "message":
                    seen[item["topic"]].append(base64.b64decode(item["data"]))
                else:
                    seen["response"].append(item)

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        try:
            def matched() -> dict[int, ImageAnnotations]:
                return cell.matched(list(seen[IMAGE]), list(seen[NOTES]))

            wait_until(lambda: len(matched()) >= 3, 60.0, "frames with their unit's measurement")
            cell.check_matches(matched())
            wait_until(lambda: seen["response"], 20.0, "the inject call's answer")
            answer = seen["response"][0]
            assert answer["kind"] == "response", answer
            assert json.loads(answer["data"])["answers"][0]["code"] == "applied"
            wait_until(lambda: logged(list(seen["/events"]), NOISY_LOGGED), 10.0,
                       "the applied fault in /events")
        finally:
            terminate(node, 5.0)
            reader.join(5.0)
