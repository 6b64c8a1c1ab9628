"""Tracking accuracy on rendered views nobody tuned: the tool ball's point against the true
projection of its centre as the wrist hides more of it (views from above at growing elevation),
the target's point against the projected hole centre as elevation and blur vary, and both in
camera rigs drawn at random (`sim.rigs`). Real PyBullet renders through the cell's JPEG
path; the sensor unit's own ViewTracker, which finds the tool from its motion.

With --calibrate: the tool's and the target's stated 1-sigma against their true errors (the
constants of `agents.vision.circle_fit.stated_error` and `agents.vision.view_tracker.marker_track` were fitted
on FIT_SEEDS). Measured (error / stated sigma per axis; 2D NEES, 2 when calibrated; "means" are
each view's mean of its 4 frames at a pose, with the figure the sensor unit states for it):

    set       object  frames  NEES  p99.7  >3sig   means  NEES  p99.7  >3sig
    fitted    tool      1320  1.29   3.04  0.42%     330  2.30   4.10  1.52%
    fitted    target    1344  1.69   3.90  1.71%     336  1.78   4.10  1.93%
    held out  tool       264  1.34   3.15  1.14%      66  2.29   5.15  1.52%
    held out  target     287  1.84   4.84  0.87%      72  2.00   4.53  1.39%

(The ball's centre is fitted to its outline's steepest colour fall along rays, not to the colour
mask's outline, which the ball's shading moved: 0.55 px RMS in v over 180 held-out frames, 0.36
refined, its mean -0.16 px, -0.10 refined. The target's centre is its filled outline's; weighted
by contrast, as before, it was 0.60 px RMS off in u against 0.46 filled, over 40 held-out views.
The target's constants were fitted on rigs 0-13.)

Before (the fit's guessed factor; the unit's target figure its spread floored at 0.3 px, shrunk
by the square root of the frames averaged): tool frames NEES 5.15, p99.7 6.79, 8.9 % beyond
3 sigma; target frames NEES 8.5, p99.7 12.7; target means NEES 33.6, 28 % beyond 3 sigma.

Run from the repository root: PYTHONPATH=. python bench/bench_tracking_robust.py [--rigs N]
[--calibrate]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import cv2
import numpy as np

from agents.vision.frames import sigma_of
from agents.vision.tracking import ColourSpec, Track
from agents.vision.view_tracker import ViewTracker, colour_spec
from sim.pybullet_backend import PybulletBackend, encode_image
from sim.render import project_mm
from sim.rigs import RandomViews, draw_views
from sim.scenario import CameraSpec, Scenario, load_scenario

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


def _found_trackers(backend: PybulletBackend, s: Scenario) -> dict[str, ViewTracker]:
    """A tracker per camera that has found the tool from a 50 mm upward move."""
    trackers = {cam: ViewTracker(colour_spec(s.tracking.target_colour)) for cam in backend.cameras}
    for cam, tracker in trackers.items():
        tracker.update(_frame(backend, cam))
    backend.move((0.0, 0.0, 50.0), now_s=10.0)
    for cam, tracker in trackers.items():
        tracker.update(_frame(backend, cam))
    return trackers


def measure_views(cameras: list[CameraSpec]) -> list[ViewResult]:
    """Each view's tracker finds the tool from a 50 mm upward move, then the arm goes to the
    servo's goal and both points are compared with their true projections there."""
    s = load_scenario("pybullet")
    backend = PybulletBackend(s.model_copy(update={"cameras": tuple(cameras)}))
    try:
        trackers = _found_trackers(backend, s)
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


CALIBRATION_VIEWS = RandomViews(count=4, blur_px=(0.0, 2.0), pixel_noise=(0.0, 6.0))
"""The rig generator's views with blur and pixel noise drawn wider than a rig's default."""
POSES_MM = ((0.0, 0.0, 0.0), (0.0, 0.0, 40.0), (40.0, -30.0, 20.0))
"""Where the tool ball is tracked, from the servo's goal: the goal, above it, off to one side."""


@dataclass(frozen=True)
class FrameSample:
    """One tracked frame against the truth: errors (tracked less true, px) with the stated
    1-sigma of one frame and the part of it that repeats from frame to frame (None: lost)."""

    view: str
    pose: int
    blur_px: float
    pixel_noise: float
    tool_error: tuple[float, float] | None
    tool_sigma: float | None
    tool_bias: float | None
    tool_share: float | None
    tool_radius: float | None
    tool_fit_sigma: float | None
    tool_dilution: float | None
    tool_rms: float | None
    tool_edge: float | None
    target_error: tuple[float, float] | None
    target_sigma: float | None
    target_bias: float | None
    marker_area: int | None
    target_quality: float | None


def _error(track: Track | None, truth: np.ndarray) -> tuple[float, float] | None:
    if track is None or not track.ok or track.position_px is None:
        return None
    dx, dy = np.subtract(track.position_px, truth)
    return float(dx), float(dy)


