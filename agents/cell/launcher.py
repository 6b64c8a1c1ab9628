"""Start netfusion processes and reap them: a router plus agents, never a process left behind.

Processes are started with subprocess (forking after a Zenoh session is open hangs the child)
and tracked by PID; every one is signalled by its PID alone.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import IO, TYPE_CHECKING, Self

from agents.cell.forked import PROJECT_ROOT, ForkedProcess, ZygoteError, module_command, shared_zygote
from agents.io.zenoh_session import NetworkConfig

if TYPE_CHECKING:
    from agents.cell.security import Profile

Child = subprocess.Popen[bytes] | ForkedProcess
"""A process of the cell: started fresh, or forked from the zygote."""
RESIGNAL_S = 0.5
"""While a process asked to end has not, SIGTERM goes again this often (s)."""


class CellError(RuntimeError):
    """A process of the cell could not be started or did not come up."""


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port nobody listens on right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def port_in_use(host: str, port: int) -> bool:
    """Whether a socket holds host:port: a listener, or one bound to it.

    The probe sets SO_REUSEADDR, as Zenoh's listener does, so connections of an ended cell
    still in TIME_WAIT on that port (about 60 s) do not count: the router binds it fine.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except OSError:
            return True
        return False


def tcp_address(endpoint: str) -> tuple[str, int]:
    """(host, port) of a 'tcp/host:port' endpoint."""
    proto, _, address = endpoint.partition("/")
    host, _, port = address.rpartition(":")
    if proto != "tcp" or not host or not port.isdigit():
        raise ValueError(f"{endpoint!r} is not a tcp/host:port endpoint")
    return host.strip("[]"), int(port)


