"""`netfusion inject`: apply a fault to a running cell, at a camera or at a sensor unit.

    netfusion inject cam-xz noisy sigma_px=20      # the sim corrupts that camera's frames
    netfusion inject unit-cam-xz dead --level sensor   # the unit stops answering
    netfusion inject cam-xz clear

Camera-level faults are applied by the sim to images (rendered backend) or features (kinematic
backend); sensor-level faults by the unit to its measurements. Parameters are checked against the
fault registry before anything is sent (exit 2 lists the valid ones). The target answers: exit 0
when it applied the fault (printed with every parameter in force), 1 when it refused it (with its
reason code), 4 when no process took it within --wait seconds, 3 when there is no router.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from typing import TYPE_CHECKING

from agents.cli import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, EXIT_UNTAKEN
from netfusion.errors import ConfigError
from protocol import (
    CameraFault,
    FaultAck,
    FaultError,
    FaultKind,
    FaultLevel,
    ProtocolError,
    SensorFault,
    Stamper,
    fault_params,
)

if TYPE_CHECKING:
    import zenoh

    from protocol import Keys

KINDS = ", ".join(k.value for k in FaultKind)
ASK_AGAIN_S = 0.1  # pause between asks that no process answered
ASK_AT_MOST_S = 10.0
"""The longest one ask waits: a query's timeout must be finite (Zenoh refuses `--wait inf`'s),
and an ask that times out is asked again until the deadline."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from agents.io.zenoh_session import add_network_arguments

    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = (__doc__ or "").split("\n", 1)[1]
    parser.add_argument("target", help="camera id (camera level) or unit id (sensor level)")
    parser.add_argument("fault", help=f"one of: {KINDS}")
    parser.add_argument("params", nargs="*", metavar="NAME=VALUE", help="numeric fault parameters")
    parser.add_argument("--level", choices=("camera", "sensor"), default="camera",
                        help="where the fault applies: at the camera, in the sim's images or "
                        "features (default), or at the sensor unit, in its measurements")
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


def checked_params(fault: str, items: list[str], level: str) -> dict[str, float]:
    """The parameters as given, checked against the fault registry before anything is sent (a
    camera's level, image or features, is the cell's: the target checks that); ConfigError
    names the valid parameters with their units, ranges and defaults."""
    params = parse_params(items)
    try:
        fault_params(fault, params, FaultLevel.UNIT if level == "sensor" else None)
    except FaultError as e:
        raise ConfigError(e.reason) from None
    return params


def fault_message(keys: Keys, stamper: Stamper, target: str, fault: str, items: list[str],
                  level: str) -> tuple[str, CameraFault | SensorFault]:
    """The key and the checked fault message for a camera (level "camera") or a unit ("sensor");
    ConfigError says what is wrong before anything is sent."""
    params = checked_params(fault, items, level)
    try:
        if level == "camera":
            return keys.cam_fault(target), stamper.make(
                CameraFault, camera_id=target, fault=fault, params=params)
        return keys.sensor_fault(target), stamper.make(
            SensorFault, unit_id=target, fault=fault, params=params)
    except ProtocolError as e:
        raise ConfigError(f"bad fault: {e.reason} (faults: {KINDS})") from None


def ask_fault(session: zenoh.Session, keys: Keys, sender: str, key: str,
              msg: CameraFault | SensorFault, wait_s: float) -> list[tuple[str, FaultAck]]:
    """The confirmed exchange: ask the target until one answers or `wait_s` passes; every
    (replying key, FaultAck). Each ask is published as a QueryLog under the sender's id."""
    from agents.io.runtime import AgentIO

    io = AgentIO(session, keys, "inject", sender)
    deadline = time.monotonic() + wait_s
    try:
        # A query that no queryable matches ends at once with no answer: the target may still
        # be starting (a cell just up), so ask again until one answers or the deadline passes.
        while not (answers := io.ask(
                key, msg, FaultAck, timeout_s=min(max(deadline - time.monotonic(), 0.05), ASK_AT_MOST_S),
                topic="fault")):
            if time.monotonic() >= deadline:
                break
            time.sleep(ASK_AGAIN_S)
    finally:
        io.close()
    return answers


def confirmed(session: zenoh.Session, keys: Keys, sender: str, key: str,
              msg: CameraFault | SensorFault, wait_s: float) -> int:
    """Ask the target to apply the fault and print its answer (the exchange is published as a
    QueryLog, so a recording holds it); the exit code says applied, refused or untaken."""
    answers = ask_fault(session, keys, sender, key, msg, wait_s)
    if not answers:
        print(f"netfusion inject: no process took {msg.fault} on {key} within {wait_s:g} s")
        return EXIT_UNTAKEN
    code = EXIT_OK
    for _, ack in answers:
        if ack.applied:
            print(f"applied {ack.fault} {ack.params} at {ack.target} ({ack.level} level)")
        else:
            print(f"refused {ack.fault} at {ack.target} ({ack.level} level): {ack.code}: {ack.reason}")
            code = EXIT_FAILED
    return code


def run(args: argparse.Namespace) -> int:
    from agents.io.zenoh_session import install_signal_handlers, network_from_args, open_session

    net = network_from_args(args)
    keys = net.keys
    key, msg = fault_message(keys, Stamper(args.id), args.target, args.fault, args.params, args.level)
    stop = install_signal_handlers()
    # The opening gives up after --wait (NoRouterError: exit 3), also when the router refuses
    # our credentials, and at once on SIGTERM/SIGINT.
    with open_session(net) as session:
        print(f"netfusion inject: via {', '.join(net.connect)}")
        # The exchange runs beside this thread, so a signal ends the verb at once.
        result: list[int | BaseException] = []

        def ask() -> None:
            try:
                result.append(confirmed(session, keys, args.id, key, msg, args.wait))
            except BaseException as e:  # handed to the main thread, which raises it
                result.append(e)

        asker = threading.Thread(target=ask, daemon=True)
        asker.start()
        while asker.is_alive():
            if stop.wait(0.02):
                print("netfusion inject: interrupted", file=sys.stderr)
                return EXIT_INTERRUPTED
        if isinstance(result[0], BaseException):
            raise result[0]
        return result[0]
