"""Franka Panda arm: the manufacturer's DH table, the URDF that pybullet_data ships (fingers
closed on a tool shank, a red tool sphere and a peg added), and numpy forward kinematics.

Lengths are metres (PyBullet's unit). The shipped URDF chains its joints exactly as Franka's
modified (Craig) DH table does, so the numpy product here is the controller's model of the
same arm: what a real Panda reports as its flange pose (its `O_T_EE`), computed from the
measured joint angles. numpy only; the URDF file is read where the world loads it.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

import numpy as np

from sim.puma import PEG_RGBA, TOOL_RGBA, wrist_box

N_JOINTS = 7
TCP_LINK = "tcp"
TOOL_HAND_M = 0.13
"""Tool sphere's centre below the hand frame: just past the closed fingertips (the hand frame
is 0.107 m beyond link 7, the fingertips reach about 0.112 m below it)."""


@dataclass(frozen=True)
class PandaSpec:
    """Franka's published kinematics and limits, plus the tool (m, rad, N m)."""

    # Modified DH (Craig): frame i = frame i-1 . Rx(alpha) Tx(a) Rz(q) Tz(d).
    a: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088)
    d: tuple[float, ...] = (0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0)
    alpha: tuple[float, ...] = (0.0, -np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2,
                                np.pi / 2)
    flange_m: float = 0.107
    hand_yaw_rad: float = -np.pi / 4
    """The hand is mounted on the flange turned by this much about its axis."""
    lower_rad: tuple[float, ...] = (-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973)
    upper_rad: tuple[float, ...] = (2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973)
    """Franka's datasheet joint limits, inside the shipped URDF's (the mechanical ones)."""
    max_torque_nm: tuple[float, ...] = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
    home_q: tuple[float, ...] = (0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4)
    """Franka's 'ready' posture: the hand points straight down in front of the base."""
    tool_diameter: float = 0.035
    peg_radius: float = 0.006
    peg_length: float = 0.045
    shank_radius: float = 0.006
    """The shank the closed fingers hold: the fingers stand this far off the hand's axis."""
    grounded_links: tuple[int, ...] = (-1, 0)
    """The base and link 1 stand on the table by construction."""
    insert_speed_mm_s: float = 1.0
    """The guarded descent's speed. At the Puma's 2 mm/s the peg met the hole's floor with up
    to 30.1 N at a 20 N guard (mean 24.1 over 16 experiment runs); replaying the same runs'
    moves at 1 mm/s: at most 21.8 N (mean 18.2)."""

    def __post_init__(self) -> None:
        rows = (self.a, self.d, self.alpha, self.lower_rad, self.upper_rad, self.max_torque_nm,
                self.home_q)
        if any(len(r) != N_JOINTS for r in rows):
            raise ValueError("PandaSpec: every DH/limit/torque row needs exactly 7 entries")
        if any(lo >= hi for lo, hi in zip(self.lower_rad, self.upper_rad, strict=True)):
            raise ValueError("PandaSpec: each lower joint limit must be below its upper limit")
        if min(self.peg_radius, self.peg_length, self.tool_diameter, self.shank_radius) <= 0:
            raise ValueError("PandaSpec: tool dimensions must be positive")

    name = "panda"
    n_joints = N_JOINTS
    tcp_link = TCP_LINK

    @property
    def tcp_below_hand_m(self) -> float:
        """Hand frame to the tool centre point (peg tip) along the hand's axis."""
        return TOOL_HAND_M + self.tool_diameter / 2 + self.peg_length

    @property
    def tool_length(self) -> float:
        """Flange to the tool centre point (the wrist's standoff for reach checks)."""
        return self.flange_m + self.tcp_below_hand_m

    def forward_kinematics(self, q: np.ndarray) -> np.ndarray:
        """4x4 pose of the tool centre point in the base frame (m) for joint angles q (rad)."""
        return forward_kinematics(self, q)

    def urdf_text(self) -> str:
        """The shipped URDF with the tool on the hand, read from pybullet_data."""
        import pybullet_data  # the data package alone: no simulator

        folder = os.path.join(pybullet_data.getDataPath(), "franka_panda")
        with open(os.path.join(folder, "panda.urdf"), encoding="utf-8") as f:
            return panda_urdf(f.read(), folder, self)

    def reach_refusal(self, lo_mm: tuple[float, float, float],
                      hi_mm: tuple[float, float, float] | None = None) -> str:
        """The Panda's necessary reach check of a box of peg-tip positions (mm)."""
        return reach_refusal(lo_mm, hi_mm, self)


def mdh_transform(alpha: float, a: float, theta: float, d: float) -> np.ndarray:
    """Modified DH link transform Rx(alpha) Tx(a) Rz(theta) Tz(d)."""
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array([
        [ct, -st, 0.0, a],
        [st * ca, ct * ca, -sa, -d * sa],
        [st * sa, ct * sa, ca, d * ca],
        [0.0, 0.0, 0.0, 1.0],
    ])


def forward_kinematics(spec: PandaSpec, q: np.ndarray) -> np.ndarray:
    """4x4 pose of the tool centre point (peg tip) in the base frame (m): the DH chain, the
    flange, the hand's turn, then the tool along the hand's axis."""
    q = np.asarray(q, dtype=float)
    if q.shape != (N_JOINTS,) or not np.all(np.isfinite(q)):
        raise ValueError(f"forward_kinematics needs 7 finite joint angles, got {q!r}")
    pose = np.eye(4)
    for i in range(N_JOINTS):
        pose = pose @ mdh_transform(spec.alpha[i], spec.a[i], q[i], spec.d[i])
    c, s = np.cos(spec.hand_yaw_rad), np.sin(spec.hand_yaw_rad)
    tool = np.array([[c, -s, 0.0, 0.0], [s, c, 0.0, 0.0],
                     [0.0, 0.0, 1.0, spec.flange_m + spec.tcp_below_hand_m], [0.0, 0.0, 0.0, 1.0]])
    return pose @ tool


