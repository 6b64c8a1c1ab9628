"""The motion test of netfusion's estimator: a view's tool must follow the robot's executed moves.

Driven through `iteration.learn`, the path the servo and the Monte Carlo share, with a batch axis
of runs; the paper's cameras (pinhole, 2 m) and noise (5 px^2 per image position).
"""

from __future__ import annotations

import numpy as np
import pytest

from netfusion import Done, FusionServo, Observation
from netfusion.estimators import NetfusionEstimator, PaperEstimator
from netfusion.iteration import learn
from netfusion.montecarlo import MonteCarloConfig, paper_cameras
from netfusion.servo import ServoConfig
from netfusion.views import Views, ViewsConfig

VAR_PX2 = 5.0
TEST_MOVE_MM = 50.0
NETFUSION = NetfusionEstimator()
LIMIT = NETFUSION.config.misfit_limit
CAMS = paper_cameras(MonteCarloConfig(), 3)  # index 0 sees the xz-plane


def images(p_mm: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
    """Tool images (..., 3, 2) of every camera, with the paper's noise when `rng` is given."""
    px = np.stack([cam.project(p_mm) for cam in CAMS], axis=-2)
    return px if rng is None else px + np.sqrt(VAR_PX2) * rng.standard_normal(px.shape)


class Cell:
    """Runs of a tool, its views and their learnt state: moves are executed, images taken, the
    views test and learn them."""

    def __init__(self, runs: int, rng: np.random.Generator | None, estimator=NETFUSION) -> None:
        self.rng, self.estimator = rng, estimator
        self.p = np.zeros((runs, 3))
        self.tool = images(self.p, rng)
        views = Views.empty((runs,), len(CAMS), ViewsConfig())
        self.views = views.report_noise(np.full((runs, len(CAMS)), VAR_PX2))
        self.seen = np.ones((runs, len(CAMS)), dtype=bool)

    def move(self, d_mm: np.ndarray, *, test_move: bool = False, tool: np.ndarray | None = None) -> None:
        """Execute `d_mm` (..., 3); `tool` replaces what the cameras see (a fault), nan: keep."""
        self.p = self.p + d_mm
        seen = images(self.p, self.rng)
        if tool is not None:
            seen = np.where(np.isnan(tool), seen, tool)
        moved_xi = np.broadcast_to(d_mm / TEST_MOVE_MM, self.p.shape)
        self.views = learn(
            self.estimator,
            self.views,
            moved_xi=moved_xi,
            image_motion=seen - self.tool,
            seen=self.seen,
            test_move=test_move,
        )
        self.tool = seen

    def test_moves(self, tool: np.ndarray | None = None) -> None:
        for d in TEST_MOVE_MM * np.eye(3):
            self.move(d, test_move=True, tool=tool)

    def frozen(self, view: int, at_px: np.ndarray) -> np.ndarray:
        """What the cameras report when `view` sees the tool stand at `at_px`."""
        tool = np.full(self.tool.shape, np.nan)
        tool[:, view] = at_px
        return tool


def test_test_moves_teach_without_testing_and_a_view_frozen_from_the_start_learns_it() -> None:
    """Before the projections are learnt nothing is tested, even a tool that never moves; one
    frozen from the start learns a zero projection, is consistent with it, and is left to the
    fusion, where it contributes nothing (the Monte Carlo's defect 'same')."""
    cell = Cell(50, np.random.default_rng(1))
    cell.test_moves(tool=cell.frozen(0, np.array([320.0, 240.0])))
    assert cell.views.fit.learnt.all()
    assert not cell.views.trail.misfits.any() and not cell.views.faulty.any()
    for k in range(20):
        d = 2 * TEST_MOVE_MM * np.eye(3)[k % 3] * (-1) ** k
        cell.move(d, tool=cell.frozen(0, np.array([320.0, 240.0])))
    assert not cell.views.faulty.any()


def test_a_frozen_tool_is_marked_faulty_within_misfit_limit_moves() -> None:
    """After the test moves one view's tool stops moving while the robot makes moves across that
    view (100 mm each way in x and z): it fails every move and is faulty after exactly
    `misfit_limit` of them; the others, noisy, are not."""
    cell = Cell(200, np.random.default_rng(2))
    cell.test_moves()
    stuck = cell.tool[:, 0].copy()
    for k in range(12):
        d = 100.0 * np.array([[1.0, 0, 0], [0, 0, 1.0], [-1.0, 0, 0], [0, 0, -1.0]])[k % 4]
        cell.move(d, tool=cell.frozen(0, stuck))
        assert cell.views.faulty[:, 0].all() == (k + 1 >= LIMIT), k
        assert not cell.views.faulty[:, 1:].any()


def test_a_tool_that_jumps_and_then_stands_still_is_marked_while_the_moves_are_small() -> None:
    """The rogue unit of the cell near its goal: its tool jumps 58 px in a 3 mm move and stays put
    through 1 mm moves, each too small to show a frozen tool by itself; the jump stays in the
    innovation (the reference is the last position that agreed), so it is faulty after
    `misfit_limit` moves."""
    cell = Cell(200, np.random.default_rng(3))
    cell.test_moves()
    jumped = cell.tool[:, 0] + np.array([23.3, 53.9])
    rng = np.random.default_rng(4)
    for k in range(8):
        d = rng.standard_normal((200, 3))
        d *= (3.0 if k == 0 else 1.0) / np.linalg.norm(d, axis=1, keepdims=True)
        cell.move(d, tool=cell.frozen(0, jumped))
        assert cell.views.faulty[:, 0].all() == (k + 1 >= LIMIT), k
    assert not cell.views.faulty[:, 1:].any()


def test_one_wild_position_does_not_condemn_a_view() -> None:
    """Noise-free small moves: one position 60 px off (the move into it and the one out of it
    disagree) fails once, and the view is not marked; a position 14 px off that the move into
    it still passed must not become the reference: the position before it is tried as well."""
    for wild in ({3: np.array([60.0, 0.0])}, {2: np.array([5.6, 0.0]), 3: np.array([14.0, 0.0])}):
        cell = Cell(1, None)
        cell.test_moves()
        worst = 0
        for k in range(10):
            tool = cell.frozen(0, images(cell.p + np.array([1.0, 0, 0]), None)[:, 0] + wild.get(k, 0.0))
            cell.move(np.array([1.0, 0.0, 0.0]), tool=tool)
            worst = max(worst, int(cell.views.trail.misfits[0, 0]))
        assert worst <= 1 and not cell.views.faulty.any(), (wild, worst)


def test_a_move_that_was_not_seen_before_and_after_is_not_tested() -> None:
    cell = Cell(5, np.random.default_rng(5))
    cell.test_moves()
    cell.seen[:, 0] = False
    stuck = cell.tool[:, 0].copy()
    for k in range(6):
        cell.move(100.0 * np.eye(3)[k % 3], tool=cell.frozen(0, stuck))
    assert not cell.views.trail.misfits.any() and not cell.views.faulty.any()


def test_the_papers_estimator_has_no_motion_test() -> None:
    cell = Cell(5, np.random.default_rng(6), estimator=PaperEstimator())
    cell.test_moves()
    stuck = cell.tool[:, 0].copy()
    for k in range(6):
        cell.move(100.0 * np.eye(3)[k % 3], tool=cell.frozen(0, stuck))
    assert not cell.views.faulty.any()


def test_healthy_noisy_views_are_not_marked_over_long_runs() -> None:
    """300 runs of 200 moves with the paper's noise, perspective error and every size of move
    (jumps across a 300 mm cube, and millimetre steps): no view is ever marked."""
    rng = np.random.default_rng(7)
    cell = Cell(300, rng)
    cell.test_moves()
    for _ in range(200):
        far = rng.uniform(-150.0, 150.0, cell.p.shape) - cell.p
        near = rng.standard_normal(cell.p.shape)
        cell.move(np.where(rng.random((300, 1)) < 0.3, far, near))
        assert not cell.views.faulty.any()


@pytest.mark.parametrize("fault_at", [4, 6])
def test_a_servo_drops_a_view_that_reports_the_tool_on_the_target(fault_at: int) -> None:
    """The single servo, three noisy cameras that report their noise as sensor units do: after
    `fault_at` corrections one camera reports tool and target on one pixel (the sensor-level
    fault 'same', near the goal as in the cell); it is marked faulty within `misfit_limit` moves
    and the other two finish the task. (Without the reported noise, the target's jump would
    count as noise of the view and widen its gate. A jump right after one of the first, long
    corrections is not caught: that move's model error lets the position before the jump pass
    for the wild one.)"""
    rng = np.random.default_rng(8)
    servo = FusionServo(ServoConfig())
    cams = dict(zip(("xz", "yz", "xy"), CAMS, strict=True))
    tool_mm, target_mm = np.array([180.0, -150.0, 160.0]), np.array([40.0, 20.0, -30.0])
    marked = None
    for step in range(80):
        obs = {}
        for cid, cam in cams.items():
            t, g = (cam.project(x) + np.sqrt(VAR_PX2) * rng.standard_normal(2) for x in (tool_mm, target_mm))
            if cid == "xz" and servo.iteration >= fault_at:
                t = g = np.array([320.0, 240.0])
            obs[cid] = Observation(tool_px=tuple(t), target_px=tuple(g), noise_px=np.sqrt(VAR_PX2))
        command = servo.step(obs)
        if marked is None and "xz" in servo.faulty:
            marked = step
        if isinstance(command, Done):
            break
        tool_mm = tool_mm + np.asarray(command.displacement_mm)
    else:
        raise AssertionError("the servo did not finish")
    assert command.converged, command.reason
    assert marked is not None and marked - (3 + fault_at) < LIMIT  # the first faulty step counts
    assert servo.faulty == ("xz",)
    assert np.linalg.norm(tool_mm - target_mm) < 5.0
