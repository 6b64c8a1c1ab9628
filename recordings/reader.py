"""Read recordings back as typed records, and recover the complete part of a truncated one."""

from __future__ import annotations

import io
import json
import mmap
import struct
import zlib
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, NamedTuple

from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.message import DecodeError
from google.protobuf.message import Message as ProtobufMessage
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, McapRecord, Message, Schema
from mcap.stream_reader import breakup_chunk
from mcap.well_known import MessageEncoding
from mcap.writer import MCAP0_MAGIC, Writer
from zstandard import ZstdError

from recordings.errors import RecordingError

_PROTOBUF_TYPES: dict[str, type[ProtobufMessage]] = {
    cls.DESCRIPTOR.full_name: cls for cls in (CompressedImage, RawImage, FrameTransform)
}


class Record(NamedTuple):
    """One message of a recording, with what is needed to decode it."""

    topic: str
    log_time_ns: int
    payload: bytes
    message_encoding: str
    schema_name: str
    publish_time_ns: int = 0
    sequence: int = 0

    def json(self) -> dict[str, Any]:
        """The payload of a JSON channel as a dict (RecordingError otherwise)."""
        if self.message_encoding != MessageEncoding.JSON:
            raise RecordingError(f"{self.topic}: {self.message_encoding!r} is not a JSON channel")
        try:
            obj = json.loads(self.payload)
        except ValueError as exc:
            raise RecordingError(f"{self.topic}: corrupt JSON payload: {exc}") from exc
        if not isinstance(obj, dict):
            raise RecordingError(f"{self.topic}: JSON payload is not an object")
        return obj

    def protobuf(self) -> ProtobufMessage:
        """The payload of a foxglove protobuf channel as its message class."""
        cls = _PROTOBUF_TYPES.get(self.schema_name)
        if self.message_encoding != MessageEncoding.Protobuf or cls is None:
            raise RecordingError(f"{self.topic}: no protobuf type known for {self.schema_name!r}")
        try:
            return cls.FromString(self.payload)
        except DecodeError as exc:
            raise RecordingError(f"{self.topic}: corrupt {self.schema_name}: {exc}") from exc


def _record(schema: Schema | None, channel: Channel, message: Message) -> Record:
    return Record(
        topic=channel.topic,
        log_time_ns=message.log_time,
        payload=message.data,
        message_encoding=channel.message_encoding,
        schema_name=schema.name if schema is not None else "",
        publish_time_ns=message.publish_time,
        sequence=message.sequence,
    )


@contextmanager
def _open(path: str | Path) -> Iterator[IO[bytes]]:
    """The file, positioned at its start, once its first bytes say it is MCAP."""
    try:
        stream = Path(path).open("rb")  # noqa: SIM115 -- closed by the with below
    except FileNotFoundError as exc:
        raise RecordingError(f"no recording at {path}") from exc
    except OSError as exc:
        raise RecordingError(f"cannot read {path}: {exc}") from exc
    with stream:
        if stream.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
            raise RecordingError(f"{path} is not an MCAP file")
        stream.seek(0)
        yield stream


def read_records(path: str | Path, *, log_time_order: bool = True) -> Iterator[Record]:
    """Every message of a complete (closed) recording; RecordingError names what is wrong."""
    with _open(path) as stream:
        try:
            reader = make_reader(stream)
            for schema, channel, message in reader.iter_messages(log_time_order=log_time_order):
                yield _record(schema, channel, message)
        except (McapError, ValueError, EOFError, struct.error, ZstdError) as exc:
            raise RecordingError(
                f"{path} is unreadable or truncated ({type(exc).__name__}: {exc}); "
                "try recover() on it"
            ) from exc


def read_json(path: str | Path, topics: Iterable[str] | None = None) -> Iterator[tuple[str, dict]]:
    """(topic, message dict) for every JSON message, optionally only on `topics`."""
    wanted = None if topics is None else set(topics)
    for record in read_records(path):
        if record.message_encoding == MessageEncoding.JSON and (
            wanted is None or record.topic in wanted
        ):
            yield record.topic, record.json()


