"""The PyBullet world: DH kinematics, guarded moves, insertion, rendering and image faults."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pybullet as p
import pytest

from protocol.robot import InsertCode, MoveRefusal
from sim import render
from sim.contract import InsertAnswer
from sim.envelope import SafetyEnvelope
from sim.image_faults import (
    OCCLUDER_GREY,
    FaultInjector,
    ImageFault,
    black,
    blurred,
    distorted,
    noisy,
    occluded,
)
from sim.puma import PumaSpec, forward_kinematics
from sim.pybullet_backend import world_config
from sim.render import (
    CameraConfig,
    Renderer,
    attach_renderer,
    default_cameras,
    project_mm,
    projected_box,
    six_cameras,
)
from sim.scenario import load_scenario
from sim.world import WAYPOINT_STEPS, PybulletWorld, WorldConfig


@pytest.fixture(scope="module")
def world() -> PybulletWorld:
    w = PybulletWorld(WorldConfig(renderer="tiny"))
    yield w
    w.close()


def test_dh_forward_kinematics_matches_pybullet_link_frame(world: PybulletWorld) -> None:
    spec, rng = world.config.puma, np.random.default_rng(1)
    for _ in range(50):
        q = rng.uniform(spec.lower_rad, spec.upper_rad)
        for i, qi in enumerate(q):
            p.resetJointState(world.arm, i, qi, physicsClientId=world.client)
        state = p.getLinkState(world.arm, world.tcp_link, computeForwardKinematics=True,
                               physicsClientId=world.client)
        pose = forward_kinematics(spec, q)
        rot = np.reshape(p.getMatrixFromQuaternion(state[5]), (3, 3))
        assert np.abs(np.asarray(state[4]) - pose[:3, 3]).max() < 1e-6  # metres: 1 micrometre
        assert np.abs(rot - pose[:3, :3]).max() < 1e-6
    world.reset()


def test_bad_spec_and_config_are_refused_clearly() -> None:
    with pytest.raises(ValueError, match="6 entries"):
        PumaSpec(d=(0.1, 0.2))
    with pytest.raises(ValueError, match="workspace"):
        WorldConfig(envelope=SafetyEnvelope(300.0, (0, 0, 0), (0, 1, 1)))
    with pytest.raises(ValueError, match="ik_step_mm must be positive"):
        WorldConfig(ik_step_mm=0.0)
    with pytest.raises(ValueError, match="finite"):
        forward_kinematics(PumaSpec(), np.full(6, np.nan))
    with pytest.raises(ValueError, match="outside the workspace"):
        PybulletWorld(WorldConfig(start_tcp_mm=(0.0, 0.0, 2000.0), renderer="tiny"))


@pytest.mark.parametrize("move", [(10, 0, 0), (0, -30, 0), (0, 0, -60), (70, 70, 0),
                                  (-100, 0, 0), (40, -50, 60)])
def test_move_is_accurate_and_reports_odometry(world: PybulletWorld, move: tuple) -> None:
    world.reset()
    before = np.asarray(world.tcp_mm())
    outcome = world.move(move)
    after = np.asarray(world.tcp_mm())
    assert outcome.accepted and outcome.reason == "", outcome.reason
    assert np.linalg.norm(after - before - move) < 0.05
    assert np.allclose(outcome.executed_mm, after - before)
    assert np.allclose(outcome.tcp_mm, after)
    # The peg still points straight down.
    state = p.getLinkState(world.arm, world.tcp_link, physicsClientId=world.client)
    z_axis = np.reshape(p.getMatrixFromQuaternion(state[5]), (3, 3))[:, 2]
    assert z_axis @ (0, 0, -1) > np.cos(np.radians(0.01))


@pytest.mark.parametrize("command, reason", [
    ((400.0, 0.0, 0.0), "step of 400.0 mm exceeds the limit of 300.0 mm"),
    ((0.0, 0.0, -250.0), "outside the workspace box"),
    ((float("nan"), 0.0, 0.0), "must be a finite 3-vector"),
    ((1.0, 2.0), "must be a finite 3-vector"),
    ("left", "is not numeric"),
])
def test_envelope_refuses_without_moving(world: PybulletWorld, command: object,
                                         reason: str) -> None:
    world.reset()
    before = world.tcp_mm()
    outcome = world.move(command)
    assert not outcome.accepted and outcome.refusal is MoveRefusal.LIMITS
    assert outcome.reason.startswith("refused: ") and reason in outcome.reason
    assert outcome.executed_mm == (0.0, 0.0, 0.0)
    assert np.allclose(world.tcp_mm(), before, atol=1e-6)


def test_move_stops_at_a_joint_limit() -> None:
    # Shoulder joint limited to +-10 degrees: a long sideways move must stop part way.
    spec = PumaSpec(lower_deg=(-10.0, -45.0, -225.0, -110.0, -100.0, -266.0),
                    upper_deg=(10.0, 225.0, 45.0, 170.0, 100.0, 266.0))
    with PybulletWorld(WorldConfig(puma=spec, start_tcp_mm=(500.0, -150.0, 250.0),
                                   renderer="tiny")) as w:
        outcome = w.move((0.0, 250.0, 0.0))
        assert outcome.accepted and "joint limit" in outcome.reason
        assert 0 < outcome.executed_mm[1] < 250.0
        assert np.allclose(outcome.tcp_mm, w.tcp_mm())


def test_seeded_reset_randomises_reproducibly() -> None:
    cfg = WorldConfig(target_jitter_mm=30.0, start_jitter_mm=20.0, renderer="tiny")
    with PybulletWorld(cfg) as w:
        w.reset(7)
        first = (w.hole_mm(), w.tcp_mm())
        w.reset(8)
        assert w.hole_mm() != first[0]
        w.reset(7)
        assert w.hole_mm() == first[0]
        assert np.allclose(w.tcp_mm(), first[1], atol=1e-3)


SHIPPED = load_scenario("pybullet")


@pytest.fixture(scope="module")
def shipped() -> PybulletWorld:
    """The shipped rendered cell's world (its cube, start and envelope), not rendered."""
    w = PybulletWorld(replace(world_config(SHIPPED), renderer="tiny"))
    yield w
    w.close()


