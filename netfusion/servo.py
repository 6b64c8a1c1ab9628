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

import copy
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from netfusion.errors import ObservationError
from netfusion.estimators import (
    AnyEstimatorConfig,
    FilterState,
    NetfusionEstimator,
    NetfusionFilterConfig,
    Supplied,
)
from netfusion.fusion import (
    PAPER_TEST_MOVES_MM,
    best_views,
    fusion_condition,
    fusion_covariance_mm2,
    fusion_equation,
    parallel_offset,
    test_move_matrix,
)
from netfusion.iteration import iterate, learn
from netfusion.projective import DLT_MIN_POINTS, Located, ProjectiveModel, fit_projective, locate
from netfusion.stats import chi2_quantile
from netfusion.termination import Criterion, fired, parse_criterion
from netfusion.view_model import Contribution, ViewPrior, ViewStep
from netfusion.views import Views

Vec3 = tuple[float, float, float]

SERVO_VERSION = 6
"""The decisions' version: a recording is re-run (`replay --check`) only by the same one.
2: the goal offset's pinhole images from the target placed by weighted least squares.
3: the goal placed anew after test moves made again at the goal while its error keeps a claim
off; tool samples thinned by spread, not age; the innovation test allows for the parallel
offset's perspective error.
4: a view's pinhole fit counts only where it explains its tool samples within the view's noise.
5: a set of test moves at the goal is made again only where the last one cut the goal's stated
error by `goal_retest_gain`; where the goal's error keeps the claim off, the filter need only be
within `filter_share` of it; the pinhole fits' image covariances by exact derivatives, not
central differences (they agree to 1e-9 relative).
6: the pinhole images are refused for the parallel ones only where the fits' own share of the
placement's error (not the tracked target's, which places either goal alike) outweighs the
parallel model's."""

