"""Scenario files: the cell to run (cameras, robot, target, noise, faults, estimator, termination).

A scenario is YAML or TOML validated by pydantic; errors name the file and the field.
"""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from pydantic_core import PydanticCustomError

from netfusion.errors import ConfigError
from netfusion.fusion import test_move_matrix
from netfusion.servo import ServoConfig
from protocol.faults import FAULTS, FaultError, FaultKind, FaultLevel, fault_params
from sim.rigs import RandomViews
from sim.search import SpiralSearch

Vec3 = tuple[float, float, float]

FOV_MIN_DEG, FOV_MAX_DEG = 1.0, 170.0
"""The vertical fields of view a rendered camera takes (the renderer's rule, checked here too)."""


class ViewFault(NamedTuple):
    """Why a camera pose has no defined view, and the pose field to blame."""

    field: Literal["eye_mm", "look_at_mm", "up"]
    why: str


def view_fault(eye_mm: object, look_at_mm: object, up: object) -> ViewFault | None:
    """Why a camera at `eye_mm` looking at `look_at_mm` with `up` has no defined view (None if
    it has one). The one rule for the scenario check and the renderer alike."""
    named = (("eye_mm", eye_mm), ("look_at_mm", look_at_mm), ("up", up))
    for name, value in named:
        v = np.asarray(value, dtype=float)
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            return ViewFault(name, "position, look-at and up need 3 finite numbers")
    eye, at, u = (np.asarray(v, dtype=float) for _, v in named)
    forward = at - eye
    if np.linalg.norm(forward) < 1e-6:
        return ViewFault("look_at_mm", "look-at point equals the position")
    if np.linalg.norm(u) < 1e-9:
        return ViewFault("up", "up vector is zero")
    if np.linalg.norm(np.cross(forward, u)) < 1e-6 * np.linalg.norm(forward):
        return ViewFault("up", "up vector is parallel to the view direction")
    return None


def view_refusal(eye_mm: object, look_at_mm: object, up: object) -> str:
    """`view_fault`'s words alone ('' for a defined view), for callers that only report them."""
    fault = view_fault(eye_mm, look_at_mm, up)
    return "" if fault is None else fault.why


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class CameraSpec(_Model):
    """One camera: pose by look-at, intrinsics, and what it can see."""

    id: str = Field(pattern=r"^[A-Za-z0-9_.-]{1,64}$")
    eye_mm: Vec3
    look_at_mm: Vec3 = (0.0, 0.0, 0.0)
    up: Vec3 = (0.0, 0.0, 1.0)
    width: int = Field(640, ge=16, le=8192)
    height: int = Field(480, ge=16, le=8192)
    focal_mm: float = Field(20.0, gt=0)
    px_per_mm: float = Field(70.0, gt=0)
    fov_deg: float | None = Field(
        None, ge=FOV_MIN_DEG, le=FOV_MAX_DEG, description="vertical field of view (rendered)"
    )
    k1: float = 0.0
    k2: float = 0.0
    blur_px: float = Field(0.0, ge=0)
    pixel_noise: float = Field(2.0, ge=0, description="grey-level sensor noise (rendered)")
    noise_px: float = Field(2.236, ge=0, description="1-sigma of each tracked image position")
    sees_target: bool = True
    source: str | None = Field(
        None, max_length=1000, description="where its unit's pictures come from (rendered): "
        "'zenoh' or none for the sim's frames, a device (0, /dev/video0), a video file, or an "
        "http:// (MJPEG) or rtsp:// URL; `netfusion sensor --source` overrides it"
    )


class RobotSpec(_Model):
    arm: Literal["puma", "panda"] = Field(
        "puma", description="the rendered cell's arm (sim.arm): a Puma 560 or a Franka Panda"
    )
    start_mm: Vec3 = (150.0, 250.0, 0.0)
    max_step_mm: float = Field(250.0, gt=0, description="longest single move the robot accepts")
    workspace_min_mm: Vec3 = (-600.0, -600.0, -400.0)
    workspace_max_mm: Vec3 = (600.0, 800.0, 600.0)
    max_rate_hz: float = Field(200.0, gt=0, description="most move commands accepted per second")

    @model_validator(mode="after")
    def _inside(self) -> RobotSpec:
        lo, hi = self.workspace_min_mm, self.workspace_max_mm
        if any(a >= b for a, b in zip(lo, hi, strict=True)):
            raise ValueError("workspace_min_mm must be below workspace_max_mm on every axis")
        if any(not a <= s <= b for a, s, b in zip(lo, self.start_mm, hi, strict=True)):
            raise ValueError("start_mm lies outside the workspace")
        return self


