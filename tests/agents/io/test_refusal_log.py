"""The router's refusals, out of Zenoh's access-control trace: one line each, a flood sparsely."""

from __future__ import annotations

from agents.io.refusal_log import RefusalFilter

ACL = "\x1b[35mTRACE\x1b[0m rx-1 ThreadId(09) zenoh::net::routing::interceptor::access_control: "
ZID = "d23c21772a29595305d8e7229add708a"
WHO = f"{ZID} on Interface(lo)+CertCommonName(sensor.unit-a)+Username(sensor.unit-a)+Transport(Tls)+{ZID}"


def test_refusals_of_traffic_are_told_once_a_second_and_other_lines_pass() -> None:
    sieve = RefusalFilter()
    assert sieve.feed(f"2026 {ACL}{WHO} is authorized to Put (ingress) on nf/sensor/unit-a/cfp", 0.0) is None
    told = sieve.feed(f"2026 {ACL}{WHO} is unauthorized to Put (ingress) on nf/sim/truth", 0.0)
    assert told == "netfusion router: refused Put on nf/sim/truth from sensor.unit-a"
    again = f"2026 {ACL}Using cached result: {ZID} is unauthorized to Put (ingress) on nf/sim/truth"
    assert sieve.feed(again, 0.5) is None  # the same refusal within a second
    assert sieve.feed(again, 1.5) == told  # the session id names the identity seen before
    assert sieve.feed("netfusion router: listening on ...", 2.0) == "netfusion router: listening on ..."


def test_a_permission_table_is_not_traffic_but_the_decision_after_it_is() -> None:
    sieve = RefusalFilter()
    table_starts = f"2026 {ACL}ACL (ingress): caching permissions for `nf/sensor/unit-b/cfp` ..."
    assert sieve.feed(table_starts, 0.0) is None
    table = f"2026 {ACL}{WHO} is unauthorized to Liveliness Query (ingress) on nf/sensor/unit-b/cfp"
    assert sieve.feed(table, 0.0) is None
    decision = (f"2026 {ACL}Using cached result: {ZID} is unauthorized to Declare Queryable "
                "(ingress) on nf/sensor/unit-b/cfp")
    assert sieve.feed(decision, 0.0) == (
        "netfusion router: refused Declare Queryable on nf/sensor/unit-b/cfp from sensor.unit-a")
    egress = f"2026 {ACL}{WHO} is unauthorized to Put (egress) on nf/sensor/unit-b/cfp"
    assert sieve.feed(egress, 0.0) is None  # a decision about what to forward, not what came in


def test_refused_links_are_told() -> None:
    sieve = RefusalFilter()
    tls = "2026  WARN acc-0 ThreadId(05) zenoh_link_tls::unicast: peer sent no certificates. Hint: x"
    assert sieve.feed(tls, 0.0) == "netfusion router: refused a link: peer sent no certificates."
    pwd = ("2026 DEBUG acc-0 zenoh_transport::unicast::establishment::accept: UsrPwd extension - "
           "Recv OpenSyn. Invalid password. at /src/x.rs:1")
    assert sieve.feed(pwd, 0.0) == (
        "netfusion router: refused a link: UsrPwd extension - Recv OpenSyn. Invalid password.")
    opened = "2026 DEBUG acc-0 zenoh_transport::unicast::establishment::accept: New transport link"
    assert sieve.feed(opened, 0.0) is None
