"""Random camera rigs: N views drawn per run from stated ranges, each checked to see the scene.

A scenario asks for them with `random_views` (or `netfusion experiment --views random:N`).
Every view looks at the scene from a shell around it: distance, elevation and azimuth drawn
uniformly, its aim jittered about the middle of the tool's start and the goal. Its field of
view, resolution, barrel distortion (k1), blur and sensor noise are drawn from ranges too.
A drawn view is kept only if the target, the goal and a box around the tool's start (where the
test moves go) project inside its image with a margin, at a usable image scale, and (in the
rendered world) the arm's own wrist leaves enough of the tool's ball in view at the start and at
the goal; otherwise it is drawn again, a bounded number of times.

The draw is a pure function of (scenario, seed, run index); the drawn cameras are written into
the run's scenario, so a run can be repeated from its folder alone.
"""

from __future__ import annotations

from collections import Counter
from typing import TYPE_CHECKING

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from netfusion.cameras import PinholeCamera
from netfusion.errors import ConfigError

if TYPE_CHECKING:
    from sim.scenario import CameraSpec, Scenario

Range = tuple[float, float]
RIG_STREAM = 0
"""Spawn key of the rig's random stream below a run's (the run's start and target use the run's
own stream, so asking for random views leaves them as they were)."""
NEAR_MM = 100.0
"""The renderer's near plane: a checked point must lie farther ahead than this."""
MAX_VIEWS = 16


