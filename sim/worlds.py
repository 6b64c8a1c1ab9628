"""The world of a scenario: the one choice of backend, for the sim agent and the conformance kit."""

from __future__ import annotations

from sim.contract import World
from sim.kinematic import KinematicWorld
from sim.scenario import Scenario


def make_world(scenario: Scenario) -> World:
    """The scenario's backend (PyBullet is imported only when a scenario asks for it)."""
    if scenario.backend == "pybullet":
        from sim.pybullet_backend import PybulletBackend

        return PybulletBackend(scenario)
    return KinematicWorld(scenario)
