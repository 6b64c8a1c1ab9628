"""The robot's safety envelope: every command is checked here, whoever sends it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SafetyEnvelope:
    """Maximum step, a workspace box for the TCP and a command-rate limit (mm, Hz)."""

    max_step_mm: float
    workspace_min_mm: tuple[float, float, float]
    workspace_max_mm: tuple[float, float, float]
    max_rate_hz: float = 50.0

    def refusal(self, tcp_mm: np.ndarray, displacement_mm: object, *, since_last_s: float) -> str:
        """Why the move must not be executed ('' if it may)."""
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
        if np.any(goal < self.workspace_min_mm) or np.any(goal > self.workspace_max_mm):
            return f"refused: goal {np.round(goal, 1).tolist()} mm is outside the workspace box"
        if since_last_s < 1.0 / self.max_rate_hz:
            return f"refused: commands faster than {self.max_rate_hz:g} per second"
        return ""