class RandomViews(BaseModel):
    """Views drawn per run, and the ranges they are drawn from (each uniform, both ends included).

    The camera fields take the names of the scenario's camera fields they fill. Sensor noise is
    `pixel_noise` (grey levels, rendered world) and `noise_px` (tracking noise, kinematic world);
    both are drawn, each world reads its own. The focal length written for the kinematic world
    (`focal_mm` at the camera's `px_per_mm`) matches the drawn field of view.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    count: int = Field(ge=2, le=MAX_VIEWS, description="views drawn per run, named cam0, cam1, ...")
    distance_mm: Range = Field((1300.0, 2000.0), description="eye to aim point")
    elevation_deg: Range = Field((10.0, 70.0), description="above the horizontal: low to steep")
    azimuth_deg: Range = Field(
        (-100.0, 100.0), description="about z from +x; the default keeps off the arm's base side"
    )
    aim_jitter_mm: float = Field(40.0, ge=0, description="aim point uniform in +-this per axis")
    fov_deg: Range = Field((24.0, 45.0), description="vertical field of view")
    resolutions: tuple[tuple[int, int], ...] = Field(
        ((480, 360), (640, 480), (800, 600)), min_length=1, description="(width, height) choices"
    )
    k1: Range = Field((-0.25, 0.0), description="radial distortion; below 0 is barrel")
    blur_px: Range = (0.0, 1.5)
    pixel_noise: Range = (0.0, 5.0)
    noise_px: Range = (1.5, 3.0)
    margin_px: float = Field(32.0, ge=0, description="checked points stay this far inside")
    working_box_mm: float = Field(
        60.0, ge=0, description="half side of the box around the tool's start that must be seen"
    )
    min_px_per_mm: float = Field(0.35, ge=0, description="least image scale at the aim point")
    max_tries: int = Field(200, ge=1, le=100_000, description="draws per view before giving up")
    tool_radius_mm: float = Field(
        17.5, gt=0, description="radius of the rendered tool's ball, the point the units track"
    )
    tool_cover_mm: tuple[tuple[float, float, float], ...] = Field(
        ((20.0, 17.5, 73.75), (40.0, 33.75, 113.75)),
        description="the rendered arm's parts on the tool's axis above the ball, which hide it "
        "from steep views: (radius, bottom, top) of each cylinder, above the ball's centre (the "
        "Puma's flange and wrist hub; the peg points down in every pose of the task)",
    )
    min_tool_visible: float = Field(
        0.5, ge=0, le=1, description="least share of the ball's image the arm must leave in view "
        "(rendered world): where the wrist hides more, the units neither find the tool from its "
        "motion nor track it without bias"
    )

    @model_validator(mode="after")
    def _ranges(self) -> RandomViews:
        from sim.scenario import FOV_MAX_DEG, FOV_MIN_DEG

        limits = {
            "distance_mm": (NEAR_MM * 2, 20_000.0),
            "elevation_deg": (-85.0, 85.0),  # the up vector (z) must not be the view direction
            "azimuth_deg": (-360.0, 360.0),
            "fov_deg": (FOV_MIN_DEG, FOV_MAX_DEG),
            "k1": (-1.0, 1.0),
            "blur_px": (0.0, 50.0),
            "pixel_noise": (0.0, 100.0),
            "noise_px": (0.0, 100.0),
        }
        for name, (least, most) in limits.items():
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"{name}: [{lo:g}, {hi:g}] is empty (low above high)")
            if lo < least or hi > most:
                raise ValueError(f"{name}: [{lo:g}, {hi:g}] leaves {least:g}..{most:g}")
        a, b = self.azimuth_deg
        if b - a > 360.0:
            raise ValueError(f"azimuth_deg: [{a:g}, {b:g}] spans more than a full turn")
        for w, h in self.resolutions:
            if not (16 <= w <= 8192 and 16 <= h <= 8192):
                raise ValueError(f"resolutions: {w}x{h} leaves 16..8192 pixels per side")
        return self

    def ids(self) -> list[str]:
        return [f"cam{i}" for i in range(self.count)]


def tool_point_offset_mm(s: Scenario) -> np.ndarray:
    """Where the tracked tool point sits from the robot's tool centre point. The servo's goal
    offset takes the tracked tool point above the tracked target; the sim's goal (of its tool
    centre point) is the target plus the goal offset in the kinematic world, and the hole plus
    the hover height in the rendered world (as `sim.scenario` checks it)."""
    offset = np.asarray(s.servo.goal_offset_mm, dtype=float)
    if s.backend == "pybullet":
        return offset - np.array([0.0, 0.0, s.render.hover_mm])
    return np.zeros(3)


def checked_points(s: Scenario) -> np.ndarray:
    """The points every view must see (N x 3 mm): the target and the goal of the tracked tool
    point (each a box where the rendered world jitters them), and the corners of the working
    box around the tracked tool point at the start."""
    rv = s.random_views
    h = 0.0 if rv is None else rv.working_box_mm
    jitter = s.backend == "pybullet" and s.render.randomise
    start_j = s.render.start_jitter_mm if jitter else 0.0
    target_j = np.array([s.render.target_jitter_mm] * 2 + [0.0]) if jitter else np.zeros(3)
    target = np.asarray(s.target.position_mm, dtype=float)
    goal = target + np.asarray(s.servo.goal_offset_mm, dtype=float)
    tool = np.asarray(s.robot.start_mm, dtype=float) + tool_point_offset_mm(s)
    return np.vstack([_corners(target, target_j), _corners(goal, target_j),
                      _corners(tool, np.full(3, h + start_j))])


def _corners(centre: np.ndarray, half: np.ndarray) -> np.ndarray:
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    return np.unique(centre + signs * half, axis=0)


def aim_centre(s: Scenario) -> np.ndarray:
    """The middle of the tracked tool point's start and its goal: the centre of the shell."""
    target = np.asarray(s.target.position_mm, dtype=float)
    goal = target + np.asarray(s.servo.goal_offset_mm, dtype=float)
    tool = np.asarray(s.robot.start_mm, dtype=float) + tool_point_offset_mm(s)
    return (tool + goal) / 2


def focal_px(height: int, fov_deg: float) -> float:
    return height / 2 / float(np.tan(np.radians(fov_deg) / 2))


