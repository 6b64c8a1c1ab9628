"""The README's commands, run as shown: every command in its shell blocks and inline code is either
run here (the same argv, in a temporary folder, with a port of its own where the README says how
to give one) and its exit code and shown output checked, or listed below with why it is not. A
command added to the README that is neither fails `test_every_readme_command_is_run_or_listed`.

Console blocks are read like a terminal: `$ ` starts a command (`&` at its end: in the
background), the lines under it are its output (`...` stands for what varies), and a comment
`# exit N` is its exit code (0 when not given).
"""

from __future__ import annotations

import json
import queue
import re
import shlex
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader

from agents.cell.launcher import child_environment, free_tcp_port, netfusion_command, terminate
from agents.cli import EXIT_OK, VERBS, build_parser, main
from agents.io.zenoh_session import NetworkConfig, open_session, wait_connected
from recordings import read_json
from sim.scenario import load_scenario, parse_scenario
from tests.conftest import wait_until

README = Path(__file__).resolve().parents[2] / "README.md"
SHELL_BLOCKS = {"console", "bash", "sh", "shell"}
PROGRAMS = {"netfusion", "python", "pip"}
DEFAULT_PORT = "7447"
"""The port the README's shown output names; a test's fresh port stands in for it."""
KINEMATIC = {"cam0": "cam-xz", "image level": "features level"}
"""The rendered cell's inject example, said of the kinematic cell: its camera, its fault level."""
NOISE_RISE = 2.0
"""How many times the clean views' largest figure the faulted view's must reach. Measured: about
50 in the rendered cell (its unit's noise, 15 px, against the 0.3 px floor every clean view
reports), where the unit's own figures are judged."""
FEATURE_RISE = 1.3
"""The same for the kinematic cell, whose unit is often dropped before it states a noise, so
there the sim's faulted features are judged: the faulted camera's target spread after the fault
(about 20 px: the fault's 20 px on the 2.2 px of the view's noise) against the clean views' over
the task (2.2 px). The fault of a separately started inject can land near the end of the 4 s
task (5 frames after it in a CI run with a CPU hog), so as few as MIN_FAULTED_FRAMES count. The
squared ratio is then (20.1 / 2.236)^2 F(6, 38) or larger (4 frames, 2 axes; 20 clean frames);
it falls below 1.3^2 with chance 4.6e-5, drawn 2e7 times."""
MIN_FAULTED_FRAMES = 4
MIN_CLEAN_FRAMES = 20


# --- what runs where, and what does not --------------------------------------------------------
RUN: dict[str, str] = {
    "netfusion up pybullet": "test_rendered_cell_takes_the_readme_inject_lines",
    "netfusion up": "test_kinematic_cell_answers_the_same_inject_lines",
    "netfusion inject cam0 noisy sigma_px=20": "test_rendered_cell_takes_the_readme_inject_lines",
    "netfusion inject cam0 noisy bogus=1": "test_rendered_cell_takes_the_readme_inject_lines",
    "netfusion inject nosuchcam dead": "test_rendered_cell_takes_the_readme_inject_lines",
    "netfusion inject cam-xz noisy sigma_px=20": "test_kinematic_cell_answers_the_same_inject_lines",
    "netfusion --help": "test_help_of_every_verb",
    "netfusion VERB --help": "test_help_of_every_verb",
    "netfusion replay --check FILE": "test_replay_check_reproduces_both_cells",
    "netfusion replay FILE '[--speed' 'X]'": "test_router_registers_and_a_replay_reaches_it",
    "netfusion router --listen tcp/0.0.0.0:7447 --insecure": "test_router_registers_and_a_replay_reaches_it",
    "netfusion record --recover CUT --out FIXED": "test_record_recover_rewrites_a_cut_recording",
    "netfusion secure init DIR --host ROUTER_ADDR '[--port' '7447]' '[--root' 'nf]' '[--tls' "
    "'[--mutual]]' '[--scenario' 'S]' '[--unit' 'ID]'": "test_secure_init_writes_every_role_file",
    "netfusion secure init DIR --host ROUTER_ADDR --tls --mutual --scenario pybullet":
        "test_secure_init_writes_every_role_file",
}
"""README command -> the test here that runs it (a synopsis: with its placeholders filled)."""

SECURE_CELL = ("a secure cell, one process per role with its role's file: tests/agents/cell/test_security.py "
               "runs these commands (agents.cell.security.cell_commands) with user/password and with "
               "mutual TLS; here `secure init` writes the files they name")
LIVE_CELL = ("the live view: tests/agents/live/test_live_cell.py runs `up --live` on the kinematic "
             "cell with real WebSocket clients, then `replay --live` of its recording")
