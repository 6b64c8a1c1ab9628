"""The spiral search's tries cover the disc they search, nearest first, within its radius."""

from __future__ import annotations

import numpy as np
import pytest

from sim.kinematic import KinematicWorld
from sim.scenario import load_scenario
from sim.search import SpiralSearch, spiral_offsets


@pytest.mark.parametrize(("radius", "pitch"), [(6.0, 2.5), (10.0, 2.5), (3.0, 2.5), (6.0, 1.0), (1.0, 2.5)])
def test_every_point_of_the_disc_lies_near_a_try(radius: float, pitch: float) -> None:
    tries = np.vstack([np.zeros((1, 2)), spiral_offsets(radius, pitch)])
    grid = np.stack(np.meshgrid(*[np.linspace(-radius, radius, 161)] * 2), -1).reshape(-1, 2)
    grid = grid[np.linalg.norm(grid, axis=1) <= radius]
    gap = np.min(np.linalg.norm(grid[:, None] - tries[None], axis=2), axis=1)
    assert gap.max() <= 0.8 * pitch


def test_the_tries_stay_in_the_radius_and_go_outwards() -> None:
    tries = spiral_offsets(6.0, 2.5)
    r = np.linalg.norm(tries, axis=1)
    assert r.max() <= 6.0 + 1e-9 and r[0] < 2.5 and np.all(np.diff(r) > -1e-9)


def test_no_search_and_bad_searches() -> None:
    assert spiral_offsets(0.0, 2.5).shape == (0, 2)
    with pytest.raises(ValueError):
        spiral_offsets(-1.0, 2.5)
    with pytest.raises(ValueError):
        spiral_offsets(5.0, 0.0)
    with pytest.raises(ValueError):
        SpiralSearch(radius_mm=50.0)


@pytest.mark.parametrize(("off_mm", "inserted"), [(4.0, True), (9.0, False)])
def test_the_kinematic_world_searches_as_the_rendered_one(off_mm: float, inserted: bool) -> None:
    """Beyond the 2 mm clearance, the kinematic peg goes in where a try of the scenario's search
    lies over the opening, and is blocked on the top where none does."""
    world = KinematicWorld(load_scenario(None))
    target = np.asarray(world.truth().target_mm)
    world.reset(start_mm=(target[0] + off_mm, target[1], target[2] + 50.0))
    out = world.insert(depth_mm=40.0, max_force_n=20.0)
    assert out.inserted is inserted, out
    assert ("found by the spiral search" if inserted else "found no hole") in out.reason
    assert out.lateral_offset_mm <= (2.0 if inserted else off_mm)
