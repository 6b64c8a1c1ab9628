"""Replay a recording: what was received under the cell's keys, republished at the recorded pace.

The plan (which payload goes to which key when) is pure; `replay` paces it and hands each
payload to a `publish` function, so this module needs no network library. Image frames are
rebuilt from the recorded image and its `<key>/header` record; what the recorder wrote on its
own behalf (transforms, liveliness notes) is not traffic and is not republished.
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcap.reader import make_reader
from mcap.well_known import MessageEncoding

from protocol.base import ProtocolError
from protocol.codec import decode_as
from protocol.image_codec import encode_image_frame
from protocol.measurement import ImageFrame
from recordings.errors import RecordingError
from recordings.reader import Record, read_records
from recordings.schema_records import RAW_ENCODING
from recordings.writer import FRAME_HEADER_SUFFIX, TRANSFORM_TOPIC

LIVELINESS_TOPIC = "liveliness"
"""Last chunk of the topic on which a recorder notes joins and leaves."""


@dataclass(frozen=True)
class Outgoing:
    """One payload to publish on `key`, `offset_ns` after the first one."""

    key: str
    payload: bytes
    offset_ns: int


@dataclass
class ReplaySummary:
    """What a replay published, and what it left out with why."""

    published: Counter[str] = field(default_factory=Counter)
    skipped: Counter[str] = field(default_factory=Counter)
    duration_s: float = 0.0
    interrupted: bool = False

    @property
    def messages(self) -> int:
        return sum(self.published.values())


def reroot(topic: str, source_root: str | None, target_root: str | None) -> str:
    """`topic` moved from under `source_root` (default: its first chunk) to under `target_root`."""
    if target_root is None:
        return topic
    source = source_root if source_root is not None else topic.split("/", 1)[0]
    if topic != source and not topic.startswith(source + "/"):
        return topic
    return target_root + topic[len(source) :]


def _is_recorder_note(record: Record) -> bool:
    return record.topic == TRANSFORM_TOPIC or (
        record.topic.endswith("/" + LIVELINESS_TOPIC) and "/log/" in record.topic
    )


def _frame_payload(header: Record, image: Record) -> bytes:
    """The wire payload of a frame, from its recorded header and image (ProtocolError if bad)."""
    frame = decode_as(header.payload, ImageFrame)
    try:
        pixels = image.protobuf().data
    except RecordingError as exc:
        raise ProtocolError(str(exc)) from None
    return encode_image_frame(frame, pixels)


def plan(
    records: Iterable[Record],
    *,
    source_root: str | None = None,
    target_root: str | None = None,
    skipped: Counter[str] | None = None,
) -> Iterator[Outgoing]:
    """Payloads in log-time order with offsets; `skipped` counts what is left out, by reason."""
    skipped = Counter() if skipped is None else skipped
    # A frame's header and image share a log time; pair them whichever comes first.
    headers: dict[tuple[str, int], Record] = {}
    images: dict[tuple[str, int], Record] = {}
    first_ns: int | None = None

    def out(topic: str, payload: bytes, log_time_ns: int) -> Outgoing:
        nonlocal first_ns
        first_ns = log_time_ns if first_ns is None else first_ns
        key = reroot(topic, source_root, target_root)
        return Outgoing(key, payload, max(0, log_time_ns - first_ns))

    def frame(header: Record, image: Record) -> Outgoing | None:
        try:
            return out(image.topic, _frame_payload(header, image), image.log_time_ns)
        except ProtocolError:
            skipped["unreadable frame"] += 1
            return None

    for record in records:
        if _is_recorder_note(record):
            skipped["recorder note"] += 1
        elif (
            record.topic.endswith(FRAME_HEADER_SUFFIX)
            and record.message_encoding == MessageEncoding.JSON
        ):
            image_topic = record.topic[: -len(FRAME_HEADER_SUFFIX)]
            pair = (image_topic, record.sequence)
            if pair in images:
                if (item := frame(record, images.pop(pair))) is not None:
                    yield item
            else:
                headers[pair] = record
        elif record.message_encoding == MessageEncoding.Protobuf:
            pair = (record.topic, record.sequence)
            if pair in headers:
                if (item := frame(headers.pop(pair), record)) is not None:
                    yield item
            else:
                images[pair] = record
        elif record.message_encoding in (MessageEncoding.JSON, RAW_ENCODING):
            yield out(record.topic, record.payload, record.log_time_ns)
        else:
            skipped[f"encoding {record.message_encoding}"] += 1
    for reason, orphans in (
        ("frame header without image", headers),
        ("image without header", images),
    ):
        if orphans:
            skipped[reason] += len(orphans)


def message_count(path: str | Path) -> int | None:
    """How many messages a closed recording holds, from its summary (None if it has none)."""
    try:
        with Path(path).open("rb") as stream:
            summary = make_reader(stream).get_summary()
    except Exception:  # a missing or cut summary only costs the progress bar its total
        return None
    if summary is None or summary.statistics is None:
        return None
    return summary.statistics.message_count


def replay(
    path: str | Path,
    publish: Callable[[str, bytes], None],
    *,
    speed: float | None = 1.0,
    source_root: str | None = None,
    target_root: str | None = None,
    stop: threading.Event | None = None,
    progress: Callable[[int], None] | None = None,
) -> ReplaySummary:
    """Publish every message of the recording at `path`; `speed` None means as fast as possible.

    `progress` is told how many recorded messages were consumed since its last call.
    """
    if speed is not None and not (math.isfinite(speed) and speed > 0):
        raise ValueError(f"speed must be a positive number, got {speed!r}")
    stop = threading.Event() if stop is None else stop
    summary = ReplaySummary()
    consumed = 0

    def counted(records: Iterable[Record]) -> Iterator[Record]:
        nonlocal consumed
        for record in records:
            consumed += 1
            yield record

    start = time.monotonic()
    for item in plan(
        counted(read_records(path)),
        source_root=source_root,
        target_root=target_root,
        skipped=summary.skipped,
    ):
        if speed is not None:
            delay = start + item.offset_ns / 1e9 / speed - time.monotonic()
            if delay > 0 and stop.wait(delay):
                summary.interrupted = True
                break
        if stop.is_set():
            summary.interrupted = True
            break
        publish(item.key, item.payload)
        summary.published[item.key] += 1
        if progress is not None:
            progress(consumed)
            consumed = 0
    summary.duration_s = time.monotonic() - start
    return summary
