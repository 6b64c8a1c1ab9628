"""Trackers and motion detection on synthetic frames drawn with numpy and OpenCV."""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import numpy as np
import pytest

from agents.vision.circle_fit import fit_visible_circle
from agents.vision.frames import Seen, Sigma, measure, sigma_of, stated_noise_px
from agents.vision.motion_detect import MotionDetectionError, detect_moving_object
from agents.vision.tracking import (
    BallTracker,
    ColourSpec,
    FrozenInputDetector,
    ImageInputError,
    PositionNoise,
    Template,
    TemplateTracker,
    Track,
    TrackCode,
    search_windows,
)

WIDTH, HEIGHT = 640, 480
TOOL_BGR = (20, 120, 240)  # orange
TARGET_BGR = (230, 90, 20)  # blue
BACKGROUND_BGR = (95, 100, 105)


def blank(bgr: tuple[int, int, int] = BACKGROUND_BGR) -> np.ndarray:
    return np.full((HEIGHT, WIDTH, 3), bgr, np.uint8)


def cluttered(seed: int) -> np.ndarray:
    """Grey-ish rectangles plus a few saturated green and purple ones, away from tool/target hues."""
    rng = np.random.default_rng(seed)
    image = blank()
    for _ in range(40):
        x, y = int(rng.integers(0, WIDTH - 40)), int(rng.integers(0, HEIGHT - 40))
        w, h = (int(v) for v in rng.integers(10, 60, 2))
        grey = int(rng.integers(40, 200))
        tint = rng.integers(-15, 15, 3)
        colour = tuple(int(np.clip(grey + t, 0, 255)) for t in tint)
        cv2.rectangle(image, (x, y), (x + w, y + h), colour, -1)
    for colour in ((40, 170, 40), (160, 40, 150), (40, 170, 40)):
        x, y = int(rng.integers(0, WIDTH - 40)), int(rng.integers(0, HEIGHT - 40))
        cv2.rectangle(image, (x, y), (x + 25, y + 18), colour, -1)
    return image


def draw_disc(
    image: np.ndarray,
    centre: tuple[float, float],
    radius: float,
    bgr: tuple[int, int, int],
    shading: str = "radial",
    samples: int = 8,
) -> np.ndarray:
    """Anti-aliased shaded disc by supersampled coverage; `shading` is radial or along x."""
    cx, cy = centre
    x0, x1 = max(0, math.floor(cx - radius) - 1), min(image.shape[1], math.ceil(cx + radius) + 2)
    y0, y1 = max(0, math.floor(cy - radius) - 1), min(image.shape[0], math.ceil(cy + radius) + 2)
    sub = (np.arange(samples) + 0.5) / samples - 0.5
    ys = np.arange(y0, y1)[:, None, None, None] + sub[None, None, :, None]
    xs = np.arange(x0, x1)[None, :, None, None] + sub[None, None, None, :]
    inside = ((xs - cx) ** 2 + (ys - cy) ** 2) <= radius**2
    coverage = inside.mean(axis=(2, 3))[..., None]
    px = np.arange(x0, x1)[None, :] - cx
    py = np.arange(y0, y1)[:, None] - cy
    if shading == "radial":
        shade = 1.0 - 0.35 * np.clip((px**2 + py**2) / radius**2, 0, 1)
    else:
        along_x = 1.0 - 0.35 * np.clip((px + radius) / (2 * radius), 0, 1)
        shade = np.broadcast_to(along_x, coverage.shape[:2])
    colour = np.array(bgr, float)[None, None, :] * shade[..., None]
    roi = image[y0:y1, x0:x1].astype(float)
    image[y0:y1, x0:x1] = np.clip(roi * (1 - coverage) + colour * coverage + 0.5, 0, 255)
    return image


