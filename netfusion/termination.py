"""Termination criteria of section 3 (iteration limit, d2, d3, combined) and a covariance criterion.

Criteria are evaluated on the history of per-iteration metrics (last axis = iteration), so the
servo asks about its last iteration and the Monte Carlo finds every run's first firing at once.
"""

from __future__ import annotations

import re

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from netfusion.errors import ConfigError


class Criterion(BaseModel):
    """Stop when any part fires: d2 (px), d3 (mm), or the filter's own estimate (mm)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
    d2_px: float | None = Field(None, gt=0, description="tool moved less than this in every image")
    d3_mm: float | None = Field(None, gt=0, description="last three moves each shorter than this")
    estimate_mm: float | None = Field(
        None, gt=0, description="estimated remaining distance and its 1-sigma both below this"
    )
    max_iterations: int = Field(200, ge=1, description="corrections after which the task ends unconverged")

    @property
    def name(self) -> str:
        parts = [f"{self.d2_px:g}px" if self.d2_px else "", f"{self.d3_mm:g}mm" if self.d3_mm else ""]
        parts.append(f"est{self.estimate_mm:g}mm" if self.estimate_mm else "")
        return "|".join(p for p in parts if p) or f"max{self.max_iterations}"


_PART = re.compile(r"^(est)?(\d+(?:\.\d+)?)(px|mm)$")


def parse_criterion(text: str, *, max_iterations: int | None = None) -> Criterion:
    """'2px', '5mm', '5px|5mm', 'est1mm' (the filter's estimate) -> Criterion (with the
    criterion's own iteration limit unless `max_iterations` is given)."""
    fields: dict[str, float] = {} if max_iterations is None else {"max_iterations": max_iterations}
    for part in text.replace(" ", "").split("|"):
        m = _PART.match(part)
        if not m:
            raise ConfigError(f"cannot read termination criterion {part!r}: use e.g. 2px, 5mm, est1mm")
        est, value, unit = m.groups()
        if est and unit != "mm":
            raise ConfigError(f"criterion {part!r}: the estimate criterion is in mm")
        key = "estimate_mm" if est else ("d2_px" if unit == "px" else "d3_mm")
        fields[key] = float(value)
    try:
        return Criterion(**fields)
    except ValidationError as e:
        problems = "; ".join(f"{'.'.join(map(str, err['loc']))}: {err['msg']}" for err in e.errors())
        raise ConfigError(f"termination criterion {text!r}: {problems}") from None


PAPER_CRITERIA = ("2px", "5px", "3mm", "5mm", "5px|5mm")


def fired(
    criterion: Criterion,
    *,
    image_motion_px: np.ndarray,
    move_mm: np.ndarray,
    estimate_mm: np.ndarray,
    sigma_mm: np.ndarray,
) -> np.ndarray:
    """Where the criterion fires, per iteration (..., K).

    image_motion_px: the largest image motion of the tool over the views in the last move (nan
    where the last move was a test move); move_mm: length of the last executed correction.
    """
    out = np.zeros(move_mm.shape, dtype=bool)
    if criterion.d2_px is not None:
        out |= image_motion_px < criterion.d2_px
    if criterion.d3_mm is not None:
        short = move_mm < criterion.d3_mm
        last3 = short.copy()
        last3[..., :2] = False
        last3[..., 2:] &= short[..., 1:-1] & short[..., :-2]
        out |= last3
    if criterion.estimate_mm is not None:
        out |= (estimate_mm < criterion.estimate_mm) & (sigma_mm < criterion.estimate_mm)
    return out