def _fmt(values: tuple[float, ...]) -> str:
    return " ".join(f"{v:.9g}" for v in values)


def _visual_collision(geometry: str, z: float, material: str) -> str:
    origin = f'<origin xyz="0 0 {z:.9g}"/>'
    return (f'<visual>{origin}<geometry>{geometry}</geometry><material name="{material}"/>'
            f'</visual><collision>{origin}<geometry>{geometry}</geometry></collision>')


def panda_urdf(shipped: str, folder: str, spec: PandaSpec | None = None) -> str:
    """The shipped Panda URDF made the cell's arm: meshes found from `folder` (the text is
    loaded from elsewhere), the fingers fixed, closed on a shank, and a tool link (shank, red
    sphere, peg) and a TCP link at the peg tip fixed to the hand."""
    spec = spec or PandaSpec()
    text = shipped.replace("package://", folder.rstrip("/\\") + "/")
    # Fingers fixed, holding the shank: a prismatic finger at its origin closes on the axis.
    for name, side in (("panda_finger_joint1", 1.0), ("panda_finger_joint2", -1.0)):
        pattern = re.compile(rf'(<joint name="{name}") type="prismatic">(.*?)</joint>', re.S)
        body = f'<parent link="panda_hand"/><child link="panda_{"left" if side > 0 else "right"}finger"/>'
        xyz = f"0 {side * spec.shank_radius:.9g} 0.0584"
        fixed = f' type="fixed">{body}<origin rpy="0 0 0" xyz="{xyz}"/></joint>'
        text, n = pattern.subn(lambda m, tail=fixed: m.group(1) + tail, text)
        if n != 1:
            raise ValueError(f"the shipped Panda URDF has no prismatic joint {name}")
    c, pl = spec.tool_diameter, spec.peg_length
    shank_top = 0.06
    tool = (
        _visual_collision(f'<cylinder radius="{spec.shank_radius:.9g}" '
                          f'length="{TOOL_HAND_M - shank_top:.9g}"/>',
                          (shank_top + TOOL_HAND_M) / 2, "nf_peg")
        + _visual_collision(f'<sphere radius="{c / 2:.9g}"/>', TOOL_HAND_M, "nf_tool")
        + _visual_collision(f'<cylinder radius="{spec.peg_radius:.9g}" length="{pl:.9g}"/>',
                            TOOL_HAND_M + c / 2 + pl / 2, "nf_peg")
    )
    inertia = ('<inertial><origin xyz="0 0 {z:.9g}"/><mass value="{m:.9g}"/><inertia ixx="{i:.9g}" '
               'iyy="{i:.9g}" izz="{i:.9g}" ixy="0" ixz="0" iyz="0"/></inertial>')
    added = (
        f'<material name="nf_tool"><color rgba="{_fmt(TOOL_RGBA)}"/></material>'
        f'<material name="nf_peg"><color rgba="{_fmt(PEG_RGBA)}"/></material>'
        f'<link name="nf_tool">{tool}{inertia.format(z=TOOL_HAND_M, m=0.2, i=2e-5)}</link>'
        '<joint name="nf_tool_mount" type="fixed"><parent link="panda_hand"/>'
        '<child link="nf_tool"/><origin xyz="0 0 0"/></joint>'
        f'<link name="{TCP_LINK}">{inertia.format(z=0.0, m=1e-3, i=1e-9)}</link>'
        f'<joint name="nf_tcp_mount" type="fixed"><parent link="panda_hand"/>'
        f'<child link="{TCP_LINK}"/><origin xyz="0 0 {spec.tcp_below_hand_m:.9g}"/></joint>'
    )
    if "</robot>" not in text:
        raise ValueError("the shipped Panda URDF has no </robot>")
    return text.replace("</robot>", added + "</robot>")


SHOULDER_M = 0.333
REACH_M = 0.855
"""Franka's stated reach of the flange from the shoulder (joint 2's axis)."""
BASE_CLEARANCE_M = 0.12
"""Nearest the flange may come to the base axis with the hand pointing down (link 1's body)."""


def reach_refusal(lo_mm: tuple[float, float, float], hi_mm: tuple[float, float, float] | None = None,
                  spec: PandaSpec | None = None) -> str:
    """Why the peg-down tool cannot reach some point of the box [lo_mm, hi_mm] ('' if no point
    is known to be out of reach; a point when hi_mm is None). A necessary condition only: the
    flange (tool_length above the peg tip) within REACH_M of the shoulder and clear of the base."""
    spec = spec or PandaSpec()
    _, farthest, horizontal = wrist_box(lo_mm, hi_mm, spec.tool_length, SHOULDER_M)
    if horizontal < BASE_CLEARANCE_M:
        return (f"too close to the arm's base axis: the flange would be {horizontal / 1e-3:.0f} mm "
                f"from it, the Panda needs {BASE_CLEARANCE_M / 1e-3:.0f} mm")
    if farthest > REACH_M:
        return (f"out of the Panda's reach: the flange would be {farthest / 1e-3:.0f} mm from the "
                f"shoulder, it reaches {REACH_M / 1e-3:.0f} mm")
    return ""
