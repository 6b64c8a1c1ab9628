"""`netfusion sim`: the simulated world (robot, target, cameras) as a process of the cell."""

from __future__ import annotations

import argparse

from sim.rigs import concrete
from sim.scenario import load_scenario


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from agents.io.zenoh_session import add_network_arguments, add_wait_argument

    parser.add_argument(
        "--scenario", metavar="FILE|NAME", help="scenario file or shipped name (default: default)"
    )
    parser.add_argument("--id", default="sim", help="agent id (default sim)")
    parser.add_argument("--frame-rate", type=float, default=20.0,
                        help="frames per second per camera of a kinematic scenario (default 20); a "
                        "rendered one renders at its render.idle_rate_hz while idle")
    parser.add_argument(
        "--http-cameras", type=int, metavar="PORT", nargs="?", const=0,
        help="also serve each rendered view as an HTTP MJPEG stream on 127.0.0.1:PORT "
        "(http://127.0.0.1:PORT/CAMERA.mjpg; no PORT: a free one; the log names the URLs)",
    )
    add_wait_argument(parser)
    add_network_arguments(parser)


def run(args: argparse.Namespace) -> int:
    import math

    from agents.cli import checked_id
    from agents.io.zenoh_session import install_signal_handlers, network_from_args
    from agents.sim_agent import run_sim
    from netfusion.errors import ConfigError

    checked_id(args.id, "--id")
    if not (math.isfinite(args.frame_rate) and args.frame_rate > 0):
        raise ConfigError(f"--frame-rate must be above 0 frames per second, got {args.frame_rate}")
    if args.http_cameras is not None and not 0 <= args.http_cameras <= 65535:
        raise ConfigError(f"--http-cameras must be a TCP port from 0 (a free one) to 65535, "
                          f"got {args.http_cameras}")
    stop = install_signal_handlers()
    return run_sim(
        concrete(load_scenario(args.scenario)),  # drawn views: the rig every process draws
        network_from_args(args),
        stop,
        agent_id=args.id,
        frame_rate_hz=args.frame_rate,
        http_port=args.http_cameras,
    )
