"""Decentralised fusion in the core: each view's own model (netfusion.view_model) computes the
same share of the update as the fusion unit's stacked views, and the sum of the shares is the
central update."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from netfusion import Done, FusionServo, kalman
from netfusion.estimators import NetfusionFilterConfig
from netfusion.servo import ServoConfig
from netfusion.termination import parse_criterion
from netfusion.view_model import ViewModel, ViewPrior, ViewStep
from netfusion.views import Views, _per_array
from tests.core_world import observe, paper_pinholes


def _learnt_views(rng: np.random.Generator, J: int) -> tuple[Views, np.ndarray]:
    """Views that learnt random projections from a few random moves, and the true ones."""
    config = NetfusionFilterConfig()
    views = Views.empty((), J, config.views)
    F_true = rng.normal(0.0, 30.0, (J, 2, 3))
    for _ in range(6):
        c = rng.normal(0.0, 1.0, 3)
        motion = F_true @ c + rng.normal(0.0, 0.5, (J, 2))
        views = views.learn_motion(c, motion, np.ones(J, bool), 1.0)
        views = views.observe_target(rng.normal(300.0, 1.0, (J, 2)), np.ones(J, bool))
    return views, F_true


@pytest.mark.parametrize("seed", range(20))
def test_the_views_shares_summed_are_the_central_stacked_update(seed: int) -> None:
    """Over random views, priors and residuals, each view's own model (a stack of one) gives the
    share the stacked views give it, and the information update by their sum equals the gain-form
    update of the stacked equation (eq. 8) with block-diagonal R, to 1e-9."""
    rng = np.random.default_rng(seed)
    J = int(rng.integers(2, 7))
    views, _ = _learnt_views(rng, J)
    est = NetfusionFilterConfig().build()
    A = rng.normal(size=(3, 3))
    xi, P = rng.normal(size=3), A @ A.T + 0.1 * np.eye(3)
    tool, target = rng.normal(300.0, 50.0, (J, 2)), rng.normal(300.0, 50.0, (J, 2))
    goal_xi = rng.normal(size=3)
    I_c, i_c, nis_c = est.contributions(views, xi, P, tool_px=tool, target_px=target, goal_offset_xi=goal_xi)
    prior = ViewPrior(xi=xi, P=P, goal_offset_xi=goal_xi, offset_px=np.full(2, np.nan), model_px2=0.0)
    for j in range(J):
        one = ViewModel(estimator=est, views=_view(views, j))
        share = one.contribution(prior, tool[j], target[j])
        np.testing.assert_allclose(share.info, I_c[j], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(share.vector, i_c[j], rtol=1e-12, atol=1e-12)
        assert share.nis == pytest.approx(nis_c[j], rel=1e-12)
    x_info, P_info = kalman.information_update(xi, P, I_c.sum(0), i_c.sum(0))
    F = views.fit.projections
    z = target - tool + F @ goal_xi
    xi_rel = np.broadcast_to(xi - goal_xi, (J, 3))
    R = est.measurement_noise(views, xi_rel, P)
    R_stacked = np.zeros((2 * J, 2 * J))
    for j in range(J):
        R_stacked[2 * j:2 * j + 2, 2 * j:2 * j + 2] = R[j]
    x_gain, P_gain = kalman.update(xi, P, F.reshape(2 * J, 3), z.reshape(2 * J), R_stacked)
    np.testing.assert_allclose(x_info, x_gain, atol=1e-9)
    np.testing.assert_allclose(P_info, P_gain, atol=1e-9)


def _view(views: Views, j: int) -> Views:
    """View j of a stack as a stack of one."""
    return _per_array(lambda a: a[j:j + 1], views)


def test_units_own_models_learn_the_servos_projections_and_decentralised_equals_central() -> None:
    """One servo fuses centrally; a second takes each view's share from that view's own model,
    told only what the servo publishes (`view_step`, `view_prior`). A camera drops out for a step
    and one's observation is lost on the way (its model makes that step again as unseen). Every
    decision agrees, xi to 1e-9, every share came from the units where the prior allowed, and each
    unit's projections are the servo's to 1e-9."""
    rng = np.random.default_rng(7)
    cams = paper_pinholes()
    config = ServoConfig(criterion=parse_criterion("est0.5mm"))
    central, decentral = FusionServo(config), FusionServo(config)
    models = {cid: ViewModel.empty(NetfusionFilterConfig()) for cid in cams}
    tool, target = np.array([150.0, -120.0, 90.0]), np.zeros(3)
    supplied_steps = 0
    for step in range(200):
        seen = {k: c for k, c in cams.items() if not (step == 4 and k == "xy")}
        obs = observe(seen, tool, target, lambda: rng.normal(0.0, 0.5, 2))
        shares = {}
        for cid, o in obs.items():
            view_step, prior = decentral.view_step(cid), decentral.view_prior(cid)
            tool_px, target_px = np.array(o.tool_px), np.array(o.target_px)
            models[cid] = models[cid].observe(view_step, tool_px, target_px, o.noise_px)
            shares[cid] = (models[cid].contribution(prior, tool_px, target_px), prior)
        fused = dict(obs)
        if step == 5:
            fused.pop("yz")  # the unit answered, but its answer did not reach the fusion
            shares.pop("yz")
        a = central.step(fused)
        b = decentral.step(fused, contributions=shares)
        assert _decision(a) == _decision(b)
        if central.estimate is not None:
            np.testing.assert_allclose(decentral.estimate.xi, central.estimate.xi, atol=1e-9)
            if decentral.phase != "test" and not isinstance(b, Done):
                assert set(decentral.supplied) == set(decentral.used) & set(shares)
                supplied_steps += bool(decentral.supplied)
        for j, cid in enumerate(decentral.cameras):
            if cid not in fused:
                continue  # its model holds the lost step in flight until the next one settles it
            servo_F = decentral._views.fit.projections[j]
            np.testing.assert_allclose(models[cid].projections, servo_F, atol=1e-9)
        if isinstance(a, Done):
            break
        tool = tool + np.asarray(a.displacement_mm)
    assert isinstance(a, Done) and a.converged
    assert supplied_steps >= 6, step


def _decision(c) -> tuple:
    return ("done", c.code, c.reason) if isinstance(c, Done) else (c.kind, c.displacement_mm)


def test_a_view_step_before_any_move_teaches_nothing() -> None:
    model = ViewModel.empty(NetfusionFilterConfig())
    step = ViewStep(index=0, last_fused=-1, epoch=0, moved_xi=None, test_move=False, faulty=False)
    model = model.observe(step, np.array([1.0, 2.0]), np.array([3.0, 4.0]), None)
    assert not model.views.fit.learnt[0]
    assert model.views.noise.n[0] == 1


def test_a_share_computed_at_another_prior_is_not_summed() -> None:
    """A unit's share at a prior the step does not use (the goal placed anew, a stale model's
    answer) is ignored: the servo computes that view's share itself, and decides as central."""
    rng = np.random.default_rng(3)
    cams = paper_pinholes()
    central, decentral = FusionServo(ServoConfig()), FusionServo(ServoConfig())
    models = {cid: ViewModel.empty(NetfusionFilterConfig()) for cid in cams}
    tool = np.array([150.0, -120.0, 90.0])
    for _ in range(5):  # three test moves, then two fusions
        obs = observe(cams, tool, np.zeros(3), lambda: rng.normal(0.0, 0.5, 2))
        shares = {}
        for cid, o in obs.items():
            told, prior = decentral.view_step(cid), decentral.view_prior(cid)
            tool_px, target_px = np.array(o.tool_px), np.array(o.target_px)
            models[cid] = models[cid].observe(told, tool_px, target_px, o.noise_px)
            share = models[cid].contribution(prior, tool_px, target_px)
            if cid == "xy":  # computed at a prior shifted by a rounding step: stale
                prior = replace(prior, xi=np.nextafter(prior.xi, np.inf))
                share = models[cid].contribution(prior, tool_px, target_px)
            shares[cid] = (share, prior)
        a, b = central.step(obs), decentral.step(obs, contributions=shares)
        assert _decision(a) == _decision(b)
        tool = tool + np.asarray(a.displacement_mm)
    assert set(decentral.supplied) == {"xz", "yz"}
    np.testing.assert_allclose(decentral.estimate.xi, central.estimate.xi, atol=1e-9)
