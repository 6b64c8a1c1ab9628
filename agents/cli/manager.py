"""`netfusion manager`: the fusion unit; tenders contracts and drives the robot to the target."""

from __future__ import annotations

import argparse

from sim.rigs import concrete
from sim.scenario import load_scenario


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from agents.io.zenoh_session import add_network_arguments, add_wait_argument

    parser.add_argument("--scenario", metavar="FILE|NAME", help="scenario file or shipped name")
    parser.add_argument("--id", default="manager", help="manager id (default manager)")
    parser.add_argument("--task", default="task-1", help="task id (default task-1)")
    parser.add_argument(
        "--tasks",
        metavar="FILE",
        help="run the tasks of a JSON list in turn, each [{task_id, seed, start_mm, target_mm}] "
        "after resetting the robot to its set-up (a fresh world); --task is then not used",
    )
    parser.add_argument(
        "--standby",
        nargs="?",
        const="manager",
        metavar="ACTIVE_ID",
        help="stand by for the active manager ACTIVE_ID (default manager; give this one another "
        "--id): follow its task, its servo rebuilt from the fusion steps it publishes, and take "
        "the task over within a second of its liveliness loss, in the task's next term (the robot "
        "and the units then refuse the old one), continuing where it stopped: no move lost or "
        "made twice, no test move made again",
    )
    add_wait_argument(parser)
    add_network_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from agents.cli import checked_id
    from agents.io.zenoh_session import install_signal_handlers, network_from_args
    from agents.manager_agent import load_tasks, run_manager
    from netfusion.errors import ConfigError

    checked_id(args.id, "--id")
    checked_id(args.task, "--task")
    if args.standby is not None:
        checked_id(args.standby, "--standby")
        if args.tasks is not None:
            raise ConfigError("--standby takes over the task of the manager it stands by for; "
                              "--tasks is for a manager that runs its own")
    scenario = concrete(load_scenario(args.scenario))  # drawn views: the rig every process draws
    tasks = None if args.tasks is None else load_tasks(args.tasks)
    stop = install_signal_handlers()
    if args.standby is not None and args.standby == args.id:
        raise ConfigError(f"--standby {args.standby}: a standby needs an --id of its own")
    return run_manager(
        scenario, network_from_args(args), stop, manager_id=args.id, task_id=args.task, tasks=tasks,
        standby_of=args.standby,
    )
