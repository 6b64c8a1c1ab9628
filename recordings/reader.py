"""Read recordings back as typed records, and recover the complete part of a truncated one."""

from __future__ import annotations

import json
import struct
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
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Channel, Message, Schema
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


@dataclass
class RecoveryReport:
    """What recover() could save; `stopped_by` is why reading ended early (None: clean end)."""

    messages: int = 0
    channels: int = 0
    schemas: int = 0
    complete: bool = False
    stopped_by: str | None = None
    per_topic: dict[str, int] = field(default_factory=dict)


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


def recover(src: str | Path, dst: str | Path) -> RecoveryReport:
    """Rewrite every complete message of `src` (a recording cut short) into an indexed `dst`.

    Reading goes chunk by chunk in file order with CRCs checked, and stops at the first record
    that is cut or corrupt; everything before it is kept.
    """
    if Path(src).resolve() == Path(dst).resolve():
        raise RecordingError("recover() needs a destination other than its source")
    report = RecoveryReport()
    with _open(src) as stream:
        reader = NonSeekingReader(stream, validate_crcs=True)
        try:
            out = Path(dst).open("xb")  # noqa: SIM115 -- closed by the with below
        except OSError as exc:
            raise RecordingError(f"cannot create {dst}: {exc}") from exc
        with out:
            writer = Writer(out)
            writer.start(profile="", library="netfusion.recordings recover")
            rewriter = _Rewriter(writer, report)
            try:
                for schema, channel, message in reader.iter_messages(log_time_order=False):
                    rewriter.add(schema, channel, message)
                report.complete = True
            # A cut file ends anywhere: in a length, a compressed chunk or a CRC.
            except Exception as exc:
                report.stopped_by = f"{type(exc).__name__}: {exc}"
            finally:
                writer.finish()
    return report
