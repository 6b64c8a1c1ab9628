"""Recorder: writes keyed payloads to one MCAP file, flushing complete chunks on a timer."""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Sequence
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
from recordings.errors import ChannelLimitError, RecordingError, WriteFailedError
from recordings.schema_records import (
    RAW_ENCODING,
    UNKNOWN_KIND_SCHEMA,
    UNKNOWN_PREFIX,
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
MCAP_MAX_CHANNELS = 65_535
"""MCAP channel ids are 16-bit and 0 is not an id."""
DEFAULT_MAX_CHANNELS = 10_000
"""Channels a recording may hold by default: one per key and payload type, far above what a
cell uses (tens), far enough below MCAP's limit that a flood of keys is refused, not fatal."""
MAX_UNKNOWN_SCHEMAS = 256
"""Unknown message kinds that get a schema of their own; later ones share one schema."""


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

    At most `max_channels` channels are made: a message that needs one more raises
    ChannelLimitError and nothing else changes. The first failure to write the file (disk
    full, I/O error) ends writing for good: `failure` says why, `on_failure(reason)` is called
    once (from whichever thread met it), every later write raises WriteFailedError, and
    close() leaves the file as it was so that its complete chunks can be recovered.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        chunk_size: int = 1 << 20,
        flush_interval_s: float = 1.0,
        compression: str = "zstd",
        overwrite: bool = False,
        max_channels: int = DEFAULT_MAX_CHANNELS,
        on_failure: Callable[[str], None] | None = None,
    ) -> None:
        if isinstance(max_channels, bool) or not isinstance(max_channels, int) or not (
            1 <= max_channels <= MCAP_MAX_CHANNELS
        ):
            raise ValueError(
                f"max_channels must be an int from 1 to {MCAP_MAX_CHANNELS}, got {max_channels!r}"
            )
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
        self._max_channels = max_channels
        self._on_failure = on_failure
        self._failure: str | None = None
        self._stream: IO[bytes] | None = None
        self._writer: Writer | None = None
        self._dirty = False
        self._schema_ids: dict[str, int] = {}
        self._channel_ids: dict[ChannelKey, int] = {}
        self._counts: dict[ChannelKey, int] = {}
        self._unknown_schemas = 0

    @property
    def path(self) -> Path:
        """Where the recording goes."""
        return self._path

    @property
    def is_open(self) -> bool:
        """True between open() and close()."""
        return self._writer is not None

    @property
    def max_channels(self) -> int:
        """The most channels this recording will hold."""
        return self._max_channels

    @property
    def channel_count(self) -> int:
        """Channels made so far."""
        with self._lock:
            return len(self._channel_ids)

    @property
    def failure(self) -> str | None:
        """Why writing stopped for good (None while it works)."""
        return self._failure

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
        try:
            writer.start(profile="", library="netfusion.recordings")
            # On disk at once: a recording being written can be recovered from its first
            # moment, not only once its first chunk is flushed.
            self._stream.flush()
        except OSError as exc:
            self._stream.close()
            self._stream = None
            raise RecordingError(f"cannot write {self._path}: {exc}") from exc
        self._writer = writer
        self._stop.clear()
        self._flusher = threading.Thread(
            target=self._flush_periodically, name="mcap-flush", daemon=True
        )
        self._flusher.start()
        return self

    def close(self) -> None:
        """Stop the timer, write the summary and close the file (idempotent).

        After a write failure nothing more is written (the summary would land on the same
        full disk, torn); the file is closed as it is and WriteFailedError says why.
        """
        if self._writer is None:
            return
        self._stop.set()
        if self._flusher is not None:
            self._flusher.join()
        first = False
        with self._lock:
            writer, stream = self._writer, self._stream
            self._writer, self._stream, self._flusher = None, None, None
            if self._failure is None:
                try:
                    writer.finish()
                except Exception as exc:  # any failure of the writer ends writing
                    first = self._fail_locked(exc)
            if stream is not None:
                try:
                    stream.close()
                except OSError as exc:
                    # Closing flushes what the writer buffered: the disk may be full by now.
                    first = self._fail_locked(exc) or first
        self._announce(first)
        if self._failure is not None:
            raise WriteFailedError(f"writing {self._path} failed: {self._failure}")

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
        self._require_open()
        match classify(key, bytes(payload)):
            case JsonMessage(kind=kind, seq=seq):
                channel = self._write_json(key, kind, bytes(payload), log_time_ns, publish, seq)
                if kind == "truth":
                    for child, translation in truth_transforms(bytes(payload)):
                        self.record_transform(BASE_FRAME, child, translation, IDENTITY, log_time_ns)
                return channel
            case ImageFrame() as frame:
                image = _image_message(frame)
                schema = json_schema_for_kind(frame.header_kind)
                # Both channels or neither: a header without its image would be half a frame.
                self._check_room(
                    ChannelKey(key + FRAME_HEADER_SUFFIX, MessageEncoding.JSON, schema.name),
                    ChannelKey(key, MessageEncoding.Protobuf, protobuf_schema(type(image)).name),
                )
                # The header rides beside the image so sender, seq and stamp are not lost.
                self._write_json(
                    key + FRAME_HEADER_SUFFIX,
                    frame.header_kind,
                    frame.header_json,
                    log_time_ns,
                    publish,
                    frame.frame_seq,
                )
                return self._write_protobuf(key, image, log_time_ns, publish, frame.frame_seq)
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
        first = False
        with self._lock:
            writer = self._require_open()
            try:
                writer.flush()
                self._dirty = False
            except Exception as exc:  # any failure of the writer ends writing
                first = self._fail_locked(exc)
        self._announce(first)
        self._require_open()

    def _write_json(
        self, topic: str, kind: str, data: bytes, log_time: int, publish: int, seq: int
    ) -> ChannelKey:
        schema = json_schema_for_kind(kind)
        # Unknown kinds get a schema of their own only up to a bound (schema ids are 16-bit);
        # one that already has its schema keeps it, so its channel does not change.
        if (
            schema.name.startswith(UNKNOWN_PREFIX)
            and schema.name not in self._schema_ids
            and self._unknown_schemas >= MAX_UNKNOWN_SCHEMAS
        ):
            schema = UNKNOWN_KIND_SCHEMA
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
        first = False
        with self._lock:
            writer = self._require_open()
            channel_id = self._channel_ids.get(key)
            if channel_id is None and len(self._channel_ids) >= self._max_channels:
                raise ChannelLimitError(self._limit_reason(key))
            try:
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
            except Exception as exc:  # the writer's state is unknown after any error
                first = self._fail_locked(exc)
        self._announce(first)
        self._require_open()
        return key

    def _check_room(self, *keys: ChannelKey) -> None:
        """ChannelLimitError unless every one of `keys` exists or fits under the bound."""
        with self._lock:
            new = [k for k in dict.fromkeys(keys) if k not in self._channel_ids]
            if new and len(self._channel_ids) + len(new) > self._max_channels:
                raise ChannelLimitError(self._limit_reason(new[0]))

    def _limit_reason(self, key: ChannelKey) -> str:
        topic = key.topic if len(key.topic) <= 80 else key.topic[:80] + "..."
        return (
            f"{self._path} holds its maximum of {self._max_channels} channels; "
            f"refused a new channel for {topic!r}"
        )

    def _register(self, writer: Writer, key: ChannelKey, schema: SchemaSpec | None) -> int:
        schema_id = 0
        if schema is not None:
            schema_id = self._schema_ids.get(schema.name, 0)
            if schema_id == 0:
                schema_id = writer.register_schema(schema.name, schema.encoding, schema.data)
                self._schema_ids[schema.name] = schema_id
                if schema.name.startswith(UNKNOWN_PREFIX):
                    self._unknown_schemas += 1
        channel_id = writer.register_channel(key.topic, key.message_encoding, schema_id)
        self._channel_ids[key] = channel_id
        return channel_id

    def _require_open(self) -> Writer:
        if self._failure is not None:
            raise WriteFailedError(f"writing {self._path} failed: {self._failure}")
        if self._writer is None:
            raise RecordingError(f"recorder for {self._path} is not open")
        return self._writer

    def _fail_locked(self, exc: BaseException) -> bool:
        """Record the first failure (caller holds the lock); True if this one was the first."""
        if self._failure is not None:
            return False
        self._failure = f"{type(exc).__name__}: {exc}" if not isinstance(exc, OSError) else str(exc)
        return True

    def _announce(self, first: bool) -> None:
        # Outside the lock: the callback may well ask this recorder for its counts.
        if first and self._on_failure is not None and self._failure is not None:
            self._on_failure(self._failure)

    def _flush_periodically(self) -> None:
        while not self._stop.wait(self._flush_interval_s):
            first = False
            with self._lock:
                if self._failure is not None:
                    return
                if not self._dirty or self._writer is None:
                    continue
                try:
                    self._writer.flush()
                    self._dirty = False
                except Exception as exc:  # any failure of the writer ends writing
                    first = self._fail_locked(exc)
            self._announce(first)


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