def view_miss(cam: CameraSpec, points_mm: np.ndarray, margin_px: float, min_px_per_mm: float) -> str:
    """Why a camera does not see the checked points well enough ('' when it does): a pose with
    no view, a point behind or too near, a point outside the image less its margin, distortion
    that folds before the image corner, or too small an image scale at the aim point."""
    from sim.scenario import view_refusal

    why = view_refusal(cam.eye_mm, cam.look_at_mm, cam.up)
    if why:
        return why
    f = cam.focal_mm * cam.px_per_mm
    pin = PinholeCamera.looking_at(
        np.asarray(cam.eye_mm), np.asarray(cam.look_at_mm), cam.up, focal_mm=cam.focal_mm,
        px_per_mm=cam.px_per_mm, principal_px=(cam.width / 2, cam.height / 2), k1=cam.k1, k2=cam.k2,
    )
    depth = (points_mm @ pin.R.T + pin.t)[:, 2]
    if np.any(depth <= NEAR_MM):
        return f"a checked point lies less than {NEAR_MM:g} mm ahead of the camera"
    r2 = ((cam.width / 2) ** 2 + (cam.height / 2) ** 2) / f**2
    if 1 + 3 * cam.k1 * r2 + 5 * cam.k2 * r2**2 <= 0:  # d/dr of r (1 + k1 r^2 + k2 r^4)
        return "the distortion folds the image before its corner"
    uv = pin.project(points_mm)
    m = margin_px
    if np.any(uv[:, 0] < m) or np.any(uv[:, 0] > cam.width - m) or np.any(uv[:, 1] < m) \
            or np.any(uv[:, 1] > cam.height - m):
        return f"the target, the goal or the tool's start box leaves the image (margin {m:g} px)"
    scale = f / float(np.linalg.norm(np.subtract(cam.look_at_mm, cam.eye_mm)))
    if scale < min_px_per_mm:
        return f"the image scale at the aim point is below {min_px_per_mm:g} px/mm"
    return ""


_DISC = np.stack(np.meshgrid(np.linspace(-1, 1, 25), np.linspace(-1, 1, 25)), axis=-1).reshape(-1, 2)
_DISC = _DISC[np.sum(_DISC**2, axis=1) <= 1.0]
"""Sample points of the ball's image (a unit disc), where its visible share is counted."""


def tool_visible(eye_mm: np.ndarray, ball_mm: np.ndarray, radius_mm: float,
                 cover_mm: tuple[tuple[float, float, float], ...]) -> float:
    """Share of the ball's image (seen from `eye_mm`) that no cylinder of the cover hides: the
    sight line from each point of the ball's near side to the eye (parallel, the ball being
    small against its distance) against each cylinder on the ball's vertical axis."""
    w = np.asarray(eye_mm, dtype=float) - np.asarray(ball_mm, dtype=float)
    w /= np.linalg.norm(w)
    u = np.cross(w, (0.0, 0.0, 1.0))
    u = u / np.linalg.norm(u) if np.linalg.norm(u) > 1e-9 else np.array([1.0, 0.0, 0.0])
    v = np.cross(w, u)
    a, b = _DISC[:, 0:1], _DISC[:, 1:2]
    p = radius_mm * (a * u + b * v + np.sqrt(np.clip(1.0 - a**2 - b**2, 0.0, None)) * w)
    hidden = np.zeros(len(p), dtype=bool)
    for r, bottom, top in cover_mm:
        if w[2] > 1e-12:  # the bottom face, from below
            t = (bottom - p[:, 2]) / w[2]
            xy = p[:, :2] + t[:, None] * w[:2]
            hidden |= (t > 0) & (np.sum(xy**2, axis=1) < r**2)
        qa = w[0] ** 2 + w[1] ** 2  # the side: |p_xy + t w_xy| = r
        if qa > 1e-12:
            qb = 2.0 * (p[:, :2] @ w[:2])
            qc = np.sum(p[:, :2] ** 2, axis=1) - r**2
            disc = qb**2 - 4.0 * qa * qc
            root = np.sqrt(np.where(disc >= 0, disc, 0.0))
            for t in ((-qb - root) / (2 * qa), (-qb + root) / (2 * qa)):
                z = p[:, 2] + t * w[2]
                hidden |= (disc >= 0) & (t > 0) & (z > bottom) & (z < top)
    return float(1.0 - hidden.mean())


def tool_miss(s: Scenario, cam: CameraSpec) -> str:
    """Why the rendered arm hides its own tool from a camera ('' when it does not, and always in
    the kinematic world): at the start and at the goal, the share of the ball in view."""
    rv = s.random_views
    if s.backend != "pybullet" or rv is None or not rv.tool_cover_mm:
        return ""
    offset = tool_point_offset_mm(s)
    target = np.asarray(s.target.position_mm, dtype=float)
    balls = (np.asarray(s.robot.start_mm, dtype=float) + offset, target + np.asarray(s.servo.goal_offset_mm))
    seen = min(tool_visible(np.asarray(cam.eye_mm), ball, rv.tool_radius_mm, rv.tool_cover_mm)
               for ball in balls)
    if seen < rv.min_tool_visible:
        return (f"the arm's wrist hides the tool's ball (only {seen:.0%} of it in view, below "
                f"{rv.min_tool_visible:.0%})")
    return ""


