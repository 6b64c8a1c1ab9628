"""`netfusion <verb>`: one module per verb, imported only when its verb runs.

Exit codes: 0 success, 1 the task or check failed, 2 bad usage or configuration,
3 a runtime failure of the cell (a process died, the network was unreachable), 130 interrupted.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import math
import os
import sys
from collections.abc import Iterable

from netfusion.errors import ConfigError

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_RUNTIME, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
EXIT_UNTAKEN = 4
"""Nothing in the cell answered within the deadline (e.g. a fault no process takes)."""


def check_seconds(value: float | None, option: str) -> None:
    """A time given on the command line (None: not given) must be above 0 and finite; else
    ConfigError naming the option (exit 2)."""
    if value is not None and not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{option} must be above 0 seconds, got {value}")


def checked_id(value: str, option: str) -> str:
    """An id given on the command line (an agent's, a task's), usable as one key chunk; else
    ConfigError naming the option (exit 2), before any session opens."""
    from protocol.base import ProtocolError
    from protocol.keys import check_id

    try:
        return check_id(value, option)
    except ProtocolError as e:
        raise ConfigError(e.reason) from None

# verb -> (module under agents.cli, one-line summary)
VERBS: dict[str, tuple[str, str]] = {
    "up": ("up", "start a whole cell (router, recorder, sim, sensor units, manager) and run the task"),
    "router": ("router", "run the cell's Zenoh router until SIGTERM or SIGINT"),
    "record": ("record", "record every message of the cell to MCAP, or recover a cut recording"),
    "replay": ("replay", "publish a recording back onto Zenoh at its pace, or --check it offline"),
    "sim": ("sim", "run the simulated world: robot, target and cameras (kinematic or PyBullet)"),
    "sensor": ("sensor", "run a sensor-unit agent for one camera: it tracks, bids and measures"),
    "manager": ("manager", "run the manager (fusion unit): Contract Net, test moves, fusion, moves"),
    "inject": ("inject", "inject a camera or sensor fault into a running cell (or clear it)"),
    "montecarlo": ("montecarlo", "reproduce the paper's simulation tables (vectorised, no network)"),
    "secure": ("secure", "write a secure profile: per-role credentials, access control, TLS"),
    "experiment": ("experiment", "repeat the whole task N times from a seed: end points, views, table"),
    "view": ("view", "watch a running cell live in Foxglove: a WebSocket server on port 8765"),
}


def build_parser(verbs: Iterable[str] = VERBS) -> argparse.ArgumentParser:
    """The whole command line; only the `verbs` named get their options, so a process started
    for one verb imports that verb's module and no other (every agent of a cell starts so)."""
    parser = argparse.ArgumentParser(
        prog="netfusion",
        description=(
            "Uncalibrated multi-camera visual control of a robot arm by a self-configuring "
            "network of agents over Eclipse Zenoh."
        ),
        epilog="Run `netfusion VERB --help` for what each verb does and its options.",
    )
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    for verb, (module, summary) in VERBS.items():
        p = sub.add_parser(verb, help=summary, description=summary)
        if verb in verbs:
            importlib.import_module(f"agents.cli.{module}").add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    verb = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser([verb] if verb in VERBS else [])
    args = parser.parse_args(argv)
    if args.verb is None:
        parser.print_help()
        return EXIT_USAGE
    logging.basicConfig(
        level=os.environ.get("NETFUSION_LOG", "INFO").upper(),
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    module = importlib.import_module(f"agents.cli.{VERBS[args.verb][0]}")
    try:
        return int(module.run(args))
    except ConfigError as e:
        print(f"netfusion {args.verb}: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"netfusion {args.verb}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as e:
        # imported here: a verb without a network must not pay for Zenoh
        from agents.cell.launcher import CellError
        from agents.io.zenoh_session import NoRouterError, OpeningInterruptedError

        if isinstance(e, CellError):  # a process of the cell did not start or come up
            print(f"netfusion {args.verb}: the cell could not run: {e}", file=sys.stderr)
            return EXIT_RUNTIME
        if isinstance(e, NoRouterError):
            print(f"netfusion {args.verb}: {e}", file=sys.stderr)
            return EXIT_RUNTIME
        if isinstance(e, OpeningInterruptedError):
            print(f"netfusion {args.verb}: interrupted, {e}", file=sys.stderr)
            return EXIT_INTERRUPTED
        raise


if __name__ == "__main__":
    sys.exit(main())
