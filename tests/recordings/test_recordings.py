"""Recorder, reader, recovery and gap check on real MCAP files."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from mcap.reader import make_reader
from mcap.well_known import MessageEncoding, SchemaEncoding

from protocol.base import Stamper
from protocol.codec import encode
from protocol.image_codec import encode_image_frame
from protocol.measurement import ImageFrame
from protocol.robot import MoveCommand
from recordings.errors import RecordingError
from recordings.gaps import find_gaps, streams_with_gaps
from recordings.reader import read_json, read_records, recover, sequence_triples
from recordings.schema_records import RAW_ENCODING
from recordings.writer import FRAME_HEADER_SUFFIX, ChannelKey, Recorder

T0 = 1_700_000_000_000_000_000


def _move(stamper: Stamper, n: int) -> bytes:
    return encode(
        stamper.make(
            MoveCommand,
            command_id=f"c{n}",
            manager_id="m1",
            displacement_mm=(50.0, 0.0, float(n)),
            test_move=n < 3,
        )
    )


def _png_frame(seq: int) -> tuple[bytes, np.ndarray]:
    image = np.zeros((48, 64, 3), np.uint8)
    cv2.circle(image, (20 + seq, 24), 6, (0, 0, 255), -1)
    ok, png = cv2.imencode(".png", image)
    assert ok
    header = Stamper("cam0").make(
        ImageFrame,
        camera_id="cam0",
        frame_seq=seq,
        capture_ns=T0 + seq,
        width=64,
        height=48,
        encoding="png",
    )
    return encode_image_frame(header, png.tobytes()), image


def test_round_trip_json_image_raw_and_transform(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    stamper = Stamper("mgr")
    frame_payload, image = _png_frame(3)
    with Recorder(path) as rec:
        for n in range(5):
            rec.record("nf/robot/move", _move(stamper, n), log_time_ns=T0 + n)
        image_key = rec.record("nf/cam/cam0/frame", frame_payload, log_time_ns=T0 + 10)
        rec.record("nf/cam/cam0/frame", b"\x00garbage", log_time_ns=T0 + 11)
        rec.record("nf/odd", b'{"kind": "x", "v": NaN}', log_time_ns=T0 + 12)
        rec.record_transform("robot", "tcp", (0.1, 0.2, 0.3), (0, 0, 0, 2), T0 + 13)
        counts = rec.message_counts

    move_key = ChannelKey("nf/robot/move", "json", "netfusion.MoveCommand")
    assert image_key == ChannelKey("nf/cam/cam0/frame", "protobuf", "foxglove.CompressedImage")
    assert counts[image_key] == 1
    assert counts[ChannelKey("nf/cam/cam0/frame", RAW_ENCODING, "")] == 1
    assert counts[ChannelKey("nf/odd", RAW_ENCODING, "")] == 1
    assert sum(n for k, n in counts.items() if k.topic == move_key.topic) == 5

    # Read with mcap itself: these are the encodings Foxglove dispatches on.
    with path.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == 10
        got = list(reader.iter_messages())
    by_topic: dict[str, list] = {}
    for schema, channel, message in got:
        by_topic.setdefault(channel.topic, []).append((schema, channel, message))

    schema, channel, message = by_topic["nf/robot/move"][2]
    assert channel.message_encoding == MessageEncoding.JSON
    assert schema.encoding == SchemaEncoding.JSONSchema
    assert "displacement_mm" in json.dumps(json.loads(schema.data))
    assert json.loads(message.data)["displacement_mm"] == [50.0, 0.0, 2.0]
    assert message.sequence == 2

    images = [t for t in by_topic["nf/cam/cam0/frame"] if t[1].message_encoding == "protobuf"]
    schema, channel, message = images[0]
    assert (schema.name, schema.encoding) == ("foxglove.CompressedImage", SchemaEncoding.Protobuf)
    names = {f.name for f in FileDescriptorSet.FromString(schema.data).file}
    assert any(name.endswith("CompressedImage.proto") for name in names)
    decoded = CompressedImage.FromString(message.data)
    assert (decoded.frame_id, decoded.format) == ("cam0", "png")
    assert decoded.timestamp.ToNanoseconds() == T0 + 3
    assert message.sequence == 3
    pixels = cv2.imdecode(np.frombuffer(decoded.data, np.uint8), cv2.IMREAD_COLOR)
    assert np.array_equal(pixels, image)

    (header_entry,) = by_topic["nf/cam/cam0/frame" + FRAME_HEADER_SUFFIX]
    assert json.loads(header_entry[2].data)["frame_seq"] == 3

    schema, channel, message = by_topic["tf"][0]
    assert schema.name == "foxglove.FrameTransform"
    tf = FrameTransform.FromString(message.data)
    assert (tf.parent_frame_id, tf.child_frame_id) == ("robot", "tcp")
    assert (tf.rotation.w, tf.translation.z) == (1.0, pytest.approx(0.3))

    # And with our reader.
    records = list(read_records(path))
    assert [r.log_time_ns for r in records] == sorted(r.log_time_ns for r in records)
    moves = [m for topic, m in read_json(path, ["nf/robot/move"])]
    assert [m["seq"] for m in moves] == [0, 1, 2, 3, 4]
    (tf_record,) = [r for r in records if r.topic == "tf"]
    assert tf_record.protobuf().child_frame_id == "tcp"
    with pytest.raises(RecordingError, match="not a JSON channel"):
        tf_record.json()


def test_bad_input_is_refused_with_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "bad.mcap"
    rec = Recorder(path)
    with pytest.raises(RecordingError, match="not open"):
        rec.record("k", b"{}", log_time_ns=1)
    with rec:
        with pytest.raises(ValueError, match="finite"):
            rec.record_transform("a", "b", (0, float("nan"), 0), (0, 0, 0, 1), 1)
        with pytest.raises(ValueError, match="zero"):
            rec.record_transform("a", "b", (0, 0, 0), (0, 0, 0, 0), 1)
        with pytest.raises(ValueError, match="log_time_ns"):
            rec.record("k", b"{}", log_time_ns=-5)
        with pytest.raises(TypeError):
            rec.record("k", "text", log_time_ns=1)  # type: ignore[arg-type]
        rec.record("k", b"fine", log_time_ns=1)
    with pytest.raises(RecordingError, match="exists"):
        Recorder(path).open()
    assert [r.payload for r in read_records(path)] == [b"fine"]


def test_missing_and_foreign_files(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="no recording"):
        list(read_records(tmp_path / "absent.mcap"))
    text = tmp_path / "notes.mcap"
    text.write_text("hello, not an mcap file\n")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        list(read_records(text))
    with pytest.raises(RecordingError, match="not an MCAP file"):
        recover(text, tmp_path / "out.mcap")
    assert not (tmp_path / "out.mcap").exists()


# The child records numbered messages at ~300/s, far too few to fill a chunk by size: only the
# timed flush can bring them to disk before the kill.
_CHILD = """
import sys, time
from protocol.base import Stamper
from protocol.codec import encode
from protocol.robot import MoveCommand
from recordings.writer import Recorder

