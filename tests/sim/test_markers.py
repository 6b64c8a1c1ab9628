"""Markers in the scenario and the rendered world: what the scenario check refuses, and where
the world says its markers are."""

from __future__ import annotations

import numpy as np
import pytest

from netfusion.errors import ConfigError
from sim.markers import marker_corners_local_mm, quad_obj, target_marker_mm, tool_marker_mm
from sim.scenario import MarkerSpec, load_scenario, parse_scenario


def _apriltag(**changes: object) -> dict:
    data = load_scenario("apriltag").model_dump(mode="json")
    for path, value in changes.items():
        *parents, leaf = path.split("__")
        node = data
        for key in parents:
            node = node[key]
        node[leaf] = value
    return data


def _refused(data: dict) -> str:
    with pytest.raises(ConfigError) as e:
        parse_scenario(data, "test.yaml")
    return str(e.value)


def test_the_goal_offset_must_be_the_markers() -> None:
    why = _refused(_apriltag(servo__goal_offset_mm=[0.0, 0.0, 60.0]))
    assert "servo.goal_offset_mm" in why and "[0.0, 0.0, 87.5]" in why


@pytest.mark.parametrize(("changes", "field"), [
    ({"markers": None}, "tracking.tool"),
    ({"markers__dictionary": "apriltag_99h1"}, "markers.dictionary"),
    ({"markers__target_id": 5000}, "markers.target_id"),
    ({"backend": "kinematic"}, "tracking.tool"),
])
def test_marker_tracking_without_usable_markers_is_refused(changes: dict, field: str) -> None:
    assert field in _refused(_apriltag(**changes))


def test_one_id_for_both_markers_is_refused() -> None:
    with pytest.raises(ValueError, match="differ"):
        MarkerSpec(tool_id=3, target_id=3)


def test_marker_points_follow_the_tool_and_turn_with_the_cube() -> None:
    spec = MarkerSpec(tool_offset_mm=(70.0, 0.0, 62.5), target_offset_mm=(70.0, 0.0, 0.0))
    assert np.allclose(tool_marker_mm(spec, np.array([500.0, 0.0, 100.0])), [570.0, 0.0, 162.5])
    turned = target_marker_mm(spec, np.array([550.0, 100.0, 60.0]), np.pi / 2)
    assert np.allclose(turned, [550.0, 170.0, 60.0])
    corners = marker_corners_local_mm(50.0)
    assert np.allclose(corners.mean(axis=0), 0.0) and np.allclose(np.ptp(corners, axis=0), [50, 50, 0])
    assert quad_obj(10.0).count("\nv ") == 3 and "vt 0 0" in quad_obj(10.0)
