"""A sensor unit's recent frames and the measurement it makes from them (pure decisions)."""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np

from protocol.contract_net import FailureCode


@dataclass(frozen=True)
class Seen:
    """What one frame showed: tracked positions (None where the object was not found)."""

    frame_seq: int
    capture_ns: int
    tool_px: tuple[float, float] | None
    target_px: tuple[float, float] | None
    digest: bytes | None = None
    """A hash of the frame's pixels where the unit saw pixels (frozen input shows there)."""
    tool_quality: float = 1.0
    """The tool track's quality (the visible share of a ball's rim); 0 where it was lost."""
    tool_noise_px: float | None = None
    """The tool position's own 1-sigma where the tracker can tell it (it grows with occlusion)."""


@dataclass(frozen=True)
class Measurement:
    frame_seq: int
    capture_ns: int
    tool_px: tuple[float, float]
    target_px: tuple[float, float] | None
    frames_used: int
    tool_noise_px: float | None = None
    """The mean of the frames' own tool noise: a still tool's fit error repeats from frame to
    frame, so it does not shrink with the number of frames."""


@dataclass(frozen=True)
class Unmeasured:
    """Why no honest measurement exists: the code the Failure carries, and its words."""

    code: FailureCode
    reason: str


NO_FRAME = Unmeasured(FailureCode.NO_FRAME, "no frame newer than the request arrived in time")
TOOL_LOST = Unmeasured(FailureCode.NO_TOOL, "lost track of the tool")
TARGET_LOST = Unmeasured(FailureCode.NO_TARGET, "lost track of the target")
TOOL_UNKNOWN = Unmeasured(FailureCode.TOOL_UNKNOWN, "tool not found yet: it is found from its motion")
"""Before the unit has seen the tool move; the manager then moves the robot."""
FROZEN_INPUT = Unmeasured(FailureCode.FROZEN, "frozen input: identical frames")
"""The unit gives its contract up."""

FROZEN_AFTER = 5  # identical consecutive frames that mean the input froze


def measure(frames: list[Seen], *, want: int, needs_target: bool) -> Measurement | Unmeasured:
    """Average the newest `want` frames; why not where no honest measurement exists."""
    if not frames:
        return NO_FRAME
    use = frames[-want:]
    tools = [f.tool_px for f in use if f.tool_px is not None]
    targets = [f.target_px for f in use if f.target_px is not None]
    if not tools:
        return TOOL_LOST
    if needs_target and not targets:
        return TARGET_LOST
    last = use[-1]
    return Measurement(
        frame_seq=last.frame_seq,
        capture_ns=last.capture_ns,
        tool_px=_mean(tools),
        target_px=_mean(targets) if targets else None,
        frames_used=len(use),
        tool_noise_px=_mean_noise([f.tool_noise_px for f in use if f.tool_px is not None]),
    )


def _mean_noise(values: list[float | None]) -> float | None:
    known = [v for v in values if v is not None]
    return float(np.mean(known)) if known else None


def frozen(frames: list[Seen]) -> bool:
    """Bit-identical pixels (or, without pixels, positions) over several frames: a noisy sensor
    never repeats itself exactly."""
    tail = frames[-FROZEN_AFTER:]
    if len(tail) < FROZEN_AFTER:
        return False
    if tail[0].digest is not None:
        return all(f.digest == tail[0].digest for f in tail)
    return all((f.tool_px, f.target_px) == (tail[0].tool_px, tail[0].target_px) for f in tail)


def _mean(points: list[tuple[float, float]]) -> tuple[float, float]:
    m = np.mean(np.asarray(points, dtype=float), axis=0)
    return float(m[0]), float(m[1])


class FrameBuffer:
    """The last frames of one camera; waiters are woken when a new one arrives."""

    def __init__(self, size: int = 64) -> None:
        self._frames: deque[Seen] = deque(maxlen=size)
        self._cond = threading.Condition()

    def add(self, seen: Seen) -> None:
        with self._cond:
            if self._frames and seen.capture_ns <= self._frames[-1].capture_ns:
                return  # a replayed or reordered frame is older than what we have
            self._frames.append(seen)
            self._cond.notify_all()

    def clear(self) -> None:
        """Forget every frame (the scene was reset); a waiter waits for frames from now on."""
        with self._cond:
            self._frames.clear()
            self._cond.notify_all()

    def recent(self, count: int) -> list[Seen]:
        with self._cond:
            return list(self._frames)[-count:]

    def wait_newer(self, newer_than_ns: int, count: int, timeout_s: float) -> list[Seen]:
        """Up to `count` frames captured after `newer_than_ns`, waiting at most `timeout_s`."""

        def fresh() -> list[Seen]:
            return [f for f in self._frames if f.capture_ns > newer_than_ns]

        with self._cond:
            self._cond.wait_for(lambda: len(fresh()) >= count, timeout=timeout_s)
            return fresh()[-count:]


T = TypeVar("T")


class Latest(Generic[T]):
    """A one-place mailbox between a receiving callback and a worker: a put replaces what was
    not taken yet (counted), so the worker always gets the newest item and never falls behind."""

    def __init__(self) -> None:
        self._item: T | None = None
        self._closed = False
        self._cond = threading.Condition()
        self.replaced = 0

    def put(self, item: T) -> None:
        with self._cond:
            if self._item is not None:
                self.replaced += 1
            self._item = item
            self._cond.notify()

    def take(self) -> T | None:
        """The newest item, waiting for one; None once closed."""
        with self._cond:
            self._cond.wait_for(lambda: self._item is not None or self._closed)
            item, self._item = self._item, None
            return None if self._closed else item

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
