"""The access control generated from the key rules: one identity per unit, each on its own keys."""

from __future__ import annotations

from typing import Any

from agents.cell.security import ACTS_AS, ProfileOptions, access_control, identities, unit_identity
from protocol.key_rules import RULES, key_expr
from protocol.keys import Keys

K = Keys("nf")
UNITS = ("unit-a", "unit-b")


def allowed(acl: dict[str, Any], identity: str, message: str, flow: str = "ingress") -> set[str]:
    """Key expressions on which `identity` may send `message` (flow as the router sees it)."""
    rules = {r["id"]: r for r in acl["rules"]}
    policy = next(p for p in acl["policies"] if p["subjects"] == [identity])
    return {k for rid in policy["rules"] for k in rules[rid]["key_exprs"]
            if message in rules[rid]["messages"] and rules[rid]["flows"] == [flow]}


def test_each_unit_may_declare_answer_and_be_present_on_its_own_keys_only() -> None:
    acl = access_control(K, by_certificate=True, units=UNITS)
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert "sensor" not in subjects, "a shared unit identity would speak for every unit"
    for unit in UNITS:
        me = unit_identity(unit)
        assert subjects[me]["cert_common_names"] == [me] and subjects[me]["usernames"] == [me]
        served = allowed(acl, me, "declare_queryable")
        assert served == {key_expr(K, n, id=unit) for n, r in RULES.items() if r.replier == "sensor"}
        assert allowed(acl, me, "reply") == served
        assert allowed(acl, me, "liveliness_token") == {K.alive("sensor", unit)}
        assert allowed(acl, me, "put") == set() and allowed(acl, me, "query") == set()
        # it hears the queries for every unit (a cfp goes to sensor/*/cfp), answering its own
        assert K.sensor_cfp_all() in allowed(acl, me, "query", "egress")


def test_only_the_key_rules_speakers_may_speak() -> None:
    acl = access_control(K, units=UNITS)
    for identity in identities(ProfileOptions(units=UNITS)):
        role = "sensor" if identity.startswith("sensor.") else identity
        acting = {role, *ACTS_AS.get(role, ())}
        for message, side in (("put", False), ("query", True)):
            for expr in allowed(acl, identity, message):
                name = next(n for n in RULES if key_expr(K, n) == expr)
                assert acting & set(RULES[name].senders) and RULES[name].queried == side, (identity, expr)
    assert allowed(acl, "manager", "query") >= {K.robot_move(), K.sensor_cfp_all()}
    assert allowed(acl, "sim", "put") == {K.pattern("cam_frame"), K.pattern("cam_features"),
                                          K.sim_truth()}
    assert allowed(acl, "recorder", "put") == set() and allowed(acl, "watch", "put") == set()
    # a task's history: the live view and a standby (as watchers) ask, the manager answers
    history = key_expr(K, "manager_history")
    assert all(history in allowed(acl, who, "query") for who in ("view", "manager", "watch"))
    assert history in allowed(acl, "manager", "declare_queryable")
    for who in ("sim", "inject", unit_identity("unit-a")):
        assert history not in allowed(acl, who, "query"), who
