"""One servo iteration's network overhead in a real cell, beside the raw Zenoh get round trip.

Runs the kinematic default scenario (3 sensor units) as separate processes with the manager's
pacing (`contracts.min_move_interval_ms`) set to 0, then splits every iteration from the
recording: the measure round trip (all units asked at once; the sensor waits for a frame newer
than the last move, which the sim publishes right after executing it), fusion (from the last
measurement reply to the move request), the move round trip, and the rest of the loop (telemetry
and bookkeeping). When the task has ended, the floor is measured in the same run, through the
same router: `get` and `put` round trips from this process to the echo process of bench_zenoh.
The floor of one iteration is what it cannot do without: a move get, a frame put (half a put
round trip) and the measure gets, all units asked at once.

Beside the times, the CPU that every process of the cell (and this one, which watches it) used
from the task's first telemetry to its result, from Linux's per-thread accounting: the cores it
kept busy say whether the loop waits on the network or on the machine.

    python bench/bench_cell.py [--runs 1] [--gets 1000] [--pacing-ms 0] [--fusion central]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import bench_zenoh
import proc_cpu

from agents.cell.launcher import Cell
from agents.cell.runner import CellOutcome, Watcher, run_cell
from agents.io.zenoh_session import open_session, wait_connected
from protocol import Keys
from recordings import read_json
from sim.scenario import Scenario, load_scenario, parse_scenario

MANAGER_ID = "manager"  # the id `netfusion manager` takes by default, as run_cell starts it


@dataclass(frozen=True)
class IterationTimes:
    """One servo step that ended in a move (ms); `rest_ms` is None for the last one."""

    measure_ms: float
    fuse_ms: float
    move_ms: float
    rest_ms: float | None
    measure_served_ms: float
    """From the first request's stamp to the last reply's stamp (the units' side of it)."""
    move_served_ms: float
    """From the move request's stamp to the sim's reply stamp."""

    @property
    def network_ms(self) -> float:
        """Request all measurements, fuse, command the move."""
        return self.measure_ms + self.fuse_ms + self.move_ms


def paced_scenario(pacing_ms: float, fusion: str = "central") -> Scenario:
    """The default scenario with the manager's minimum time between moves set to `pacing_ms`,
    fused `fusion` (central, or decentralised: each unit computes its own share)."""
    data = load_scenario(None).model_dump(mode="json")
    data["contracts"] = {**data["contracts"], "min_move_interval_ms": pacing_ms}
    data["fusion"] = fusion
    return parse_scenario(data, f"default, moves paced at {pacing_ms:g} ms, {fusion} fusion")


def served_ms(query_log: dict) -> float:
    """Request stamp to the latest reply stamp of one QueryLog (both are message headers, so
    this is the responder's side plus the trip out); NaN without a stamped reply."""
    request = query_log.get("request")
    replies = [r.get("payload") for r in query_log.get("replies", []) if r.get("ok")]
    stamps = [p["stamp_ns"] for p in replies if isinstance(p, dict) and "stamp_ns" in p]
    if not isinstance(request, dict) or "stamp_ns" not in request or not stamps:
        return float("nan")
    return (max(stamps) - request["stamp_ns"]) / 1e6


def split_iterations(
    messages: Iterable[tuple[str, dict]], keys: Keys, manager_id: str = MANAGER_ID
) -> list[IterationTimes]:
    """Every measure -> fuse -> move of one manager, from its recorded QueryLogs and FusionSteps.

    The manager's header seq orders its messages as it sent them. A QueryLog is stamped when its
    query ended, so it started `elapsed_ms` earlier; the last measure log of a batch ends the
    whole batch (ask_many times every log from one start).
    """
    mine = []
    for topic, msg in messages:
        hit = keys.match(topic)
        if hit is None or msg.get("sender") != manager_id:
            continue
        name, ids = hit
        what = ids.get("topic") if name == "log" else ("fusion" if name == "manager_fusion" else None)
        if what in ("measure", "move", "fusion"):
            mine.append((msg["seq"], what, msg["stamp_ns"] / 1e6, msg.get("elapsed_ms", 0.0), msg))
    mine.sort(key=lambda m: m[0])
    # (measure start, end, served; move start, end, served)
    steps: list[tuple[float, float, float, float, float, float]] = []
    measure: tuple[float, float, float] | None = None
    fused = False
    last_seq, last_what = -2, ""
    for seq, what, stamp_ms, elapsed_ms, msg in mine:
        if what == "measure":
            # the logs of one batch follow each other; the next batch's requests take seqs first
            if measure is not None and last_what == "measure" and seq == last_seq + 1:
                measure = (measure[0], stamp_ms, max(measure[2], served_ms(msg)))
            else:
                measure = (stamp_ms - elapsed_ms, stamp_ms, served_ms(msg))
            fused = False
        elif what == "fusion":
            fused = measure is not None
        elif measure is not None and fused:  # a move right after a fused measurement
            steps.append((*measure, stamp_ms - elapsed_ms, stamp_ms, served_ms(msg)))
            measure, fused = None, False
        last_seq, last_what = seq, what
    out = []
    for i, (m0, m1, m_served, v0, v1, v_served) in enumerate(steps):
        following = steps[i + 1][0] - v1 if i + 1 < len(steps) else None
        out.append(IterationTimes(m1 - m0, v0 - m1, v1 - v0, following, m_served, v_served))
    return out


def get_floor(cell: Cell, watcher: Watcher, gets: int, limit_s: float) -> dict[str, list[float]]:
    """After the task: raw round trips via the cell's router: a get, three gets at once, and a
    put answered by a put."""
    watcher.done.wait(limit_s)
    cell.start_command("echo", [sys.executable, bench_zenoh.__file__, "--echo"])
    with open_session(cell.net) as session:
        if not wait_connected(session, 15.0):
            raise SystemExit("bench session found no router")
        k = cell.net.keys
        while not list(session.liveliness().get(k.alive_role(bench_zenoh.ECHO_ROLE))):
            time.sleep(0.05)
        key, payload = f"{k.root}/echo", bytes(64)

        def one() -> None:
            if not list(session.get(key, payload=payload, timeout=5.0)):
                raise SystemExit("echo did not answer a get")

        def three() -> None:
            # as ask_many does: every query sent, then each one's replies collected
            handlers = [session.get(key, payload=payload, timeout=5.0) for _ in range(3)]
            if not all(list(h) for h in handlers):
                raise SystemExit("echo did not answer a get")

        put = bench_zenoh.put_round_trip(session, k.root, payload)
        floors = {}
        for name, once in (("get", one), ("3 gets at once", three), ("put -> put", put)):
            bench_zenoh._timed(gets // 5, once)
            floors[name] = bench_zenoh._timed(gets, once)
        return floors


def cell_cpu_ns(pids: dict[str, int]) -> dict[str, int]:
    """CPU time (ns) each process has used so far, by name; a process gone counts nothing."""
    return {name: ns for name, pid in pids.items() if (ns := proc_cpu.cpu_ns(pid)) is not None}


@dataclass
class CpuWindow:
    """CPU used by each process (ns, by role) over `wall_ns` of a task."""

    wall_ns: int = 0
    used_ns: dict[str, int] = field(default_factory=dict)

    def add(self, before: dict[str, int], after: dict[str, int], wall_ns: int) -> None:
        self.wall_ns += wall_ns
        for name, ns in after.items():
            if name in before:
                role = _role(name)
                self.used_ns[role] = self.used_ns.get(role, 0) + ns - before[name]


def _role(name: str) -> str:
    """A process's role from its name in the cell: every sensor unit counts as 'sensor units'."""
    return "sensor units" if name.startswith("sensor") else name


def _cell_pids(cell: Cell) -> dict[str, int]:
    pids = {name: cell.process(name).pid for name in cell.names}
    pids["bench (watcher)"] = os.getpid()
    return pids


def _median(values: list[float]) -> float:
    return statistics.median(values) if values else float("nan")


def run_once(
    scenario: Scenario, run_dir: Path, gets: int, cpu: CpuWindow
) -> tuple[CellOutcome, list[IterationTimes], dict[str, list[float]]]:
    """One cell with the floor measured after its task; its outcome, iterations and floors.
    The CPU its processes used from the first telemetry (the first move made) to the result
    is added to `cpu`."""
    floors: dict[str, list[float]] = {}
    limit = scenario.contracts.task_deadline_s + 30.0
    started: list[tuple[int, dict[str, int]]] = []
    pids: dict[str, int] = {}

    def on_telemetry(_msg: object) -> None:
        if not started and pids:  # read on the watcher's thread, once
            started.append((time.monotonic_ns(), cell_cpu_ns(pids)))

    def during(cell: Cell, watcher: Watcher) -> None:
        pids.update(_cell_pids(cell))
        if watcher.done.wait(limit) and started:
            t0, before = started[0]
            cpu.add(before, cell_cpu_ns(pids), time.monotonic_ns() - t0)
        floors.update(get_floor(cell, watcher, gets, limit))

    outcome = run_cell(scenario, run_dir, root="benchcell", during=during, on_telemetry=on_telemetry)
    if outcome.recording is None:
        raise SystemExit("the cell wrote no recording")
    steps = split_iterations(read_json(outcome.recording), Keys("benchcell"))
    return outcome, steps, floors


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=1, help="cells run one after another")
    parser.add_argument("--gets", type=int, default=1000, help="floor round trips per run")
    parser.add_argument("--pacing-ms", type=float, default=0.0, help="min_move_interval_ms")
    parser.add_argument("--fusion", choices=("central", "decentralised"), default="central")
    args = parser.parse_args()
    scenario = paced_scenario(args.pacing_ms, args.fusion)
    steps: list[IterationTimes] = []
    floors: dict[str, list[float]] = {}
    cpu = CpuWindow()
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.runs):
            outcome, got, floor = run_once(scenario, Path(tmp, f"run{r}"), args.gets, cpu)
            print(
                f"run {r}: {'success' if outcome.success else 'FAILED'} ({outcome.reason}), "
                f"{outcome.iterations} iterations, {len(got)} moves, {outcome.wall_time_s:.1f} s"
            )
            if not outcome.success:
                return 1
            steps += got
            for name, ms in floor.items():
                floors.setdefault(name, []).extend(ms)
    print(
        f"{len(scenario.cameras)} sensor units, pacing {args.pacing_ms:g} ms, {args.fusion} fusion; "
        f"medians over {len(steps)} iterations (ms):"
    )
    parts = {
        "measure round trip (all units)": [s.measure_ms for s in steps],
        "  of it: request -> last reply made": [s.measure_served_ms for s in steps],
        "fusion (reply -> move request)": [s.fuse_ms for s in steps],
        "move round trip": [s.move_ms for s in steps],
        "  of it: request -> sim reply made": [s.move_served_ms for s in steps],
        "rest of the loop (telemetry)": [s.rest_ms for s in steps if s.rest_ms is not None],
        "iteration network overhead": [s.network_ms for s in steps],
    }
    for name, ms in parts.items():
        print(f"  {name:<34} {_median(ms):8.3f}   p90 {sorted(ms)[int(0.9 * (len(ms) - 1))]:8.3f}")
    print("floor, the same router after the task (ms):")
    for name, ms in floors.items():
        print(f"  raw {name:<30} {_median(ms):8.3f}   (n={len(ms)})")
    get = _median(floors["get"])
    floor = get + _median(floors["put -> put"]) / 2 + _median(floors["3 gets at once"])
    overhead = _median(parts["iteration network overhead"])
    print(f"  floor: move get + frame put (half a round trip) + 3 gets at once {floor:8.3f}")
    print("ratios:")
    print(f"  iteration overhead / floor        {overhead / floor:6.2f}  (aim: within 3x)")
    print(f"  iteration overhead / get          {overhead / get:6.2f}")
    print(f"  iteration overhead / (2 x get)    {overhead / (2 * get):6.2f}  (it holds two round trips)")
    measure = _median(parts["measure round trip (all units)"])
    print(f"  measure / 3 gets at once          {measure / _median(floors['3 gets at once']):6.2f}")
    print(f"  move / get                        {_median(parts['move round trip']) / get:6.2f}")
    print_cpu(cpu)
    return 0


def print_cpu(cpu: CpuWindow) -> None:
    """Cores each process kept busy during the tasks, and all of them against the machine's."""
    if not cpu.used_ns or not cpu.wall_ns:
        print("CPU: not measured (no per-thread accounting in /proc here)")
        return
    cores = os.cpu_count() or 1
    total = sum(cpu.used_ns.values()) / cpu.wall_ns
    print(f"CPU from each task's first move to its result ({cpu.wall_ns / 1e9:.2f} s of tasks), "
          f"in cores kept busy:")
    for role, ns in sorted(cpu.used_ns.items(), key=lambda kv: -kv[1]):
        print(f"  {role:<34} {ns / cpu.wall_ns:6.2f}")
    print(f"  {'all':<34} {total:6.2f}  of {cores} cores ({100 * total / cores:.0f} %)")


if __name__ == "__main__":
    raise SystemExit(main())
