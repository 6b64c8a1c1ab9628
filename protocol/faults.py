"""The one fault registry: every fault kind, its typed parameters and where it applies, the fault
messages, and the confirmed answer to an injection.

A fault applies at one or more levels: the camera's image (the rendered world changes the
pictures), the camera's features (the kinematic world changes the reported points) or the sensor
unit (the unit changes its own measurements). Every world, every unit, the CLI and the scenario
loader take kinds and parameter names from here; parameter names carry their units.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from protocol.base import Ident, Label, Message, Reason

MAX_FAULT_PARAMS = 16
"""Parameters one fault carries at most (a fault has a handful); more are refused."""
MAX_PX = 10_000.0
"""Bound of any pixel coordinate or shift a fault takes (far beyond any camera)."""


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


class FaultLevel(StrEnum):
    """Where a fault is applied: a world at its camera (image or features), or a sensor unit."""

    IMAGE = "image"
    FEATURES = "features"
    UNIT = "unit"


# --- parameter models ---------------------------------------------------------------------------
class FaultParams(BaseModel):
    """A fault's parameters: each with its unit in its name, a range and a default."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class NoParams(FaultParams):
    """The fault takes no parameters."""


def _px(default: float, what: str) -> float:
    return Field(default, ge=-MAX_PX, le=MAX_PX, description=what)  # type: ignore[no-any-return]


class SameParams(FaultParams):
    u_px: float = _px(320.0, "column both tool and target are reported at")
    v_px: float = _px(240.0, "row both tool and target are reported at")


class ConstantParams(FaultParams):
    tool_u_px: float = _px(300.0, "column the tool is always reported at")
    tool_v_px: float = _px(240.0, "row the tool is always reported at")
    target_u_px: float = _px(340.0, "column the target is always reported at")
    target_v_px: float = _px(250.0, "row the target is always reported at")


class NoisyParams(FaultParams):
    sigma_px: float = Field(
        22.4, ge=0.0, le=500.0,
        description="standard deviation of the position noise per axis (images: the picture "
        "jitters by as much each frame)",
    )


class BlurredParams(FaultParams):
    sigma_px: float = Field(
        3.0, ge=0.0, le=50.0,
        description="blur standard deviation (features: the points' position noise)",
    )


class OffsetParams(FaultParams):
    du_px: float = _px(20.0, "shift to the right of every point")
    dv_px: float = _px(0.0, "shift down of every point")


class DriftParams(FaultParams):
    du_px_per_frame: float = Field(0.5, ge=-100.0, le=100.0, description="rightward drift per frame")
    dv_px_per_frame: float = Field(0.0, ge=-100.0, le=100.0, description="downward drift per frame")


class IntermittentParams(FaultParams):
    drop_probability: float = Field(0.5, ge=0.0, le=1.0, description="chance a frame is lost")


class DistortedParams(FaultParams):
    k1: float = Field(
        -0.3, ge=-1.0, le=1.0,
        description="radial coefficient on the radius over the focal length (half the image "
        "diagonal), about the image centre; < 0 barrel, > 0 pincushion",
    )


def default_focal_px(width: int, height: int) -> float:
    """The focal length a distortion assumes for a picture of unknown optics: half its diagonal."""
    return math.hypot(width, height) / 2


@dataclass(frozen=True)
class FaultSpec:
    """One fault kind: what it does, its parameter model and the levels it applies at."""

    kind: FaultKind
    params: type[FaultParams]
    levels: frozenset[FaultLevel]
    summary: str


_ALL = frozenset(FaultLevel)
_NOT_IMAGE = frozenset({FaultLevel.FEATURES, FaultLevel.UNIT})


