"""Both worlds keep the one contract (sim.contract.World) and behave the same on the same moves:
executed displacement, refusals with their codes at the envelope's limits, and a reset that gives
a fresh world id and the start pose."""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest

from protocol.faults import FaultLevel
from protocol.robot import InsertCode, MoveRefusal
from sim.contract import EncodedFrame, Features, World
from sim.kinematic import KinematicWorld
from sim.pybullet_backend import PybulletBackend
from tests.sim.test_envelope import MAX_STEP_MM, RATE_HZ, tight_scenario

SCENARIO = tight_scenario("pybullet")
"""The rendered cell's scenario with an envelope of 100 mm around its start: every limit is near."""
START = np.asarray(SCENARIO.robot.start_mm)
PERIOD_S = 1.0 / RATE_HZ
MOVES = [(30.0, 0.0, 0.0), (0.0, -25.0, 10.0), (-20.0, 20.0, -25.0), (0.0, 0.0, 39.0)]
"""Inside the step limit and the box; the last alone, from the start, ends 11 mm below the box's
top face."""


@pytest.fixture(scope="module", params=["kinematic", "pybullet"])
def world(request: pytest.FixtureRequest) -> Iterator[World]:
    w: World = (KinematicWorld(SCENARIO) if request.param == "kinematic"
                else PybulletBackend(SCENARIO))
    yield w
    w.close()


class Clock:
    """Command times far enough apart for the rate limit, unless asked otherwise. The rendered
    world counts the period from the end of a move, adding what the move took in real time, so
    the default step adds the real time since the last command too: on a loaded machine a
    rendered move can take longer than a period."""

    def __init__(self) -> None:
        self.now_s = 1000.0
        self._last = time.perf_counter()

    def later(self, by_s: float | None = None) -> float:
        real = time.perf_counter()
        self.now_s += (2 * PERIOD_S + real - self._last) if by_s is None else by_s
        self._last = real
        return self.now_s


def test_both_worlds_keep_the_contract(world: World) -> None:
    assert isinstance(world, World)
    assert world.camera_ids == tuple(c.id for c in SCENARIO.cameras)
    seen = world.observe(world.camera_ids[0])
    if world.fault_level is FaultLevel.FEATURES:
        assert isinstance(seen, Features) and seen.tool_px is not None
    else:
        assert world.fault_level is FaultLevel.IMAGE
        assert isinstance(seen, EncodedFrame) and seen.data  # a picture, encoded
    assert (seen.width, seen.height) == (SCENARIO.cameras[0].width, SCENARIO.cameras[0].height)


def test_same_moves_execute_the_same(world: World) -> None:
    first = world.reset(seed=1)
    np.testing.assert_allclose(first.tool_mm, START, atol=0.01)
    clock, expected = Clock(), START.copy()
    for move in MOVES:
        out = world.move(move, now_s=clock.later())
        expected += move
        assert out.accepted and out.refusal is None and out.reason == "", out
        np.testing.assert_allclose(out.executed_mm, move, atol=0.05)
        np.testing.assert_allclose(out.tcp_mm, expected, atol=0.05)  # odometry
        np.testing.assert_allclose(world.truth().tool_mm, expected, atol=0.05)


@pytest.mark.parametrize("move, why", [
    ((MAX_STEP_MM / np.sqrt(3) + 0.5,) * 3, f"exceeds the limit of {MAX_STEP_MM:.1f} mm"),
    ((0.0, 0.0, 15.0), "outside the workspace box"),  # from 11 mm below the top face
    ((0.0, 0.0, -MAX_STEP_MM), None),  # inside: taken, then back up
    ((float("nan"), 0.0, 0.0), "must be a finite 3-vector"),
    ("up", "is not numeric"),
])
def test_limits_are_refused_with_their_code(world: World, move: object, why: str | None) -> None:
    world.reset()
    clock = Clock()
    assert world.move(MOVES[-1], now_s=clock.later()).accepted  # near the top face
    here = world.truth().tool_mm
    out = world.move(move, now_s=clock.later())
    if why is None:
        assert out.accepted, out
        assert world.move(tuple(-x for x in move), now_s=clock.later()).accepted
    else:
        assert not out.accepted and out.refusal is MoveRefusal.LIMITS, out
        assert out.reason.startswith("refused: ") and why in out.reason, out.reason
        assert out.executed_mm == (0.0, 0.0, 0.0) and out.retry_after_s == 0.0
        np.testing.assert_allclose(out.tcp_mm, here, atol=1e-3)
    np.testing.assert_allclose(world.truth().tool_mm, here, atol=0.05)


def test_too_fast_is_refused_with_the_wait(world: World) -> None:
    world.reset()
    clock = Clock()
    started = time.perf_counter()
    assert world.move((5.0, 0.0, 0.0), now_s=clock.later()).accepted
    took_s = time.perf_counter() - started
    here = world.truth().tool_mm
    out = world.move((-5.0, 0.0, 0.0), now_s=clock.later(0.25 * PERIOD_S))
    assert not out.accepted and out.refusal is MoveRefusal.RATE, out
    assert f"faster than {RATE_HZ:g} per second" in out.reason
    # Three quarters of the period are left to wait; the rendered world counts the period from
    # the end of its move, so it adds what the move took.
    assert 0.75 * PERIOD_S - 1e-9 <= out.retry_after_s <= 0.75 * PERIOD_S + took_s, out
    np.testing.assert_allclose(world.truth().tool_mm, here, atol=1e-6)
    assert world.move((-5.0, 0.0, 0.0), now_s=clock.later(PERIOD_S + out.retry_after_s)).accepted


def test_reset_gives_a_fresh_world_at_the_start(world: World) -> None:
    before = world.reset()
    clock = Clock()
    for move in MOVES[:2]:
        assert world.move(move, now_s=clock.later()).accepted
    assert np.linalg.norm(np.subtract(world.truth().tool_mm, START)) > 10.0
    fresh = world.reset()
    assert fresh.world_id != before.world_id and fresh == world.truth()
    np.testing.assert_allclose(fresh.tool_mm, START, atol=0.01)
    assert fresh.target_mm == before.target_mm and fresh.goal_mm == before.goal_mm
    assert not fresh.peg_inserted
    # The rate clock is the fresh world's: a move at once is taken.
    assert world.move(MOVES[0], now_s=0.0).accepted


def test_a_bad_insertion_is_refused_alike(world: World) -> None:
    world.reset()
    for depth, force in ((0.0, 20.0), (10.0, float("inf")), (500.0, 20.0)):
        out = world.insert(depth_mm=depth, max_force_n=force)
        assert out.code is InsertCode.REFUSED and not out.inserted, out
        assert out.reason.startswith("refused: ") and out.depth_mm == 0.0
        np.testing.assert_allclose(out.tcp_mm, START, atol=0.01)
