"""Recorder: writes keyed payloads to one MCAP file, flushing complete chunks on a timer."""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Self

from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.message import Message as ProtobufMessage
from mcap.well_known import MessageEncoding
from mcap.writer import CompressionType, Writer

from recordings.classify import ImageFrame, JsonMessage, classify
from recordings.errors import RecordingError
from recordings.schema_records import (
    RAW_ENCODING,
    SchemaSpec,
    json_schema_for_kind,
    protobuf_schema,
)
from recordings.truth_transforms import BASE_FRAME, IDENTITY, truth_transforms

TRANSFORM_TOPIC = "tf"
FRAME_HEADER_SUFFIX = "/header"
"""An image frame on topic T also writes its protocol header as JSON on topic T + this."""
RAW_BGR8 = "bgr8"
_COMPRESSIONS = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}
_UINT32 = 1 << 32


@dataclass(frozen=True)
class ChannelKey:
    """One MCAP channel: a topic can own several when its payloads change type."""

    topic: str
    message_encoding: str
    schema_name: str


def _check_time(name: str, value: int | None) -> None:
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"{name} must be a non-negative int of nanoseconds, got {value!r}")


def _finite_vector(name: str, values: Sequence[float], size: int) -> tuple[float, ...]:
    try:
        vector = tuple(float(v) for v in values)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be {size} numbers, got {values!r}") from exc
    if len(vector) != size or not all(math.isfinite(v) for v in vector):
        raise ValueError(f"{name} must be {size} finite numbers, got {values!r}")
    return vector