class TargetSpec(_Model):
    position_mm: Vec3 = (-50.0, 340.0, 163.0)


class ScriptedFault(_Model):
    """A fault applied when the manager reaches an iteration (reproducible runs).

    `parse` reads the command line's short form, CAMERA:FAULT[@ITERATION].
    """

    camera: str
    fault: FaultKind
    at_iteration: int = Field(0, ge=0, description="applied after this many corrections")
    params: dict[str, float] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _registered(self) -> ScriptedFault:
        """Parameters as the fault registry names and bounds them (the same check as `inject`)."""
        try:
            fault_params(self.fault, self.params)
        except FaultError as e:
            raise ValueError(e.reason) from None
        return self

    @classmethod
    def parse(cls, text: str) -> ScriptedFault:
        where, _, when = text.partition("@")
        camera, _, fault = where.partition(":")
        try:
            return cls(camera=camera, fault=fault, at_iteration=int(when or 0))
        except (ValueError, ValidationError) as e:
            raise ConfigError(
                f"fault {text!r}: want CAMERA:FAULT[@ITERATION], FAULT one of "
                f"{', '.join(k.value for k in FaultKind)}"
            ) from e


class ContractSpec(_Model):
    """Contract Net parameters of the manager."""

    max_contractors: int = Field(3, ge=2)
    audition: bool = Field(
        True, description="contract the spares too for the test moves, then keep the "
        "max_contractors views whose fusion places the goal best and release the others to "
        "spares (netfusion.fusion.best_views); False: the first max_contractors awarded serve"
    )
    bid_timeout_ms: int = Field(300, ge=10)
    award_timeout_ms: int = Field(300, ge=10)
    measure_timeout_ms: int = Field(
        500, ge=10, description="a unit's deadline for a measurement; two missed in a row cancel "
        "its contract, so a frozen unit is noticed within about 1 s (the lease takes 2 s)"
    )
    move_timeout_ms: int = Field(5000, ge=10)
    min_move_interval_ms: float = Field(10.0, ge=0, description="the manager's pace limit")
    retender_interval_ms: int = Field(500, ge=10)
    max_measure_failures: int = Field(2, ge=1)
    staffing_timeout_s: float = Field(10.0, gt=0, description="how long to wait for two contractors")
    task_deadline_s: float = Field(120.0, gt=0)


class MeasurementSpec(_Model):
    """How many frames a sensor unit averages per measurement."""

    frames: int = Field(1, ge=1, le=100)
    test_move_frames: int = Field(1, ge=1, le=100, description="more frames make test moves exact")


class HsvRange(_Model):
    """A box in OpenCV HSV (hue 0-179 wrapping through red when hue_lo > hue_hi)."""

    hue_lo: int = Field(ge=0, le=179)
    hue_hi: int = Field(ge=0, le=179)
    sat_lo: int = Field(ge=0, le=255)
    val_lo: int = Field(ge=0, le=255)


class MarkerSpec(_Model):
    """Fiducial markers (AprilTag or ArUco, an OpenCV dictionary name such as apriltag_36h11 or
    4x4_50): one on a flag carried by the tool, one on a plate beside the target. Sizes are the
    black square's side; offsets are of the marker centres, the tool's from the peg tip (fixed in
    the robot frame, the peg pointing down), the target's from the hole centre (turned with the
    cube)."""

    dictionary: str = Field("apriltag_36h11", pattern=r"^[a-z0-9_]{3,32}$")
    tool_id: int = Field(0, ge=0)
    target_id: int = Field(1, ge=0)
    tool_size_mm: float = Field(50.0, gt=0)
    target_size_mm: float = Field(60.0, gt=0)
    tool_offset_mm: Vec3 = (70.0, 0.0, 62.5)
    target_offset_mm: Vec3 = (70.0, 0.0, 0.0)

    @model_validator(mode="after")
    def _distinct(self) -> MarkerSpec:
        if self.tool_id == self.target_id:
            raise ValueError("tool_id and target_id must differ")
        return self


