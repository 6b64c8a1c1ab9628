"""Random camera rigs: the draw is a pure function of (scenario, seed, run index), every drawn view
passes the scenario's own checks and sees the target and the tool's working box, within ranges."""

from __future__ import annotations

import numpy as np
import pytest

from netfusion.errors import ConfigError
from sim.pybullet_backend import camera_config
from sim.render import project_mm
from sim.rigs import (
    RandomViews,
    checked_points,
    draw_views,
    focal_px,
    pose_of,
    with_drawn_views,
)
from sim.scenario import Scenario, parse_scenario, refusals, shipped_scenario, view_refusal


def random(name: str, **ranges: object) -> Scenario:
    data = shipped_scenario(name).model_dump(mode="json")
    data["cameras"] = []
    data["random_views"] = {"count": 4, **ranges}
    return parse_scenario(data, "test")


@pytest.fixture(params=["pybullet", "default"])
def scenario(request: pytest.FixtureRequest) -> Scenario:
    return random(request.param)


def test_the_draw_depends_only_on_scenario_seed_and_run_index(scenario: Scenario) -> None:
    a = draw_views(scenario, 5, 3)
    assert a == draw_views(scenario, 5, 3)
    assert a != draw_views(scenario, 5, 4) and a != draw_views(scenario, 6, 3)
    assert [c.id for c in a] == ["cam0", "cam1", "cam2", "cam3"]
    moved = scenario.model_copy(update={"target": scenario.target.model_copy(
        update={"position_mm": tuple(np.add(scenario.target.position_mm, (10.0, 0.0, 0.0)))})})
    assert draw_views(moved, 5, 3) != a  # the shell follows the scene


def test_every_drawn_view_passes_the_scenarios_checks_and_sees_the_scene(scenario: Scenario) -> None:
    rv = scenario.random_views
    assert rv is not None
    points = checked_points(scenario)
    for index in range(20):
        run = with_drawn_views(scenario, 1, index)
        assert run.random_views is None and refusals(run) == []
        for cam in run.cameras:
            assert view_refusal(cam.eye_mm, cam.look_at_mm, cam.up) == ""
            # the renderer's own projection (pinhole from the field of view, with distortion)
            uv = project_mm(camera_config(cam), points)
            m = rv.margin_px - 1.0  # the renderer's principal point is half a pixel off w/2
            assert np.all(uv >= m) and np.all(uv <= np.array([cam.width, cam.height]) - m)
            # the kinematic world's focal length is the drawn field of view's
            assert cam.focal_mm * cam.px_per_mm == pytest.approx(focal_px(cam.height, cam.fov_deg))


def test_drawn_values_respect_the_ranges() -> None:
    ranges = {"distance_mm": [1500.0, 1700.0], "elevation_deg": [30.0, 40.0],
              "azimuth_deg": [-20.0, 20.0], "fov_deg": [30.0, 35.0], "k1": [-0.2, -0.1],
              "blur_px": [0.5, 1.0], "pixel_noise": [1.0, 2.0], "noise_px": [2.0, 2.5],
              "resolutions": [[640, 480], [320, 240]], "aim_jitter_mm": 0.0,
              "min_px_per_mm": 0.2}
    s = random("pybullet", **ranges)
    seen = set()
    for index in range(30):
        for cam in draw_views(s, 2, index):
            pose = pose_of(cam)
            for name in ("distance_mm", "elevation_deg", "azimuth_deg"):
                lo, hi = ranges[name]
                assert lo - 0.1 <= pose[name] <= hi + 0.1, (name, pose)
            for name in ("fov_deg", "k1", "blur_px", "pixel_noise", "noise_px"):
                lo, hi = ranges[name]
                assert lo <= getattr(cam, name) <= hi, name
            seen.add((cam.width, cam.height))
    assert seen == {(640, 480), (320, 240)}


def test_a_rig_that_cannot_see_the_scene_fails_with_a_clear_error() -> None:
    # a narrow view from far away with a wide margin: the working box never fits
    s = random("pybullet", distance_mm=[5000.0, 6000.0], fov_deg=[1.0, 1.5], max_tries=50,
               min_px_per_mm=0.0)
    with pytest.raises(ConfigError, match=r"no pose for cam0 of run 0 in 50 draws .*leaves the "
                       r"image.*Widen the ranges"):
        draw_views(s, 1, 0)


@pytest.mark.parametrize(
    ("ranges", "field"),
    [
        ({"distance_mm": [2000.0, 1000.0]}, "distance_mm"),
        ({"elevation_deg": [10.0, 90.0]}, "elevation_deg"),
        ({"fov_deg": [0.5, 30.0]}, "fov_deg"),
        ({"resolutions": [[8, 8]]}, "resolutions"),
        ({"count": 1}, "count"),
        ({"blur": [0.0, 1.0]}, "blur"),
    ],
)
def test_bad_ranges_are_refused_naming_the_field(ranges: dict[str, object], field: str) -> None:
    with pytest.raises(ConfigError, match=field):
        random("pybullet", **ranges)


def test_cameras_and_random_views_exclude_each_other_and_faults_name_drawn_views() -> None:
    data = shipped_scenario("pybullet").model_dump(mode="json")
    with pytest.raises(ConfigError, match="cameras or random_views, not both"):
        parse_scenario({**data, "random_views": {"count": 3}}, "test")
    data["cameras"] = []
    ok = parse_scenario({**data, "random_views": {"count": 3},
                         "faults": [{"camera": "cam2", "fault": "frozen"}]}, "test")
    assert ok.random_views == RandomViews(count=3)
    with pytest.raises(ConfigError, match="unknown cameras"):
        parse_scenario({**data, "random_views": {"count": 3},
                        "faults": [{"camera": "cam3", "fault": "frozen"}]}, "test")


@pytest.mark.cell
def test_up_draws_one_rig_from_the_seed_and_writes_it_into_the_run(tmp_path) -> None:
    """`netfusion up` on a scenario with random views: one rig, drawn from the scenario's seed,
    served by real units (the task succeeds), and held by the run folder's scenario."""
    import subprocess
    import uuid

    import yaml

    from agents.cell.launcher import free_tcp_port, netfusion_command

    data = shipped_scenario("default").model_dump(mode="json")
    data["cameras"], data["random_views"] = [], {"count": 3}
    path = tmp_path / "random.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    run = tmp_path / "run"
    done = subprocess.run(
        netfusion_command(["up", str(path), "--run-dir", str(run), "--quiet", "--port",
                           str(free_tcp_port()), "--root", f"nf-{uuid.uuid4().hex[:8]}"]),
        capture_output=True, text=True, timeout=180,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert ", 3 cameras," in done.stdout, done.stdout
    written = yaml.safe_load((run / "scenario.yaml").read_text(encoding="utf-8"))
    drawn = parse_scenario(data, "random")
    assert written["random_views"] is None
    assert [c["id"] for c in written["cameras"]] == ["cam0", "cam1", "cam2"]
    assert written["cameras"] == [c.model_dump(mode="json") for c in draw_views(drawn, drawn.seed, 0)]
