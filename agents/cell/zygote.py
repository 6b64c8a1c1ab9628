"""A pre-imported interpreter that forks a cell's agents, so each skips its own start-up.

Importing numpy, pydantic, the protocol's models, OpenCV and an agent takes about 0.8 s of CPU
per process; a cell of eight processes on two cores spent most of its start-up there. The
zygote imports once, then forks one child per agent: each child is still a process of its own,
with its own Zenoh session (none is open in the zygote: a fork after a session opens hangs),
its own PID, log file, environment and exit code. The world's modules (PyBullet, the renderer,
the kinematic world) are not imported here: a method agent must not hold them, so the sim
imports them after its fork, as a process started fresh would.

Its pipe speaks JSON lines. In: `{"argv": [...], "env": {...}, "log": PATH, "title": TEXT}`, one
per agent (`title`: the command line `ps` shows for it).
Out: `{"ready": PID}` once imported; `{"pid": N}` per request, in order (or `{"error": TEXT}`);
`{"exit": N, "code": C}` when a child ends, C as subprocess gives it (-SIG when signalled). At
the end of its input (its owner ended) it ends its children: SIGTERM, then SIGKILL.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import selectors
import signal
import sys
import time
import traceback

from setproctitle import setproctitle

PRELOAD = (
    "numpy",
    "cv2",
    "zenoh",
    "agents.cli",
    "agents.cli.router",
    "agents.cli.record",
    "agents.cli.sensor",
    "agents.cli.manager",
    "agents.cli.sim",
    "agents.sensor_agent",
    "agents.manager_agent",
    "agents.recorder_agent",
)
WORLD_MODULES = ("pybullet", "sim.render", "sim.world", "sim.pybullet_backend", "sim.kinematic")
"""What only the sim may import (the method agents never see the world)."""
GRACE_S = 5.0


def _say(out: int, message: dict[str, object]) -> None:
    with contextlib.suppress(BrokenPipeError):  # the launcher has gone: nobody is left to tell
        os.write(out, (json.dumps(message) + "\n").encode())


def _run_child(request: dict[str, object], keep: tuple[int, ...]) -> None:
    """In the forked child: become the agent `request` names, then exit with its code."""
    code = 1
    try:
        signal.set_wakeup_fd(-1)
        # as a fresh interpreter has them (SIGPIPE stays ignored, as Python starts: a socket
        # written to after its peer closed must be an error, not the end of the process)
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        for fd in keep:
            os.close(fd)
        os.setsid()  # its own session, as subprocess's start_new_session gives a fresh agent
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        log = os.open(str(request["log"]), os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        os.dup2(log, 1)
        os.dup2(log, 2)
        os.close(null)
        os.close(log)
        # `ps`, `top` and `pkill -f` see the command line a fresh process would have had
        setproctitle(str(request["title"]))
        os.environ.clear()
        os.environ.update(request["env"])  # type: ignore[arg-type]
        argv = list(request["argv"])  # type: ignore[call-overload]
        sys.argv = ["netfusion", *argv]
        from agents.cli import main

        code = int(main(argv) or 0)
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        if not isinstance(e.code, int | None):
            print(e.code, file=sys.stderr)
    except BaseException:
        traceback.print_exc()
        code = 1
    finally:
        with contextlib.suppress(BaseException):
            import atexit
            import logging

            atexit._run_exitfuncs()
            logging.shutdown()
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(code)


def _request(line: bytes) -> dict[str, object]:
    """A request, checked before anything is forked for it (ValueError naming what is wrong)."""
    request = json.loads(line)
    if not isinstance(request, dict):
        raise ValueError("not an object")
    argv, env, log = request.get("argv"), request.get("env"), request.get("log")
    if not isinstance(request.get("title"), str):
        raise ValueError("title must be a string")
    if not isinstance(argv, list) or not all(isinstance(a, str) for a in argv):
        raise ValueError("argv must be a list of strings")
    if not isinstance(env, dict) or not all(isinstance(v, str) for v in env.values()):
        raise ValueError("env must map names to strings")
    if not isinstance(log, str) or not log:
        raise ValueError("log must be a file path")
    return request


def _reap(out: int, children: set[int]) -> None:
    while children:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        children.discard(pid)
        _say(out, {"exit": pid, "code": os.waitstatus_to_exitcode(status)})


def _end_children(out: int, children: set[int]) -> None:
    for pid in list(children):
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + GRACE_S
    while children and time.monotonic() < deadline:
        _reap(out, children)
        time.sleep(0.02)
    for pid in list(children):
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    while children:
        pid, status = os.waitpid(-1, 0)
        children.discard(pid)
        with contextlib.suppress(OSError):
            _say(out, {"exit": pid, "code": os.waitstatus_to_exitcode(status)})


def serve() -> int:
    """Import, say ready, fork an agent per request until the input ends."""
    # set up while the environment is the one it started with (the title takes its room)
    setproctitle(f"{sys.executable} -m agents.cell.zygote (netfusion: forks the cell's agents)")
    for name in PRELOAD:
        importlib.import_module(name)
    held = [m for m in WORLD_MODULES if m in sys.modules]
    if held:  # a change to the agents' imports must not hand the world to every agent
        print(f"zygote: the preload imported the world's modules {held}", file=sys.stderr)
        return 2
    out = os.dup(1)  # the pipe; fd 1 itself goes to stderr, so a stray print cannot corrupt it
    os.dup2(2, 1)
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda *_: None)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # its owner ends it by closing its input
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    children: set[int] = set()
    selector = selectors.DefaultSelector()
    selector.register(0, selectors.EVENT_READ)
    selector.register(wake_r, selectors.EVENT_READ)
    _say(out, {"ready": os.getpid()})
    pending = b""
    while True:
        for key, _ in selector.select():
            if key.fd == wake_r:
                with contextlib.suppress(BlockingIOError):
                    os.read(wake_r, 4096)
                _reap(out, children)
                continue
            chunk = os.read(0, 65536)
            if not chunk:
                _end_children(out, children)
                return 0
            pending += chunk
            while b"\n" in pending:
                line, pending = pending.split(b"\n", 1)
                try:
                    request = _request(line)
                except ValueError as e:
                    _say(out, {"error": f"bad request: {e}"})
                    continue
                sys.stdout.flush()
                sys.stderr.flush()
                pid = os.fork()
                if pid == 0:
                    _run_child(request, (out, wake_r, wake_w))
                children.add(pid)
                _say(out, {"pid": pid})


if __name__ == "__main__":
    sys.exit(serve())
