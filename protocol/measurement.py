"""Measurement requests and replies, and the per-camera frame streams."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from protocol.base import Ident, Label, Message, NonNegFloat, NonNegInt, PosInt, Unit, Vec2
from protocol.contract_net import Failure

MAX_FRAMES_PER_MEASUREMENT = 100

ImageEncoding = Literal["png", "jpeg", "bgr8"]
"""bgr8 is raw row-major 8-bit BGR (width*height*3 bytes), for senders that skip compression."""


class MeasureRequest(Message):
    """Ask a contractor for tool and target positions averaged over frames newer than a stamp."""

    kind: Literal["measure_request"] = "measure_request"
    contract_id: Ident
    unit_id: Ident
    newer_than_ns: NonNegInt
    frames: Annotated[int, Field(ge=1, le=MAX_FRAMES_PER_MEASUREMENT)] = 1
    timeout_ms: PosInt


class Inform(Message):
    """A contractor's measurement; `target_px` is None when its camera does not see the target."""

    kind: Literal["inform"] = "inform"
    contract_id: Ident
    unit_id: Ident
    camera_id: Ident
    frame_seq: NonNegInt
    capture_ns: NonNegInt
    tool_px: Vec2
    target_px: Vec2 | None
    noise_px: NonNegFloat | None
    quality: Unit
    frames_used: PosInt

    @property
    def residual_px(self) -> Vec2 | None:
        """Target minus tool in this image, the camera's share of the fusion equation."""
        if self.target_px is None:
            return None
        return (self.target_px[0] - self.tool_px[0], self.target_px[1] - self.tool_px[1])


MeasureReply = Inform | Failure
"""What the measure queryable answers."""


class FrameHeader(Message):
    """Identity and size of one camera frame."""

    camera_id: Ident
    frame_seq: NonNegInt
    capture_ns: NonNegInt
    width: PosInt
    height: PosInt
    world_id: Label = ""
    """The world the frame shows: a new one tells a unit that the scene was reset and what it
    tracked is gone (empty from a source that never resets)."""


class FeatureFrame(FrameHeader):
    """Tool and target image positions, sent by a renderer-less simulation instead of pixels."""

    kind: Literal["feature_frame"] = "feature_frame"
    tool_px: Vec2 | None
    target_px: Vec2 | None


class ImageFrame(FrameHeader):
    """Header of an encoded image; the pixels travel beside it (see `encode_image_frame`)."""

    kind: Literal["image_frame"] = "image_frame"
    encoding: ImageEncoding