class Recorder:
    """MCAP recorder with an explicit open/close lifecycle (also a context manager).

    A background thread closes the current chunk every `flush_interval_s` when it holds
    messages, so a killed process loses at most about that much; `chunk_size` bounds a
    chunk in bytes between two flushes.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        chunk_size: int = 1 << 20,
        flush_interval_s: float = 1.0,
        compression: str = "zstd",
        overwrite: bool = False,
    ) -> None:
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be positive, got {chunk_size!r}")
        if not (math.isfinite(flush_interval_s) and flush_interval_s > 0):
            raise ValueError(f"flush_interval_s must be positive, got {flush_interval_s!r}")
        if compression not in _COMPRESSIONS:
            raise ValueError(f"compression must be one of {sorted(_COMPRESSIONS)}")
        self._path = Path(path)
        self._chunk_size = chunk_size
        self._flush_interval_s = flush_interval_s
        self._compression = _COMPRESSIONS[compression]
        self._overwrite = overwrite
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._flusher: threading.Thread | None = None
        self._flush_error: BaseException | None = None
        self._stream: IO[bytes] | None = None
        self._writer: Writer | None = None
        self._dirty = False
        self._schema_ids: dict[str, int] = {}
        self._channel_ids: dict[ChannelKey, int] = {}
        self._counts: dict[ChannelKey, int] = {}

    @property
    def path(self) -> Path:
        """Where the recording goes."""
        return self._path

    @property
    def is_open(self) -> bool:
        """True between open() and close()."""
        return self._writer is not None

    @property
    def message_counts(self) -> dict[ChannelKey, int]:
        """Messages written so far, per channel (a copy)."""
        with self._lock:
            return dict(self._counts)

    def open(self) -> Self:
        """Create the file, write the MCAP header and start the flush timer."""
        if self._writer is not None:
            raise RecordingError(f"recorder for {self._path} is already open")
        mode = "wb" if self._overwrite else "xb"
        try:
            self._stream = self._path.open(mode)
        except FileExistsError as exc:
            raise RecordingError(f"{self._path} exists (pass overwrite=True)") from exc
        except OSError as exc:
            raise RecordingError(f"cannot create {self._path}: {exc}") from exc
        writer = Writer(self._stream, chunk_size=self._chunk_size, compression=self._compression)
        writer.start(profile="", library="netfusion.recordings")
        self._writer = writer
        self._stop.clear()
        self._flusher = threading.Thread(
            target=self._flush_periodically, name="mcap-flush", daemon=True
        )
        self._flusher.start()
        return self

    def close(self) -> None:
        """Stop the timer, write the summary and close the file (idempotent)."""
        if self._writer is None:
            return
        self._stop.set()
        if self._flusher is not None:
            self._flusher.join()
        with self._lock:
            writer, stream = self._writer, self._stream
            self._writer, self._stream, self._flusher = None, None, None
            try:
                writer.finish()
            finally:
                if stream is not None:
                    stream.close()
        self._raise_flush_error()

    def __enter__(self) -> Self:
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def record(
        self,
        key: str,
        payload: bytes,
        *,
        log_time_ns: int,
        publish_time_ns: int | None = None,
    ) -> ChannelKey:
        """Write one payload received on `key`; returns the channel it went to.

        JSON protocol messages keep their bytes on a jsonschema channel of their kind; image
        frames become foxglove.CompressedImage; anything else is kept verbatim as raw bytes.
        """
        if not isinstance(key, str) or not key:
            raise ValueError(f"key must be a non-empty string, got {key!r}")
        if not isinstance(payload, bytes | bytearray):
            raise TypeError(f"payload must be bytes, got {type(payload).__name__}")
        _check_time("log_time_ns", log_time_ns)
        _check_time("publish_time_ns", publish_time_ns)
        publish = log_time_ns if publish_time_ns is None else publish_time_ns
        match classify(key, bytes(payload)):
            case JsonMessage(kind=kind, seq=seq):
                channel = self._write_json(key, kind, bytes(payload), log_time_ns, publish, seq)
                if kind == "truth":
                    for child, translation in truth_transforms(bytes(payload)):
                        self.record_transform(BASE_FRAME, child, translation, IDENTITY, log_time_ns)
                return channel
            case ImageFrame() as frame:
                # The header rides beside the image so sender, seq and stamp are not lost.
                self._write_json(
                    key + FRAME_HEADER_SUFFIX,
                    frame.header_kind,
                    frame.header_json,
                    log_time_ns,
                    publish,
                    frame.frame_seq,
                )
                return self._write_protobuf(
                    key, _image_message(frame), log_time_ns, publish, frame.frame_seq
                )
            case _:
                raw = ChannelKey(key, RAW_ENCODING, "")
                return self._write(raw, None, bytes(payload), log_time_ns, publish, 0)

    def record_transform(
        self,
        parent: str,
        child: str,
        translation_m: Sequence[float],
        rotation_xyzw: Sequence[float],
        log_time_ns: int,
        *,
        topic: str = TRANSFORM_TOPIC,
    ) -> ChannelKey:
        """Write a foxglove.FrameTransform (pose of `child` in `parent`; unit quaternion)."""
        if not parent or not child:
            raise ValueError("parent and child frame ids must be non-empty")
        _check_time("log_time_ns", log_time_ns)
        tx, ty, tz = _finite_vector("translation_m", translation_m, 3)
        qx, qy, qz, qw = _finite_vector("rotation_xyzw", rotation_xyzw, 4)
        norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        if norm < 1e-9:
            raise ValueError(f"rotation_xyzw must not be zero, got {rotation_xyzw!r}")
        message = FrameTransform(parent_frame_id=parent, child_frame_id=child)
        message.timestamp.FromNanoseconds(log_time_ns)
        message.translation.x, message.translation.y, message.translation.z = tx, ty, tz
        message.rotation.x, message.rotation.y = qx / norm, qy / norm
        message.rotation.z, message.rotation.w = qz / norm, qw / norm
        return self._write_protobuf(topic, message, log_time_ns, log_time_ns, 0)

    def flush(self) -> None:
        """Close the current chunk now and hand it to the operating system."""
        with self._lock:
            writer = self._require_open()
            writer.flush()
            self._dirty = False

    def _write_json(
        self, topic: str, kind: str, data: bytes, log_time: int, publish: int, seq: int
    ) -> ChannelKey:
        schema = json_schema_for_kind(kind)
        key = ChannelKey(topic, MessageEncoding.JSON, schema.name)
        return self._write(key, schema, data, log_time, publish, seq)

    def _write_protobuf(
        self, topic: str, message: ProtobufMessage, log_time: int, publish: int, seq: int
    ) -> ChannelKey:
        schema = protobuf_schema(type(message))
        key = ChannelKey(topic, MessageEncoding.Protobuf, schema.name)
        return self._write(key, schema, message.SerializeToString(), log_time, publish, seq)

    def _write(
        self,
        key: ChannelKey,
        schema: SchemaSpec | None,
        data: bytes,
        log_time: int,
        publish: int,
        seq: int,
    ) -> ChannelKey:
        with self._lock:
            writer = self._require_open()
            channel_id = self._channel_ids.get(key)
            if channel_id is None:
                channel_id = self._register(writer, key, schema)
            writer.add_message(
                channel_id=channel_id,
                log_time=log_time,
                data=data,
                publish_time=publish,
                sequence=seq % _UINT32,
            )
            self._counts[key] = self._counts.get(key, 0) + 1
            self._dirty = True
        return key

    def _register(self, writer: Writer, key: ChannelKey, schema: SchemaSpec | None) -> int:
        schema_id = 0
        if schema is not None:
            schema_id = self._schema_ids.get(schema.name, 0)
            if schema_id == 0:
                schema_id = writer.register_schema(schema.name, schema.encoding, schema.data)
                self._schema_ids[schema.name] = schema_id
        channel_id = writer.register_channel(key.topic, key.message_encoding, schema_id)
        self._channel_ids[key] = channel_id
        return channel_id

    def _require_open(self) -> Writer:
        self._raise_flush_error()
        if self._writer is None:
            raise RecordingError(f"recorder for {self._path} is not open")
        return self._writer

    def _raise_flush_error(self) -> None:
        if self._flush_error is not None:
            error, self._flush_error = self._flush_error, None
            raise RecordingError(f"flushing {self._path} failed: {error}") from error

    def _flush_periodically(self) -> None:
        while not self._stop.wait(self._flush_interval_s):
            with self._lock:
                if not self._dirty or self._writer is None:
                    continue
                try:
                    self._writer.flush()
                    self._dirty = False
                except OSError as exc:
                    # The caller learns of it at its next record() or close().
                    self._flush_error = exc
                    return


def _image_message(frame: ImageFrame) -> CompressedImage | RawImage:
    if frame.encoding == RAW_BGR8:
        message: CompressedImage | RawImage = RawImage(
            frame_id=frame.camera_id,
            width=frame.width,
            height=frame.height,
            encoding=RAW_BGR8,
            step=frame.width * 3,
            data=frame.data,
        )
    else:
        message = CompressedImage(frame_id=frame.camera_id, data=frame.data, format=frame.encoding)
    message.timestamp.FromNanoseconds(frame.capture_ns)
    return message
