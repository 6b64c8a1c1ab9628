"""The recorder under ten times a default cell's load: no sequence gaps; after a SIGKILL it loses
at most its last second, and `netfusion record --recover` writes a complete indexed file.

Each publisher process sends what one cell's sim sends: three cameras' feature frames and the
truth at 20 Hz, and a 640x480 JPEG per camera at the rendered idle rate (2 Hz). Ten of them make
the load. Run: python bench/bench_recorder_load.py [--publishers 10] [--seconds 5]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from agents.cell.launcher import Cell, netfusion_command
from agents.io.zenoh_session import network_from_args, open_session, wait_connected
from protocol import FeatureFrame, ImageFrame, Keys, Stamper, Truth, encode, encode_image_frame
from recordings import (
    FRAME_HEADER_SUFFIX,
    TRANSFORM_TOPIC,
    RecordingError,
    find_gaps,
    read_json,
    read_records,
    sequence_triples,
    streams_with_gaps,
)

CAMERAS = ("cam-xz", "cam-yz", "cam-xy")
FEATURE_HZ = 20.0
IMAGE_HZ = 2.0


def publish(sender: str, seconds: float) -> int:
    """One cell's worth of traffic for `seconds`; prints how many messages it sent."""
    net = network_from_args(argparse.Namespace())  # the cell's environment names the router
    k: Keys = net.keys
    stampers = {key: Stamper(sender) for key in
                [k.sim_truth(), *map(k.cam_features, CAMERAS), *map(k.cam_frame, CAMERAS)]}
    rng = np.random.default_rng(0)
    ok, jpeg = cv2.imencode(".jpg", rng.integers(0, 255, (480, 640, 3), dtype=np.uint8))
    assert ok
    sent = 0
    with open_session(net) as session:
        wait_connected(session, 10.0)
        t0 = time.monotonic()
        tick = 0
        while time.monotonic() - t0 < seconds:
            for cam in CAMERAS:
                key = k.cam_features(cam)
                msg = stampers[key].make(FeatureFrame, camera_id=cam, frame_seq=tick,
                                         capture_ns=time.time_ns(), width=640, height=480,
                                         tool_px=(320.0, 240.0), target_px=(300.0, 200.0))
                session.put(key, encode(msg))
                if tick % int(FEATURE_HZ / IMAGE_HZ) == 0:
                    key = k.cam_frame(cam)
                    header = stampers[key].make(ImageFrame, camera_id=cam, frame_seq=tick,
                                                capture_ns=time.time_ns(), width=640, height=480,
                                                encoding="jpeg")
                    session.put(key, encode_image_frame(header, jpeg.tobytes()))
                    sent += 1
            truth = stampers[k.sim_truth()].make(Truth, tcp_mm=(0.0, 0.0, 0.0),
                                                  target_mm=(1.0, 1.0, 1.0),
                                                  goal_mm=(1.0, 1.0, 1.0), peg_inserted=False)
            session.put(k.sim_truth(), encode(truth))
            sent += len(CAMERAS) + 1
            tick += 1
            time.sleep(max(0.0, t0 + tick / FEATURE_HZ - time.monotonic()))
    print(f"sent {sent}", flush=True)
    return 0


def start_publishers(cell: Cell, count: int, seconds: float) -> list[str]:
    names = [f"load-{i:02d}" for i in range(count)]
    for name in names:
        cell.start_command(name, [sys.executable, __file__, "--publish", name,
                                  "--seconds", str(seconds)])
    return names


def sent_by(cell: Cell, names: list[str]) -> int:
    total = 0
    for name in names:
        cell.process(name).wait(60.0)
        text = (cell.log_path(name) or Path()).read_text()
        total += int(text.split("sent ")[-1].split()[0])
    return total


def recorded(path: Path) -> tuple[int, int, dict, int]:
    """(messages of the load, last log time ns or 0, streams with gaps, messages missing before
    each stream's first recorded one) of a closed recording."""
    load = [r for r in read_records(path) if "/log/" not in r.topic and r.topic != TRANSFORM_TOPIC
            and not r.topic.endswith(("/liveliness", FRAME_HEADER_SUFFIX))]
    headers = [(t, m) for t, m in read_json(path) if str(m.get("sender", "")).startswith("load-")]
    streams = find_gaps(sequence_triples(headers))
    head = sum(g.first for g in streams.values())  # every publisher's seqs start at 0
    return len(load), max((r.log_time_ns for r in load), default=0), streams_with_gaps(streams), head