class TrackingSpec(_Model):
    """How sensor units find things in images: the target by its colour (or its marker), the
    tool by its motion (or its marker)."""

    tool: Literal["motion", "marker"] = "motion"
    target: Literal["colour", "marker"] = "colour"
    target_colour: HsvRange = HsvRange(hue_lo=18, hue_hi=38, sat_lo=100, val_lo=150)
    window_px: int = Field(96, ge=8, le=1024, description="search window around the prediction")
    min_noise_px: float = Field(0.3, ge=0, description="floor of the noise a unit reports")


SURVEY_MM: tuple[Vec3, ...] = (
    *((x, y, z) for z in (0.0, 100.0) for x in (-50.0, 50.0) for y in (-50.0, 50.0)),
    (0.0, 0.0, 50.0),
)
"""The survey's tool positions about its start: a 100 mm cube's corners above the start and its
centre (a pinhole fit takes eight or more spread in 3D; the wider, the better its epipolar
lines: a 60 mm cube left them 4-5 px off the rendered views' target)."""


class TargetHint(_Model):
    """The target named in one view only (the paper's future work): a pixel of camera `camera`
    (a square template of `half_px` around it) or a box (its pixels the template, its centre the
    target). The other views' units are not told where: the manager makes the survey's known
    moves, fits each view's pinhole projection to the tool's images, and they find the target
    along the named pixel's epipolar line. Neither pixel nor box: each task names it (an
    experiment names each run's true projection, as a user clicking it would)."""

    camera: str = Field(pattern=r"^[A-Za-z0-9_.-]{1,64}$")
    pixel: tuple[float, float] | None = None
    box: tuple[int, int, int, int] | None = None
    half_px: int = Field(20, ge=2, le=128, description="half the side of a pixel's template")
    survey_mm: tuple[Vec3, ...] = Field(
        SURVEY_MM, min_length=8, description="tool positions about the start the survey visits")
    search_lo_mm: Vec3 = Field(
        (-400.0, -400.0, -450.0), description="the searched volume's low corner, from the tool "
        "point's start (the fits' frame)")
    search_hi_mm: Vec3 = (400.0, 400.0, 150.0)

    @model_validator(mode="after")
    def _one_form(self) -> TargetHint:
        if self.pixel is not None and self.box is not None:
            raise ValueError("name the target by a pixel or by a box, not both")
        if self.box is not None:
            x0, y0, x1, y1 = self.box
            if not 5 <= x1 - x0 <= 512 or not 5 <= y1 - y0 <= 512:
                raise ValueError(f"a target box takes 5 to 512 px a side, got {self.box}")
        if any(a >= b for a, b in zip(self.search_lo_mm, self.search_hi_mm, strict=True)):
            raise ValueError("search_lo_mm must be below search_hi_mm on every axis")
        return self

    @classmethod
    def parse(cls, text: str) -> TargetHint:
        """The command line's form: CAMERA:U,V (a pixel), CAMERA:X0,Y0,X1,Y1 (a box, x1 and y1
        exclusive) or CAMERA alone (each task names it); ValueError saying what is wrong."""
        camera, _, numbers = text.partition(":")
        try:
            values = [float(v) for v in numbers.split(",")] if numbers else []
        except ValueError:
            raise ValueError(f"{text!r}: give CAMERA:U,V or CAMERA:X0,Y0,X1,Y1") from None
        if len(values) not in (0, 2, 4):
            raise ValueError(f"{text!r}: give CAMERA:U,V or CAMERA:X0,Y0,X1,Y1")
        try:
            if len(values) == 4:
                return cls(camera=camera, box=tuple(round(v) for v in values))
            return cls(camera=camera, pixel=tuple(values) if values else None)
        except ValidationError as e:
            raise ValueError(f"{text!r}: {e.errors(include_url=False)[0]['msg']}") from None

    def named(self) -> bool:
        """Whether the hint says where (else each task must)."""
        return self.pixel is not None or self.box is not None


