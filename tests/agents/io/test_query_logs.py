"""What an agent's queries leave on the network for the recorder: one QueryLog per query, put
once the round's replies are in, holding each reply as it came (a reply that decoded as its own
JSON, anything else as `payload_as_json` keeps it)."""

from __future__ import annotations

import json
import threading

import zenoh

from agents.io.runtime import AgentIO
from agents.io.zenoh_session import NetworkConfig
from protocol import Inform, MeasureRequest, QueryLog, decode, encode, payload_as_json
from tests.conftest import wait_until


def test_a_round_of_queries_is_logged_reply_by_reply_as_the_replies_came(
    net: NetworkConfig, router: str, session: zenoh.Session
) -> None:
    keys = net.keys
    unit = AgentIO(session, keys, "sensor", "unit-a")
    manager = AgentIO(session, keys, "manager", "manager")
    sent: list[bytes] = []

    def answer(request, msg: MeasureRequest) -> None:
        reply = unit.reply(request, Inform, contract_id=msg.contract_id, unit_id="unit-a",
                           camera_id="cam-a", frame_seq=3, capture_ns=9, tool_px=(1.5, 2.25),
                           target_px=(3.0, 4.0), noise_px=0.25, quality=1.0, frames_used=1)
        sent.append(encode(reply))

    unit.serve(keys.sensor_measure("unit-a"), MeasureRequest, answer)
    # A unit that answers what no message is: its reply is logged, and refused as an answer.
    garbled = session.declare_queryable(
        keys.sensor_measure("unit-b"),
        lambda q: q.reply(keys.sensor_measure("unit-b"), b"\x00garbled"))
    logs: list[QueryLog] = []
    lock = threading.Lock()

    def heard(sample: zenoh.Sample) -> None:
        with lock:
            logs.append(decode(sample.payload.to_bytes(), QueryLog))

    subscriber = session.declare_subscriber(keys.log("manager", "measure"), heard)
    try:
        requests = [(keys.sensor_measure(u), manager.make(
            MeasureRequest, contract_id="c1", unit_id=u, newer_than_ns=0, timeout_ms=2000))
            for u in ("unit-a", "unit-b")]
        answers = manager.ask_many(requests, (Inform,), timeout_s=2.0, topic="measure")
        assert [[type(m) for _, m in got] for got in answers] == [[Inform], []]
        assert manager.rejected == 1
        wait_until(lambda: len(logs) == 2, 10.0, "both queries' logs")
        by_key = {log.key: log for log in logs}
        a, b = by_key[keys.sensor_measure("unit-a")], by_key[keys.sensor_measure("unit-b")]
        assert a.request == json.loads(encode(requests[0][1]))
        assert [(r.key, r.ok, r.payload) for r in a.replies] == [
            (keys.sensor_measure("unit-a"), True, json.loads(sent[0]))]
        assert [(r.key, r.ok, r.payload) for r in b.replies] == [
            (keys.sensor_measure("unit-b"), True, payload_as_json(b"\x00garbled"))]
        assert a.elapsed_ms >= 0 and b.elapsed_ms >= 0
        assert a.seq < b.seq  # stamped as each query ended, in the order they were asked
    finally:
        subscriber.undeclare()
        garbled.undeclare()
        unit.close()
        manager.close()


def test_a_fault_asked_with_no_deadline_is_asked_and_answered(
    net: NetworkConfig, router: str, session: zenoh.Session
) -> None:
    """`netfusion inject ... --wait inf`: each ask waits a finite time (a query's timeout must
    be finite), and the exchange ends as soon as the target answers."""
    from agents.cli.inject import ask_fault
    from protocol import CameraFault, FaultAck, FaultCode, FaultLevel

    keys = net.keys
    sim = AgentIO(session, keys, "sim", "sim")
    sim.serve(keys.cam_fault("cam-a"), CameraFault, lambda request, msg: sim.reply(
        request, FaultAck, target="cam-a", fault=msg.fault, level=FaultLevel.IMAGE,
        code=FaultCode.APPLIED))
    try:
        msg = sim.make(CameraFault, camera_id="cam-a", fault="dead")
        answers = ask_fault(session, keys, "inject", keys.cam_fault("cam-a"), msg, float("inf"))
        assert [(k, a.code) for k, a in answers] == [(keys.cam_fault("cam-a"), FaultCode.APPLIED)]
    finally:
        sim.close()