def start_recorder(cell: Cell, name: str, out: Path) -> None:
    """Start recorder `name` and return once it says it records."""
    cell.start(name, ["record", "--out", str(out), "--id", name])
    deadline = time.monotonic() + 30.0
    log = cell.log_path(name) or Path()
    while not (log.is_file() and "recording" in log.read_text()):
        if time.monotonic() > deadline or cell.process(name).poll() is not None:
            raise SystemExit(f"recorder did not start:{cell.log_tail(name)}")
        time.sleep(0.05)
    time.sleep(0.3)  # its subscription reaches the router


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--publishers", type=int, default=10)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--publish", metavar="SENDER", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.publish:
        return publish(args.publish, args.seconds)
    with tempfile.TemporaryDirectory(prefix="recload-") as tmp, \
            Cell({}, log_dir=Path(tmp) / "logs") as cell, open_session(cell.net) as s:
        assert wait_connected(s, 10.0)
        clean = Path(tmp) / "clean.mcap"
        start_recorder(cell, "recorder", clean)
        t0 = time.monotonic()
        names = start_publishers(cell, args.publishers, args.seconds)
        sent = sent_by(cell, names)
        time.sleep(0.5)
        rc = cell.stop("recorder")
        wall = time.monotonic() - t0
        count, _, gaps, head = recorded(clean)
        size = clean.stat().st_size / 2**20
        print(f"{args.publishers} publishers x one default cell each, {args.seconds:g} s:")
        print(f"  sent {sent}, recorded {count} ({sent / args.seconds:.0f} msg/s), lost "
              f"{sent - count} ({head} before a stream's first recorded message), streams with gaps "
              f"{len(gaps)}, recorder exit {rc}, "
              f"file {size:.1f} MiB, wall {wall:.1f} s")

        cut, fixed = Path(tmp) / "killed.mcap", Path(tmp) / "recovered.mcap"
        start_recorder(cell, "recorder2", cut)
        names = start_publishers(cell, args.publishers, args.seconds)
        started_ns = time.time_ns()
        empty = cut.stat().st_size if cut.exists() else 0
        deadline = time.monotonic() + 30.0
        while (not cut.exists() or cut.stat().st_size <= empty) and time.monotonic() < deadline:
            time.sleep(0.05)  # the first chunk is on disk: the publishers are up
        time.sleep(args.seconds / 2)
        kill_ns = time.time_ns()
        cell.kill("recorder2")
        sent_by(cell, names)
        try:
            list(read_records(cut))
            print("  the killed recording reads without recovery (unexpected)")
        except RecordingError as exc:  # the point: a cut file is unreadable as it is
            print(f"  killed recording unreadable as expected: {type(exc).__name__}")
        t = time.monotonic()
        cmd = netfusion_command(["record", "--recover", str(cut), "--out", str(fixed)])
        done = subprocess.run(cmd, capture_output=True, text=True, check=False)
        recover_s = time.monotonic() - t
        count, last_ns, gaps, _ = recorded(fixed)
        # What a kill loses is the time between the last message that survived and the kill;
        # publishers take a second or two to start, so time from their launch says nothing.
        lost_s = (kill_ns - last_ns) / 1e9 if count else (kill_ns - started_ns) / 1e9
        before = sent * (kill_ns - started_ns) / 1e9 / args.seconds
        print(f"  SIGKILL at half time: recover exit {done.returncode} in {recover_s:.2f} s, "
              f"{count} messages indexed (at most ~{before:.0f} sent before the kill, counted "
              f"from the publishers' launch), the last {lost_s:.2f} s before the kill lost, "
              f"streams with gaps {len(gaps)}")
        ok = count > 0 and not gaps and rc == 0 and done.returncode == 0 and lost_s <= 1.0 + 0.3
        print("OK" if ok else "FAILED")
        return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
