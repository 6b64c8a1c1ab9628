"""`netfusion sensor`: a sensor-unit agent for one camera of the scenario."""

from __future__ import annotations

import argparse

from netfusion.errors import ConfigError
from protocol.keys import default_unit_id
from sim.rigs import concrete
from sim.scenario import load_scenario


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from agents.io.zenoh_session import add_network_arguments, add_wait_argument

    parser.add_argument("camera", help="id of the scenario camera this unit owns")
    parser.add_argument("--scenario", metavar="FILE|NAME", help="scenario file or shipped name")
    parser.add_argument("--id", help="unit id (default: unit-CAMERA)")
    parser.add_argument(
        "--source", metavar="URL|DEVICE|FILE",
        help="where the pictures come from, overriding the scenario's camera: an http:// (MJPEG) "
        "or rtsp:// URL, a device (0, /dev/video0), a video file, or 'zenoh' (the sim's frames)",
    )
    parser.add_argument(
        "--stall-s", type=float, default=None, metavar="S",
        help="an OpenCV source silent this long is stalled: the unit refuses work (default 2; "
        "give more to a camera slower than 2 frames per second)",
    )
    add_wait_argument(parser)
    add_network_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from agents.cli import checked_id
    from agents.io.zenoh_session import install_signal_handlers, network_from_args
    from agents.sensor_agent import run_sensor
    from agents.sources.kinds import SourceKind, source_kind

    scenario = concrete(load_scenario(args.scenario))  # drawn views: the rig every process draws
    specs = {c.id: c for c in scenario.cameras}
    if args.camera not in specs:
        raise ConfigError(f"scenario {scenario.name!r} has no camera {args.camera!r} (has {sorted(specs)})")
    if args.stall_s is not None and not 0 < args.stall_s < float("inf"):
        raise ConfigError(f"--stall-s {args.stall_s}: give a positive number of seconds")
    rendered = scenario.backend == "pybullet"
    if args.source is not None and not rendered and source_kind(args.source) is not SourceKind.ZENOH:
        raise ConfigError(f"--source {args.source}: the {scenario.backend} sim's cameras give tracked "
                          "points, not pictures; a picture source needs a rendered scenario")
    if args.id is not None:
        checked_id(args.id, "--id")
    stop = install_signal_handlers()
    return run_sensor(
        specs[args.camera],
        network_from_args(args),
        stop,
        unit_id=args.id or default_unit_id(args.camera),
        tracking=scenario.tracking if rendered else None,
        source=args.source,
        stall_s=args.stall_s,
        markers=scenario.markers,
        named_target=scenario.target_hint is not None,
    )