NOT_RUN: dict[str, str] = {
    "pip install -e .": "installs the package: what CI (and the user) does before any test runs",
    "pip install -e '.[test]'": "installs the test dependencies: CI does it before the tests run",
    "python -m pytest -q": "the whole test suite, of which this test is a part (CI runs it)",
    "python -m pytest -q -m 'not cell'": "the suite without its cells, this module's quick tests "
                                         "among them (CI runs it)",
    "python -m pytest -q tests/core": "the pure core's tests, a part of the suite (CI runs them)",
    "netfusion router": "names the verb; its default endpoint tcp/127.0.0.1:7447 may be another "
                        "cell's, so it is run as `netfusion router --listen tcp/0.0.0.0:PORT --insecure`",
    "netfusion montecarlo": "the paper's full tables, 1000 runs per configuration for both "
                            "estimators (minutes on 2 cores); tests/cli/test_montecarlo_cli.py "
                            "runs the verb on a few runs",
    "netfusion experiment --scenario pybullet --runs 4 --seed 1": "4 whole rendered cells in a row",
    "netfusion experiment --scenario pybullet --runs 64 --seed 1 --json out.json --plot figs/":
        "64 whole rendered cells: the README's measured table",
    "netfusion experiment --scenario tests/scenarios/pybullet_spare.yaml --runs 4 --seed 1 --fault "
    "cam0:FAULT@2": "32 rendered cells (8 faults x 4 runs); tests/agents/cell/test_experiment.py runs "
                    "the verb",
    "netfusion experiment --scenario pybullet --runs 64 --seed 1 --jobs 2": "64 whole rendered "
    "cells, two at once; tests/agents/cell/test_experiment.py runs two cells at once",
    "netfusion experiment --scenario pybullet --views random:4 --runs 8 --seed 1":
        "8 whole rendered cells on drawn views",
    "netfusion up RUN/scenario.yaml": "needs an experiment's run folder; `netfusion up FILE` is run "
                                      "by tests/agents/cell/test_cell.py (up_runs)",
    "python bench/bench_pybullet_cell.py": "a benchmark of the rendered cell (bench/README.md)",
    "netfusion up apriltag": "a whole rendered cell tracked by markers; tests/agents/vision/test_fiducial.py "
                             "tracks the scenario's rendered views",
    "netfusion experiment --scenario apriltag --runs 64 --json out.json": "64 whole rendered cells: "
                                                                        "the README's measured figures",
    "python bench/bench_fiducial.py --worlds 6": "a benchmark on rendered views (bench/README.md)",
    "python bench/bench_target_selection.py --worlds 12": "a benchmark on rendered views (bench/README.md)",
    "python bench/bench_target_selection.py --name cam0:347,268": "renders and surveys the apriltag "
        "scenario; tests/agents/vision/test_target_select.py finds its hole the same way",
    "python bench/bench_target_selection.py --box cam0:327,248,368,289": "as --name, with a box",
    "netfusion experiment --scenario pybullet --target-in cam0 --runs 64 --seed 1": "64 whole rendered "
        "cells (minutes): the README's measured target-selection figures",
    "netfusion up pybullet --target-in cam0:U,V": "a rendered cell with a survey (30 s); the search "
        "itself runs on rendered frames in tests/agents/vision/test_target_select.py",
    "python -m tests.agents.cell.test_standby --runs 4 --late": "4 cells in a row with the standby "
        "started late; the suite's one standby cell starts it late",
    "python bench/bench_scale64.py --cameras N --contractors N --tasks 6 --fusion central '|' decentralised":
        "64 unit processes (GBs of memory): a benchmark, not a test",
    "netfusion up --standby": "tests/agents/cell/test_standby.py runs run_cell(standby=True), as up "
                              "--standby does, and SIGKILLs the manager mid-task",
    "netfusion manager --standby manager --id manager-b --scenario S": "the standby's own command line: "
        "run_cell(standby=True) starts it so in tests/agents/cell/test_standby.py",
    "python -m tests.agents.cell.test_standby --runs 20": "20 cells in a row (minutes): the README's "
        "measured takeover figures; the suite runs one of them",
    "python -m tests.agents.cell.test_fault_matrix --runs N": "every cell of the fault matrix N times (the "
                                                              "README's table); the suite runs four of them",
    "NETFUSION_FULL_MATRIX=1 python -m pytest tests/agents/cell/test_fault_matrix.py":
        "the whole fault matrix asserted (many cells)",
    "netfusion inject CAMERA FAULT '[NAME=VALUE' '...]'": "a synopsis; its instances above run",
    "netfusion inject unit-cam-xz dead --level sensor": "a sensor-level fault ends a contract: "
        "tests/agents/cell/test_faults_runtime.py (test_sensor_fault_injected_mid_task) injects it mid-task",
    "netfusion up pybullet --live": LIVE_CELL,
    "netfusion replay --live FILE": LIVE_CELL,
    "netfusion view": LIVE_CELL,
    "netfusion secure init PROFILE --tls": "names the flag a live view beyond loopback needs; "
                                           "the verb runs above",
    "python -m agents.live.layout CAM...": "writes a layout; tests/agents/live/test_layout.py checks "
                                           "the shipped one is the builder's",
    "python bench/bench_live.py --rounds N '[--hog]'": "a benchmark of the rendered cell with a viewer",
    "netfusion router --zenoh-config DIR/router.json5": SECURE_CELL,
    "netfusion sim --zenoh-config DIR/sim.json5 --scenario pybullet": SECURE_CELL,
    "netfusion sensor cam0 --zenoh-config DIR/sensor.unit-cam0.json5 --scenario pybullet": SECURE_CELL,
    "netfusion manager --zenoh-config DIR/manager.json5 --scenario pybullet": SECURE_CELL,
    "netfusion up --secure": "the whole cell on a fresh secure profile: tests/agents/cell/test_attacks.py "
                             "runs it (run_cell with secure=True) under attack",
    "netfusion record --zenoh-config DIR/recorder.json5 --out rec.mcap": SECURE_CELL,
    "netfusion inject --zenoh-config DIR/inject.json5 cam0 noisy": SECURE_CELL,
    "netfusion up pybullet --cameras http": "a whole rendered cell; tests/agents/cell/test_camera_sources.py "
                                            "runs the same cell (run_cell with the scenario and sim "
                                            "flags `--cameras http` gives), faults and all",
    "netfusion sim --http-cameras '[PORT]'": "a synopsis; the cell of `up --cameras http` starts it",
    "netfusion sensor CAMERA --source URL": "a synopsis; test_camera_sources.py starts units so",
    "netfusion sensor cam0 --source rtsp://192.0.2.10/stream1 --scenario my_cell.yaml --connect "
    "tcp/ROUTER:7447": "needs a real camera and the user's scenario",
    "python bench/bench_sources.py": "a benchmark of four rendered cells (bench/README.md)",
}


