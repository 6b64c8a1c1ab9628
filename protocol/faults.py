"""Fault injection: image-level faults at the simulated camera, measurement-level at a unit."""

from __future__ import annotations

from enum import StrEnum
from typing import Literal

from pydantic import Field, field_validator

from protocol.base import Ident, Label, Message

MAX_FAULT_PARAMS = 16
"""Parameters one fault carries at most (a fault has a handful); more are refused."""


class FaultKind(StrEnum):
    """Camera defects of the paper (same, constant, noisy) and the failures of a real network."""

    SAME = "same"
    CONSTANT = "constant"
    NOISY = "noisy"
    DEAD = "dead"
    FROZEN = "frozen"
    INTERMITTENT = "intermittent"
    OFFSET = "offset"
    DRIFT = "drift"
    BLACK = "black"
    DROPPED = "dropped"
    BLURRED = "blurred"
    DISTORTED = "distorted"
    OCCLUDE_TOOL = "occlude_tool"
    OCCLUDE_TARGET = "occlude_target"
    CLEAR = "clear"


class _Fault(Message):
    """`fault` names the defect (`kind` is the message tag); params are finite numbers."""

    fault: FaultKind
    params: dict[Label, float] = Field(default_factory=dict, max_length=MAX_FAULT_PARAMS)

    @field_validator("params")
    @classmethod
    def _named_params(cls, params: dict[str, float]) -> dict[str, float]:
        if any(not name.strip() for name in params):
            raise ValueError("fault parameter names must not be empty")
        return params


class CameraFault(_Fault):
    """Applied by the simulator to a camera's images or features."""

    kind: Literal["camera_fault"] = "camera_fault"
    camera_id: Ident


class SensorFault(_Fault):
    """Applied by a sensor unit to its own measurements."""

    kind: Literal["sensor_fault"] = "sensor_fault"
    unit_id: Ident
