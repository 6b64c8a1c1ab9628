"""Drawn rigs see the tool: the rendered arm's wrist hides its own tool ball from steep views, and
a drawn view is refused where it leaves less than `min_tool_visible` of the ball in view.

Before this check, 64 runs of `--views random:4 --seed 1` drew views up to 70 degrees of elevation;
no view above 45 degrees of the first 13 rigs found the tool from its motion, and one at 44.7
degrees tracked it 4 px off (the crescent left under the wrist).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from sim.puma import PumaSpec
from sim.rigs import RandomViews, draw_views, pose_of, tool_visible
from sim.scenario import CameraSpec, Scenario, parse_scenario, shipped_scenario

RED_BGR = ((0, 120, 60), (8, 255, 255), (170, 120, 60), (179, 255, 255))  # the ball, HSV bounds


def random(name: str, count: int = 4) -> Scenario:
    data = shipped_scenario(name).model_dump(mode="json")
    data["cameras"], data["random_views"] = [], {"count": count}
    return parse_scenario(data, "test")


def test_the_cover_is_the_rendered_arms_flange_and_wrist_hub() -> None:
    """The defaults are the Puma's geometry (sim.puma.puma_urdf): a flange of 0.4 link radii from
    the wrist to the ball, and the last joint's hub of 0.8 link radii, 1.6 long, at the wrist."""
    spec, rv = PumaSpec(), RandomViews(count=2)
    ball = 1000.0 * (spec.flange_offset + spec.tool_diameter / 2)  # wrist centre above the ball
    r, hub = 1000.0 * spec.link_radius, 1000.0 * 0.8 * spec.link_radius
    assert rv.tool_radius_mm == pytest.approx(500.0 * spec.tool_diameter)
    want = ((0.4 * r, ball - 1000.0 * spec.flange_offset, ball), (hub, ball - hub, ball + hub))
    assert np.allclose(rv.tool_cover_mm, want)


def test_the_share_in_view_falls_with_elevation_and_is_whole_without_cover() -> None:
    rv = RandomViews(count=2)
    shares = []
    for el in (5.0, 20.0, 35.0, 45.0, 60.0, 80.0):
        e = np.radians(el)
        eye = 1500.0 * np.array([np.cos(e), 0.3 * np.cos(e), np.sin(e)])
        shares.append(tool_visible(eye, np.zeros(3), rv.tool_radius_mm, rv.tool_cover_mm))
        assert tool_visible(eye, np.zeros(3), rv.tool_radius_mm, ()) == 1.0
    assert shares == sorted(shares, reverse=True)
    assert shares[0] > 0.9 and shares[-1] == 0.0


def test_drawn_rendered_views_leave_the_ball_in_view_and_kinematic_ones_are_not_checked() -> None:
    s = random("pybullet")
    rv = s.random_views
    assert rv is not None
    goal = np.add(s.target.position_mm, s.servo.goal_offset_mm)
    for index in range(16):
        for cam in draw_views(s, 1, index):
            assert tool_visible(np.asarray(cam.eye_mm), goal, rv.tool_radius_mm, rv.tool_cover_mm) \
                >= rv.min_tool_visible
    kinematic = random("default")
    steep = [pose_of(c)["elevation_deg"] for i in range(16) for c in draw_views(kinematic, 1, i)]
    assert max(steep) > 55.0  # no arm hides a kinematic tool: its views span the whole range


def _red_share(cam: CameraSpec) -> float:
    """The ball's red pixels in a bare render at the goal, over its projected disc."""
    from sim.pybullet_backend import PybulletBackend

    s = shipped_scenario("pybullet")
    backend = PybulletBackend(s.model_copy(update={"cameras": (cam,)}))
    try:
        for k in range(4):  # the IK closes the remaining error in a few moves
            backend.move(backend.goal_mm - backend.tcp, now_s=10.0 * (k + 1))
        ball = backend.world.outline_mm("tool")[:8].mean(axis=0)
        c = backend.cameras[cam.id]
        distance = float(np.linalg.norm(np.subtract(c.position_mm, ball)))
        radius_px = c.focal_px * 17.5 / np.sqrt(distance**2 - 17.5**2)
        hsv = cv2.cvtColor(cv2.cvtColor(backend.renderer.render_bare(cam.id), cv2.COLOR_RGB2BGR),
                           cv2.COLOR_BGR2HSV)
        red = cv2.inRange(hsv, *map(np.array, RED_BGR[:2])) | cv2.inRange(hsv, *map(np.array, RED_BGR[2:]))
        return float(cv2.countNonZero(red) / (np.pi * radius_px**2))
    finally:
        backend.close()


@pytest.mark.parametrize("elevation", [20.0, 50.0])
def test_the_model_matches_a_render(elevation: float) -> None:
    """The rendered share of the ball (red pixels over its projected disc, from 1.5 m) lies within
    0.15 of the model's (measured 0.04-0.09 below it, at 20-60 degrees and three azimuths): well
    above the threshold at 20 degrees, well below it at 50."""
    s = shipped_scenario("pybullet")
    goal = np.add(s.target.position_mm, s.servo.goal_offset_mm)
    e, az = np.radians(elevation), np.radians(20.0)
    eye = goal + 1500.0 * np.array([np.cos(e) * np.cos(az), np.cos(e) * np.sin(az), np.sin(e)])
    cam = CameraSpec(id="c", eye_mm=tuple(eye.round(1)), look_at_mm=tuple(goal.round(1)), fov_deg=20.0)
    rv = RandomViews(count=2)
    model = tool_visible(eye, goal, rv.tool_radius_mm, rv.tool_cover_mm)
    rendered = _red_share(cam)
    assert abs(rendered - model) < 0.15, (rendered, model)
    assert (model >= rv.min_tool_visible) == (elevation < 40.0)
