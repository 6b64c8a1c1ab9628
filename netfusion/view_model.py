"""One view's own model, for decentralised fusion: what a sensor unit learns and computes itself.

The fusion unit's views (netfusion.views) are stacked over cameras, but every part of a view's
update is the view's own: its projections F_j learnt from the executed moves and its tool's image
motion, its noise R_j from its target's spread or its sensor, its motion test, and, at the
fusion's prior, its NIS and its information contribution (I_j, i_j) (eq. 8 in information form,
`NetfusionEstimator.contributions`). `ViewModel` runs exactly that code on a stack of one view,
so a unit that is told each step's executed move and the fusion unit's verdict on it computes the
same figures as the fusion unit would for it; central fusion is the sum of the same per-view
computations done in one process. What needs all the views stays with the fusion unit: the gate's
verdicts (whether the views that fit determine xi, who is blamed, noise outliers), the sum, the
decisions, the test moves and the goal offset's pinhole fits.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from netfusion.estimators import NetfusionEstimator, NetfusionFilterConfig
from netfusion.iteration import learn
from netfusion.views import Views


@dataclass(frozen=True)
class ViewStep:
    """What the fusion unit tells a view before a step: everything its own model learns from
    besides its own images (all of it follows from the fusion unit's published steps)."""

    index: int  # the fusion unit's step, counted from 0
    last_fused: int  # the last step that fused this view's observation (-1: none)
    epoch: int  # sets of test moves made again so far: each starts the projections afresh
    moved_xi: np.ndarray | None  # (3,) the move executed since the last step, in test-move
    # coefficients (None: none, before the first move)
    test_move: bool  # whether that move was a test move (always learnt from)
    faulty: bool  # the fusion unit's verdict on the view (innovation and noise tests included)


@dataclass(frozen=True)
class ViewPrior:
    """What a view's share of one update is computed at: the fusion's predicted state and this
    view's goal-offset terms (eq. 4)."""

    xi: np.ndarray  # (3,)
    P: np.ndarray  # (3, 3)
    goal_offset_xi: np.ndarray  # (3,) the goal offset in test-move coefficients
    offset_px: np.ndarray  # (2,) the goal offset's pinhole image (nan: the parallel model's)
    model_px2: float  # variance per image axis of the residual's known model error (0: none)


@dataclass(frozen=True)
class Contribution:
    """A view's share of one update: (I_j, i_j) and its NIS against the prior."""

    info: np.ndarray  # (3, 3)
    vector: np.ndarray  # (3,)
    nis: float


@dataclass(frozen=True)
class ViewModel:
    """A single view's learnt state, stepped as the fusion unit steps its stack of views.

    The step in flight is kept with the state before it: the fusion unit says at the next step
    whether the observation entered it (it may have timed out there), and a step it did not take
    is made again as one in which the view saw nothing. Steps the view was not asked in are
    made as one in which it saw nothing: in each, an unseen view learns nothing and its motion
    test's chain of positions breaks, however many there were.
    """

    estimator: NetfusionEstimator
    views: Views  # a stack of one
    epoch: int = 0
    index: int = -1  # the last step made
    last_tool: np.ndarray | None = None  # the tool's image at the last step, where seen there
    before: tuple[Views, np.ndarray | None, int] | None = None  # (views, last_tool, epoch)
    in_flight: ViewStep | None = None

    @classmethod
    def empty(cls, config: NetfusionFilterConfig) -> ViewModel:
        return cls(estimator=config.build(), views=Views.empty((), 1, config.views))

    @property
    def projections(self) -> np.ndarray:
        """F_j (2, 3), zero while not learnt."""
        return self.views.fit.projections[0]

    def observe(
        self, step: ViewStep, tool_px: np.ndarray, target_px: np.ndarray, noise_px: float | None
    ) -> ViewModel:
        """The model after a step in which the view saw its tool and target (px), with its
        sensor's 1-sigma (None: none given)."""
        if self.in_flight is not None and step.index == self.in_flight.index:
            # Asked again in the same step (the first answer was not fused): make it afresh.
            views, last_tool, epoch = self.before
            model = replace(self, views=views, last_tool=last_tool, epoch=epoch, index=step.index - 1,
                            before=None, in_flight=None)
        else:
            model = self._settled(step.last_fused)
        views, last_tool, epoch = model.views, model.last_tool, model.epoch
        if step.index > model.index + 1:
            missed = replace(step, moved_xi=np.zeros(3), test_move=False)
            views, last_tool, epoch = _apply(model.estimator, views, last_tool, epoch, missed, None)
        before = (views, last_tool, epoch)
        views, last_tool, epoch = _apply(
            model.estimator, views, last_tool, epoch, step,
            (np.asarray(tool_px, float), np.asarray(target_px, float), noise_px),
        )
        return replace(model, views=views, last_tool=last_tool, epoch=epoch, index=step.index,
                       before=before, in_flight=step)

    def _settled(self, last_fused: int) -> ViewModel:
        """The model once the fusion unit said whether the step in flight took its observation."""
        if self.in_flight is None or self.in_flight.index == last_fused:
            return replace(self, before=None, in_flight=None)
        views, last_tool, epoch = self.before
        views, last_tool, epoch = _apply(self.estimator, views, last_tool, epoch, self.in_flight, None)
        return replace(self, views=views, last_tool=last_tool, epoch=epoch, before=None, in_flight=None)

    def contribution(self, prior: ViewPrior, tool_px: np.ndarray, target_px: np.ndarray) -> Contribution:
        """This view's (I_j, i_j) and NIS at `prior`, from its residual now (eqs. 4, 8)."""
        offset = np.asarray(prior.offset_px, float)[None]
        I_j, i_j, nis = self.estimator.contributions(
            self.views, np.asarray(prior.xi, float), np.asarray(prior.P, float),
            tool_px=np.asarray(tool_px, float)[None], target_px=np.asarray(target_px, float)[None],
            goal_offset_xi=np.asarray(prior.goal_offset_xi, float),
            goal_offset_px=offset if np.all(np.isfinite(offset)) else None,
            model_px2=np.array([prior.model_px2], float) if prior.model_px2 else None,
        )
        return Contribution(info=I_j[0], vector=i_j[0], nis=float(nis[0]))


def _apply(
    estimator: NetfusionEstimator,
    views: Views,
    last_tool: np.ndarray | None,
    epoch: int,
    step: ViewStep,
    seen: tuple[np.ndarray, np.ndarray, float | None] | None,
) -> tuple[Views, np.ndarray | None, int]:
    """One step of one view, in the fusion unit's order (netfusion.servo.FusionServo.step):
    forget after new test moves, test and learn the executed move from the tool's image motion,
    then take the target's position and the sensor's noise."""
    views = replace(views, faulty=np.array([step.faulty]))
    if step.epoch != epoch:
        views = views.forget_projections()
    if step.moved_xi is not None:
        both = np.array([seen is not None and last_tool is not None])
        motion = (seen[0] - last_tool)[None] if both[0] else np.zeros((1, 2))
        views = learn(estimator, views, moved_xi=np.asarray(step.moved_xi, float), image_motion=motion,
                      seen=both, test_move=step.test_move)
    if seen is None:
        return views, None, step.epoch
    tool, target, noise_px = seen
    noise = np.array([np.nan if noise_px is None else noise_px**2])
    views = views.observe_target(target[None], np.array([True])).report_noise(noise)
    return views, tool, step.epoch
