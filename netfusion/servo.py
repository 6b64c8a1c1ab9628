"""FusionServo: the paper's control loop as a pure state machine.

    servo = FusionServo(ServoConfig())
    command = servo.step({"cam0": Observation(tool_px=(u, v), target_px=(u, v)), ...})

Each call takes what every camera saw after the previous command was executed and returns the
next command: three test moves, then corrections, then `Done`. Cameras may come and go between
steps. A camera that leaves is dropped from the fusion (its learnt projections are kept should it
return under the same id). A camera that joins learns its projections from the executed moves
(known from odometry) and enters the fusion once they span 3D. The servo makes the three test
moves again from where it is when fewer than `min_cameras` usable views remain, and when a camera
is waiting to join while the views in use barely see one direction (their fusion equation's
condition number is above `retest_condition`): near the goal the moves are too small to teach it.
A goal offset is projected into each image with a pinhole model the camera's own tool images
and the executed moves determine (netfusion.projective), where one fits; else with the parallel
model of the test moves, as in the paper.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from netfusion.errors import ObservationError
from netfusion.estimators import (
    FilterState,
    NetfusionFilterConfig,
    PaperFilterConfig,
    make_estimator,
)
from netfusion.fusion import (
    PAPER_TEST_MOVES_MM,
    fusion_condition,
    fusion_equation,
    parallel_offset,
    test_move_matrix,
)
from netfusion.iteration import iterate, learn
from netfusion.projective import fit_projective, triangulate
from netfusion.termination import Criterion, fired, parse_criterion
from netfusion.views import Views

Vec3 = tuple[float, float, float]

MAX_SAMPLES = 64
"""Tool positions kept per camera for its pinhole fit (the most recent)."""
SURE_PX = 0.6
"""RMS error (px, the root of the covariance's trace) to which a view's fit must know the
offset's image to help place the target."""
AGREEMENT_PX = 1.0
"""Pixels a pinhole image of the offset may differ from the parallel one beyond its share."""
PINHOLE_AGREEMENT = 0.15
"""Share of the parallel model's offset image by which a pinhole fit's may differ (perspective
changes it by a few per cent; more means the fit is wrong)."""


class ServoConfig(BaseModel):
    """Everything the servo needs; defaults follow the paper, with netfusion's estimator."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    estimator: PaperFilterConfig | NetfusionFilterConfig = Field(
        default_factory=NetfusionFilterConfig, discriminator="kind"
    )
    test_moves_mm: tuple[Vec3, Vec3, Vec3] = tuple(map(tuple, PAPER_TEST_MOVES_MM.tolist()))
    goal_offset_mm: Vec3 = (0.0, 0.0, 0.0)
    criterion: Criterion = Field(default_factory=lambda: parse_criterion("est1.5mm"))
    max_step_mm: float = Field(200.0, gt=0)
    min_cameras: int = Field(2, ge=2)
    max_retests: int = Field(3, ge=0)
    local_retest_mm: float | None = Field(
        30.0,
        gt=0,
        description="with a goal offset, test again at the goal when the test moves were made "
        "farther away than this: the offset is projected with them (None: never)",
    )
    retest_condition: float = Field(
        4.0, gt=1, description="condition number above which a joining camera gets test moves"
    )
    offset_model: Literal["parallel", "pinhole"] = Field(
        "pinhole",
        description="how the goal offset is projected: 'parallel' with the test moves (the paper), "
        "'pinhole' with each camera's projection fitted to the executed moves where it fits",
    )


@dataclass(frozen=True)
class Observation:
    """What one camera saw: tool and target image positions (px), optionally its noise (px, 1-sigma)."""

    tool_px: tuple[float, float]
    target_px: tuple[float, float]
    noise_px: float | None = None


@dataclass(frozen=True)
class Move:
    displacement_mm: Vec3
    kind: Literal["test", "correction"]
    iteration: int


@dataclass(frozen=True)
class Done:
    converged: bool
    reason: str
    iteration: int


Command = Move | Done


@dataclass
class _History:
    image_motion_px: list[float] = field(default_factory=list)
    move_mm: list[float] = field(default_factory=list)
    estimate_mm: list[float] = field(default_factory=list)
    sigma_mm: list[float] = field(default_factory=list)


def _checked(camera: str, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
    tool = np.asarray(obs.tool_px, dtype=float)
    target = np.asarray(obs.target_px, dtype=float)
    if tool.shape != (2,) or target.shape != (2,):
        raise ObservationError(f"camera {camera!r}: positions must be (u, v) pairs")
    if not (np.all(np.isfinite(tool)) and np.all(np.isfinite(target))):
        raise ObservationError(f"camera {camera!r}: positions must be finite, got {tool}, {target}")
    if obs.noise_px is not None and not (np.isfinite(obs.noise_px) and obs.noise_px >= 0):
        raise ObservationError(f"camera {camera!r}: noise must be a finite, non-negative 1-sigma")
    return tool, target


class FusionServo:
    """The fusion unit's decisions, with no I/O. The same inputs give the same outputs, bit for bit."""

    def __init__(self, config: ServoConfig | None = None) -> None:
        self.config = config or ServoConfig()
        self._estimator = make_estimator(self.config.estimator)
        self._D = test_move_matrix(np.asarray(self.config.test_moves_mm).T)
        self._goal_xi = np.linalg.solve(self._D, np.asarray(self.config.goal_offset_mm))
        self._ids: list[str] = []
        self._views = Views.empty((), 0)
        self._filter: FilterState | None = None
        self._last_tool: dict[str, np.ndarray] = {}
        self._pending: Move | None = None
        self._test_index = 0
        self._retests = 0
        self._unfused_xi = np.zeros(3)
        self._travelled_mm = np.zeros(3)  # odometry since the start
        self._test_site_mm = np.zeros(3)  # where the last test moves began
        self._history = _History()
        self._samples: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
        self._corrections = 0
        self._done: Done | None = None
        self.used: tuple[str, ...] = ()
        self._pinhole: dict[str, np.ndarray] = {}  # fixed pinhole images of the goal offset

    # --- read-only views for telemetry -------------------------------------------------------
    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self._ids)

    @property
    def faulty(self) -> tuple[str, ...]:
        return tuple(i for i, f in zip(self._ids, self._views.faulty, strict=True) if f)

    @property
    def iteration(self) -> int:
        return self._corrections

    @property
    def phase(self) -> Literal["test", "servo", "done"]:
        if self._done is not None:
            return "done"
        return "test" if self._test_index < 3 or self._filter is None else "servo"

    @property
    def pinhole_offset(self) -> tuple[str, ...]:
        """The cameras whose goal offset is projected with a pinhole fit (the rest: parallel)."""
        return tuple(self._pinhole)

    @property
    def estimate(self) -> FilterState | None:
        return self._filter

    @property
    def estimate_mm(self) -> tuple[float, float]:
        """Estimated remaining distance and its 1-sigma (nan before the first fusion)."""
        h = self._history
        return (h.estimate_mm[-1], h.sigma_mm[-1]) if h.estimate_mm else (np.nan, np.nan)

    # --- the state machine ---------------------------------------------------------------------
    def step(self, observations: Mapping[str, Observation], *, executed_mm: Vec3 | None = None) -> Command:
        """Take the cameras' view after the last command was executed; return the next command.

        `executed_mm` is the displacement the robot reports it executed (odometry), when it
        differs from the command (for example clipped at a joint limit).
        """
        if self._done is not None:
            return self._done
        if executed_mm is not None and self._pending is not None:
            done = np.asarray(executed_mm, dtype=float)
            if done.shape != (3,) or not np.all(np.isfinite(done)):
                raise ObservationError(f"executed move must be a finite 3-vector, got {executed_mm}")
            self._pending = replace(self._pending, displacement_mm=tuple(done.tolist()))
        seen_now = {cam: _checked(cam, obs) for cam, obs in observations.items()}
        self._admit(seen_now)
        tool, target, seen, noise = self._stack(seen_now, observations)
        motion, both = self._learn_last_move(tool, seen)
        self._views = self._views.observe_target(target, seen).report_noise(noise)
        self._last_tool = {cam: t for cam, (t, _) in seen_now.items()}
        for cam, (t, _) in seen_now.items():
            kept = self._samples.setdefault(cam, [])[-(MAX_SAMPLES - 1):]
            self._samples[cam] = [*kept, (self._travelled_mm.copy(), t)]

        if self._test_index < 3:
            return self._test_move()
        usable = self._views.usable(seen)
        condition = fusion_condition(self._views.projections(), usable)
        if usable.sum() < self.config.min_cameras or not np.isfinite(condition):
            return self._retest(f"{int(usable.sum())} usable camera(s) left, fusion needs 2 with rank 3")
        waiting = seen & ~self._views.learnt() & ~self._views.faulty
        if (
            condition > self.config.retest_condition
            and waiting.any()
            and self._retests < self.config.max_retests
        ):
            # The views in use barely see one direction; moves near the goal are too small to
            # teach a newly joined camera, so test moves bring it in.
            return self._retest(f"fusion condition {condition:.0f} with a camera waiting to join")
        if self._filter is None:
            self._filter = self._estimator.initial(())
            moved_xi = None
        else:
            moved_xi = self._unfused_xi
        was_correction = self._pending is not None and self._pending.kind == "correction"
        self._fix_pinhole_offset(usable)  # may shift the filter: before iterate
        it = iterate(
            self._estimator,
            self._filter,
            self._views,
            D=self._D,
            tool_px=tool,
            target_px=target,
            usable=usable,
            moved_xi=moved_xi,
            image_motion=np.where(both[:, None], motion, 0.0) if was_correction else None,
            goal_offset_xi=self._goal_xi,
            max_step_mm=self.config.max_step_mm,
            goal_offset_px=self._goal_offset_px(),
        )
        self._filter, self._views, self._unfused_xi = it.filter, it.views, np.zeros(3)
        self.used = tuple(i for i, u in zip(self._ids, it.used, strict=True) if u)
        self._record(it, was_correction)
        return self._decide(it.command_mm)

    def _admit(self, seen_now: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> None:
        new = [cam for cam in seen_now if cam not in self._ids]
        if new:
            self._ids.extend(new)
            grown = Views.empty((), len(new))
            self._views = Views(
                *(np.concatenate([a, b]) for a, b in zip(_fields(self._views), _fields(grown), strict=True))
            )

    def _stack(
        self,
        seen_now: Mapping[str, tuple[np.ndarray, np.ndarray]],
        observations: Mapping[str, Observation],
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        J = len(self._ids)
        tool, target, seen = np.zeros((J, 2)), np.zeros((J, 2)), np.zeros(J, dtype=bool)
        noise = np.full(J, np.nan)
        for j, cam in enumerate(self._ids):
            if cam in seen_now:
                tool[j], target[j] = seen_now[cam]
                seen[j] = True
                if observations[cam].noise_px is not None:
                    noise[j] = observations[cam].noise_px ** 2
        return tool, target, seen, noise

    def _learn_last_move(self, tool: np.ndarray, seen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        both = seen & np.array([cam in self._last_tool for cam in self._ids], dtype=bool)
        prev = np.array([self._last_tool.get(cam, np.zeros(2)) for cam in self._ids]).reshape(-1, 2)
        motion = tool - prev
        if self._pending is None:
            return motion, both
        moved_xi = np.linalg.solve(self._D, np.asarray(self._pending.displacement_mm))
        self._travelled_mm = self._travelled_mm + np.asarray(self._pending.displacement_mm)
        self._views = learn(
            self._estimator,
            self._views,
            moved_xi=moved_xi,
            image_motion=motion,
            seen=both,
            test_move=self._pending.kind == "test",
        )
        self._unfused_xi = self._unfused_xi + moved_xi
        return motion, both

    def _test_move(self) -> Move:
        if self._test_index == 0:
            self._test_site_mm = self._travelled_mm.copy()
        d = tuple(float(x) for x in self._D[:, self._test_index])
        self._test_index += 1
        self._pending = Move(displacement_mm=d, kind="test", iteration=self._corrections)
        return self._pending

    def _retest(self, why: str) -> Command:
        if self._retests >= self.config.max_retests:
            return self._finish(False, f"fewer than two usable cameras: {why}")
        self._retests += 1
        self._test_index = 0
        # Fixed pinhole images stay: they depend on the cameras and the target, not on where
        # the test moves are made.
        self._views = replace(
            self._views, info=np.zeros_like(self._views.info), moments=np.zeros_like(self._views.moments)
        )
        return self._test_move()

    def _record(self, it, was_correction: bool) -> None:
        h = self._history
        h.image_motion_px.append(float(it.image_motion_px))
        h.move_mm.append(float(np.linalg.norm(self._pending.displacement_mm)) if was_correction else np.nan)
        h.estimate_mm.append(float(it.estimate_mm))
        h.sigma_mm.append(float(it.sigma_mm))

    def _decide(self, command_mm: np.ndarray) -> Command:
        h = self._history
        c = self.config.criterion
        stop = fired(
            c,
            image_motion_px=np.asarray(h.image_motion_px),
            move_mm=np.asarray(h.move_mm),
            estimate_mm=np.asarray(h.estimate_mm),
            sigma_mm=np.asarray(h.sigma_mm),
        )
        if stop[-1]:
            if self._test_moves_too_far():
                # A goal offset is projected into the images with the test moves' projections,
                # which perspective makes wrong far from where they were made: test here.
                return self._retest("test moves again where the goal is")
            return self._finish(True, f"criterion {c.name} fired")
        if self._corrections >= c.max_iterations:
            return self._finish(False, f"iteration limit {c.max_iterations} reached")
        self._corrections += 1
        d = tuple(float(x) for x in command_mm)
        self._pending = Move(displacement_mm=d, kind="correction", iteration=self._corrections)
        return self._pending

    def _goal_offset_px(self) -> np.ndarray | None:
        """The goal offset's image per view where a pinhole fit gives it, nan where the parallel
        model does (None: parallel everywhere)."""
        if not self._pinhole:
            return None
        return np.array([self._pinhole.get(cam, (np.nan, np.nan)) for cam in self._ids], dtype=float)

    def _fix_pinhole_offset(self, usable: np.ndarray) -> None:
        """Fix, once, the goal offset's image in each view by pinhole fits to the executed moves.

        Tried at each step after test moves made where the servo now is (or anywhere, once no
        retest is left), until two usable views have fits that extrapolate well down to the
        target (SURE_PX): those place the target (from its mean image) and project the offset;
        the other views take their fit's image of the goal, which lies among their samples,
        against their mean target. Fixed, the images do not jitter as fits change; the switch
        from the parallel images moves the goal, and the filter's estimate with it. A view keeps
        the parallel image where its pinhole one differs by more than PINHOLE_AGREEMENT of it
        plus a pixel: perspective changes it by a few per cent, more means a bad fit.
        """
        c = self.config
        if self._pinhole or c.offset_model != "pinhole" or not np.any(self._goal_xi):
            return
        if self._test_moves_too_far():
            return
        fits = {}
        for j, cam in enumerate(self._ids):
            samples = self._samples.get(cam)
            if usable[j] and samples:
                points, pixels = zip(*samples, strict=True)
                model = fit_projective(np.array(points), np.array(pixels))
                if model is not None:
                    fits[j] = model
        if len(fits) < 2:
            return
        target = self._views.noise_mean  # the static target's mean image, not one frame's
        offset_mm = np.asarray(c.goal_offset_mm)
        rough = triangulate(list(fits.values()), target[list(fits)])
        sure = {j: m for j, m in fits.items()
                if np.trace(m.difference_cov(rough, rough + offset_mm)) <= SURE_PX**2}
        if len(sure) < 2:
            return
        target_mm = triangulate(list(sure.values()), target[list(sure)])
        goal_mm = target_mm + offset_mm
        F = self._views.projections()
        parallel = parallel_offset(F, self._goal_xi)
        change = np.zeros_like(parallel)
        for j, model in fits.items():
            pinhole = model.project(goal_mm) - (model.project(target_mm) if j in sure else target[j])
            limit = PINHOLE_AGREEMENT * np.linalg.norm(parallel[j]) + AGREEMENT_PX
            if np.linalg.norm(pinhole - parallel[j]) <= limit:
                self._pinhole[self._ids[j]] = pinhole
                change[j] = pinhole - parallel[j]
        if len(self._pinhole) < 2:
            self._pinhole = {}
            return
        # The residuals all change by `change`: in xi, the least-squares move of the goal.
        H, z = fusion_equation(F, change, usable)
        shift = np.linalg.lstsq(H, z, rcond=None)[0]
        self._filter = replace(self._filter, xi=self._filter.xi + shift)

    def _test_moves_too_far(self) -> bool:
        limit = self.config.local_retest_mm
        if limit is None or not np.any(self._goal_xi) or self._retests >= self.config.max_retests:
            return False
        return bool(np.linalg.norm(self._travelled_mm - self._test_site_mm) > limit)

    def _finish(self, converged: bool, reason: str) -> Done:
        self._done = Done(converged=converged, reason=reason, iteration=self._corrections)
        self._pending = None
        return self._done


def _fields(v: Views) -> tuple[np.ndarray, ...]:
    return tuple(getattr(v, f.name) for f in fields(v))