def _above_hole(world: PybulletWorld, offset_x_mm: float) -> None:
    """The peg tip at the scenario's hover height over the hole, offset_x_mm off its axis."""
    world.reset()
    goal = np.add(world.hole_mm(), (offset_x_mm, 0.0, SHIPPED.render.hover_mm))
    for _ in range(3):  # the IK closes the remaining error in a move or two
        outcome = world.move(goal - np.asarray(world.tcp_mm()))
        assert outcome.accepted and outcome.reason == "", outcome.reason
    assert np.linalg.norm(np.subtract(world.tcp_mm(), goal)) < 0.05


def _insert(world: PybulletWorld) -> InsertAnswer:
    return world.insert(max_depth_mm=SHIPPED.insert_depth_mm, max_force_n=SHIPPED.insert_force_n)


@pytest.mark.parametrize("offset_x_mm", [0.0, 1.5, -1.5])
def test_a_peg_within_the_clearance_goes_in_gently(shipped: PybulletWorld,
                                                   offset_x_mm: float) -> None:
    """Centred, or 1.5 mm off (the clearance is 2 mm): the peg descends into the 30 mm hole and
    stops on its floor by the force guard, never pressing more than twice the guard."""
    _above_hole(shipped, offset_x_mm)
    outcome = _insert(shipped)
    assert outcome.code is InsertCode.INSERTED and outcome.inserted, outcome
    assert "stopped: contact force" in outcome.reason or "blocked by contact" in outcome.reason
    assert outcome.depth_mm == pytest.approx(shipped.config.cube.hole_depth_mm, abs=0.5)
    assert 0 < outcome.peak_force_n <= 2 * SHIPPED.insert_force_n, outcome
    assert outcome.peak_step is not None and outcome.peak_step > 0
    # The peg still points straight down after the compliant descent.
    state = p.getLinkState(shipped.arm, shipped.tcp_link, physicsClientId=shipped.client)
    z_axis = np.reshape(p.getMatrixFromQuaternion(state[5]), (3, 3))[:, 2]
    assert z_axis @ (0, 0, -1) > np.cos(np.radians(0.5))