def noisy(image: np.ndarray, sigma: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.clip(image + rng.normal(0, sigma, image.shape), 0, 255).astype(np.uint8)


def rms(errors: list[float]) -> float:
    return float(np.sqrt(np.mean(np.square(errors))))


Maker = Callable[[tuple[float, float], int], np.ndarray]


def track_errors(
    tracker_for: Callable[[], BallTracker | TemplateTracker],
    frames: int = 40,
    seed: int = 1,
    make: Maker | None = None,
) -> list[float]:
    """Distances between tracked and true centres over random sub-pixel positions."""
    rng = np.random.default_rng(seed)
    errors = []
    for i in range(frames):
        centre = (float(rng.uniform(100, 540)), float(rng.uniform(100, 380)))
        image = make(centre, i) if make else draw_disc(blank(), centre, 11.0, TOOL_BGR)
        track = tracker_for().update(image, predicted=(centre[0] + 4.0, centre[1] - 3.0))
        assert track.ok, track.reason
        errors.append(math.dist(track.position_px, centre))
    return errors


TOOL_SPEC = ColourSpec.from_bgr(TOOL_BGR)


def test_ball_subpixel_accuracy_on_clean_frames() -> None:
    errors = track_errors(lambda: BallTracker(TOOL_SPEC))
    assert rms(errors) < 0.2


def test_ball_accuracy_with_clutter_noise_and_blur() -> None:
    def make(centre: tuple[float, float], i: int) -> np.ndarray:
        image = draw_disc(cluttered(i), centre, 11.0, TOOL_BGR)
        return noisy(cv2.GaussianBlur(image, (0, 0), 1.2), 8.0, i)

    errors = track_errors(lambda: BallTracker(TOOL_SPEC), make=make)
    assert rms(errors) < 0.3


def test_ball_accuracy_with_directional_shading() -> None:
    errors = track_errors(
        lambda: BallTracker(TOOL_SPEC),
        make=lambda centre, i: draw_disc(blank(), centre, 11.0, TOOL_BGR, shading="x"),
    )
    assert rms(errors) < 0.2


def test_a_shaded_blurred_ball_is_found_at_its_edge_not_at_its_threshold() -> None:
    """Shaded along x and blurred by 1.5 px, the ball's colour mask recedes on its dark side and
    its circle moves towards the lit one; the circle fitted again where the colour falls
    steepest does not. Measured on these 30 frames: 0.31 px RMS from the mask's outline, 0.16 px
    refined."""
    rng = np.random.default_rng(3)
    from_mask, refined = [], []
    for _ in range(30):
        centre = (float(rng.uniform(100, 540)), float(rng.uniform(100, 380)))
        image = cv2.GaussianBlur(draw_disc(blank(), centre, 11.0, TOOL_BGR, shading="x"), (0, 0), 1.5)
        track = BallTracker(TOOL_SPEC).update(image, predicted=(centre[0] + 3.0, centre[1] - 2.0))
        assert track.ok, track.reason
        refined.append(math.dist(track.position_px, centre))
        fit = fit_visible_circle(TOOL_SPEC.mask_bgr(image))
        assert fit is not None
        from_mask.append(math.dist(fit.centre, centre))
    assert rms(refined) < 0.2 and rms(refined) < 0.6 * rms(from_mask), (rms(refined), rms(from_mask))


def barrel(
    image: np.ndarray, k1: float = -0.25
) -> tuple[np.ndarray, Callable[[tuple[float, float]], tuple[float, float]]]:
    """Strong barrel distortion by remapping; returns the image and the forward point map."""
    h, w = image.shape[:2]
    cx, cy, f = (w - 1) / 2, (h - 1) / 2, float(w)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    xn, yn = (xs - cx) / f, (ys - cy) / f
    r2 = xn**2 + yn**2
    scale = 1 + k1 * r2
    distorted = cv2.remap(image, (xn / scale * f + cx).astype(np.float32),
                          (yn / scale * f + cy).astype(np.float32), cv2.INTER_LINEAR)

    def forward(point: tuple[float, float]) -> tuple[float, float]:
        # Invert the sampling map numerically: find d with d / (1 + k1 |d|^2) = u.
        u = np.array([(point[0] - cx) / f, (point[1] - cy) / f])
        d = u.copy()
        for _ in range(50):
            d = u * (1 + k1 * float(d @ d))
        return float(d[0] * f + cx), float(d[1] * f + cy)

    return distorted, forward


def test_ball_tracks_through_lens_distortion() -> None:
    centre = (520.3, 390.7)
    image, forward = barrel(draw_disc(blank(), centre, 12.0, TOOL_BGR))
    expected = forward(centre)
    assert math.dist(expected, centre) > 5  # the distortion is strong there
    track = BallTracker(TOOL_SPEC).update(image, predicted=expected)
    assert track.ok, track.reason
    assert math.dist(track.position_px, expected) < 0.6


def test_lost_when_the_object_leaves() -> None:
    tracker = BallTracker(TOOL_SPEC)
    assert tracker.update(draw_disc(blank(), (300.0, 200.0), 11.0, TOOL_BGR)).ok
    track = tracker.update(blank(), predicted=(300.0, 200.0))
    assert track.status == "lost" and track.code is TrackCode.NO_BLOB
    assert track.position_px is None and track.quality == 0.0


def test_partly_hidden_ball_keeps_its_centre_and_a_sliver_is_lost() -> None:
    tracker = BallTracker(TOOL_SPEC)
    first = tracker.update(draw_disc(blank(), (300.0, 200.0), 11.0, TOOL_BGR))
    assert first.ok and first.quality > 0.9
    hidden = draw_disc(blank(), (300.4, 200.0), 11.0, TOOL_BGR)
    cv2.rectangle(hidden, (280, 180), (297, 230), (60, 60, 60), -1)  # about a third hidden
    track = tracker.update(hidden, predicted=first.position_px)
    assert track.ok and math.dist(track.position_px, (300.4, 200.0)) < 1.0, track
    assert math.dist(track.position_px, (300.4, 200.0)) < 3 * track.noise_px, track
    assert track.quality < first.quality - 0.2 and track.noise_px > first.noise_px
    assert 0 < track.bias_px < track.noise_px
    sliver = draw_disc(blank(), (300.4, 200.0), 11.0, TOOL_BGR)
    cv2.rectangle(sliver, (280, 180), (307, 230), (60, 60, 60), -1)
    lost = tracker.update(sliver, predicted=first.position_px)
    assert lost.status == "lost" and lost.code is TrackCode.TOO_LITTLE_RIM, lost
    again = tracker.update(draw_disc(blank(), (301.0, 200.0), 11.0, TOOL_BGR), first.position_px)
    assert again.ok and again.quality > 0.9


def test_lost_when_touching_the_image_border() -> None:
    image = draw_disc(blank(), (5.0, 240.0), 11.0, TOOL_BGR)
    track = BallTracker(TOOL_SPEC).update(image, predicted=(8.0, 240.0))
    assert track.status == "lost" and track.code is TrackCode.AT_IMAGE_BORDER


def test_window_grows_on_miss_and_across_window_edge() -> None:
    image = draw_disc(blank(), (400.25, 300.5), 11.0, TOOL_BGR)
    far = BallTracker(TOOL_SPEC).update(image, predicted=(150.0, 100.0))
    assert far.ok and math.dist(far.position_px, (400.25, 300.5)) < 0.2
    # A prediction that puts the blob across the window edge still gives the full blob.
    edge = BallTracker(TOOL_SPEC, window=32).update(image, predicted=(400.25 + 18, 300.5))
    assert edge.ok and math.dist(edge.position_px, (400.25, 300.5)) < 0.2


def test_search_windows_grow_to_the_full_frame() -> None:
    windows = list(search_windows((480, 640, 3), (320.0, 240.0), 96))
    sizes = [x1 - x0 for x0, _, x1, _ in windows]
    assert sizes == sorted(sizes) and sizes[0] == 97
    assert windows[-1] == (0, 0, 640, 480)
    assert list(search_windows((480, 640, 3), (5000.0, -900.0), 96)) == [(0, 0, 640, 480)]


def test_red_spec_wraps_through_hue_zero() -> None:
    spec = ColourSpec.from_bgr((30, 30, 230))
    assert spec.hue_lo > spec.hue_hi
    for bgr in ((30, 30, 230), (60, 20, 230)):  # hue just below and just above zero
        track = BallTracker(spec).update(draw_disc(blank(), (200.3, 150.6), 10.0, bgr))
        assert track.ok and math.dist(track.position_px, (200.3, 150.6)) < 0.2


def test_template_tracker_subpixel_and_lost() -> None:
    template_frame = draw_disc(blank(), (300.0, 200.0), 11.0, TOOL_BGR)
    template = Template.from_bgr(template_frame[184:217, 284:317], anchor=(16.0, 16.0))
    errors = track_errors(lambda: TemplateTracker(template))
    assert rms(errors) < 0.15
    track = TemplateTracker(template).update(blank(), predicted=(300.0, 200.0))
    assert track.status == "lost" and track.code is TrackCode.LOW_SCORE


def test_template_tracker_in_clutter_and_noise() -> None:
    template_frame = draw_disc(blank(), (300.0, 200.0), 11.0, TOOL_BGR)
    template = Template.from_bgr(template_frame[184:217, 284:317], anchor=(16.0, 16.0))

    def make(centre: tuple[float, float], i: int) -> np.ndarray:
        return noisy(draw_disc(cluttered(i), centre, 11.0, TOOL_BGR), 8.0, i)

    errors = track_errors(lambda: TemplateTracker(template), make=make)
    assert rms(errors) < 0.2


def moving_scene(
    tool_at: tuple[float, float], seed: int, arm_x: float, green_under: bool = False
) -> np.ndarray:
    """Clutter, a static target, the tool and a grey arm bar that moves with it; optionally a
    green board behind the tool's start that the move uncovers."""
    image = cluttered(seed=7)
    if green_under:
        cv2.rectangle(image, (395, 120), (445, 240), (40, 170, 40), -1)
    draw_disc(image, (150.0, 330.0), 14.0, TARGET_BGR)
    cv2.rectangle(image, (round(arm_x) - 6, 0), (round(arm_x) + 6, round(tool_at[1]) - 12),
                  (150, 150, 150), -1)
    draw_disc(image, tool_at, 12.0, TOOL_BGR, shading="x")
    return noisy(image, 4.0, seed)


@pytest.mark.parametrize("shift", [(36.0, -12.0), (7.0, 3.0)])
def test_motion_detection_finds_the_moved_tool(shift: tuple[float, float]) -> None:
    start = (420.4, 210.7)
    moved = (start[0] + shift[0], start[1] + shift[1])
    before = moving_scene(start, seed=1, arm_x=start[0])
    after = moving_scene(moved, seed=2, arm_x=moved[0])
    learnt = detect_moving_object(before, after, exclude=ColourSpec.from_bgr(TARGET_BGR))
    assert math.dist(learnt.position_px, moved) < 1.0
    assert learnt.area_px == pytest.approx(math.pi * 12.0**2, rel=0.25)
    # What was learnt tracks the tool from then on, with both trackers.
    later = (moved[0] - 60.3, moved[1] + 40.2)
    frame = moving_scene(later, seed=3, arm_x=later[0])
    blob = BallTracker(learnt.spec).update(frame, later)
    assert blob.ok and math.dist(blob.position_px, later) < 0.6 and blob.quality > 0.7
    match = TemplateTracker(learnt.template).update(frame, later)
    assert match.ok and math.dist(match.position_px, later) < 1.0


def test_motion_detection_is_not_fooled_by_the_colour_it_uncovers() -> None:
    # More green is uncovered (behind the tool and the arm) than orange appears.
    start, moved = (420.0, 210.0), (470.0, 205.0)
    before = moving_scene(start, seed=1, arm_x=start[0], green_under=True)
    after = moving_scene(moved, seed=2, arm_x=moved[0], green_under=True)
    learnt = detect_moving_object(before, after)
    assert math.dist(learnt.position_px, moved) < 1.0


def table_scene(tool_at: tuple[float, float], arm: bool = True, seed: int = 0) -> np.ndarray:
    """A uniform brown table (saturated enough to count as colour), a wide grey arm, a red tool."""
    image = blank((64, 77, 89))
    x, y = round(tool_at[0]), round(tool_at[1])
    if arm:
        cv2.rectangle(image, (x - 20, 0), (x + 20, y - 10), (140, 140, 150), -1)
    draw_disc(image, tool_at, 10.0, (30, 30, 230))
    return noisy(image, 3.0, seed)


def test_motion_detection_on_a_uniform_coloured_table() -> None:
    # The arm uncovers and covers far more table than there is tool.
    before = table_scene((300.0, 260.0), seed=1)
    after = table_scene((345.5, 250.5), seed=2)
    learnt = detect_moving_object(before, after)
    assert math.dist(learnt.position_px, (345.5, 250.5)) < 1.0
    only_arm = table_scene((345.5, 250.5), seed=2)
    cv2.circle(only_arm, (345, 250), 14, (64, 77, 89), -1)
    bare_before = table_scene((300.0, 260.0), seed=1)
    cv2.circle(bare_before, (300, 260), 14, (64, 77, 89), -1)
    with pytest.raises(MotionDetectionError, match="background"):
        detect_moving_object(bare_before, only_arm)


def test_motion_detection_ignores_the_static_target_without_exclusion() -> None:
    before = moving_scene((420.0, 210.0), seed=1, arm_x=420.0)
    after = moving_scene((450.0, 200.0), seed=2, arm_x=450.0)
    learnt = detect_moving_object(before, after)
    assert math.dist(learnt.position_px, (450.0, 200.0)) < 1.0
    assert BallTracker(learnt.spec).update(after, predicted=(150.0, 330.0)).position_px != \
        pytest.approx((150.0, 330.0), abs=3.0)


def test_motion_detection_reports_no_motion_and_excluded_motion() -> None:
    frame = moving_scene((420.0, 210.0), seed=1, arm_x=420.0)
    with pytest.raises(MotionDetectionError, match="nothing moved"):
        detect_moving_object(frame, noisy(frame, 2.0, 5))
    target = ColourSpec.from_bgr(TARGET_BGR)
    only_target = draw_disc(frame.copy(), (190.0, 300.0), 14.0, TARGET_BGR)
    with pytest.raises(MotionDetectionError):
        detect_moving_object(frame, only_target, exclude=target)
    # Only the grey arm moved: nothing coloured moved.
    arm = frame.copy()
    cv2.rectangle(arm, (100, 0), (112, 150), (150, 150, 150), -1)
    with pytest.raises(MotionDetectionError, match="coloured"):
        detect_moving_object(frame, arm)


@pytest.mark.parametrize(
    "bad",
    [
        None,
        [[1, 2, 3]],
        np.zeros((480, 640, 3), np.float32),
        np.zeros((480, 640), np.uint8),
        np.zeros((480, 640, 4), np.uint8),
        np.zeros((0, 0, 3), np.uint8),
        np.zeros((4, 640, 3), np.uint8),
    ],
)
def test_garbage_images_raise_clear_errors(bad: object) -> None:
    good = blank()
    template = Template.from_bgr(draw_disc(blank(), (20.0, 20.0), 8.0, TOOL_BGR)[8:33, 8:33])
    calls = [
        lambda: BallTracker(TOOL_SPEC).update(bad),
        lambda: TemplateTracker(template).update(bad),
        lambda: detect_moving_object(good, bad),
        lambda: FrozenInputDetector().update(bad),
        lambda: Template.from_bgr(bad),
    ]
    for call in calls:
        with pytest.raises(ImageInputError, match=r"image|before|after|patch"):
            call()


def test_bad_predictions_specs_and_shapes_raise_clear_errors() -> None:
    image = blank()
    for predicted in ((math.nan, 3.0), (1.0, math.inf), ("a", "b"), (1.0,)):
        with pytest.raises(ImageInputError, match="predicted"):
            BallTracker(TOOL_SPEC).update(image, predicted=predicted)
    with pytest.raises(ValueError, match="hue_lo"):
        ColourSpec(hue_lo=200, hue_hi=10, sat_lo=0, val_lo=0)
    with pytest.raises(ValueError, match="reference colour"):
        ColourSpec.from_bgr((math.nan, 0, 0))
    with pytest.raises(ImageInputError, match="shape"):
        detect_moving_object(image, image[:240])
    with pytest.raises(ImageInputError, match="exclude"):
        detect_moving_object(image, image, exclude=np.zeros((3, 3), bool))
    with pytest.raises(ImageInputError, match="contrast"):
        Template.from_bgr(image[:20, :20])


def test_position_noise_estimates_the_jitter_of_a_static_target() -> None:
    rng = np.random.default_rng(3)
    noise = PositionNoise()
    assert noise.noise_px is None and noise.mean_px is None
    tracker = BallTracker(ColourSpec.from_bgr(TARGET_BGR))
    sigma = 0.8
    for _ in range(200):
        centre = (250.0 + rng.normal(0, sigma), 180.0 + rng.normal(0, sigma))
        noise.add(tracker.update(draw_disc(blank(), centre, 12.0, TARGET_BGR), (250.0, 180.0)))
    noise.add(Track.lost(TrackCode.NO_BLOB, "occluded"))
    assert noise.count == 200
    assert noise.noise_px == pytest.approx(sigma, rel=0.2)
    assert noise.mean_px == pytest.approx((250.0, 180.0), abs=0.2)


def test_frozen_input_detector() -> None:
    detector = FrozenInputDetector(frames=4)
    frame = noisy(blank(), 5.0, 1)
    assert [detector.update(frame) for _ in range(5)] == [False, False, False, True, True]
    assert detector.update(noisy(blank(), 5.0, 2)) is False
    with pytest.raises(ValueError):
        FrozenInputDetector(frames=1)


# --- rendered views nobody tuned: real PyBullet frames against the true projections ---------

def _robust_bench():  # the bench's scene making and truth, one copy of it
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).parents[3] / "bench" / "bench_tracking_robust.py"
    spec = importlib.util.spec_from_file_location("bench_tracking_robust", path)
    module = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_partly_hidden_ball_keeps_its_point_in_rendered_views() -> None:
    """Views from above at growing elevation: the wrist hides up to about half the ball. The
    point stays within 1.0 px of the projected centre (measured at most 0.38 px, where the
    centroid of what is visible was 5 px off at 55 % hidden), quality falls and the noise grows with the
    hidden share, and the track is kept. Rendering is deterministic (fixed seeds), so this
    cannot fail by chance."""
    bench = _robust_bench()
    results = bench.measure_views(bench.occlusion_views((20.0, 35.0, 50.0)))
    half = [r for r in results if r.occlusion <= 0.55]
    assert len(half) >= 7 and max(r.occlusion for r in half) > 0.45
    for r in half:
        assert r.tool_error_px is not None, (r.camera, r.tool_reason)
        assert r.tool_error_px < 1.0, r
    by_share = sorted(half, key=lambda r: r.occlusion)
    least, most = by_share[0], by_share[-1]
    assert most.tool_quality < least.tool_quality - 0.2, (least, most)
    assert most.tool_noise_px > least.tool_noise_px, (least, most)


