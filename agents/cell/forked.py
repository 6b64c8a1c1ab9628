"""The launcher's side of the zygote (`agents.cell.zygote`): agents forked from a pre-imported
interpreter, each seen as a process with the part of `subprocess.Popen` the cell uses."""

from __future__ import annotations

import atexit
import contextlib
import json
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

from agents.io.zenoh_session import pid_alive


def _exists(pid: int) -> bool:
    """Whether `pid` still runs: a zombie nobody reaps (an init that does not) has ended."""
    if not pid_alive(pid):
        return False
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True  # no /proc here: it answers signals, so it is there
    return stat.rpartition(")")[2].split()[:1] != ["Z"]


PROJECT_ROOT = Path(__file__).resolve().parents[2]
"""Folder holding the top-level packages, put on the children's PYTHONPATH and sys.path."""


def module_command(module: str, argv: Sequence[str] = ()) -> list[str]:
    """`python -m module *argv` under this interpreter, with the project's folder put first on
    the child's sys.path by the command itself: PYTHONPATH (`child_environment`) is not enough
    where the interpreter does not take the environment as given (-E, a wrapper script that
    sets PYTHONPATH its own way), and such a child could not import `agents`."""
    boot = (f"import runpy, sys; sys.path.insert(0, {str(PROJECT_ROOT)!r}); "
            f"runpy.run_module({module!r}, run_name='__main__', alter_sys=True)")
    return [sys.executable, "-c", boot, *argv]



class ZygoteError(RuntimeError):
    """The zygote could not start, or is gone."""


class ForkedProcess:
    """An agent forked by the zygote: its PID, and its exit code once the zygote reaped it.
    Signals go to its PID, as to any process of the cell."""

    def __init__(self, pid: int, args: Sequence[str], zygote: Zygote) -> None:
        self.pid = pid
        self.args = list(args)
        self.returncode: int | None = None
        self._zygote = zygote
        self._ended = threading.Event()

    def _end(self, code: int) -> None:
        self.returncode = code
        self._ended.set()

    def poll(self) -> int | None:
        if self.returncode is None and not self._zygote.alive and not _exists(self.pid):
            # its zygote is gone, and with it the only one told how it ended: it ended, and
            # how is not known (while it runs on, it is running: signals still reach it)
            self._end(-signal.SIGKILL)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._ended.wait(0.1 if deadline is None else
                                   min(0.1, max(deadline - time.monotonic(), 0.0))):
            if self.poll() is not None:
                break
            if deadline is not None and time.monotonic() >= deadline:
                raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
        assert self.returncode is not None
        return self.returncode


class Zygote:
    """One zygote process and the reader of its pipe; `fork` starts an agent from it."""

    def __init__(self, env: Mapping[str, str], timeout_s: float = 60.0) -> None:
        self._process = subprocess.Popen(
            module_command("agents.cell.zygote"), env=dict(env), stdin=subprocess.PIPE,
            stdout=subprocess.PIPE, start_new_session=True,
        )
        assert self._process.stdin is not None and self._process.stdout is not None
        self._in, self._out = self._process.stdin, self._process.stdout
        self._lock = threading.Lock()  # one request at a time: replies come in order
        self._reply = threading.Condition()
        self._replies: list[dict[str, object]] = []
        self._children: dict[int, ForkedProcess] = {}
        self._exits: dict[int, int] = {}  # exits heard before their fork's reply was taken
        self._ready = threading.Event()
        self.alive = True
        self._reader = threading.Thread(target=self._read, name="zygote-reader", daemon=True)
        self._reader.start()
        if not self._ready.wait(timeout_s) or not self.alive:
            self.close()
            raise ZygoteError(f"the zygote did not come up within {timeout_s:g} s")

    def _read(self) -> None:
        for line in self._out:
            try:
                message = json.loads(line)
            except ValueError:
                continue
            if "ready" in message:
                self._ready.set()
            elif "exit" in message:
                pid, code = int(message["exit"]), int(message["code"])
                with self._reply:
                    child = self._children.pop(pid, None)
                    if child is None:
                        self._exits[pid] = code
                if child is not None:
                    child._end(code)
            else:
                with self._reply:
                    self._replies.append(message)
                    self._reply.notify_all()
        self.alive = False
        self._ready.set()
        with self._reply:
            self._reply.notify_all()

    def fork(self, command: Sequence[str], argv: Sequence[str], env: Mapping[str, str],
             log_path: str | Path, timeout_s: float = 10.0) -> ForkedProcess:
        """Fork `netfusion *argv` with exactly `env`, its output appended to `log_path`."""
        # `ps` and `pkill -f` see what a fresh agent started by hand would show
        title = " ".join([sys.executable, "-m", "agents.cli", *argv])
        request = json.dumps({"argv": list(argv), "env": dict(env), "log": str(log_path),
                              "title": title})
        with self._lock:
            if not self.alive:
                raise ZygoteError("the zygote is gone")
            try:
                self._in.write(request.encode() + b"\n")
                self._in.flush()
            except OSError as e:
                raise ZygoteError(f"the zygote is gone: {e}") from None
            with self._reply:
                if not self._reply.wait_for(lambda: self._replies or not self.alive, timeout_s):
                    raise ZygoteError(f"the zygote did not fork within {timeout_s:g} s")
                if not self._replies:
                    raise ZygoteError("the zygote is gone")
                reply = self._replies.pop(0)
                if "pid" not in reply:
                    raise ZygoteError(str(reply.get("error", reply)))
                child = ForkedProcess(int(str(reply["pid"])), command, self)
                code = self._exits.pop(child.pid, None)
                if code is None:
                    self._children[child.pid] = child
        if code is not None:
            child._end(code)
        return child

    def close(self) -> None:
        """End the zygote: closing its input makes it end its children, then itself."""
        with contextlib.suppress(OSError):
            self._in.close()
        try:
            self._process.wait(10.0)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait()
        self.alive = False


_shared: Zygote | None = None
_shared_lock = threading.Lock()


def shared_zygote(env: Mapping[str, str]) -> Zygote | None:
    """This process's zygote, started on first use (None where it cannot start: agents are
    then started as fresh interpreters). It lives until this process exits."""
    global _shared
    with _shared_lock:
        if _shared is None or not _shared.alive:
            try:
                _shared = Zygote(env)
            except (OSError, ZygoteError):
                _shared = None
                return None
            atexit.register(_shared.close)
        return _shared
