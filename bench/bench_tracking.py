"""Per-frame cost of the trackers at 640x480 against a bare colour conversion of the frame.

Run from the repository root: PYTHONPATH=. python bench/bench_tracking.py [--repeats N]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import cv2
import numpy as np

from agents.vision.motion_detect import detect_moving_object
from agents.vision.tracking import (
    BallTracker,
    ColourSpec,
    FrozenInputDetector,
    TemplateTracker,
)

TOOL_BGR = (20, 120, 240)
TARGET_BGR = (230, 90, 20)


def scene(tool_centre: tuple[int, int], seed: int = 0) -> np.ndarray:
    """A 640x480 frame: random grey boxes, a blue target and an orange tool, with noise."""
    rng = np.random.default_rng(seed)
    frame = np.full((480, 640, 3), 100, np.uint8)
    for _ in range(60):
        x, y = int(rng.integers(0, 600)), int(rng.integers(0, 450))
        grey = int(rng.integers(30, 220))
        cv2.rectangle(frame, (x, y), (x + 40, y + 30), (grey, grey, grey), -1)
    cv2.circle(frame, (150, 330), 14, TARGET_BGR, -1, cv2.LINE_AA)
    cv2.circle(frame, tool_centre, 12, TOOL_BGR, -1, cv2.LINE_AA)
    noise = np.random.default_rng(seed + 1).normal(0, 4, frame.shape)
    return np.clip(frame + noise, 0, 255).astype(np.uint8)


def median_ms(call: Callable[[], object], repeats: int) -> float:
    call()  # warm caches and lazy allocations
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return 1000.0 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=500)
    args = parser.parse_args()

    before, after = scene((400, 220)), scene((436, 208), seed=2)
    learnt = detect_moving_object(before, after, exclude=ColourSpec.from_bgr(TARGET_BGR))
    ball = BallTracker(learnt.spec)
    template = TemplateTracker(learnt.template)
    near = learnt.position_px
    frozen = FrozenInputDetector()
    empty = scene((-100, -100), seed=3)

    rows = [
        ("cv2.cvtColor BGR2HSV, full frame (floor)",
         lambda: cv2.cvtColor(after, cv2.COLOR_BGR2HSV)),
        ("BallTracker, 96 px window", lambda: ball.update(after, near)),
        ("BallTracker, full frame (no prediction)", lambda: ball.update(after)),
        ("BallTracker, object gone (grows to full frame)", lambda: ball.update(empty, near)),
        ("TemplateTracker, 96 px window", lambda: template.update(after, near)),
        ("TemplateTracker, full frame (no prediction)", lambda: template.update(after)),
        ("FrozenInputDetector.update", lambda: frozen.update(after)),
        ("detect_moving_object", lambda: detect_moving_object(before, after)),
    ]
    print(f"640x480, median of {args.repeats} runs")
    for name, call in rows:
        repeats = args.repeats if "full frame" not in name else max(10, args.repeats // 10)
        print(f"{name:<50} {median_ms(call, repeats):8.3f} ms")


if __name__ == "__main__":
    main()