class RenderSpec(_Model):
    """The rendered world (backend pybullet): renderer, frame encoding, scene randomisation."""

    renderer: Literal["auto", "egl", "tiny"] = "auto"
    encoding: Literal["png", "jpeg"] = "jpeg"
    jpeg_quality: int = Field(90, ge=10, le=100)
    idle_rate_hz: float = Field(2.0, gt=0, le=60, description="frames while the robot stands")
    randomise: bool = Field(False, description="jitter start and target from the seed")
    target_jitter_mm: float = Field(20.0, ge=0)
    target_yaw_deg: float = 0.0
    start_jitter_mm: float = Field(30.0, ge=0)
    hover_mm: float = Field(25.0, ge=0, description="peg tip above the hole: the evaluated goal")


class Scenario(_Model):
    name: str = "default"
    backend: Literal["kinematic", "pybullet"] = "kinematic"
    seed: int = 0
    cameras: tuple[CameraSpec, ...] = ()
    random_views: RandomViews | None = Field(
        None, description="draw these views per run instead of giving cameras (sim.rigs)"
    )
    robot: RobotSpec = RobotSpec()
    target: TargetSpec = TargetSpec()
    servo: ServoConfig = ServoConfig()
    fusion: Literal["central", "decentralised"] = Field(
        "central", description="where each view's share of the update is computed: 'central', by "
        "the manager; 'decentralised', by each sensor unit from its own view model, the manager "
        "summing the shares (netfusion.view_model)"
    )
    contracts: ContractSpec = ContractSpec()
    measurement: MeasurementSpec = MeasurementSpec()
    faults: tuple[ScriptedFault, ...] = ()
    tracking: TrackingSpec = TrackingSpec()
    render: RenderSpec = RenderSpec()
    markers: MarkerSpec | None = Field(None, description="fiducials drawn in the rendered world")
    insert_peg: bool = Field(False, description="finish with a force-guarded insertion")
    insert_depth_mm: float = Field(80.0, gt=0)
    insert_force_n: float = Field(20.0, gt=0)
    insert_search: SpiralSearch = Field(
        default_factory=SpiralSearch,
        description="the spiral search of an insertion blocked on the top around the hole",
    )
    reveal_move_mm: float = Field(30.0, gt=0, description="up-and-back move that shows the tool")
    target_hint: TargetHint | None = Field(
        None, description="the target named in one view only; the other units find it")

    def frames_for(self, phase: str) -> int:
        """Frames to average in a servo phase: the test moves may ask for more."""
        m = self.measurement
        return m.test_move_frames if phase == "test" else m.frames

    @model_validator(mode="after")
    def _consistent(self) -> Scenario:
        if self.cameras and self.random_views is not None:
            raise ValueError("give cameras or random_views, not both")
        ids = [c.id for c in self.cameras] or (self.random_views.ids() if self.random_views else [])
        if len(ids) != len(set(ids)):
            raise ValueError(f"camera ids must be unique, got {ids}")
        unknown = {f.camera for f in self.faults} - set(ids)
        if unknown:
            raise ValueError(f"faults name unknown cameras: {sorted(unknown)}")
        level = FaultLevel.IMAGE if self.backend == "pybullet" else FaultLevel.FEATURES
        wrong = sorted({f.fault.value for f in self.faults if level not in FAULTS[f.fault].levels})
        if wrong:
            raise ValueError(f"faults {wrong} do not apply at a {self.backend} camera ({level} level)")
        refused = refusals(self)
        if refused:
            text = "\n  ".join(f"{where}: {why}" for where, why in refused)
            raise PydanticCustomError("scenario_refused", "{text}", {"text": text})
        return self


def _outside(hint: TargetHint, width: int, height: int) -> str:
    """Why a hint's pixel or box is not within a width x height image ('' if it is)."""
    if hint.pixel is not None and not (0 <= hint.pixel[0] <= width - 1 and 0 <= hint.pixel[1] <= height - 1):
        return f"pixel {hint.pixel[0]:g},{hint.pixel[1]:g} is outside it"
    if hint.box is not None:
        x0, y0, x1, y1 = hint.box
        if x0 < 0 or y0 < 0 or x1 > width or y1 > height:
            return f"box {x0},{y0},{x1},{y1} is not within it"
    return ""