def sequence_triples(messages: Iterable[tuple[str, dict]]) -> Iterator[tuple[str, str, int]]:
    """(topic, sender, seq) of every message whose header carries both, for gap checks."""
    for topic, message in messages:
        sender, seq = message.get("sender"), message.get("seq")
        if isinstance(sender, str) and isinstance(seq, int) and not isinstance(seq, bool):
            yield topic, sender, seq


@dataclass(frozen=True)
class SkippedRegion:
    """Bytes recover() passed over: a torn or corrupt chunk (or several in a row)."""

    offset: int
    length: int
    reason: str


@dataclass
class RecoveryReport:
    """What recover() could save.

    `skipped` are the torn or corrupt parts between good chunks; `stopped_by` is why the file
    ended early (None: it reached its end-of-data record) and `tail_bytes` what was lost there;
    `orphaned` counts messages whose channel or schema record was itself lost.
    """

    messages: int = 0
    channels: int = 0
    schemas: int = 0
    complete: bool = False
    stopped_by: str | None = None
    tail_bytes: int = 0
    orphaned: int = 0
    skipped: list[SkippedRegion] = field(default_factory=list)
    per_topic: dict[str, int] = field(default_factory=dict)

    @property
    def skipped_bytes(self) -> int:
        return sum(region.length for region in self.skipped)


class _Rewriter:
    """Copies messages into a new writer, re-registering schemas and channels on first use."""

    def __init__(self, writer: Writer, report: RecoveryReport) -> None:
        self._writer = writer
        self._report = report
        self._schemas: dict[int, int] = {}
        self._channels: dict[int, int] = {}

    def add(self, schema: Schema | None, channel: Channel, message: Message) -> None:
        channel_id = self._channels.get(channel.id)
        if channel_id is None:
            channel_id = self._writer.register_channel(
                channel.topic, channel.message_encoding, self._schema_id(schema), channel.metadata
            )
            self._channels[channel.id] = channel_id
            self._report.channels += 1
        self._writer.add_message(
            channel_id=channel_id,
            log_time=message.log_time,
            data=message.data,
            publish_time=message.publish_time,
            sequence=message.sequence,
        )
        self._report.messages += 1
        self._report.per_topic[channel.topic] = self._report.per_topic.get(channel.topic, 0) + 1

    def _schema_id(self, schema: Schema | None) -> int:
        if schema is None:
            return 0
        schema_id = self._schemas.get(schema.id)
        if schema_id is None:
            schema_id = self._writer.register_schema(schema.name, schema.encoding, schema.data)
            self._schemas[schema.id] = schema_id
            self._report.schemas += 1
        return schema_id


_HEAD = struct.Struct("<BQ")
"""Every MCAP record starts with its opcode and the length of what follows."""
_CHUNK_FIXED = struct.Struct("<QQQII")
"""A chunk's start and end time, uncompressed size and CRC, and its compression's length."""
_FOOTER_LENGTH = 20
_KNOWN_OPCODES = frozenset(int(op) for op in Opcode)
_COMPRESSIONS = (b"", b"zstd", b"lz4")
_MAX_CHUNK_BYTES = 1 << 32


def _content(view: mmap.mmap | bytes, pos: int, length: int) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(view[pos + _HEAD.size : pos + _HEAD.size + length]))


