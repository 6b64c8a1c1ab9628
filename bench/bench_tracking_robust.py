"""Tracking accuracy on rendered views nobody tuned: the tool ball's point against the true
projection of its centre as the wrist hides more of it (views from above at growing elevation),
the target's point against the projected hole centre as elevation and blur vary, and both in
camera rigs drawn at random (`netfusion.rigs`). Real PyBullet renders through the cell's JPEG
path; the sensor unit's own ViewTracker, which finds the tool from its motion.

Run from the repository root: PYTHONPATH=. python bench/bench_tracking_robust.py [--rigs N]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import cv2
import numpy as np

from agents.tracking import ColourSpec
from agents.view_tracker import ViewTracker, colour_spec
from netfusion.rigs import RandomViews, draw_views
from netfusion.scenario import CameraSpec, Scenario, load_scenario
from sim.pybullet_backend import PybulletBackend, encode_image
from sim.render import project_mm

BALL_RADIUS_MM = 17.5  # half the tool sphere's diameter (sim.puma.PumaSpec.tool_diameter)
RED = ColourSpec(hue_lo=170, hue_hi=8, sat_lo=120, val_lo=60)  # the tool ball, for the truth only
AZIMUTHS_DEG = (-60.0, 20.0, 80.0)


@dataclass(frozen=True)
class ViewResult:
    """One view's tracks at the goal against the truth (errors in px; None: not tracked)."""

    camera: str
    occlusion: float
    tool_error_px: float | None
    tool_quality: float | None
    tool_noise_px: float | None
    tool_reason: str
    target_error_px: float | None
    ms_per_frame: float


def orbit(name: str, at: np.ndarray, elevation_deg: float, azimuth_deg: float,
          distance_mm: float = 1500.0, blur_px: float = 0.0) -> CameraSpec:
    el, az = np.radians(elevation_deg), np.radians(azimuth_deg)
    eye = at + distance_mm * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return CameraSpec(id=name, eye_mm=tuple(eye.round(1)), look_at_mm=tuple(at.round(1)),
                      fov_deg=32.0, blur_px=blur_px, pixel_noise=2.0)


def goal_ball_mm(s: Scenario) -> np.ndarray:
    """Where the tracked tool point (the ball's centre) is at the servo's goal."""
    return np.asarray(s.target.position_mm) + np.asarray(s.servo.goal_offset_mm)


def rig_cameras(seeds: range, count: int = 4) -> list[CameraSpec]:
    """Views drawn by the rig generator for the rendered scenario, renamed r<seed>c<i>."""
    s = load_scenario("pybullet").model_copy(update={"random_views": RandomViews(count=count)})
    return [c.model_copy(update={"id": f"r{seed}{c.id}"}) for seed in seeds
            for c in draw_views(s, seed, 0)]


def _frame(backend: PybulletBackend, cam: str) -> np.ndarray:
    """The camera's frame as a sensor unit decodes it (JPEG, as the cell sends it)."""
    data = encode_image(backend.render(cam), "jpeg")
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)


def _occlusion(backend: PybulletBackend, cam: str, ball_mm: np.ndarray) -> float:
    """The hidden share of the ball's image: 1 less its red pixels over its projected disc."""
    c = backend.cameras[cam]
    distance = float(np.linalg.norm(np.subtract(c.position_mm, ball_mm)))
    radius_px = c.focal_px * BALL_RADIUS_MM / np.sqrt(distance**2 - BALL_RADIUS_MM**2)
    bare = cv2.cvtColor(backend.renderer.render_bare(cam), cv2.COLOR_RGB2BGR)
    red = cv2.countNonZero(RED.mask_bgr(bare))
    return float(np.clip(1.0 - red / (np.pi * radius_px**2), 0.0, 1.0))


