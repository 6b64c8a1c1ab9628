"""`netfusion secure init DIR`: a secure profile for a cell that spans machines.

    netfusion secure init profile --host 10.0.0.5 --tls --mutual --scenario S
    netfusion router  --zenoh-config profile/router.json5
    netfusion manager --zenoh-config profile/manager.json5 --scenario S
    netfusion sensor CAM --zenoh-config profile/sensor.unit-CAM.json5 --scenario S

Writes a router configuration (credentials dictionary, deny-by-default access control generated
from the cell's key rules, size limits, TLS certificate) and one client configuration per
identity: one per role (manager, sim, recorder, inject, watch, view) and one per sensor unit (the units
of --scenario's cameras and every --unit; with none, one `sensor` identity that every unit
shares), each with its own user and password; with --tls a fresh certificate authority signs
the router's certificate, and with --mutual every identity also gets a client certificate whose
common name is the identity. Copy each identity's file (and the CA and its own key pair) to its
machine only.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from agents.cli import EXIT_OK


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = (__doc__ or "").split("\n", 1)[1]
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    init = sub.add_parser("init", help="write a new profile (passwords, ACL, certificates)")
    init.add_argument("dir", type=Path, help="folder to write the profile into")
    init.add_argument("--root", default="nf", help="key-expression root of the cell (default nf)")
    init.add_argument(
        "--host", default="127.0.0.1", help="router address the clients connect to (default 127.0.0.1)"
    )
    init.add_argument("--port", type=int, default=7447, help="router port (default 7447)")
    init.add_argument("--bind", help="address the router listens on (default: --host)")
    init.add_argument("--tls", action="store_true", help="TLS links with a self-made CA")
    init.add_argument(
        "--mutual", action="store_true", help="mutual TLS: clients present role certificates"
    )
    init.add_argument("--overwrite", action="store_true", help="replace an existing profile")
    init.add_argument(
        "--scenario", help="an identity for the sensor unit of each of this scenario's cameras"
    )
    init.add_argument(
        "--unit", action="append", default=[], metavar="ID", help="an identity for unit ID (repeatable)"
    )


def run(args: argparse.Namespace) -> int:
    from agents.cell.security import ProfileOptions, write_profile
    from protocol.keys import default_unit_id

    units = list(args.unit)
    if args.scenario is not None:
        from sim.rigs import concrete
        from sim.scenario import load_scenario

        cameras = concrete(load_scenario(args.scenario)).cameras
        units += [u for u in (default_unit_id(c.id) for c in cameras) if u not in units]
    opts = ProfileOptions(
        units=tuple(units),
        root=args.root,
        host=args.host,
        port=args.port,
        tls=args.tls,
        mutual=args.mutual,
        bind=args.bind,
    )
    profile = write_profile(args.dir, opts, overwrite=args.overwrite)
    print(f"netfusion secure: router config {profile.router}")
    for role, path in profile.roles.items():
        print(f"netfusion secure: {role:9s} config {path}")
    return EXIT_OK