stamper = Stamper("mgr")
with Recorder(sys.argv[1], flush_interval_s=float(sys.argv[2])) as rec:
    print("started", flush=True)
    while True:
        msg = stamper.make(MoveCommand, command_id="c", manager_id="m",
                           displacement_mm=(1.0, 2.0, 3.0), test_move=False)
        rec.record("nf/robot/move", encode(msg), log_time_ns=time.time_ns())
        time.sleep(0.003)
"""


def test_sigkilled_recording_is_recovered(tmp_path: Path) -> None:
    flush_interval_s = 0.2
    src, dst = tmp_path / "killed.mcap", tmp_path / "recovered.mcap"
    child = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(src), str(flush_interval_s)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parents[2],
    )
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "started"
        time.sleep(1.0)
        killed_ns = time.time_ns()
        os.kill(child.pid, signal.SIGKILL)
    finally:
        child.wait(timeout=10)
    assert child.returncode == -signal.SIGKILL

    with pytest.raises(RecordingError, match="truncated"):
        list(read_records(src))
    report = recover(src, dst)
    assert not report.complete and report.stopped_by is not None
    assert report.messages > 150 and report.per_topic == {"nf/robot/move": report.messages}

    records = list(read_records(dst, log_time_order=False))
    assert len(records) == report.messages
    seqs = [r.json()["seq"] for r in records]
    assert seqs == list(range(len(seqs))), "recovered messages are a gap-free prefix"
    # Everything logged a flush interval (plus slack for scheduling) before the kill survived.
    deadline = killed_ns - int((flush_interval_s + 0.15) * 1e9)
    assert records[-1].log_time_ns >= deadline
    assert not streams_with_gaps(find_gaps(sequence_triples(read_json(dst))))


def test_a_recording_just_opened_can_be_recovered_at_once(tmp_path: Path) -> None:
    """The header is on disk when `open` returns, before any message and any flush: a recording
    being written is recoverable from its first moment (a watcher that polls it meets no
    "not an MCAP file")."""
    src = tmp_path / "new.mcap"
    rec = Recorder(src, flush_interval_s=3600.0).open()  # no timer flush within the test
    try:
        report = recover(src, tmp_path / "at-open.mcap")
        assert report.messages == 0 and not report.complete
        rec.record("nf/robot/move", _move(Stamper("mgr"), 0), log_time_ns=T0)
        # still buffered: only a flush hands it over
        assert recover(src, tmp_path / "before-flush.mcap").messages == 0
        rec.flush()
        assert recover(src, tmp_path / "after-flush.mcap").messages == 1
    finally:
        rec.close()


def test_recover_of_a_complete_file_keeps_everything(tmp_path: Path) -> None:
    src, dst = tmp_path / "full.mcap", tmp_path / "copy.mcap"
    stamper = Stamper("mgr")
    with Recorder(src) as rec:
        for n in range(20):
            rec.record("nf/robot/move", _move(stamper, n), log_time_ns=T0 + n)
        rec.record("nf/raw", b"\xff\xfe", log_time_ns=T0 + 99)
    report = recover(src, dst)
    assert report.complete and report.stopped_by is None
    assert (report.messages, report.channels, report.schemas) == (21, 2, 1)
    assert list(read_records(dst)) == list(read_records(src))
    with pytest.raises(RecordingError, match="other than its source"):
        recover(src, src)
    with pytest.raises(RecordingError, match="cannot create"):  # what is there is kept
        recover(src, dst)
    dst.write_bytes(b"an older file")
    assert recover(src, dst, overwrite=True).complete  # unless told to replace it
    assert list(read_records(dst)) == list(read_records(src))


def test_gap_detection_over_a_recording(tmp_path: Path) -> None:
    path = tmp_path / "gaps.mcap"
    a, b = Stamper("mgr"), Stamper("sim")
    lost = {3, 4, 7}
    with Recorder(path) as rec:
        for n in range(10):
            payload = _move(a, n)
            if n not in lost:
                rec.record("nf/robot/move", payload, log_time_ns=T0 + n)
            rec.record("nf/robot/move", _move(b, n), log_time_ns=T0 + n)
    report = find_gaps(sequence_triples(read_json(path)))
    assert set(report) == {("nf/robot/move", "mgr"), ("nf/robot/move", "sim")}
    mgr = report[("nf/robot/move", "mgr")]
    assert mgr.missing == ((3, 4), (7, 7)) and mgr.missing_numbers() == [3, 4, 7]
    assert (mgr.first, mgr.last, mgr.received, mgr.missing_count) == (0, 9, 7, 3)
    assert list(streams_with_gaps(report)) == [("nf/robot/move", "mgr")]


def test_gap_check_is_order_free_and_counts_duplicates() -> None:
    triples = [("t", "s", n) for n in (5, 2, 9, 2, 3, 1_000_000_000)]
    gaps = find_gaps(triples)[("t", "s")]
    assert gaps.first == 2 and gaps.last == 1_000_000_000
    assert gaps.missing == ((4, 4), (6, 8), (10, 999_999_999))
    assert gaps.duplicates == (2,)
    with pytest.raises(ValueError, match="non-negative"):
        find_gaps([("t", "s", -1)])


def test_raw_bgr8_frames_become_foxglove_raw_images(tmp_path: Path) -> None:
    path = tmp_path / "raw.mcap"
    pixels = np.arange(4 * 6 * 3, dtype=np.uint8).reshape(4, 6, 3)
    header = Stamper("cam1").make(
        ImageFrame, camera_id="cam1", frame_seq=7, capture_ns=T0, width=6, height=4, encoding="bgr8"
    )
    with Recorder(path) as rec:
        key = rec.record(
            "nf/cam/cam1/frame", encode_image_frame(header, pixels.tobytes()), log_time_ns=T0
        )
    assert key.schema_name == "foxglove.RawImage"
    (image,) = [r.protobuf() for r in read_records(path) if r.topic == "nf/cam/cam1/frame"]
    assert (image.width, image.height, image.step, image.encoding) == (6, 4, 18, "bgr8")
    assert np.array_equal(np.frombuffer(image.data, np.uint8).reshape(4, 6, 3), pixels)
