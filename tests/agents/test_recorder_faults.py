"""The recorder under faults: a full disk, a flood of keys, and recovery over a torn chunk.

Real files throughout; the cell tests run a real router and a real `netfusion record` process.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from agents.cell.launcher import Processes, child_environment, netfusion_command
from agents.io.zenoh_session import NetworkConfig
from protocol.base import Stamper
from protocol.codec import encode
from protocol.robot import MoveCommand
from recordings.errors import ChannelLimitError
from recordings.reader import read_records, recover
from recordings.writer import Recorder

T0 = 1_700_000_000_000_000_000
_PROJECT = Path(__file__).resolve().parents[2]



def recover_cli(src: Path, dst: Path) -> subprocess.CompletedProcess[str]:
    """`netfusion record --recover SRC --out DST` as a user runs it."""
    return subprocess.run(
        netfusion_command(["record", "--recover", str(src), "--out", str(dst)]),
        env=child_environment(), capture_output=True, text=True, timeout=60,
    )

def _move(stamper: Stamper, n: int) -> bytes:
    msg = stamper.make(
        MoveCommand, command_id=f"c{n}", manager_id="m", displacement_mm=(1.0, 2.0, float(n)),
        test_move=False,
    )
    return encode(msg)


def _deadline(seconds: float) -> float:
    return time.monotonic() + seconds


# --- the channel bound, in one process ------------------------------------------------------


def test_channel_bound_refuses_new_channels_and_keeps_known_ones(tmp_path: Path) -> None:
    path = tmp_path / "bounded.mcap"
    stamper = Stamper("mgr")
    with Recorder(path, max_channels=3) as rec:
        for n in range(3):
            rec.record(f"nf/k{n}", b"raw", log_time_ns=T0 + n)
        with pytest.raises(ChannelLimitError, match="maximum of 3 channels"):
            rec.record("nf/k3", b"raw", log_time_ns=T0 + 3)
        with pytest.raises(ChannelLimitError):
            rec.record("nf/robot/move", _move(stamper, 0), log_time_ns=T0 + 4)
        rec.record("nf/k1", b"still known", log_time_ns=T0 + 5)
        assert rec.channel_count == 3 and rec.failure is None
    with path.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    assert (summary.statistics.channel_count, summary.statistics.message_count) == (3, 4)
    with pytest.raises(ValueError, match="max_channels"):
        Recorder(tmp_path / "x.mcap", max_channels=65_536)


def test_made_up_kinds_share_one_schema_past_a_bound(tmp_path: Path) -> None:
    path = tmp_path / "kinds.mcap"
    with Recorder(path) as rec:
        for n in range(400):
            rec.record("nf/odd", b'{"kind": "made-up-%d"}' % n, log_time_ns=T0 + n)
        rec.record("nf/odd", b'{"kind": "%s"}' % (b"x" * 10_000), log_time_ns=T0 + 400)
        # A kind that has its own schema keeps it (and its channel) past the bound.
        kept = rec.record("nf/odd", b'{"kind": "made-up-7"}', log_time_ns=T0 + 401)
        assert kept.schema_name == "unknown.made-up-7"
    with path.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    names = {schema.name for schema in summary.schemas.values()}
    assert len(names) == 257 and "unknown" in names  # 256 of their own, then the shared one
    assert summary.statistics.message_count == 402


# --- recovery over a torn middle chunk ------------------------------------------------------


def _write_chunked(path: Path, messages: int, *, late_topic_at: int | None = None) -> None:
    """`messages` moves on two topics, one chunk every 10 messages (each message ~300 bytes)."""
    stamper = Stamper("mgr")
    with Recorder(path, chunk_size=2_500, compression="zstd") as rec:
        for n in range(messages):
            topic = "nf/robot/move" if n % 2 == 0 else "nf/robot/move2"
            if late_topic_at is not None and n >= late_topic_at and n % 5 == 0:
                topic = "nf/late"
            rec.record(topic, _move(stamper, n), log_time_ns=T0 + n)


def _chunks(path: Path) -> list:
    with path.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    return sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)


def _flip(path: Path, offset: int, count: int) -> None:
    data = bytearray(path.read_bytes())
    for i in range(offset, offset + count):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


def _seqs(path: Path) -> list[int]:
    return sorted(r.json()["seq"] for r in read_records(path, log_time_order=False))


def test_recover_skips_a_corrupt_middle_chunk_and_keeps_the_rest(tmp_path: Path) -> None:
    src, dst = tmp_path / "damaged.mcap", tmp_path / "saved.mcap"
    _write_chunked(src, 200, late_topic_at=100)
    chunks = _chunks(src)
    assert len(chunks) >= 5
    middle = chunks[len(chunks) // 2]
    lost = set(range(middle.message_start_time - T0, middle.message_end_time - T0 + 1))
    # Bytes in the middle of the chunk's compressed data: its CRC no longer holds.
    _flip(src, middle.chunk_start_offset + middle.chunk_length // 2, 16)

    report = recover(src, dst)
    assert not report.complete and report.stopped_by is None  # the end of the file is sound
    (region,) = report.skipped
    assert region.offset == middle.chunk_start_offset
    following = chunks[len(chunks) // 2 + 1].chunk_start_offset
    assert region.offset + region.length == following, "reading went on at the next chunk"
    assert report.messages == 200 - len(lost) and report.orphaned == 0
    assert _seqs(dst) == sorted(set(range(200)) - lost)
    # The result is indexed and mcap's own reader, CRCs checked, reads all of it.
    with dst.open("rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == report.messages
        assert sum(1 for _ in reader.iter_messages()) == report.messages


def test_recover_resyncs_after_a_torn_chunk_header_in_a_cut_file(tmp_path: Path) -> None:
    src, dst = tmp_path / "torn.mcap", tmp_path / "saved.mcap"
    _write_chunked(src, 200, late_topic_at=100)
    chunks = _chunks(src)
    first_late = next(i for i, c in enumerate(chunks) if c.message_end_time - T0 >= 100)
    torn = chunks[first_late]  # the chunk that defines channel nf/late
    # Tear the record's length field (the chunk can no longer be stepped over), then cut the
    # file inside a later chunk and drop its summary: what a crash mid-write leaves.
    _flip(src, torn.chunk_start_offset + 1, 8)
    cut = chunks[-2].chunk_start_offset + chunks[-2].chunk_length // 2
    with src.open("r+b") as stream:
        stream.truncate(cut)

    report = recover(src, dst)
    assert not report.complete
    assert report.stopped_by is not None and report.tail_bytes == cut - chunks[-2].chunk_start_offset
    (region,) = report.skipped
    assert region.offset == torn.chunk_start_offset
    assert region.offset + region.length == chunks[first_late + 1].chunk_start_offset
    kept = set()
    for chunk in chunks[:first_late] + chunks[first_late + 1 : -2]:
        kept |= set(range(chunk.message_start_time - T0, chunk.message_end_time - T0 + 1))
    late = {n for n in kept if n >= 100 and n % 5 == 0}
    # The channel record of nf/late went with the torn chunk and a cut file has no summary:
    # those messages are counted, not guessed at.
    assert report.orphaned == len(late) > 0
    assert _seqs(dst) == sorted(kept - late)
    assert report.per_topic.keys() == {"nf/robot/move", "nf/robot/move2"}


def test_recover_cli_reports_what_it_skipped(tmp_path: Path) -> None:
    src, dst = tmp_path / "damaged.mcap", tmp_path / "saved.mcap"
    _write_chunked(src, 100)
    chunks = _chunks(src)
    middle = chunks[len(chunks) // 2]
    _flip(src, middle.chunk_start_offset + middle.chunk_length // 2, 4)
    done = recover_cli(src, dst)
    assert done.returncode == 0, done.stderr
    lost = middle.message_end_time - middle.message_start_time + 1
    assert f"recovered {100 - lost} messages on 2 channels" in done.stdout
    assert "skipped 1 torn or corrupt chunk(s)" in done.stdout
    assert f"at byte {middle.chunk_start_offset}: corrupt chunk" in done.stdout


# --- a real recorder in a real cell ---------------------------------------------------------


@pytest.fixture
def small_fs(tmp_path: Path) -> Iterator[tuple[Path, list[str]]]:
    """A 2 MiB tmpfs made for this test, and a command prefix for its recorder (empty).

    Where mounting is not permitted, a plain folder and a `prlimit --fsize` prefix instead: the
    recorder then meets EFBIG rather than ENOSPC, the same failure for what it must do.
    """
    mount_point = tmp_path / "small-fs"
    mount_point.mkdir()
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mount_point)],
        capture_output=True,
    ).returncode == 0
    try:
        if mounted:
            yield mount_point, []
        elif shutil.which("prlimit"):
            yield mount_point, ["prlimit", f"--fsize={256 * 1024}", "--"]
        else:
            pytest.skip("can neither mount a tmpfs nor limit a child's file size here")
    finally:
        if mounted and subprocess.run(["umount", str(mount_point)]).returncode != 0:
            subprocess.run(["umount", "-l", str(mount_point)], check=False)


def _fill(folder: Path, leave_bytes: int) -> None:
    """Fill the file system of `folder` until `leave_bytes` are left free."""
    free = shutil.disk_usage(folder).free
    with (folder / "filler").open("wb") as filler:
        filler.write(b"\0" * max(0, free - leave_bytes))


class Presence:
    """Joins and leaves of one liveliness token, as events to wait on."""

    def __init__(self) -> None:
        self.joined, self.left = threading.Event(), threading.Event()

    def sample(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self.joined.set()
        else:
            self.left.set()


def _start_recorder(
    agents: Processes, name: str, out: Path, prefix: list[str], *extra: str
) -> subprocess.Popen[bytes]:
    argv = ["record", "--out", str(out), "--id", name, "--flush-interval", "0.1", *extra]
    return agents.start_command(name, [*prefix, *netfusion_command(argv)])


def _log(agents: Processes, name: str) -> str:
    path = agents.log_path(name)
    assert path is not None
    return path.read_text(errors="replace")


@pytest.mark.cell
def test_recorder_on_a_full_disk_says_so_withdraws_and_its_file_recovers(
    small_fs: tuple[Path, list[str]],
    net: NetworkConfig,
    agents: Processes,
    session: zenoh.Session,
    tmp_path: Path,
) -> None:
    folder, prefix = small_fs
    out = folder / "run.mcap"
    if not prefix:
        _fill(folder, leave_bytes=192 * 1024)
    keys = net.keys
    presence = Presence()
    watch = session.liveliness().declare_subscriber(
        keys.alive("recorder", "rec-full"), presence.sample, history=True
    )
    try:
        recorder = _start_recorder(agents, "rec-full", out, prefix)
        assert presence.joined.wait(30), "the recorder never announced itself"
        # Incompressible blobs: the file grows by what we send, and soon meets the end of space.
        publisher = session.declare_publisher(keys.log("test", "blob"))
        sent, deadline = 0, _deadline(60)
        while recorder.poll() is None and time.monotonic() < deadline:
            publisher.put(b"%08d" % sent + os.urandom(1024))
            sent += 1
            time.sleep(0.002)  # pacing, so the recorder's queue never overflows
        publisher.undeclare()
        code = recorder.wait(max(1.0, deadline - time.monotonic()))
        assert presence.left.wait(10), "the recorder kept its token after writing failed"
    finally:
        watch.undeclare()

    log = _log(agents, "rec-full")
    assert code == 3, log
    assert "Traceback" not in log
    why = "File too large" if prefix else "No space left on device"
    assert log.count(f"writing failed: [Errno {28 if not prefix else 27}] {why}") == 2, log
    last = log.strip().splitlines()[-1]
    assert last.startswith("netfusion record: recording stopped, writing failed:"), last
    written = int(last.split("; ")[1].split(" messages written")[0])
    assert 0 < written < sent

    saved = tmp_path / "saved.mcap"
    done = recover_cli(out, saved)
    assert done.returncode == 0, done.stderr
    blobs = [r for r in read_records(saved, log_time_order=False) if r.topic.endswith("/blob")]
    seqs = [int(r.payload[:8]) for r in blobs]
    assert 0 < len(seqs) <= written and seqs == sorted(seqs), done.stdout
    with saved.open("rb") as stream:
        summary = make_reader(stream, validate_crcs=True).get_summary()
    assert summary is not None and summary.statistics.message_count >= len(seqs)


def _payloads_on_disk(path: Path, topic: str) -> set[bytes]:
    """Payloads on `topic` in the complete chunks of a file still being written."""
    found: set[bytes] = set()
    ids: set[int] = set()
    try:
        with path.open("rb") as stream:
            for record in StreamReader(stream).records:
                if isinstance(record, Channel) and record.topic == topic:
                    ids.add(record.id)
                elif isinstance(record, Message) and record.channel_id in ids:
                    found.add(record.data)
    except Exception:  # the chunk being written is cut: what came before is what we want
        pass
    return found


def _send_until_on_disk(
    session: zenoh.Session, key: str, payload: bytes, out: Path, recorder: subprocess.Popen
) -> None:
    deadline = _deadline(60)
    while payload not in _payloads_on_disk(out, key):
        assert time.monotonic() < deadline, f"{payload!r} never reached {out}"
        assert recorder.poll() is None, f"the recorder exited with {recorder.returncode}"
        session.put(key, payload)
        time.sleep(0.2)  # pacing of the resends; the wait is on the file itself


@pytest.mark.cell
def test_a_flood_of_70000_keys_is_bounded_and_the_recording_stays_valid(
    net: NetworkConfig, agents: Processes, session: zenoh.Session, tmp_path: Path
) -> None:
    out = tmp_path / "flood.mcap"
    keys = net.keys
    marker_key = keys.log("test", "marker")
    alive_key = keys.alive("recorder", "rec-flood")
    presence = Presence()
    watch = session.liveliness().declare_subscriber(alive_key, presence.sample, history=True)
    try:
        recorder = _start_recorder(agents, "rec-flood", out, [], "--max-channels", "10000")
        assert presence.joined.wait(30), "the recorder never announced itself"
        _send_until_on_disk(session, marker_key, b"before", out, recorder)
        t0 = time.monotonic()
        for n in range(70_000):
            session.put(keys.log("flood", f"k{n}"), b"x")
        flood_s = time.monotonic() - t0
        # The channel known before the flood is still written after it.
        _send_until_on_disk(session, marker_key, b"after", out, recorder)
        assert not presence.left.is_set(), "the recorder withdrew its token during the flood"
        # And the router still knows it: asked until it answers (the router may still be busy).
        deadline = _deadline(30)
        while not list(session.liveliness().get(alive_key, timeout=1.0)):
            assert time.monotonic() < deadline, "the router does not know the recorder's token"
        code = agents.stop("rec-flood")
    finally:
        watch.undeclare()

    log = _log(agents, "rec-flood")
    assert code == 1, log  # it lost messages (the refused ones), and says so; it did not crash
    assert "Traceback" not in log
    assert log.count("holds its maximum of 10000 channels") == 1, log
    assert "past the limit of 10000 channels" in log
    # Indexed, and read by mcap's own reader with CRCs checked.
    with out.open("rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes
        assert summary.statistics.channel_count <= 10_000
        topics = {channel.topic for _s, channel, _m in reader.iter_messages()}
    assert marker_key in topics
    assert 9_000 < len([t for t in topics if "/flood/" in t]) < 10_000
    assert sum(1 for _ in read_records(out)) == summary.statistics.message_count
    print(f"flood of 70,000 keys sent in {flood_s:.1f} s", file=sys.stderr)