# --- reading the README -----------------------------------------------------------------------
@dataclass(frozen=True)
class Shown:
    """One command as the README shows it."""

    argv: tuple[str, ...]
    line: int
    output: tuple[str, ...] = ()
    exit_code: int = EXIT_OK
    background: bool = False

    @property
    def text(self) -> str:
        return shlex.join(self.argv)


def _tokens(code: str) -> list[str]:
    lexer = shlex.shlex(code, posix=True, punctuation_chars=True)
    lexer.whitespace_split = True
    return list(lexer)


def _commands(code: str, line: int, comment: str = "") -> list[Shown]:
    """The commands of one shell line (`a && b`, `a &`); a comment `exit N` gives the last one's
    exit code."""
    tokens = _tokens(code)
    background = tokens[-1:] == ["&"]
    tokens = tokens[:-1] if background else tokens
    parts: list[list[str]] = [[]]
    for token in tokens:
        if token == "&&":
            parts.append([])
        else:
            parts[-1].append(token)
    found = re.match(r"exit (\d+)", comment)
    code_of_last = int(found.group(1)) if found else EXIT_OK
    return [Shown(tuple(p), line, exit_code=code_of_last if i == len(parts) - 1 else EXIT_OK,
                  background=background and i == len(parts) - 1) for i, p in enumerate(parts)]


def _shell_block(body: str, first_line: int, console: bool) -> list[Shown]:
    shown: list[Shown] = []
    for offset, raw in enumerate(body.splitlines()):
        line = raw.rstrip()
        if console and not line.startswith("$ "):
            if line and shown:  # output of the command above
                last = shown[-1]
                shown[-1] = Shown(last.argv, last.line, (*last.output, line.strip()),
                                  last.exit_code, last.background)
            continue
        code, *comment = re.split(r"\s+#\s+", line.removeprefix("$ "), maxsplit=1)
        if code.strip():
            shown.extend(_commands(code, first_line + offset, "".join(comment).strip()))
    return shown


def fenced_blocks(text: str) -> Iterator[tuple[str, str, int]]:
    """(language, body, line of the body's first line) of every fenced block."""
    for m in re.finditer(r"^```(\S*)\n(.*?)^```$", text, re.M | re.S):
        yield m.group(1), m.group(2), text.count("\n", 0, m.start(2)) + 1


def shown_commands(text: str) -> list[Shown]:
    """Every command the README shows: in shell blocks, and in inline code that starts with a
    program (or an environment assignment before one)."""
    shown: list[Shown] = []
    for language, body, line in fenced_blocks(text):
        if language in SHELL_BLOCKS:
            shown.extend(_shell_block(body, line, console=language == "console"))
    prose = re.sub(r"^```.*?^```$", lambda m: "\n" * m.group(0).count("\n"), text, flags=re.M | re.S)
    for m in re.finditer(r"`([^`]+)`", prose):
        words = m.group(1).split()
        program = next((w for w in words if not re.fullmatch(r"[A-Z_]+=\S*", w)), "")
        if program in PROGRAMS and len(words) > 1:
            shown.extend(_commands(" ".join(words), prose.count("\n", 0, m.start()) + 1))
    return shown


