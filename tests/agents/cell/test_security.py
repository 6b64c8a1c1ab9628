"""The secure profile: a cell of real processes, each with its role's credentials, runs the task
while sessions without credentials, with another role's credentials or with a wrong password
try to move the robot, inject faults or bid, and are refused or silently dropped by the router."""

from __future__ import annotations

import argparse
import json
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from agents.cell.launcher import Processes, free_tcp_port, netfusion_command, spawn, wait_listening
from agents.cell.security import (
    ROLES,
    Profile,
    ProfileOptions,
    access_control,
    cell_commands,
    write_profile,
)
from agents.cli import EXIT_OK, EXIT_UNTAKEN
from agents.io.zenoh_session import network_from_args, zenoh_config
from netfusion.errors import ConfigError
from protocol import CameraFault, MoveCommand, MoveResult, QueryLog, SensorFault, Stamper, TaskResult, Truth
from protocol.base import ProtocolError
from protocol.codec import decode, encode
from protocol.keys import Keys

SCENARIO = "default"
CAMERAS = ["cam-xz", "cam-yz", "cam-xy"]
TASK_TIMEOUT_S = 60.0


# --- the configuration files, without a network ----------------------------------------------
def test_acl_denies_by_default_and_names_every_role() -> None:
    acl = access_control(Keys("nf"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert {s["id"] for s in acl["subjects"]} == set(ROLES)
    rules = {r["id"]: r for r in acl["rules"]}
    queries = {
        policy["id"]: [k for rid in policy["rules"] for k in rules[rid]["key_exprs"]
                       if "query" in rules[rid]["messages"] and rules[rid]["flows"] == ["ingress"]]
        for policy in acl["policies"]
    }
    assert "nf/robot/move" in queries["manager"]
    assert all("nf/robot/move" not in keys for role, keys in queries.items() if role != "manager")


def test_profile_files_are_zenoh_configs_with_own_credentials(tmp_path: Path) -> None:
    profile = write_profile(tmp_path / "p", ProfileOptions(root="cellA", tls=True, mutual=True))
    users = dict(line.split(":", 1) for line in profile.credentials.read_text().splitlines())
    assert set(users) == set(ROLES) and len(set(users.values())) == len(ROLES)
    for role, path in profile.roles.items():
        net = network_from_args(argparse.Namespace(zenoh_config=path))
        assert (net.user, net.password, net.root) == (role, users[role], "cellA")
        assert net.connect == ["tls/127.0.0.1:7447"]
        assert (path.stat().st_mode & 0o077) == 0, "a secret is readable by others"
    zenoh.Config.from_file(str(profile.router))  # zenoh accepts the router's file as it is


def test_bad_requests_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="needs --tls"):
        ProfileOptions(mutual=True)
    with pytest.raises(ConfigError, match="root"):
        ProfileOptions(root="a/*")
    write_profile(tmp_path, ProfileOptions())
    with pytest.raises(ConfigError, match="--overwrite"):
        write_profile(tmp_path, ProfileOptions())
    done = subprocess.run(
        netfusion_command(["secure", "init", str(tmp_path), "--mutual"]), capture_output=True
    )
    assert done.returncode == 2 and b"needs --tls" in done.stderr


# --- a secure cell of real processes -----------------------------------------------------------
def edited(path: Path, out: Path, change: Any) -> Path:
    """A copy of a role's file, changed by `change(config)` (an attacker's own file)."""
    config = json.loads(path.read_text())
    change(config)
    out.write_text(json.dumps(config))
    return out


def strip_identity(config: dict[str, Any]) -> None:
    """No user, no password, no client certificate: only the CA, to try the link."""
    del config["transport"]["auth"]
    tls = config["transport"].get("link", {}).get("tls", {})
    for name in ("enable_mtls", "connect_certificate", "connect_private_key"):
        tls.pop(name, None)


def open_client(path: Path) -> zenoh.Session:
    """A session from `path` that gives up after 2 s (ZError) instead of waiting for ever."""
    config = zenoh_config(network_from_args(argparse.Namespace(zenoh_config=path)), "client")
    config.insert_json5("connect/timeout_ms", "2000")
    config.insert_json5("connect/exit_on_failure", "true")
    return zenoh.open(config)


class Watcher:
    """What a recorder-credentialed observer hears: truth, results, faults, presence."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.lock = threading.Lock()
        self.truth: Truth | None = None
        self.results: list[TaskResult] = []
        self.faults: list[str] = []
        self.fault_answers: list[tuple[str, bool]] = []  # (asker's log key, applied) per answer
        self.alive: set[str] = set()
        self.ever_alive: set[str] = set()
        self._subs = [
            session.declare_subscriber(keys.sim_truth(), self._on_sample),
            session.declare_subscriber(keys.pattern("manager_result"), self._on_sample),
            session.declare_subscriber(keys.pattern("cam_fault"), self._on_fault),
            session.declare_subscriber(keys.pattern("sensor_fault"), self._on_fault),
            session.declare_subscriber(f"{keys.root}/log/*/fault", self._on_fault_log),
            session.liveliness().declare_subscriber(keys.alive_all(), self._on_alive, history=True),
        ]

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), (Truth, TaskResult))
        except ProtocolError:
            return
        with self.lock:
            if isinstance(msg, Truth):
                self.truth = msg
            else:
                self.results.append(msg)

    def _on_fault(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.faults.append(str(sample.key_expr))

    def _on_fault_log(self, sample: zenoh.Sample) -> None:
        """A confirmed fault exchange as its asker published it: who asked, and each answer."""
        try:
            log = decode(sample.payload.to_bytes(), QueryLog)
        except ProtocolError:
            return
        answers = [(str(sample.key_expr), isinstance(r.payload, dict) and r.payload.get("code") == "applied")
                   for r in log.replies if r.ok]
        with self.lock:
            self.fault_answers.extend(answers)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr).rsplit("/", 1)[-1]
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(key)
                self.ever_alive.add(key)
            else:
                self.alive.discard(key)

    def wait_for(self, predicate: Any, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if predicate(self):
                    return True
            time.sleep(0.05)
        return False

    def tcp(self) -> np.ndarray:
        assert self.wait_for(lambda w: w.truth is not None, 10.0), "no ground truth heard"
        with self.lock:
            assert self.truth is not None
            return np.array(self.truth.tcp_mm)


def move(session: zenoh.Session, keys: Keys, dx_mm: float) -> list[MoveResult]:
    """Ask the robot for a move; the replies that came back."""
    cmd = Stamper("manager").make(
        MoveCommand, command_id="m1", manager_id="manager", displacement_mm=(dx_mm, 0, 0),
        test_move=False,
    )
    replies = session.get(keys.robot_move(), payload=encode(cmd), timeout=2.0)
    return [decode(r.ok.payload.to_bytes(), MoveResult) for r in replies if r.ok is not None]


def put_fault(session: zenoh.Session, keys: Keys) -> None:
    """A camera fault and a sensor fault that would spoil the task if they got through."""
    stamper = Stamper("intruder")
    session.put(keys.cam_fault("cam-xz"), encode(stamper.make(
        CameraFault, camera_id="cam-xz", fault="dead", params={})))
    session.put(keys.sensor_fault("unit-cam-yz"), encode(stamper.make(
        SensorFault, unit_id="unit-cam-yz", fault="dead", params={})))


# Mutual TLS is the profile `netfusion up --secure` writes: tests/agents/cell/test_attacks.py
# runs a cell on it against the same intruders and more, so this hand-started cell takes the
# password profile only.
@pytest.fixture(params=["usrpwd"])
def profile(request: pytest.FixtureRequest, tmp_path: Path, key_root: str) -> Profile:
    tls = request.param == "mutual-tls"
    opts = ProfileOptions(root=key_root, port=free_tcp_port(), tls=tls, mutual=tls)
    return write_profile(tmp_path / "profile", opts)


@pytest.fixture
def cell(profile: Profile, tmp_path: Path) -> Iterator[tuple[Processes, list[str]]]:
    """Router, recorder, sim and three sensor units, each with its own role's file; and the
    manager's argv, to start it once the intruders have tried."""
    commands = cell_commands(profile, SCENARIO, CAMERAS, tmp_path / "recording.mcap")
    manager = commands.pop("manager")
    with Processes(log_dir=tmp_path / "logs", grace_s=3.0) as processes:
        router = processes.start("router", commands.pop("router"))
        wait_listening("127.0.0.1", _port(profile), 15.0, router)
        for name, argv in commands.items():
            processes.start(name, argv)
        yield processes, manager


def _port(profile: Profile) -> int:
    net = network_from_args(argparse.Namespace(zenoh_config=profile.role("manager")))
    return int(net.connect[0].rsplit(":", 1)[1])


@pytest.mark.cell
def test_secure_cell_refuses_intruders_and_runs_the_task(
    profile: Profile, cell: tuple[Processes, list[str]], key_root: str, tmp_path: Path
) -> None:
    processes, manager_argv = cell
    keys = Keys(key_root)
    wrong = edited(profile.role("sensor"), tmp_path / "impostor.json5",
                   lambda c: c["transport"]["auth"]["usrpwd"].update(password="guessed"))
    processes.start("impostor", ["sensor", "cam-xz", "--id", "unit-impostor", "--scenario", SCENARIO,
                            "--zenoh-config", str(wrong)])
    observer = open_client(profile.role("recorder"))
    try:
        watcher = Watcher(observer, keys)
        units = {f"unit-{c}" for c in CAMERAS}
        assert watcher.wait_for(lambda w: units | {"sim"} <= w.alive, 20.0), watcher.alive

        # no credentials (and, with mutual TLS, no client certificate): no link at all
        anonymous = edited(profile.role("manager"), tmp_path / "anonymous.json5", strip_identity)
        with pytest.raises(zenoh.ZError):
            open_client(anonymous)
        with pytest.raises(zenoh.ZError):
            open_client(wrong)

        # sensor credentials: the move query is dropped, the robot stays where it is
        start = watcher.tcp()
        with open_client(profile.role("sensor")) as sensor:
            assert move(sensor, keys, 5.0) == []
            put_fault(sensor, keys)
        with watcher.lock:
            mark = watcher.truth.seq if watcher.truth is not None else -1
        # First a truth published after the attempt, which must get through; then the check.
        assert watcher.wait_for(lambda w: w.truth is not None and w.truth.seq > mark, 10.0)
        assert np.allclose(watcher.tcp(), start), "a sensor moved the robot"
        # the manager's credentials do move it (the same query, so the refusal is the ACL's)
        with open_client(profile.role("manager")) as manager:
            assert len(move(manager, keys, 1.0)) == 1
            assert watcher.wait_for(lambda w: abs(w.truth.tcp_mm[0] - start[0] - 1.0) < 0.1, 5.0)
            put_fault(manager, keys)  # but it cannot inject
        # No fault from a non-inject role got through: judged below, once the inject role's
        # fault, sent after them, has got through (so the check cannot pass by being slow).

        # through the verb: manager credentials find no listener, inject credentials do
        refused = spawn(["inject", "cam-xz", "dead", "--wait", "3",
                         "--zenoh-config", str(profile.role("manager"))])
        allowed = spawn(["inject", "cam-xz", "clear", "--wait", "5",
                         "--zenoh-config", str(profile.role("inject"))])
        # The manager may not ask a camera for a fault: nobody takes it (exit 4).
        assert refused.wait(30) == EXIT_UNTAKEN and allowed.wait(30) == EXIT_OK
        inject_log = keys.log("inject", "fault")
        assert watcher.wait_for(lambda w: (inject_log, True) in w.fault_answers, 5.0), watcher.fault_answers
        assert watcher.faults == [], f"faults put by other roles got through: {watcher.faults}"
        assert all(key == inject_log for key, _ in watcher.fault_answers), watcher.fault_answers

        t0 = time.monotonic()
        manager_process = processes.start("manager", manager_argv)
        assert manager_process.wait(TASK_TIMEOUT_S) == 0, processes.log_tail("manager")
        elapsed = time.monotonic() - t0
        assert watcher.wait_for(lambda w: bool(w.results), 5.0)
        result = watcher.results[-1]
        assert result.success, result.reason
        assert "unit-impostor" not in result.contractors
        assert "unit-impostor" not in watcher.ever_alive, "the impostor joined the cell"
        # Refused at the router, the impostor never connects: it waits out its --wait, then
        # ends with the runtime-failure code and says where it tried; it never crashes.
        code = processes.process("impostor").poll()
        tail = processes.log_tail("impostor", 3)
        assert code is None or (code == 3 and "no router at" in tail), (code, tail)
        assert "Traceback" not in tail
        print(f"secure cell ({profile.folder.name}): task in {elapsed:.1f} s, "
              f"{result.iterations} iterations")
    finally:
        observer.close()
