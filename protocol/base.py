"""The message base class, shared field types and the one protocol exception."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated, Any, TypeVar

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StringConstraints,
    ValidationError,
    field_validator,
)

SCHEMA_VERSION = 1
"""Version of the wire format; a peer speaking another version is refused, not guessed at."""

ID_PATTERN = r"^[A-Za-z0-9_.\-]{1,64}$"
"""Identifiers double as key-expression chunks, so they exclude '/', wildcards and spaces.
At most 64 characters: a longer one is refused (an id cut short would name something else)."""

# Every free-text field has one of these maxima (characters). Prose from another process is
# cut with a marker rather than refused, so that a refusal or a failure is still understood;
# a label is refused, since a cut label would be a different label.
MAX_REASON_CHARS = 1000
"""Reasons and event details: prose for people; longer text is cut, ending in TRUNCATED."""
MAX_KEY_CHARS = 1024
"""Key expressions logged in a QueryLog; longer ones are cut, ending in TRUNCATED."""
MAX_LABEL_CHARS = 64
"""Short names that are not ids (a filter phase, a world id, a fault parameter): refused past it."""
TRUNCATED = "…[truncated {} chars]"
"""The marker ending cut text; it says how many characters were cut."""


M = TypeVar("M", bound="Message")


class ProtocolError(ValueError):
    """Any message, payload or key that cannot be used; `reason` is short and human."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def reason_from(err: ValidationError, limit: int = 3, skip_loc: int = 0) -> str:
    """Condense a pydantic error into one line: 'field.path: what is wrong; ...'.

    `skip_loc` drops leading location parts, such as the union tag a decoder adds.
    """
    parts = []
    for e in err.errors(include_url=False)[:limit]:
        where = ".".join(str(p) for p in e["loc"][skip_loc:])
        what = e["msg"].removeprefix("Value error, ")
        parts.append(f"{where}: {what}" if where else what)
    more = err.error_count() - limit
    if more > 0:
        parts.append(f"and {more} more")
    return "; ".join(parts)


def build(cls: type[M], **fields: Any) -> M:
    """Construct a message, turning validation failures into a ProtocolError."""
    try:
        return cls(**fields)
    except ValidationError as err:
        raise ProtocolError(f"invalid {cls.__name__}: {reason_from(err)}") from None


def clip_text(text: str, limit: int) -> str:
    """`text` if it has at most `limit` characters, else its start and the TRUNCATED marker,
    `limit` characters in all (the marker counts the characters cut)."""
    if len(text) <= limit:
        return text
    keep = max(limit - len(TRUNCATED.format(len(text))), 0)  # the cut count has no more digits
    return (text[:keep] + TRUNCATED.format(len(text) - keep))[:limit]


def _clipped(limit: int) -> BeforeValidator:
    # Before the str check, so that the length constraint beside it holds (and is in the
    # schema); a non-str value passes through to be refused by the strict str check.
    return BeforeValidator(lambda v: clip_text(v, limit) if isinstance(v, str) else v)


Ident = Annotated[str, StringConstraints(pattern=ID_PATTERN)]
Reason = Annotated[str, StringConstraints(max_length=MAX_REASON_CHARS), _clipped(MAX_REASON_CHARS)]
"""Free prose (why, what happened): cut to MAX_REASON_CHARS with a marker."""
KeyText = Annotated[str, StringConstraints(max_length=MAX_KEY_CHARS), _clipped(MAX_KEY_CHARS)]
"""A key expression as text, for logs: cut to MAX_KEY_CHARS with a marker."""
Label = Annotated[str, StringConstraints(max_length=MAX_LABEL_CHARS)]
"""A short name that is not an id: refused past MAX_LABEL_CHARS."""
Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]
Unit = Annotated[float, Field(ge=0.0, le=1.0)]
NonNegFloat = Annotated[float, Field(ge=0.0)]
PosFloat = Annotated[float, Field(gt=0.0)]
NonNegInt = Annotated[int, Field(ge=0)]
PosInt = Annotated[int, Field(ge=1)]

_FROZEN = ConfigDict(
    extra="forbid",
    frozen=True,
    allow_inf_nan=False,
    # Encoded messages always carry defaulted fields too; the recording schema says so.
    json_schema_serialization_defaults_required=True,
)


class Record(BaseModel):
    """A frozen, strict value nested inside messages (no header of its own)."""

    model_config = _FROZEN


class Message(BaseModel):
    """Header common to every message; subclasses fix `kind` to a literal tag."""

    model_config = _FROZEN

    kind: str
    v: int = SCHEMA_VERSION
    sender: Ident
    seq: NonNegInt
    stamp_ns: NonNegInt

    @field_validator("v")
    @classmethod
    def _same_version(cls, v: int) -> int:
        if v != SCHEMA_VERSION:
            raise ValueError(f"schema version {v} is not supported (expected {SCHEMA_VERSION})")
        return v


@dataclass
class Stamper:
    """Fills the header of outgoing messages: one sender id, a gap-free per-publisher seq."""

    sender: str
    clock: Callable[[], int] = time.time_ns
    next_seq: int = field(default=0)

    def make(self, cls: type[M], **fields: Any) -> M:
        """Build and validate a `cls` message with the next header (ProtocolError if invalid)."""
        msg = build(cls, sender=self.sender, seq=self.next_seq, stamp_ns=self.clock(), **fields)
        self.next_seq += 1
        return msg
