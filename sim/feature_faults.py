"""Faults a camera can show at the feature level (kinematic backend) or a sensor unit can show in
its measurements: the paper's three (same, constant, noisy) and the failures of real set-ups.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from protocol.faults import FaultKind, FaultLevel, FaultParams, default_focal_px, fault_params

Pair = tuple[np.ndarray | None, np.ndarray | None]


@dataclass
class FeatureFault:
    """A fault's kind and parameters (typed by the registry) plus what it remembers between
    frames; `level` is where it is applied (a world's features or a unit's measurements) and
    `size_px` the camera's image (the centre and focal length of a distortion)."""

    kind: str = "clear"
    params: Mapping[str, float] = field(default_factory=dict)
    level: FaultLevel = FaultLevel.FEATURES
    size_px: tuple[int, int] = (640, 480)
    frames: int = 0
    frozen: Pair | None = None
    settings: Any = field(init=False)

    def __post_init__(self) -> None:
        # FaultError (a ValueError) names what is wrong and what the kind takes.
        self.settings: FaultParams = fault_params(self.kind, self.params, self.level)
        self.kind = FaultKind(self.kind)


def apply_fault(
    fault: FeatureFault, tool: np.ndarray | None, target: np.ndarray | None, rng: np.random.Generator
) -> Pair | None:
    """The features a faulty camera reports instead; None means no frame at all."""
    k, p = fault.kind, fault.settings
    fault.frames += 1
    if k == "clear":
        return tool, target
    if k in ("dead", "dropped"):
        return None
    if k == "intermittent":
        return None if rng.random() < p.drop_probability else (tool, target)
    if k == "frozen":
        if fault.frozen is None:
            fault.frozen = (tool, target)
        return fault.frozen
    if k == "black":
        return None, None
    if k == "occlude_tool":
        return None, target
    if k == "occlude_target":
        return tool, None
    if k == "same":
        point = np.array([p.u_px, p.v_px])
        return point, point.copy()
    if k == "constant":
        return (
            np.array([p.tool_u_px, p.tool_v_px]),
            np.array([p.target_u_px, p.target_v_px]),
        )
    shift: np.ndarray
    if k in ("noisy", "blurred"):
        sd = p.sigma_px
        return _each(tool, target, lambda x: x + sd * rng.standard_normal(2))
    if k == "offset":
        shift = np.array([p.du_px, p.dv_px])
        return _each(tool, target, lambda x: x + shift)
    if k == "drift":
        shift = fault.frames * np.array([p.du_px_per_frame, p.dv_px_per_frame])
        return _each(tool, target, lambda x: x + shift)
    if k == "distorted":
        # The image's model (x_d = x_u (1 + k1 r^2), r over the focal length), on the points.
        w, h = fault.size_px
        c, f2 = np.array([(w - 1) / 2, (h - 1) / 2]), default_focal_px(w, h) ** 2
        return _each(tool, target, lambda x: c + (x - c) * (1 + p.k1 * float(np.sum((x - c) ** 2)) / f2))
    raise ValueError(f"unknown feature fault {k!r}")


def _each(tool: np.ndarray | None, target: np.ndarray | None, f) -> Pair:
    return (None if tool is None else f(tool)), (None if target is None else f(target))