class ServoConfig(BaseModel):
    """Everything the servo needs; defaults follow the paper, with netfusion's estimator."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
    estimator: AnyEstimatorConfig = Field(
        default_factory=NetfusionFilterConfig, description="the estimator of xi, by its `kind`"
    )
    test_moves_mm: tuple[Vec3, Vec3, Vec3] = tuple(map(tuple, PAPER_TEST_MOVES_MM.tolist()))
    goal_offset_mm: Vec3 = (0.0, 0.0, 0.0)
    criterion: Criterion = Field(default_factory=lambda: parse_criterion("est1.5mm"))
    max_step_mm: float = Field(200.0, gt=0, description="longest correction commanded")
    min_cameras: int = Field(2, ge=2, description="usable views below which the test moves are made again")
    max_retests: int = Field(3, ge=0, description="times the test moves may be made again in a task")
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
    fit_samples: int = Field(
        64, ge=DLT_MIN_POINTS, description="tool positions kept per camera for its pinhole fit"
    )
    fit_min_samples: int = Field(
        8, ge=DLT_MIN_POINTS, description="tool positions a pinhole fit needs: 6 determine its 11 "
        "parameters; more make its perspective row trustworthy"
    )
    fit_min_spread_mm: float = Field(
        5.0, gt=0, description="RMS spread of the tool positions in their thinnest direction below "
        "which a pinhole fit is not tried (nearly coplanar points leave the projection undetermined)"
    )
    goal_share_limit: float = Field(
        0.8, gt=0, le=1, description="share of the estimate criterion's bound from which the goal's "
        "own error ends the servo where the filter alone meets the criterion (unverified): below "
        "it the servo measures on until the whole stated error does"
    )
    fit_false_alarm: float = Field(
        1e-3, gt=0, lt=1, description="chance that views whose fits agree on the target's place "
        "are taken to disagree (the chi-square test that drops a fit)"
    )
    replace_goal: bool = Field(
        True, description="place the goal anew from the views' pinhole fits after every set of test "
        "moves made where the goal is (the fits hold every move executed since); False: once"
    )
    goal_retests: int = Field(
        2, ge=0, description="times the test moves are made again at the goal while its own stated "
        "error keeps the criterion from a claim (within max_retests): each set gives every view's "
        "pinhole fit three tool samples more, spread about the goal, and the goal is placed anew"
    )
    filter_share: float = Field(
        0.3, ge=0, description="where the goal's own error keeps the criterion from a claim, the "
        "filter's spread must be within this share of it, or within the criterion's bound, for "
        "the servo to end: the stated error is then at most 1 - sqrt(1 + share^2) above the "
        "goal's (4.4 % at 0.3), and measuring on could not lower it noticeably"
    )
    goal_retest_gain: float = Field(
        0.1, ge=0, lt=1, description="share by which a set of test moves at the goal must have cut "
        "the goal's stated error for another set to be made: one that barely helped says the "
        "views' fits are limited by bias, not by too few samples, and more sets only cost moves"
    )
    verify_min_views: int = Field(
        3, ge=3, description="views that must pass the innovation test for a claim to be verified: "
        "three leave the redundancy to catch a biased one (2J - 3 > 1 degrees of freedom)"
    )

    @model_validator(mode="after")
    def _fit_keeps_enough(self) -> ServoConfig:
        if self.fit_samples < self.fit_min_samples:
            raise ValueError(f"fit_samples ({self.fit_samples}) must be at least fit_min_samples "
                             f"({self.fit_min_samples})")
        return self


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


class DoneCode(StrEnum):
    """Why the servo stopped (the values are the task result's codes of the same ends)."""

    CONVERGED = "converged"
    """The criterion fired, the views left checked each other, and the stated error meets the
    criterion's own bound."""
    UNVERIFIED = "unverified"
    """The criterion fired on the filter, but the claim cannot be checked (see `unverified`)."""
    ITERATION_LIMIT = "iteration_limit"
    TOO_FEW_VIEWS = "too_few_views"


@dataclass(frozen=True)
class Done:
    converged: bool
    reason: str
    iteration: int
    code: DoneCode = DoneCode.CONVERGED
    sigma_mm: float = float("nan")
    """The stated 1-sigma of the final position error (mm, root of the covariance's trace): the
    filter's, and how well the goal itself is known (nan: not stated)."""
    verified: bool = False
    """Whether the claim holds up: the views left could check each other (three or more passed
    the innovation test), the goal offset's projection error is known, and the stated error is
    within the criterion's bound (code CONVERGED)."""
    unverified: str = ""
    """Why not, where not."""

    def stated(self) -> tuple[str, float | None, bool, str]:
        """(code, stated 1-sigma or None, verified, why not): what a recording keeps of the end."""
        sigma = float(self.sigma_mm) if np.isfinite(self.sigma_mm) else None
        return self.code.value, sigma, self.verified, self.unverified


Command = Move | Done


@dataclass
class _History:
    image_motion_px: list[float] = field(default_factory=list)
    move_mm: list[float] = field(default_factory=list)
    estimate_mm: list[float] = field(default_factory=list)
    sigma_mm: list[float] = field(default_factory=list)  # the filter's
    total_sigma_mm: list[float] = field(default_factory=list)  # the filter's and the goal's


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
        self._estimator = self.config.estimator.build()
        self._D = test_move_matrix(np.asarray(self.config.test_moves_mm).T)
        self._goal_xi = np.linalg.solve(self._D, np.asarray(self.config.goal_offset_mm))
        self._ids: list[str] = []
        self._views = Views.empty((), 0, self.config.estimator.views)
        self._filter: FilterState | None = None
        self._last_tool: dict[str, np.ndarray] = {}
        self._pending: Move | None = None
        self._test_index = 0
        self._retests = 0
        self._goal_retests = 0
        self._placed_after = -1  # the retest count at the last placement of the goal
        self._retest_goal_sigma = np.inf  # the goal's stated error when the last goal retest began
        self._unfused_xi = np.zeros(3)
        self._travelled_mm = np.zeros(3)  # odometry since the start
        self._test_site_mm = np.zeros(3)  # where the last test moves began
        self._history = _History()
        self._samples: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
        self._corrections = 0
        self._done: Done | None = None
        self.used: tuple[str, ...] = ()
        self.nis: dict[str, float] = {}  # each view's NIS at the last fusion (read-only)
        self.supplied: tuple[str, ...] = ()  # views whose share their own unit computed (read-only)
        self._steps = 0  # calls of `step`, for the units' own models (`view_step`)
        self._fused_at: dict[str, int] = {}  # the last step that fused each camera
        self._pinhole: dict[str, np.ndarray] = {}  # pinhole images of the goal offset, per camera
        # How well the goal is known (mm^2): zero without an offset, None until it is placed.
        self._goal_cov: np.ndarray | None = None if np.any(self._goal_xi) else np.zeros((3, 3))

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

    def goal_offset_px(self) -> dict[str, tuple[float, float]]:
        """Each view's image of the goal offset (the goal's image is the target's plus it, eq. 4):
        the pinhole fit's where one placed the goal, else the parallel model's F_j xi_goal."""
        if not self._ids:
            return {}
        parallel = parallel_offset(self._views.fit.projections, self._goal_xi)
        out = {}
        for j, cam in enumerate(self._ids):
            image = np.asarray(self._pinhole.get(cam, parallel[j]), dtype=float)
            if np.all(np.isfinite(image)):
                out[cam] = (float(image[0]), float(image[1]))
        return out

    def best_views(self, cameras: Iterable[str], keep: int) -> tuple[str, ...]:
        """Of `cameras`, the `keep` whose fusion places the goal best (netfusion.fusion.best_views:
        the least stated 3D error of eq. 7 from their learnt projections and noise), sorted;
        cameras without learnt projections, or declared faulty, are never among them. Ask after
        the test moves: before, no projection is learnt."""
        kept = best_views(self._views.fit.projections, self._views.noise.variance_px2, self._D,
                          self._usable_of(cameras), keep)
        return tuple(sorted(cam for cam, k in zip(self._ids, kept, strict=True) if k))

    def trial(self, observations: Mapping[str, Observation], *,
              executed_mm: Vec3 | None = None) -> FusionServo | None:
        """A copy of this servo stepped with `observations` (None where the step refuses them);
        this servo is left as it was: what it would learn from them, to decide which to feed it."""
        trial = copy.deepcopy(self)
        try:
            trial.step(observations, executed_mm=executed_mm)
        except ObservationError:
            return None
        return trial

    def fusion_sigma_mm(self, cameras: Iterable[str]) -> float:
        """The 3D 1-sigma (mm, root of the trace) of the move eq. 7 solves from one image of each
        of `cameras` (netfusion.fusion.fusion_covariance_mm2): inf where they leave it undetermined."""
        usable = self._usable_of(cameras)
        cov = fusion_covariance_mm2(self._views.fit.projections, self._views.noise.variance_px2,
                                    self._D, usable)
        return float(np.sqrt(np.trace(cov)))

    def _usable_of(self, cameras: Iterable[str]) -> np.ndarray:
        wanted = set(cameras)
        return self._views.usable(np.array([cam in wanted for cam in self._ids], dtype=bool))

    @property
    def estimate(self) -> FilterState | None:
        return self._filter

    @property
    def estimate_mm(self) -> tuple[float, float]:
        """Estimated remaining distance and its stated 1-sigma, the filter's and the goal's (nan
        before the first fusion)."""
        h = self._history
        return (h.estimate_mm[-1], h.total_sigma_mm[-1]) if h.estimate_mm else (np.nan, np.nan)

    # --- the state machine ---------------------------------------------------------------------
    def step(
        self,
        observations: Mapping[str, Observation],
        *,
        executed_mm: Vec3 | None = None,
        contributions: Mapping[str, tuple[Contribution, ViewPrior]] | None = None,
    ) -> Command:
        """Take the cameras' view after the last command was executed; return the next command.

        `executed_mm` is the displacement the robot reports it executed (odometry), when it
        differs from the command (for example clipped at a joint limit). `contributions` are the
        views' shares of the update as their own units computed them (decentralised fusion),
        each with the prior it was computed at (`view_prior`): a share computed at the prior
        this step uses is summed instead of the servo's own figure for that view (the two agree
        to rounding); any other is ignored.
        """
        if self._done is not None:
            return self._done
        if executed_mm is not None and self._pending is not None:
            done = np.asarray(executed_mm, dtype=float)
            if done.shape != (3,) or not np.all(np.isfinite(done)):
                raise ObservationError(f"executed move must be a finite 3-vector, got {executed_mm}")
            self._pending = replace(self._pending, displacement_mm=tuple(done.tolist()))
        seen_now = {cam: _checked(cam, obs) for cam, obs in observations.items()}
        self.supplied = ()  # this step's, where it fuses
        self._fused_at.update(dict.fromkeys(seen_now, self._steps))
        self._steps += 1
        self._admit(seen_now)
        tool, target, seen, noise = self._stack(seen_now, observations)
        motion, both = self._learn_last_move(tool, seen)
        self._views = self._views.observe_target(target, seen).report_noise(noise)
        self._last_tool = {cam: t for cam, (t, _) in seen_now.items()}
        for cam, (t, _) in seen_now.items():
            kept = [*self._samples.get(cam, []), (self._travelled_mm.copy(), t)]
            self._samples[cam] = _thinned(kept, self.config.fit_samples)

        if self._test_index < 3:
            return self._test_move()
        usable = self._views.usable(seen)
        condition = fusion_condition(self._views.fit.projections, usable)
        if usable.sum() < self.config.min_cameras or not np.isfinite(condition):
            return self._retest(f"{int(usable.sum())} usable camera(s) left, fusion needs 2 with rank 3")
        waiting = seen & ~self._views.fit.learnt & ~self._views.faulty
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
        fits = self._fits(usable)
        self._fix_pinhole_offset(usable, fits)  # may shift the filter: before iterate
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
            model_px2=self._offset_model_px2(fits, usable),
            supplied=self._supplied(contributions),
        )
        self._filter, self._views, self._unfused_xi = it.filter, it.views, np.zeros(3)
        given = np.zeros(len(self._ids), bool) if it.supplied is None else it.supplied
        self.supplied = tuple(i for i, g in zip(self._ids, given, strict=True) if g)
        self.used = tuple(i for i, u in zip(self._ids, it.used, strict=True) if u)
        self.nis = {i: float(n) for i, n in zip(self._ids, np.ravel(it.nis), strict=True)}
        self._record(it, was_correction)
        return self._decide(it.command_mm)

    # --- decentralised fusion: what a unit's own model is told, and its shares taken in ---
    def view_step(self, camera: str, executed_mm: Vec3 | None = None) -> ViewStep:
        """What `camera`'s own model (netfusion.view_model) must be told before the next step,
        whose executed move is `executed_mm` (None: as commanded), to learn what this servo's
        view of it will."""
        return self.view_steps((camera,), executed_mm)[camera]

    def view_steps(self, cameras: Iterable[str], executed_mm: Vec3 | None = None) -> dict[str, ViewStep]:
        """`view_step` of each of `cameras`, the executed move solved once."""
        moved = None
        if self._pending is not None:
            d = self._pending.displacement_mm if executed_mm is None else executed_mm
            moved = np.linalg.solve(self._D, np.asarray(d, dtype=float))
        test_move = self._pending is not None and self._pending.kind == "test"
        faulty = dict(zip(self._ids, self._views.faulty.tolist(), strict=True))
        return {
            cam: ViewStep(index=self._steps, last_fused=self._fused_at.get(cam, -1), epoch=self._retests,
                          moved_xi=moved, test_move=test_move, faulty=bool(faulty.get(cam, False)))
            for cam in cameras
        }

    def view_prior(self, camera: str, executed_mm: Vec3 | None = None) -> ViewPrior | None:
        """The prior at which the next step will fuse `camera`'s residual where placing the goal
        does not move it (None: this estimator has no per-view shares). The goal offset's
        pinhole image is the one placed so far; the parallel model's error is not allowed for
        (it is known only from this step's pinhole fits), so a step that allows for it, or
        places the goal anew, computes that view's share itself."""
        return self.view_priors((camera,), executed_mm).get(camera)

    def view_priors(self, cameras: Iterable[str], executed_mm: Vec3 | None = None) -> dict[str, ViewPrior]:
        """`view_prior` of each of `cameras`, the fusion's prior predicted once."""
        if not isinstance(self._estimator, NetfusionEstimator):
            return {}
        if self._filter is None:
            state, moved = self._estimator.initial(()), None
        else:
            state, moved = self._filter, self._unfused_xi
            if self._pending is not None:
                d = self._pending.displacement_mm if executed_mm is None else executed_mm
                moved = moved + np.linalg.solve(self._D, np.asarray(d, dtype=float))
        xi, P = self._estimator.prior(state, moved)
        return {
            cam: ViewPrior(xi=xi, P=P, goal_offset_xi=self._goal_xi, model_px2=0.0,
                           offset_px=np.asarray(self._pinhole.get(cam, (np.nan, np.nan)), dtype=float))
            for cam in cameras
        }

    def _supplied(
        self, contributions: Mapping[str, tuple[Contribution, ViewPrior]] | None
    ) -> Supplied | None:
        """The units' shares stacked over this servo's views (None: none given)."""
        if contributions is None:
            return None
        J = len(self._ids)
        given = np.zeros(J, bool)
        info, vector, nis = np.zeros((J, 3, 3)), np.zeros((J, 3)), np.zeros(J)
        at_xi, at_cov = np.full((J, 3), np.nan), np.full((J, 3, 3), np.nan)
        at_offset, at_model = np.full((J, 2), np.nan), np.full(J, np.nan)
        for j, cam in enumerate(self._ids):
            if cam in contributions:
                share, prior = contributions[cam]
                given[j] = True
                info[j], vector[j], nis[j] = share.info, share.vector, share.nis
                at_xi[j], at_cov[j] = prior.xi, prior.P
                at_offset[j], at_model[j] = prior.offset_px, prior.model_px2
        return Supplied(given=given, info=info, vector=vector, nis=nis, at_xi=at_xi, at_cov=at_cov,
                        at_offset_px=at_offset, at_model_px2=at_model)

    def _admit(self, seen_now: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> None:
        new = [cam for cam in seen_now if cam not in self._ids]
        if new:
            self._ids.extend(new)
            self._views = self._views.grow(len(new))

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
        # Test moves made again to place the goal alternate the sign of all but the first (the
        # safe one, upwards in a scenario with a cube below), so the fits' samples spread both
        # ways about the goal; the fusion learns them as moves like any other.
        sign = -1.0 if self._goal_retests % 2 == 1 and self._test_index > 0 else 1.0
        d = tuple(float(sign * x) for x in self._D[:, self._test_index])
        self._test_index += 1
        self._pending = Move(displacement_mm=d, kind="test", iteration=self._corrections)
        return self._pending

    def _retest(self, why: str) -> Command:
        if self._retests >= self.config.max_retests:
            return self._finish(False, f"fewer than two usable cameras: {why}", DoneCode.TOO_FEW_VIEWS)
        self._retests += 1
        self._test_index = 0
        # Fixed pinhole images stay: they depend on the cameras and the target, not on where
        # the test moves are made.
        self._views = self._views.forget_projections()
        return self._test_move()

    def _record(self, it, was_correction: bool) -> None:
        h = self._history
        h.image_motion_px.append(float(it.image_motion_px))
        h.move_mm.append(float(np.linalg.norm(self._pending.displacement_mm)) if was_correction else np.nan)
        h.estimate_mm.append(float(it.estimate_mm))
        h.sigma_mm.append(float(it.sigma_mm))
        goal = 0.0 if self._goal_cov is None else float(np.trace(self._goal_cov))
        h.total_sigma_mm.append(float(np.sqrt(it.sigma_mm**2 + goal)))

    def _decide(self, command_mm: np.ndarray) -> Command:
        h = self._history
        c = self.config.criterion
        def fires(sigma: list[float]) -> bool:
            return bool(fired(
                c,
                image_motion_px=np.asarray(h.image_motion_px),
                move_mm=np.asarray(h.move_mm),
                estimate_mm=np.asarray(h.estimate_mm),
                sigma_mm=np.asarray(sigma),
            )[-1])

        # The criterion judges the whole stated error; where the goal's own error leaves the
        # filter too little of the bound, more measurements cannot help: end when the filter
        # alone meets it (the claim is then unverified).
        goal_bound = self.config.goal_share_limit * (c.estimate_mm or np.inf)
        goal_dominates = self._goal_cov is not None and np.sqrt(np.trace(self._goal_cov)) >= goal_bound
        if fires(h.total_sigma_mm) or (goal_dominates and fires(self._filter_sigma_against_goal())):
            if self._test_moves_too_far():
                # A goal offset is projected into the images with the test moves' projections,
                # which perspective makes wrong far from where they were made: test here.
                return self._retest("test moves again where the goal is")
            goal_sigma = np.sqrt(np.trace(self._goal_cov)) if goal_dominates else np.inf
            if (goal_dominates and self._goal_retests < self.config.goal_retests
                    and self._retests < self.config.max_retests
                    and goal_sigma < (1.0 - self.config.goal_retest_gain) * self._retest_goal_sigma):
                # What keeps the claim off is how well the views' fits place the goal, not the
                # filter: more spread samples teach the fits, where more frames here would not.
                # Only while the last set paid: a set that left the goal's error as it was met
                # a bias of the views, which more samples of the same views do not remove.
                self._goal_retests += 1
                self._retest_goal_sigma = goal_sigma
                return self._retest("test moves again to place the goal better")
            return self._claim(f"criterion {c.name} fired")
        if self._corrections >= c.max_iterations:
            why = f"iteration limit {c.max_iterations} reached"
            return self._finish(False, why, DoneCode.ITERATION_LIMIT)
        self._corrections += 1
        d = tuple(float(x) for x in command_mm)
        self._pending = Move(displacement_mm=d, kind="correction", iteration=self._corrections)
        return self._pending

    def _filter_sigma_against_goal(self) -> list[float]:
        """The filter's spread in units of the criterion's bound or `filter_share` of the goal's
        error, whichever is larger: where the goal is known worse than the bound, measuring
        until the filter alone meets the bound lowers the stated error by a few per cent at a
        cost of tens of frames."""
        bound = self.config.criterion.estimate_mm
        goal_sigma = 0.0 if self._goal_cov is None else float(np.sqrt(np.trace(self._goal_cov)))
        if bound is None:
            return self._history.sigma_mm
        scale = bound / max(bound, self.config.filter_share * goal_sigma)
        return [scale * s for s in self._history.sigma_mm]

    def _goal_offset_px(self) -> np.ndarray | None:
        """The goal offset's image per view where a pinhole fit gives it, nan where the parallel
        model does (None: parallel everywhere)."""
        if not self._pinhole:
            return None
        return np.array([self._pinhole.get(cam, (np.nan, np.nan)) for cam in self._ids], dtype=float)

    def _fits(self, usable: np.ndarray) -> dict[int, ProjectiveModel]:
        """Each usable view's pinhole fit to its tool samples, where one fits them within the
        view's noise: samples that no pinhole camera explains (a tool image that jumped) would
        place the goal wrong, and excuse their own view in the innovation test."""
        c, fits = self.config, {}
        var = self._views.noise.variance_px2
        if c.offset_model != "pinhole" or not np.any(self._goal_xi):
            return fits
        for j, cam in enumerate(self._ids):
            samples = self._samples.get(cam)
            if usable[j] and samples:
                points, pixels = zip(*samples, strict=True)
                model = fit_projective(
                    np.array(points), np.array(pixels),
                    min_samples=c.fit_min_samples, min_spread_mm=c.fit_min_spread_mm,
                )
                if model is not None and _fits_its_samples(model, float(var[j]), c.fit_false_alarm):
                    fits[j] = model
        return fits

    def _offset_model_px2(self, fits: dict[int, ProjectiveModel], usable: np.ndarray) -> np.ndarray | None:
        """Variance per image axis (J) of each view's residual from the parallel model's error in
        the goal offset's image, where the parallel model projects it and a pinhole fit says
        by how much it errs (0 elsewhere; None: nowhere).

        The test moves' projections give the offset's image as seen where they were made;
        perspective changes it along the way and along the offset itself (3-7 px on rigs of the
        rendered scene). Every view's residual carries its own such error, so healthy views
        disagree by it: the innovation test must allow for it. Its size is the view's fit's
        image of the offset at the goal the filter places (the tool plus its estimated move)
        less the parallel image, and the fit's own uncertainty of that image. A view without a
        fit that explains its samples (`_fits`) gets no allowance.
        """
        parallel = [j for j in fits if usable[j] and self._ids[j] not in self._pinhole]
        if not parallel or self._filter is None:
            return None
        goal = self._travelled_mm + self._D @ (self._filter.xi - self._unfused_xi)
        target = goal - np.asarray(self.config.goal_offset_mm)
        F = self._views.fit.projections
        out = np.zeros(len(self._ids))
        for j in parallel:
            error = fits[j].project(goal) - fits[j].project(target) - F[j] @ self._goal_xi
            spread = np.trace(fits[j].difference_cov(target, goal))
            out[j] = (float(error @ error) + spread) / 2.0
        return out

    def _fix_pinhole_offset(self, usable: np.ndarray, fits: dict[int, ProjectiveModel]) -> None:
        """Place the goal by pinhole fits to the executed moves, again after every set of test
        moves at the goal, and say how well it is known.

        Tried at each step after test moves made where the servo now is (or anywhere, once no
        retest is left). The views' fits place the target from its mean image by weighted least
        squares (netfusion.projective.locate), each fit weighed by how well it knows the target's
        image, which lies below every tool sample; a fit that disagrees with the others beyond
        chance (`fit_false_alarm`) is dropped while three remain. The goal is the target plus the
        offset, and each kept view's offset image is its fit's image of the goal less its mean
        target image: an error of the placed target moves the goal alike in every view, so the
        views stay consistent and only the goal moves, by an error of known covariance.

        Every executed move adds a tool sample to each view's fit, so the goal is placed anew
        from all of them after each set of test moves made at the goal (`replace_goal`,
        `goal_retests`): the fits, and the place, improve as the servo works (between sets the
        samples barely spread, and a fit's first-order covariance would trust them too much).
        Where the fits' error is larger than the parallel model's (its images differ from the
        pinhole ones by no more than the fits' own share of the placement's uncertainty explains:
        the tracked target's error places either goal alike) the parallel images are taken;
        either way the goal's covariance is kept, for the result's stated uncertainty. A change
        of the offset's images moves the goal alike in every view: the filter's estimate moves
        with it (its least-squares image), so that the step does not read the change as a
        measurement.
        """
        c = self.config
        if c.offset_model != "pinhole" or not np.any(self._goal_xi):
            return
        if self._goal_cov is not None and (not c.replace_goal or self._placed_after == self._retests):
            return
        if self._test_moves_too_far():
            return
        placed = _place_target(fits, self._views, self._target_mean_cov(), c.fit_false_alarm)
        if placed is None:
            return
        kept, where = placed
        goal_mm = where.point_mm + np.asarray(c.goal_offset_mm)
        F = self._views.fit.projections
        parallel = parallel_offset(F, self._goal_xi)
        target = self._views.noise.mean  # the static target's mean image, not one frame's
        pinhole = {j: fits[j].project(goal_mm) - target[j] for j in kept}
        with_pinhole = parallel.copy()
        for j, image in pinhole.items():
            with_pinhole[j] = image
        # Parallel images err by the least-squares move of the goal between the two (less the
        # fits' noise in it); pinhole ones by the fits' error: take the smaller. The target's
        # own image error places either goal alike (both servo to the tracked target), so only
        # the fits' part of the placement's error counts against them.
        shift_mm = self._D @ self._goal_shift(with_pinhole - parallel, usable)
        placement = np.trace(where.fit_cov_mm2)
        before = self._goal_offset_images(parallel)
        if float(shift_mm @ shift_mm) - placement <= placement:
            self._goal_cov = where.cov_mm2 + np.outer(shift_mm, shift_mm)
            self._pinhole = {}
        else:
            self._goal_cov = where.cov_mm2
            self._pinhole = {self._ids[j]: image for j, image in pinhole.items()}
        self._placed_after = self._retests
        moved = self._goal_shift(self._goal_offset_images(parallel) - before, usable)
        self._filter = replace(self._filter, xi=self._filter.xi + moved)

    def _goal_offset_images(self, parallel: np.ndarray) -> np.ndarray:
        """Each view's image of the goal offset as the fusion takes it now (J x 2 px)."""
        pinhole = self._goal_offset_px()
        return parallel if pinhole is None else np.where(np.isfinite(pinhole), pinhole, parallel)

    def _goal_shift(self, change_px: np.ndarray, usable: np.ndarray) -> np.ndarray:
        """The move of xi that a change of the offset's images (J x 2 px) makes: every residual
        changes by it, so its least-squares image in test-move coefficients."""
        H, z = fusion_equation(self._views.fit.projections, change_px, usable)
        return np.linalg.lstsq(H, z, rcond=None)[0]

    def _target_mean_cov(self) -> np.ndarray:
        """Covariance (J x 2 x 2, px^2) of each view's mean target image: one position's variance,
        not the mean's. A static target's frames differ by the sensor's noise only; what the
        unit's figure adds is its tracker's bias (a rim's centroid is not its centre's image seen
        obliquely), which no averaging removes."""
        return self._views.noise.variance_px2[:, None, None] * np.eye(2)

    def _test_moves_too_far(self) -> bool:
        limit = self.config.local_retest_mm
        if limit is None or not np.any(self._goal_xi) or self._retests >= self.config.max_retests:
            return False
        return bool(np.linalg.norm(self._travelled_mm - self._test_site_mm) > limit)

    def _finish(self, converged: bool, reason: str, code: DoneCode, *, sigma_mm: float = float("nan"),
                unverified: str = "") -> Done:
        self._done = Done(converged=converged, reason=reason, iteration=self._corrections, code=code,
                          sigma_mm=sigma_mm, verified=code is DoneCode.CONVERGED, unverified=unverified)
        self._pending = None
        return self._done

    def _claim(self, reason: str) -> Done:
        """End where the criterion fired: claimed (CONVERGED) only where the views left can check
        each other and the stated error, the filter's spread and the goal's, is within the
        criterion's bound; else UNVERIFIED, saying why. Either way the move is done."""
        bound = self.config.criterion.estimate_mm
        if self._goal_cov is None:
            # The parallel model's perspective error along the offset is not known: no figure.
            return self._finish(True, reason, DoneCode.UNVERIFIED,
                                unverified="the goal offset's perspective error is not known")
        sigma = self._history.total_sigma_mm[-1]
        why = ""
        if len(self.used) < self.config.verify_min_views:
            why = f"{len(self.used)} views cannot check each other"
        elif bound is not None and sigma >= bound:
            why = f"the goal is known to {sigma:.2f} mm (1-sigma), not below {bound:g} mm"
        code = DoneCode.UNVERIFIED if why else DoneCode.CONVERGED
        return self._finish(True, reason, code, sigma_mm=sigma, unverified=why)


def _fits_its_samples(model: ProjectiveModel, variance_px2: float, false_alarm: float) -> bool:
    """Whether a fit's reprojection error is what the view's noise explains: its sum of squares
    over the variance within the chi-square quantile of 2N - 11 degrees of freedom."""
    dof = 2 * model.samples - 11
    if dof <= 0:
        return False
    return model.samples * model.rms_px**2 / variance_px2 <= chi2_quantile(dof, 1.0 - false_alarm)


def _thinned(samples: list[tuple[np.ndarray, np.ndarray]], most: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """At most `most` tool samples, the newest always kept: while there are more, the older of
    the two nearest goes. A long servo near the goal would otherwise crowd out the far samples
    that give a pinhole fit its lever on the target, which lies below all of them."""
    kept = list(samples)
    while len(kept) > most:
        points = np.array([p for p, _ in kept])
        gaps = np.linalg.norm(points[:, None] - points[None], axis=-1)
        gaps[np.diag_indices(len(kept))] = np.inf
        i, j = np.unravel_index(int(np.argmin(gaps)), gaps.shape)
        del kept[min(i, j)]
    return kept


def _place_target(
    fits: dict[int, ProjectiveModel], views: Views, pixel_cov: np.ndarray, false_alarm: float
) -> tuple[list[int], Located] | None:
    """The views whose fits agree on the target's place, and that place; None where fewer than
    two fits agree. The fit with the largest weighted residual goes while the test fails."""
    kept = sorted(fits)
    target = views.noise.mean
    while len(kept) >= 2:
        try:
            where = locate([fits[j] for j in kept], target[kept], pixel_cov[kept])
        except np.linalg.LinAlgError:
            return None  # the fits leave the place undetermined (Gauss-Newton met a singular step)
        if where.chi2 <= chi2_quantile(where.dof, 1.0 - false_alarm):
            return kept, where
        if len(kept) == 2:
            return None
        worst = max(kept, key=lambda j: _misfit(fits[j], target[j], pixel_cov[j], where.point_mm))
        kept.remove(worst)
    return None


def _misfit(model: ProjectiveModel, pixel: np.ndarray, cov: np.ndarray, x_mm: np.ndarray) -> float:
    r = pixel - model.project(x_mm)
    return float(r @ np.linalg.solve(model.point_cov(x_mm) + cov, r))
