"""Measurement requests and replies, and the per-camera frame streams."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, JsonValue

from protocol.base import Ident, Label, Message, NonNegFloat, NonNegInt, PosInt, Record, Unit, Vec2, Vec3
from protocol.contract_net import Failure

MAX_FRAMES_PER_MEASUREMENT = 100

ImageEncoding = Literal["png", "jpeg", "bgr8"]
"""bgr8 is raw row-major 8-bit BGR (width*height*3 bytes), for senders that skip compression."""


Mat3 = tuple[float, float, float, float, float, float, float, float, float]
"""A 3x3 matrix, row by row."""


class ShareRequest(Record):
    """Decentralised fusion: what a unit's own view model is told before a fusion step
    (netfusion.view_model.ViewStep), and the prior at which it computes its share
    (netfusion.view_model.ViewPrior)."""

    task_id: Ident
    """The task whose servo the unit's model follows: a standby that takes it over continues
    the same steps, so the unit's model continues too."""
    step: NonNegInt
    last_fused: Annotated[int, Field(ge=-1)]
    """The last step that fused this unit's observation (-1: none)."""
    epoch: NonNegInt
    """Sets of test moves made again so far: each starts the projections afresh."""
    moved_xi: Vec3 | None
    """The move executed since the last step, in test-move coefficients (None: none)."""
    test_move: bool
    faulty: bool
    """The manager's verdict on the view."""
    prior_xi: Vec3
    prior_cov: Mat3
    goal_offset_xi: Vec3
    offset_px: Vec2 | None
    """The goal offset's pinhole image in this view (None: the parallel model's)."""
    model_px2: NonNegFloat
    estimator: JsonValue = None
    """The fusion's estimator configuration (netfusion's NetfusionFilterConfig as JSON), sent
    while the servo has not fused the view (`last_fused` -1): only then can a unit's model start
    in step with the servo's view of it. A unit without a model (restarted, or new to the task
    later) answers without a share, and the manager computes that view's share itself."""


class ViewShare(Record):
    """A unit's share of one fusion update: its information (I_j, i_j) and its NIS (eq. 8)."""

    info: Mat3
    vector: Vec3
    nis: NonNegFloat


class MeasureRequest(Message):
    """Ask a contractor for tool and target positions averaged over frames newer than a stamp."""

    kind: Literal["measure_request"] = "measure_request"
    contract_id: Ident
    unit_id: Ident
    newer_than_ns: NonNegInt
    frames: Annotated[int, Field(ge=1, le=MAX_FRAMES_PER_MEASUREMENT)] = 1
    timeout_ms: PosInt
    share: ShareRequest | None = None
    """Decentralised fusion: the unit also answers with its share of the update (None: central)."""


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
    share: ViewShare | None = None
    """Where asked (decentralised fusion): the unit's share of the update at the prior sent."""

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
