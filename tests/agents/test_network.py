"""Real processes over a real router: talking, liveliness, recording, recovery and replay."""

from __future__ import annotations

import argparse
import re
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import pytest
import zenoh

from agents.cell.launcher import Processes
from agents.io.zenoh_session import NetworkConfig, add_network_arguments, network_from_args
from protocol import ImageFrame, Keys, Truth, decode_as, decode_image_frame
from recordings import RecordingError, find_gaps, read_json, read_records, recover, sequence_triples
from recordings.reader import Record
from recordings.replay import Outgoing, plan, reroot
from tests.conftest import wait_until

# Child programs read the network from the environment the launcher sets, like agents do.
_PRELUDE = """
import argparse, sys, time
import zenoh
from agents.io.zenoh_session import install_signal_handlers, network_from_args, open_session
from agents.io.zenoh_session import wait_connected
net = network_from_args(argparse.Namespace())
keys = net.keys
stop = install_signal_handlers()

def wait_token(session, pattern):
    while not list(session.liveliness().get(pattern, timeout=0.5)):
        if stop.wait(0.02):
            sys.exit(130)
"""

ECHO = """
with open_session(net) as s:
    s.declare_subscriber(f"{net.root}/ping", lambda x: s.put(f"{net.root}/pong", x.payload))
    s.declare_queryable(f"{net.root}/echo", lambda q: q.reply(q.key_expr, q.payload))
    token = s.liveliness().declare_token(keys.alive("echo", "e1"))
    print("echo up", flush=True)
    stop.wait()
"""

CALLER = """
got = []
with open_session(net) as s:
    s.declare_subscriber(f"{net.root}/pong", lambda x: got.append(x.payload.to_bytes()))
    wait_token(s, keys.alive_role("echo"))
    deadline = time.monotonic() + 10
    while not got and time.monotonic() < deadline:
        s.put(f"{net.root}/ping", b"ping-1")
        time.sleep(0.05)
    replies = [r.ok.payload.to_bytes() for r in s.get(f"{net.root}/echo", payload=b"q-1") if r.ok]
    print("pong", got[:1], "reply", replies, flush=True)
sys.exit(0 if got[:1] == [b"ping-1"] and replies == [b"q-1"] else 1)
"""

PUBLISHER = """
from protocol import ImageFrame, Stamper, Truth, encode, encode_image_frame
count, frames = int(sys.argv[1]), int(sys.argv[2])
truth, camera = Stamper("pub1"), Stamper("cam1")
with open_session(net) as s:
    wait_token(s, keys.alive_role("recorder"))
    for i in range(count):
        msg = truth.make(Truth, tcp_mm=(i, 0.0, 1.0), target_mm=(0.0, i, 2.0),
                         goal_mm=(1.0, 2.0, 3.0), peg_inserted=False)
        s.put(keys.sim_truth(), encode(msg), congestion_control=zenoh.CongestionControl.BLOCK)
    for i in range(frames):
        head = camera.make(ImageFrame, camera_id="c1", frame_seq=i, capture_ns=1000 + i,
                           width=4, height=2, encoding="bgr8")
        s.put(keys.cam_frame("c1"), encode_image_frame(head, bytes([i % 256]) * 24),
              congestion_control=zenoh.CongestionControl.BLOCK)
    print("published", count, frames, flush=True)
    stop.wait()
"""


def _python(body: str, *args: str) -> list[str]:
    return [sys.executable, "-c", _PRELUDE + body, *args]


