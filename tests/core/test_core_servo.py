"""FusionServo, the paper's control loop as a pure state machine, driven by a tiny world."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, reject, settings
from hypothesis import strategies as st

from netfusion import Done, FusionServo, Move, Observation
from netfusion.cameras import ParallelCamera, PinholeCamera
from netfusion.errors import ConfigError, ObservationError
from netfusion.estimators import PaperFilterConfig
from netfusion.fusion import best_views, fusion_covariance_mm2
from netfusion.servo import ServoConfig
from netfusion.termination import parse_criterion
from tests.core_world import drive, observe, paper_parallels, paper_pinholes

START, TARGET = np.array([150.0, 250.0, 0.0]), np.array([-50.0, 340.0, 163.0])
TIGHT = parse_criterion("0.000000001mm")  # three moves each shorter than a picometre


def _two(cams: dict) -> dict:
    return {k: cams[k] for k in ("xz", "yz")}


def test_three_test_moves_first_then_corrections_then_done_with_a_reason() -> None:
    servo = FusionServo()
    done, _, moves = drive(servo, _two(paper_pinholes()), START, TARGET)
    assert [m.kind for m in moves[:3]] == ["test"] * 3
    np.testing.assert_allclose([m.displacement_mm for m in moves[:3]], 50.0 * np.eye(3))
    assert moves[3:] and all(m.kind == "correction" for m in moves[3:])
    assert [m.iteration for m in moves[3:]] == list(range(1, len(moves) - 2))
    assert done.converged and "est1.5mm" in done.reason and done.iteration == len(moves) - 3
    assert servo.phase == "done" and servo.step({}) is done


@pytest.mark.parametrize("estimator", [PaperFilterConfig(), None], ids=["paper", "netfusion"])
def test_noise_free_parallel_cameras_reach_the_target_exactly(estimator) -> None:
    extra = {"estimator": estimator} if estimator else {}
    servo = FusionServo(ServoConfig(criterion=TIGHT, **extra))
    done, tool, _ = drive(servo, _two(paper_parallels()), START, TARGET)
    assert done.converged
    assert np.linalg.norm(tool - TARGET) < 1e-6


def test_noise_free_pinhole_cameras_converge() -> None:
    servo = FusionServo(ServoConfig(criterion=parse_criterion("0.000001mm")))
    done, tool, _ = drive(servo, paper_pinholes(), START, TARGET)
    assert done.converged and np.linalg.norm(tool - TARGET) < 1e-3


def test_goal_offset_is_honoured() -> None:
    offset = (0.0, 0.0, -50.0)
    servo = FusionServo(ServoConfig(criterion=TIGHT, goal_offset_mm=offset))
    done, tool, _ = drive(servo, _two(paper_parallels()), START, TARGET)
    assert done.converged
    np.testing.assert_allclose(tool, TARGET + offset, atol=1e-6)


def test_same_inputs_give_the_same_commands_bit_for_bit() -> None:
    runs = []
    for _ in range(2):
        rng = np.random.default_rng(11)
        servo = FusionServo()
        done, tool, moves = drive(
            servo, paper_pinholes(), START, TARGET, noise=lambda r=rng: r.normal(0.0, 2.2, 2)
        )
        runs.append((done, tool.tobytes(), [m.displacement_mm for m in moves]))
    assert runs[0] == runs[1]
    assert np.linalg.norm(np.frombuffer(runs[0][1]) - TARGET) < 6.0


def test_a_camera_that_leaves_is_dropped_without_new_test_moves() -> None:
    servo = FusionServo(ServoConfig(criterion=TIGHT))

    def visible(k: int) -> set[str]:
        return {"yz", "xy"} | ({"xz"} if k <= 5 else set())

    done, tool, moves = drive(servo, paper_parallels(), START, TARGET, visible=visible)
    assert done.converged and sum(m.kind == "test" for m in moves) == 3
    assert servo.used == ("yz", "xy")
    assert np.linalg.norm(tool - TARGET) < 1e-6


def test_a_joining_camera_learns_from_new_test_moves_when_too_few_are_left() -> None:
    # xy joins at step 5 but has not seen motion spanning 3D; when yz leaves at step 8 only
    # xz is usable, so the servo tests again from where it is and then fuses xz and xy.
    def visible(k: int) -> set[str]:
        return {"xz"} | ({"yz"} if k <= 8 else set()) | ({"xy"} if k >= 5 else set())

    servo = FusionServo(ServoConfig(criterion=TIGHT))
    done, tool, moves = drive(servo, paper_parallels(), START, TARGET, visible=visible)
    assert [i for i, m in enumerate(moves) if m.kind == "test"] == [0, 1, 2, 9, 10, 11]
    assert servo.cameras == ("xz", "yz", "xy") and servo.used == ("xz", "xy")
    assert done.converged and np.linalg.norm(tool - TARGET) < 1e-6


def test_a_camera_joining_a_set_that_barely_sees_one_direction_gets_test_moves() -> None:
    # After xz leaves, yz and its twin on the other side (-x) see x only through perspective:
    # the fusion equation is ill-conditioned, and the moves near the goal are too small to teach
    # xy, which joined at the same step; so the servo tests again and fuses xy too.
    cams = {**paper_pinholes(), "myz": PinholeCamera.looking_at(np.array([-2000.0, 0, 0]), np.zeros(3))}

    def visible(k: int) -> set[str]:
        return {"yz", "myz"} | ({"xz"} if k <= 4 else {"xy"})

    servo = FusionServo(ServoConfig(criterion=parse_criterion("est1mm")))
    done, tool, moves = drive(servo, cams, START, TARGET, visible=visible)
    tests = [i for i, m in enumerate(moves) if m.kind == "test"]
    assert len(tests) == 6 and tests[3] >= 5
    assert "xy" in servo.used
    assert done.converged and np.linalg.norm(tool - TARGET) < 0.1


def test_a_single_camera_ends_with_a_reason_not_a_crash() -> None:
    servo = FusionServo()
    done, _, moves = drive(servo, {"xz": paper_parallels()["xz"]}, START, TARGET)
    assert not done.converged and "usable camera" in done.reason
    assert len(moves) == 3 * (1 + servo.config.max_retests)


@pytest.mark.parametrize(
    "obs",
    [
        Observation(tool_px=(np.nan, 1.0), target_px=(0.0, 0.0)),
        Observation(tool_px=(1.0, 1.0), target_px=(np.inf, 0.0)),
        Observation(tool_px=(1.0, 1.0), target_px=(0.0, 0.0), noise_px=-1.0),
        Observation(tool_px=(1.0, 1.0, 1.0), target_px=(0.0, 0.0)),  # type: ignore[arg-type]
    ],
)
def test_bad_observations_are_refused_clearly(obs: Observation) -> None:
    servo = FusionServo()
    with pytest.raises(ObservationError, match="camera 'bad'"):
        servo.step({"bad": obs})
    # the servo is still usable afterwards
    assert isinstance(servo.step({"good": Observation((1.0, 2.0), (3.0, 4.0))}), Move)


def test_bad_executed_move_is_refused() -> None:
    servo = FusionServo()
    servo.step({"a": Observation((1.0, 2.0), (3.0, 4.0))})
    with pytest.raises(ObservationError, match="executed"):
        servo.step({"a": Observation((1.0, 2.0), (3.0, 4.0))}, executed_mm=(np.nan, 0.0, 0.0))


def test_singular_test_moves_are_a_config_error() -> None:
    config = ServoConfig(test_moves_mm=((50.0, 0.0, 0.0), (0.0, 50.0, 0.0), (50.0, 50.0, 0.0)))
    with pytest.raises(ConfigError, match="linearly independent"):
        FusionServo(config)


def test_fewer_than_two_cameras_cannot_be_configured() -> None:
    with pytest.raises(ValueError, match="min_cameras"):
        ServoConfig(min_cameras=1)


_row = st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3)


@st.composite
def camera_sets(draw: st.DrawFn) -> list[np.ndarray]:
    count = draw(st.integers(2, 4))
    Ps = [0.7 * np.array([draw(_row), draw(_row)]) for _ in range(count)]
    H = np.vstack(Ps)
    sv = np.linalg.svd(H, compute_uv=False)
    if sv[-1] < 0.05 * sv[0] or sv[0] < 0.1:
        reject()
    return Ps


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(
    Ps=camera_sets(),
    noise=st.floats(0.0, 3.0),
    max_step=st.floats(1.0, 300.0),
    seed=st.integers(0, 2**16),
    paper=st.booleans(),
)
def test_corrections_respect_the_step_limit_and_are_never_nan(
    Ps: list[np.ndarray], noise: float, max_step: float, seed: int, paper: bool
) -> None:
    rng = np.random.default_rng(seed)
    cams = {f"c{j}": ParallelCamera(P=P, offset=np.array([320.0, 240.0])) for j, P in enumerate(Ps)}
    extra = {"estimator": PaperFilterConfig()} if paper else {}
    servo = FusionServo(ServoConfig(max_step_mm=max_step, **extra))
    tool, target = rng.uniform(-300, 300, 3), rng.uniform(-300, 300, 3)
    for _ in range(40):
        command = servo.step(observe(cams, tool, target, lambda: rng.uniform(-noise, noise, 2)))
        if isinstance(command, Done):
            break
        d = np.asarray(command.displacement_mm)
        assert np.all(np.isfinite(d))
        if command.kind == "correction":
            assert np.linalg.norm(d) <= max_step * (1 + 1e-12)
        tool = tool + d
    if servo.estimate is not None:
        assert np.all(np.isfinite(servo.estimate.xi)) and np.all(np.isfinite(servo.estimate.P))


def _orbit(azimuth_deg: float, elevation_deg: float, distance_mm: float = 2000.0) -> PinholeCamera:
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    eye = distance_mm * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return PinholeCamera.looking_at(eye, np.zeros(3))


def test_best_views_keep_the_view_apart_from_three_that_look_alike() -> None:
    # Three views within 18 degrees of azimuth see the depth between them poorly however many
    # they are (a drawn rig's run ended 4 mm off the hole's axis with such three); the fourth
    # view, 70 degrees away, must be among the three kept.
    cams = {"a": _orbit(-81, 33), "b": _orbit(-66, 17), "c": _orbit(-63, 12), "d": _orbit(2, 20)}
    servo = FusionServo(ServoConfig(criterion=TIGHT))
    tool = START.copy()
    for _ in range(3):
        move = servo.step(observe(cams, tool, TARGET, None))
        assert isinstance(move, Move) and move.kind == "test"
        tool = tool + np.asarray(move.displacement_mm)
    servo.step(observe(cams, tool, TARGET, None))
    kept = servo.best_views(cams, 3)
    assert "d" in kept and len(kept) == 3
    # ... and the three kept are stated to place the goal better than the three alike.
    assert servo.fusion_sigma_mm(kept) < 0.7 * servo.fusion_sigma_mm(("a", "b", "c"))
    assert servo.fusion_sigma_mm(cams) <= servo.fusion_sigma_mm(kept)
    assert servo.fusion_sigma_mm(("a",)) == np.inf  # one view leaves the move undetermined


def test_best_views_offer_only_learnt_views_and_all_where_few() -> None:
    servo = FusionServo(ServoConfig(criterion=TIGHT))
    assert servo.best_views(["xz", "yz"], 3) == ()  # nothing learnt before the test moves
    cams = paper_pinholes()
    tool = START.copy()
    for _ in range(4):
        move = servo.step(observe(cams, tool, TARGET, None))
        tool = tool + np.asarray(move.displacement_mm)
    assert servo.best_views(["xz", "yz", "xy", "never-seen"], 3) == ("xy", "xz", "yz")
    assert len(servo.best_views(cams, 2)) == 2


def test_fusion_covariance_is_infinite_where_the_views_leave_xi_undetermined() -> None:
    F = np.array([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], [[2.0, 0.0, 0.0], [0.0, 3.0, 0.0]]])
    cov = fusion_covariance_mm2(F, np.ones(2), np.eye(3), np.ones(2, bool))
    assert np.all(np.isinf(cov))
    with pytest.raises(ConfigError):
        best_views(F, np.ones(2), np.eye(3), np.ones(2, bool), 0)


def test_fusion_covariance_weighs_each_view_by_its_noise() -> None:
    rng = np.random.default_rng(3)
    F = rng.normal(size=(3, 2, 3))
    var = np.array([0.5, 1.0, 4.0])
    D = 50.0 * np.eye(3)
    info = sum(F[j].T @ F[j] / var[j] for j in range(3))
    expected = D @ np.linalg.inv(info) @ D.T
    np.testing.assert_allclose(fusion_covariance_mm2(F, var, D, np.ones(3, bool)), expected, rtol=1e-12)
    # A noisier view costs less to lose: of two alike but for noise, the noisier goes.
    F4 = np.concatenate([F, F[2:3]])
    var4 = np.array([0.5, 1.0, 1.0, 9.0])
    assert best_views(F4, var4, D, np.ones(4, bool), 3).tolist() == [True, True, True, False]


def test_a_trial_step_leaves_the_servo_as_it_was() -> None:
    cams = paper_pinholes()
    servo, twin = FusionServo(ServoConfig(criterion=TIGHT)), FusionServo(ServoConfig(criterion=TIGHT))
    tool = START.copy()
    for _ in range(5):
        obs = observe(cams, tool, TARGET, None)
        trial = servo.trial(obs)
        command, same = servo.step(obs), twin.step(obs)
        assert trial is not None and trial.phase == servo.phase
        assert command == same
        np.testing.assert_equal(trial.estimate_mm, servo.estimate_mm)  # nan alike before a fusion
        tool = tool + np.asarray(command.displacement_mm)
    bad = {"xz": Observation(tool_px=(float("nan"), 0.0), target_px=(0.0, 0.0))}
    assert servo.trial(bad) is None
    assert servo.step(observe(cams, tool, TARGET, None)) == twin.step(observe(cams, tool, TARGET, None))
