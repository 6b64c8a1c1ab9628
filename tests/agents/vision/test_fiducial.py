"""Fiducial tracking: the projective centre, the tracker on drawn markers and on rendered ones."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from agents.vision.fiducial import FiducialTracker, diagonal_centre, quad_quality
from agents.vision.tracking import TrackCode
from agents.vision.view_tracker import view_tracker
from sim.fiducials import aruco_dictionary, marker_texture


def _homography(corners_to: np.ndarray, side: float) -> np.ndarray:
    square = np.array([[0, 0], [side, 0], [side, side], [0, side]], dtype=np.float32)
    return cv2.getPerspectiveTransform(square, corners_to.astype(np.float32))


def test_the_diagonals_cross_at_the_image_of_the_centre_and_the_mean_does_not() -> None:
    quad = np.array([[100.0, 100.0], [300.0, 120.0], [280.0, 200.0], [130.0, 260.0]])
    H = _homography(quad, 1.0)
    centre = cv2.perspectiveTransform(np.array([[[0.5, 0.5]]], np.float32), H)[0, 0]
    assert np.allclose(diagonal_centre(quad), centre, atol=1e-3)
    assert np.linalg.norm(quad.mean(axis=0) - centre) > 2.0
    assert quad_quality(np.array([[0, 0], [10, 0], [10, 10], [0, 10]])) == 1.0
    with pytest.raises(ValueError):
        diagonal_centre(np.array([[0, 0], [1, 0], [2, 0], [3, 0]]))


def _drawn(marker_id: int, quad: np.ndarray, noise: float, seed: int = 0) -> np.ndarray:
    """A 640x480 grey-background frame with the marker (and its quiet zone) warped onto `quad`
    (the black square's corners), with sensor noise."""
    dictionary = aruco_dictionary("apriltag_36h11")
    texture = marker_texture(dictionary, marker_id)
    cell = texture.shape[0] / 10  # 8 cells of marker and one of quiet zone each side
    inner = texture.shape[0] - 2 * cell
    src = np.array([[cell, cell], [cell + inner, cell], [cell + inner, cell + inner],
                    [cell, cell + inner]], np.float32)
    H = cv2.getPerspectiveTransform(src, quad.astype(np.float32))
    frame = np.full((480, 640), 90, np.uint8)
    warped = cv2.warpPerspective(texture, H, (640, 480), flags=cv2.INTER_AREA, borderValue=0)
    mask = cv2.warpPerspective(np.full_like(texture, 255), H, (640, 480), borderValue=0)
    frame = np.where(mask > 127, warped, frame).astype(np.float64)
    frame += np.random.default_rng(seed).normal(0, noise, frame.shape)
    return cv2.cvtColor(np.clip(frame, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)


def test_the_tracker_finds_its_id_at_the_projective_centre() -> None:
    quad = np.array([[250.3, 180.7], [330.1, 195.2], [322.8, 262.4], [240.6, 240.9]])
    image = _drawn(3, quad, noise=2.0)
    tracker = FiducialTracker("apriltag_36h11", 3)
    track = tracker.update(image)
    assert track.ok, track.reason
    assert np.linalg.norm(np.subtract(track.position_px, diagonal_centre(quad))) < 0.3
    assert 0.0 < track.quality < 1.0 and track.noise_px > 0 and track.bias_px == track.noise_px
    # Again from the prediction, in a window: the same point (the line fit sees the same edges).
    again = tracker.update(image, track.position_px)
    assert np.linalg.norm(np.subtract(again.position_px, track.position_px)) < 0.01
    other = FiducialTracker("apriltag_36h11", 4).update(image)
    assert not other.ok and other.code is TrackCode.NO_BLOB


def test_a_marker_cut_by_the_image_border_is_lost() -> None:
    quad = np.array([[-20.0, 200.0], [60.0, 200.0], [60.0, 280.0], [-20.0, 280.0]])
    track = FiducialTracker("apriltag_36h11", 3).update(_drawn(3, quad, noise=1.0))
    assert not track.ok


def test_a_marker_partly_hidden_is_lost_not_trusted() -> None:
    """A light card over a corner of the black border: the marker may still decode, but its
    corner would sit on the card's edge."""
    quad = np.array([[250.0, 180.0], [330.0, 190.0], [325.0, 262.0], [242.0, 250.0]])
    clean = _drawn(3, quad, noise=1.0)
    assert FiducialTracker("apriltag_36h11", 3).update(clean).ok
    covered = clean.copy()
    covered[176:186, 244:256] = 235  # decodes still: the corner's own cells are covered
    track = FiducialTracker("apriltag_36h11", 3).update(covered)
    assert not track.ok and track.code is TrackCode.QUALITY_DROP, track


def test_the_scenario_picks_marker_trackers() -> None:
    from sim.scenario import load_scenario

    s = load_scenario("apriltag")
    tracker = view_tracker(s.tracking, s.markers)
    assert tracker.tool_known and isinstance(tracker.target_tracker, FiducialTracker)
    colour = view_tracker(load_scenario("pybullet").tracking)
    assert not colour.tool_known
    with pytest.raises(ValueError, match="markers"):
        view_tracker(s.tracking, None)


def test_rendered_markers_are_tracked_at_their_true_projection() -> None:
    """The apriltag scenario's rendered views (JPEG, as the cell sends them): both markers found,
    each centre within 0.3 px of the true projection of the world's marker centre (the bench
    measures 0.2 px at worst over 191 drawn views)."""
    from sim.pybullet_backend import PybulletBackend, encode_image
    from sim.render import project_mm
    from sim.scenario import load_scenario

    s = load_scenario("apriltag")
    backend = PybulletBackend(s)
    try:
        poses = backend.marker_poses()
        assert poses is not None
        for cam in backend.camera_ids:
            data = encode_image(backend.render(cam), "jpeg")
            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            tracks = view_tracker(s.tracking, s.markers).update(image)
            truth = project_mm(backend.cameras[cam], np.vstack([poses.tool_mm, poses.target_mm]))
            for track, true_px in ((tracks.tool, truth[0]), (tracks.target, truth[1])):
                assert track is not None and track.ok, (cam, track)
                assert np.linalg.norm(np.subtract(track.position_px, true_px)) < 0.3, cam
    finally:
        backend.close()