def _chunk_records(view: mmap.mmap | bytes, pos: int, size: int) -> list[McapRecord] | str:
    """The records inside the chunk at `pos` if it is whole and its CRC holds, else why not."""
    if pos + _HEAD.size + _CHUNK_FIXED.size > size:
        return "cut inside a chunk header"
    opcode, length = _HEAD.unpack_from(view, pos)
    if opcode != Opcode.CHUNK:
        return f"opcode {opcode:#04x} where a chunk was expected"
    if pos + _HEAD.size + length > size:
        return f"chunk of {length} bytes cut at the end of the file"
    *_, uncompressed, _crc, name_len = _CHUNK_FIXED.unpack_from(view, pos + _HEAD.size)
    names_at = pos + _HEAD.size + _CHUNK_FIXED.size
    if name_len > 4 or bytes(view[names_at : names_at + name_len]) not in _COMPRESSIONS:
        return "chunk header names no known compression"
    if length < _CHUNK_FIXED.size + name_len + 8:  # a zero-filled tail reads as such a header
        return "chunk header lengths do not add up"
    (data_len,) = struct.unpack_from("<Q", view, names_at + name_len)
    if length != _CHUNK_FIXED.size + name_len + 8 + data_len or uncompressed > _MAX_CHUNK_BYTES:
        return "chunk header lengths do not add up"
    try:
        chunk = Chunk.read(_content(view, pos, length))
        return breakup_chunk(chunk, validate_crc=True)
    # Corrupt bytes fail anywhere: CRC, decompression, a length, a string, a struct.
    except Exception as exc:
        return f"corrupt chunk ({type(exc).__name__}: {exc})"


def _next_chunk(view: mmap.mmap | bytes, start: int, size: int) -> int | None:
    """The offset of the next whole chunk with a good CRC at or after `start` (None: none)."""
    at = start
    opcode = bytes([Opcode.CHUNK])
    while (at := view.find(opcode, at, size)) != -1:
        if not isinstance(_chunk_records(view, at, size), str):
            return at
        at += 1
    return None


def _summary_definitions(view: mmap.mmap | bytes, size: int) -> tuple[dict, dict, int]:
    """Schemas and channels from the summary of a closed file, and where its data ends.

    A file without a sound footer and summary (cut short) gives ({}, {}, size).
    """
    footer_at = size - len(MCAP0_MAGIC) - _HEAD.size - _FOOTER_LENGTH
    if footer_at <= len(MCAP0_MAGIC) or bytes(view[size - len(MCAP0_MAGIC) :]) != MCAP0_MAGIC:
        return {}, {}, size
    opcode, length = _HEAD.unpack_from(view, footer_at)
    if opcode != Opcode.FOOTER or length != _FOOTER_LENGTH:
        return {}, {}, size
    summary_start, _offsets, crc = struct.unpack_from("<QQI", view, footer_at + _HEAD.size)
    if not len(MCAP0_MAGIC) < summary_start < footer_at:
        return {}, {}, size
    if crc and zlib.crc32(view[summary_start : footer_at + _HEAD.size + 16]) != crc:
        return {}, {}, size
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    pos = summary_start
    try:
        while pos < footer_at:
            opcode, length = _HEAD.unpack_from(view, pos)
            if opcode == Opcode.SCHEMA:
                schema = Schema.read(_content(view, pos, length))
                schemas[schema.id] = schema
            elif opcode == Opcode.CHANNEL:
                channel = Channel.read(_content(view, pos, length))
                channels[channel.id] = channel
            pos += _HEAD.size + length
    except Exception:  # a summary that does not parse is no help, but no harm either
        return {}, {}, size
    return schemas, channels, summary_start