@pytest.mark.parametrize("offset_x_mm", [10.0, -10.0, 5.0])
def test_a_peg_off_the_hole_strikes_the_top_gently(shipped: PybulletWorld,
                                                   offset_x_mm: float) -> None:
    """10 mm off the axis (on the rim) or 5 mm (half over the opening): the peg strikes the top
    and stops there, never pressing more than twice the guard."""
    _above_hole(shipped, offset_x_mm)
    outcome = _insert(shipped)
    assert outcome.code is InsertCode.BLOCKED and not outcome.inserted, outcome
    assert "stopped: contact force" in outcome.reason or "blocked by contact" in outcome.reason
    assert outcome.depth_mm == 0.0
    assert shipped.tcp_mm()[2] > shipped.config.cube.size_mm - 0.5  # on the top, not beside
    assert 0 < outcome.peak_force_n <= 2 * SHIPPED.insert_force_n, outcome


class ForceLog(PybulletWorld):
    """The shipped world, keeping every contact force it measures."""

    def __init__(self) -> None:
        self.forces: list[float] = []
        super().__init__(replace(world_config(SHIPPED), renderer="tiny"))

    def _contact_force(self) -> float:
        force = super()._contact_force()
        self.forces.append(force)
        return force


def test_the_peak_is_that_of_a_physics_step_not_of_a_waypoint() -> None:
    """Every physics step of the descent is measured: the peak reported is the largest of them
    and its step is the one that measured it, between two waypoints."""
    with ForceLog() as w:
        _above_hole(w, 10.0)
        w.forces.clear()
        outcome = _insert(w)
    assert outcome.peak_force_n == max(w.forces)
    assert outcome.peak_step == int(np.argmax(w.forces)) + 1
    assert outcome.peak_step % WAYPOINT_STEPS != 0
    assert w.forces[outcome.peak_step - 2] < outcome.peak_force_n


def test_insertion_refuses_bad_arguments(world: PybulletWorld) -> None:
    world.reset()
    for depth, force in ((float("nan"), 10.0), (10.0, -1.0), (500.0, 10.0)):
        outcome = world.insert(depth, force)
        assert outcome.code is InsertCode.REFUSED and outcome.reason.startswith("refused: ")
        assert outcome.peak_force_n is None


def _sphere_scene(backend: str) -> tuple[int, str]:
    client = p.connect(p.DIRECT)
    chosen = attach_renderer(client, backend)  # type: ignore[arg-type]
    vis = p.createVisualShape(p.GEOM_SPHERE, radius=0.008, rgbaColor=(1, 0, 0, 1),
                              physicsClientId=client)
    p.createMultiBody(baseMass=0, baseVisualShapeIndex=vis, basePosition=SPHERE_MM * 1e-3,
                      physicsClientId=client)
    return client, chosen


SPHERE_MM = np.array([530.3, 41.7, 133.1])
SPHERE_CAMERAS = [*default_cameras(),
                  CameraConfig("wide", (900, -700, 600), (400, 300, 0), width=320, height=240,
                               fov_deg=50)]


def _centroid_errors(client: int, backend: str) -> np.ndarray:
    renderer = Renderer(client, SPHERE_CAMERAS, backend)  # type: ignore[arg-type]
    errors = []
    for cam in SPHERE_CAMERAS:
        image = renderer.render_bare(cam.name)
        rows, cols = np.nonzero((image[..., 0] > 100) & (image[..., 1] < 80))
        assert len(rows) > 5, f"sphere not visible in {cam.name}"
        errors.append(np.array([cols.mean(), rows.mean()]) - project_mm(cam, SPHERE_MM)[0])
    return np.array(errors)


@pytest.mark.parametrize("backend", ["tiny", "egl"])
def test_rendered_sphere_centroid_matches_projection(backend: str) -> None:
    if backend == "egl" and not render.egl_available():
        pytest.skip("EGL not available here")
    client, chosen = _sphere_scene(backend)
    try:
        assert chosen == backend
        assert np.abs(_centroid_errors(client, chosen)).max() < 0.5
    finally:
        p.disconnect(client)


