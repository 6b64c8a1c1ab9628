"""JSON encoding and decoding of messages; every failure is one ProtocolError."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from functools import reduce
from operator import or_
from typing import TYPE_CHECKING, Annotated, Any, NamedTuple, cast

from pydantic import Field, JsonValue, TypeAdapter, ValidationError

from protocol.base import MAX_KEY_CHARS, M, Message, ProtocolError, clip_text, reason_from
from protocol.registry import MESSAGE_TYPES

if TYPE_CHECKING:
    from protocol.telemetry import QueryLog

MAX_JSON_BYTES = 1 << 20
"""Largest JSON message accepted either way; frames travel in the binary image codec."""

_ANY_MESSAGE: TypeAdapter[Any] = TypeAdapter(
    Annotated[reduce(or_, MESSAGE_TYPES), Field(discriminator="kind")]
)


def encode(msg: Message) -> bytes:
    """Compact UTF-8 JSON of a registered message."""
    if type(msg) not in MESSAGE_TYPES:
        raise ProtocolError(f"{type(msg).__name__} is not a registered message type")
    payload = msg.model_dump_json().encode()
    if len(payload) > MAX_JSON_BYTES:
        raise ProtocolError(f"{msg.kind} message is {len(payload)} bytes (limit {MAX_JSON_BYTES})")
    return payload


def _describe(expected: tuple[type[Message], ...]) -> str:
    return " or ".join(cls.__name__ for cls in expected)


def decode(
    payload: bytes | bytearray | memoryview,
    expected: type[Message] | tuple[type[Message], ...] | None = None,
) -> Message:
    """Parse and validate a payload; `expected` restricts which message types are acceptable."""
    data = bytes(payload)
    if len(data) > MAX_JSON_BYTES:
        raise ProtocolError(f"payload is {len(data)} bytes (limit {MAX_JSON_BYTES})")
    try:
        msg: Message = _ANY_MESSAGE.validate_json(data, strict=True)
    except ValidationError as err:
        raise ProtocolError(_decode_reason(err)) from None
    wanted = expected if isinstance(expected, tuple) else (expected,) if expected else ()
    if wanted and not isinstance(msg, wanted):
        raise ProtocolError(f"expected {_describe(wanted)}, got {msg.kind!r}")
    return msg


def decode_as(payload: bytes | bytearray | memoryview, cls: type[M]) -> M:
    """Decode a payload that must be exactly a `cls` message (typed for callers)."""
    return cast(M, decode(payload, cls))  # decode has checked the type already


def _clip(text: str, limit: int = 40) -> str:
    # The tag comes from the peer: keep a hostile one from flooding logs.
    return text if len(text) <= limit else text[:limit] + "..."


def _decode_reason(err: ValidationError) -> str:
    first = err.errors(include_url=False)[0]
    kind = first["loc"][0] if first["loc"] else None
    match first["type"]:
        case "json_invalid":
            return f"not valid JSON ({first['msg'].removeprefix('Invalid JSON: ')})"
        case "union_tag_not_found" | "dict_type" | "model_attributes_type":
            return "not a message: a JSON object with a 'kind' field is required"
        case "union_tag_invalid":
            tag = str(first.get("ctx", {}).get("tag", "?"))
            return f"unknown message kind {_clip(tag)!r}"
    for e in err.errors(include_url=False):
        if e["loc"][1:] == ("v",):
            # A peer of another version may differ in every field: its version is the one reason.
            return f"{kind} message: {e['msg'].removeprefix('Value error, ')}"
    return f"invalid {kind} message: {reason_from(err, skip_loc=1)}"


LOGGED_TEXT_LIMIT = 4096
"""Characters of a payload that is not JSON (or too big to log whole) kept in a QueryLog."""
LOGGED_JSON_BYTES = 64 * 1024
"""Largest payload a QueryLog keeps as its JSON value, so that a log of a few replies stays
under MAX_JSON_BYTES; a bigger one is kept as the start of its text and its size."""


def _finite(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"non-finite number {text}")
    return value


def _no_constant(name: str) -> float:
    raise ValueError(f"non-finite number {name}")


def payload_as_json(payload: bytes | bytearray | memoryview) -> JsonValue:
    """A payload for logging inside a QueryLog: its JSON value (finite numbers only, as every
    message must be; at most LOGGED_JSON_BYTES), else the start of its text, else a size note.
    Never raises."""
    data = bytes(payload)
    try:
        text = data.decode()
    except UnicodeDecodeError:
        return f"<{len(data)} bytes of binary>"
    if len(data) <= LOGGED_JSON_BYTES:
        try:
            return json.loads(text, parse_float=_finite, parse_constant=_no_constant)
        except (ValueError, RecursionError):
            pass
    return text if len(text) <= LOGGED_TEXT_LIMIT else f"{text[:LOGGED_TEXT_LIMIT]}... <{len(data)} bytes>"


class RawReply(NamedTuple):
    """One reply to a query as it came: the replying key, whether it was an ok reply, its
    payload, and whether that payload decoded as a message (so is JSON as a message must be)."""

    key: str
    ok: bool
    payload: bytes
    decoded: bool


_NON_FINITE = (b"NaN", b"Infinity")


def _logged_json(payload: bytes, valid: bool) -> bytes:
    """The JSON a QueryLog keeps of a payload: the payload itself where it is known to be JSON
    with finite numbers only (a message that decoded, and small enough), else the JSON of
    `payload_as_json`. Same value either way; the first skips parsing it once more."""
    if valid and len(payload) <= LOGGED_JSON_BYTES and not any(t in payload for t in _NON_FINITE):
        return payload
    return json.dumps(payload_as_json(payload), separators=(",", ":"), ensure_ascii=False).encode()


def encode_query_log(log: QueryLog, request: bytes, replies: Sequence[RawReply]) -> bytes:
    """`encode` of `log` with its `request` (a payload this process encoded) and `replies` put in
    as the JSON they travelled as, instead of as values rebuilt and validated again: a manager
    logs every reply it gets, and doing that through the values cost it more than the replies'
    own decoding (the same message as `encode` of a QueryLog with `payload_as_json` of each)."""
    head = log.model_dump_json(exclude={"request", "replies"}).encode()
    parts = [head[:-1], b',"request":', _logged_json(request, True), b',"replies":[']
    for i, r in enumerate(replies):
        key = json.dumps(clip_text(r.key, MAX_KEY_CHARS), ensure_ascii=False).encode()
        parts += [b"," if i else b"", b'{"key":', key, b',"ok":', b"true" if r.ok else b"false",
                  b',"payload":', _logged_json(r.payload, r.decoded), b"}"]
    parts.append(b"]}")
    payload = b"".join(parts)
    if len(payload) > MAX_JSON_BYTES:
        raise ProtocolError(f"query_log message is {len(payload)} bytes (limit {MAX_JSON_BYTES})")
    return payload
