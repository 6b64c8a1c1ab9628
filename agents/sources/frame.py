"""A unit's frames and where they come from: the `FrameSource` protocol every source meets."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from agents.contract_net.common import Refusal


@dataclass(frozen=True)
class Frame:
    """One picture as the unit tracks it."""

    image: np.ndarray
    """8-bit BGR, height x width x 3."""
    seq: int
    """The source's own count (the sim's frame number over Zenoh; frames read, else)."""
    capture_ns: int
    """When it was captured (the sim's stamp), or when the grab thread received it, on the
    steady clock every agent decides by."""
    digest: bytes
    """A hash of its pixels: frozen input shows as repeated digests."""
    world_id: str | None = None
    """The sim's world the frame shows, where the source knows it (the sim's frames over Zenoh);
    a camera does not know when the scene was reset."""


class FrameSource(Protocol):
    """Where a unit's pictures come from; `next` never blocks longer than its timeout."""

    where: str
    """The source as logs name it (a URL, a device, a file, a Zenoh key)."""

    def start(self) -> None: ...

    def next(self, timeout_s: float) -> Frame | None:
        """The newest frame not taken yet (older ones are dropped), waiting at most
        `timeout_s`; None when none came or the source is closed."""
        ...

    def refusal(self, now_s: float) -> Refusal | None:
        """Why the source cannot serve at monotonic time `now_s`, or None if it can."""
        ...

    def close(self) -> None: ...


def pixel_digest(data: bytes | np.ndarray) -> bytes:
    """A short hash of encoded or decoded pixels."""
    raw = data.tobytes() if isinstance(data, np.ndarray) else data
    return hashlib.blake2b(raw, digest_size=8).digest()