def test_tiny_renderer_is_shifted_without_the_correction(monkeypatch: pytest.MonkeyPatch) -> None:
    # Proves the correction is needed: without it TinyRenderer is off by about half a pixel.
    measured = render.TINY_SHIFT_PX
    monkeypatch.setattr(render, "TINY_SHIFT_PX", (0.0, 0.0))
    client, chosen = _sphere_scene("tiny")
    try:
        mean = _centroid_errors(client, chosen).mean(axis=0)
        assert mean == pytest.approx(measured, abs=0.2)
    finally:
        p.disconnect(client)


def test_default_cameras_see_tool_and_target(world: PybulletWorld) -> None:
    world.reset()
    renderer = Renderer(world.client, six_cameras(), world.render_backend, seed=0)
    for cam in renderer.cameras.values():
        for part in ("tool", "target"):
            x0, y0, x1, y1 = projected_box(cam, world.outline_mm(part), margin_px=0)
            assert 0 <= x0 < x1 <= cam.width and 0 <= y0 < y1 <= cam.height, (cam.name, part)
    image = renderer.render("cam0")
    assert image.shape == (480, 640, 3) and image.dtype == np.uint8
    # Explicit colours: red tool and blue target appear where they project.
    cam = renderer.cameras["cam0"]
    x0, y0, x1, y1 = projected_box(cam, world.outline_mm("tool"))
    tool = image[y0:y1, x0:x1].reshape(-1, 3).astype(int)
    assert np.sum((tool[:, 0] > 150) & (tool[:, 1] < 80) & (tool[:, 2] < 80)) > 20
    x0, y0, x1, y1 = projected_box(cam, world.outline_mm("target"))
    target = image[y0:y1, x0:x1].reshape(-1, 3).astype(int)
    assert np.sum((target[:, 2] > 120) & (target[:, 0] < 80)) > 50


def test_sensor_noise_is_gaussian_and_new_in_every_frame(world: PybulletWorld) -> None:
    world.reset()
    cam = CameraConfig("noisy", (1300.0, -1000.0, 800.0), (520.0, 30.0, 150.0), noise_sigma=2.0)
    renderer = Renderer(world.client, [cam], world.render_backend, seed=1)
    bare = renderer.render_bare("noisy").astype(int)
    first, second = (renderer.render("noisy").astype(int) - bare for _ in range(2))
    mid = (bare > 10) & (bare < 245)  # away from clipping
    assert abs(first[mid].mean()) < 0.05 and abs(first[mid].std() - 2.0) < 0.1
    assert abs(np.corrcoef(first[mid], second[mid])[0, 1]) < 0.02  # not the same noise again


def test_camera_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="look-at"):
        CameraConfig("c", (1, 2, 3), (1, 2, 3))
    with pytest.raises(ValueError, match="parallel"):
        CameraConfig("c", (0, 0, 1000), (0, 0, 0))
    with pytest.raises(ValueError, match="resolution"):
        CameraConfig("c", (1000, 0, 0), (0, 0, 0), width=0)


def test_distortion_in_render_matches_distorted_projection(world: PybulletWorld) -> None:
    # Aimed beside the target, so the hole sits far from the image centre.
    hole = np.asarray(world.hole_mm())
    eye, aim = np.add(hole, (900.0, 0.0, 700.0)), np.add(hole, (0.0, 600.0, 0.0))
    base = CameraConfig("plain", tuple(eye), tuple(aim), fov_deg=60.0)
    warped = CameraConfig(**{**base.__dict__, "name": "warped", "k1": -0.35})
    renderer = Renderer(world.client, [base, warped], world.render_backend)
    hole_plain, hole_warped = (project_mm(c, np.array([world.hole_mm()]))[0]
                               for c in (base, warped))
    assert np.linalg.norm(hole_plain - hole_warped) > 5.0
    for cam, hole in ((base, hole_plain), (warped, hole_warped)):
        image = renderer.render(cam.name).astype(int)
        yellow = (image[..., 0] > 150) & (image[..., 1] > 130) & (image[..., 2] < 90)
        rows, cols = np.nonzero(yellow)
        assert len(rows) > 10
        assert np.linalg.norm([cols.mean() - hole[0], rows.mean() - hole[1]]) < 1.0


