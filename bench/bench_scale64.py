"""64 sensor-unit processes on one manager (kinematic backend): Contract Net round time,
iteration time and memory, beside the raw Zenoh get round trip measured in the same run.

Cameras are generated on a ring around the scene. Units start in batches (the machine may have
two cores), each batch waited for by its liveliness tokens before the next one starts.

    python bench/bench_scale64.py [--cameras 64] [--contractors 8] [--batch 8]
        [--fusion central|decentralised] [--tasks 1]

The manager's CPU time per iteration (user + system, from the kernel's accounting, between its
first and last telemetry of the servo phases) says whether its work grows with the units fused:
with `--contractors` equal to `--cameras` every unit is fused. With 64 views a task takes
5-7 iterations, too few for the figure to settle: `--tasks N` runs N tasks in turn on the same
cell (the robot reset to its start before each, as an experiment's shared cell does) and sums
their servo phases.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import statistics
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh
from proc_cpu import cpu_s

from agents.cell.launcher import Cell
from agents.cell.runner import write_scenario
from agents.io.zenoh_session import open_session, wait_connected
from protocol import QueryLog, TaskResult, Telemetry, decode
from sim.scenario import Scenario, load_scenario, parse_scenario

RING_RADIUS_MM = 2000.0
RING_HEIGHT_MM = 700.0


def ring_scenario(cameras: int, max_contractors: int, fusion: str = "central") -> Scenario:
    """The default scenario with `cameras` cameras evenly spaced on a ring around its scene."""
    base = load_scenario(None).model_dump(mode="json")
    centre = np.array([50.0, 300.0, 80.0])
    ring = []
    for i in range(cameras):
        a = 2.0 * math.pi * i / cameras
        eye = centre + np.array([RING_RADIUS_MM * math.cos(a), RING_RADIUS_MM * math.sin(a),
                                 RING_HEIGHT_MM])
        ring.append({"id": f"ring-{i:02d}", "eye_mm": eye.tolist(), "look_at_mm": centre.tolist()})
    base.update(cameras=ring, faults=[], name=f"ring{cameras}", fusion=fusion)
    base["contracts"] = {**base["contracts"], "max_contractors": max_contractors}
    return parse_scenario(base, f"ring of {cameras}")


def rss_mb(pid: int) -> float:
    """Resident memory of a process (MiB), from the kernel's status file."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


class Listener:
    """What the bench hears: presence, the manager's query logs, telemetry and the result."""

    def __init__(self) -> None:
        self.alive: set[str] = set()
        self.query_ms: dict[str, list[float]] = {}
        self.telemetry: list[Telemetry] = []
        self.manager_pid: int | None = None
        self.manager_cpu: list[tuple[float, float]] = []  # its CPU time at each telemetry heard,
        # all threads and the main thread alone
        self.results: list[TaskResult] = []
        self.tasks = 1
        self.done = threading.Event()
        self.lock = threading.Lock()

    def presence(self, sample: zenoh.Sample) -> None:
        with self.lock:
            key = str(sample.key_expr)
            (self.alive.add if sample.kind == zenoh.SampleKind.PUT else self.alive.discard)(key)

    def query_log(self, sample: zenoh.Sample) -> None:
        msg = decode(sample.payload.to_bytes(), QueryLog)
        topic = str(sample.key_expr).rsplit("/", 1)[-1]
        with self.lock:
            self.query_ms.setdefault(topic, []).append(msg.elapsed_ms)

    def manager(self, sample: zenoh.Sample) -> None:
        msg = decode(sample.payload.to_bytes(), (Telemetry, TaskResult))
        with self.lock:
            if isinstance(msg, Telemetry):
                self.telemetry.append(msg)
                self.manager_cpu.append((cpu_s(self.manager_pid),
                                         cpu_s(self.manager_pid, main_only=True)))
            else:
                self.results.append(msg)
                if len(self.results) >= self.tasks:
                    self.done.set()


def wait_for_keys(listener: Listener, keys: set[str], timeout_s: float) -> float:
    t0 = time.monotonic()
    while not keys <= listener.alive:
        if time.monotonic() - t0 > timeout_s:
            raise SystemExit(f"{len(keys - listener.alive)} agents not up after {timeout_s:g} s")
        time.sleep(0.05)
    return time.monotonic() - t0


def raw_get_ms(session: zenoh.Session, key: str, count: int) -> list[float]:
    """Round trips of a payload-less get to one unit's describe queryable, via the router."""
    out = []
    for _ in range(count):
        t0 = time.perf_counter()
        replies = list(session.get(key, timeout=5.0))
        out.append((time.perf_counter() - t0) * 1e3)
        assert replies, f"no reply from {key}"
    return out


