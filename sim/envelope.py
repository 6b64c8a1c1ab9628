"""The robot's safety envelope: every command is checked here, whoever sends it."""

from __future__ import annotations

from dataclasses import dataclass
from numbers import Real

import numpy as np
from numpy.typing import ArrayLike

from protocol.robot import InsertCode, MoveRefusal
from sim.contract import InsertAnswer, MoveAnswer, t3


@dataclass(frozen=True)
class SafetyEnvelope:
    """Maximum step, a workspace box for the TCP and a command-rate limit (mm, Hz)."""

    max_step_mm: float
    workspace_min_mm: tuple[float, float, float]
    workspace_max_mm: tuple[float, float, float]
    max_rate_hz: float = 50.0

    def __post_init__(self) -> None:
        for name in ("max_step_mm", "max_rate_hz"):
            value = getattr(self, name)
            if not (isinstance(value, Real) and np.isfinite(value) and value > 0):
                raise ValueError(f"SafetyEnvelope: {name} must be a positive finite number, "
                                 f"got {value!r}")
        for name in ("workspace_min_mm", "workspace_max_mm"):
            if not _finite3(getattr(self, name)):
                raise ValueError(f"SafetyEnvelope: {name} must be 3 finite numbers, "
                                 f"got {getattr(self, name)!r}")
        if np.any(np.asarray(self.workspace_min_mm) >= np.asarray(self.workspace_max_mm)):
            raise ValueError("SafetyEnvelope: workspace_min_mm must be below workspace_max_mm "
                             "on every axis")

    def contains(self, tcp_mm: ArrayLike) -> bool:
        """Whether a TCP position lies inside the workspace box (its faces included)."""
        tcp = np.asarray(tcp_mm, dtype=float)
        return bool(np.all(tcp >= self.workspace_min_mm) and np.all(tcp <= self.workspace_max_mm))

    def step_refusal(self, tcp_mm: ArrayLike, displacement_mm: object) -> str:
        """Why the step from tcp_mm must not be taken ('' if it may): a finite 3-vector no
        longer than max_step_mm, ending inside the workspace box. Timing is not looked at."""
        try:
            d = np.asarray(displacement_mm, dtype=float)
        except (TypeError, ValueError):
            return "refused: displacement is not numeric"
        if d.shape != (3,) or not np.all(np.isfinite(d)):
            return "refused: displacement must be a finite 3-vector"
        length = float(np.linalg.norm(d))
        if length > self.max_step_mm:
            return f"refused: step of {length:.1f} mm exceeds the limit of {self.max_step_mm:.1f} mm"
        goal = np.asarray(tcp_mm, dtype=float) + d
        if not self.contains(goal):
            return f"refused: goal {np.round(goal, 1).tolist()} mm is outside the workspace box"
        return ""

    def insert_refusal(self, tcp_mm: ArrayLike, depth_mm: float, max_force_n: float) -> str:
        """Why a guarded descent by depth_mm from tcp_mm must not start ('' if it may)."""
        if not (np.isfinite(depth_mm) and np.isfinite(max_force_n) and depth_mm > 0
                and max_force_n > 0):
            return "refused: depth and force must be positive"
        if not self.contains(np.asarray(tcp_mm, dtype=float) - (0.0, 0.0, depth_mm)):
            return "refused: insertion would leave the workspace box"
        return ""

    def rate_refusal(self, *, since_last_s: float) -> str:
        """Why a command this soon after the last executed one must not run ('' if it may)."""
        if since_last_s < 1.0 / self.max_rate_hz:
            return f"refused: commands faster than {self.max_rate_hz:g} per second"
        return ""

    def refusal(self, tcp_mm: ArrayLike, displacement_mm: object, *, since_last_s: float) -> str:
        """Why the move must not be executed ('' if it may). The rate comes first, as in the
        PyBullet backend (whose world checks the step), so both backends name the same limit."""
        return self.rate_refusal(since_last_s=since_last_s) or self.step_refusal(tcp_mm, displacement_mm)


def rate_refused(envelope: SafetyEnvelope, tcp_mm: ArrayLike, since_last_s: float) -> MoveAnswer | None:
    """The refusal of a move that comes too soon after the last one, with how long to wait."""
    reason = envelope.rate_refusal(since_last_s=since_last_s)
    if not reason:
        return None
    wait = max(1.0 / envelope.max_rate_hz - since_last_s, 0.0)
    return MoveAnswer(False, reason, (0.0, 0.0, 0.0), t3(tcp_mm), MoveRefusal.RATE, wait)


def limits_refused(reason: str, tcp_mm: ArrayLike) -> MoveAnswer:
    """The refusal of a move that breaks the step or the box: it did nothing."""
    return MoveAnswer(False, reason, (0.0, 0.0, 0.0), t3(tcp_mm), MoveRefusal.LIMITS)


def stopped_refused(why: str, tcp_mm: ArrayLike) -> MoveAnswer:
    """The refusal of a move by a stopped robot: it did nothing."""
    return MoveAnswer(False, f"refused: the robot is stopped ({why}); reset it", (0.0, 0.0, 0.0),
                      t3(tcp_mm), MoveRefusal.STOPPED)


def stopped_insert(why: str, tcp_mm: ArrayLike, lateral_mm: float) -> InsertAnswer:
    """The refusal of an insertion by a stopped robot: nothing moved."""
    return InsertAnswer(InsertCode.REFUSED, f"refused: the robot is stopped ({why}); reset it",
                        0.0, t3(tcp_mm), lateral_mm)


def _finite3(value: object) -> bool:
    """Whether value reads as 3 finite numbers."""
    try:
        v = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return False
    return v.shape == (3,) and bool(np.all(np.isfinite(v)))
