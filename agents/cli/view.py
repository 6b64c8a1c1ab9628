"""`netfusion view`: watch a running cell live in Foxglove (a WebSocket server, port 8765).

    netfusion view                          # ws://127.0.0.1:8765, the newest cell on this machine
    netfusion view --scenario pybullet      # its cameras' channels from the start, search windows
    netfusion view --host 0.0.0.0 --secure profile   # wss:// with the secure profile's certificate

Open Foxglove, "Open connection", Foxglove WebSocket, the URL printed (the shipped layout:
agents/live/netfusion.layout.json). Channels: /cam/<id>/image and /cam/<id>/annotations per
camera, /tf, /scene, /filter, /contracts, /events, /bridge (what was encoded, skipped, dropped).
Services: /netfusion/inject and /netfusion/clear (the confirmed exchange of `netfusion inject`),
/netfusion/pause and /netfusion/resume (the manager ends the move under way, then waits).
Beyond loopback the view listens only with a secure profile holding TLS (else exit 2).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from agents.cli import EXIT_OK
from netfusion.errors import ConfigError

DEFAULT_PORT = 8765


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from agents.io.zenoh_session import add_network_arguments, add_wait_argument
    from agents.live.server import BACKLOG

    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = (__doc__ or "").split("\n", 1)[1]
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT,
                        help=f"WebSocket port (default {DEFAULT_PORT}; 0 picks a free one)")
    parser.add_argument("--secure", type=Path, metavar="PROFILE",
                        help="secure profile folder (netfusion secure init --tls): serve wss://")
    parser.add_argument("--scenario", metavar="FILE|NAME",
                        help="the cell's scenario: its cameras and tracking window")
    parser.add_argument("--backlog", type=int, default=BACKLOG, metavar="N",
                        help="messages buffered per client at most; a client that stops reading loses "
                        f"its oldest (default {BACKLOG})")
    parser.add_argument("--id", default="view", help="agent id, the sender of its fault calls (default view)")
    add_wait_argument(parser)
    add_network_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from agents.live.access import listening

    where = listening(args.host, args.port, args.secure)  # exit 2 before anything opens
    if args.backlog < 1:
        raise ConfigError(f"--backlog {args.backlog}: at least 1 message")
    cameras: tuple[str, ...] = ()
    window_px = None
    if args.scenario:
        from sim.rigs import concrete
        from sim.scenario import load_scenario

        scenario = concrete(load_scenario(args.scenario))  # the rig the cell's processes draw
        cameras = tuple(c.id for c in scenario.cameras)
        window_px = scenario.tracking.window_px if scenario.backend == "pybullet" else None

    from agents.cli import checked_id
    from agents.io.zenoh_session import install_signal_handlers, network_from_args, open_session
    from agents.live.server import LiveServer

    checked_id(args.id, "--id")
    net = network_from_args(args)
    stop = install_signal_handlers()
    with open_session(net) as session, LiveServer(
        session, net.keys, where, viewer_id=args.id, cameras=cameras, window_px=window_px,
        backlog=args.backlog,
    ) as live:
        url = where.url.rsplit(":", 1)[0] + f":{live.port}"
        print(f"netfusion view: serving {url} for the cell at {net.where()}, root {net.root!r}", flush=True)
        stop.wait()
        print(f"netfusion view: stopped; {live.interest.stats()}", file=sys.stderr, flush=True)
    return EXIT_OK
