"""`netfusion router`: the cell's Zenoh router, run until SIGTERM or SIGINT.

While it runs, it is registered on this machine (see `agents.io.zenoh_session.cells_dir`), so
verbs started here without --connect find it.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from agents.cli import EXIT_OK
from agents.io.exposure import is_loopback, refusal, secured
from agents.io.zenoh_session import (
    CellEntry,
    add_network_arguments,
    cells_dir,
    connectable,
    install_signal_handlers,
    network_from_args,
    open_session,
    registered,
    router_config,
)
from netfusion.errors import ConfigError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_network_arguments(parser, router=True)
    parser.add_argument(
        "--credentials-file",
        type=Path,
        metavar="FILE",
        help="accept only clients whose user:password is a line of FILE",
    )
    parser.add_argument(
        "--insecure",
        action="store_true",
        help="listen beyond loopback on the open profile (anyone who reaches it can move the "
        "robot); without it such a router refuses to start (exit 2)",
    )
    parser.add_argument(
        "--log-refusals",
        action="store_true",
        help="log every message the access control refuses (identity, action, key; a flood once "
        "a second); costs the router a trace line per message it routes",
    )
    parser.add_argument(
        "--no-register",
        action="store_true",
        help="do not register on this machine for discovery (the launcher's cells: whoever "
        "started them registers them)",
    )


def run(args: argparse.Namespace) -> int:
    net = network_from_args(args, discover=False)
    if args.credentials_file is not None:
        net = net.model_copy(update={"credentials_file": args.credentials_file})
    if why := refusal(net.listen, secured(router_config(net)), args.insecure):
        raise ConfigError(why)
    if args.log_refusals:
        from agents.io.refusal_log import log_router_refusals

        log_router_refusals()
    stop = install_signal_handlers()
    entry = CellEntry(
        endpoint=connectable(net.listen[0]), root=net.root, pid=os.getpid(), started=time.time()
    )
    directory = None if args.no_register else cells_dir()
    with open_session(net, mode="router") as session, registered(entry, directory):
        print(
            f"netfusion router: listening on {', '.join(net.listen)} "
            f"(zid {session.zid()}, root {net.root!r})",
            flush=True,
        )
        if args.insecure and any(not is_loopback(e) for e in net.listen):
            print("netfusion router: WARNING: the open profile beyond loopback (--insecure): "
                  "anyone who reaches it can move the robot", flush=True)
        stop.wait()
    print("netfusion router: stopped", flush=True)
    return EXIT_OK