def _draw_one(rv: RandomViews, name: str, aim: np.ndarray, rng: np.random.Generator) -> CameraSpec:
    from sim.scenario import CameraSpec

    def u(r: Range) -> float:
        return float(rng.uniform(r[0], r[1]))

    at = aim + rng.uniform(-rv.aim_jitter_mm, rv.aim_jitter_mm, 3)
    d, el, az = u(rv.distance_mm), np.radians(u(rv.elevation_deg)), np.radians(u(rv.azimuth_deg))
    eye = at + d * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    width, height = rv.resolutions[int(rng.integers(len(rv.resolutions)))]
    fov = u(rv.fov_deg)
    px_per_mm = CameraSpec.model_fields["px_per_mm"].default
    return CameraSpec(
        id=name,
        eye_mm=_round3(eye),
        look_at_mm=_round3(at),
        width=width,
        height=height,
        fov_deg=round(fov, 3),
        focal_mm=focal_px(height, round(fov, 3)) / px_per_mm,
        px_per_mm=px_per_mm,
        k1=round(u(rv.k1), 4),
        blur_px=round(u(rv.blur_px), 3),
        pixel_noise=round(u(rv.pixel_noise), 3),
        noise_px=round(u(rv.noise_px), 3),
    )


def _round3(v: np.ndarray) -> tuple[float, float, float]:
    """Rounded to 0.1 mm, so the written scenario reads well and reloads to the same camera."""
    return (round(float(v[0]), 1), round(float(v[1]), 1), round(float(v[2]), 1))


def draw_views(s: Scenario, seed: int, index: int) -> tuple[CameraSpec, ...]:
    """The views of run `index` of an experiment with `seed`, for the scenario's start, target and
    `random_views`; ConfigError when some view finds no pose within `max_tries` draws."""
    rv = s.random_views
    if rv is None:
        raise ConfigError("the scenario asks for no random views (random_views is not set)")
    if seed < 0 or index < 0:
        raise ConfigError(f"seed and run index must be at least 0, got {seed} and {index}")
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index, RIG_STREAM)))
    points, aim = checked_points(s), aim_centre(s)
    views = []
    for name in rv.ids():
        misses: Counter[str] = Counter()
        for _ in range(rv.max_tries):
            cam = _draw_one(rv, name, aim, rng)
            why = view_miss(cam, points, rv.margin_px, rv.min_px_per_mm) or tool_miss(s, cam)
            if not why:
                views.append(cam)
                break
            misses[why] += 1
        else:
            common = "; ".join(f"{why} ({n}x)" for why, n in misses.most_common(3))
            raise ConfigError(
                f"random_views: no pose for {name} of run {index} in {rv.max_tries} draws sees the "
                f"target and the tool's working box: {common}. Widen the ranges (distance_mm, "
                f"fov_deg, elevation_deg, azimuth_deg) or lower margin_px or working_box_mm"
            )
    return tuple(views)


def with_drawn_views(s: Scenario, seed: int, index: int) -> Scenario:
    """The scenario with the drawn views as its cameras and no `random_views` left: what a run
    folder holds. ConfigError when the drawn rig fails the scenario's own checks."""
    from sim.scenario import parse_scenario

    data = s.model_dump(mode="json")
    data["cameras"] = [c.model_dump(mode="json") for c in draw_views(s, seed, index)]
    data["random_views"] = None
    return parse_scenario(data, f"random views of run {index} (seed {seed})")


def concrete(s: Scenario) -> Scenario:
    """A scenario with cameras: its own, or one rig drawn from its seed (run 0)."""
    return s if s.random_views is None else with_drawn_views(s, s.seed, 0)


def pose_of(cam: CameraSpec) -> dict[str, float]:
    """A camera's pose as the shell's coordinates about its aim point (for reports)."""
    v = np.subtract(cam.eye_mm, cam.look_at_mm)
    d = float(np.linalg.norm(v))
    return {
        "distance_mm": round(d, 1),
        "elevation_deg": round(float(np.degrees(np.arcsin(v[2] / d))), 2),
        "azimuth_deg": round(float(np.degrees(np.arctan2(v[1], v[0]))), 2),
    }