def summary(values: list[float]) -> str:
    if not values:
        return "none"
    v = sorted(values)
    p95 = v[min(len(v) - 1, int(0.95 * len(v)))]
    return f"median {statistics.median(v):8.2f}  p95 {p95:8.2f}  max {v[-1]:8.2f}  (n={len(v)})"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cameras", type=int, default=64)
    parser.add_argument("--contractors", type=int, default=8)
    parser.add_argument("--batch", type=int, default=8, help="units started at once")
    parser.add_argument("--gets", type=int, default=200, help="raw get round trips to time")
    parser.add_argument("--fusion", choices=("central", "decentralised"), default="central")
    parser.add_argument("--tasks", type=int, default=1, help="tasks run in turn on the cell")
    args = parser.parse_args()
    if args.tasks < 1:
        parser.error("--tasks must be at least 1")
    sc = ring_scenario(args.cameras, args.contractors, args.fusion)
    with tempfile.TemporaryDirectory(prefix="scale64-") as tmp:
        run = Path(tmp)
        path = str(write_scenario(sc, run))
        listener = Listener()
        listener.tasks = args.tasks
        manager_argv = ["manager", "--scenario", path]
        if args.tasks > 1:
            task_file = run / "tasks.json"
            task_file.write_text(json.dumps([{"task_id": f"task{i:02d}"} for i in range(args.tasks)]))
            manager_argv += ["--tasks", str(task_file)]
        with Cell({}, log_dir=run / "logs") as cell, open_session(cell.net) as s:
            k = cell.net.keys
            assert wait_connected(s, 10.0)
            subs = [
                s.liveliness().declare_subscriber(k.alive_all(), listener.presence, history=True),
                s.declare_subscriber(k.pattern("log"), listener.query_log),
                s.declare_subscriber(k.pattern("manager_telemetry"), listener.manager),
                s.declare_subscriber(k.pattern("manager_result"), listener.manager),
            ]
            t0 = time.monotonic()
            cell.start("sim", ["sim", "--scenario", path])
            wait_for_keys(listener, {k.alive("sim", "sim")}, 60.0)
            for first in range(0, len(sc.cameras), args.batch):
                batch = sc.cameras[first : first + args.batch]
                for cam in batch:
                    cell.start(f"sensor-{cam.id}", ["sensor", cam.id, "--scenario", path])
                wait_for_keys(listener, {k.alive("sensor", f"unit-{c.id}") for c in batch}, 120.0)
            startup_s = time.monotonic() - t0
            idle_get = raw_get_ms(s, k.sensor_describe(f"unit-{sc.cameras[0].id}"), args.gets)
            idle_rss = {n: rss_mb(cell.process(n).pid) for n in cell.names}
            t_task = time.monotonic()
            manager = cell.start("manager", manager_argv)
            listener.manager_pid = manager.pid
            busy_get: list[float] = []
            peak_rss: dict[str, float] = {}

            def sample_rss() -> None:
                for n in cell.names:
                    if cell.process(n).poll() is None:
                        peak_rss[n] = max(peak_rss.get(n, 0.0), rss_mb(cell.process(n).pid))

            while not listener.done.wait(0.5):
                busy_get += raw_get_ms(s, k.sensor_describe(f"unit-{sc.cameras[-1].id}"), 5)
                sample_rss()
                if time.monotonic() - t_task > args.tasks * sc.contracts.task_deadline_s + 30.0:
                    break
            task_s = time.monotonic() - t_task
            sample_rss()  # once more at the end: a task shorter than the period is sampled too
            for sub in subs:
                sub.undeclare()
        with listener.lock:
            tel, results, queries = list(listener.telemetry), list(listener.results), listener.query_ms
            cpu = list(listener.manager_cpu)
    # Each task's servo phases alone (its staffing and the reset before it are not iterations).
    iteration_ms: list[float] = []
    servo_cpu_s, main_cpu_s, iterations = 0.0, 0.0, 0
    for task in dict.fromkeys(t.task_id for t in tel):
        phase = [(t.stamp_ns, c) for t, c in zip(tel, cpu, strict=True)
                 if t.task_id == task and t.phase != "staffing"]
        iteration_ms += [(b[0] - a[0]) / 1e6 for a, b in itertools.pairwise(phase)]
        if len(phase) > 1:
            servo_cpu_s += phase[-1][1][0] - phase[0][1][0]
            main_cpu_s += phase[-1][1][1] - phase[0][1][1]
            iterations += len(phase) - 1
    cpu_ms = 1e3 * servo_cpu_s / iterations if iterations else float("nan")
    main_ms = 1e3 * main_cpu_s / iterations if iterations else float("nan")
    succeeded = sum(r.success for r in results)
    units = [n for n in peak_rss if n.startswith("sensor-")]
    print(f"{len(sc.cameras)} sensor units, max_contractors {args.contractors}, "
          f"started in batches of {args.batch} in {startup_s:.1f} s")
    for r in results:
        print(f"task {r.task_id}: {'success' if r.success else 'FAILED'} ({r.reason}), "
              f"{r.iterations} iterations")
    print(f"{succeeded} of {args.tasks} tasks succeeded ({len(results)} ended), {task_s:.2f} s from "
          f"manager start")
    print("times (ms)")
    print(f"  raw get round trip, idle cell    {summary(idle_get)}")
    print(f"  raw get round trip, during task  {summary(busy_get)}")
    for topic in sorted(queries):
        print(f"  manager {topic:<8} exchange       {summary(queries[topic])}")
    print(f"  iteration (telemetry to telemetry) {summary(iteration_ms)}")
    print(f"  manager CPU per iteration ({args.fusion} fusion, {iterations} iterations): "
          f"{cpu_ms:.2f} ms (its main thread {main_ms:.2f} ms)")
    print("memory, RSS (MiB): idle -> peak during the task")
    for name in ("router", "sim", "manager"):
        print(f"  {name:<8} {idle_rss.get(name, float('nan')):7.1f} -> {peak_rss.get(name, 0):7.1f}")
    unit_rss = [peak_rss[n] for n in units]
    print(f"  sensor unit: median {statistics.median(unit_rss):.1f}, max {max(unit_rss):.1f}, "
          f"all {len(units)} together {sum(unit_rss):.0f}")
    print(f"  whole cell: {sum(peak_rss.values()):.0f} MiB")
    return 0 if succeeded == args.tasks else 1


if __name__ == "__main__":
    raise SystemExit(main())
