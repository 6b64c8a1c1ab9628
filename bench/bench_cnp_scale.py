"""Contract Net rounds with 32 sensor-unit processes, and the memory of each unit process.

A router, a sim (kinematic backend) and one sensor unit per camera of a ring scenario are started
as separate processes, the units in batches (the machine may have two cores), each batch waited
for by its liveliness tokens. This process then plays the manager with the manager's own code:
a `ManagerAgent` over an `AgentIO` tenders (cfp to every unit, replies collected, the book's
round closed, accept/reject delivered to each bidder), and its contracts are cancelled before the
next round. Raw get round trips (one unit, and all units by wildcard) are the floor, measured in
the same run through the same router.

    python bench/bench_cnp_scale.py [--cameras 32] [--rounds 30] [--batch 8]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import threading
import time
from pathlib import Path

import zenoh
from bench_scale64 import Listener, raw_get_ms, ring_scenario, rss_mb, summary, wait_for_keys

from agents.cell.launcher import Cell
from agents.cell.runner import write_scenario
from agents.io.runtime import AgentIO
from agents.io.zenoh_session import open_session, wait_connected
from agents.manager_agent import ManagerAgent
from protocol import Keys

MANAGER_ID = "cnp-bench"


def wildcard_get_ms(session: zenoh.Session, key: str, replies: int, count: int) -> list[float]:
    """Round trips of a payload-less get answered by `replies` queryables at once."""
    out = []
    for _ in range(count):
        t0 = time.perf_counter()
        got = list(session.get(key, timeout=5.0, consolidation=zenoh.ConsolidationMode.NONE))
        out.append((time.perf_counter() - t0) * 1e3)
        if len(got) != replies:
            raise SystemExit(f"{len(got)} of {replies} units answered {key}")
    return out


def start_units(cell: Cell, listener: Listener, cameras: list[str], path: str, batch: int) -> float:
    """Start one sensor unit per camera, `batch` at a time; seconds until all were up."""
    t0 = time.monotonic()
    for first in range(0, len(cameras), batch):
        ids = cameras[first : first + batch]
        for cam in ids:
            cell.start(f"sensor-{cam}", ["sensor", cam, "--scenario", path])
        wait_for_keys(listener, {cell.net.keys.alive("sensor", f"unit-{c}") for c in ids}, 120.0)
    return time.monotonic() - t0


def await_units(agent: ManagerAgent, units: int, timeout_s: float) -> None:
    """Let the manager take in every unit's presence (as its loop does before tendering)."""
    deadline = time.monotonic() + timeout_s
    while len(agent.alive) < units:
        if time.monotonic() > deadline:
            raise SystemExit(f"the manager sees {len(agent.alive)} of {units} units")
        agent._presence()
        time.sleep(0.02)


def tender_rounds(
    agent: ManagerAgent, units: int, rounds: int, warmup: int
) -> tuple[list[float], list[float]]:
    """Time whole rounds (cfp, collect, award) and the cancels that free the contractors."""
    places = agent.terms.max_contractors
    round_ms, cancel_ms = [], []
    for r in range(warmup + rounds):
        t0 = time.perf_counter()
        agent._tender()
        t1 = time.perf_counter()
        active = agent._active()
        spares = len(agent.book.spares)
        if len(active) != places or spares != units - places:
            raise SystemExit(f"round {r}: {len(active)} contracts, {spares} spares of {units} units")
        for unit in active:
            agent.apply(agent.book.cancel(unit, "benchmark round over", time.time_ns()))
        t2 = time.perf_counter()
        if r >= warmup:
            round_ms.append((t1 - t0) * 1e3)
            cancel_ms.append((t2 - t1) * 1e3)
    return round_ms, cancel_ms


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cameras", type=int, default=32)
    parser.add_argument("--rounds", type=int, default=30, help="rounds timed")
    parser.add_argument("--warmup", type=int, default=3, help="rounds not timed")
    parser.add_argument("--batch", type=int, default=8, help="units started at once")
    parser.add_argument("--gets", type=int, default=200, help="raw get round trips to time")
    args = parser.parse_args()
    sc = ring_scenario(args.cameras, 3)
    cameras = [c.id for c in sc.cameras]
    with tempfile.TemporaryDirectory(prefix="cnp-scale-") as tmp:
        path = str(write_scenario(sc, Path(tmp)))
        listener = Listener()
        with Cell({}, root="cnpbench", log_dir=Path(tmp, "logs")) as cell, open_session(cell.net) as s:
            k: Keys = cell.net.keys
            if not wait_connected(s, 10.0):
                raise SystemExit("no router")
            subs = [
                s.liveliness().declare_subscriber(k.alive_all(), listener.presence, history=True),
                s.declare_subscriber(k.pattern("log"), listener.query_log),
            ]
            cell.start("sim", ["sim", "--scenario", path])
            wait_for_keys(listener, {k.alive("sim", "sim")}, 60.0)
            startup_s = start_units(cell, listener, cameras, path, args.batch)
            one_get = raw_get_ms(s, k.sensor_describe(f"unit-{cameras[0]}"), args.gets)
            all_get = wildcard_get_ms(s, k.pattern("sensor_describe"), len(cameras), args.gets)
            io = AgentIO(s, k, "manager", MANAGER_ID)
            agent = ManagerAgent(io, sc, task_id="cnp-rounds", stop=threading.Event())
            agent.start()
            try:
                await_units(agent, len(cameras), 30.0)
                round_ms, cancel_ms = tender_rounds(agent, len(cameras), args.rounds, args.warmup)
            finally:
                io.close()
            rss = {n: rss_mb(cell.process(n).pid) for n in cell.names}
            rss["this process (manager side)"] = rss_mb(os.getpid())
            time.sleep(0.2)  # the last query logs are on their way
            for sub in subs:
                sub.undeclare()
        with listener.lock:
            queries = {t: list(v) for t, v in listener.query_ms.items()}
    cfp_ms = queries.get("cfp", [])[args.warmup :]
    contract_ms = queries.get("contract", [])
    units = [v for n, v in rss.items() if n.startswith("sensor-")]
    print(
        f"{len(cameras)} sensor units (ring), max_contractors 3, started in batches of "
        f"{args.batch} in {startup_s:.1f} s; {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}"
    )
    print("times (ms)")
    print(f"  raw get, one unit               {summary(one_get)}")
    print(f"  raw get, all units (wildcard)   {summary(all_get)}")
    print(f"  cfp to all, replies collected   {summary(cfp_ms)}")
    print(f"  one accept/reject/cancel        {summary(contract_ms)}")
    print(f"  whole round (cfp+collect+award) {summary(round_ms)}")
    print(f"  cancelling the 3 contracts      {summary(cancel_ms)}")
    rnd, floor = statistics.median(round_ms), statistics.median(all_get)
    print(
        f"ratios: round / wildcard get {rnd / floor:.1f}; cfp / wildcard get "
        f"{statistics.median(cfp_ms) / floor:.2f}; round {rnd:.1f} ms vs aim 200 ms"
    )
    print("memory, RSS (MiB)")
    print(
        f"  sensor unit: median {statistics.median(units):.1f}, max {max(units):.1f}, "
        f"all {len(units)} together {sum(units):.0f}"
    )
    for name in ("router", "sim", "this process (manager side)"):
        print(f"  {name:<28} {rss[name]:7.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
