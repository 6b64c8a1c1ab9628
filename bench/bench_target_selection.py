"""A target named in one view only, found in the others (the paper's future work) on rendered
views: every view learns its pinhole fit from the tool's known moves (the tool marker tracked at
SURVEY_MM, the positions the robot executed), the user names the hole centre in one view (its
true projection, a pixel), and each other view finds it along the epipolar line of the two fits
with a template from the first view (`agents.vision.target_select.find_in_view`). Each found
pixel against the true projection of the hole centre in that view.

Views are drawn at random around the scene (as in bench_fiducial), four per world; every ordered
pair (named view, other view) of a world is a case. Real PyBullet renders through the cell's JPEG
path; the tool is moved out of the way before the target is named.

Run from the repository root: PYTHONPATH=. python bench/bench_target_selection.py [--worlds N];
with --name CAM:X,Y (or --box CAM:X0,Y0,X1,Y1) on the scenario's own views instead: the target
named in one, found in the others.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from bench_fiducial import drawn_views, frame  # run as a script: bench/ is on the path

from agents.vision.fiducial import FiducialTracker
from agents.vision.target_select import Named, find_in_view
from netfusion.projective import fit_projective
from sim.pybullet_backend import PybulletBackend
from sim.render import project_mm
from sim.scenario import Scenario, load_scenario

SURVEY_MM = (*((x, y, z) for x in (-30.0, 30.0) for y in (-30.0, 30.0) for z in (0.0, 60.0)),
             (0.0, 0.0, 30.0))
"""The tool's known moves, from a point above the hover goal: a 60 mm cube's corners and its
centre (nine positions: a pinhole fit takes eight or more spread in 3D)."""
FOUND_PX = 2.0
"""A case counts as found when the pixel is within this of the true projection."""
VOLUME_MARGIN_MM = 150.0
"""The working volume searched: the robot's workspace widened by this (the fits' frame is the
robot's shifted by the tool point's unknown offset)."""


def learn_fits(backend: PybulletBackend, base: Scenario, clock: float) -> dict[str, np.ndarray]:
    """Each view's pinhole fit (3 x 4) from the tool marker tracked at the survey's positions
    against the positions the robot reports (forward kinematics); the tool then moves out of
    the way."""
    above = backend.goal_mm + np.array([0.0, 0.0, 40.0])
    trackers = {c: FiducialTracker(base.markers.dictionary, base.markers.tool_id)
                for c in backend.camera_ids}
    samples: dict[str, list] = {c: [] for c in backend.camera_ids}
    for offset in SURVEY_MM:
        for _ in range(3):  # the IK closes the rest in a few moves
            clock += 1.0
            backend.move(above + offset - backend.tcp, now_s=clock)
        tcp = np.asarray(backend.world.tcp_fk_mm())
        for cam in backend.camera_ids:
            track = trackers[cam].update(frame(backend, cam))
            if track.ok:
                samples[cam].append((tcp, track.position_px))
    fits = {}
    for cam, pairs in samples.items():
        if len(pairs) >= 8:
            points, pixels = (np.array(v) for v in zip(*pairs, strict=True))
            model = fit_projective(points, pixels, min_samples=8, min_spread_mm=5.0)
            if model is not None:
                fits[cam] = model.matrix
    backend.move((0.0, -120.0, 80.0), now_s=clock + 1.0)
    return fits


def volume(base: Scenario) -> tuple[np.ndarray, np.ndarray]:
    r = base.robot
    return (np.asarray(r.workspace_min_mm) - VOLUME_MARGIN_MM,
            np.asarray(r.workspace_max_mm) + VOLUME_MARGIN_MM)


def world_cases(base: Scenario, rng: np.random.Generator, w: int, seed: int) -> list[dict]:
    at = np.array([590.0, 30.0, 90.0]) + rng.normal(0, 20, 3)
    views = drawn_views(rng, at, f"w{w}")
    backend = PybulletBackend(base.model_copy(update={"cameras": tuple(views)}), seed=seed + w)
    out = []
    try:
        shift = np.r_[rng.uniform(-25, 25, 2), 0.0]
        backend.reset(seed=seed + w, target_mm=tuple(np.asarray(base.target.position_mm) + shift))
        fits = learn_fits(backend, base, 100.0 * w)
        images = {cam: frame(backend, cam) for cam in backend.camera_ids}
        hole = np.asarray(backend.world.hole_mm())
        truth = {cam: project_mm(backend.cameras[cam], hole[None])[0] for cam in backend.camera_ids}
        for first in backend.camera_ids:
            for other in backend.camera_ids:
                if other == first:
                    continue
                case = {"world": w, "first": first, "other": other}
                if first not in fits or other not in fits:
                    out.append(case | {"ok": False, "reason": "no pinhole fit"})
                    continue
                named = Named.at_pixel(first, tuple(truth[first]))
                t0 = time.perf_counter()
                found = find_in_view(images[first], named, fits[first], images[other], fits[other],
                                     volume(base))
                case["ms"] = 1000 * (time.perf_counter() - t0)
                case |= {"ok": found.ok, "reason": found.reason, "score": found.score}
                if found.ok:
                    case["error_px"] = float(np.hypot(*np.subtract(found.pixel, truth[other])))
                    case["line_px"] = found.line_px
                out.append(case)
    finally:
        backend.close()
    return out


def name_in_scenario(base: Scenario, named: Named) -> None:
    """The scenario's own views at its start: learn the fits, find what `named` names in the
    other views, and say how far each is from the hole centre's true projection."""
    backend = PybulletBackend(base)
    try:
        fits = learn_fits(backend, base, 0.0)
        images = {cam: frame(backend, cam) for cam in backend.camera_ids}
        hole = np.asarray(backend.world.hole_mm())[None]
        for other in backend.camera_ids:
            if other == named.camera:
                continue
            found = find_in_view(images[named.camera], named, fits[named.camera], images[other],
                                 fits[other], volume(base))
            true_px = project_mm(backend.cameras[other], hole)[0]
            where = "not found: " + found.reason if not found.ok else (
                f"at ({found.pixel[0]:.2f}, {found.pixel[1]:.2f}) px, score {found.score:.2f}, "
                f"{found.line_px:+.2f} px off the epipolar line; the hole centre projects "
                f"{np.hypot(*np.subtract(found.pixel, true_px)):.2f} px from it")
            print(f"{other}: {where}")
    finally:
        backend.close()


