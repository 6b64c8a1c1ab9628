"""A world in another process, reached over a loopback socket: the shape of a hardware adapter.

A real arm's adapter talks to the arm's controller over a network link (UR's RTDE, Franka's
FCI). `RemoteWorld` is a `sim.contract.World` that does the same to a world served in a child
process (`serve_world`), so the adapter's own failure is testable here against something real:
the child's end, a closed socket, or a controller that stops answering within the link's
timeout. A lost link raises nothing: moves are refused with the LINK code (the command may
have run: the position is unknown), insertions are refused, `state().linked` is False, and
`reset()` raises ValueError (the sim agent answers it as an unreachable set-up).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import secrets
from collections.abc import Callable
from multiprocessing.connection import Client, Connection, Listener
from typing import Any

from protocol.robot import InsertCode, MoveRefusal
from sim.contract import GroundTruth, InsertAnswer, MoveAnswer, Observation, RobotState, Vec3, World

LINK_ERRORS = (EOFError, OSError)
"""What a broken socket raises (ConnectionError is an OSError)."""
START_TIMEOUT_S = 120.0
"""A rendered world takes seconds to build on a busy host."""


def serve_world(make: Callable[[], World], authkey: bytes, ready: Connection) -> None:
    """Child process: build the world, listen on loopback, send the address on `ready`, then
    execute one connection's calls in order until it closes."""
    world = make()
    try:
        with Listener(("127.0.0.1", 0), authkey=authkey) as listener:
            ready.send(listener.address)
            ready.close()
            with listener.accept() as conn:
                while True:
                    try:
                        name, args, kwargs = conn.recv()
                    except LINK_ERRORS:
                        return
                    try:
                        conn.send(("ok", _call(world, name, args, kwargs)))
                    except Exception as e:  # the caller's error to raise, as it would locally
                        conn.send(("error", _portable(e)))
    finally:
        world.close()


def _call(world: World, name: str, args: tuple, kwargs: dict) -> Any:
    if name == "describe":
        return world.scenario, world.fault_level, world.envelope, world.camera_ids
    if name not in _REMOTE_CALLS:
        raise AttributeError(f"no remote call {name!r}")
    return getattr(world, name)(*args, **kwargs)


def _portable(e: Exception) -> Exception:
    """The exception if it survives pickling, else a RuntimeError that names it."""
    import pickle

    try:
        pickle.loads(pickle.dumps(e))
        return e
    except Exception:
        return RuntimeError(f"{type(e).__name__}: {e}")


_REMOTE_CALLS = frozenset({"move", "insert", "observe", "set_fault", "truth", "reset", "state",
                           "stop"})


