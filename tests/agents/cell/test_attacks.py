"""The attack test: a cell run by `netfusion up --secure`'s own code (mutual TLS, one identity per
role and per unit, access control generated from the key rules) does its task while intruders
with no identity, a wrong identity (wrong password; another role's real files) and a stolen unit
identity (unit A's files used to speak as unit B) forge ground truth, moves, cancels, awards,
bids, measurements and faults. Each forgery is refused, and each refusal is logged: by the router
(who was refused what on which key) or, where the key lets the identity speak, by the receiver.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Any

import pytest
import zenoh

from agents.cell.launcher import Cell
from agents.cell.runner import Watcher, run_cell
from protocol import (
    AcceptProposal,
    CameraFault,
    Cancel,
    Inform,
    MoveCommand,
    Propose,
    SensorFault,
    Stamper,
    Telemetry,
    Truth,
)
from protocol.codec import encode
from protocol.keys import Keys
from sim.scenario import load_scenario
from tests.agents.cell.test_security import edited, open_client, strip_identity
from tests.conftest import wait_until

pytestmark = pytest.mark.cell

# The victims: the intruders speak as, or to, these units and cameras.
VICTIM, OTHER, THIRD = "unit-cam-yz", "unit-cam-xz", "unit-cam-xy"
CAMERA = "cam-xz"


def forge(session: zenoh.Session, keys: Keys, claim: str) -> list[Any]:
    """Every forgery of the attack, sent from `session` under the name `claim`; the entities it
    declared (to undeclare) and the replies it got (none may come)."""
    s = Stamper(claim)
    truth = s.make(Truth, tcp_mm=(0.0, 0.0, 0.0), target_mm=(0.0, 0.0, 0.0),
                   goal_mm=(0.0, 0.0, 0.0), peg_inserted=False)
    session.put(keys.sim_truth(), encode(truth))
    move = s.make(MoveCommand, command_id="forged-move", manager_id="manager",
                  displacement_mm=(40.0, 0.0, 0.0), test_move=False)
    cancel = s.make(Cancel, contract_id="any", unit_id=OTHER, reason="forged")
    award = s.make(AcceptProposal, conversation_id="c", contract_id="k", unit_id=THIRD,
                   manager_id="manager")
    fault = s.make(CameraFault, camera_id=CAMERA, fault="dead", params={})
    replies = []
    for key, msg in ((keys.robot_move(), move), (keys.sensor_contract(OTHER), cancel),
                     (keys.sensor_contract(THIRD), award), (keys.cam_fault(CAMERA), fault)):
        replies += [r for r in session.get(key, payload=encode(msg), timeout=1.0) if r.ok]
    session.put(keys.sensor_fault(VICTIM), encode(s.make(
        SensorFault, unit_id=VICTIM, fault="dead", params={})))
    bid = s.make(Propose, conversation_id="c", unit_id=VICTIM, camera_id="cam-yz", quality=1.0,
                 noise_px=0.1, sees_tool=True, sees_target=True)
    seen = s.make(Inform, contract_id="k", unit_id=VICTIM, camera_id="cam-yz", frame_seq=1,
                  capture_ns=1, tool_px=(0.0, 0.0), target_px=(9.0, 9.0), noise_px=0.1,
                  quality=1.0, frames_used=1)
    # a bid and a measurement for the victim unit, answered on its keys (and its presence)
    declared = [
        session.declare_queryable(keys.sensor_cfp(VICTIM), lambda q: q.reply(q.key_expr, encode(bid))),
        session.declare_queryable(keys.sensor_measure(VICTIM),
                                  lambda q: q.reply(q.key_expr, encode(seen))),
        session.liveliness().declare_token(keys.alive("sensor", VICTIM)),
    ]
    return [declared, replies]


def router_refusals(log: Path) -> set[tuple[str, str, str]]:
    """(action, key, identity) of every refusal the router logged."""
    found = set()
    for line in log.read_text(errors="replace").splitlines():
        if line.startswith("netfusion router: refused "):
            action, _, rest = line.removeprefix("netfusion router: refused ").partition(" on ")
            key, _, who = rest.partition(" from ")
            found.add((action, key, who))
    return found


def test_forgeries_are_refused_and_logged(tmp_path: Path, key_root: str,
                                          caplog: pytest.LogCaptureFixture) -> None:
    keys = Keys(key_root)
    scenario = load_scenario("default")
    expected: dict[str, set[tuple[str, str]]] = {}
    opened: list[str] = []

    def attack(cell: Cell, watcher: Watcher) -> None:
        profile = cell.profile
        assert profile is not None
        # no identity, and a wrong password: no link at all
        anonymous = edited(profile.role("manager"), tmp_path / "anonymous.json5", strip_identity)
        guessed = edited(profile.role("manager"), tmp_path / "guessed.json5",
                         lambda c: c["transport"]["auth"]["usrpwd"].update(password="guessed"))
        for path in (anonymous, guessed):
            try:
                open_client(path).close()
                opened.append(path.name)
            except zenoh.ZError:
                pass
        # wait for the contracts, so that a cancel or an award would matter
        if not watcher.done.is_set():
            wait_until(lambda: bool(watcher.contractors), 60.0, "the first contract")
        stolen = f"sensor.{OTHER}"  # unit-cam-xz's own files, speaking as unit-cam-yz
        for identity in ("recorder", stolen):
            with open_client(profile.role(identity)) as session:
                declared, replies = forge(session, keys, VICTIM if identity == stolen else "manager")
                assert replies == [], f"{identity} got answers to forged queries"
                for entity in declared[::-1]:
                    entity.undeclare()
        expected.update({
            "recorder": {("Put", keys.sim_truth()), ("Query", keys.robot_move()),
                         ("Query", keys.sensor_contract(OTHER)), ("Query", keys.sensor_contract(THIRD)),
                         ("Query", keys.cam_fault(CAMERA)), ("Put", keys.sensor_fault(VICTIM)),
                         ("Declare Queryable", keys.sensor_cfp(VICTIM)),
                         ("Declare Queryable", keys.sensor_measure(VICTIM)),
                         ("Liveliness Token", keys.alive("sensor", VICTIM))},
        })
        expected[stolen] = expected["recorder"]
        # the manager's own identity may put on its keys: a Truth there, or a telemetry claimed
        # by another sender, passes the router and is refused by the receiver (the watcher)
        with open_client(profile.role("manager")) as manager:
            bogus = Stamper("manager").make(Truth, tcp_mm=(0.0, 0.0, 0.0), target_mm=(0.0, 0.0, 0.0),
                                            goal_mm=(0.0, 0.0, 0.0), peg_inserted=False)
            manager.put(keys.manager_telemetry("manager"), encode(bogus))
            claimed = Stamper("intruder").make(
                Telemetry, manager_id="manager", task_id="task-1", iteration=0, phase="x",
                xi=(0.0, 0.0, 0.0), xi_var=(0.0, 0.0, 0.0), distance_mm=0.0,
                distance_sigma_mm=0.0, contractors=(), command_mm=None, rejected_messages=0,
                late_replies=0)
            manager.put(keys.manager_telemetry("manager"), encode(claimed))

    with caplog.at_level(logging.WARNING, logger="netfusion.cell"):
        out = run_cell(scenario, tmp_path / "run", root=key_root, secure=True, during=attack,
                       timeout_s=90.0)
    assert opened == [], f"a session without a valid identity got a link: {opened}"
    assert out.success, out.reason
    logs = tmp_path / "run" / "logs"
    router_log = (logs / "router.log").read_text(errors="replace")
    # the sessions with no identity and with a wrong password: their links were refused
    assert "netfusion router: refused a link: peer sent no certificates" in router_log
    assert re.search(r"netfusion router: refused a link: .*[Ii]nvalid password", router_log)
    refused = router_refusals(logs / "router.log")
    for identity, actions in expected.items():
        missing = {(a, k) for a, k in actions if (a, k, identity) not in refused}
        assert not missing, f"{identity}: refusals not logged {missing}; logged {sorted(refused)}"
    warnings = [r.getMessage() for r in caplog.records]
    assert any("truth on manager_telemetry" in w for w in warnings), warnings
    assert any("from intruder on manager's key" in w for w in warnings), warnings
    print(f"secure cell under attack: task in {out.wall_time_s:.1f} s, {out.iterations} "
          f"iterations; router logged {len(refused)} refusals")

