"""A target named in one view only (the paper's future work): the manager names it to the unit of
that view, which answers with its template; once the survey's known moves have given every view a
pinhole fit, the manager asks each other unit to find it along the epipolar line, and the unit
answers where, or why not (a Failure with code TARGET_NOT_FOUND).

Both exchanges are queries on `sensor/{id}/target`, each with its one message and its reply.
"""

from __future__ import annotations

import base64
import binascii
from typing import Annotated, Literal, Self

from pydantic import Field, field_validator, model_validator

from protocol.base import Ident, Message, NonNegFloat, Record, Unit, Vec2, Vec3

Box = tuple[int, int, int, int]
"""x0, y0, x1, y1 (px), x1 and y1 exclusive."""
Projection = Annotated[tuple[float, ...], Field(min_length=12, max_length=12)]
"""A 3 x 4 pinhole fit, row by row."""

MAX_TEMPLATE_PX = 512
"""Longest side of a template patch: a named box is a part of one view, not the view."""
MAX_TEMPLATE_B64 = 2 * MAX_TEMPLATE_PX * MAX_TEMPLATE_PX
"""Characters of a template's PNG in base64: the largest grey patch of pure noise (its PNG a
little over its 256 kB of pixels, 4/3 of that in base64) fits with room."""


def _box_ok(box: Box) -> Box:
    x0, y0, x1, y1 = box
    if x1 - x0 < 5 or y1 - y0 < 5:
        raise ValueError(f"a box needs at least 5 x 5 px, got {box}")
    return box


class TargetNaming(Message):
    """The manager names the target to the unit of the view the user named it in: its pixel and
    the box whose pixels are its template (the unit takes that pixel as its target from now on)."""

    kind: Literal["target_naming"] = "target_naming"
    contract_id: Ident
    unit_id: Ident
    pixel: Vec2
    box: Box
    margin_px: Annotated[int, Field(ge=0, le=256)] = 0
    """Pixels beyond the box sent along: a warp of the box into another view samples them."""

    @field_validator("box")
    @classmethod
    def _sized(cls, v: Box) -> Box:
        return _box_ok(v)


class TargetTemplate(Message):
    """The named view's patch (grey, PNG, base64) whose top-left pixel is `origin` in the view,
    with the target's pixel and box in the view's own pixels."""

    kind: Literal["target_template"] = "target_template"
    unit_id: Ident
    camera_id: Ident
    pixel: Vec2
    box: Box
    origin: tuple[int, int]
    width: Annotated[int, Field(ge=5, le=MAX_TEMPLATE_PX)]
    height: Annotated[int, Field(ge=5, le=MAX_TEMPLATE_PX)]
    png_b64: Annotated[str, Field(max_length=MAX_TEMPLATE_B64)]

    @field_validator("png_b64")
    @classmethod
    def _base64(cls, v: str) -> str:
        try:
            base64.b64decode(v, validate=True)
        except binascii.Error as e:
            raise ValueError(f"not base64: {e}") from None
        return v

    @model_validator(mode="after")
    def _inside(self) -> Self:
        x0, y0, x1, y1 = _box_ok(self.box)
        ox, oy = self.origin
        if x0 < ox or y0 < oy or x1 > ox + self.width or y1 > oy + self.height:
            raise ValueError(f"the box {self.box} is not inside the patch at {self.origin}")
        return self

    @property
    def png(self) -> bytes:
        return base64.b64decode(self.png_b64)


class SearchVolume(Record):
    """Where along the named view's ray the target may be (mm, in the fits' frame: the tool
    point's start plus the executed moves), and the normal of the plane it lies in."""

    lo_mm: Vec3
    hi_mm: Vec3
    normal: Vec3 = (0.0, 0.0, 1.0)

    @model_validator(mode="after")
    def _ordered(self) -> Self:
        if any(a >= b for a, b in zip(self.lo_mm, self.hi_mm, strict=True)):
            raise ValueError("lo_mm must be below hi_mm on every axis")
        if not any(self.normal):
            raise ValueError("the normal must not be zero")
        return self


class TargetSearch(Message):
    """Find the target named in the template's view in this unit's view: the two views' pinhole
    fits (learnt by the manager from the survey's moves) and the volume to sweep."""

    kind: Literal["target_search"] = "target_search"
    contract_id: Ident
    unit_id: Ident
    template: TargetTemplate
    named_fit: Projection
    own_fit: Projection
    volume: SearchVolume


class TargetFound(Message):
    """Where the unit found the target (px), how well the template matched there (normalised
    cross-correlation, the quality its measurements then carry) and how far the pixel lies from
    the named pixel's epipolar line (px). The unit takes it as its target from now on."""

    kind: Literal["target_found"] = "target_found"
    contract_id: Ident
    unit_id: Ident
    camera_id: Ident
    pixel: Vec2
    score: Unit
    line_px: NonNegFloat
