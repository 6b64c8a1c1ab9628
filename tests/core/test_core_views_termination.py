"""Learnt views (RLS of the test-move projections, noise) and the termination criteria."""

from __future__ import annotations

import numpy as np
import pytest

from netfusion.errors import ConfigError
from netfusion.termination import Criterion, fired, parse_criterion
from netfusion.views import Views, ViewsConfig

rng = np.random.default_rng(3)


def test_rls_recovers_a_known_projection_and_needs_three_directions() -> None:
    F = rng.standard_normal((2, 2, 3)) * 30  # two cameras, (2 x 3) each
    views = Views.empty((), 2, ViewsConfig())
    seen = np.ones(2, dtype=bool)
    for k in range(3):
        c = np.eye(3)[k]
        assert not views.fit.learnt.any()  # fewer than three independent moves
        views = views.learn_motion(c, F @ c, seen, forgetting=1.0)
    assert views.fit.learnt.all()
    np.testing.assert_allclose(views.fit.projections, F, atol=1e-9)
    # later moves with noise keep the fit close and the noise averages out
    for _ in range(400):
        c = rng.standard_normal(3) * 0.5
        views = views.learn_motion(c, F @ c + rng.standard_normal((2, 2)), seen, forgetting=1.0)
    np.testing.assert_allclose(views.fit.projections, F, atol=0.2)


def test_a_view_that_was_not_seen_learns_nothing() -> None:
    views = Views.empty((), 2, ViewsConfig())
    for k in range(3):
        views = views.learn_motion(np.eye(3)[k], np.ones((2, 2)), np.array([True, False]), 1.0)
    assert views.fit.learnt.tolist() == [True, False]
    np.testing.assert_array_equal(views.fit.projections[1], 0.0)
    assert views.usable(np.array([True, True])).tolist() == [True, False]


def test_noise_is_the_targets_spread_shrunk_towards_the_prior() -> None:
    views = Views.empty((), 1, ViewsConfig(noise_prior_px2=5.0, noise_prior_dof=3.0, noise_floor_px2=0.01))
    seen = np.ones(1, dtype=bool)
    assert views.noise.variance_px2[0] == pytest.approx(5.0)
    for _ in range(5000):
        views = views.observe_target(np.array([[100.0, 50.0]]) + 3.0 * rng.standard_normal((1, 2)), seen)
    assert views.noise.variance_px2[0] == pytest.approx(9.0, rel=0.05)
    reported = views.report_noise(np.array([2.0]))
    assert reported.noise.variance_px2[0] == 2.0
    assert reported.report_noise(np.array([np.nan])).noise.variance_px2[0] == 2.0


def _fire(c: Criterion, motion: list[float], moves: list[float], est=None, sigma=None) -> list[bool]:
    n = len(moves)
    return fired(
        c,
        image_motion_px=np.asarray(motion, float),
        move_mm=np.asarray(moves, float),
        estimate_mm=np.asarray(est if est is not None else [np.inf] * n, float),
        sigma_mm=np.asarray(sigma if sigma is not None else [np.inf] * n, float),
    ).tolist()


def test_d2_fires_when_the_image_motion_is_small_but_not_after_a_test_move() -> None:
    c = parse_criterion("5px")
    assert _fire(c, [np.nan, 9.0, 4.9, 6.0], [np.nan, 1.0, 1.0, 1.0]) == [False, False, True, False]


def test_d3_needs_three_short_moves_in_a_row() -> None:
    c = parse_criterion("3mm")
    moves = [np.nan, 2.0, 2.0, 2.0, 5.0, 1.0, 1.0, 1.0]
    nan = [np.nan] * len(moves)
    assert _fire(c, nan, moves) == [False, False, False, True, False, False, False, True]
    assert not any(_fire(c, nan, [np.nan, 2.0, 2.0]))


def test_combined_criterion_fires_when_either_part_fires() -> None:
    both, d2, d3 = parse_criterion("5px|5mm"), parse_criterion("5px"), parse_criterion("5mm")
    motion = [np.nan, 9.0, 9.0, 9.0, 4.0]
    moves = [np.nan, 4.0, 4.0, 4.0, 9.0]
    assert _fire(d2, motion, moves) == [False, False, False, False, True]
    assert _fire(d3, motion, moves) == [False, False, False, True, False]
    assert _fire(both, motion, moves) == [False, False, False, True, True]


def test_estimate_criterion_needs_the_estimate_and_its_sigma_below_the_bound() -> None:
    c = parse_criterion("est1.5mm")
    nan = [np.nan] * 3
    assert _fire(c, nan, nan, est=[1.0, 1.0, 2.0], sigma=[2.0, 1.0, 1.0]) == [False, True, False]


def test_parse_criterion_reads_the_paper_names() -> None:
    c = parse_criterion("5px | 5mm", max_iterations=50)
    assert (c.d2_px, c.d3_mm, c.estimate_mm, c.max_iterations) == (5.0, 5.0, None, 50)
    assert c.name == "5px|5mm"
    assert parse_criterion("est1.5mm").name == "est1.5mm"
    assert parse_criterion(parse_criterion("2px|3mm|est1mm").name) == parse_criterion("2px|3mm|est1mm")


@pytest.mark.parametrize("text", ["", "5", "5 parsecs", "est2px", "0px", "5px|0mm", "-3mm", "nanmm"])
def test_parse_criterion_refuses_what_it_cannot_read(text: str) -> None:
    with pytest.raises(ConfigError, match="criterion"):
        parse_criterion(text)
