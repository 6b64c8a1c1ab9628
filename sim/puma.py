"""Puma 560-class arm: standard DH table, URDF generated from it, and numpy forward kinematics.

Lengths are metres here (PyBullet's unit); the public world API converts to millimetres.
URDF link k is DH frame k-1 rotated by joint k, so every joint origin is the fixed part
Tz(d) Tx(a) Rx(alpha) of the previous DH row and the numpy product matches PyBullet exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from xml.sax.saxutils import quoteattr

import numpy as np

TOOL_RGBA = (0.9, 0.1, 0.1, 1.0)
"""The tool, a sphere: saturated red, for trackers. A sphere's image is centred on the projection
of its centre from every viewpoint, so all cameras track the same 3D point of the tool."""
PEG_RGBA = (0.78, 0.78, 0.8, 1.0)
"""The peg: unsaturated steel, so it does not bias the tool's colour centroid."""
ARM_RGBA = (0.55, 0.55, 0.6, 1.0)


@dataclass(frozen=True)
class PumaSpec:
    """Standard DH table (Corke & Armstrong-Helouvry 1994) plus tool and physical properties."""

    d: tuple[float, ...] = (0.67183, 0.0, 0.15005, 0.4318, 0.0, 0.0)
    a: tuple[float, ...] = (0.0, 0.4318, 0.0203, 0.0, 0.0, 0.0)
    alpha: tuple[float, ...] = (np.pi / 2, 0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, 0.0)
    lower_deg: tuple[float, ...] = (-160.0, -45.0, -225.0, -110.0, -100.0, -266.0)
    upper_deg: tuple[float, ...] = (160.0, 225.0, 45.0, 170.0, 100.0, 266.0)
    masses_kg: tuple[float, ...] = (10.0, 17.4, 4.8, 0.82, 0.34, 0.09)
    max_torque_nm: tuple[float, ...] = (500.0, 500.0, 300.0, 100.0, 100.0, 100.0)
    link_radius: float = 0.05
    flange_offset: float = 0.05625
    """Wrist centre to tool flange along the last axis (the DH table puts frame 6 at the wrist)."""
    tool_diameter: float = 0.035
    """Diameter of the red tool sphere the peg hangs from."""
    peg_radius: float = 0.006
    peg_length: float = 0.045
    tool_mass_kg: float = 0.2
    base_height: float = 0.02
    """Height of the fixed base plate; link 1's column starts above it."""

    home_q: tuple[float, ...] = (0.0, np.pi / 4, -np.pi, 0.0, -np.pi / 4, 0.0)
    """Elbow-up posture with the peg pointing down; every start pose is reached from here."""
    grounded_links: tuple[int, ...] = (-1, 0, 1)
    """The base plate and the column stand on the table by construction."""
    insert_speed_mm_s: float = 2.0
    """The guarded descent's speed: peaks of 17-21 N at a 20 N guard (README)."""

    name = "puma"
    n_joints = 6
    tcp_link = "tcp"

    def forward_kinematics(self, q: np.ndarray) -> np.ndarray:
        """The TCP pose (sim.arm.ArmModel); see the module's `forward_kinematics`."""
        return forward_kinematics(self, q)

    def urdf_text(self) -> str:
        return puma_urdf(self)

    def reach_refusal(self, lo_mm: tuple[float, float, float],
                      hi_mm: tuple[float, float, float] | None = None) -> str:
        return reach_refusal(lo_mm, hi_mm, self)

    def __post_init__(self) -> None:
        rows = (self.d, self.a, self.alpha, self.lower_deg, self.upper_deg, self.masses_kg,
                self.max_torque_nm)
        if any(len(r) != 6 for r in rows):
            raise ValueError("PumaSpec: every DH/limit/mass row needs exactly 6 entries")
        if any(lo >= hi for lo, hi in zip(self.lower_deg, self.upper_deg, strict=True)):
            raise ValueError("PumaSpec: each lower joint limit must be below its upper limit")
        if self.peg_radius <= 0 or self.peg_length <= 0 or self.tool_diameter <= 0:
            raise ValueError("PumaSpec: tool dimensions must be positive")

    @property
    def tool_length(self) -> float:
        """Distance from DH frame 6 to the tool centre point (peg tip)."""
        return self.flange_offset + self.tool_diameter + self.peg_length

    @property
    def lower_rad(self) -> np.ndarray:
        return np.radians(self.lower_deg)

    @property
    def upper_rad(self) -> np.ndarray:
        return np.radians(self.upper_deg)


