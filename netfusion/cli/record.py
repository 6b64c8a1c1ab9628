"""`netfusion record`: write every message of the cell to one MCAP file, or recover a cut one."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from agents.recorder_agent import record_network
from agents.zenoh_session import add_network_arguments, install_signal_handlers, network_from_args
from netfusion.cli import EXIT_FAILED, EXIT_OK, EXIT_USAGE
from recordings import RecordingError, recover


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out", type=Path, required=True, metavar="FILE.mcap", help="recording to write"
    )
    parser.add_argument(
        "--recover",
        type=Path,
        metavar="SRC",
        help="instead of recording: rewrite the complete part of a cut recording SRC into --out",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    parser.add_argument(
        "--flush-interval",
        type=float,
        default=1.0,
        metavar="S",
        help="close a chunk at least every S seconds, bounding what a kill loses (default 1)",
    )
    parser.add_argument(
        "--id", default="recorder", help="this recorder's agent id (default recorder)"
    )
    add_network_arguments(parser)


def _recover(src: Path, dst: Path) -> int:
    try:
        report = recover(src, dst)
    except RecordingError as exc:
        print(f"netfusion record: {exc}", file=sys.stderr)
        return EXIT_USAGE
    state = "complete" if report.complete else f"cut short ({report.stopped_by})"
    print(f"recovered {report.messages} messages on {report.channels} channels from {src}: {state}")
    for topic, count in sorted(report.per_topic.items()):
        print(f"  {topic}  {count}")
    return EXIT_OK


def run(args: argparse.Namespace) -> int:
    if args.recover is not None:
        return _recover(args.recover, args.out)
    net = network_from_args(args)
    stop = install_signal_handlers()
    try:
        summary = record_network(
            net,
            args.out,
            stop,
            overwrite=args.overwrite,
            flush_interval_s=args.flush_interval,
            agent_id=args.id,
        )
    except (RecordingError, ValueError) as exc:
        print(f"netfusion record: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print("\n".join(summary.lines()), flush=True)
    return EXIT_FAILED if summary.dropped or summary.failed else EXIT_OK
