"""A third estimator, defined here, plugs into FusionServo by its configuration alone."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import pytest
from pydantic import Field, ValidationError

from netfusion.estimators import EstimatorConfig, FilterState, StepReport
from netfusion.fusion import fusion_equation, goal_residual
from netfusion.servo import DoneCode, FusionServo, ServoConfig
from netfusion.termination import parse_criterion
from netfusion.views import Views
from tests.core_world import drive, paper_pinholes

START, TARGET = np.array([150.0, 250.0, 0.0]), np.array([-50.0, 340.0, 163.0])


class LeastSquaresConfig(EstimatorConfig):
    """No filter at all: each step solves the stacked fusion equation (eq. 7) afresh."""

    kind: Literal["test-least-squares"] = "test-least-squares"
    pixel_variance_px2: float = Field(0.01, gt=0, description="variance assumed per residual entry")

    def build(self) -> LeastSquares:
        return LeastSquares(self)


@dataclass(frozen=True)
class LeastSquares:
    config: LeastSquaresConfig
    gain: float = 1.0
    refines: bool = False
    forgetting: float = 1.0

    def initial(self, batch: tuple[int, ...]) -> FilterState:
        return FilterState(xi=np.zeros((*batch, 3)), P=np.broadcast_to(np.eye(3), (*batch, 3, 3)).copy())

    def check_motion(self, views: Views, *, moved_xi, image_motion, seen) -> tuple[Views, np.ndarray]:
        return views, np.ones(seen.shape, dtype=bool)

    def step(self, state, views, *, tool_px, target_px, usable, moved_xi, goal_offset_xi,
             goal_offset_px=None, model_px2=None) -> tuple[FilterState, Views, StepReport]:
        F = views.fit.projections
        z = goal_residual(tool_px, target_px, F, goal_offset_xi, goal_offset_px)
        H, z = fusion_equation(F, z, usable)
        xi = np.linalg.lstsq(H, z, rcond=None)[0]
        P = self.config.pixel_variance_px2 * np.linalg.inv(H.T @ H)
        return FilterState(xi, P), views, StepReport(used=usable, nis=np.zeros(usable.shape))


def test_a_third_estimator_drives_a_noise_free_task_to_the_goal() -> None:
    config = ServoConfig(estimator=LeastSquaresConfig(), criterion=parse_criterion("0.000001mm"))
    done, tool, moves = drive(FusionServo(config), paper_pinholes(), START, TARGET)
    assert done.converged and done.code is DoneCode.CONVERGED
    assert np.linalg.norm(tool - TARGET) < 1e-3
    assert sum(m.kind == "test" for m in moves) == 3


def test_its_configuration_is_recorded_whole_and_read_back_by_kind() -> None:
    config = ServoConfig(estimator=LeastSquaresConfig(pixel_variance_px2=0.5))
    dumped = config.model_dump(mode="json")
    assert dumped["estimator"]["pixel_variance_px2"] == 0.5
    assert dumped["estimator"]["views"]["learnt_eigenvalue_moves2"] == 0.5
    again = ServoConfig.model_validate(dumped)
    assert type(again.estimator) is LeastSquaresConfig and again == config


def test_an_unknown_kind_or_a_taken_one_is_refused() -> None:
    with pytest.raises(ValidationError, match="unknown estimator kind 'kalman2'"):
        ServoConfig.model_validate({"estimator": {"kind": "kalman2"}})
    with pytest.raises(TypeError, match="taken"):
        class Impostor(EstimatorConfig):  # defining it is the test
            kind: Literal["paper"] = "paper"
