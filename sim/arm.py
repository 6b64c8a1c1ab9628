"""What the PyBullet cell needs to know of an arm: one small model per arm (sim.puma, sim.panda).

The rendered world (sim.world) drives any arm through this model: its URDF, the TCP link at
the peg tip, a home posture with the peg pointing down, joint limits and motor torques, the
controller's forward kinematics (what a real arm reports from its encoders), the tool's
dimensions, and a necessary reach check that the scenario runs before any process starts.
numpy only.
"""

from __future__ import annotations

from typing import Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike

from sim.panda import PandaSpec
from sim.puma import PumaSpec

ArmName = Literal["puma", "panda"]


class ArmModel(Protocol):
    """An arm of the rendered cell (metres, radians, newton metres)."""

    name: str
    n_joints: int
    """Movable joints, the first n of the URDF (the tool and TCP links are fixed to the last)."""
    tcp_link: str
    home_q: tuple[float, ...]
    """Every start pose is reached from here, the peg pointing straight down."""
    grounded_links: tuple[int, ...]
    """Links that stand on the table by construction: their contact with it is not counted."""
    tool_diameter: float
    peg_radius: float
    peg_length: float
    insert_speed_mm_s: float
    """The guarded descent's speed: the first contact's force grows with it and with the arm's
    effective mass at the tip."""

    @property
    def lower_rad(self) -> ArrayLike: ...

    @property
    def upper_rad(self) -> ArrayLike: ...

    @property
    def max_torque_nm(self) -> tuple[float, ...]: ...

    def forward_kinematics(self, q: np.ndarray) -> np.ndarray: ...

    def urdf_text(self) -> str: ...

    def reach_refusal(self, lo_mm: tuple[float, float, float],
                      hi_mm: tuple[float, float, float] | None = None) -> str: ...


def arm_model(name: ArmName) -> ArmModel:
    """The default model of a named arm."""
    if name == "puma":
        return PumaSpec()
    if name == "panda":
        return PandaSpec()
    raise ValueError(f"arm must be 'puma' or 'panda', got {name!r}")