def refusals(s: Scenario) -> list[tuple[str, str]]:
    """What a process of the cell would refuse at start-up, or what makes the task impossible
    from its first move: (field, why) pairs, none for a scenario that can run."""
    out: list[tuple[str, str]] = []
    for i, c in enumerate(s.cameras):
        fault = view_fault(c.eye_mm, c.look_at_mm, c.up)
        if fault is not None:
            field, why = fault
            out.append((f"cameras.{i}.{field}", f"camera {c.id}: {why} "
                        f"(eye_mm {list(c.eye_mm)}, look_at_mm {list(c.look_at_mm)}, up {list(c.up)})"))
    if s.target_hint is not None:
        ids = [c.id for c in s.cameras] or (s.random_views.ids() if s.random_views else [])
        if s.target_hint.camera not in ids:
            out.append(("target_hint.camera", f"no camera {s.target_hint.camera!r} to name the "
                        f"target in (cameras: {', '.join(ids)})"))
        named = next((c for c in s.cameras if c.id == s.target_hint.camera), None)
        if named is not None and (why := _outside(s.target_hint, named.width, named.height)):
            out.append(("target_hint", f"camera {named.id} is {named.width}x{named.height} px: {why}"))
        if s.backend != "pybullet":
            out.append(("target_hint", "a target named in one view is found by its template: "
                        "it needs a rendered (pybullet) world"))
    seeing = [c.id for c in s.cameras if c.sees_target]
    if s.random_views is not None:  # every drawn view sees the target (sim.rigs checks it)
        seeing = s.random_views.ids()
    if s.fusion == "decentralised" and s.servo.estimator.kind != "netfusion":
        out.append(("fusion", f"decentralised fusion needs the netfusion estimator (per-view "
                    f"shares of the update), got {s.servo.estimator.kind!r}"))
    need = max(2, s.servo.min_cameras)
    if len(seeing) < need:
        out.append(("cameras", f"the fusion needs at least {need} cameras that see the target, "
                    f"got {len(seeing)} ({', '.join(seeing) or 'none'} of {len(s.cameras)})"))
    if s.contracts.max_contractors < s.servo.min_cameras:
        out.append(("contracts.max_contractors",
                    f"{s.contracts.max_contractors} is below servo.min_cameras "
                    f"({s.servo.min_cameras}): the manager would never hold enough views"))
    try:
        test_move_matrix(np.asarray(s.servo.test_moves_mm, dtype=float).T)
    except ConfigError as e:
        out.append(("servo.test_moves_mm", str(e)))
    out += _robot_refusals(s)
    out += _marker_refusals(s)
    return out


def _marker_refusals(s: Scenario) -> list[tuple[str, str]]:
    """A marker tracker needs markers in a rendered world; with both markers tracked, the goal
    offset is theirs: the tool marker at the hover goal less the target marker."""
    uses = [f"tracking.{k}" for k, v in (("tool", s.tracking.tool), ("target", s.tracking.target))
            if v == "marker"]
    if not uses:
        return []
    if s.markers is None or s.backend != "pybullet":
        return [(uses[0], "a marker tracker needs markers (the field `markers`) in the pybullet world")]
    if len(uses) < 2:
        return []
    from sim.fiducials import aruco_dictionary  # OpenCV, only for a scenario with markers

    try:
        dictionary = aruco_dictionary(s.markers.dictionary)
    except ValueError as e:
        return [("markers.dictionary", str(e))]
    big = [k for k in ("tool_id", "target_id") if getattr(s.markers, k) >= len(dictionary.bytesList)]
    if big:
        return [(f"markers.{big[0]}", f"the dictionary {s.markers.dictionary} has ids "
                 f"0..{len(dictionary.bytesList) - 1}")]
    m, yaw = s.markers, np.radians(s.render.target_yaw_deg)
    turn = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0, 0, 1]])
    goal = (np.array([0.0, 0.0, s.render.hover_mm]) + np.asarray(m.tool_offset_mm)
            - turn @ np.asarray(m.target_offset_mm))
    if np.abs(goal - np.asarray(s.servo.goal_offset_mm)).max() > 0.01:
        return [("servo.goal_offset_mm", f"with both markers tracked the goal offset is "
                 f"{_mm(goal)} mm (hover height plus tool marker offset less target marker offset), "
                 f"got {list(s.servo.goal_offset_mm)}")]
    return []