# ---- image faults --------------------------------------------------------------------------

@pytest.fixture()
def image() -> np.ndarray:
    rng = np.random.default_rng(3)
    img = np.full((60, 80, 3), 90, np.uint8)
    img[20:40, 30:50] = (220, 30, 30)
    img += rng.integers(0, 10, img.shape, dtype=np.uint8)
    return img


def test_black_noisy_blurred_distorted_occluded(image: np.ndarray) -> None:
    assert not black(image).any()
    noise = noisy(image, 10.0, np.random.default_rng(0)).astype(float) - image
    assert 8.0 < noise.std() < 12.0
    assert blurred(image, 9)[..., 0].std() < image[..., 0].std() * 0.9
    warped = distorted(image, -0.3)
    assert warped.shape == image.shape and np.abs(warped.astype(int) - image).mean() > 5
    assert np.array_equal(distorted(image, 0.0), image)
    patch = occluded(image, (25, 15, 55, 45))
    assert (patch[15:45, 25:55] == OCCLUDER_GREY).all()
    assert np.array_equal(patch[:15], image[:15])
    assert np.array_equal(occluded(image, (-10, -10, 5, 5))[:5, :5], np.full((5, 5, 3), 128))


def test_fault_injector_states(image: np.ndarray) -> None:
    injector = FaultInjector(seed=0)
    assert np.array_equal(injector.apply(image), image)
    injector.set(ImageFault("frozen"))
    other = np.zeros_like(image)
    assert np.array_equal(injector.apply(other), image)  # repeats the last frame seen
    injector.set(ImageFault("dropped"))
    assert injector.apply(image) is None
    injector.set(ImageFault("occlude_tool"))
    with pytest.raises(ValueError, match="pixel box"):
        injector.apply(image)
    assert (injector.apply(image, (0, 0, 10, 10))[:10, :10] == OCCLUDER_GREY).all()
    injector.set(ImageFault("clear"))
    assert np.array_equal(injector.apply(image), image)


def test_bad_faults_are_refused(image: np.ndarray) -> None:
    with pytest.raises(ValueError, match="unknown image fault"):
        ImageFault("melted")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="sigma_px"):
        ImageFault("blurred", {"sigma_px": -1.0})
    with pytest.raises(ValueError, match="uint8"):
        black(image.astype(float))


@pytest.mark.parametrize(("offset_mm", "found"), [((4.0, -3.0), True), ((10.0, 0.0), False)])
def test_the_spiral_search_finds_a_hole_within_its_radius_and_only_there(
        shipped: PybulletWorld, offset_mm: tuple[float, float], found: bool) -> None:
    """5 mm off (2.5 times the clearance): the first descent stops on the top, the search finds
    the opening by the peg sinking and the peg goes down to the floor. 10 mm off, beyond the
    6 mm search: every try stops on the top and the peg stays within the search's radius of
    where it began. Every descent is guarded: never more than twice the guard."""
    shipped.reset()
    goal = np.add(shipped.hole_mm(), (*offset_mm, SHIPPED.render.hover_mm))
    for _ in range(3):
        assert shipped.move(goal - np.asarray(shipped.tcp_mm())).accepted
    search = SHIPPED.insert_search
    out = shipped.insert(SHIPPED.insert_depth_mm, SHIPPED.insert_force_n, search, SHIPPED.render.hover_mm)
    assert 0 < out.peak_force_n <= 2 * SHIPPED.insert_force_n, out
    wandered = np.linalg.norm(np.subtract(shipped.tcp_mm(), goal)[:2])
    if found:
        assert out.code is InsertCode.INSERTED and "found by the spiral search" in out.reason, out
        assert out.depth_mm == pytest.approx(shipped.config.cube.hole_depth_mm, abs=0.5)
    else:
        assert out.code is InsertCode.BLOCKED and "found no hole" in out.reason, out
        assert shipped.tcp_mm()[2] > shipped.config.cube.size_mm - 0.5
    assert wandered <= search.radius_mm + 0.5
