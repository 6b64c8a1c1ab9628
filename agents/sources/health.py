"""Whether a frame source can serve, and what the unit says when it cannot (pure decisions).

A source that stalls, does not open or ends is a fault of its unit: the unit refuses bids and
fails measurements with the code here, instead of waiting for frames that will not come.
"""

from __future__ import annotations

from dataclasses import dataclass

from agents.contract_net.common import Refusal
from protocol.contract_net import RefuseCode

STALL_S = 2.0
"""No frame for this long from an open source is a stall: four frame periods of the rendered
sim's idle rate (2 Hz), far beyond a camera's (30 Hz)."""


@dataclass(frozen=True)
class SourceStatus:
    """What a source's grab thread last knew (monotonic seconds)."""

    where: str
    """The source, as it is named in logs and reasons."""
    opened_s: float | None = None
    """When the source was last opened; None while it is not open."""
    last_frame_s: float | None = None
    """When its newest frame arrived (kept when it is opened again); None before the first."""
    ended: bool = False
    """A file played to its end (a stream that breaks is reopened instead)."""
    frames: int = 0
    """Frames delivered since the source first opened."""
    error: str = ""
    """Why it is not open, when it is not."""


def source_refusal(status: SourceStatus, now_s: float, stall_s: float | None = STALL_S) -> Refusal | None:
    """Why the source cannot serve now, or None if it can. `stall_s` None never calls a stall
    (a source whose silence is judged elsewhere, as the sim's frames over Zenoh are)."""
    if status.ended:
        return Refusal(RefuseCode.SOURCE_ENDED, f"{status.where} ended after {status.frames} frames")
    if status.opened_s is None:
        why = f": {status.error}" if status.error else ""
        return Refusal(RefuseCode.SOURCE_UNAVAILABLE, f"{status.where} is not open{why}")
    if stall_s is None:
        return None
    since = status.opened_s if status.last_frame_s is None else status.last_frame_s
    silent = now_s - since
    if silent > stall_s:
        return Refusal(RefuseCode.SOURCE_STALLED, f"no frame from {status.where} for {silent:.1f} s")
    return None


def paced_wait_s(started_s: float, frames_read: int, fps: float, now_s: float) -> float:
    """How long to wait before reading the next frame of a file played at `fps` as a camera
    would deliver it (0 when behind); a file without a usable rate is read at once."""
    if not fps > 0 or fps > 1000:
        return 0.0
    return max(0.0, started_s + frames_read / fps - now_s)