def parse_named(text: str, box: bool) -> Named:
    """CAM:X,Y (a pixel) or CAM:X0,Y0,X1,Y1 (a box)."""
    camera, _, numbers = text.partition(":")
    values = [float(v) for v in numbers.split(",")]
    if box:
        return Named.in_box(camera, tuple(round(v) for v in values))  # type: ignore[arg-type]
    return Named.at_pixel(camera, (values[0], values[1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", type=int, default=6)
    ap.add_argument("--seed", type=int, default=21)
    ap.add_argument("--scenario", default="apriltag", help="a scenario with markers")
    ap.add_argument("--name", metavar="CAM:X,Y", help="name the target by a pixel of one of the "
                    "scenario's own views, find it in the others, and stop")
    ap.add_argument("--box", metavar="CAM:X0,Y0,X1,Y1", help="name it by a box instead")
    args = ap.parse_args()
    base = load_scenario(args.scenario)
    if args.name or args.box:
        name_in_scenario(base, parse_named(args.name or args.box, box=bool(args.box)))
        return
    rng = np.random.default_rng(args.seed)
    cases = [c for w in range(args.worlds) for c in world_cases(base, rng, w, args.seed)]
    errors = np.array([c["error_px"] for c in cases if c.get("ok")])
    found = int(np.sum(errors <= FOUND_PX))
    print(f"{len(cases)} cases ({args.worlds} worlds x 4 drawn views, every ordered pair)")
    print(f"found within {FOUND_PX} px: {found} of {len(cases)} ({found / len(cases):.1%}); "
          f"matched at all: {len(errors)}")
    if len(errors):
        print(f"error against the true projection: median {np.median(errors):.3f} px, "
              f"p90 {np.percentile(errors, 90):.3f}, max {errors.max():.3f}")
        line = np.abs([c["line_px"] for c in cases if c.get("ok")])
        print(f"found pixel's distance from the epipolar line: median {np.median(line):.3f} px")
        print(f"time per case: median {np.median([c['ms'] for c in cases if 'ms' in c]):.0f} ms")
    for c in cases:
        if not c.get("ok") or c["error_px"] > FOUND_PX:
            print("  miss:", {k: (round(v, 2) if isinstance(v, float) else v) for k, v in c.items()})


if __name__ == "__main__":
    main()
