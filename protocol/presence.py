"""What a sensor unit says about itself when it joins or changes state."""

from __future__ import annotations

from enum import StrEnum
from typing import Literal

from protocol.base import Ident, Message, NonNegFloat, NonNegInt, PosInt, Unit


class UnitState(StrEnum):
    """Life cycle of a sensor unit as the Contract Net sees it."""

    IDLE = "idle"
    CONTRACTED = "contracted"
    FAILED = "failed"


class UnitDescription(Message):
    """A sensor unit's capabilities and state (published on change, also answerable on query)."""

    kind: Literal["unit_description"] = "unit_description"
    unit_id: Ident
    camera_id: Ident
    width: PosInt
    height: PosInt
    sees_tool: bool
    sees_target: bool
    noise_px: NonNegFloat | None
    quality: Unit
    state: UnitState
    contract_id: Ident | None = None
    rejected_messages: NonNegInt = 0
    """Messages and queries the unit refused as bad input since it started."""
