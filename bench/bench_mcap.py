"""MCAP write throughput: the bare mcap writer (the floor) against the Recorder.

Small JSON protocol messages and 640x480 JPEG camera frames, each written N times to a file in
a temporary directory; prints messages per second for both paths and their ratio.

Run from the repository root: PYTHONPATH=. python bench/bench_mcap.py [--json N] [--frames N]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.well_known import MessageEncoding
from mcap.writer import Writer

from protocol import ImageFrame, MoveCommand, Stamper, encode, encode_image_frame
from recordings.schema_records import json_schema_for_kind, protobuf_schema
from recordings.writer import Recorder

T0 = 1_700_000_000_000_000_000


def _json_payloads(n: int) -> list[bytes]:
    stamper = Stamper("mgr")
    return [
        encode(
            stamper.make(
                MoveCommand,
                command_id=f"c{i}",
                manager_id="m1",
                displacement_mm=(50.0, -1.5, 0.25 * i),
                test_move=False,
            )
        )
        for i in range(n)
    ]


def _jpegs(count: int) -> list[bytes]:
    """Distinct noisy scenes: identical frames would let zstd shrink a chunk to nothing."""
    rng = np.random.default_rng(0)
    jpegs = []
    for i in range(count):
        image = rng.integers(60, 140, (480, 640, 3), dtype=np.uint8)
        cv2.rectangle(image, (300 + i, 200), (360 + i, 260), (0, 200, 0), -1)
        cv2.circle(image, (200, 300 + i), 15, (0, 0, 255), -1)
        ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        jpegs.append(jpeg.tobytes())
    return jpegs


def _frame_payloads(n: int, jpegs: list[bytes]) -> list[bytes]:
    stamper = Stamper("cam0")
    return [
        encode_image_frame(
            stamper.make(
                ImageFrame,
                camera_id="cam0",
                frame_seq=i,
                capture_ns=T0 + i,
                width=640,
                height=480,
                encoding="jpeg",
            ),
            jpegs[i % len(jpegs)],
        )
        for i in range(n)
    ]


def raw_json(path: Path, payloads: list[bytes]) -> None:
    """Floor: one schema, one channel, add_message per payload."""
    schema = json_schema_for_kind("move_command")
    with path.open("wb") as out:
        writer = Writer(out)
        writer.start()
        schema_id = writer.register_schema(schema.name, schema.encoding, schema.data)
        channel = writer.register_channel("nf/robot/move", MessageEncoding.JSON, schema_id)
        for i, payload in enumerate(payloads):
            writer.add_message(channel, log_time=T0 + i, data=payload, publish_time=T0 + i)
        writer.finish()


def raw_jpeg(path: Path, jpegs: list[bytes], n: int) -> None:
    """Floor: the JPEGs as foxglove.CompressedImage, built and serialised per frame."""
    schema = protobuf_schema(CompressedImage)
    with path.open("wb") as out:
        writer = Writer(out)
        writer.start()
        schema_id = writer.register_schema(schema.name, schema.encoding, schema.data)
        channel = writer.register_channel("nf/cam/cam0/frame", MessageEncoding.Protobuf, schema_id)
        for i in range(n):
            message = CompressedImage(frame_id="cam0", data=jpegs[i % len(jpegs)], format="jpeg")
            message.timestamp.FromNanoseconds(T0 + i)
            data = message.SerializeToString()
            writer.add_message(channel, log_time=T0 + i, data=data, publish_time=T0 + i)
        writer.finish()


def via_recorder(path: Path, key: str, payloads: list[bytes]) -> None:
    """What the recorder agent does per sample: classify, route to a channel, write."""
    with Recorder(path) as rec:
        for i, payload in enumerate(payloads):
            rec.record(key, payload, log_time_ns=T0 + i)


def _rate(run: Callable[[Path], None], path: Path, n: int, n_bytes: int) -> tuple[float, float]:
    """Messages per second and payload megabytes per second of one run."""
    start = time.perf_counter()
    run(path)
    seconds = time.perf_counter() - start
    return n / seconds, n_bytes / seconds / 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--json", type=int, default=20_000, help="JSON messages per run")
    parser.add_argument("--frames", type=int, default=2_000, help="JPEG frames per run")
    args = parser.parse_args()
    jpegs = _jpegs(64)
    json_payloads = _json_payloads(args.json)
    frame_payloads = _frame_payloads(args.frames, jpegs)
    cases = [
        (
            f"JSON messages ({len(json_payloads[0])} B)",
            args.json,
            sum(map(len, json_payloads)),
            lambda p: raw_json(p, json_payloads),
            lambda p: via_recorder(p, "nf/robot/move", json_payloads),
        ),
        (
            f"640x480 JPEG frames (~{len(jpegs[0]) / 1e3:.0f} kB)",
            args.frames,
            sum(map(len, frame_payloads)),
            lambda p: raw_jpeg(p, jpegs, args.frames),
            lambda p: via_recorder(p, "nf/cam/cam0/frame", frame_payloads),
        ),
    ]
    with tempfile.TemporaryDirectory() as tmp:
        for i, (label, n, n_bytes, floor, ours) in enumerate(cases):
            floor_rate, floor_mb = _rate(floor, Path(tmp) / f"floor{i}.mcap", n, n_bytes)
            our_rate, our_mb = _rate(ours, Path(tmp) / f"recorder{i}.mcap", n, n_bytes)
            print(f"{label}, n={n}")
            print(f"  mcap writer : {floor_rate:10,.0f} msg/s  {floor_mb:7.1f} MB/s")
            print(f"  Recorder    : {our_rate:10,.0f} msg/s  {our_mb:7.1f} MB/s")
            print(f"  Recorder / floor: {our_rate / floor_rate:.2f}")


if __name__ == "__main__":
    main()