def _wait(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


def _log(agents: Processes, name: str) -> str:
    path = agents.log_path(name)
    return path.read_text() if path is not None and path.is_file() else ""


def _counting_subscriber(session: zenoh.Session, key: str) -> Counter[str]:
    seen: Counter[str] = Counter()
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            seen[str(sample.key_expr)] += 1

    session.declare_subscriber(key, on_sample)
    return seen


def _wait_recorder(session: zenoh.Session, keys: Keys) -> None:
    _wait(
        lambda: bool(list(session.liveliness().get(keys.alive_role("recorder"), timeout=0.5))),
        15.0,
        "the recorder's liveliness token",
    )


@pytest.mark.cell
def test_two_client_processes_talk_through_the_router(agents: Processes) -> None:
    agents.start_command("echo", _python(ECHO))
    caller = agents.start_command("caller", _python(CALLER))
    assert caller.wait(30) == 0, _log(agents, "caller") + _log(agents, "echo")
    assert "pong [b'ping-1'] reply [b'q-1']" in _log(agents, "caller")
    assert agents.stop("echo") == 0, "SIGTERM must unwind the echo and close its session"


@pytest.mark.cell
def test_liveliness_token_of_a_killed_process_vanishes_quickly(
    agents: Processes, session: zenoh.Session, net: NetworkConfig
) -> None:
    changes: list[tuple[str, zenoh.SampleKind, float]] = []
    session.liveliness().declare_subscriber(
        net.keys.alive_all(),
        lambda s: changes.append((str(s.key_expr), s.kind, time.monotonic())),
        history=True,
    )
    agents.start_command("echo", _python(ECHO))
    _wait(lambda: any(k == zenoh.SampleKind.PUT for _, k, _ in changes), 15.0, "the echo's token")
    killed_at = time.monotonic()
    agents.kill("echo")
    _wait(lambda: any(k == zenoh.SampleKind.DELETE for _, k, _ in changes), 2.0, "the token's end")
    gone_at = next(t for _, k, t in changes if k == zenoh.SampleKind.DELETE)
    assert gone_at - killed_at < 0.5
    assert {key for key, _, _ in changes} == {net.keys.alive("echo", "e1")}


def _record_publisher(
    agents: Processes,
    session: zenoh.Session,
    net: NetworkConfig,
    out: Path,
    count: int,
    frames: int,
) -> None:
    """Start a recorder and a publisher; return once the test's own subscriber heard it all."""
    seen = _counting_subscriber(session, net.keys.everything())
    agents.start(
        "recorder", ["record", "--out", str(out), "--flush-interval", "0.2", "--overwrite"]
    )
    _wait_recorder(session, net.keys)
    agents.start_command("publisher", _python(PUBLISHER, str(count), str(frames)))
    _wait(
        lambda: seen[net.keys.sim_truth()] == count and seen[net.keys.cam_frame("c1")] == frames,
        20.0,
        f"{count} truths and {frames} frames",
    )


def _truth_gaps(path: Path, keys: Keys) -> tuple[int, list]:
    messages = list(read_json(path, [keys.sim_truth()]))
    report = find_gaps(sequence_triples(messages))
    return len(messages), [g for g in report.values() if g.missing or g.duplicates]


def _written_truths(path: Path, scratch: Path, keys: Keys) -> int:
    """Truths in the closed chunks of a recording still being written (recovered into scratch)."""
    scratch.unlink(missing_ok=True)
    recover(path, scratch)
    return _truth_gaps(scratch, keys)[0]


@pytest.mark.cell
def test_recorder_writes_every_message_and_ends_cleanly_on_sigterm(
    agents: Processes, session: zenoh.Session, net: NetworkConfig, tmp_path: Path
) -> None:
    out = tmp_path / "run.mcap"
    _record_publisher(agents, session, net, out, count=400, frames=5)
    # The recorder's subscriber is one hop further than ours: wait until it wrote them all.
    wait_until(lambda: _written_truths(out, tmp_path / "so-far.mcap", net.keys) == 400, 20.0,
               "the recorder to write 400 truths")
    assert agents.stop("recorder") == 0, _log(agents, "recorder")
    received, gaps = _truth_gaps(out, net.keys)
    assert received == 400 and gaps == []
    topics = Counter(r.topic for r in read_records(out))
    assert topics[net.keys.cam_frame("c1")] == 5
    assert topics[net.keys.cam_frame("c1") + "/header"] == 5
    liveliness = [m for t, m in read_json(out) if t.endswith("/liveliness")]
    assert {"kind": "join", "unit_id": "recorder"}.items() <= liveliness[0].items()
    assert re.search(
        rf"^\s+{re.escape(net.keys.sim_truth())}\s+400$", _log(agents, "recorder"), re.M
    )


@pytest.mark.cell
def test_sigkilled_recorder_leaves_a_recoverable_file(
    agents: Processes, session: zenoh.Session, net: NetworkConfig, tmp_path: Path
) -> None:
    out, fixed = tmp_path / "killed.mcap", tmp_path / "recovered.mcap"
    _record_publisher(agents, session, net, out, count=300, frames=0)
    wait_until(lambda: _written_truths(out, tmp_path / "so-far.mcap", net.keys) == 300, 20.0,
               "every message in a closed chunk")
    agents.kill("recorder")
    with pytest.raises(RecordingError, match="truncated"):
        list(read_records(out))
    report = recover(out, fixed)
    assert report.stopped_by is None or report.messages > 0
    received, gaps = _truth_gaps(fixed, net.keys)
    assert received == 300 and gaps == []


@pytest.mark.cell
def test_replay_republishes_every_message_under_a_new_root(
    agents: Processes, session: zenoh.Session, net: NetworkConfig, tmp_path: Path
) -> None:
    out = tmp_path / "for-replay.mcap"
    _record_publisher(agents, session, net, out, count=200, frames=3)
    wait_until(lambda: _written_truths(out, tmp_path / "so-far.mcap", net.keys) == 200, 20.0,
               "the recorder to write 200 truths")
    assert agents.stop("recorder") == 0
    frames: list[bytes] = []
    truths: list[Truth] = []
    target = net.root + "-replayed"

    def on_sample(sample: zenoh.Sample) -> None:
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        if key.endswith("/frame"):
            frames.append(payload)
        elif key == Keys(target).sim_truth():
            truths.append(decode_as(payload, Truth))

    session.declare_subscriber(f"{target}/**", on_sample)
    replayer = agents.start(
        "replay", ["replay", str(out), "--as-fast-as-possible", "--root", target]
    )
    assert replayer.wait(30) == 0, _log(agents, "replay")
    _wait(lambda: len(truths) == 200 and len(frames) == 3, 5.0, "every replayed message")
    assert [t.seq for t in truths] == list(range(200))
    headers = [decode_image_frame(f)[0] for f in frames]
    assert [(h.frame_seq, h.capture_ns, h.width) for h in headers] == [
        (i, 1000 + i, 4) for i in range(3)
    ]
    assert decode_image_frame(frames[2])[1] == bytes([2]) * 24
    assert "skipped" in _log(agents, "replay")


# --- pure parts, no network -------------------------------------------------------------------


def _header_record(topic: str, seq: int, log_ns: int) -> Record:
    head = ImageFrame(
        sender="c",
        seq=seq,
        stamp_ns=1,
        camera_id="c1",
        frame_seq=seq,
        capture_ns=5,
        width=1,
        height=1,
        encoding="bgr8",
    )
    return Record(
        topic + "/header",
        log_ns,
        head.model_dump_json().encode(),
        "json",
        "netfusion.ImageFrame",
        log_ns,
        seq,
    )


def _image_record(topic: str, seq: int, log_ns: int) -> Record:
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    image = RawImage(frame_id="c1", width=1, height=1, encoding="bgr8", step=3, data=b"abc")
    return Record(
        topic, log_ns, image.SerializeToString(), "protobuf", "foxglove.RawImage", log_ns, seq
    )


def test_plan_pairs_frames_in_either_order_and_reroots() -> None:
    topic = "nf/cam/c1/frame"
    records = [
        _image_record(topic, 0, 100),
        _header_record(topic, 0, 100),
        _header_record(topic, 1, 300),
        _image_record(topic, 1, 300),
        Record("nf/raw", 400, b"\x00\x01", "application/octet-stream", "", 400, 0),
        Record("nf/log/recorder/liveliness", 500, b"{}", "json", "unknown.join", 500, 0),
        _header_record(topic, 7, 600),
    ]
    skipped: Counter[str] = Counter()
    out = list(plan(records, target_root="other", skipped=skipped))
    assert [(o.key, o.offset_ns) for o in out] == [
        ("other/cam/c1/frame", 0),
        ("other/cam/c1/frame", 200),
        ("other/raw", 300),
    ]
    assert decode_image_frame(out[1].payload)[1] == b"abc"
    assert out[2] == Outgoing("other/raw", b"\x00\x01", 300)
    assert skipped == Counter({"recorder note": 1, "frame header without image": 1})


def test_reroot_keeps_foreign_keys_and_honours_a_given_source_root() -> None:
    assert reroot("nf/sim/truth", None, "x") == "x/sim/truth"
    assert reroot("a/b/sim/truth", "a/b", "x") == "x/sim/truth"
    assert reroot("elsewhere/k", "nf", "x") == "elsewhere/k"
    assert reroot("nf/k", "nf", None) == "nf/k"


def test_network_settings_flags_beat_file_beat_environment(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    add_network_arguments(parser)
    file = tmp_path / "zenoh.json5"
    file.write_text(
        '{ connect: { endpoints: ["tcp/127.0.0.1:7001"] },'
        " transport: { link: { tx: { lease: 3000 } } },"
        ' metadata: { netfusion_root: "from-file" } }'
    )
    env = {"NETFUSION_CONNECT": "tcp/127.0.0.1:7000", "NETFUSION_ROOT": "from-env"}
    assert network_from_args(parser.parse_args([]), env).connect == ["tcp/127.0.0.1:7000"]
    from_file = network_from_args(parser.parse_args(["--zenoh-config", str(file)]), env)
    assert (from_file.connect, from_file.root, from_file.lease_ms) == (
        ["tcp/127.0.0.1:7001"],
        "from-file",
        3000,
    )
    flags = parser.parse_args(["--zenoh-config", str(file), "--connect", "tcp/127.0.0.1:7002"])
    assert network_from_args(flags, env).connect == ["tcp/127.0.0.1:7002"]


@pytest.mark.parametrize(
    ("argv", "reason"),
    [
        (["--connect", "127.0.0.1:7447"], "not an endpoint"),
        (["--root", "bad root"], "root"),
        (["--zenoh-config", "/nonexistent/zenoh.json5"], "no such file"),
    ],
)
def test_bad_network_settings_are_config_errors(argv: list[str], reason: str) -> None:
    from netfusion.errors import ConfigError

    parser = argparse.ArgumentParser()
    add_network_arguments(parser)
    with pytest.raises(ConfigError, match=reason):
        network_from_args(parser.parse_args(argv), {})
