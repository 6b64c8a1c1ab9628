"""The target marker's centre where its rim is drawn unevenly: a thin rim falls on the pixel grid
a pixel thicker on one side than the other, and blur lowers its thin sides' peaks."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

import agents.vision.view_tracker as view_tracker
from agents.vision.view_tracker import colour_spec, hue_direction, marker_contrast
from sim.scenario import load_scenario

RIM_BGR = (30, 200, 220)  # yellow
CUBE_BGR = (200, 40, 20)  # blue
SUPER = 8  # drawn at 8x and averaged down: each pixel the share of it that the rim covers


def unequal_rim(centre: tuple[float, float], half_px: float, left_px: float, side_px: float,
                blur_px: float, aspect: float = 0.5) -> np.ndarray:
    """A square rim seen obliquely (`aspect` as tall as wide; 1: head-on), its outer edge centred
    at `centre` (96 x 96 px window); its left side `left_px` wide, the others `side_px`."""
    size = 96 * SUPER
    big = np.full((size, size, 3), CUBE_BGR, np.uint8)
    cx, cy, h = centre[0] * SUPER, centre[1] * SUPER, half_px * SUPER
    v = h * aspect

    def box(x0: float, y0: float, x1: float, y1: float, bgr: tuple[int, int, int]) -> None:
        # coarse pixel i (centre i) covers fine pixels SUPER i .. SUPER i + SUPER - 1: coarse x is
        # the fine boundary SUPER x + SUPER / 2
        off = SUPER / 2
        cv2.rectangle(big, (round(x0 + off), round(y0 + off)), (round(x1 + off) - 1, round(y1 + off) - 1),
                      bgr, cv2.FILLED)

    box(cx - h, cy - v, cx + h, cy + v, RIM_BGR)
    side = side_px * SUPER
    box(cx - h + left_px * SUPER, cy - v + side, cx + h - side, cy + v - side, (40, 30, 20))  # the opening
    small = cv2.resize(big, (96, 96), interpolation=cv2.INTER_AREA)
    return cv2.GaussianBlur(small, (0, 0), blur_px)


def centres(aspect: float) -> list[tuple[tuple[float, float], tuple[float, float]]]:
    """(true centre, found centre) of 30 rims thicker on the left, blurred by 0.6-1.4 px."""
    direction = hue_direction(colour_spec(load_scenario("pybullet").tracking.target_colour))
    rng = np.random.default_rng(5)
    out = []
    for _ in range(30):
        centre = (float(rng.uniform(44, 52)), float(rng.uniform(44, 52)))
        image = unequal_rim(centre, 8.0, 3.0, 1.5, float(rng.uniform(0.6, 1.4)), aspect)
        found = marker_contrast(image, direction)
        assert found is not None
        out.append((centre, found.centre))
    return out


def rms_u(pairs: list[tuple[tuple[float, float], tuple[float, float]]]) -> float:
    return math.sqrt(float(np.mean([(found[0] - true[0]) ** 2 for true, found in pairs])))


@pytest.mark.parametrize("aspect", [0.5, 1.0], ids=["oblique", "head-on"])
def test_a_rim_drawn_thicker_on_one_side_is_centred_by_its_outer_edge(
    monkeypatch: pytest.MonkeyPatch, aspect: float,
) -> None:
    """The outer square is where it is however wide the rim's sides are. Found along rays at
    half of each ray's own peak, its centre is 0.11 px RMS off across the rim seen obliquely and
    0.13 px head-on (these 30 frames each; the thin side's half-peak still lies a little further
    out, as blur widens a line narrower than itself); the filled outline of one threshold for the
    whole marker is 0.16 and 0.17 px off. Seen obliquely, the outline's centre is kept along the
    rim's short axis, where the near and far sides differ: it moves by at most 0.01 px there, as
    the outline's axes tilt with its pixels."""
    refined = centres(aspect)
    monkeypatch.setattr(view_tracker, "edge_centre", lambda *args: None)
    outline = centres(aspect)
    rms = (rms_u(refined), rms_u(outline))
    assert rms[0] < 0.15 and rms[0] < 0.85 * rms[1], rms
    if aspect < view_tracker.ROUND_FROM:
        moved = max(abs(a[1][1] - b[1][1]) for a, b in zip(refined, outline, strict=True))
        assert moved < 0.02, moved
