"""Fiducial centre accuracy on rendered views: the `apriltag` scenario's two markers (the tool's
flag and the target's plate) tracked by `agents.vision.fiducial.FiducialTracker` in views drawn
at random around the scene, against the true projection of each marker's centre (the world's
own point, `sim.markers`). Real PyBullet renders through the cell's JPEG path.

Centres compared on the same frames: the diagonals' intersection of the contour-refined corners
(what the tracker reports), the mean of those corners, and the diagonals' intersection of
corners refined by cornerSubPix and of unrefined ones; then the stated sigma against the truth.

Run from the repository root: PYTHONPATH=. python bench/bench_fiducial.py [--worlds N]
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from agents.vision.fiducial import FiducialTracker, diagonal_centre
from sim.pybullet_backend import PybulletBackend, encode_image
from sim.render import project_mm
from sim.scenario import CameraSpec, load_scenario

CAMERAS_PER_WORLD = 4
POSES_MM = ((0.0, 0.0, 0.0), (0.0, 0.0, 60.0), (40.0, -30.0, 30.0), (-30.0, 40.0, 90.0))
"""Where the tool is tracked, from the hover goal."""
OTHER_REFINEMENTS = {"cornerSubPix": cv2.aruco.CORNER_REFINE_SUBPIX,
                     "unrefined": cv2.aruco.CORNER_REFINE_NONE}


def drawn_views(rng: np.random.Generator, at: np.ndarray, prefix: str) -> list[CameraSpec]:
    """Views on a shell around `at`: elevation 30..52 deg, azimuth -70..70 deg (the arm stands
    behind the scene), 800..1300 mm away, with drawn blur and sensor noise."""
    out = []
    for i in range(CAMERAS_PER_WORLD):
        el, az = np.radians(rng.uniform(30, 50)), np.radians(rng.uniform(-70, 70))
        d = rng.uniform(800, 1300)
        eye = at + d * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        out.append(CameraSpec(id=f"{prefix}c{i}", eye_mm=tuple(eye.round(1)),
                              look_at_mm=tuple((at + rng.normal(0, 30, 3)).round(1)),
                              fov_deg=float(rng.uniform(28, 40)), blur_px=float(rng.uniform(0, 1.0)),
                              pixel_noise=float(rng.uniform(0, 4))))
    return out


def frame(backend: PybulletBackend, cam: str) -> np.ndarray:
    data = encode_image(backend.render(cam), "jpeg")
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)


def measure(worlds: int, seed: int) -> dict[str, list]:
    base = load_scenario("apriltag")
    rng = np.random.default_rng(seed)
    rows: dict[str, list] = {k: [] for k in ("diag", "mean", "sigma", "quality", "lost", "ms", "where",
                                             *OTHER_REFINEMENTS)}
    others = {name: FiducialTracker(base.markers.dictionary, 0) for name in OTHER_REFINEMENTS}
    for name, tracker in others.items():
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = OTHER_REFINEMENTS[name]
        tracker.detector.setDetectorParameters(params)
    for w in range(worlds):
        at = np.array([590.0, 30.0, 90.0]) + rng.normal(0, 20, 3)
        views = drawn_views(rng, at, f"w{w}")
        backend = PybulletBackend(base.model_copy(update={"cameras": tuple(views)}), seed=seed + w)
        try:
            shift = np.r_[rng.uniform(-25, 25, 2), 0.0]
            backend.reset(seed=seed + w, target_mm=tuple(np.asarray(base.target.position_mm) + shift))
            goal = backend.goal_mm
            for pose in POSES_MM:
                for _ in range(4):  # the IK closes the rest in a few moves
                    backend.move(goal + pose - backend.tcp, now_s=time.monotonic() + 100 * w)
                poses = backend.marker_poses()
                assert poses is not None
                for cam in backend.camera_ids:
                    image = frame(backend, cam)
                    truths = project_mm(backend.cameras[cam], np.vstack([poses.tool_mm, poses.target_mm]))
                    for marker_id, truth in ((base.markers.tool_id, truths[0]),
                                             (base.markers.target_id, truths[1])):
                        tracker = FiducialTracker(base.markers.dictionary, marker_id)
                        t0 = time.perf_counter()
                        track = tracker.update(image)
                        rows["ms"].append(1000 * (time.perf_counter() - t0))
                        if not track.ok:
                            rows["lost"].append(f"{cam} id {marker_id}: {track.reason}")
                            continue
                        corners = tracker.last_corners
                        rows["diag"].append(np.subtract(track.position_px, truth))
                        rows["where"].append(f"{cam} pose {pose} id {marker_id}")
                        rows["mean"].append(corners.mean(axis=0) - truth)
                        rows["sigma"].append(track.noise_px)
                        rows["quality"].append(track.quality)
                        for name, other in others.items():
                            other.marker_id = marker_id
                            found = other.update(image).ok and other.last_corners is not None
                            rows[name].append(np.subtract(diagonal_centre(other.last_corners), truth)
                                              if found else np.full(2, np.nan))
        finally:
            backend.close()
    return rows


def summary(name: str, errors: list) -> str:
    e = np.asarray(errors, dtype=float)
    r = np.hypot(e[:, 0], e[:, 1])
    r = r[np.isfinite(r)]
    return (f"{name:<28} n {len(r):4d}  median {np.median(r):.3f}  p95 {np.percentile(r, 95):.3f}  "
            f"max {r.max():.3f} px")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", type=int, default=8)
    ap.add_argument("--seed", type=int, default=11)
    args = ap.parse_args()
    rows = measure(args.worlds, args.seed)
    tracks = len(rows["diag"]) + len(rows["lost"])
    print(f"{tracks} marker views ({args.worlds} worlds x {CAMERAS_PER_WORLD} drawn views x "
          f"{len(POSES_MM)} tool poses x 2 markers); lost {len(rows['lost'])}")
    for lost in rows["lost"][:10]:
        print("  lost:", lost)
    print(summary("diagonals, refined corners", rows["diag"]))
    print(summary("mean of refined corners", rows["mean"]))
    for name in OTHER_REFINEMENTS:
        print(summary(f"diagonals, {name}", rows[name]))
    e = np.asarray(rows["diag"])
    for k in np.argsort(-np.hypot(e[:, 0], e[:, 1]))[:3]:
        print(f"  largest: {np.hypot(*e[k]):.3f} px at {rows['where'][k]}, quality {rows['quality'][k]:.2f}")
    sigma = np.asarray(rows["sigma"])
    nees = ((e / sigma[:, None]) ** 2).sum(axis=1)
    print(f"stated sigma: median {np.median(sigma):.3f} px; 2D NEES {nees.mean():.2f} (2 when "
          f"calibrated), beyond 3 sigma per axis {np.mean(np.abs(e) > 3 * sigma[:, None]):.2%}")
    q = np.asarray(rows["quality"])
    r = np.hypot(e[:, 0], e[:, 1])
    for lo, hi in ((0.0, 0.6), (0.6, 0.8), (0.8, 1.01)):
        sel = (q >= lo) & (q < hi)
        if sel.any():
            print(f"  quality {lo:.1f}..{hi:.1f}: n {sel.sum():3d}, RMS per axis "
                  f"{np.sqrt((e[sel] ** 2).mean()):.3f} px, median radial {np.median(r[sel]):.3f} px")
    print(f"detection {np.median(rows['ms']):.1f} ms median per marker (whole frame)")
    # The stated error's constants: b0 + b1 (1 - quality) fitted to |error| per axis by least
    # squares on the squares (E e^2 = sigma^2), for agents.vision.fiducial.CENTRE_BIAS_PX.
    design = np.c_[np.ones_like(q), 1.0 - q]
    coef, *_ = np.linalg.lstsq(design, np.sqrt((e ** 2).mean(axis=1)), rcond=None)
    print(f"fit of |error| per axis = b0 + b1 (1 - quality): b0 {coef[0]:.3f}, b1 {coef[1]:.3f}")


if __name__ == "__main__":
    main()