def measure_views(cameras: list[CameraSpec]) -> list[ViewResult]:
    """Each view's tracker finds the tool from a 50 mm upward move, then the arm goes to the
    servo's goal and both points are compared with their true projections there."""
    s = load_scenario("pybullet")
    backend = PybulletBackend(s.model_copy(update={"cameras": tuple(cameras)}))
    try:
        trackers = {c.id: ViewTracker(colour_spec(s.tracking.target_colour)) for c in cameras}
        for cam, tracker in trackers.items():
            tracker.update(_frame(backend, cam))
        backend.move((0.0, 0.0, 50.0), now_s=10.0)
        for cam, tracker in trackers.items():
            tracker.update(_frame(backend, cam))
        for k in range(4):  # the IK closes the remaining error in a few moves
            backend.move(backend.goal_mm - backend.tcp, now_s=20.0 + 10.0 * k)
        ball = backend.world.outline_mm("tool")[:8].mean(axis=0)
        hole = np.asarray(backend.world.hole_mm())
        results = []
        for cam, tracker in trackers.items():
            image = _frame(backend, cam)
            start = time.perf_counter()
            tracks = tracker.update(image)
            ms = 1000.0 * (time.perf_counter() - start)
            config = backend.cameras[cam]
            ball_px, hole_px = project_mm(config, np.vstack([ball, hole]))
            tool = tracks.tool
            seen = tool is not None and tool.ok
            results.append(ViewResult(
                camera=cam,
                occlusion=_occlusion(backend, cam, ball),
                tool_error_px=float(np.hypot(*np.subtract(tool.position_px, ball_px))) if seen else None,
                tool_quality=tool.quality if seen else None,
                tool_noise_px=getattr(tool, "noise_px", None) if seen else None,
                tool_reason=(tool.reason if tool is not None else tracker.search_reason) if not seen
                else "",
                target_error_px=float(np.hypot(*np.subtract(tracks.target.position_px, hole_px)))
                if tracks.target.ok else None,
                ms_per_frame=ms,
            ))
        return results
    finally:
        backend.close()


def occlusion_views(elevations: tuple[float, ...] = (20.0, 30.0, 40.0, 45.0, 50.0, 55.0)) -> list[CameraSpec]:
    s = load_scenario("pybullet")
    return [orbit(f"e{el:g}a{az:g}", goal_ball_mm(s), el, az) for el in elevations for az in AZIMUTHS_DEG]


def target_views(elevations: tuple[float, ...] = (15.0, 30.0, 50.0, 70.0),
                 blurs: tuple[float, ...] = (0.0, 1.0, 2.0, 3.0),
                 distance_mm: float = 2000.0) -> list[CameraSpec]:
    s = load_scenario("pybullet")
    hole = np.asarray(s.target.position_mm)
    return [orbit(f"e{el:g}b{b:g}", hole, el, 0.0, distance_mm, b) for el in elevations for b in blurs]


def _fmt(value: float | None, width: int = 6) -> str:
    return f"{value:{width}.2f}" if value is not None else f"{'lost':>{width}}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--rigs", type=int, default=4, help="random rigs of four views")
    args = parser.parse_args()

    print("Tool ball at the goal, views from above (1.5 m, azimuths -60/20/80 deg)")
    print(f"{'view':<10} {'occluded':>8} {'error px':>8} {'quality':>7} {'sigma px':>8}  why lost")
    for r in measure_views(occlusion_views()):
        print(f"{r.camera:<10} {r.occlusion:8.2f} {_fmt(r.tool_error_px, 8)} {_fmt(r.tool_quality, 7)} "
              f"{_fmt(r.tool_noise_px, 8)}  {r.tool_reason}")

    print("\nTarget (hole centre), 2 m in front, elevation x blur: error px")
    results = {r.camera: r for r in measure_views(target_views())}
    blurs = (0.0, 1.0, 2.0, 3.0)
    print(f"{'elevation':<10}" + "".join(f"{f'blur {b:g}':>9}" for b in blurs))
    for el in (15.0, 30.0, 50.0, 70.0):
        print(f"{el:<10g}" + "".join(f"{_fmt(results[f'e{el:g}b{b:g}'].target_error_px, 9)}" for b in blurs))

    print(f"\nRandom rigs (netfusion.rigs, {args.rigs} x 4 views)")
    print(f"{'view':<8} {'occluded':>8} {'tool px':>8} {'quality':>7} {'sigma px':>8} {'target px':>9} "
          f"{'ms/frame':>8}")
    rig = measure_views(rig_cameras(range(args.rigs)))
    for r in rig:
        print(f"{r.camera:<8} {r.occlusion:8.2f} {_fmt(r.tool_error_px, 8)} {_fmt(r.tool_quality, 7)} "
              f"{_fmt(r.tool_noise_px, 8)} {_fmt(r.target_error_px, 9)} {r.ms_per_frame:8.2f}")
    print(f"median tracking cost per frame (tool and target): "
          f"{np.median([r.ms_per_frame for r in rig]):.2f} ms")


if __name__ == "__main__":
    main()