def indented_code(text: str) -> list[int]:
    """Lines of indented (unfenced) code blocks, which would hide commands from the test."""
    prose = re.sub(r"^```.*?^```$", lambda m: "\n" * m.group(0).count("\n"), text, flags=re.M | re.S)
    lines = prose.splitlines()
    return [i + 1 for i, line in enumerate(lines)
            if line.startswith("    ") and line.strip() and (i == 0 or not lines[i - 1].strip())]


def inject_example(text: str) -> list[Shown]:
    """The console block that starts a cell in the background and injects into it."""
    for language, body, line in fenced_blocks(text):
        if language == "console":
            shown = _shell_block(body, line, console=True)
            if shown and shown[0].background:
                return shown
    raise AssertionError("the README shows no cell started in the background")


# --- running what it shows --------------------------------------------------------------------
@dataclass
class Ran:
    argv: list[str]
    code: int
    output: list[str]
    seconds: float


def program(argv: Sequence[str]) -> list[str]:
    """The argv to execute: `netfusion` is the installed script beside this interpreter (the
    module form of the same entry point where it is not installed as a script)."""
    if argv[0] != "netfusion":
        return list(argv)
    script = Path(sys.executable).with_name("netfusion")
    if script.is_file():
        return [str(script), *argv[1:]]
    return netfusion_command(argv[1:])


def environment(cells: Path) -> dict[str, str]:
    """The user's environment with a registry of cells of this module's own (README: cells
    register in $NETFUSION_CELLS), unbuffered so that output interleaves as on a terminal."""
    env = child_environment({"NETFUSION_CELLS": str(cells), "PYTHONUNBUFFERED": "1"})
    for name in ("NETFUSION_CONNECT", "NETFUSION_LISTEN", "NETFUSION_ROOT"):
        env.pop(name, None)
    return env


def run(argv: Sequence[str], cwd: Path, env: Mapping[str, str], timeout_s: float = 60.0) -> Ran:
    t0 = time.monotonic()
    done = subprocess.run(program(argv), cwd=cwd, env=dict(env), stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True, timeout=timeout_s, check=False)
    return Ran(list(argv), done.returncode, done.stdout.splitlines(), time.monotonic() - t0)


