"""What a live viewer costs the rendered cell: its iteration time with no viewer, with one viewer
subscribed to every channel, and with that viewer stuck (subscribed, not reading), in one cell.

    python bench/bench_live.py [--rounds N] [--scenario pybullet] [--hog]

One cell runs 3 x N tasks in turn (the experiment's shared cell: the robot is reset for each);
the viewer's mode changes at each task's end: none, all, stuck, none, all, stuck, ... An
iteration is the interval between two consecutive fusion steps of a task, read from the cell's
recording. `--hog` runs `python -c 'while True: pass'` beside it (one core of a 2-core machine
busy), ended at the end. The view's counters (encoded, dropped, outbox full) come from its log.
"""

from __future__ import annotations

import argparse
import ast
import itertools
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the test client lives in tests/

from proc_cpu import cpu_s

from agents.cell.launcher import free_tcp_port, spawn, terminate, wait_listening
from agents.cell.runner import run_tasks
from agents.manager_agent import TaskSetUp
from protocol import FusionStep, ProtocolError
from protocol.codec import decode
from recordings import read_records
from sim.scenario import load_scenario
from tests.agents.live.foxglove_client import FoxgloveClient

MODES = ("none", "all", "stuck")


def intervals_by_task(recording: Path) -> dict[str, list[float]]:
    """Per task: the intervals between its consecutive fusion steps (ms)."""
    times: dict[str, list[int]] = defaultdict(list)
    for rec in read_records(recording):
        if rec.topic.endswith("/fusion"):
            try:
                step = decode(rec.payload, FusionStep)
            except ProtocolError:
                continue
            times[step.task_id].append(rec.log_time_ns)
    return {task: [(b - a) / 1e6 for a, b in itertools.pairwise(t)] for task, t in times.items()}


class Viewer:
    """The one viewer, switched between modes at task ends; the view process's CPU per mode."""

    def __init__(self, view_pid: int) -> None:
        self.client: FoxgloveClient | None = None
        self.mode = "none"
        self.view_pid = view_pid
        self.cpu: dict[str, float] = defaultdict(float)
        self._cpu_at = 0.0

    def connected(self, client: FoxgloveClient) -> None:
        """The CPU accounts start here: the view's start-up is no mode's."""
        self._cpu_at = cpu_s(self.view_pid)
        self.client = client

    def switch(self, mode: str) -> None:
        c = self.client
        if c is None:
            return
        now = cpu_s(self.view_pid)
        self.cpu[self.mode] += now - self._cpu_at
        self._cpu_at = now
        if mode == "all":
            c.reading.set()
            c.subscribe(sorted(c.channels))
        elif mode == "stuck":
            c.reading.clear()  # subscribed still: the server's buffer for it fills
        else:
            c.unsubscribe_all()
            c.reading.set()  # what piled up is read and thrown away
        self.mode = mode


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--backlog", type=int, default=256, help="the view's per-client buffer (messages)")
    parser.add_argument("--scenario", default="pybullet")
    parser.add_argument("--hog", action="store_true", help="a busy-looping process beside the cell")
    args = parser.parse_args()
    scenario = load_scenario(args.scenario)
    tasks = [TaskSetUp(task_id=f"t{i:02d}") for i in range(3 * args.rounds)]
    modes = [MODES[i % 3] for i in range(len(tasks))]
    router_port, live_port, root = free_tcp_port(), free_tcp_port(), f"bench-{os.getpid()}"
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if args.hog else None
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / "run"
        view = spawn(["view", "--connect", f"tcp/127.0.0.1:{router_port}", "--root", root,
                      "--port", str(live_port), "--scenario", args.scenario, "--wait", "inf",
                      "--backlog", str(args.backlog)],
                     log_path=Path(tmp) / "view.log")
        viewer = Viewer(view.pid)
        try:
            def on_task(i: int, outcome, truth) -> None:
                if i + 1 < len(tasks):
                    viewer.switch(modes[i + 1])

            result: list = []
            cell = threading.Thread(target=lambda: result.append(run_tasks(
                scenario, run_dir, tasks, port=router_port, root=root, on_task=on_task)))
            t0 = time.monotonic()
            cell.start()
            wait_listening("127.0.0.1", live_port, 60.0, view)
            with FoxgloveClient(f"ws://127.0.0.1:{live_port}", keep=False) as client:
                client.wait_for(lambda: len(client.channels) >= 12, 30.0)
                viewer.connected(client)
                cell.join()
                viewer.switch("none")  # closes the last CPU account; read what is left, then count
                settled = -1
                while settled != sum(client.counts.values()):
                    settled = sum(client.counts.values())
                    time.sleep(1.0)
            wall = time.monotonic() - t0
            per_task = intervals_by_task(run_dir / "recording.mcap")
        finally:
            if hog is not None:
                os.kill(hog.pid, signal.SIGKILL)
                hog.wait()
            terminate(view, 10.0)
        stats_line = next((ln for ln in (Path(tmp) / "view.log").read_text().splitlines()
                           if ln.startswith("netfusion view: stopped; ")), "")
    stats = ast.literal_eval(stats_line.removeprefix("netfusion view: stopped; ")) if stats_line else {}
    outcomes = result[0] if result else []
    by_mode: dict[str, list[float]] = defaultdict(list)
    for task, mode in zip(tasks, modes, strict=True):
        # The first interval holds the reset and the switch itself: left out.
        by_mode[mode] += per_task.get(task.task_id, [])[1:]
    print(f"{args.scenario}: {len(tasks)} tasks in one cell, {wall:.1f} s; "
          f"{sum(o.success for o in outcomes)} succeeded; hog: {'yes' if hog else 'no'}")
    base = statistics.median(by_mode["none"]) if by_mode["none"] else float("nan")
    for mode in MODES:
        xs = by_mode[mode]
        if not xs:
            print(f"  {mode:5s}: no iterations")
            continue
        med = statistics.median(xs)
        print(f"  viewer {mode:5s}: {len(xs):3d} iterations, median {med:7.1f} ms, "
              f"mean {statistics.fmean(xs):7.1f} ms ({(med / base - 1) * 100:+.1f} % against none); "
              f"the view's CPU {viewer.cpu[mode] * 1000 / max(len(xs), 1):.1f} ms per iteration")
    sent = sum(stats.get("encoded", {}).values())
    got = sum(viewer.client.counts.values()) if viewer.client else 0
    print(f"  view: sent {sent} messages to the one viewer, which received {got} (lost in its buffer: "
          f"{sent - got}); outbox full reported {stats.get('outbox_full')} times; replaced before "
          f"encoding {stats.get('dropped', {})}; skipped unwatched "
          f"{sum(stats.get('skipped_unwatched', {}).values())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
