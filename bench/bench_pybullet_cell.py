"""Per-iteration wall time of the rendered cell (3 cameras, 640x480: render, encode, publish,
track, fuse, move) beside the bare render of the same three views, measured in the same run.

    python bench/bench_pybullet_cell.py [--runs N]

An iteration is the interval between two consecutive fusion steps of the manager, read from the
cell's recording (the manager publishes every step). The floor is rendering the three views once
in this process with the same scenario and renderer.
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import tempfile
import time
from pathlib import Path

from agents.cell.runner import run_cell
from protocol import FusionStep, ProtocolError
from protocol.codec import decode
from recordings import read_records
from sim.scenario import load_scenario


def step_intervals_ms(recording: Path) -> list[float]:
    times = []
    for rec in read_records(recording):
        if rec.topic.endswith("/fusion"):
            try:
                decode(rec.payload, FusionStep)
            except ProtocolError:
                continue
            times.append(rec.log_time_ns)
    return [(b - a) / 1e6 for a, b in itertools.pairwise(times)]


def bare_render_ms(frames: int = 10) -> tuple[float, str]:
    from sim.pybullet_backend import PybulletBackend

    scenario = load_scenario("pybullet")
    backend = PybulletBackend(scenario)
    try:
        cams = list(backend.cameras)
        for cam in cams:  # the first frames pay for buffer set-up
            backend.renderer.render_bare(cam)
        t0 = time.perf_counter()
        for _ in range(frames):
            for cam in cams:
                backend.renderer.render_bare(cam)
        return (time.perf_counter() - t0) / frames * 1e3, backend.world.render_backend
    finally:
        backend.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=2)
    args = parser.parse_args()
    intervals: list[float] = []
    outcomes = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.runs):
            out = run_cell(load_scenario("pybullet"), Path(tmp) / f"run{i}")
            outcomes.append(out)
            if out.recording:
                intervals += step_intervals_ms(Path(out.recording))
    floor, renderer = bare_render_ms()
    median = statistics.median(intervals) if intervals else float("nan")
    ok = sum(o.success for o in outcomes)
    print(f"runs: {args.runs}, succeeded {ok}, fusion steps {len(intervals) + args.runs}")
    print(f"iteration (median): {median:8.1f} ms  -> {1000 / median:5.2f} iterations/s")
    print(f"bare render of 3 views ({renderer}): {floor:8.1f} ms")
    print(f"ratio iteration / bare render: {median / floor:5.2f}")


if __name__ == "__main__":
    main()
