"""The rendered cell's iteration rate with its frames over Zenoh beside the real-camera path
(the sim's views served as HTTP MJPEG streams, opened by the units with OpenCV), measured in
the same run, on an idle machine and with a one-core CPU hog beside the cell.

    python bench/bench_sources.py [--runs N]

An iteration is the interval between two consecutive fusion steps of the manager, read from the
cell's recording (as in bench_pybullet_cell). The two paths alternate, so that a load that
drifts over the run weighs on both.
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_pybullet_cell import step_intervals_ms

from agents.cell.launcher import free_tcp_port
from agents.cell.runner import CellOutcome, run_cell
from agents.sources.ip_cameras import served_over_http
from sim.scenario import load_scenario


@contextmanager
def cpu_hog(on: bool):
    """A process that keeps one core busy while the block runs (ended by its pid)."""
    if not on:
        yield
        return
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        yield
    finally:
        os.kill(hog.pid, signal.SIGKILL)
        hog.wait()


def one_cell(path: str, run_dir: Path) -> tuple[CellOutcome, list[float]]:
    scenario, sim_args = load_scenario("pybullet"), []
    if path == "http":
        port = free_tcp_port()
        scenario, sim_args = served_over_http(scenario, port), ["--http-cameras", str(port)]
    # A port and key root of its own: a stray agent of another cell on this machine (one that
    # found the default port) must not join this one.
    out = run_cell(scenario, run_dir, port=free_tcp_port(), root=f"bench{os.getpid()}",
                   sim_args=sim_args)
    return out, step_intervals_ms(Path(out.recording)) if out.recording else []


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=1, help="cells per path and load")
    args = parser.parse_args()
    print(f"load average at start: {os.getloadavg()[0]:.1f}")
    with tempfile.TemporaryDirectory() as tmp:
        for hog in (False, True):
            got: dict[str, list[float]] = {"zenoh": [], "http": []}
            inserted = dict.fromkeys(got, 0)
            with cpu_hog(hog):
                for i in range(args.runs):
                    for path in got:
                        out, steps = one_cell(path, Path(tmp) / f"{path}-{hog}-{i}")
                        got[path] += steps
                        inserted[path] += bool(out.success and out.peg_inserted)
            label = "one-core CPU hog" if hog else "idle"
            for path, steps in got.items():
                med = statistics.median(steps) if steps else float("nan")
                print(f"{label:16s} {path:5s}: {inserted[path]}/{args.runs} inserted, "
                      f"{len(steps)} intervals, median {med:6.1f} ms -> {1000 / med:5.2f} iterations/s")
            z, h = (statistics.median(got[p]) if got[p] else float("nan") for p in ("zenoh", "http"))
            print(f"{label:16s} http / zenoh: {h / z:4.2f}")


if __name__ == "__main__":
    main()
