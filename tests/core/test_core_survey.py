"""The survey for a target named in one view: its moves, the views' fits, what is left after."""

from __future__ import annotations

import numpy as np

from netfusion.epipolar import cropped
from netfusion.projective import _project
from netfusion.survey import search_verdict, survey_fits, survey_moves
from sim.scenario import SURVEY_MM
from tests.core.test_core_epipolar import P1, P2


def test_the_survey_visits_its_positions_and_comes_back() -> None:
    moves = survey_moves(SURVEY_MM)
    visited = np.cumsum(moves, axis=0)
    assert np.allclose(visited[:-1], SURVEY_MM)
    assert np.allclose(visited[-1], 0.0)  # the servo starts where the task did
    assert len(survey_moves([(0.0, 0.0, 0.0), (1.0, 0.0, 0.0)])) == 2  # no zero move


def test_each_view_with_enough_samples_gets_its_fit() -> None:
    rng = np.random.default_rng(3)
    start = np.array([470.0, -60.0, 300.0])  # the fits' frame is the tool point's start
    points = np.array([(0.0, 0.0, 0.0), *SURVEY_MM])
    samples = {cam: [(p, _project(P, start + p) + rng.normal(0, 0.1, 2)) for p in points]
               for cam, P in (("cam0", P1), ("cam1", P2))}
    samples["cam2"] = samples["cam1"][:5]  # a view that saw the tool at too few stops
    fits = survey_fits(samples, min_samples=8, min_spread_mm=5.0)
    assert set(fits) == {"cam0", "cam1"}
    probe = np.array([80.0, 160.0, -240.0])  # where the target lies from the start
    assert np.linalg.norm(fits["cam1"].project(probe) - _project(P2, start + probe)) < 2.0


def test_a_cropped_projection_gives_the_crops_pixels() -> None:
    X = np.array([520.0, 80.0, 60.0])
    assert np.allclose(_project(cropped(P1, (59, 19)), X), _project(P1, X) - (59, 19))


def test_the_task_goes_on_with_the_views_that_found_it() -> None:
    v = search_verdict("cam0", {"cam1": "", "cam2": "target_not_found: best match 0.41 below 0.6"}, 2)
    assert v.keep == ("cam0", "cam1") and v.ended is None
    v = search_verdict("cam0", {"cam1": "no pinhole fit", "cam2": "best match 0.41"}, 2)
    assert v.keep == ("cam0",)
    assert "found in 0 other view(s)" in v.ended and "cam1: no pinhole fit" in v.ended
    assert "no other view" in search_verdict("cam0", {}, 2).ended