FAULTS: Mapping[FaultKind, FaultSpec] = {
    s.kind: s
    for s in (
        FaultSpec(FaultKind.SAME, SameParams, _NOT_IMAGE, "tool and target reported at one point"),
        FaultSpec(FaultKind.CONSTANT, ConstantParams, _NOT_IMAGE, "the same points every frame"),
        FaultSpec(FaultKind.NOISY, NoisyParams, _ALL, "gaussian position noise"),
        FaultSpec(FaultKind.DEAD, NoParams, _NOT_IMAGE, "no frames, no answers"),
        FaultSpec(FaultKind.FROZEN, NoParams, _ALL, "the first frame seen, for ever"),
        FaultSpec(FaultKind.INTERMITTENT, IntermittentParams, _NOT_IMAGE, "frames lost at random"),
        FaultSpec(FaultKind.OFFSET, OffsetParams, _NOT_IMAGE, "every point shifted"),
        FaultSpec(FaultKind.DRIFT, DriftParams, _NOT_IMAGE, "a shift growing every frame"),
        FaultSpec(FaultKind.BLACK, NoParams, _ALL, "a black frame: nothing seen"),
        FaultSpec(FaultKind.DROPPED, NoParams, _ALL, "no frames"),
        FaultSpec(FaultKind.BLURRED, BlurredParams, _ALL, "gaussian blur"),
        FaultSpec(FaultKind.DISTORTED, DistortedParams, _ALL, "radial lens distortion"),
        FaultSpec(FaultKind.OCCLUDE_TOOL, NoParams, _ALL, "the tool hidden"),
        FaultSpec(FaultKind.OCCLUDE_TARGET, NoParams, _ALL, "the target hidden"),
        FaultSpec(FaultKind.CLEAR, NoParams, _ALL, "no fault"),
    )
}
assert set(FAULTS) == set(FaultKind), "every fault kind has its entry"


class FaultCode(StrEnum):
    """What the target did with a fault: applied, or why it refused it."""

    APPLIED = "applied"
    UNKNOWN_KIND = "unknown_kind"
    BAD_PARAMS = "bad_params"
    NOT_AT_LEVEL = "not_at_level"
    WRONG_TARGET = "wrong_target"


class FaultError(ValueError):
    """A fault that cannot be applied: the code decides, the text explains."""

    def __init__(self, code: FaultCode, reason: str) -> None:
        super().__init__(reason)
        self.code, self.reason = code, reason


def describe_params(kind: FaultKind | str) -> str:
    """The parameters a kind takes, with units (in the names), ranges and defaults."""
    spec = FAULTS[FaultKind(kind)]
    lines = []
    for name, info in spec.params.model_fields.items():
        lo = hi = None
        for m in info.metadata:
            lo = getattr(m, "ge", lo)
            hi = getattr(m, "le", hi)
        lines.append(f"{name} in [{lo:g}, {hi:g}], default {info.default:g}: {info.description}")
    return "; ".join(lines) if lines else "no parameters"


def fault_params(
    kind: FaultKind | str, params: Mapping[str, float], level: FaultLevel | None = None
) -> FaultParams:
    """The typed parameters of a fault (defaults filled in), checked against the registry and,
    with `level`, against where it is to be applied; FaultError says what is wrong."""
    try:
        spec = FAULTS[FaultKind(kind)]
    except ValueError:
        known = ", ".join(k.value for k in FaultKind)
        raise FaultError(FaultCode.UNKNOWN_KIND, f"no fault {kind!r}; known: {known}") from None
    if level is not None and level not in spec.levels:
        where = ", ".join(sorted(spec.levels))
        raise FaultError(
            FaultCode.NOT_AT_LEVEL, f"fault {spec.kind} does not apply at the {level} level (only {where})"
        )
    try:
        return spec.params(**dict(params))
    except ValidationError as e:
        bad = "; ".join(f"{'.'.join(map(str, x['loc'])) or '?'}: {x['msg']}" for x in e.errors())
        raise FaultError(
            FaultCode.BAD_PARAMS, f"fault {spec.kind}: {bad} (takes {describe_params(spec.kind)})"
        ) from None
    except TypeError as e:  # a non-string parameter name
        raise FaultError(FaultCode.BAD_PARAMS, f"fault {spec.kind}: {e}") from None


def effective(params: FaultParams) -> dict[str, float]:
    """Every parameter with the value in force (the defaults included), as a message carries them."""
    return {k: float(v) for k, v in params.model_dump().items()}


# --- messages -----------------------------------------------------------------------------------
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


class FaultAck(Message):
    """The target's answer to a fault asked on its fault key: applied (with every parameter in
    force) or refused (`code` says why, `reason` explains)."""

    kind: Literal["fault_ack"] = "fault_ack"
    target: Ident
    fault: FaultKind
    level: FaultLevel
    code: FaultCode
    params: dict[Label, float] = Field(default_factory=dict, max_length=MAX_FAULT_PARAMS)
    reason: Reason = ""

    @property
    def applied(self) -> bool:
        return self.code is FaultCode.APPLIED
