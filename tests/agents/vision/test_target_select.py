"""A target named in one rendered view, found in the others along the epipolar line."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from agents.vision.target_select import Named, cut_patch, find_from_patch, find_in_view, margin_px
from netfusion.projective import fit_projective


def test_a_box_names_its_centre() -> None:
    named = Named.in_box("cam0", (100, 50, 141, 81))
    assert named.pixel == (120.0, 65.0)
    with pytest.raises(ValueError):
        Named.in_box("cam0", (100, 50, 102, 81))
    assert Named.at_pixel("cam0", (10.4, 20.6), half_px=5).box == (5, 16, 16, 27)


def test_the_hole_named_in_one_view_is_found_in_the_others() -> None:
    """The apriltag scenario's views, rendered and JPEG-coded; each view's projection fitted to
    nine tool positions whose images are the true projections with 0.1 px noise (what the
    fiducial tracker achieves); the hole centre named in cam0 is found in cam1 and cam2 within
    1 px of its true projection (bench/bench_target_selection.py measures it over drawn views
    with fits learnt from tracked images)."""
    from sim.pybullet_backend import PybulletBackend, encode_image
    from sim.render import project_mm
    from sim.scenario import load_scenario

    s = load_scenario("apriltag")
    backend = PybulletBackend(s)
    try:
        backend.move((0.0, -120.0, 80.0), now_s=10.0)  # the tool out of the way
        images = {}
        for cam in backend.camera_ids:
            data = encode_image(backend.render(cam), "jpeg")
            images[cam] = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        rng = np.random.default_rng(5)
        tcp = np.asarray(backend.goal_mm) + rng.uniform(-30, 30, (9, 3)) + (0.0, 0.0, 60.0)
        offset = np.asarray(s.markers.tool_offset_mm)  # the tracked point, unknown to the fit
        fits = {}
        for cam in backend.camera_ids:
            pixels = project_mm(backend.cameras[cam], tcp + offset) + rng.normal(0, 0.1, (9, 2))
            fit = fit_projective(tcp, pixels, min_samples=8, min_spread_mm=5.0)
            assert fit is not None
            fits[cam] = fit.matrix
        hole = np.asarray(backend.world.hole_mm())[None]
        truth = {cam: project_mm(backend.cameras[cam], hole)[0] for cam in backend.camera_ids}
        box = (np.array([0.0, -600.0, -200.0]), np.array([1000.0, 600.0, 800.0]))
        named = Named.at_pixel("cam0", tuple(truth["cam0"]))
        # What the cell sends: the named view's patch around the box, not the whole view.
        patch = cut_patch(images["cam0"], named, margin_px(named.box))
        assert patch.image.shape == (123, 123)
        for other in ("cam1", "cam2"):
            found = find_in_view(images["cam0"], named, fits["cam0"], images[other], fits[other], box)
            assert found.ok, found.reason
            assert np.linalg.norm(np.subtract(found.pixel, truth[other])) < 1.0, other
            assert abs(found.line_px) < 2.0
            from_patch = find_from_patch(patch, named, fits["cam0"], images[other], fits[other], box)
            assert from_patch.ok and np.allclose(from_patch.pixel, found.pixel, atol=1e-6), other
        # A volume the ray misses: not found, and said why (the unit's TARGET_NOT_FOUND).
        far = (np.array([5000.0, 5000.0, 5000.0]), np.array([5100.0, 5100.0, 5100.0]))
        missed = find_from_patch(patch, named, fits["cam0"], images["cam1"], fits["cam1"], far)
        assert not missed.ok and "misses" in missed.reason
    finally:
        backend.close()


def test_a_unit_of_a_named_target_does_not_track_it() -> None:
    """Even where the scenario's colour is in the picture: the named pixel stands in for it."""
    from agents.vision.tracking import TrackCode
    from agents.vision.view_tracker import view_tracker
    from sim.scenario import TrackingSpec

    image = np.zeros((120, 160, 3), np.uint8)
    cv2.circle(image, (80, 60), 12, (0, 220, 255), -1)  # a yellow rim's colour (BGR)
    assert view_tracker(TrackingSpec()).update(image).target.ok
    untracked = view_tracker(TrackingSpec(), track_target=False).update(image).target
    assert not untracked.ok and untracked.code is TrackCode.NOT_TRACKED
