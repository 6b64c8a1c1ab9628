"""`netfusion inject`: apply a fault to a running cell, at a camera or at a sensor unit.

    netfusion inject cam-xz noisy sigma_px=20      # the sim corrupts that camera's frames
    netfusion inject unit-cam-xz dead --level sensor   # the unit stops answering
    netfusion inject cam-xz clear

Camera-level faults are applied by the sim to images (rendered backend) or features (kinematic
backend); sensor-level faults by the unit to its measurements. Exit code 3 when nothing in the
cell listens for that fault within --wait seconds.
"""

from __future__ import annotations

import argparse
import sys
import time

from netfusion.cli import EXIT_INTERRUPTED, EXIT_OK, EXIT_RUNTIME
from netfusion.errors import ConfigError
from protocol import CameraFault, FaultKind, ProtocolError, SensorFault, Stamper
from protocol.codec import encode

KINDS = ", ".join(k.value for k in FaultKind)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from agents.zenoh_session import add_network_arguments

    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = (__doc__ or "").split("\n", 1)[1]
    parser.add_argument("target", help="camera id (camera level) or unit id (sensor level)")
    parser.add_argument("fault", help=f"one of: {KINDS}")
    parser.add_argument("params", nargs="*", metavar="NAME=VALUE", help="numeric fault parameters")
    parser.add_argument("--level", choices=("camera", "sensor"), default="camera")
    parser.add_argument(
        "--wait",
        type=float,
        default=5.0,
        metavar="S",
        help="seconds to wait for the router, then as long for a listener (default 5)",
    )
    parser.add_argument("--id", default="inject", help="sender id (default inject)")
    add_network_arguments(parser)


def parse_params(items: list[str]) -> dict[str, float]:
    params: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            params[name] = float(value)
        except ValueError:
            sep = ""
        if not sep or not name:
            raise ConfigError(f"fault parameter {item!r} is not NAME=NUMBER")
    return params


def run(args: argparse.Namespace) -> int:
    from agents.zenoh_session import install_signal_handlers, network_from_args, open_session

    net = network_from_args(args)
    keys = net.keys
    stamper = Stamper(args.id)
    try:
        if args.level == "camera":
            key = keys.cam_fault(args.target)
            msg = stamper.make(
                CameraFault, camera_id=args.target, fault=args.fault, params=parse_params(args.params)
            )
        else:
            key = keys.sensor_fault(args.target)
            msg = stamper.make(
                SensorFault, unit_id=args.target, fault=args.fault, params=parse_params(args.params)
            )
    except ProtocolError as e:
        raise ConfigError(f"bad fault: {e.reason} (faults: {KINDS})") from None
    stop = install_signal_handlers()
    # The opening gives up after --wait (NoRouterError: exit 3), also when the router refuses
    # our credentials, and at once on SIGTERM/SIGINT.
    with open_session(net) as session:
        publisher = session.declare_publisher(key)
        deadline = time.monotonic() + args.wait
        while not publisher.matching_status.matching and time.monotonic() < deadline:
            if stop.wait(0.02):
                print("netfusion inject: interrupted", file=sys.stderr)
                return EXIT_INTERRUPTED
        if not publisher.matching_status.matching:
            print(f"netfusion inject: nothing in the cell at {net.where()} listens on {key}")
            return EXIT_RUNTIME
        publisher.put(encode(msg))
        stop.wait(0.1)  # let the sample leave before the session closes
        publisher.undeclare()
    print(f"injected {args.fault} {dict(msg.params)} on {key} via {', '.join(net.connect)}")
    return EXIT_OK