class RemoteWorld:
    """A `World` served in a child process; every call goes over the link. Not thread-safe."""

    def __init__(self, make: Callable[[], World], *, timeout_s: float | None = None) -> None:
        """Start `make` (picklable: a module-level callable or a partial of one) in a spawned
        process and connect. `timeout_s` bounds each call's answer (default: the scenario's
        move deadline)."""
        ctx = mp.get_context("spawn")  # a fork after a session is open hangs the child
        authkey = secrets.token_bytes(16)
        mine, theirs = ctx.Pipe(duplex=False)
        self.process = ctx.Process(target=serve_world, args=(make, authkey, theirs), daemon=True)
        self.process.start()
        theirs.close()
        try:
            if not mine.poll(START_TIMEOUT_S):
                raise RuntimeError(f"the world's process did not start in {START_TIMEOUT_S:g} s")
            address = mine.recv()
        except (EOFError, RuntimeError):
            self._end_process()
            raise
        self.conn: Connection | None = Client(address, authkey=authkey)
        self.lost = ""  # why the link is lost ('' while it holds)
        self.timeout_s = 1.0
        self.scenario, self.fault_level, self.envelope, cameras = self._call("describe")
        self.camera_ids: tuple[str, ...] = cameras
        self.timeout_s = timeout_s or 2 * self.scenario.contracts.move_timeout_ms / 1000
        self._state: RobotState = self._call("state")
        self._truth: GroundTruth = self._call("truth")

    def _call(self, name: str, *args: Any, **kwargs: Any) -> Any:
        """One call over the link; a LinkLostError once it broke or gave no answer in time."""
        if self.lost or self.conn is None:
            raise LinkLostError(self.lost or "closed")
        try:
            self.conn.send((name, args, kwargs))
            if not self.conn.poll(self.timeout_s):
                raise LinkLostError(f"no answer within {self.timeout_s:g} s")
            status, value = self.conn.recv()
        except LINK_ERRORS as e:
            self._lose(f"{type(e).__name__}: {e}" if str(e) else type(e).__name__)
            raise LinkLostError(self.lost) from e
        except LinkLostError as e:
            self._lose(str(e))
            raise
        if status == "error":
            raise value
        return value

    def _lose(self, why: str) -> None:
        self.lost = f"lost the link to the robot ({why})"
        if self.conn is not None:
            self.conn.close()
            self.conn = None

    def _remember(self, state: RobotState) -> RobotState:
        self._state = state
        return state

    def move(self, displacement_mm: object, *, now_s: float) -> MoveAnswer:
        try:
            out: MoveAnswer = self._call("move", displacement_mm, now_s=now_s)
        except LinkLostError:
            return MoveAnswer(False, f"refused: {self.lost}; the move may have run",
                              (0.0, 0.0, 0.0), self._state.tcp_mm, MoveRefusal.LINK)
        self._state = RobotState(self._state.world_id, out.tcp_mm, self._state.joints_rad,
                                 self._state.stopped, self._state.reason)
        return out

    def insert(self, *, depth_mm: float, max_force_n: float) -> InsertAnswer:
        try:
            return self._call("insert", depth_mm=depth_mm, max_force_n=max_force_n)
        except LinkLostError:
            return InsertAnswer(InsertCode.REFUSED, f"refused: {self.lost}", 0.0,
                                self._state.tcp_mm, float("nan"))

    def observe(self, camera_id: str) -> Observation | None:
        try:
            return self._call("observe", camera_id)
        except LinkLostError:
            return None  # the camera delivered no frame

    def set_fault(self, camera_id: str, kind: str, params: dict[str, float]) -> None:
        with contextlib.suppress(LinkLostError):  # lost: nothing to fault, no frames come
            self._call("set_fault", camera_id, kind, params)

    def truth(self) -> GroundTruth:
        """The last ground truth heard (evaluation only) once the link is lost."""
        with contextlib.suppress(LinkLostError):
            self._truth = self._call("truth")
        return self._truth

    def state(self) -> RobotState:
        try:
            return self._remember(self._call("state"))
        except LinkLostError:
            s = self._state
            return RobotState(s.world_id, s.tcp_mm, s.joints_rad, s.stopped, self.lost, False)

    def stop(self, reason: str = "stopped") -> RobotState:
        """Stop the robot; with the link lost it cannot be told (a real arm's controller stops
        by itself when its command stream ends: Franka's and UR's both do)."""
        try:
            return self._remember(self._call("stop", reason))
        except LinkLostError:
            return self.state()

    def reset(self, *, seed: int | None = None, start_mm: Vec3 | None = None,
              target_mm: Vec3 | None = None) -> GroundTruth:
        try:
            self._truth = self._call("reset", seed=seed, start_mm=start_mm, target_mm=target_mm)
        except LinkLostError:
            raise ValueError(self.lost) from None
        self.state()
        return self._truth

    def close(self) -> None:
        if self.conn is not None:
            self.conn.close()
            self.conn = None
        self._end_process()

    def _end_process(self) -> None:
        self.process.join(timeout=10)  # the server ends when its connection closes
        if self.process.is_alive():
            self.process.kill()
            self.process.join(timeout=10)


class LinkLostError(Exception):
    """Internal: the link broke or did not answer in time."""
