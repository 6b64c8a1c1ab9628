"""The Franka Panda of the rendered cell: the manufacturer's DH model against PyBullet's link
frame, Cartesian moves by IK, the guarded insertion, and the scenario's reach check."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace

import numpy as np
import pybullet as p
import pytest

from netfusion.errors import ConfigError
from protocol.robot import InsertCode
from sim.panda import PandaSpec, panda_urdf, reach_refusal
from sim.pybullet_backend import world_config
from sim.scenario import load_scenario, parse_scenario
from sim.world import PybulletWorld

SHIPPED = load_scenario("panda")


@pytest.fixture(scope="module")
def world() -> Iterator[PybulletWorld]:
    w = PybulletWorld(replace(world_config(SHIPPED), renderer="tiny"))
    yield w
    w.close()


def test_the_shipped_scenario_has_the_panda(world: PybulletWorld) -> None:
    assert SHIPPED.robot.arm == "panda" and world.kin.name == "panda"
    assert p.getNumJoints(world.arm, physicsClientId=world.client) == 14  # 7 arm + fixed links
    movable = [i for i in range(14)
               if p.getJointInfo(world.arm, i, physicsClientId=world.client)[2] != p.JOINT_FIXED]
    assert movable == list(range(7))  # the fingers are fixed, closed on the tool's shank
    np.testing.assert_allclose(world.tcp_mm(), SHIPPED.robot.start_mm, atol=0.01)


def test_dh_forward_kinematics_matches_the_pybullet_link_frame(world: PybulletWorld) -> None:
    """Franka's modified DH table, the flange and the tool give the TCP link's pose (PyBullet
    computes in float32: a few tenths of a micrometre)."""
    spec, rng = world.kin, np.random.default_rng(7)
    for _ in range(20):
        q = rng.uniform(spec.lower_rad, spec.upper_rad)
        for i in range(7):
            p.resetJointState(world.arm, i, q[i], physicsClientId=world.client)
        state = p.getLinkState(world.arm, world.tcp_link, computeForwardKinematics=True,
                               physicsClientId=world.client)
        pose = spec.forward_kinematics(q)
        np.testing.assert_allclose(pose[:3, 3], state[4], atol=1e-6)
        rot = np.reshape(p.getMatrixFromQuaternion(state[5]), (3, 3))
        np.testing.assert_allclose(pose[:3, :3], rot, atol=1e-6)
    world.reset()


@pytest.mark.parametrize("move", [(30.0, 0.0, 0.0), (0.0, -25.0, 10.0), (100.0, 50.0, -80.0)])
def test_moves_are_accurate_and_report_odometry(world: PybulletWorld, move: tuple) -> None:
    world.reset()
    before = np.asarray(world.tcp_mm())
    out = world.move(move)
    assert out.accepted and out.reason == "", out
    np.testing.assert_allclose(out.executed_mm, move, atol=0.02)
    np.testing.assert_allclose(out.tcp_mm, before + move, atol=0.02)  # the DH model's odometry
    np.testing.assert_allclose(world.tcp_mm(), out.tcp_mm, atol=1e-3)


def _above_hole(world: PybulletWorld, offset_x_mm: float) -> None:
    world.reset()
    goal = np.add(world.hole_mm(), (offset_x_mm, 0.0, SHIPPED.render.hover_mm))
    assert world.move(goal - np.asarray(world.tcp_mm())).accepted
    assert np.linalg.norm(np.subtract(world.tcp_mm(), goal)) < 0.05


@pytest.mark.parametrize("offset_x_mm, code", [(0.0, InsertCode.INSERTED),
                                               (1.5, InsertCode.INSERTED),
                                               (10.0, InsertCode.BLOCKED)])
def test_the_guarded_insertion_as_the_pumas(world: PybulletWorld, offset_x_mm: float,
                                            code: InsertCode) -> None:
    """Within the 2 mm clearance the peg goes down the 30 mm hole to its floor; on the rim it
    stops on the top; never pressing more than twice the guard, the peg still pointing down."""
    _above_hole(world, offset_x_mm)
    out = world.insert(max_depth_mm=SHIPPED.insert_depth_mm, max_force_n=SHIPPED.insert_force_n)
    assert out.code is code, out
    want = world.config.cube.hole_depth_mm if code is InsertCode.INSERTED else 0.0
    assert out.depth_mm == pytest.approx(want, abs=0.5)
    assert 0 < out.peak_force_n <= 2 * SHIPPED.insert_force_n, out
    state = p.getLinkState(world.arm, world.tcp_link, physicsClientId=world.client)
    z_axis = np.reshape(p.getMatrixFromQuaternion(state[5]), (3, 3))[:, 2]
    assert z_axis @ (0, 0, -1) > np.cos(np.radians(0.5))


def test_a_start_out_of_the_pandas_reach_is_refused() -> None:
    data = SHIPPED.model_dump(mode="json")
    data["robot"].update(start_mm=[840.0, 400.0, 600.0])
    with pytest.raises(ConfigError, match=r"robot.start_mm: the start .* out of the Panda's reach"):
        parse_scenario(data, "far.yaml")
    assert "base axis" in reach_refusal((60.0, 0.0, 200.0))
    assert reach_refusal(SHIPPED.robot.start_mm) == ""


def test_a_urdf_without_the_fingers_is_refused() -> None:
    with pytest.raises(ValueError, match="no prismatic joint panda_finger_joint1"):
        panda_urdf("<robot></robot>", "meshes", PandaSpec())
