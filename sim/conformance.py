"""The conformance kit of robot adapters: checks that any `sim.contract.World` must pass.

Each check is a plain function that takes a world (it resets it first) and raises
`NonconformanceError` with what it saw; `check_lost_connection` takes a factory and a `cut` that
severs the adapter's link to its robot. `run_kit` runs them all and returns a report. The
checks move the robot by at most a few centimetres inside its own envelope, and never below
its start, so they are safe on a real arm in its workspace.

    python -m sim.conformance --scenario panda            # the shipped worlds
    python -m sim.conformance --world my_pkg.arm:make_world --scenario my_cell.yaml

`--world MODULE:CALLABLE` names a callable taking the scenario and returning the adapter;
`--cut MODULE:CALLABLE` a callable taking that adapter and breaking its link (pulling the
controller's network, stopping its simulator). Without `--world` the scenario's own world is
checked in this process and, for the lost connection, behind `sim.link.RemoteWorld`, whose
server process is killed.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import numpy as np

from protocol.robot import InsertCode, MoveRefusal
from sim.contract import MoveAnswer, World
from sim.envelope import SafetyEnvelope
from sim.ledger import AnswerLedger

ODOMETRY_MM = 0.05
"""How closely an accepted move's odometry must follow what it executed, and a still robot
its last position (a real arm's encoder noise is far below it)."""
PROBE_MM = 10.0
"""The length of the kit's moves (shorter where the envelope's step is)."""

WorldFactory = Callable[[], World]


class NonconformanceError(AssertionError):
    """An adapter broke the contract: the message says where."""


def _require(ok: bool, what: str) -> None:
    if not ok:
        raise NonconformanceError(what)


class Clock:
    """The command times of a check (the caller's clock of `World.move`)."""

    def __init__(self, envelope: SafetyEnvelope) -> None:
        self.period_s = 1.0 / envelope.max_rate_hz
        self.now_s = self._real_s = time.monotonic()

    def later(self, by_s: float | None = None) -> float:
        """A time `by_s` after the last; by default three periods plus the real time since the
        last default one (a robot may count its rate from the real end of a move)."""
        if by_s is not None:
            self.now_s += by_s
            return self.now_s
        real = time.monotonic()
        self.now_s += real - self._real_s + 3 * self.period_s
        self._real_s = real
        return self.now_s


def _tcp(world: World) -> np.ndarray:
    return np.asarray(world.state().tcp_mm, dtype=float)


def _probe(world: World, axis: int = 0) -> np.ndarray:
    """A short move along an axis, towards the middle of the workspace box."""
    env, here = world.envelope, _tcp(world)
    middle = (np.asarray(env.workspace_min_mm) + np.asarray(env.workspace_max_mm)) / 2
    d = np.zeros(3)
    d[axis] = min(PROBE_MM, env.max_step_mm / 2) * (1.0 if middle[axis] >= here[axis] else -1.0)
    return d


def _still(world: World, here: np.ndarray, what: str) -> None:
    moved = float(np.linalg.norm(_tcp(world) - here))
    _require(moved <= ODOMETRY_MM, f"{what}, yet the robot moved {moved:.3f} mm")


def _refused(out: MoveAnswer, code: MoveRefusal, what: str) -> None:
    _require(not out.accepted and out.refusal is code,
             f"{what}: want a {code.value} refusal, got {out}")
    _require(bool(out.reason), f"{what}: a refusal must say why")
    _require(out.executed_mm == (0.0, 0.0, 0.0), f"{what}: a refusal executed {out.executed_mm}")


def check_contract(world: World) -> None:
    """The protocol's members, a state that agrees with the start, an envelope that holds it."""
    _require(isinstance(world, World), f"{type(world).__name__} lacks members of sim.contract.World")
    _require(isinstance(world.envelope, SafetyEnvelope), "envelope must be a SafetyEnvelope")
    truth = world.reset()
    state = world.state()
    _require(state.world_id == truth.world_id, "state and truth name different worlds")
    _require(state.linked and not state.stopped, f"a fresh world must take commands: {state}")
    _require(world.envelope.contains(state.tcp_mm), f"the start {state.tcp_mm} is outside the envelope")
    gap = float(np.linalg.norm(np.subtract(state.tcp_mm, truth.tool_mm)))
    _require(gap <= ODOMETRY_MM, f"odometry and truth differ by {gap:.3f} mm at the start")
    again = world.reset()
    _require(again.world_id != truth.world_id, "a reset must give a new world id")


def check_moves_report_execution(world: World) -> None:
    """Moves in the base frame: each executed displacement and odometry as commanded."""
    world.reset()
    clock = Clock(world.envelope)
    for axis in (0, 1, 2):
        here, d = _tcp(world), _probe(world, axis)
        out = world.move(tuple(d), now_s=clock.later())
        _require(out.accepted and out.refusal is None, f"move {d.tolist()} refused: {out}")
        err = float(np.linalg.norm(np.subtract(out.executed_mm, d)))
        _require(err <= ODOMETRY_MM, f"move {d.tolist()} executed {out.executed_mm} ({err:.3f} mm off)")
        odo = float(np.linalg.norm(np.subtract(out.tcp_mm, here + d)))
        _require(odo <= ODOMETRY_MM, f"move {d.tolist()}: odometry {out.tcp_mm} is {odo:.3f} mm off")
        state = float(np.linalg.norm(_tcp(world) - np.asarray(out.tcp_mm)))
        _require(state <= ODOMETRY_MM, f"state() disagrees with the move's odometry by {state:.3f} mm")


def check_refusals_at_the_envelope(world: World) -> None:
    """A step too long, a goal outside the box (where one step reaches it), and a move that is
    no finite 3-vector: each refused with LIMITS, nothing moved; bad insertions REFUSED."""
    world.reset()
    clock, env, here = Clock(world.envelope), world.envelope, _tcp(world)
    too_long = (env.max_step_mm / np.sqrt(3) + 1.0,) * 3
    bad: list[tuple[object, str]] = [(too_long, "a step longer than the limit"),
                                     ((float("nan"), 0.0, 0.0), "a NaN step"),
                                     ("up", "a step that is not numeric"),
                                     ((1.0, 2.0), "a step of two numbers")]
    lo, hi = np.asarray(env.workspace_min_mm), np.asarray(env.workspace_max_mm)
    gaps = np.concatenate([here - lo, hi - here])  # to each face: -x, -y, -z, +x, +y, +z
    face = int(np.argmin(gaps))
    if gaps[face] + 1.0 <= env.max_step_mm:
        out_of_box = np.zeros(3)
        out_of_box[face % 3] = (gaps[face] + 1.0) * (-1.0 if face < 3 else 1.0)
        bad.append((tuple(out_of_box), "a step ending 1 mm outside the workspace box"))
    for move, what in bad:
        out = world.move(move, now_s=clock.later())
        _refused(out, MoveRefusal.LIMITS, what)
        _still(world, here, f"{what} was refused")
    for depth, force in ((0.0, 20.0), (10.0, float("inf")), (here[2] - lo[2] + 1.0, 20.0)):
        ins = world.insert(depth_mm=depth, max_force_n=force)
        _require(ins.code is InsertCode.REFUSED and not ins.inserted and ins.depth_mm == 0.0,
                 f"insertion by {depth} mm at {force} N: want REFUSED, got {ins}")
        _still(world, here, "a bad insertion was refused")


def check_rate_limit(world: World) -> None:
    """A move too soon after the last is refused with RATE and how long to wait; after that
    wait the same move is taken."""
    world.reset()
    clock = Clock(world.envelope)
    d = _probe(world)
    started = time.monotonic()
    _require(world.move(tuple(d), now_s=clock.later()).accepted, "the first move was refused")
    took = time.monotonic() - started
    here = _tcp(world)
    out = world.move(tuple(-d), now_s=clock.later(0.25 * clock.period_s))
    _refused(out, MoveRefusal.RATE, "a move a quarter period after the last")
    _require(0.75 * clock.period_s - 1e-9 <= out.retry_after_s <= 0.75 * clock.period_s + took + 1e-3,
             f"retry_after_s {out.retry_after_s:.4f} s: want 3/4 of the {clock.period_s:.4f} s period "
             f"(plus the {took:.3f} s the move took, for a robot that counts from a move's end)")
    _still(world, here, "a move was refused as too soon")
    again = world.move(tuple(-d), now_s=clock.later(out.retry_after_s + 1e-6))
    _require(again.accepted, f"the move was refused after the wait it was given: {again}")


def check_idempotent_retries(world: World) -> None:
    """The command path (an answer ledger in front of the adapter, as the sim agent keeps):
    a command id sent again is answered as before and does not move the robot again; a
    command refused as too soon is not kept, so its retry runs."""
    world.reset()
    clock, ledger = Clock(world.envelope), AnswerLedger[MoveAnswer](60.0)
    d, here = _probe(world), _tcp(world)

    def send(command_id: str, move: np.ndarray, now_s: float) -> tuple[MoveAnswer, bool]:
        return ledger.once(command_id, now_s, lambda: world.move(tuple(move), now_s=now_s),
                           executed=lambda a: a.accepted)

    first, ran = send("c1", d, clock.later())
    _require(ran and first.accepted, f"the first command was not executed: {first}")
    too_soon, _ = send("c2", -d, clock.later(0.25 * clock.period_s))
    _refused(too_soon, MoveRefusal.RATE, "a new command a quarter period after the last")
    for _ in range(2):
        retry, ran = send("c1", d, clock.later())
        _require(not ran and retry == first, "a repeated command id was executed again")
    moved = _tcp(world) - here
    _require(float(np.linalg.norm(moved - d)) <= ODOMETRY_MM,
             f"three sends of one command moved the robot {moved.round(3).tolist()} mm, want {d.tolist()}")
    later, ran = send("c2", -d, clock.later(too_soon.retry_after_s + 1e-6))
    _require(ran and later.accepted, f"the retry of a command refused as too soon did not run: {later}")
    _require(float(np.linalg.norm(_tcp(world) - here)) <= ODOMETRY_MM, "the robot is not back at its start")


def check_stop(world: World) -> None:
    """A stop halts the robot and keeps it halted (moves STOPPED, insertions REFUSED), is
    idempotent, and a reset clears it."""
    world.reset()
    clock = Clock(world.envelope)
    d = _probe(world)
    _require(world.move(tuple(d), now_s=clock.later()).accepted, "a move before the stop was refused")
    here = _tcp(world)
    state = world.stop("conformance check")
    _require(state.stopped and bool(state.reason), f"stop() answered {state}")
    for _ in range(2):
        _refused(world.move(tuple(-d), now_s=clock.later()), MoveRefusal.STOPPED, "a move after the stop")
    ins = world.insert(depth_mm=1.0, max_force_n=1.0)
    _require(ins.code is InsertCode.REFUSED, f"an insertion after the stop: want REFUSED, got {ins}")
    _require(world.stop("again").stopped and world.state().stopped, "a second stop un-stopped the robot")
    _still(world, here, "the robot was stopped")
    world.reset()
    _require(not world.state().stopped, "a reset did not clear the stop")
    _require(world.move(tuple(d), now_s=clock.later()).accepted, "a move after the reset was refused")


def check_lost_connection(make: WorldFactory, cut: Callable[[World], None]) -> None:
    """Once the link to the robot is cut, nothing raises: moves are refused with LINK (no
    executed displacement), insertions are refused, the state says unlinked, a reset raises
    ValueError; closing still works."""
    world = make()
    try:
        world.reset()
        clock = Clock(world.envelope)
        d = _probe(world)
        _require(world.move(tuple(d), now_s=clock.later()).accepted, "a move before the cut was refused")
        cut(world)
        for _ in range(2):
            _refused(world.move(tuple(-d), now_s=clock.later()), MoveRefusal.LINK, "a move after the cut")
        ins = world.insert(depth_mm=1.0, max_force_n=1.0)
        _require(ins.code is InsertCode.REFUSED, f"an insertion after the cut: want REFUSED, got {ins}")
        state = world.state()
        _require(not state.linked and state.reason, f"state() after the cut: {state}")
        _require(not world.stop("after the cut").linked, "stop() after the cut claims a link")
        try:
            world.reset()
        except ValueError:
            pass
        else:
            raise NonconformanceError("a reset after the cut did not raise ValueError")
    finally:
        world.close()


WORLD_CHECKS: tuple[Callable[[World], None], ...] = (
    check_contract,
    check_moves_report_execution,
    check_refusals_at_the_envelope,
    check_rate_limit,
    check_idempotent_retries,
    check_stop,
)


@dataclass(frozen=True)
class Verdict:
    check: str
    passed: bool
    detail: str
    seconds: float


def run_kit(make: WorldFactory, cut: Callable[[World], None] | None = None,
            linked: WorldFactory | None = None) -> list[Verdict]:
    """Every check on one world from `make`; the lost connection on a fresh one, with `cut`,
    from `linked` when given (a linked copy of an in-process world), else from `make`."""
    verdicts: list[Verdict] = []
    world = make()
    try:
        for check in WORLD_CHECKS:
            verdicts.append(_judge(check.__name__, partial(check, world)))
    finally:
        world.close()
    if cut is not None:
        verdicts.append(_judge("check_lost_connection",
                               partial(check_lost_connection, linked or make, cut)))
    return verdicts


def _judge(name: str, check: Callable[[], None]) -> Verdict:
    started = time.monotonic()
    try:
        check()
    except NonconformanceError as e:
        return Verdict(name, False, str(e), time.monotonic() - started)
    return Verdict(name, True, "", time.monotonic() - started)


def kill_server(world: World) -> None:
    """The cut of a `sim.link.RemoteWorld`: its world's process is killed."""
    pid = world.process.pid  # type: ignore[attr-defined]
    os.kill(pid, signal.SIGKILL)
    world.process.join(timeout=10)  # type: ignore[attr-defined]


def _load(spec: str) -> Callable[..., object]:
    module, _, name = spec.partition(":")
    if not module or not name:
        raise ValueError(f"want MODULE:CALLABLE, got {spec!r}")
    return getattr(importlib.import_module(module), name)


def main(argv: list[str] | None = None) -> int:
    """Run the kit and print one line per check; exit 0 when all pass, 1 when one fails."""
    from sim.link import RemoteWorld
    from sim.scenario import load_scenario
    from sim.worlds import make_world

    parser = argparse.ArgumentParser(prog="python -m sim.conformance", description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", help="scenario file or shipped name (default: default)")
    parser.add_argument("--world", metavar="MODULE:CALLABLE", help="the adapter: scenario -> World")
    parser.add_argument("--cut", metavar="MODULE:CALLABLE", help="breaks the adapter's link: World -> None")
    args = parser.parse_args(argv)
    try:
        scenario = load_scenario(args.scenario)
        factory = _load(args.world) if args.world else make_world
        cut = _load(args.cut) if args.cut else None
    except Exception as e:
        print(f"python -m sim.conformance: {e}", file=sys.stderr)
        return 2
    make = partial(factory, scenario)
    # The shipped worlds run in this process; their lost link is a RemoteWorld's, killed.
    linked = None if args.world else partial(RemoteWorld, make)
    verdicts = run_kit(make, cut or (None if args.world else kill_server), linked)  # type: ignore[arg-type]
    for v in verdicts:
        print(f"{'pass' if v.passed else 'FAIL'}  {v.check:32s} {v.seconds:6.2f} s  {v.detail}")
    if cut is None and args.world:
        print("skip  check_lost_connection            (no --cut)")
    return 0 if all(v.passed for v in verdicts) else 1


if __name__ == "__main__":
    sys.exit(main())
