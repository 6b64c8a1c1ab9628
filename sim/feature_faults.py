"""Faults a camera can show at the feature level (kinematic backend) or a sensor unit can show in
its measurements: the paper's three (same, constant, noisy) and the failures of real set-ups.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from protocol.faults import FaultKind

Pair = tuple[np.ndarray | None, np.ndarray | None]

FEATURE_FAULTS = frozenset(k.value for k in FaultKind)

PARAMS: dict[str, frozenset[str]] = {
    "same": frozenset({"u", "v"}),
    "constant": frozenset({"tool_u", "tool_v", "target_u", "target_v"}),
    "noisy": frozenset({"sigma_px"}),
    "blurred": frozenset({"sigma_px"}),
    "offset": frozenset({"du", "dv"}),
    "drift": frozenset({"du", "dv"}),
    "intermittent": frozenset({"drop_probability"}),
    "distorted": frozenset({"k1", "cu", "cv"}),
}
"""The parameters each fault takes (px, per frame for drift); the others take none."""


@dataclass
class FeatureFault:
    """A fault's kind and parameters plus what it remembers between frames."""

    kind: str = "clear"
    params: dict[str, float] = field(default_factory=dict)
    frames: int = 0
    frozen: Pair | None = None

    def __post_init__(self) -> None:
        if self.kind not in FEATURE_FAULTS:
            raise ValueError(f"unknown fault {self.kind!r}")
        unknown = set(self.params) - PARAMS.get(self.kind, frozenset())
        if unknown:
            takes = ", ".join(sorted(PARAMS.get(self.kind, ()))) or "no parameters"
            raise ValueError(f"fault {self.kind} takes {takes}, not {', '.join(sorted(unknown))}")

    def p(self, name: str, default: float) -> float:
        return float(self.params.get(name, default))


def apply_fault(
    fault: FeatureFault, tool: np.ndarray | None, target: np.ndarray | None, rng: np.random.Generator
) -> Pair | None:
    """The features a faulty camera reports instead; None means no frame at all."""
    k = fault.kind
    fault.frames += 1
    if k == "clear":
        return tool, target
    if k in ("dead", "dropped"):
        return None
    if k == "intermittent":
        return None if rng.random() < fault.p("drop_probability", 0.5) else (tool, target)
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
        point = np.array([fault.p("u", 320.0), fault.p("v", 240.0)])
        return point, point.copy()
    if k == "constant":
        return (
            np.array([fault.p("tool_u", 300.0), fault.p("tool_v", 240.0)]),
            np.array([fault.p("target_u", 340.0), fault.p("target_v", 250.0)]),
        )
    shift: np.ndarray
    if k in ("noisy", "blurred"):
        sd = fault.p("sigma_px", 22.4 if k == "noisy" else 3.0)
        return _each(tool, target, lambda x: x + sd * rng.standard_normal(2))
    if k == "offset":
        shift = np.array([fault.p("du", 20.0), fault.p("dv", 0.0)])
        return _each(tool, target, lambda x: x + shift)
    if k == "drift":
        shift = fault.frames * np.array([fault.p("du", 0.5), fault.p("dv", 0.0)])
        return _each(tool, target, lambda x: x + shift)
    if k == "distorted":
        k1, c = fault.p("k1", 2e-7), np.array([fault.p("cu", 320.0), fault.p("cv", 240.0)])
        return _each(tool, target, lambda x: c + (x - c) * (1 + k1 * float(np.sum((x - c) ** 2))))
    raise ValueError(f"unknown feature fault {k!r}")


def _each(tool: np.ndarray | None, target: np.ndarray | None, f) -> Pair:
    return (None if tool is None else f(tool)), (None if target is None else f(target))
