"""Decide how a payload seen on a key is stored: JSON message, image frame, or raw bytes (pure)."""

from __future__ import annotations

import json
from dataclasses import dataclass

from protocol.base import ProtocolError
from protocol.codec import encode
from protocol.image_codec import decode_image_frame

FRAME_SUFFIX = "/frame"
"""Keys of camera frame streams end with this."""


@dataclass(frozen=True)
class JsonMessage:
    """A JSON object with a string `kind`; `seq` is its header seq (0 when absent)."""

    kind: str
    seq: int


@dataclass(frozen=True)
class ImageFrame:
    """An encoded image and its header, re-encoded as protocol JSON (`header_json`)."""

    camera_id: str
    frame_seq: int
    capture_ns: int
    width: int
    height: int
    encoding: str
    data: bytes
    header_kind: str
    header_json: bytes


@dataclass(frozen=True)
class Undecodable:
    """Neither of the above; `reason` says why."""

    reason: str


def _reject_constant(name: str) -> float:
    # NaN and Infinity are not JSON: Foxglove and other readers would refuse the message.
    raise ValueError(f"{name} is not valid JSON")


_DECODER = json.JSONDecoder(parse_constant=_reject_constant)


def _as_json_message(payload: bytes) -> JsonMessage | Undecodable:
    try:
        obj = _DECODER.decode(payload.decode())
    except (ValueError, RecursionError) as exc:  # JSONDecodeError and UnicodeDecodeError too
        return Undecodable(f"not JSON: {exc}")
    if not isinstance(obj, dict) or not isinstance(obj.get("kind"), str):
        return Undecodable("JSON without a string 'kind'")
    seq = obj.get("seq")
    valid_seq = isinstance(seq, int) and not isinstance(seq, bool) and seq >= 0
    return JsonMessage(obj["kind"], seq if valid_seq else 0)


def _as_image_frame(payload: bytes) -> ImageFrame | Undecodable:
    try:
        header, image = decode_image_frame(payload)
    except ProtocolError as exc:
        return Undecodable(f"not an image frame: {exc.reason}")
    return ImageFrame(
        camera_id=header.camera_id,
        frame_seq=header.frame_seq,
        capture_ns=header.capture_ns,
        width=header.width,
        height=header.height,
        encoding=header.encoding,
        data=image,
        header_kind=header.kind,
        header_json=encode(header),
    )


def classify(key: str, payload: bytes) -> JsonMessage | ImageFrame | Undecodable:
    """Image frame on frame keys when it decodes as one, else JSON message, else raw."""
    if key.endswith(FRAME_SUFFIX):
        frame = _as_image_frame(payload)
        if isinstance(frame, ImageFrame):
            return frame
    return _as_json_message(payload)
