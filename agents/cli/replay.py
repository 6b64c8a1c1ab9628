"""`netfusion replay FILE`: publish a recording back onto Zenoh, or (`--check`) re-run fusion."""

from __future__ import annotations

import argparse
import math
import sys
import threading
from pathlib import Path

import zenoh
from tqdm import tqdm

from agents.cli import EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE
from agents.io.zenoh_session import (
    add_network_arguments,
    install_signal_handlers,
    network_from_args,
    open_session,
)
from recordings import RecordingError
from recordings.replay import message_count, replay

"""Where the offline re-run of the fusion lives: `run_check(path) -> exit code`."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, metavar="FILE.mcap", help="recording to replay")
    pace = parser.add_mutually_exclusive_group()
    pace.add_argument(
        "--speed", type=float, default=1.0, metavar="X", help="pace factor (default 1: as recorded)"
    )
    pace.add_argument(
        "--as-fast-as-possible",
        action="store_true",
        help="publish without waiting between messages",
    )
    parser.add_argument(
        "--source-root",
        metavar="ROOT",
        help="root the recording was made under (default: the first chunk of each key)",
    )
    parser.add_argument(
        "--wait",
        type=float,
        default=10.0,
        metavar="S",
        help="seconds to wait for the router and for a subscriber (default 10)",
    )
    parser.add_argument(
        "--check", action="store_true", help="re-run the fusion offline instead of publishing"
    )
    parser.add_argument(
        "--live", action="store_true",
        help="serve the replay in Foxglove: a private router and `netfusion view` on --live-port",
    )
    parser.add_argument("--live-port", type=int, default=8765, metavar="PORT",
                        help="the live view's WebSocket port on 127.0.0.1 (default 8765)")
    add_network_arguments(parser, root_help="publish under this key root instead of the recorded "
                          "one (without it, the keys as recorded; with --source-root alone, the root "
                          "the network settings give: NETFUSION_ROOT's, the registered cell's, nf)")


def _check(path: Path) -> int:
    from recordings.check import run_check  # only this verb's form needs the offline fusion

    return int(run_check(path))


def _wait_for_subscriber(
    session: zenoh.Session, key: str, timeout_s: float, stop: threading.Event
) -> bool:
    """True once someone subscribes under `key` (a put with no subscriber is lost)."""
    publisher = session.declare_publisher(key)
    try:
        waited = 0.0
        while not publisher.matching_status.matching:
            if waited >= timeout_s or stop.wait(0.01):
                return False
            waited += 0.01
        return True
    finally:
        publisher.undeclare()


def run(args: argparse.Namespace) -> int:
    if args.check:
        return _check(args.file)
    if not args.file.is_file():
        print(f"netfusion replay: no recording at {args.file}", file=sys.stderr)
        return EXIT_USAGE
    if not args.as_fast_as_possible and not (math.isfinite(args.speed) and args.speed > 0):
        # before any wait for a router or a subscriber, and before a live view starts
        print(f"netfusion replay: --speed must be above 0, got {args.speed}", file=sys.stderr)
        return EXIT_USAGE
    if args.live:
        from agents.live.launch import live_replay

        return live_replay(args, _publish)
    return _publish(args, network_from_args(args))


def _publish(args: argparse.Namespace, net) -> int:
    speed = None if args.as_fast_as_possible else args.speed
    # Without --root the recording goes back under the keys it was recorded on.
    target_root = net.root if args.root or args.source_root else None
    stop = install_signal_handlers()
    total = message_count(args.file)
    # The opening gives up after --wait (NoRouterError: exit 3) and at once on SIGTERM/SIGINT.
    with open_session(net) as session:
        root = target_root or args.source_root
        if not _wait_for_subscriber(session, f"{root}/**" if root else "**", args.wait, stop):
            if stop.is_set():
                print("netfusion replay: interrupted before publishing", file=sys.stderr)
                return EXIT_INTERRUPTED
            print("netfusion replay: nobody subscribes; publishing anyway", file=sys.stderr)

        def publish(key: str, payload: bytes) -> None:
            # BLOCK: a replay is for analysis, so a slow subscriber slows it instead of losing data.
            session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)

        with tqdm(total=total, unit="msg", disable=not sys.stderr.isatty()) as bar:
            try:
                summary = replay(
                    args.file,
                    publish,
                    speed=speed,
                    source_root=args.source_root,
                    target_root=target_root,
                    stop=stop,
                    progress=bar.update,
                )
            except (RecordingError, ValueError) as exc:
                print(f"netfusion replay: {exc}", file=sys.stderr)
                return EXIT_USAGE
    skipped = ", ".join(f"{n} {why}" for why, n in sorted(summary.skipped.items())) or "nothing"
    print(
        f"replayed {summary.messages} messages on {len(summary.published)} keys "
        f"in {summary.duration_s:.2f} s; skipped {skipped}",
        flush=True,
    )
    return EXIT_INTERRUPTED if summary.interrupted else EXIT_OK