def child_environment(env: Mapping[str, str] | None = None) -> dict[str, str]:
    """This process's environment plus `env`, with the project importable by `python -m`."""
    merged = {**os.environ, **(env or {})}
    # An agent's linear algebra is a few small matrices; OpenBLAS's worker threads only spin,
    # taking the cores from the other processes of the cell (0.1 s of CPU each at start-up).
    merged.setdefault("OPENBLAS_NUM_THREADS", "1")
    paths = [str(PROJECT_ROOT), *filter(None, merged.get("PYTHONPATH", "").split(os.pathsep))]
    merged["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(paths))
    return merged


def netfusion_command(argv: Sequence[str]) -> list[str]:
    """The command line of `netfusion *argv` under this interpreter."""
    return module_command("agents.cli", argv)


def spawn_command(
    command: Sequence[str],
    *,
    env: Mapping[str, str] | None = None,
    log_path: str | Path | None = None,
) -> subprocess.Popen[bytes]:
    """Run `command` as a new process (own session, so a terminal's Ctrl-C is ours alone).

    With `log_path`, its stdout and stderr go to that file; otherwise they are inherited.
    """
    log: IO[bytes] | None = None
    if log_path is not None:
        log = Path(log_path).open("ab")  # noqa: SIM115 -- the child holds it; closed below
    try:
        return subprocess.Popen(
            list(command),
            env=child_environment(env),
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT if log is not None else None,
            start_new_session=True,
        )
    finally:
        if log is not None:
            log.close()  # the child has its own descriptor now


def spawn(
    argv: Sequence[str],
    *,
    env: Mapping[str, str] | None = None,
    log_path: str | Path | None = None,
) -> subprocess.Popen[bytes]:
    """Run `netfusion *argv` as a new process (see `spawn_command`)."""
    return spawn_command(netfusion_command(argv), env=env, log_path=log_path)


def wait_listening(
    host: str, port: int, timeout_s: float, process: Child | None = None
) -> None:
    """Return once host:port accepts TCP; CellError at the timeout or if `process` dies."""
    deadline = time.monotonic() + timeout_s
    while True:
        if process is not None and process.poll() is not None:
            raise CellError(
                f"process {process.pid} exited with {process.returncode} before listening"
            )
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return
        except OSError:
            if time.monotonic() >= deadline:
                raise CellError(f"nothing listens on {host}:{port} after {timeout_s:g} s") from None
            time.sleep(0.02)


def terminate(process: Child, grace_s: float) -> int:
    """SIGTERM by PID, wait up to `grace_s`, then SIGKILL; returns the exit code."""
    _end_together([process], grace_s)
    return process.wait()


def network_environment(net: NetworkConfig) -> dict[str, str]:
    """Environment variables that point a child's `network_from_args` at `net`."""
    return {
        "NETFUSION_CONNECT": ",".join(net.connect),
        "NETFUSION_LISTEN": ",".join(net.listen),
        "NETFUSION_ROOT": net.root,
    }


class Processes:
    """Named child processes, tracked by PID; `close` (or leaving `with`) ends them all."""

    def __init__(
        self,
        *,
        env: Mapping[str, str] | None = None,
        log_dir: str | Path | None = None,
        grace_s: float = 5.0,
        preload: bool = True,
    ) -> None:
        self.env = dict(env or {})
        self._log_dir = None if log_dir is None else Path(log_dir)
        self._grace_s = grace_s
        self._processes: dict[str, Child] = {}
        # Agents with a log file are forked from a pre-imported interpreter (agents.cell.zygote)
        # where one can start; `preload=False` starts each as a fresh interpreter.
        self.preload = preload and self._log_dir is not None
        self._restore_sigterm = False

    def __enter__(self) -> Self:
        # SIGTERM would end this process without unwinding, leaving the children behind.
        in_main = threading.current_thread() is threading.main_thread()
        if in_main and signal.getsignal(signal.SIGTERM) == signal.SIG_DFL:
            signal.signal(signal.SIGTERM, _exit_on_sigterm)
            self._restore_sigterm = True
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
        if self._restore_sigterm:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            self._restore_sigterm = False

    @property
    def names(self) -> list[str]:
        """Every process name started so far, in start order."""
        return list(self._processes)

    def process(self, name: str) -> Child:
        """The process started under `name` (KeyError if none)."""
        return self._processes[name]

    def log_path(self, name: str) -> Path | None:
        """Where the output of `name` goes, when there is a log folder."""
        return None if self._log_dir is None else self._log_dir / f"{name}.log"

    def log_tail(self, name: str, lines: int = 5) -> str:
        """The last lines of the output of `name`, indented, for error messages."""
        path = self.log_path(name)
        if path is None or not path.is_file():
            return ""
        tail = path.read_text(errors="replace").splitlines()[-lines:]
        return "".join(f"\n  {name}: {line}" for line in tail)

    def start(self, name: str, argv: Sequence[str]) -> Child:
        """Start (or restart, once the old one ended) process `name` running `netfusion *argv`."""
        zygote = shared_zygote(child_environment()) if self.preload else None
        if zygote is None:
            return self.start_command(name, netfusion_command(argv))
        self._check_restart(name)
        log = self.log_path(name)
        assert log is not None
        log.parent.mkdir(parents=True, exist_ok=True)
        try:
            process: Child = zygote.fork(netfusion_command(argv), argv, child_environment(self.env), log)
        except ZygoteError:
            return self.start_command(name, netfusion_command(argv))
        self._processes[name] = process
        return process

    def _check_restart(self, name: str) -> None:
        old = self._processes.get(name)
        if old is not None and old.poll() is None:
            raise CellError(f"{name} is still running (pid {old.pid})")

    def start_command(self, name: str, command: Sequence[str]) -> Child:
        """Start process `name` running any `command` (with the project importable)."""
        self._check_restart(name)
        if self._log_dir is not None:
            self._log_dir.mkdir(parents=True, exist_ok=True)
        process = spawn_command(command, env=self.env, log_path=self.log_path(name))
        self._processes[name] = process
        return process

    def stop(self, name: str) -> int:
        """SIGTERM `name`, SIGKILL it after the grace period; its exit code."""
        return terminate(self._processes[name], self._grace_s)

    def stop_together(self, names: Sequence[str]) -> dict[str, int]:
        """SIGTERM every one of `names` at once (they wind down in parallel, not one grace after
        another), SIGKILL those left after the grace period; their exit codes."""
        _end_together([self._processes[n] for n in names], self._grace_s)
        return {n: self._processes[n].wait() for n in names}

    def kill(self, name: str) -> int:
        """SIGKILL `name` by its PID; its exit code."""
        process = self._processes[name]
        if process.poll() is None:
            os.kill(process.pid, signal.SIGKILL)
        return process.wait()

    def close(self, last: Sequence[str] = ()) -> None:
        """End every process, those named in `last` after the others (idempotent)."""
        first = [p for n, p in self._processes.items() if n not in last]
        _end_together(first, self._grace_s)
        _end_together([self._processes[n] for n in last if n in self._processes], self._grace_s)


class Cell(Processes):
    """A router on a free (or given) port and named agent processes around it.

    Agents learn the router's endpoint and the key root from the environment
    (`NETFUSION_CONNECT`, `NETFUSION_ROOT`); flags in their argv still win. Leaving the
    `with` block, also on an exception, SIGTERMs every process (agents first, router last),
    waits `grace_s` and SIGKILLs what is left. With a secure `profile` (written for this port),
    every process is started with its own identity's Zenoh file, and `net` is the watcher's.
    """

    ROUTER = "router"

    def __init__(
        self,
        agents: Mapping[str, Sequence[str]] | None = None,
        *,
        root: str = "nf",
        port: int | None = None,
        log_dir: str | Path | None = None,
        env: Mapping[str, str] | None = None,
        router_timeout_s: float = 15.0,
        grace_s: float = 5.0,
        profile: Profile | None = None,
        preload: bool = True,
    ) -> None:
        self.port = free_tcp_port() if port is None else port
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.net = NetworkConfig(connect=[self.endpoint], listen=[self.endpoint], root=root)
        super().__init__(
            env={**(env or {}), **network_environment(self.net)}, log_dir=log_dir, grace_s=grace_s,
            preload=preload,
        )
        self.profile = profile
        if profile is not None:
            from agents.io.zenoh_session import network_from_args

            watch = argparse.Namespace(zenoh_config=profile.role("watch"), wait=None)
            self.net = network_from_args(watch, discover=False)
            self.endpoint = self.net.connect[0]
        self._agents = dict(agents or {})
        self._router_timeout_s = router_timeout_s

    def __enter__(self) -> Self:
        super().__enter__()
        try:
            # `netfusion up` registers its cell itself (before the router listens)
            router = self.start(self.ROUTER, ["router", "--no-register"])
            try:
                wait_listening("127.0.0.1", self.port, self._router_timeout_s, router)
            except CellError as exc:
                tail = self.log_tail(self.ROUTER)
                raise CellError(f"router did not come up: {exc}{tail}") from None
            for name, argv in self._agents.items():
                self.start(name, argv)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def start(self, name: str, argv: Sequence[str]) -> Child:
        """As `Processes.start`; in a secure cell with `name`'s own Zenoh file."""
        if self.profile is not None:
            argv = [*argv, "--zenoh-config", str(self.profile.of_process(name, list(argv)))]
            if name == self.ROUTER:
                argv.append("--log-refusals")
        return super().start(name, argv)

    def close(self, last: Sequence[str] = ()) -> None:
        """End every process, agents before the router (idempotent)."""
        super().close([*last, self.ROUTER])


def _exit_on_sigterm(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)


def _end_together(processes: Sequence[Child], grace_s: float) -> None:
    """SIGTERM all by PID at once so they wind down in parallel, then SIGKILL the stragglers.

    SIGTERM goes again every `RESIGNAL_S` to those still running: a signal can be lost (one
    that reaches a process while a debugger or profiler holds it stopped is dropped), and a
    recorder killed for a lost SIGTERM leaves its recording without an index. Asking again is
    harmless: an agent ignores every SIGTERM after its first (`install_signal_handlers`).
    """
    running = [p for p in processes if p.poll() is None]
    deadline = time.monotonic() + grace_s
    while running:
        for process in running:
            with contextlib.suppress(ProcessLookupError):
                os.kill(process.pid, signal.SIGTERM)
        until = min(deadline, time.monotonic() + RESIGNAL_S)
        for process in running:
            with contextlib.suppress(subprocess.TimeoutExpired):
                process.wait(max(0.0, until - time.monotonic()))
        running = [p for p in running if p.poll() is None]
        if time.monotonic() >= deadline:
            break
    for process in running:
        with contextlib.suppress(ProcessLookupError):
            os.kill(process.pid, signal.SIGKILL)
        process.wait()