def test_target_found_through_blur_and_in_drawn_rigs() -> None:
    """2 m in front with 2 px blur the target is found within 1.0 px at 15 and 50 deg elevation
    (measured 0.37 and 0.46; before the contrast search it was not found at all past 1 px blur), and in three
    rigs of four views drawn by sim.rigs within 1.25 px (measured at most 1.04). The tool, where it is
    tracked in those rigs (some views see the ball hidden by more than 80 %: lost, rightly),
    within 1.0 px (measured at most 0.41)."""
    bench = _robust_bench()
    for r in bench.measure_views(bench.target_views((15.0, 50.0), (2.0,))):
        assert r.target_error_px is not None and r.target_error_px < 1.0, r
    rigs = bench.measure_views(bench.rig_cameras(range(3)))
    for r in rigs:
        assert r.target_error_px is not None and r.target_error_px < 1.25, r
        if r.occlusion < 0.6:
            assert r.tool_error_px is not None and r.tool_error_px < 1.0, r
        if r.tool_error_px is None:
            assert r.occlusion > 0.75, r


def test_averaging_frames_shrinks_their_noise_but_not_their_bias() -> None:
    """A still object's bias repeats in every frame: the mean of 9 frames keeps it whole and
    shrinks only the frame noise by 3; the unit states the larger of tool's and target's."""
    assert sigma_of([(0.5, 0.3), (0.5, 0.3)]) == pytest.approx(Sigma(0.3, 0.4))
    assert sigma_of([(0.5, None)]) == pytest.approx(Sigma(0.0, 0.5))
    assert sigma_of([(None, None)]) is None
    frames = [Seen(i, i + 1, (10.0, 20.0), (30.0, 40.0), tool_noise_px=0.5, tool_bias_px=0.3,
                   target_noise_px=math.hypot(0.2, 0.15), target_bias_px=0.2) for i in range(9)]
    m = measure(frames, want=9, needs_target=True)
    tool = math.sqrt(0.3**2 + 0.4**2 / 9)
    assert m.tool_sigma.of_mean(9) == pytest.approx(tool)
    assert stated_noise_px(m, None) == pytest.approx(tool)
    # a target spread larger than its tracker's frame noise takes its place, over the frames
    assert stated_noise_px(m, 1.5) == pytest.approx(math.sqrt(0.2**2 + 1.5**2 / 9))
    assert stated_noise_px(m, None, floor_px=0.5) == 0.5
    # feature frames (no tracker figures): the spread alone, over the frames
    plain = measure([Seen(i, i + 1, (1.0, 2.0), (3.0, 4.0)) for i in range(4)], want=4, needs_target=True)
    assert stated_noise_px(plain, 2.0) == pytest.approx(1.0) and stated_noise_px(plain, None) is None


def test_stated_error_is_calibrated_on_rigs_it_was_not_fitted_on() -> None:
    """The tool's and the target's stated 1-sigma against their true errors on rigs drawn apart
    from those its constants were fitted on (bench HELD_OUT_SEEDS, fixed, so the renders and this
    test are deterministic): the 2D NEES of single frames and of each view's mean of its frames
    (with the figure the sensor unit states for that mean) within [0.8, 3.5] of the calibrated 2,
    and at most 3 % of axes beyond 3 sigma (a Gaussian has 0.27 %). Measured on the fitted set:
    see the bench's --calibrate output."""
    bench = _robust_bench()
    samples = bench.calibration_samples(bench.HELD_OUT_SEEDS[:3], frames=3)
    for tool in (True, False):
        c = bench.calibration(samples, tool=tool)
        assert c.frames >= 50 and c.means >= 20, c
        assert 0.8 <= c.frame_nees <= 3.5 and 0.8 <= c.mean_nees <= 3.5, (tool, c)
        assert c.frame_beyond_3 <= 0.03 and c.mean_beyond_3 <= 0.03, (tool, c)
