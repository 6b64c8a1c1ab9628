"""The one table of what each key admits: kinds, the speaking side, size and rate."""

from __future__ import annotations

import pytest

from protocol.key_rules import RULES, RateGate, key_expr, refusal, size_refusal
from protocol.keys import LAYOUT, Keys
from protocol.registry import BY_KIND

K = Keys("nf")


def test_every_message_key_has_a_rule_of_known_kinds() -> None:
    assert set(RULES) == set(LAYOUT) - {"alive"}
    for rule in RULES.values():
        assert set(rule.kinds) | set(rule.replies) <= set(BY_KIND)
        assert len(rule.senders) == 1 or rule is RULES["log"]


@pytest.mark.parametrize(
    ("key", "kind", "sender", "reply", "why"),
    [
        (K.manager_telemetry("manager"), "truth", "sim", False, "kind truth on manager_telemetry"),
        (K.manager_result("manager"), "task_result", "intruder", False, "on manager's key"),
        (K.sim_truth(), "move_command", "manager", False, "kind move_command on sim_truth"),
        (K.robot_move(), "truth", "sim", False, "kind truth on robot_move"),
        (K.sensor_cfp("unit-a"), "propose", "unit-b", True, "propose from unit-b on unit-a's key"),
        (K.sensor_measure("unit-a"), "inform", "unit-b", True, "from unit-b on unit-a's key"),
        (K.sensor_contract("unit-a"), "propose", "manager", False, "kind propose on sensor_contract"),
        (K.cam_fault("cam0"), "sensor_fault", "inject", False, "kind sensor_fault on cam_fault"),
        ("nf/elsewhere", "truth", "sim", False, "no key of the cell's layout"),
    ],
)
def test_a_message_off_its_key_is_refused_with_a_reason(
    key: str, kind: str, sender: str, reply: bool, why: str
) -> None:
    assert why in refusal(K, key, kind, sender, reply=reply)


@pytest.mark.parametrize(
    ("key", "kind", "sender", "reply"),
    [
        (K.manager_telemetry("manager"), "telemetry", "manager", False),
        (K.sim_truth(), "truth", "sim", False),
        (K.sensor_cfp("unit-a"), "cfp", "manager", False),
        (K.sensor_cfp("unit-a"), "refuse", "unit-a", True),
        (K.sensor_contract("unit-a"), "cancel", "manager", False),
        (K.robot_move(), "move_result", "sim", True),
        (K.log("inject", "fault"), "query_log", "inject", False),
    ],
)
def test_what_the_cell_sends_is_admitted(key: str, kind: str, sender: str, reply: bool) -> None:
    assert refusal(K, key, kind, sender, reply=reply) == ""


def test_size_limit_per_key() -> None:
    assert size_refusal(K, K.sim_truth(), 1000) == ""
    assert "limit" in size_refusal(K, K.sim_truth(), RULES["sim_truth"].max_bytes + 1)
    assert size_refusal(K, K.robot_move(), 900_000) == ""  # a long reason is cut, not refused
    assert size_refusal(K, K.cam_frame("c"), 2_000_000) == ""


def test_rate_gate_allows_a_burst_then_the_rate_per_key() -> None:
    gate = RateGate(K)
    key, rate = K.cam_fault("c"), RULES["cam_fault"].max_per_s
    taken = sum(gate.admit(key, 0.0) == "" for _ in range(int(rate) * 3))
    assert taken == int(rate)  # one second's burst at t=0
    assert "messages/s on cam_fault" in gate.admit(key, 0.0)
    assert gate.admit(K.cam_fault("other"), 0.0) == ""  # another key has its own bucket
    assert gate.admit(key, 0.5) == ""  # half a second later: half the rate again
    assert sum(gate.admit(key, 0.5) == "" for _ in range(int(rate))) == int(rate / 2) - 1


def test_key_expr_fills_given_slots_and_wildcards_the_rest() -> None:
    assert key_expr(K, "sensor_cfp", id="unit-a") == "nf/sensor/unit-a/cfp"
    assert key_expr(K, "sensor_cfp") == K.sensor_cfp_all()
    assert key_expr(K, "log", id="inject") == "nf/log/inject/*"
