"""A target named in one view: the scenario's and the command line's forms, and each run's name."""

from __future__ import annotations

import numpy as np
import pytest

from agents.cell.experiment import RunPlan, RunRecord, _target_summary, derive_scenario, task_of
from agents.cell.view_health import projector
from agents.cli.experiment import with_target_hint
from netfusion.errors import ConfigError
from sim.scenario import TargetHint, shipped_scenario


def test_the_command_line_names_a_pixel_a_box_or_the_camera_alone() -> None:
    assert TargetHint.parse("cam0:320.5,240").pixel == (320.5, 240.0)
    hint = TargetHint.parse("cam1:100,50,141,91")
    assert (hint.camera, hint.box, hint.pixel) == ("cam1", (100, 50, 141, 91), None)
    assert not TargetHint.parse("cam2").named()
    for bad, why in (("cam0:1,2,3", "CAMERA:U,V"), ("cam0:a,b", "CAMERA:U,V"),
                     ("cam0:0,0,3,3", "5 to 512"), ("no camera!:1,2", "pattern")):
        with pytest.raises(ValueError, match=why):
            TargetHint.parse(bad)


def test_a_hint_must_name_a_camera_of_a_rendered_scenario() -> None:
    with pytest.raises(ConfigError, match="no camera 'cam9'"):
        with_target_hint(shipped_scenario("pybullet"), "cam9:10,10")
    with pytest.raises(ConfigError, match="rendered"):
        with_target_hint(shipped_scenario("default"), f"{shipped_scenario('default').cameras[0].id}:10,10")


def test_each_run_names_its_own_target_at_its_true_projection() -> None:
    """The camera alone: every run's scenario and task name the target where that run's target
    projects, as a user clicking it would; a given pixel stays as it is."""
    s = with_target_hint(shipped_scenario("pybullet"), "cam1")
    plan = RunPlan(3, 7, (470.0, -60.0, 240.0), (560.0, 90.0, 60.0))
    run = derive_scenario(s, plan)
    spec = next(c for c in run.cameras if c.id == "cam1")
    assert np.allclose(run.target_hint.pixel, projector(run, spec)(np.array([plan.target_mm]))[0])
    assert task_of(plan, run.target_hint).target_hint == run.target_hint
    fixed = with_target_hint(shipped_scenario("pybullet"), "cam1:300,200")
    assert derive_scenario(fixed, plan).target_hint.pixel == (300.0, 200.0)


def test_found_means_near_the_true_projection() -> None:
    def record(errors: dict[str, float | None]) -> RunRecord:
        return RunRecord(0, 0, (0.0,) * 3, (0.0,) * 3, True, "", 1, None, None, None, True, None, 1.0,
                         None, None, [], "", None, target_errors_px=errors)

    got = _target_summary([record({"cam1": 0.2, "cam2": 0.6}), record({"cam1": 3.5, "cam2": None}),
                           record({})])
    assert got == {"target_searches": 4, "targets_found": 2, "runs_all_found": 1,
                   "target_median_px": pytest.approx(0.4), "target_max_px": 0.6}
