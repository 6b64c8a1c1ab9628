"""The robot adapter kit (sim.conformance) on the kinematic world, the Puma and the Panda; the
lost connection behind a real link (sim.link: a world in a child process, killed or frozen);
and adapters with a flaw, which the kit must catch."""

from __future__ import annotations

import os
import signal
from functools import partial

import numpy as np
import pytest

from protocol.robot import MoveRefusal
from sim import conformance
from sim.contract import MoveAnswer, RobotState
from sim.kinematic import KinematicWorld
from sim.ledger import AnswerLedger
from sim.link import RemoteWorld
from sim.scenario import load_scenario
from sim.worlds import make_world

SCENARIOS = {"kinematic": "default", "puma": "pybullet", "panda": "panda"}


def _passed(verdicts: list[conformance.Verdict]) -> None:
    failed = [f"{v.check}: {v.detail}" for v in verdicts if not v.passed]
    assert not failed, failed


@pytest.mark.parametrize("world", list(SCENARIOS))
def test_every_world_passes_the_kit(world: str) -> None:
    verdicts = conformance.run_kit(partial(make_world, load_scenario(SCENARIOS[world])))
    assert [v.check for v in verdicts] == [c.__name__ for c in conformance.WORLD_CHECKS]
    _passed(verdicts)


@pytest.mark.cell
def test_a_world_behind_a_link_passes_the_kit_and_survives_losing_it() -> None:
    """The linked world keeps the whole contract; once its process is killed, its commands are
    refused with the LINK code and nothing raises."""
    make = partial(RemoteWorld, partial(make_world, load_scenario("default")))
    _passed(conformance.run_kit(make, conformance.kill_server))


@pytest.mark.cell
def test_the_panda_behind_a_link_survives_losing_it() -> None:
    make = partial(RemoteWorld, partial(make_world, load_scenario("panda")))
    conformance.check_lost_connection(make, conformance.kill_server)


@pytest.mark.cell
def test_a_frozen_controller_is_a_lost_link_after_the_timeout() -> None:
    """A controller that stops answering (its process stopped) is a lost link once the call's
    timeout passes: the move is refused with LINK, not waited for."""
    world = RemoteWorld(partial(make_world, load_scenario("default")), timeout_s=0.5)
    pid = world.process.pid
    try:
        os.kill(pid, signal.SIGSTOP)
        out = world.move((1.0, 0.0, 0.0), now_s=1e6)
        assert out.refusal is MoveRefusal.LINK and "no answer within 0.5 s" in out.reason, out
        assert not world.state().linked
    finally:
        os.kill(pid, signal.SIGCONT)
        world.close()
    assert not world.process.is_alive()


class IgnoresStop(KinematicWorld):
    """A flawed adapter: says it stopped, keeps moving."""

    def stop(self, reason: str = "stopped") -> RobotState:
        return RobotState(self.world_id, tuple(self.tcp), (), True, reason)


class NoRateLimit(KinematicWorld):
    """A flawed adapter: takes commands at any rate."""

    def move(self, displacement_mm: object, *, now_s: float) -> MoveAnswer:
        self._last_move_s = -np.inf
        return super().move(displacement_mm, now_s=now_s)


class ReportsTheCommand(KinematicWorld):
    """A flawed adapter: moves 10 % short but reports the commanded displacement."""

    def move(self, displacement_mm: object, *, now_s: float) -> MoveAnswer:
        out = super().move(displacement_mm, now_s=now_s)
        if out.accepted:
            self.tcp = self.tcp - 0.1 * np.asarray(out.executed_mm)
        return out


@pytest.mark.parametrize("flawed, check", [
    (IgnoresStop, "check_stop"),
    (NoRateLimit, "check_rate_limit"),
    (ReportsTheCommand, "check_moves_report_execution"),
])
def test_the_kit_catches_a_flawed_adapter(flawed: type[KinematicWorld], check: str) -> None:
    verdicts = {v.check: v for v in conformance.run_kit(partial(flawed, load_scenario("default")))}
    assert not verdicts[check].passed and verdicts[check].detail, verdicts[check]


def test_the_command_line_runs_the_kit(capsys: pytest.CaptureFixture[str]) -> None:
    assert conformance.main(["--world", "sim.kinematic:KinematicWorld"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [ln.split()[0] for ln in lines] == ["pass"] * len(conformance.WORLD_CHECKS) + ["skip"]
    assert conformance.main(["--world", "tests.sim.test_conformance:IgnoresStop"]) == 1
    assert conformance.main(["--world", "nowhere"]) == 2


def test_the_ledger_forgets_answers_after_their_window() -> None:
    ledger = AnswerLedger[str](keep_s=10.0)
    ran: list[str] = []
    assert ledger.once("a", 0.0, lambda: ran.append("a") or "done") == ("done", True)
    assert ledger.once("a", 9.9, lambda: ran.append("a") or "again") == ("done", False)
    assert ledger.once("b", 5.0, lambda: "refused", executed=lambda _: False) == ("refused", True)
    assert len(ledger) == 1  # a command that did nothing is not kept
    assert ledger.once("a", 10.0, lambda: ran.append("a") or "again") == ("again", True)
    assert ran == ["a", "a"]
    with pytest.raises(ValueError, match="keep_s must be positive"):
        AnswerLedger(0.0)
