"""Zenoh round trips between two processes via a router: the floor other benchmarks compare to.

A router process, an echo process (answers puts on `<root>/ping` with a put on `<root>/pong`,
and queries on `<root>/echo` with a reply) and this process. Prints median and 90th-percentile
round-trip times of 64-byte puts and of `get`s, after a warm-up.

Run from the repository root: PYTHONPATH=. python bench/bench_zenoh.py [--n N] [--size B]
"""

from __future__ import annotations

import argparse
import queue
import statistics
import sys
import time
from collections.abc import Callable
from importlib.metadata import version

import zenoh

from agents.cell.launcher import Cell
from agents.io.zenoh_session import (
    install_signal_handlers,
    network_from_args,
    open_session,
    wait_connected,
)

ECHO_ROLE = "echo"


def _echo() -> None:
    """The echo process (network from the environment the launcher sets)."""
    net = network_from_args(argparse.Namespace())
    stop = install_signal_handlers()
    with open_session(net) as session:
        pong = session.declare_publisher(f"{net.root}/pong")
        session.declare_subscriber(f"{net.root}/ping", lambda s: pong.put(s.payload))
        session.declare_queryable(f"{net.root}/echo", lambda q: q.reply(q.key_expr, q.payload))
        # An unreferenced token is dropped at once: hold it while serving.
        with session.liveliness().declare_token(net.keys.alive(ECHO_ROLE, "bench")):
            stop.wait()


def put_round_trip(session: zenoh.Session, root: str, payload: bytes) -> Callable[[], None]:
    """One put to the echo process, answered by its put back: call it to time a round trip."""
    pongs: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    session.declare_subscriber(f"{root}/pong", lambda s: pongs.put(b""))
    ping = session.declare_publisher(f"{root}/ping")

    def once() -> None:
        ping.put(payload)
        pongs.get(timeout=5.0)

    return once


def _timed(n: int, once: Callable[[], None]) -> list[float]:
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        once()
        times.append((time.perf_counter() - t0) * 1e3)
    return times


def _report(name: str, ms: list[float]) -> None:
    ms = sorted(ms)
    p90 = ms[int(0.9 * (len(ms) - 1))]
    print(f"{name:<28} median {statistics.median(ms):7.3f} ms   p90 {p90:7.3f} ms   (n={len(ms)})")


def _bench(n: int, size: int, warmup: int) -> None:
    with Cell(root="bench") as cell:
        cell.start_command("echo", [sys.executable, __file__, "--echo"])
        with open_session(cell.net) as session:
            if not wait_connected(session, 15.0):
                raise SystemExit("no router")
            root = cell.net.root
            while not list(session.liveliness().get(cell.net.keys.alive_role(ECHO_ROLE))):
                time.sleep(0.05)
            payload = bytes(size)
            put = put_round_trip(session, root, payload)

            def get_round_trip() -> None:
                replies = list(session.get(f"{root}/echo", payload=payload, timeout=5.0))
                if len(replies) != 1 or replies[0].ok is None:
                    raise SystemExit("echo did not answer a get")

            for name, once in (
                (f"put -> put ({size} B)", put),
                (f"get -> reply ({size} B)", get_round_trip),
            ):
                _timed(warmup, once)
                _report(name, _timed(n, once))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--n", type=int, default=2000, help="round trips per measurement")
    parser.add_argument("--size", type=int, default=64, help="payload bytes")
    parser.add_argument("--warmup", type=int, default=200, help="round trips not measured")
    parser.add_argument("--echo", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.echo:
        _echo()
        return
    sys.setswitchinterval(1e-4)  # let Zenoh's callback threads in quickly
    print(f"eclipse-zenoh {version('eclipse-zenoh')}: client -> router -> client, loopback")
    _bench(args.n, args.size, args.warmup)


if __name__ == "__main__":
    main()
