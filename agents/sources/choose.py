"""The source a unit's source text names (the one place that maps text to a source)."""

from __future__ import annotations

import zenoh

from agents.sources.capture import CaptureSource
from agents.sources.frame import FrameSource
from agents.sources.health import STALL_S
from agents.sources.kinds import SourceKind, source_kind
from agents.sources.zenoh_frames import Admit, ZenohFrames


def make_source(text: str | None, *, session: zenoh.Session, frame_key: str, camera_id: str,
                stall_s: float | None = STALL_S, admit: Admit | None = None) -> FrameSource:
    """The sim's frames on `frame_key` for None or 'zenoh' (each first passed by `admit`, the
    key's size and rate gate), else an OpenCV source."""
    if source_kind(text) is SourceKind.ZENOH:
        return ZenohFrames(session, frame_key, camera_id, admit)
    assert text is not None
    return CaptureSource(text, stall_s=stall_s)
