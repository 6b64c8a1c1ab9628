"""What a unit sees in one frame: its tracker's update, as the `Seen` its measurements are made
of. The one function for a live unit and for anything that re-tracks frames (a video file)."""

from __future__ import annotations

from agents.sources.frame import Frame
from agents.vision.frames import Seen
from agents.vision.tracking import Track
from agents.vision.view_tracker import ViewTracker


def sight(tracker: ViewTracker, frame: Frame) -> tuple[Seen, Track]:
    """Track `frame` (the tracker moves on by it): what it showed, and the target's track (its
    spread is the unit's measured noise)."""
    tracks = tracker.update(frame.image)
    seen_tool = tracks.tool is not None and tracks.tool.ok
    tool = tracks.tool if seen_tool else None
    target = tracks.target
    # The tool is lost only where its tracker lost it; a partly hidden ball is still seen,
    # with a lower quality and a larger noise.
    seen = Seen(frame.seq, frame.capture_ns, None if tool is None else tool.position_px,
                target.position_px, frame.digest,
                tool_quality=0.0 if tool is None else tool.quality,
                tool_noise_px=None if tool is None else tool.noise_px,
                tool_bias_px=None if tool is None else tool.bias_px,
                target_noise_px=target.noise_px, target_bias_px=target.bias_px)
    return seen, target