def calibration_samples(seeds: range, frames: int = 4,
                        poses: tuple[tuple[float, float, float], ...] = POSES_MM) -> list[FrameSample]:
    """Every view of the rigs drawn from `seeds` tracks the tool (found from its motion) and the
    target in `frames` frames at each pose of the ball; each frame against the true projections."""
    base = load_scenario("pybullet")
    out = []
    for seed in seeds:
        s = base.model_copy(update={"random_views": CALIBRATION_VIEWS})
        cameras = [c.model_copy(update={"id": f"r{seed}{c.id}"}) for c in draw_views(s, seed, 0)]
        backend = PybulletBackend(base.model_copy(update={"cameras": tuple(cameras)}))
        try:
            trackers = _found_trackers(backend, base)
            clock = 20.0
            goal_tcp = backend.goal_mm
            for pose, offset in enumerate(poses):
                for _ in range(4):  # the IK closes the remaining error in a few moves
                    backend.move(goal_tcp + np.asarray(offset) - backend.tcp, now_s=clock)
                    clock += 10.0
                ball = backend.world.outline_mm("tool")[:8].mean(axis=0)
                hole = np.asarray(backend.world.hole_mm())
                for _ in range(frames):
                    for c in cameras:
                        tracker = trackers[c.id]
                        tracks = tracker.update(_frame(backend, c.id))
                        ball_px, hole_px = project_mm(backend.cameras[c.id], np.vstack([ball, hole]))
                        tool_error = _error(tracks.tool, ball_px)
                        fit = tracker.tool_tracker.last_fit if tracker.tool_tracker else None
                        marker = tracker.target_tracker.last_marker
                        target_error = _error(tracks.target, hole_px)
                        out.append(FrameSample(
                            view=c.id, pose=pose, blur_px=c.blur_px, pixel_noise=c.pixel_noise,
                            tool_error=tool_error,
                            tool_sigma=tracks.tool.noise_px if tool_error else None,
                            tool_bias=tracks.tool.bias_px if tool_error else None,
                            tool_share=fit.visible_share if tool_error and fit else None,
                            tool_radius=fit.radius if tool_error and fit else None,
                            tool_fit_sigma=fit.fit_sigma_px if tool_error and fit else None,
                            tool_dilution=fit.dilution if tool_error and fit else None,
                            tool_rms=fit.rms_px if tool_error and fit else None,
                            tool_edge=tracker.tool_tracker.last_edge_px if tool_error and fit else None,
                            target_error=target_error,
                            target_sigma=tracks.target.noise_px if target_error else None,
                            target_bias=tracks.target.bias_px if target_error else None,
                            marker_area=marker.area_px if target_error and marker else None,
                            target_quality=tracks.target.quality if target_error else None,
                        ))
        finally:
            backend.close()
    return out


FIT_SEEDS = range(28)
"""The rigs the stated error's constants were fitted on (agents.vision.circle_fit,
agents.vision.view_tracker)."""
HELD_OUT_SEEDS = range(100, 106)
"""Rigs drawn apart from them: the calibration is checked there."""


@dataclass(frozen=True)
class Calibration:
    """Errors over stated 1-sigma, per axis: of single frames, and of each view's mean at a pose
    with the sigma the sensor unit states for such a mean (`agents.vision.frames`)."""

    frames: int
    frame_nees: float
    frame_p997: float
    frame_beyond_3: float
    means: int
    mean_nees: float
    mean_p997: float
    mean_beyond_3: float

    def line(self, name: str) -> str:
        return (f"{name:<7} {self.frames:6d} {self.frame_nees:6.2f} {self.frame_p997:7.2f} "
                f"{100 * self.frame_beyond_3:6.2f}% {self.means:6d} {self.mean_nees:6.2f} "
                f"{self.mean_p997:7.2f} {100 * self.mean_beyond_3:6.2f}%")


CALIBRATION_HEADER = (f"{'object':<7} {'frames':>6} {'NEES':>6} {'p99.7':>7} {'>3sig':>7} "
                      f"{'means':>6} {'NEES':>6} {'p99.7':>7} {'>3sig':>7}")


def calibration(samples: list[FrameSample], tool: bool) -> Calibration:
    """The stated error against the true one for the tool (or the target) over the samples."""
    def picked(x: FrameSample) -> tuple[tuple[float, float] | None, float | None, float | None]:
        if tool:
            return x.tool_error, x.tool_sigma, x.tool_bias
        return x.target_error, x.target_sigma, x.target_bias

    seen = [(x, *picked(x)) for x in samples if picked(x)[0] is not None]
    z = np.array([np.divide(e, s) for _, e, s, _ in seen])
    views: dict[tuple[str, int], list[tuple[tuple[float, float], float, float]]] = {}
    for x, e, s, b in seen:
        views.setdefault((x.view, x.pose), []).append((e, s, b))
    zm = []
    for frames in views.values():
        sigma = sigma_of([(s, b) for _, s, b in frames])
        assert sigma is not None
        zm.append(np.mean([e for e, _, _ in frames], axis=0) / sigma.of_mean(len(frames)))
    zm = np.array(zm)
    return Calibration(
        frames=len(z), frame_nees=float((z**2).sum(axis=1).mean()),
        frame_p997=float(np.percentile(np.abs(z), 99.7)), frame_beyond_3=float(np.mean(np.abs(z) > 3)),
        means=len(zm), mean_nees=float((zm**2).sum(axis=1).mean()),
        mean_p997=float(np.percentile(np.abs(zm), 99.7)), mean_beyond_3=float(np.mean(np.abs(zm) > 3)),
    )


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
    parser.add_argument("--calibrate", action="store_true",
                        help="only the stated error against the true one, on the fitted and held-out rigs")
    args = parser.parse_args()
    if args.calibrate:
        print("Stated error against the true one (error / stated 1-sigma per axis; NEES is 2D: 2 is"
              " calibrated). Frames: one frame's figure; means: each view's mean of its 4 frames at"
              " a pose, with the sensor unit's figure for that mean.")
        for name, seeds in (("fitted", FIT_SEEDS), ("held out", HELD_OUT_SEEDS)):
            samples = calibration_samples(seeds)
            print(f"\n{name}: rigs {seeds.start}-{seeds.stop - 1} x 4 views x {len(POSES_MM)} poses"
                  " x 4 frames")
            print(CALIBRATION_HEADER)
            print(calibration(samples, tool=True).line("tool"))
            print(calibration(samples, tool=False).line("target"))
        return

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

    print(f"\nRandom rigs (sim.rigs, {args.rigs} x 4 views)")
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