def _robot_refusals(s: Scenario) -> list[tuple[str, str]]:
    """The start and the goal (jittered where the scenario randomises them) must lie inside the
    workspace, and for the PyBullet arm within its reach."""
    r, render = s.robot, s.render
    lo, hi = np.asarray(r.workspace_min_mm), np.asarray(r.workspace_max_mm)
    rendered = s.backend == "pybullet"
    jitter = rendered and render.randomise
    start = np.asarray(r.start_mm, dtype=float)
    start_j = np.full(3, render.start_jitter_mm if jitter else 0.0)
    target = np.asarray(s.target.position_mm, dtype=float)
    # The sim's goal: the kinematic world's target plus the servo's offset; the rendered world's
    # hole plus the hover height (its cube moves in x and y only).
    goal = target + (np.array([0.0, 0.0, render.hover_mm]) if rendered
                     else np.asarray(s.servo.goal_offset_mm, dtype=float))
    goal_j = np.array([render.target_jitter_mm] * 2 + [0.0]) if jitter else np.zeros(3)
    out: list[tuple[str, str]] = []
    boxes = [("robot.start_mm", "the start", start, start_j),
             ("target.position_mm", "the goal", goal, goal_j)]
    for field, what, centre, j in boxes:
        a, b = centre - j, centre + j
        if np.any(a < lo) or np.any(b > hi):
            span = f"{_mm(centre)} mm" if not j.any() else f"{_mm(a)}..{_mm(b)} mm (jittered)"
            out.append((field, f"{what} {span} lies outside the workspace {_mm(lo)}..{_mm(hi)} mm"))
        elif rendered:
            from sim.arm import arm_model  # numpy only: the arm of the PyBullet world

            why = arm_model(r.arm).reach_refusal(tuple(a), tuple(b))
            if why:
                out.append((field, f"{what} {_mm(centre)} mm: {why}"))
    if rendered and s.insert_peg and goal[2] - goal_j[2] - s.insert_depth_mm < lo[2]:
        out.append(("insert_depth_mm", f"inserting {s.insert_depth_mm:g} mm from the goal's height "
                    f"{goal[2]:g} mm leaves the workspace (its floor is {lo[2]:g} mm)"))
    return out


def _mm(v: np.ndarray) -> list[float]:
    return [round(float(x), 1) for x in v]


def _format(error: ValidationError, source: str) -> str:
    lines = [f"{source}: invalid scenario"]
    for e in error.errors():
        if e["type"] == "scenario_refused":  # its lines name their fields
            lines.append(f"  {e['msg']}")
            continue
        where = ".".join(str(p) for p in e["loc"]) or "(top level)"
        lines.append(f"  {where}: {e['msg']}")
    return "\n".join(lines)


def parse_scenario(data: object, source: str = "<scenario>") -> Scenario:
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: a scenario must be a mapping of fields")
    try:
        return Scenario.model_validate(data)
    except ValidationError as e:
        raise ConfigError(_format(e, source)) from None


def load_scenario(path: str | Path | None = None) -> Scenario:
    """Load a scenario file (.yaml, .yml or .toml), or the shipped default when `path` is None."""
    if path is None:
        return shipped_scenario("default")
    p = Path(path)
    if not p.is_file():
        names = ", ".join(shipped_names())
        if (resources.files("sim.scenarios") / f"{p.name}.yaml").is_file():
            return shipped_scenario(p.name)
        raise ConfigError(f"{p}: no such scenario file (shipped scenarios: {names})")
    text = p.read_text(encoding="utf-8")
    try:
        data = tomllib.loads(text) if p.suffix == ".toml" else yaml.safe_load(text)
    except (yaml.YAMLError, tomllib.TOMLDecodeError) as e:
        raise ConfigError(f"{p}: cannot parse: {e}") from None
    return parse_scenario(data, str(p))


def shipped_names() -> list[str]:
    return sorted(
        f.name.removesuffix(".yaml")
        for f in resources.files("sim.scenarios").iterdir()
        if f.name.endswith(".yaml")
    )


def shipped_scenario(name: str) -> Scenario:
    f = resources.files("sim.scenarios") / f"{name}.yaml"
    if not f.is_file():
        raise ConfigError(f"no shipped scenario {name!r} (have: {', '.join(shipped_names())})")
    return parse_scenario(yaml.safe_load(f.read_text(encoding="utf-8")), f"scenario {name!r}")
