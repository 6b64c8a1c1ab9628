"""The zygote: agents forked from one pre-imported interpreter are processes of their own (PID,
log, environment, exit code, signals), it holds none of the world's modules, a bad request
forks nothing, and when its owner goes it ends every child."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from agents.cell.forked import Zygote, _exists
from agents.cell.launcher import child_environment, free_tcp_port, netfusion_command, wait_listening
from agents.cell.zygote import WORLD_MODULES
from agents.io.zenoh_session import pid_alive
from tests.conftest import wait_until

pytestmark = pytest.mark.cell  # starts a zygote and forks processes from it


@pytest.fixture(scope="module")
def zygote():
    z = Zygote(child_environment())
    try:
        yield z
    finally:
        z.close()


def test_a_forked_verb_has_its_own_pid_log_environment_and_exit_code(zygote, tmp_path: Path) -> None:
    log = tmp_path / "bad.log"
    env = child_environment()
    child = zygote.fork(["netfusion", "sensor"], ["sensor", "cam0", "--scenario", "no-such.yaml"],
                        env, log)
    assert child.pid not in (os.getpid(), zygote._process.pid)
    assert child.wait(30.0) == 2  # a bad scenario path is bad usage, as from a fresh process
    assert "no-such.yaml" in log.read_text()
    probe = tmp_path / "help.log"
    child = zygote.fork(["netfusion"], ["--help"], env, probe)
    assert child.wait(30.0) == 0
    assert "usage: netfusion" in probe.read_text()


def test_the_environment_asked_for_and_signals_by_pid_reach_the_forked_agent(
    zygote, tmp_path: Path
) -> None:
    port = free_tcp_port()
    env = child_environment({"NETFUSION_LISTEN": f"tcp/127.0.0.1:{port}", "NETFUSION_ROOT": "zyg"})
    argv = ["router", "--no-register"]
    child = zygote.fork(netfusion_command(argv), argv, env, tmp_path / "r.log")
    wait_listening("127.0.0.1", port, 20.0, child)  # where its environment, not the zygote's, said
    cmdline = Path(f"/proc/{child.pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    assert "agents.cli router --no-register" in cmdline, cmdline  # as `ps` shows a fresh one
    with pytest.raises(subprocess.TimeoutExpired):
        child.wait(0.1)
    assert child.poll() is None
    os.kill(child.pid, signal.SIGKILL)
    assert child.wait(10.0) == -signal.SIGKILL


def _signals(pid: int) -> dict[str, str]:
    """The signals a process ignores and catches (/proc masks)."""
    status = Path(f"/proc/{pid}/status").read_text().splitlines()
    return {k: v.strip() for k, _, v in (line.partition(":") for line in status)
            if k in ("SigIgn", "SigCgt")}


def test_a_forked_agent_handles_signals_as_a_fresh_one(zygote, tmp_path: Path) -> None:
    """SIGPIPE ignored (as Python starts; at its default a TLS router died writing to a probe
    that had closed), SIGTERM and SIGINT as the verb installs them: the masks of a forked
    router and a fresh one are the same."""
    masks = []
    for forked in (True, False):
        port = free_tcp_port()
        env = child_environment({"NETFUSION_LISTEN": f"tcp/127.0.0.1:{port}", "NETFUSION_ROOT": "zyg"})
        argv = ["router", "--no-register"]
        log = tmp_path / f"{forked}.log"
        if forked:
            child = zygote.fork(netfusion_command(argv), argv, env, log)
        else:
            with log.open("ab") as out:
                child = subprocess.Popen(netfusion_command(argv), env=env, stdout=out, stderr=out)
        try:
            wait_listening("127.0.0.1", port, 20.0, child)
            masks.append(_signals(child.pid))
        finally:
            os.kill(child.pid, signal.SIGTERM)
            assert child.wait(10.0) == 0
    assert masks[0] == masks[1], masks


def test_the_zygote_holds_no_module_of_the_world() -> None:
    probe = ("import sys, agents.cell.zygote as z\n"
             "for m in z.PRELOAD: __import__(m)\n"
             "print([m for m in z.WORLD_MODULES if m in sys.modules])")
    run = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60,
                         env=child_environment())
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[]", (run.stdout, WORLD_MODULES)


def test_a_bad_request_forks_nothing_and_the_zygote_serves_on(tmp_path: Path) -> None:
    process = subprocess.Popen([sys.executable, "-m", "agents.cell.zygote"], stdin=subprocess.PIPE,
                               stdout=subprocess.PIPE, env=child_environment(), text=True)
    try:
        assert "ready" in json.loads(process.stdout.readline())
        for bad in ("not json", "[1]", json.dumps({"argv": "sensor", "env": {}, "log": "x"}),
                    json.dumps({"argv": ["--help"], "env": {"A": 1}, "log": "x"}),
                    json.dumps({"argv": ["--help"], "env": {}, "log": ""}),
                    json.dumps({"argv": ["--help"], "env": {}, "log": "x"})):
            process.stdin.write(bad + "\n")
            process.stdin.flush()
            reply = json.loads(process.stdout.readline())
            assert reply.get("error", "").startswith("bad request: "), (bad, reply)
        process.stdin.write(json.dumps({"argv": ["--help"], "env": child_environment(),
                                        "log": str(tmp_path / "h.log"), "title": "t"}) + "\n")
        process.stdin.flush()
        assert "pid" in json.loads(process.stdout.readline())
    finally:
        process.stdin.close()
        process.wait(15.0)


def test_when_its_owner_goes_the_zygote_ends_every_child(tmp_path: Path) -> None:
    z = Zygote(child_environment())
    pids = []
    try:
        for i in range(2):
            env = child_environment({"NETFUSION_LISTEN": f"tcp/127.0.0.1:{free_tcp_port()}",
                                     "NETFUSION_ROOT": f"zyg{i}"})
            pids.append(z.fork(["netfusion"], ["router", "--no-register"], env,
                               tmp_path / f"r{i}.log").pid)
        assert all(pid_alive(p) for p in pids)
    finally:
        z.close()  # its input closes, as when its owner is killed
    wait_until(lambda: not any(pid_alive(p) for p in pids), 15.0, "the zygote's children to end")
    assert z._process.returncode == 0


def test_a_child_outlives_a_killed_zygote_as_running_and_ends_by_its_pid(tmp_path: Path) -> None:
    """SIGKILL the zygote: its child runs on and is seen running (its signals still reach it);
    ended by its PID, it is seen ended, though how is no longer known."""
    z = Zygote(child_environment())
    port = free_tcp_port()
    env = child_environment({"NETFUSION_LISTEN": f"tcp/127.0.0.1:{port}", "NETFUSION_ROOT": "zyg"})
    argv = ["router", "--no-register"]
    child = z.fork(netfusion_command(argv), argv, env, tmp_path / "r.log")
    try:
        wait_listening("127.0.0.1", port, 20.0, child)
        os.kill(z._process.pid, signal.SIGKILL)
        z._process.wait(10.0)
        wait_until(lambda: not z.alive, 10.0, "the reader to see the zygote gone")
        assert child.poll() is None and pid_alive(child.pid)
    finally:
        os.kill(child.pid, signal.SIGTERM)
    assert child.wait(15.0) == -signal.SIGKILL  # ended; its code went with the zygote
    assert not _exists(child.pid)  # gone, or a zombie left to an init that does not reap
    z.close()


def test_a_child_finds_the_packages_whatever_its_interpreter_takes_from_outside(tmp_path: Path) -> None:
    """The command a cell starts its agents with puts the project on sys.path itself: with
    neither the environment nor site-packages (-E -S), `python -m agents.cli` finds no `agents`
    (as where PYTHONPATH alone carried it), the cell's command does."""
    command = netfusion_command(["--help"])
    env = {"PATH": os.environ.get("PATH", "")}
    bare = subprocess.run([sys.executable, "-E", "-S", "-m", "agents.cli", "--help"], cwd=tmp_path,
                          env=env, capture_output=True, text=True, timeout=60)
    assert bare.returncode != 0 and "agents" in bare.stderr
    ours = subprocess.run([command[0], "-E", "-S", *command[1:]], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=60)
    assert ours.returncode == 0, ours.stderr
    assert "netfusion VERB --help" in ours.stdout
