"""`netfusion sensor`: a sensor-unit agent for one camera of the scenario."""

from __future__ import annotations

import argparse

from netfusion.errors import ConfigError
from sim.scenario import load_scenario


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from agents.io.zenoh_session import add_network_arguments, add_wait_argument

    parser.add_argument("camera", help="id of the scenario camera this unit owns")
    parser.add_argument("--scenario", metavar="FILE|NAME", help="scenario file or shipped name")
    parser.add_argument("--id", help="unit id (default: unit-CAMERA)")
    add_wait_argument(parser)
    add_network_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from agents.io.zenoh_session import install_signal_handlers, network_from_args
    from agents.sensor_agent import run_sensor

    scenario = load_scenario(args.scenario)
    specs = {c.id: c for c in scenario.cameras}
    if args.camera not in specs:
        raise ConfigError(f"scenario {scenario.name!r} has no camera {args.camera!r} (has {sorted(specs)})")
    stop = install_signal_handlers()
    return run_sensor(
        specs[args.camera],
        network_from_args(args),
        stop,
        unit_id=args.id or f"unit-{args.camera}",
        tracking=scenario.tracking if scenario.backend == "pybullet" else None,
        markers=scenario.markers,
    )
