"""`netfusion secure init DIR`: a secure profile for a cell that spans machines.

    netfusion secure init profile --host 10.0.0.5 --tls --mutual
    netfusion router  --zenoh-config profile/router.json5
    netfusion manager --zenoh-config profile/manager.json5 --scenario ...

Writes a router configuration (credentials dictionary, deny-by-default access control, TLS
certificate) and one client configuration per role (manager, sensor, sim, recorder, inject, view),
each with its own user and password; with --tls a fresh certificate authority signs the
router's certificate, and with --mutual every role also gets a client certificate whose common
name is its role. Copy each role's file (and the CA and its own key pair) to its machine only.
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


def run(args: argparse.Namespace) -> int:
    from agents.cell.security import ProfileOptions, write_profile

    opts = ProfileOptions(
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
