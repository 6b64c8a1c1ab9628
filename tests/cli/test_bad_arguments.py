"""Bad command-line values end a verb with exit 2 and a line naming the option, before any
session opens, process starts or long job runs: none of them may end in a traceback, or only
once the cell is up or its task is over."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

from agents.cli import EXIT_USAGE, main
from recordings import Recorder, recover

BAD: list[tuple[list[str], str]] = [
    (["up", "--port", "70000"], "--port must be a TCP port"),
    (["up", "--port", "0"], "--port must be a TCP port"),
    (["up", "--live-port", "99999"], "--live-port must be a TCP port"),
    (["up", "--timeout", "0"], "--timeout must be above 0"),
    (["up", "--timeout", "nan"], "--timeout must be above 0"),
    (["up", "--timeout", "-3"], "--timeout must be above 0"),
    (["up", "--root", "a b"], "--root 'a b'"),
    (["up", "--json", "/nonexistent-folder/out.json"], "no folder"),
    (["sim", "--id", "a b"], "bad --id"),
    (["sim", "--frame-rate", "0"], "--frame-rate must be above 0"),
    (["sim", "--http-cameras", "70000"], "--http-cameras must be a TCP port"),
    (["sensor", "cam-xz", "--id", "x/y"], "bad --id"),
    (["manager", "--id", "a*"], "bad --id"),
    (["manager", "--task", "a b"], "bad --task"),
    (["manager", "--id", "m2", "--standby", "q q"], "bad --standby"),
    (["view", "--id", "a b"], "bad --id"),
    (["montecarlo", "--runs", "2", "--seed", "-1"], "seed"),
    (["montecarlo", "--runs", "2", "--focal-mm", "inf"], "focal_mm"),
    (["montecarlo", "--runs", "2", "--nf-gate", "nan"], "gate"),
    (["up", "pybullet", "--target-in", "cam0:-5,-5"], "pixel -5,-5 is outside it"),
    (["experiment", "--scenario", "pybullet", "--target-in", "cam0:900,10"], "is outside it"),
]


@pytest.mark.parametrize(("argv", "says"), BAD, ids=[" ".join(a) for a, _ in BAD])
def test_a_bad_value_is_exit_2_naming_it(argv: list[str], says: str,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == EXIT_USAGE
    assert says in capsys.readouterr().err


def test_a_port_that_a_process_holds_is_refused_before_the_cell_starts(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        assert main(["up", "--port", str(port), "--run-dir", str(tmp_path / "run")]) == EXIT_USAGE
    assert f"--port {port}: a process holds it" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_a_json_path_that_is_a_folder_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["up", "--json", str(tmp_path)]) == EXIT_USAGE
    assert "is a folder" in capsys.readouterr().err


def test_replay_refuses_a_speed_before_waiting_for_anything(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "r.mcap"
    with Recorder(path):
        pass
    for speed in ("0", "-1", "nan"):
        # --wait 0: were the speed checked only after the wait for a router, this would be exit 3
        assert main(["replay", str(path), "--speed", speed, "--wait", "0"]) == EXIT_USAGE
        assert "--speed must be above 0" in capsys.readouterr().err


def test_record_recover_replaces_its_output_only_when_told(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src, dst = tmp_path / "cut.mcap", tmp_path / "fixed.mcap"
    with Recorder(src) as rec:
        rec.record("nf/raw", b"\x01", log_time_ns=1)
    dst.write_bytes(b"kept")
    assert main(["record", "--recover", str(src), "--out", str(dst)]) == EXIT_USAGE
    assert dst.read_bytes() == b"kept"
    assert main(["record", "--recover", str(src), "--out", str(dst), "--overwrite"]) == 0
    assert recover(dst, tmp_path / "again.mcap").messages == 1


@pytest.mark.parametrize("host", ["", "a b", "x" * 70, "a." * 40 + "example"])
def test_secure_init_refuses_a_host_no_router_can_have_and_writes_nothing(
        host: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path / "profile"
    assert main(["secure", "init", str(folder), "--host", host, "--tls"]) == EXIT_USAGE
    assert "--host" in capsys.readouterr().err
    assert not folder.exists() or not any(folder.iterdir())


def test_a_standby_manager_takes_no_task_list(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    tasks = tmp_path / "tasks.json"
    tasks.write_text('[{"task_id": "a"}]')
    assert main(["manager", "--id", "m2", "--standby", "manager", "--tasks", str(tasks)]) == EXIT_USAGE
    assert "--tasks is for a manager that runs its own" in capsys.readouterr().err


def test_up_says_3_when_a_dead_process_left_no_result_and_1_when_the_task_failed() -> None:
    from agents.cell.runner import CellOutcome
    from agents.cli import EXIT_FAILED, EXIT_OK, EXIT_RUNTIME
    from agents.cli.up import exit_code

    def out(**kw: object) -> CellOutcome:
        return CellOutcome(**{"success": False, "reason": "r", "iterations": 0,
                              "final_distance_mm": None, "wall_time_s": 1.0, **kw})

    assert exit_code(out(success=True, code="converged", crashed=["unit exited with code 1"])) == EXIT_OK
    assert exit_code(out(crashed=["sim exited with code 1: broke"])) == EXIT_RUNTIME
    assert exit_code(out(code="failed", crashed=["unit exited with code 1"])) == EXIT_FAILED
    assert exit_code(out()) == EXIT_FAILED  # no result, nothing died: the task is what failed


def test_a_recorder_that_reaches_no_router_leaves_no_file(tmp_path: Path) -> None:
    import threading

    from agents.cell.launcher import free_tcp_port
    from agents.io.zenoh_session import NetworkConfig, NoRouterError
    from agents.recorder_agent import record_network

    out = tmp_path / "r.mcap"
    net = NetworkConfig(connect=[f"tcp/127.0.0.1:{free_tcp_port()}"], router_wait_s=0.3)
    with pytest.raises(NoRouterError):
        record_network(net, out, threading.Event())
    assert not out.exists()  # the next attempt needs no --overwrite
