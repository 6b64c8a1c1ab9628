"""What a source text names (pure): the sim's frames over Zenoh, a camera device, a network
stream or a video file."""

from __future__ import annotations

import re
from enum import StrEnum

ZENOH = "zenoh"
"""The source text of the sim's frames over Zenoh (a camera spec without a source means it too)."""


class SourceKind(StrEnum):
    ZENOH = "zenoh"
    DEVICE = "device"
    """A camera device: an index (`0`) or a path (`/dev/video0`)."""
    STREAM = "stream"
    """A network stream: HTTP MJPEG (`http://...`) or RTSP (`rtsp://...`)."""
    FILE = "file"
    """A video file, played at its own frame rate."""


_STREAM = re.compile(r"^(https?|rtsps?|rtp|udp|tcp)://", re.IGNORECASE)


def source_kind(text: str | None) -> SourceKind:
    """The kind of source `text` names; None or 'zenoh' is the sim's frames over Zenoh."""
    if text is None or text == ZENOH:
        return SourceKind.ZENOH
    if text.isdigit() or text.startswith("/dev/video"):
        return SourceKind.DEVICE
    if _STREAM.match(text):
        return SourceKind.STREAM
    return SourceKind.FILE


def shown(text: str) -> str:
    """The source as logs and reasons name it: a URL without its credentials."""
    return re.sub(r"^([a-z]+://)[^/@]*@", r"\1", text, flags=re.IGNORECASE)
