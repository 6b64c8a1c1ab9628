"""Protocol state as Foxglove messages: image annotations, frame transforms, the 3D scene.

Pure builders: numbers in, `foxglove.messages` out (no server, no session). The robot frame is
Foxglove's `world`, in metres (the protocol speaks millimetres).
"""

from __future__ import annotations

import numpy as np
from foxglove.messages import (
    CircleAnnotation,
    Color,
    CubePrimitive,
    FrameTransform,
    FrameTransforms,
    ImageAnnotations,
    Point2,
    PointsAnnotation,
    PointsAnnotationType,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextAnnotation,
    Timestamp,
    Vector3,
)

from protocol import Inform, Truth

WORLD = "world"
SIGMAS = 3.0
"""The drawn uncertainty ellipsoid holds the estimate's 3-sigma region along each axis."""
TOOL_RGBA = (0.9, 0.15, 0.15, 1.0)
TARGET_RGBA = (0.9, 0.8, 0.15, 1.0)
GOAL_RGBA = (0.2, 0.8, 0.3, 1.0)
ESTIMATE_RGBA = (0.2, 0.45, 0.95, 0.35)
WINDOW_RGBA = (0.6, 0.6, 0.6, 1.0)


def stamp(ns: int) -> Timestamp:
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _colour(rgba: tuple[float, float, float, float]) -> Color:
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _circle(ts: Timestamp, px: tuple[float, float], rgba, diameter: float = 14.0) -> CircleAnnotation:
    return CircleAnnotation(timestamp=ts, position=Point2(x=px[0], y=px[1]), diameter=diameter,
                            thickness=2.0, outline_color=_colour(rgba), fill_color=_colour((*rgba[:3], 0.0)))


def _label(ts: Timestamp, px: tuple[float, float], text: str) -> TextAnnotation:
    return TextAnnotation(timestamp=ts, position=Point2(x=px[0] + 9, y=px[1] - 9), text=text,
                          font_size=12.0, text_color=_colour((1, 1, 1, 1)),
                          background_color=_colour((0, 0, 0, 0.5)))


def annotations(inform: Inform, *, goal_px: tuple[float, float] | None = None,
                window_px: int | None = None) -> ImageAnnotations:
    """The unit's measurement of one frame, stamped with that frame's capture time (Foxglove
    pairs an image and its annotations by timestamp): tool, target, their residual (the view's
    share of the fusion equation), the goal's image, the search window, the unit's quality."""
    ts = stamp(inform.capture_ns)
    tool = inform.tool_px
    circles = [_circle(ts, tool, TOOL_RGBA)]
    texts = [_label(ts, tool, "tool")]
    points: list[PointsAnnotation] = []
    if inform.target_px is not None:
        target = inform.target_px
        circles.append(_circle(ts, target, TARGET_RGBA))
        texts.append(_label(ts, target, "target"))
        points.append(PointsAnnotation(
            timestamp=ts, type=PointsAnnotationType.LineList, thickness=1.5,
            points=[Point2(x=tool[0], y=tool[1]), Point2(x=target[0], y=target[1])],
            outline_color=_colour(TARGET_RGBA)))
    if goal_px is not None:
        circles.append(_circle(ts, goal_px, GOAL_RGBA, diameter=10.0))
        texts.append(_label(ts, goal_px, "goal"))
    if window_px is not None:
        h = window_px / 2
        corners = [(tool[0] - h, tool[1] - h), (tool[0] + h, tool[1] - h),
                   (tool[0] + h, tool[1] + h), (tool[0] - h, tool[1] + h)]
        points.append(PointsAnnotation(
            timestamp=ts, type=PointsAnnotationType.LineLoop, thickness=1.0,
            points=[Point2(x=x, y=y) for x, y in corners], outline_color=_colour(WINDOW_RGBA)))
    noise = "?" if inform.noise_px is None else f"{inform.noise_px:.2f} px"
    texts.append(TextAnnotation(
        timestamp=ts, position=Point2(x=8, y=20), font_size=14.0, text_color=_colour((1, 1, 1, 1)),
        background_color=_colour((0, 0, 0, 0.6)),
        text=f"{inform.unit_id} frame {inform.frame_seq}: quality {inform.quality:.2f}, noise {noise}"))
    return ImageAnnotations(circles=circles, points=points, texts=texts)


def _metres(mm) -> Vector3:
    x, y, z = (float(v) / 1000.0 for v in mm)
    return Vector3(x=x, y=y, z=z)


IDENTITY = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)


def transforms(ns: int, points_mm: dict[str, tuple[float, float, float]]) -> FrameTransforms:
    """One child frame of `world` per named point (tool, target, goal, estimate)."""
    ts = stamp(ns)
    return FrameTransforms(transforms=[
        FrameTransform(timestamp=ts, parent_frame_id=WORLD, child_frame_id=name,
                       translation=_metres(p), rotation=IDENTITY)
        for name, p in points_mm.items()])


def quaternion(R: np.ndarray) -> Quaternion:
    """The rotation matrix R (proper, det +1) as a unit quaternion."""
    w = np.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = np.copysign(np.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = np.copysign(np.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = np.copysign(np.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    return Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))


def ellipsoid(cov_mm2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(axis lengths in mm, proper rotation) of the SIGMAS ellipsoid of a 3x3 covariance."""
    values, vectors = np.linalg.eigh(0.5 * (cov_mm2 + cov_mm2.T))
    if np.linalg.det(vectors) < 0:
        vectors[:, 0] = -vectors[:, 0]
    return 2 * SIGMAS * np.sqrt(np.clip(values, 0.0, None)), vectors


def _entity(ts: Timestamp, name: str, **primitives) -> SceneEntity:
    return SceneEntity(timestamp=ts, frame_id=WORLD, id=name, **primitives)


def scene(ns: int, truth: Truth | None, estimate: tuple[np.ndarray, np.ndarray] | None) -> SceneUpdate:
    """Tool, target and goal from the sim's ground truth (for watching only), and the servo's
    estimated goal (odometry plus D xi) with its SIGMAS ellipsoid (D P D^T)."""
    ts = stamp(ns)
    entities = []
    if truth is not None:
        entities += [
            _entity(ts, "tool", spheres=[SpherePrimitive(
                pose=Pose(position=_metres(truth.tcp_mm), orientation=IDENTITY),
                size=Vector3(x=0.02, y=0.02, z=0.02), color=_colour(TOOL_RGBA))]),
            _entity(ts, "target", cubes=[CubePrimitive(
                pose=Pose(position=_metres(truth.target_mm), orientation=IDENTITY),
                size=Vector3(x=0.03, y=0.03, z=0.01), color=_colour(TARGET_RGBA))]),
            _entity(ts, "goal", spheres=[SpherePrimitive(
                pose=Pose(position=_metres(truth.goal_mm), orientation=IDENTITY),
                size=Vector3(x=0.008, y=0.008, z=0.008), color=_colour(GOAL_RGBA))]),
        ]
    if estimate is not None:
        centre, cov = estimate
        axes, R = ellipsoid(cov)
        axes = np.maximum(axes, 0.5)  # a point-like estimate still shows
        entities.append(_entity(ts, "estimated goal", spheres=[SpherePrimitive(
            pose=Pose(position=_metres(centre), orientation=quaternion(R)),
            size=_metres(axes), color=_colour(ESTIMATE_RGBA))]))
    return SceneUpdate(entities=entities)