class _Salvage:
    """Walks a data section record by record, passing over what is torn or corrupt."""

    def __init__(self, view: mmap.mmap | bytes, size: int, report: RecoveryReport) -> None:
        self.view, self.size, self.report = view, size, report
        self.summary_schemas, self.summary_channels, self.data_end = _summary_definitions(
            view, size
        )
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}

    def messages(self) -> Iterator[tuple[Schema | None, Channel, Message]]:
        pos = len(MCAP0_MAGIC)
        while pos < self.data_end:
            step = self._records_at(pos)
            if isinstance(step, str):
                resume = _next_chunk(self.view, pos + 1, self.data_end)
                if resume is None:
                    self.report.stopped_by = f"cut at byte {pos}: {step}"
                    self.report.tail_bytes = self.size - pos
                    return
                self.report.skipped.append(SkippedRegion(pos, resume - pos, step))
                pos = resume
                continue
            records, pos, ended = step
            for record in records:
                if (item := self._resolve(record)) is not None:
                    yield item
            if ended:
                self.report.complete = not self.report.skipped
                return
        self.report.stopped_by = f"no end-of-data record (file ends at byte {self.size})"

    def _records_at(self, pos: int) -> tuple[list[McapRecord], int, bool] | str:
        """(records, next offset, data section ended) for the record at `pos`, or why not."""
        if pos + _HEAD.size > self.data_end:
            return "cut inside a record header"
        opcode, length = _HEAD.unpack_from(self.view, pos)
        after = pos + _HEAD.size + length
        if opcode not in _KNOWN_OPCODES:
            return f"no record starts here (opcode {opcode:#04x})"
        if after > self.data_end:
            return f"record of {length} bytes cut at the end of the file"
        if opcode == Opcode.CHUNK:
            records = _chunk_records(self.view, pos, self.data_end)
            return records if isinstance(records, str) else (records, after, False)
        if opcode == Opcode.DATA_END:
            return [], after, True
        if opcode == Opcode.MESSAGE_INDEX and not _is_message_index(self.view, pos, length):
            return "corrupt message index"
        if opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):
            try:
                stream = _content(self.view, pos, length)
                reader = {Opcode.SCHEMA: Schema.read, Opcode.CHANNEL: Channel.read}.get(opcode)
                record = reader(stream) if reader else Message.read(stream, length)
            except Exception as exc:  # corrupt bytes fail anywhere
                return f"corrupt record ({type(exc).__name__}: {exc})"
            return [record], after, False
        return [], after, False  # header, indexes, attachments, metadata: nothing to keep

    def _resolve(self, record: McapRecord) -> tuple[Schema | None, Channel, Message] | None:
        if isinstance(record, Schema):
            self.schemas[record.id] = record
        elif isinstance(record, Channel):
            self.channels[record.id] = record
        elif isinstance(record, Message):
            channel = self.channels.get(record.channel_id) or self.summary_channels.get(
                record.channel_id
            )
            if channel is None:
                self.report.orphaned += 1
                return None
            schema = None
            if channel.schema_id != 0:
                schema = self.schemas.get(channel.schema_id) or self.summary_schemas.get(
                    channel.schema_id
                )
                if schema is None:
                    self.report.orphaned += 1
                    return None
            return schema, channel, record
        return None


def _is_message_index(view: mmap.mmap | bytes, pos: int, length: int) -> bool:
    if length < 6:
        return False
    (entries,) = struct.unpack_from("<I", view, pos + _HEAD.size + 2)
    return entries % 16 == 0 and length == 6 + entries


def recover(src: str | Path, dst: str | Path, *, overwrite: bool = False) -> RecoveryReport:
    """Rewrite every intact message of `src` (a recording cut short or damaged) into an
    indexed `dst` (an existing `dst` is refused unless `overwrite`).

    Reading goes record by record in file order with chunk CRCs checked. A torn or corrupt
    chunk is passed over: reading goes on at the next chunk whose CRC holds, and the report
    names what was skipped. Channel and schema records lost with a chunk are taken from the
    file's summary when it has one.
    """
    if Path(src).resolve() == Path(dst).resolve():
        raise RecordingError("recover() needs a destination other than its source")
    report = RecoveryReport()
    with _open(src) as stream:
        try:
            view = mmap.mmap(stream.fileno(), 0, access=mmap.ACCESS_READ)
        except (OSError, ValueError) as exc:
            raise RecordingError(f"cannot read {src}: {exc}") from exc
        with view:
            try:
                out = Path(dst).open("wb" if overwrite else "xb")  # noqa: SIM115 -- closed below
            except OSError as exc:
                raise RecordingError(f"cannot create {dst}: {exc}") from exc
            with out:
                writer = Writer(out)
                writer.start(profile="", library="netfusion.recordings recover")
                rewriter = _Rewriter(writer, report)
                try:
                    for schema, channel, message in _Salvage(view, len(view), report).messages():
                        rewriter.add(schema, channel, message)
                finally:
                    writer.finish()
    return report
