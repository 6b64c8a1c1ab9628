"""A sensor unit's recent frames and the measurement it makes from them (pure decisions)."""

from __future__ import annotations

import math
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
    tool_bias_px: float | None = None
    """The part of `tool_noise_px` that repeats from frame to frame while the tool stands still."""
    target_noise_px: float | None = None
    """The target position's own 1-sigma where the tracker can tell it."""
    target_bias_px: float | None = None
    """The part of `target_noise_px` that repeats from frame to frame."""


@dataclass(frozen=True)
class Measurement:
    frame_seq: int
    capture_ns: int
    tool_px: tuple[float, float]
    target_px: tuple[float, float] | None
    frames_used: int
    tool_sigma: Sigma | None = None
    """The frames' own figures for the tool, where its tracker gave them."""
    target_sigma: Sigma | None = None
    """The frames' own figures for the target, where its tracker gave them."""


@dataclass(frozen=True)
class Sigma:
    """One object's 1-sigma per axis over the frames of a measurement (px): the part that
    repeats from frame to frame for a still object (a tracker's bias) and the part that does
    not (each frame's own noise), each the RMS over the frames."""

    bias_px: float
    frame_px: float

    def of_mean(self, frames: int, frame_floor_px: float = 0.0) -> float:
        """The 1-sigma of the mean of `frames` frames: the bias stays, the frame noise (at least
        `frame_floor_px`) shrinks by the square root of the number of frames."""
        frame = max(self.frame_px, frame_floor_px)
        return math.sqrt(self.bias_px**2 + frame**2 / frames)


def sigma_of(frames: list[tuple[float | None, float | None]]) -> Sigma | None:
    """Sigma from frames' (total 1-sigma, repeating part) pairs; None where none has a figure.
    A frame without a repeating part counts all of its figure as its own noise."""
    known = [(t, b or 0.0) for t, b in frames if t is not None]
    if not known:
        return None
    total2 = np.array([t * t for t, _ in known])
    bias2 = np.minimum(np.array([b * b for _, b in known]), total2)
    return Sigma(float(np.sqrt(bias2.mean())), float(np.sqrt((total2 - bias2).mean())))


def stated_noise_px(m: Measurement, target_spread_px: float | None, floor_px: float = 0.0) -> float | None:
    """The 1-sigma per axis a unit states for one image position of its measurement (the mean
    of its frames). The manager takes one figure for both: twice its variance for the tool less
    the target, its variance for the target's mean; so the larger of the two objects' figures,
    each its bias plus its frame noise over the frames averaged. The target's frame noise is at
    least its spread seen over frames (`target_spread_px`). Without a tracker's figures (feature
    frames) the spread alone, over the frames averaged. None where nothing is known."""
    n = m.frames_used
    if m.tool_sigma is None and m.target_sigma is None:
        return None if target_spread_px is None else target_spread_px / math.sqrt(n)
    figures = [m.tool_sigma.of_mean(n)] if m.tool_sigma is not None else []
    if m.target_sigma is not None:
        figures.append(m.target_sigma.of_mean(n, target_spread_px or 0.0))
    elif target_spread_px is not None:
        figures.append(target_spread_px / math.sqrt(n))
    return max(max(figures), floor_px)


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
        tool_sigma=sigma_of([(f.tool_noise_px, f.tool_bias_px) for f in use if f.tool_px is not None]),
        target_sigma=sigma_of([(f.target_noise_px, f.target_bias_px) for f in use
                               if f.target_px is not None]),
    )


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
            self._cond.notify_all()

    def take(self, timeout_s: float | None = None) -> T | None:
        """The newest item, waiting for one (at most `timeout_s`, None: for ever); None once
        closed or at the timeout."""
        with self._cond:
            self._cond.wait_for(lambda: self._item is not None or self._closed, timeout=timeout_s)
            item, self._item = self._item, None
            return None if self._closed else item

    def wait_taken(self, timeout_s: float) -> bool:
        """Wait until the item put was taken or the box closed (a producer that must not run
        ahead of its consumer); whether it was."""
        with self._cond:
            return self._cond.wait_for(lambda: self._item is None or self._closed, timeout=timeout_s)

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
