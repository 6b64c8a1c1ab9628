"""`netfusion record`: write every message of the cell to one MCAP file, or recover a cut one."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from agents.cli import EXIT_FAILED, EXIT_OK, EXIT_RUNTIME, EXIT_USAGE
from agents.io.zenoh_session import add_network_arguments, install_signal_handlers, network_from_args
from agents.recorder_agent import record_network
from recordings import RecordingError, recover
from recordings.writer import DEFAULT_MAX_CHANNELS, MCAP_MAX_CHANNELS


def _channel_bound(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if not 1 <= value <= MCAP_MAX_CHANNELS:
        raise argparse.ArgumentTypeError(f"must be an integer from 1 to {MCAP_MAX_CHANNELS}")
    return value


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
    parser.add_argument(
        "--max-channels",
        type=_channel_bound,
        default=DEFAULT_MAX_CHANNELS,
        metavar="N",
        help="most channels (key and payload type) the recording holds; messages that need "
        f"one more are dropped and counted (default {DEFAULT_MAX_CHANNELS})",
    )
    add_network_arguments(parser)


def _recover(src: Path, dst: Path, overwrite: bool) -> int:
    try:
        report = recover(src, dst, overwrite=overwrite)
    except RecordingError as exc:
        print(f"netfusion record: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(f"recovered {report.messages} messages on {report.channels} channels from {src} to {dst}")
    if report.skipped:
        print(
            f"  skipped {len(report.skipped)} torn or corrupt chunk(s), "
            f"{report.skipped_bytes} bytes in all:"
        )
        for region in report.skipped:
            print(f"    {region.length} bytes at byte {region.offset}: {region.reason}")
    if report.orphaned:
        print(f"  {report.orphaned} messages lost with their channel's definition")
    if report.stopped_by is not None:
        print(f"  cut short, {report.tail_bytes} bytes lost at the end: {report.stopped_by}")
    elif report.complete:
        print("  the source was complete")
    for topic, count in sorted(report.per_topic.items()):
        print(f"  {topic}  {count}")
    return EXIT_OK


def run(args: argparse.Namespace) -> int:
    if args.recover is not None:
        return _recover(args.recover, args.out, args.overwrite)
    from agents.cli import checked_id

    checked_id(args.id, "--id")  # before the file is made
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
            max_channels=args.max_channels,
        )
    except (RecordingError, ValueError) as exc:
        print(f"netfusion record: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if summary.failure is not None:
        # One line, and the last one: whoever shows this process's log tail shows why.
        print(f"netfusion record: {summary.verdict()}", file=sys.stderr, flush=True)
        return EXIT_RUNTIME
    print("\n".join(summary.lines()), flush=True)
    return EXIT_FAILED if summary.not_written else EXIT_OK
