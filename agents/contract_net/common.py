"""Pieces both Contract Net roles share: task needs, derived ids and the per-step outbox."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any, NamedTuple, TypeVar

from protocol.base import Message, build
from protocol.contract_net import FailureCode, RefuseCode
from protocol.keys import check_id
from protocol.telemetry import Event, EventKind

M = TypeVar("M", bound=Message)

MAX_ID_LEN = 64
_HASH_LEN = 16


@dataclass(frozen=True)
class Needs:
    """What a tendered job needs a camera to see."""

    tool: bool = True
    target: bool = True

    def describe(self) -> str:
        """Human words for the needs, as used in reasons."""
        parts = [name for name, wanted in (("tool", self.tool), ("target", self.target)) if wanted]
        return " and ".join(parts) or "nothing"


BOTH = Needs()
"""The usual job: the camera must see the tool and the target."""


class Refusal(NamedTuple):
    """Why a unit cannot take (or go on with) work: the code decides, the reason explains."""

    code: RefuseCode
    reason: str

    @property
    def as_failure(self) -> FailureCode:
        """The same shortfall met during a contract: a view's shortfalls (tracking, tool,
        target) have one value in both enums; BUSY and TERM never end a held contract."""
        return FailureCode(self.code.value)


def derive_id(*parts: str) -> str:
    """Join `parts` into one identifier; an over-long one is cut and made unique by a hash.

    The result depends on the parts alone, so a replayed run names its rounds identically.
    """
    joined = ".".join(parts)
    if len(joined) <= MAX_ID_LEN:
        return check_id(joined, "derived id")
    digest = hashlib.blake2s(joined.encode(), digest_size=_HASH_LEN // 2).hexdigest()
    return check_id(f"{joined[: MAX_ID_LEN - _HASH_LEN - 1]}.{digest}", "derived id")


def ms_to_ns(ms: float, what: str) -> int:
    """A positive, finite duration in ms as integer ns; ValueError names `what` otherwise."""
    if not isinstance(ms, int | float) or isinstance(ms, bool) or not 0 < ms < float("inf"):
        raise ValueError(f"{what} must be a positive finite number of ms, got {ms!r}")
    return round(ms * 1_000_000)


class Outbox:
    """Messages and events one transition produces; owned by that transition alone.

    Headers come from the state's own gap-free `seq` and the `now_ns` the caller passed in,
    so a transition stays a pure function of its inputs.
    """

    def __init__(self, sender: str, seq: int, now_ns: int, iteration: int = 0) -> None:
        self.sender = sender
        self.seq = seq
        self.now_ns = now_ns
        self.iteration = iteration
        self.messages: list[Message] = []
        self.events: list[Event] = []

    def send(self, cls: type[M], **fields: Any) -> M:
        """Build a message with the next header and queue it (ProtocolError if invalid)."""
        msg = build(cls, sender=self.sender, seq=self.seq, stamp_ns=self.now_ns, **fields)
        self.seq += 1
        self.messages.append(msg)
        return msg

    def log(
        self,
        kind: EventKind,
        unit_id: str | None = None,
        detail: str = "",
        code: RefuseCode | FailureCode | None = None,
    ) -> None:
        """Record an event for the manager's telemetry, with the code of the Refuse or Failure
        it reports (if any)."""
        self.events.append(
            Event(kind=kind, unit_id=unit_id, detail=detail, iteration=self.iteration, code=code)
        )


MAX_BACKOFF = 8
"""A fruitless round waits at most this many retender intervals before the next."""


def retender_wait_ms(interval_ms: float, fruitless_rounds: int) -> float:
    """How long after a round the next may open: the interval, doubled after each round in a
    row that awarded nothing (up to MAX_BACKOFF times), so a cell nobody can serve is not
    called in a tight loop; a join or an award starts again from the interval."""
    return interval_ms * min(2 ** max(fruitless_rounds, 0), MAX_BACKOFF)