class Background:
    """A command run in the background, its output read as it comes; ended by its PID."""

    def __init__(self, argv: Sequence[str], cwd: Path, env: Mapping[str, str]) -> None:
        self.argv = list(argv)
        self.t0 = time.monotonic()
        self.process = subprocess.Popen(program(argv), cwd=cwd, env=dict(env), stdin=subprocess.DEVNULL,
                                        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        self._new: queue.Queue[str] = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            self.lines.append(line.rstrip("\n"))
            self._new.put(line)

    def wait_line(self, timeout_s: float) -> str:
        """The first line of output."""
        wait_until(lambda: self.lines or self.process.poll() is not None, timeout_s,
                   f"the first line of {shlex.join(self.argv)}")
        assert self.lines, f"{shlex.join(self.argv)} ended with {self.process.returncode}, saying nothing"
        return self.lines[0]

    def finish(self, timeout_s: float) -> Ran:
        try:
            code = self.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            code = terminate(self.process, grace_s=10.0)
        self._reader.join(5.0)
        return Ran(self.argv, code, list(self.lines), time.monotonic() - self.t0)

    def end(self) -> None:
        terminate(self.process, grace_s=10.0)
        self._reader.join(5.0)


def pattern(shown_line: str) -> re.Pattern[str]:
    """A shown output line as a pattern: `...` stands for anything."""
    return re.compile(".*".join(re.escape(part) for part in shown_line.split("...")))


def assert_shows(ran: Ran, expected: Sequence[str], exit_code: int) -> None:
    """The exit code, and every shown line in order among the output's lines."""
    told = f"{shlex.join(ran.argv)} (exit {ran.code}, {ran.seconds:.1f} s):\n" + "\n".join(ran.output)
    assert ran.code == exit_code, told
    lines = iter(ran.output)
    for line in expected:
        if line == "...":
            continue
        want = pattern(line)
        assert any(want.fullmatch(got.strip()) for got in lines), f"no line {line!r} in {told}"


def with_port(shown: Shown, port: int) -> tuple[list[str], list[str]]:
    """A shown `netfusion up` on a fresh port (README: `--port P`), and its shown output with
    that port for 7447."""
    output = [o.replace(f":{DEFAULT_PORT}", f":{port}") for o in shown.output]
    return [*shown.argv, "--port", str(port)], output


def replaced(text: str, changes: Mapping[str, str]) -> str:
    for old, new in changes.items():
        text = text.replace(old, new)
    return text


# --- the cells ----------------------------------------------------------------------------------
@dataclass
class CellRun:
    """A `netfusion up` and the inject lines run against it while it ran."""

    up: Ran
    injects: list[tuple[Shown, Ran]]
    run_dir: Path
    port: int
    expected_up: list[str] = field(default_factory=list)

    @property
    def recording(self) -> Path:
        return self.run_dir / "recording.mcap"


def wait_task_under_way(port: int, timeout_s: float) -> None:
    """Until the manager publishes its first telemetry (what the progress bar of `netfusion up`
    shows): by then the sim serves its cameras' fault keys."""
    heard = threading.Event()
    net = NetworkConfig(connect=[f"tcp/127.0.0.1:{port}"], root="nf")
    with open_session(net) as session:
        assert wait_connected(session, 10.0), "the cell's router is not reachable"
        subscriber = session.declare_subscriber(net.keys.pattern("manager_telemetry"), lambda _: heard.set())
        try:
            assert heard.wait(timeout_s), f"no telemetry within {timeout_s:g} s"
        finally:
            subscriber.undeclare()


def run_example(up: Shown, injects: Sequence[Shown], folder: Path, changes: Mapping[str, str],
                *, together: bool) -> CellRun:
    """Start the cell in the background on a fresh port, then the inject lines in order: one
    after the other once the task is under way, or (`together`) all at once as the router is
    up, as from several terminals (README: `inject` asks again until the sim serves the fault)."""
    cells = folder / "cells"
    cells.mkdir()
    env = environment(cells)
    port = free_tcp_port()
    argv, expected_up = with_port(up, port)
    cell = Background(argv, folder, env)
    started: list[Background] = []
    try:
        first = cell.wait_line(60.0)
        assert pattern(expected_up[0]).fullmatch(first), (first, expected_up[0])
        commands = [[replaced(a, changes) for a in shown.argv] for shown in injects]
        if together:
            started = [Background(c, folder, env) for c in commands]
            ran = [b.finish(30.0) for b in started]
        else:
            wait_task_under_way(port, 90.0)
            ran = [run(c, folder, env, timeout_s=30.0) for c in commands]
        ended = cell.finish(180.0)
    finally:
        for b in started:
            b.end()
        cell.end()
    folders = list((folder / "runs").iterdir())
    assert len(folders) == 1, folders
    return CellRun(ended, list(zip(injects, ran, strict=True)), folders[0], port, expected_up)


@pytest.fixture(scope="module")
def example() -> list[Shown]:
    return inject_example(README.read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def rendered(example: list[Shown], tmp_path_factory: pytest.TempPathFactory) -> CellRun:
    """`netfusion up pybullet &` and the README's inject lines, as shown."""
    up, *injects = example
    assert up.argv == ("netfusion", "up", "pybullet"), up
    return run_example(up, injects, tmp_path_factory.mktemp("rendered"), {}, together=False)


PACED_MOVE_MS = 400.0
"""The kinematic cell's moves paced for the inject lines: unpaced, its whole task (about 1.2 s,
its agents forked from a pre-imported interpreter) can end before an inject, a fresh interpreter,
has started on a loaded machine; paced, it lasts about 6 s."""


def paced_default(folder: Path) -> Path:
    """The default scenario (its name too) with the manager's moves at least PACED_MOVE_MS apart."""
    data = load_scenario().model_dump(mode="json")
    data["contracts"]["min_move_interval_ms"] = PACED_MOVE_MS
    path = folder / "default-paced.yaml"
    path.write_text(yaml.safe_dump(parse_scenario(data, "paced").model_dump(mode="json")))
    return path


@pytest.fixture(scope="module")
def kinematic(example: list[Shown], tmp_path_factory: pytest.TempPathFactory) -> CellRun:
    """`netfusion up FILE` (the default scenario, its moves paced) and the same inject lines with
    its camera, given as it starts: its whole run (about 6 s) is about as long as the unknown
    camera's 5 s deadline."""
    up, *injects = example
    folder = tmp_path_factory.mktemp("kinematic")
    kinematic_up = Shown(("netfusion", "up", str(paced_default(folder))), up.line, up.output,
                         up.exit_code, background=True)
    return run_example(kinematic_up, injects, folder, KINEMATIC, together=True)


def assert_up_as_described(cell: CellRun, scenario: str) -> None:
    """README: the endpoint on the first line, then a summary and the run folder (cell.json with
    endpoint, root and pid; the effective scenario; every process's log; recording.mcap); exit
    code 0 means the task succeeded."""
    up = cell.up
    told = "\n".join(up.output)
    assert up.output[0] == f"netfusion up: router tcp/127.0.0.1:{cell.port}, root 'nf'", told
    assert re.fullmatch(rf"{scenario}-\d{{8}}-\d{{6}}", cell.run_dir.name), cell.run_dir
    assert f"run folder runs/{cell.run_dir.name}" in up.output[1], told
    summary = [line for line in up.output if line.startswith("task ")]
    assert len(summary) == 1, told
    said = "task succeeded: " if up.code == EXIT_OK else "task FAILED: "
    assert summary[0].startswith(said), (up.code, told)
    assert up.code in (0, 1), (up.code, told)
    entry = json.loads((cell.run_dir / "cell.json").read_text(encoding="utf-8"))
    assert entry["endpoint"] == f"tcp/127.0.0.1:{cell.port}" and entry["root"] == "nf", entry
    assert entry["pid"] == cell_pid(cell), entry
    assert (cell.run_dir / "scenario.yaml").is_file()
    logs = {p.stem for p in (cell.run_dir / "logs").iterdir()}
    assert {"router", "recorder", "sim", "manager"} <= logs, logs
    assert any(name.startswith("sensor") for name in logs), logs
    assert cell.recording.is_file()
    print(f"{shlex.join(up.argv)}: exit {up.code} in {up.seconds:.1f} s; {summary[0]}")


def cell_pid(cell: CellRun) -> int:
    return int(json.loads((cell.run_dir / "cell.json").read_text())["pid"])


def assert_inject_lines(cell: CellRun, changes: Mapping[str, str]) -> None:
    for shown, ran in cell.injects:
        expected = [replaced(o, changes).replace(f":{DEFAULT_PORT}", f":{cell.port}") for o in shown.output]
        assert_shows(ran, expected, shown.exit_code)
        print(f"{shlex.join(ran.argv)}: exit {ran.code} in {ran.seconds:.1f} s")


def fault_logs(path: Path) -> list[dict]:
    return [m for topic, m in read_json(path) if topic.endswith("/log/inject/fault")]


def assert_recording_shows_the_fault(cell: CellRun, camera: str, level: str) -> float:
    """The applied exchange and its effect (the faulted view's measured noise far above the clean
    views'); nothing sent for the bad parameter; nobody answering for the unknown camera. Returns
    the ratio of the noises."""
    logs = fault_logs(cell.recording)
    # inject asks again while no answer came (a loaded sim may answer both asks): every answered
    # exchange is the same fault, applied, by one target; the first one counts.
    answered = [log for log in logs if log["replies"]]
    assert answered, logs
    for log in answered:
        assert log["key"] == f"nf/cam/{camera}/fault", log["key"]
        assert log["request"]["fault"] == "noisy" and log["request"]["params"] == {"sigma_px": 20.0}
        [reply] = log["replies"]
        ack = reply["payload"]
        assert (ack["code"], ack["level"], ack["params"]) == ("applied", level, {"sigma_px": 20.0}), ack
    ack = answered[0]["replies"][0]["payload"]
    assert not [g for g in logs if "bogus" in g["request"]["params"]], "a bad parameter was sent"
    untaken = [g for g in logs if g["key"] == "nf/cam/nosuchcam/fault"]
    assert untaken and not any(g["replies"] for g in untaken), untaken
    records = list(read_json(cell.recording))
    [result] = [m for topic, m in records if topic.endswith("/result")]
    assert ack["stamp_ns"] < result["stamp_ns"], "the fault was applied after the task"
    if level == "features":  # the kinematic sim's output itself: the target's points jitter
        ratio = rise(feature_spread(records, ack["stamp_ns"], camera), camera, "features' target spread")
        assert ratio is not None and ratio >= FEATURE_RISE, ratio
        return ratio
    else:  # what the unit measured and said: bids, measurements, the fusion's inputs
        ratios = [rise({c: [n for s, n in seen if s > ack["stamp_ns"] or c != camera]
                        for c, seen in by_camera.items()}, camera, f"{kind} noise")
                  for kind, by_camera in reported_noise(records).items()]
        ratio = max((r for r in ratios if r is not None), default=None)
    assert ratio is not None and ratio >= NOISE_RISE, ratio
    return ratio


def rise(figures: Mapping[str, Sequence[float]], camera: str, what: str) -> float | None:
    """The faulted camera's largest figure over the clean cameras' largest (None without both)."""
    faulted = figures.get(camera, [])
    clean = [n for c, seen in figures.items() if c != camera for n in seen]
    if not faulted or not clean:
        return None
    ratio = max(faulted) / max(clean)
    print(f"{camera}: {what} {min(faulted):.2f}-{max(faulted):.2f} px after the fault, the clean "
          f"views' at most {max(clean):.2f} px (x{ratio:.0f})")
    return ratio


def feature_spread(
    records: Sequence[tuple[str, dict]], after_ns: int, faulted: str
) -> dict[str, list[float]]:
    """Per camera, the RMS over both axes of the sample spread of the (static) target's points in
    its features: the faulted camera's published after `after_ns`, the others' over the task."""
    points: dict[str, list[tuple[float, float]]] = {}
    for topic, m in records:
        if not (topic.endswith("/features") and m.get("target_px")):
            continue
        if m["stamp_ns"] > after_ns or m.get("camera_id") != faulted:
            points.setdefault(m["camera_id"], []).append(tuple(m["target_px"]))
    spread = {}
    for camera, seen in points.items():
        assert len(seen) >= (MIN_FAULTED_FRAMES if camera == faulted else MIN_CLEAN_FRAMES), (
            camera, len(seen))
        us, vs = zip(*seen, strict=True)
        spread[camera] = [((statistics.variance(us) + statistics.variance(vs)) / 2) ** 0.5]
    return spread


def reported_noise(records: Sequence[tuple[str, dict]]) -> dict[str, dict[str, list[tuple[int, float]]]]:
    """Kind -> camera -> (stamp, noise) of every measured noise in the recording: the units' bids
    (`propose`) and measurements (`inform`), and the fusion's inputs (`fusion`)."""
    noise: dict[str, dict[str, list[tuple[int, float]]]] = {"propose": {}, "inform": {}, "fusion": {}}
    for topic, m in records:
        said = [(m["stamp_ns"], o) for o in m["observations"]] if topic.endswith("/fusion") else []
        replies = m.get("replies") if isinstance(m.get("replies"), list) else []
        said += [(r["payload"]["stamp_ns"], r["payload"]) for r in replies
                 if isinstance(r.get("payload"), dict) and r["payload"].get("kind") in ("propose", "inform")]
        for stamp, figure in said:
            kind = "fusion" if topic.endswith("/fusion") else figure["kind"]
            if figure.get("noise_px") is not None:
                noise[kind].setdefault(figure["camera_id"], []).append((stamp, figure["noise_px"]))
    return noise

# --- the tests: the list ------------------------------------------------------------------------
def test_every_readme_command_is_run_or_listed() -> None:
    text = README.read_text(encoding="utf-8")
    assert not indented_code(text), f"show commands in fenced blocks (lines {indented_code(text)})"
    shown = {s.text for s in shown_commands(text)}
    unlisted = sorted(shown - RUN.keys() - NOT_RUN.keys())
    assert not unlisted, f"README commands neither run nor listed with a reason: {unlisted}"
    gone = sorted((RUN.keys() | NOT_RUN.keys()) - shown)
    assert not gone, f"listed commands the README no longer shows: {gone}"
    assert not RUN.keys() & NOT_RUN.keys()
    missing = {c: t for c, t in RUN.items() if not callable(globals().get(t))}
    assert not missing, missing
    assert all(reason.strip() for reason in NOT_RUN.values())


def test_every_shown_netfusion_command_parses() -> None:
    """What is not run still names a verb and flags that exist (synopses with [...] aside)."""
    parser = build_parser()
    for shown in shown_commands(README.read_text(encoding="utf-8")):
        argv = list(shown.argv)
        if argv[0] != "netfusion" or "--help" in argv or any("[" in a for a in argv):
            continue
        try:
            parser.parse_args(argv[1:])
        except SystemExit as e:
            pytest.fail(f"README line {shown.line}: {shown.text} does not parse ({e})")


def test_the_servo_example_runs_as_commented() -> None:
    [code] = [body for language, body, _ in fenced_blocks(README.read_text(encoding="utf-8"))
              if language == "python"]
    namespace: dict[str, object] = {}
    exec(compile(code, "README.md", "exec"), namespace)
    command = namespace["command"]
    assert type(command).__name__ == "Move", command
    assert tuple(command.displacement_mm) == (50, 0, 0) and command.kind == "test", command  # type: ignore[attr-defined]


def test_help_of_every_verb(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`netfusion --help` (the installed script) lists every verb; `netfusion VERB --help`, for
    each verb, explains it and exits 0 (through the script's entry point in this process: the
    same argv, without a dozen interpreters starting on a 2-core machine)."""
    ran = run(["netfusion", "--help"], tmp_path, environment(tmp_path))
    assert ran.code == EXIT_OK and ran.output[0].startswith("usage: netfusion"), ran.output
    listing = "\n".join(ran.output)
    assert all(re.search(rf"^\s+{verb}\s", listing, re.M) for verb in VERBS), listing
    for verb in VERBS:
        with pytest.raises(SystemExit) as ended:
            main([verb, "--help"])
        assert ended.value.code == EXIT_OK, verb
        assert capsys.readouterr().out.startswith(f"usage: netfusion {verb}"), verb


def test_secure_init_writes_every_role_file(tmp_path: Path) -> None:
    """`netfusion secure init DIR --host ROUTER_ADDR --tls --mutual` writes the files that the
    README's secure cell starts its processes with."""
    text = README.read_text(encoding="utf-8")
    named = {a.removeprefix("DIR/") for s in shown_commands(text) for a in s.argv if a.startswith("DIR/")}
    assert named >= {"router.json5", "inject.json5"}, named
    ran = run(["netfusion", "secure", "init", "DIR", "--host", "127.0.0.1", "--tls", "--mutual",
               "--scenario", "pybullet"], tmp_path, environment(tmp_path))
    assert ran.code == EXIT_OK, ran.output
    written = {p.name for p in (tmp_path / "DIR").iterdir()}
    assert named <= written, (named, written)


# --- the tests: the cells -------------------------------------------------------------------------
@pytest.mark.cell
def test_rendered_cell_takes_the_readme_inject_lines(rendered: CellRun) -> None:
    assert_up_as_described(rendered, "pybullet")
    assert_inject_lines(rendered, {})
    assert_recording_shows_the_fault(rendered, "cam0", "image")


@pytest.mark.cell
def test_kinematic_cell_answers_the_same_inject_lines(kinematic: CellRun, tmp_path: Path) -> None:
    # `netfusion up` as the README shows it, alone (its task is too short to inject into)
    port = free_tcp_port()
    argv, _ = with_port(Shown(("netfusion", "up"), "", [], 0), port)
    plain = Background(argv, tmp_path, environment(tmp_path))
    try:
        ran = plain.finish(120.0)
    finally:
        plain.end()
    assert ran.code == EXIT_OK, ran.output
    assert ran.output[0] == f"netfusion up: router tcp/127.0.0.1:{port}, root 'nf'", ran.output
    [folder] = list((tmp_path / "runs").iterdir())
    assert re.fullmatch(r"default-\d{8}-\d{6}", folder.name), folder
    assert_up_as_described(kinematic, "default")
    assert_inject_lines(kinematic, KINEMATIC)
    assert_recording_shows_the_fault(kinematic, KINEMATIC["cam0"], "features")
    # The command line's table says what this cell's inject prints.
    applied = kinematic.injects[0][1].output[-1]
    assert f"prints `{applied}`" in README.read_text(encoding="utf-8"), applied


@pytest.mark.cell
def test_replay_check_reproduces_both_cells(rendered: CellRun, kinematic: CellRun, tmp_path: Path) -> None:
    for cell in (rendered, kinematic):
        ran = run(["netfusion", "replay", "--check", str(cell.recording)], tmp_path, environment(tmp_path))
        assert ran.code == EXIT_OK, ran.output
        assert re.fullmatch(rf"{re.escape(str(cell.recording))}: 1 task\(s\), \d+ fusion steps "
                            r"reproduced bit for bit", ran.output[-1]), ran.output


@pytest.mark.cell
def test_record_recover_rewrites_a_cut_recording(kinematic: CellRun, tmp_path: Path) -> None:
    """`netfusion record --recover CUT --out FIXED` on a recording cut short inside the record
    after its first chunk: a complete, indexed file of what survived. (Cut where a chunk ends,
    not at half the file: how many chunks a run writes depends on how long it ran, and a run
    of under a second writes one.)"""
    whole = kinematic.recording.read_bytes()
    with kinematic.recording.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.chunk_indexes and summary.statistics is not None
    first = min(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    cut, fixed = tmp_path / "cut.mcap", tmp_path / "fixed.mcap"
    cut.write_bytes(whole[: first.chunk_start_offset + first.chunk_length + 5])
    ran = run(["netfusion", "record", "--recover", str(cut), "--out", str(fixed)], tmp_path,
              environment(tmp_path))
    assert ran.code == EXIT_OK, ran.output
    found = re.fullmatch(r"recovered (\d+) messages on \d+ channels from .* to .*", ran.output[0])
    assert found and int(found.group(1)) > 0, ran.output
    # the cut kept the first chunk: what the rest held (and the summary) is lost
    assert int(found.group(1)) <= summary.statistics.message_count
    with fixed.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == int(found.group(1))


@pytest.mark.cell
def test_router_registers_and_a_replay_reaches_it(kinematic: CellRun, tmp_path: Path) -> None:
    """`netfusion router --listen tcp/0.0.0.0:PORT --insecure` registers while it runs, so `netfusion replay
    FILE --speed 10` finds it with no flag; a subscriber hears every message it replays."""
    cells = tmp_path / "cells"
    cells.mkdir()
    env = environment(cells)
    port = free_tcp_port()
    router = Background(["netfusion", "router", "--listen", f"tcp/0.0.0.0:{port}", "--insecure"],
                        tmp_path, env)
    heard: list[str] = []
    try:
        assert router.wait_line(30.0).startswith(f"netfusion router: listening on tcp/0.0.0.0:{port}")
        entries = list(cells.iterdir())
        assert len(entries) == 1 and f"tcp/127.0.0.1:{port}" in entries[0].read_text(), entries
        net = NetworkConfig(connect=[f"tcp/127.0.0.1:{port}"], root="nf")
        with open_session(net) as session:
            assert wait_connected(session, 10.0)
            subscriber = session.declare_subscriber("nf/**", lambda s: heard.append(str(s.key_expr)))
            try:
                ran = run(["netfusion", "replay", str(kinematic.recording), "--speed", "10"], tmp_path, env)
                assert ran.code == EXIT_OK, ran.output
                found = re.search(r"replayed (\d+) messages on \d+ keys", ran.output[-1])
                assert found, ran.output
                wait_until(lambda: len(heard) >= int(found.group(1)), 10.0, "every replayed message")
                assert len(heard) == int(found.group(1)), (len(heard), ran.output)
            finally:
                subscriber.undeclare()
    finally:
        ended = router.finish(0.0)
    assert ended.code == EXIT_OK and ended.output[-1] == "netfusion router: stopped", ended.output
    assert not list(cells.iterdir()), "the router's registration outlived it"