TCP_LINK = "tcp"
N_JOINTS = 6


def dh_transform(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    """Standard DH link transform Rz(theta) Tz(d) Tx(a) Rx(alpha)."""
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array([
        [ct, -st * ca, st * sa, a * ct],
        [st, ct * ca, -ct * sa, a * st],
        [0.0, sa, ca, d],
        [0.0, 0.0, 0.0, 1.0],
    ])


def forward_kinematics(spec: PumaSpec, q: np.ndarray) -> np.ndarray:
    """4x4 pose of the tool centre point in the base frame (metres) for joint angles q (rad)."""
    q = np.asarray(q, dtype=float)
    if q.shape != (N_JOINTS,) or not np.all(np.isfinite(q)):
        raise ValueError(f"forward_kinematics needs 6 finite joint angles, got {q!r}")
    pose = np.eye(4)
    for i in range(N_JOINTS):
        pose = pose @ dh_transform(q[i], spec.d[i], spec.a[i], spec.alpha[i])
    tool = np.eye(4)
    tool[2, 3] = spec.tool_length
    return pose @ tool


def _fmt(values: tuple[float, ...] | np.ndarray) -> str:
    return " ".join(f"{v:.9g}" for v in values)


def _inertial(mass: float, centre: tuple[float, float, float], half: np.ndarray) -> str:
    # Solid-box inertia of the link's bounding box: plausible and always positive definite.
    sx, sy, sz = (2 * half) ** 2
    ixx, iyy, izz = mass / 12 * (sy + sz), mass / 12 * (sx + sz), mass / 12 * (sx + sy)
    return (f'<inertial><origin xyz="{_fmt(centre)}"/><mass value="{mass:.9g}"/>'
            f'<inertia ixx="{ixx:.9g}" iyy="{iyy:.9g}" izz="{izz:.9g}" ixy="0" ixz="0" iyz="0"/>'
            "</inertial>")


def _shape(geometry: str, xyz: tuple[float, float, float], rpy: tuple[float, float, float],
           material: str) -> str:
    origin = f'<origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>'
    return (f"<visual>{origin}<geometry>{geometry}</geometry>"
            f'<material name={quoteattr(material)}/></visual>'
            f"<collision>{origin}<geometry>{geometry}</geometry></collision>")


def _cylinder(radius: float, length: float) -> str:
    return f'<cylinder radius="{radius:.9g}" length="{length:.9g}"/>'


def _sphere(radius: float) -> str:
    return f'<sphere radius="{radius:.9g}"/>'


def _box(size: tuple[float, float, float]) -> str:
    return f'<box size="{_fmt(size)}"/>'


def _arm_link(spec: PumaSpec, i: int) -> tuple[str, float, tuple[float, float, float], np.ndarray]:
    """Geometry of link i+1: a column along its d and a beam along its a, and a hub at the joint."""
    r, d, a = spec.link_radius, spec.d[i], spec.a[i]
    parts = []
    start = spec.base_height + 0.005 if i == 0 else 0.0
    if abs(d - start) > 1e-9:
        z0, z1 = sorted((start, d))
        parts.append(_shape(_cylinder(r, z1 - z0), (0, 0, (z0 + z1) / 2), (0, 0, 0), "arm"))
    if a > 0:
        parts.append(_shape(_box((a, 1.6 * r, 1.6 * r)), (a / 2, 0, d), (0, 0, 0), "arm"))
    if not parts:
        parts.append(_shape(_cylinder(0.8 * r, 1.6 * r), (0, 0, 0), (0, 0, 0), "arm"))
    centre = (a / 2, 0.0, d / 2)
    half = np.array([max(a, 2 * r) / 2, r, max(abs(d), 2 * r) / 2])
    return "".join(parts), spec.masses_kg[i], centre, half


def puma_urdf(spec: PumaSpec | None = None) -> str:
    """URDF text of the arm: base plate, six revolute joints from the DH table, tool and TCP."""
    spec = spec or PumaSpec()
    materials = (f'<material name="arm"><color rgba="{_fmt(ARM_RGBA)}"/></material>'
                 f'<material name="tool"><color rgba="{_fmt(TOOL_RGBA)}"/></material>'
                 f'<material name="peg"><color rgba="{_fmt(PEG_RGBA)}"/></material>')
    h = spec.base_height
    links = [
        '<link name="base">'
        + _shape(_cylinder(2.5 * spec.link_radius, h), (0, 0, h / 2), (0, 0, 0), "arm")
        + _inertial(20.0, (0, 0, h / 2), np.array([0.1, 0.1, h / 2]))
        + "</link>"
    ]
    joints = []
    parent, origin_xyz, origin_rpy = "base", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    for i in range(N_JOINTS):
        name = f"link{i + 1}"
        geometry, mass, centre, half = _arm_link(spec, i)
        links.append(f'<link name="{name}">{geometry}{_inertial(mass, centre, half)}</link>')
        joints.append(
            f'<joint name="joint{i + 1}" type="revolute"><parent link="{parent}"/>'
            f'<child link="{name}"/><origin xyz="{_fmt(origin_xyz)}" rpy="{_fmt(origin_rpy)}"/>'
            f'<axis xyz="0 0 1"/><limit lower="{spec.lower_rad[i]:.9g}" '
            f'upper="{spec.upper_rad[i]:.9g}" effort="{spec.max_torque_nm[i]:.9g}" velocity="3"/>'
            "</joint>"
        )
        parent = name
        origin_xyz, origin_rpy = (spec.a[i], 0.0, spec.d[i]), (spec.alpha[i], 0.0, 0.0)
    # The tool link is DH frame 6: the last DH row's fixed part, then flange, sphere, and peg.
    f, c, pl = spec.flange_offset, spec.tool_diameter, spec.peg_length
    tool = (
        _shape(_cylinder(0.4 * spec.link_radius, f), (0, 0, f / 2), (0, 0, 0), "arm")
        + _shape(_sphere(c / 2), (0, 0, f + c / 2), (0, 0, 0), "tool")
        + _shape(_cylinder(spec.peg_radius, pl), (0, 0, f + c + pl / 2), (0, 0, 0), "peg")
    )
    tool_inertia = _inertial(spec.tool_mass_kg, (0, 0, f + c / 2), np.full(3, c / 2))
    links.append(f'<link name="tool">{tool}{tool_inertia}</link>')
    joints.append(f'<joint name="tool_mount" type="fixed"><parent link="{parent}"/>'
                  f'<child link="tool"/><origin xyz="{_fmt(origin_xyz)}" '
                  f'rpy="{_fmt(origin_rpy)}"/></joint>')
    links.append(f'<link name="{TCP_LINK}">'
                 f'{_inertial(1e-3, (0, 0, 0), np.full(3, 1e-3))}</link>')
    joints.append(f'<joint name="tcp_mount" type="fixed"><parent link="tool"/>'
                  f'<child link="{TCP_LINK}"/><origin xyz="0 0 {spec.tool_length:.9g}"/></joint>')
    return ('<?xml version="1.0"?><robot name="puma560">' + materials
            + "".join(links) + "".join(joints) + "</robot>")


def wrist_reach_m(spec: PumaSpec) -> tuple[float, float]:
    """Nearest and farthest shoulder-to-wrist distance (m) that the elbow's joint range allows.

    For the Puma's structure (wrist centre on joint 4's axis, shoulder offset d3 along joint 2's
    axis) the wrist centre w satisfies |w - (0, 0, d1)|^2 - d3^2 = D^2 with
    D^2 = a2^2 + a3^2 + d4^2 + 2 a2 (a3 cos q3 - d4 sin q3): only the elbow decides D.
    """
    a2, a3, d4 = spec.a[1], spec.a[2], spec.d[3]
    lo, hi = float(spec.lower_rad[2]), float(spec.upper_rad[2])
    # a3 cos q - d4 sin q = A cos(q + phi): its extremes lie where q + phi is a multiple of pi.
    phi = float(np.arctan2(d4, a3))
    candidates = [lo, hi] + [k * np.pi - phi for k in range(-4, 5) if lo <= k * np.pi - phi <= hi]
    q = np.asarray(candidates)
    d = np.sqrt(a2**2 + a3**2 + d4**2 + 2 * a2 * (a3 * np.cos(q) - d4 * np.sin(q)))
    return float(d.min()), float(d.max())


def reach_refusal(lo_mm: tuple[float, float, float], hi_mm: tuple[float, float, float] | None = None,
                  spec: PumaSpec | None = None) -> str:
    """Why the peg-down tool cannot reach some point of the box [lo_mm, hi_mm] ('' if no point is
    known to be out of reach; a point when hi_mm is None).

    A necessary condition only: the wrist centre (tool_length above the peg tip) must lie outside
    the shoulder's column of radius d3 and within the elbow's reach of the shoulder. Orientation
    limits and the sim's path from its home posture are not looked at.
    """
    spec = spec or PumaSpec()
    offset = spec.d[2]
    near_d, far_d = wrist_reach_m(spec)
    nearest, farthest, horizontal = wrist_box(lo_mm, hi_mm, spec.tool_length, spec.d[0])
    if horizontal < offset:
        return (f"too close to the arm's base axis: the wrist would be {horizontal / 1e-3:.0f} mm "
                f"from it, the shoulder's offset is {offset / 1e-3:.0f} mm")
    reach = np.sqrt(np.array([near_d, far_d]) ** 2 + offset**2) / 1e-3
    near = nearest / 1e-3
    if near < reach[0]:
        return (f"too close to the shoulder: the wrist would be {near:.0f} mm from it, "
                f"the arm reaches {reach[0]:.0f}..{reach[1]:.0f} mm")
    if farthest / 1e-3 > reach[1]:
        return (f"out of the arm's reach: the wrist would be {farthest / 1e-3:.0f} mm "
                f"from the shoulder, the arm reaches {reach[0]:.0f}..{reach[1]:.0f} mm")
    return ""


def wrist_box(lo_mm: tuple[float, float, float], hi_mm: tuple[float, float, float] | None,
              lift_m: float, shoulder_z_m: float) -> tuple[float, float, float]:
    """For peg-down tips in the box [lo_mm, hi_mm] (a point when hi_mm is None), the wrist
    lift_m above each: its nearest and farthest distance (m) from a shoulder on the base axis
    at shoulder_z_m, and its least distance from the base axis."""
    lo = np.asarray(lo_mm, dtype=float) * 1e-3
    hi = lo if hi_mm is None else np.asarray(hi_mm, dtype=float) * 1e-3
    lift = np.array([0.0, 0.0, lift_m])
    w_lo, w_hi = lo + lift, hi + lift
    shoulder = np.array([0.0, 0.0, shoulder_z_m])
    nearest = float(np.linalg.norm(np.clip(shoulder, w_lo, w_hi) - shoulder))
    corners = np.array([[x, y, z] for x in (w_lo[0], w_hi[0]) for y in (w_lo[1], w_hi[1])
                        for z in (w_lo[2], w_hi[2])]) - shoulder
    farthest = float(np.max(np.linalg.norm(corners, axis=1)))
    horizontal = float(np.linalg.norm(np.clip(np.zeros(2), w_lo[:2], w_hi[:2])))
    return nearest, farthest, horizontal
