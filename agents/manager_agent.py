"""The manager (the paper's fusion unit): tenders contracts, fuses, commands the robot.

All decisions are made by pure parts: `FusionServo` (test moves, fusion, termination) and
`ContractBook` (Contract Net). This shell only moves their messages over Zenoh, on one thread.
"""

from __future__ import annotations

import secrets
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import zenoh
from pydantic import TypeAdapter, ValidationError

from agents.contract_net.common import Needs, derive_id, retender_wait_ms
from agents.contract_net.evaluator import KnownFirst
from agents.contract_net.initiator import ContractBook, ContractStatus, Step, TenderTerms
from agents.history import ask_history
from agents.io.bounded import DropOldest, LatestByKey, worth_logging
from agents.io.clock import steady_ns
from agents.io.runtime import AgentIO
from agents.io.zenoh_session import NetworkConfig, open_session
from agents.standby import Followed, Follower, resume
from agents.vision.target_select import Named, margin_px
from netfusion.errors import ConfigError
from netfusion.servo import SERVO_VERSION, Done, FusionServo, Move, Observation
from netfusion.survey import search_verdict, survey_fits, survey_moves
from netfusion.view_model import Contribution, ViewPrior, ViewStep
from protocol import (
    AcceptProposal,
    Agree,
    CallForProposals,
    Cancel,
    Event,
    EventKind,
    Failure,
    FailureCode,
    FusionStep,
    HistoryRequest,
    Inform,
    InsertCommand,
    InsertResult,
    MeasureRequest,
    MoveCommand,
    MoveRefusal,
    MoveResult,
    Propose,
    Refuse,
    RejectProposal,
    ResetCommand,
    ResetResult,
    SearchVolume,
    ShareRequest,
    TakeOver,
    TakeOverResult,
    TargetFound,
    TargetNaming,
    TargetSearch,
    TargetTemplate,
    TaskCode,
    TaskControl,
    TaskControlAck,
    TaskHistory,
    TaskResult,
    TaskStart,
    Telemetry,
)
from protocol.base import ProtocolError
from protocol.keys import check_id
from protocol.telemetry import MAX_RESULT_EVENTS, MAX_TELEMETRY_EVENTS
from recordings.follow import History, contribution_of, step_record
from sim.scenario import Scenario, TargetHint

MIN_CONTRACTORS = 2  # the fusion equation needs two views
INITIAL_WAIT_S = 3.0  # at most, for max_contractors units to be alive before the first call
MAX_REVEALS = 3  # moves that show the tool to units that have not found it
RESULT_WAIT_S = 10.0  # how long the result waits for a subscriber (a router coming back)
MAX_PRESENCE = 4096  # queued joins and leaves (taken every loop); more is a flood of tokens
RESET_RETRY_S = 0.1  # between reset queries nobody answered (a sim still starting)
SURVEY_ATTEMPTS = 3  # measurements at a survey stop for a view that missed the tool
SURVEY_RETRY_S = 0.3  # between them: a unit judges whether it sees the tool by its recent frames
SEARCH_TIMEOUT_S = 10.0  # for a unit's sweep along the epipolar line (a few hundred template matches)
MOVE_ATTEMPT_S = 2.0  # a move query unanswered this long is asked again (same id: never moved twice)
STANDBY_GRACE_S = 0.03  # after a loss, for the dead manager's last steps still on their way
MAX_FOLLOWED = 4096  # queued messages of the followed manager (taken every 10 ms)


@dataclass(frozen=True)
class TaskSetUp:
    """One task of a manager's task list: its id, and the set-up the robot is reset to first
    (None keeps the scenario's start, target or seed)."""

    task_id: str
    seed: int | None = None
    start_mm: tuple[float, float, float] | None = None
    target_mm: tuple[float, float, float] | None = None
    target_hint: TargetHint | None = None
    """Where the target is named in one view for this task (None: the scenario's hint)."""


def load_tasks(path: str | Path) -> list[TaskSetUp]:
    """A task list file: a JSON list of {task_id, seed, start_mm, target_mm}; ConfigError
    naming the file and what is wrong."""
    try:
        rows = TypeAdapter(list[TaskSetUp]).validate_json(Path(path).read_bytes())
    except (OSError, ValidationError) as e:
        raise ConfigError(f"{path}: not a task list ({e})") from e
    if not rows:
        raise ConfigError(f"{path}: the task list is empty")
    for row in rows:
        try:
            check_id(row.task_id, "task_id")
        except ProtocolError as e:
            raise ConfigError(f"{path}: {e}") from e
        if not all(np.all(np.isfinite(v)) for v in (row.start_mm, row.target_mm) if v is not None):
            raise ConfigError(f"{path}: task {row.task_id}: start and target must be finite")
    if len({r.task_id for r in rows}) != len(rows):
        raise ConfigError(f"{path}: task ids repeat")
    return rows


@dataclass
class Outcome:
    success: bool
    reason: str
    iterations: int
    contractors: tuple[str, ...] = ()
    events: list[Event] = field(default_factory=list)
    code: TaskCode | None = None


class ManagerAgent:
    """One task: tender, test moves, fuse and move until the servo is done or the task fails."""

    def __init__(self, io: AgentIO, scenario: Scenario, *, task_id: str, stop: threading.Event) -> None:
        self.io, self.scenario, self.stop = io, scenario, stop
        self.terms = scenario.contracts
        # Presence is state: the latest word per unit (join or leave), not a queue of events.
        # It outlives a task: the units of a cell stay while its tasks follow each other.
        self.presence: LatestByKey[str, bool] = LatestByKey(MAX_PRESENCE)
        self.alive: set[str] = set()
        self.paused = threading.Event()  # set by a TaskControl: no new move until cleared
        self.history = History()  # the task so far, for whoever joins it late (`_published`)
        self.begin(task_id)

    def begin(self, task_id: str, term: int = 0) -> None:
        """Everything of one task afresh (servo, contracts, events, the robot's world): the
        next task of the same manager starts as a new manager's would, with the units alive.
        `term`: the task's term (0 for the manager that begins it; see MoveCommand.term)."""
        c = self.terms
        self.servo = FusionServo(self.scenario.servo)
        self.term = term
        self.resumes: str | None = None  # the manager whose servo this one continues
        self.lost_at: float | None = None  # a standby: when the manager before it was lost
        self.superseded = False  # the robot refused our term: a newer one drives the task
        self.book = ContractBook(
            TenderTerms(
                manager_id=self.io.id,
                task_id=task_id,
                max_contractors=c.max_contractors,
                agree_ms=float(c.award_timeout_ms),
                max_failures=c.max_measure_failures,
                rest_ms=float(c.retender_interval_ms),
                term=term,
            )
        )
        self.task_id = task_id
        self.world_id: str | None = None  # the sim that answered the first move
        self.last_command = ""  # the last command the robot executed: it keys the ground truth
        # Drawn per run: a restarted manager of the same id must not send a command id the sim
        # has executed already (it would answer the old move's result without moving).
        # 64 random bits in every command id: an intruder cannot guess one to replay, nor make
        # the sim answer it from its retry memory instead of the manager's own
        self.run_id = secrets.token_hex(8)
        self.called: set[str] = set()  # units that bid at some call for proposals
        # Windows, not lists: a peer that makes events (refusals, bad replies) cannot make the
        # Telemetry or the TaskResult grow past what the codec sends; the drops are counted.
        self.events: DropOldest[Event] = DropOldest(MAX_RESULT_EVENTS)
        self.unsent_events: DropOldest[Event] = DropOldest(MAX_TELEMETRY_EVENTS)
        self.unsent_dropped = 0  # unsent_events.dropped at the last Telemetry
        self.settled_ns = 0
        self.judged_ns: dict[str, int] = {}  # unit -> the newest frame it measured or failed on
        self.executed: tuple[float, float, float] | None = None
        self.last_tender = -np.inf
        self.fruitless_rounds = 0  # rounds in a row that gained nothing: they back off
        self.last_move = -np.inf
        self.misfits_reported: set[str] = set()
        self.steps = 0
        self.reveals = 0
        self.rate_waits = 0  # moves the robot refused as too soon, sent again after its wait
        # A target named in one view: found in the others before the servo starts (`_find_target`).
        self.hint: TargetHint | None = self.scenario.target_hint
        self.target_known = self.hint is None
        self.auditioning = False  # spares contracted too for the test moves (`_audition`)
        self.first_awarded: tuple[str, ...] = ()  # the cameras contracted before the audition

    # --- plumbing ---------------------------------------------------------------------------
    def start(self) -> None:
        k = self.io.keys
        self.io.declare(
            self.io.session.liveliness().declare_subscriber(
                k.alive_role("sensor"), self._on_presence, history=True
            )
        )
        self.io.declare(self.io.session.liveliness().declare_token(k.alive("manager", self.io.id)))
        self.io.serve(k.manager_control(self.io.id), TaskControl, self._on_control)
        self.io.serve(k.manager_history(self.io.id), HistoryRequest, self._on_history)

    def _on_history(self, request, msg: HistoryRequest) -> None:
        """One page of the current task so far (recordings.follow.History)."""
        self.io.reply(request, TaskHistory, manager_id=self.io.id, **self.history.page(msg.from_step))

    def _on_control(self, request, msg: TaskControl) -> None:
        (self.paused.set if msg.action == "pause" else self.paused.clear)()
        self.io.reply(request, TaskControlAck, manager_id=self.io.id, task_id=self.task_id,
                      paused=self.paused.is_set(), iteration=self.servo.iteration)

    def _hold(self) -> float:
        """Wait while paused (or until stopped); how long that was. The pause and the resume
        are events, and the pause's Telemetry goes out at once: a viewer sees it while it lasts."""
        t0 = time.monotonic()
        self._event(EventKind.PAUSE, None, "paused: no new move until resumed")
        self._telemetry(None)
        while self.paused.is_set() and not self.stop.wait(0.05):
            pass
        held = time.monotonic() - t0
        self._event(EventKind.RESUME, None, f"resumed after {held:.1f} s")
        return held

    def _on_presence(self, sample: zenoh.Sample) -> None:
        unit = str(sample.key_expr).rsplit("/", 1)[-1]
        dropped = self.presence.put(unit, sample.kind == zenoh.SampleKind.PUT)
        if dropped and worth_logging(self.presence.dropped):
            self.io.log.warning("presence of too many units: %d oldest dropped", self.presence.dropped)

    def _note(self, *events: Event) -> None:
        self.events.extend(events)
        self.unsent_events.extend(events)

    def _event(self, kind: EventKind, unit: str | None, detail: str) -> None:
        self._note(Event(kind=kind, unit_id=unit, detail=detail, iteration=self.servo.iteration))

    def apply(self, step: Step) -> None:
        """Take a Contract Net transition: keep the book, log events, deliver its messages."""
        self.book = step.book
        self._note(*step.events)
        self._deliver([m for m in step.messages if isinstance(m, AcceptProposal | RejectProposal | Cancel)])

    def _deliver(self, messages: list[AcceptProposal | RejectProposal | Cancel]) -> None:
        """Send awards, rejections and cancels to their units all at once; take the agrees."""
        # A vanished unit cannot hear it; its contract is already gone here.
        messages = [m for m in messages if m.unit_id in self.alive]
        if not messages:
            return
        answers = self.io.ask_many(
            [(self.io.keys.sensor_contract(m.unit_id), m) for m in messages],
            Agree,
            timeout_s=self.terms.award_timeout_ms / 1000,
            topic="contract",
        )
        for msg, got in zip(messages, answers, strict=True):
            if isinstance(msg, AcceptProposal):
                for _, agree in got:
                    self.apply(self.book.on_agree(agree, steady_ns()))
                    if agree.accepted:
                        self._taken_over("award")

    # --- Contract Net -----------------------------------------------------------------------
    def _presence(self) -> None:
        """Take joins and leaves; a loss is published at once (telemetry carries its events)."""
        lost = False
        for unit, up in self.presence.drain():
            now = steady_ns()
            if up:
                self.alive.add(unit)
                self.fruitless_rounds = 0  # a newcomer may serve: call again soon
                self.apply(self.book.on_unit_joined(unit, now))
            else:
                lost = True
                self.alive.discard(unit)
                self.apply(self.book.on_unit_lost(unit, now))
        if lost:
            self._telemetry(None)

    def _staff(self) -> None:
        """Fill open places: remembered spares first, then a new round (not too often). Units
        that joined since the last round are called too, so they are known as spares."""
        self.apply(self.book.expire(steady_ns()))
        wait_ms = retender_wait_ms(self.terms.retender_interval_ms, self.fruitless_rounds)
        due = (time.monotonic() - self.last_tender) * 1000 >= wait_ms
        if not self.book.needs_tender():
            if due and self.alive - self.called and self.book.round is None:
                self._tender()
            return
        if self.book.spares:
            self.apply(self.book.award_spares(steady_ns()))
        if self.book.needs_tender() and due:
            self._tender()

    def _tender(self) -> None:
        self.last_tender = time.monotonic()
        # Before a target named in one view is found in the others, units serve by the tool.
        needs = Needs(tool=True, target=self.target_known)
        step = self.book.open_round(steady_ns(), self.terms.bid_timeout_ms, needs)
        self.apply(step)
        cfp = next(m for m in step.messages if isinstance(m, CallForProposals))
        replies = self.io.ask_timed(
            self.io.keys.sensor_cfp_all(),
            cfp,
            (Propose, Refuse),
            timeout_s=self.terms.bid_timeout_ms / 1000,
            topic="cfp",
        )
        for _, reply, arrived_ns in replies:
            self.apply(self.book.on_reply(reply, arrived_ns))
        closed = self.book.close_round(steady_ns())
        self.apply(closed)
        r = closed.result
        # A round that staffed or gained a spare resets the back-off; one that gained nothing
        # (nobody could serve, or a call of newcomers that all refused) lengthens it.
        gained = r is None or bool(r.awarded or r.spares)
        self.fruitless_rounds = 0 if gained else self.fruitless_rounds + 1
        # Only a unit that bid is known: one that refused (no frame yet, tracking not settled)
        # or whose answer came late is called again in a later round, so that it can still
        # become a spare; the back-off paces those calls.
        self.called |= {reply.unit_id for _, reply, _ in replies if isinstance(reply, Propose)}

    def _active(self) -> dict[str, tuple[str, str]]:
        """unit -> (contract id, camera id) of the active contracts."""
        return {
            u: (c.contract_id, c.camera_id)
            for u, c in self.book.contracts.items()
            if c.status is ContractStatus.ACTIVE
        }

    # --- measuring, fusing, moving ----------------------------------------------------------
    def _measure(self, frames: int) -> tuple[dict[str, Observation], list[FailureCode | None]]:
        """The active contractors' observations, and the failures' codes (None: no Failure)."""
        active = self._active()
        timeout_ms = self.terms.measure_timeout_ms
        requests = []
        self._shares: dict[str, tuple[Contribution, ViewPrior]] = {}
        priors: dict[str, ViewPrior] = {}
        told: dict[str, ViewStep] = {}
        if self.scenario.fusion == "decentralised":
            cameras = [c for _, c in active.values()]
            priors = self.servo.view_priors(cameras, self.executed)
            told = self.servo.view_steps(cameras, self.executed)
        for unit, (contract, camera) in active.items():
            share = self._share_request(told[camera], priors[camera]) if camera in priors else None
            req = self.io.make(
                MeasureRequest,
                contract_id=contract,
                unit_id=unit,
                # frames a unit judged already give the same answer again: ask for newer ones
                newer_than_ns=max(self.settled_ns, self.judged_ns.get(unit, 0)),
                frames=frames,
                timeout_ms=timeout_ms,
                share=share,
            )
            requests.append((self.io.keys.sensor_measure(unit), req))
        answers = self.io.ask_many(requests, (Inform, Failure), timeout_s=timeout_ms / 1000, topic="measure")
        observations: dict[str, Observation] = {}
        failures: list[FailureCode | None] = []
        for (unit, (_, camera)), got in zip(active.items(), answers, strict=True):
            now = steady_ns()
            informs = [m for _, m in got if isinstance(m, Inform)]
            if informs and informs[0].target_px is not None:
                m = informs[0]
                observations[camera] = Observation(m.tool_px, m.target_px, m.noise_px)
                if m.share is not None and camera in priors:
                    self._shares[camera] = (contribution_of(m.share), priors[camera])
                self.apply(self.book.on_measure_ok(unit))
                continue
            failure = next((m for _, m in got if isinstance(m, Failure)), None)
            code: FailureCode | None = None
            why = "no target in the measurement" if informs else f"no reply in {timeout_ms} ms"
            if informs:
                self.judged_ns[unit] = informs[0].capture_ns
            if failure is not None:
                code, why = failure.code, failure.reason
                if failure.capture_ns is not None:
                    self.judged_ns[unit] = failure.capture_ns
            failures.append(code)
            # Not yet found: the reveal moves show it. A unit that has not found it after all
            # of them fails like any other, so that a spare takes its place or the task ends.
            # After a reveal and before the first fusion step, a tool found by its motion and not
            # yet tracked (no tool) is the same: its unit tracks it within a few frames of the
            # reveal, where cancelling it cost every fresh cell a round of tenders that all
            # refused. Without a reveal, no tool is a unit that cannot see it: failed at once.
            unseen = code is FailureCode.TOOL_UNKNOWN or (
                code is FailureCode.NO_TOOL and self.steps == 0 and self.reveals > 0)
            if not unseen or self.reveals >= MAX_REVEALS:
                self.apply(self.book.on_measure_failure(unit, why, now, code))
        return observations, failures

    # --- a target named in one view ------------------------------------------------------
    def _find_target(self) -> tuple[TaskCode, str] | None:
        """Name the target to its view's unit (its template back), make the survey's known moves
        for every view's pinhole fit, and have the other units find it along the named pixel's
        epipolar line; units that do not are cancelled. Why the task ends, or None to go on
        (the servo then starts from the start, every kept unit measuring its target)."""
        hint = self.hint
        assert hint is not None
        if not hint.named():
            return TaskCode.TARGET_NOT_FOUND, f"the target hint for {hint.camera} names no pixel or box"
        named = (Named.in_box(hint.camera, hint.box) if hint.box is not None
                 else Named.at_pixel(hint.camera, hint.pixel, hint.half_px))
        units = {cam: (unit, contract) for unit, (contract, cam) in self._active().items()}
        unit, contract = units[hint.camera]
        msg = self.io.make(TargetNaming, contract_id=contract, unit_id=unit, pixel=named.pixel,
                           box=named.box, margin_px=margin_px(named.box))
        got = self.io.ask(self.io.keys.sensor_target(unit), msg, (TargetTemplate, Failure),
                          timeout_s=self.terms.measure_timeout_ms / 1000, topic="target")
        template = next((m for _, m in got if isinstance(m, TargetTemplate)), None)
        if template is None:
            why = next((m.reason for _, m in got if isinstance(m, Failure)), "no reply")
            return TaskCode.TARGET_NOT_FOUND, f"{hint.camera} gave no template of the named target: {why}"
        self._event(EventKind.AWARD, unit, f"target named in {hint.camera} at "
                    f"({named.pixel[0]:.1f}, {named.pixel[1]:.1f}) px")
        fits, error = self._survey(hint)
        if error is not None:
            return TaskCode.ROBOT_FAILED, error
        answers: dict[str, str] = {}
        asks = []
        for cam, (other, other_contract) in units.items():
            if cam == hint.camera:
                continue
            if hint.camera not in fits or cam not in fits:
                answers[cam] = f"no pinhole fit of {cam if cam not in fits else hint.camera} from the survey"
                continue
            asks.append((cam, other, self.io.make(
                TargetSearch, contract_id=other_contract, unit_id=other, template=template,
                named_fit=tuple(fits[hint.camera].matrix.ravel().tolist()),
                own_fit=tuple(fits[cam].matrix.ravel().tolist()),
                volume=SearchVolume(lo_mm=hint.search_lo_mm, hi_mm=hint.search_hi_mm))))
        replies = self.io.ask_many([(self.io.keys.sensor_target(u), m) for _, u, m in asks],
                                   (TargetFound, Failure), timeout_s=SEARCH_TIMEOUT_S, topic="target")
        for (cam, other, _), got in zip(asks, replies, strict=True):
            found = next((m for _, m in got if isinstance(m, TargetFound)), None)
            failure = next((m for _, m in got if isinstance(m, Failure)), None)
            if found is not None:
                answers[cam] = ""
                self._event(EventKind.AWARD, other, f"target found at ({found.pixel[0]:.2f}, "
                            f"{found.pixel[1]:.2f}) px, score {found.score:.2f}")
            else:
                answers[cam] = (f"{failure.code}: {failure.reason}" if failure is not None
                                else f"no reply in {SEARCH_TIMEOUT_S:g} s")
        verdict = search_verdict(hint.camera, answers, MIN_CONTRACTORS)
        for cam, (other, _) in units.items():
            if cam not in verdict.keep:
                self.apply(self.book.cancel(other, f"target not found: {answers[cam]}", steady_ns()))
        if verdict.ended is not None:
            return TaskCode.TARGET_NOT_FOUND, verdict.ended
        self.target_known = True
        self._telemetry(None)
        return None

    def _survey(self, hint: TargetHint) -> tuple[dict, str | None]:
        """The survey's known moves, each view's tool image measured after every one; each view's
        pinhole fit to them (netfusion.survey), and the robot's error where a move failed."""
        samples: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
        at = np.zeros(3)
        frames = self.scenario.frames_for("test")
        # Every view must know the tool before the survey: one found by its motion is shown it
        # by the reveal moves, as in the servo. The start is then a sample, as is every stop.
        tools = self._measure_tools(frames)
        while len(tools) < len(self._active()) and self.reveals < MAX_REVEALS:
            if (error := self._reveal_tool(tools_only=True)) is not None:
                return {}, error
            tools = self._measure_tools(frames)
        for cam, tool in tools.items():
            samples.setdefault(cam, []).append((at.copy(), np.asarray(tool, dtype=float)))
        for d in survey_moves(hint.survey_mm):
            result = self._move(Move(displacement_mm=tuple(map(float, d)), kind="test", iteration=0))
            if isinstance(result, str):
                return {}, result
            self.settled_ns = result.settled_ns
            at = at + np.asarray(result.executed_mm, dtype=float)
            for cam, tool in self._measure_tools(frames).items():
                samples.setdefault(cam, []).append((at.copy(), np.asarray(tool, dtype=float)))
        c = self.scenario.servo
        fits = survey_fits(samples, min_samples=c.fit_min_samples, min_spread_mm=c.fit_min_spread_mm)
        self._event(EventKind.FAULT if len(fits) < len(samples) else EventKind.AWARD, None,
                    f"survey: pinhole fits of {', '.join(sorted(fits)) or 'no view'} from "
                    f"{', '.join(f'{c}: {len(s)}' for c, s in sorted(samples.items()))} tool samples")
        return fits, None

    def _measure_tools(self, frames: int) -> dict[str, tuple[float, float]]:
        """The active contractors' tool images (camera -> px) at a survey stop, asked again once
        of those that missed it. A miss is not counted as a failure: a tool found by its motion
        is seen by few recent frames at first, and a view that misses too many stops gets no
        pinhole fit, so no search, and its contract ends there."""
        out: dict[str, tuple[float, float]] = {}
        timeout_ms = self.terms.measure_timeout_ms
        for attempt in range(SURVEY_ATTEMPTS):
            ask = {u: cc for u, cc in self._active().items() if cc[1] not in out}
            if not ask:
                break
            if attempt > 0 and self.stop.wait(SURVEY_RETRY_S):  # newer frames judge it anew
                break
            requests = [(self.io.keys.sensor_measure(unit), self.io.make(
                MeasureRequest, contract_id=contract, unit_id=unit, newer_than_ns=self.settled_ns,
                frames=frames, timeout_ms=timeout_ms)) for unit, (contract, _) in ask.items()]
            answers = self.io.ask_many(requests, (Inform, Failure), timeout_s=timeout_ms / 1000,
                                       topic="measure")
            for (unit, (_, camera)), got in zip(ask.items(), answers, strict=True):
                inform = next((m for _, m in got if isinstance(m, Inform)), None)
                if inform is not None:
                    out[camera] = inform.tool_px
                    self.apply(self.book.on_measure_ok(unit))
        return out

    def _share_request(self, told: ViewStep, prior: ViewPrior) -> ShareRequest:
        """Decentralised fusion: what a unit must be told to step its own view model as the
        servo will step its view (`told`), and the prior to compute its share at."""
        offset = prior.offset_px
        estimator = None
        if told.last_fused == -1:  # a unit's model can start only while the servo's view is new
            estimator = self.scenario.servo.estimator.model_dump(mode="json")
        return ShareRequest(
            task_id=self.task_id, step=told.index, last_fused=told.last_fused, epoch=told.epoch,
            moved_xi=None if told.moved_xi is None else tuple(map(float, told.moved_xi)),
            test_move=told.test_move, faulty=told.faulty,
            prior_xi=tuple(map(float, prior.xi)), prior_cov=tuple(map(float, np.ravel(prior.P))),
            goal_offset_xi=tuple(map(float, prior.goal_offset_xi)),
            offset_px=tuple(map(float, offset)) if np.all(np.isfinite(offset)) else None,
            model_px2=prior.model_px2, estimator=estimator,
        )

    def _reveal_tool(self, tools_only: bool = False) -> str | None:
        """Move the tool up and back so that units find it from its motion; an error or None.
        `tools_only`: before a target named in one view is found (the survey's measurements)."""
        self.reveals += 1
        self._event(EventKind.FAULT, None, "units have not found the tool: moving it to show it")
        h = self.scenario.reveal_move_mm
        for d in ((0.0, 0.0, h), (0.0, 0.0, -h)):
            result = self._move(Move(displacement_mm=d, kind="test", iteration=0))
            if isinstance(result, str):
                return result
            self.settled_ns = result.settled_ns
            self.executed = None
            if d[2] > 0:
                # Each unit must track a frame of the raised tool before it comes back: a unit
                # busy with an older frame keeps only the newest, and the tool back where it
                # was shows no motion at all. A measurement waits for a frame newer than the move.
                if tools_only:
                    self._measure_tools(1)
                else:
                    self._measure(1)
        return None

    def _fuse(self, observations: dict[str, Observation]) -> Move | Done:
        """One servo step, published with its inputs so a recording can be re-run offline."""
        executed, self.executed = self.executed, None
        decentral = self.scenario.fusion == "decentralised"
        # Decentralised: the units' shares of the update, each at the prior its unit was sent.
        shares = {c: s for c, s in self._shares.items() if c in observations} if decentral else None
        command = self.servo.step(observations, executed_mm=executed, contributions=shares)
        self._published(self.io.publish(
            self.io.keys.manager_fusion(self.io.id),
            FusionStep,
            manager_id=self.io.id,
            task_id=self.task_id,
            step=self.steps,
            command_id=self.last_command,
            world_id=self.world_id or "",
            **step_record(self.servo, command, observations, executed, shares),
        ))
        self.steps += 1
        return command

    def _audition(self) -> None:
        """Before the servo's first step, contract the spares too (contracts.audition): every view
        learns its projections from the test moves, and the best of them are kept after them."""
        # Not where the target is named in one view: the spares were not shown it (`_find_target`).
        if (self.terms.audition and self.hint is None and not self.servo.cameras
                and not self.auditioning and self.book.spares):
            self.first_awarded = tuple(sorted(camera for _, camera in self._active().values()))
            self.auditioning = True
            self.apply(self.book.audition(steady_ns()))

    def _end_audition(self, observations: dict[str, Observation]) -> dict[str, Observation]:
        """Where `observations` complete the test moves: keep the max_contractors views whose
        fusion places the goal best (the servo's `best_views`, on a `trial` of the step), release
        the others to spares, saying by how much, and return the kept views' observations, the
        only ones fused: a view released is not judged by the innovation test."""
        cameras = {camera: unit for unit, (_, camera) in self._active().items()}
        if len(cameras) <= self.terms.max_contractors:  # a unit lost meanwhile: none to release
            self.auditioning = False
            return observations
        trial = self.servo.trial(observations, executed_mm=self.executed)
        if trial is None or trial.phase == "test":
            return observations
        self.auditioning = False
        keep = trial.best_views(observations, self.terms.max_contractors)
        if not keep:
            return observations
        sigma = trial.fusion_sigma_mm
        why = f"audition over: {', '.join(keep)} place the goal best ({sigma(keep):.2f} mm"
        if keep != self.first_awarded:
            why += f", against {sigma(self.first_awarded):.2f} mm with {', '.join(self.first_awarded)}"
        why += ": 1-sigma of the move from one image of each)"
        for camera, unit in sorted(cameras.items()):
            if camera not in keep:
                self.apply(self.book.release(unit, why, steady_ns()))
        return {camera: o for camera, o in observations.items() if camera in keep}

    def _drop_misfits(self) -> None:
        for unit, (_, camera) in self._active().items():
            if camera in self.servo.faulty and unit not in self.misfits_reported:
                self.misfits_reported.add(unit)
                self.apply(self.book.on_misfit(unit, steady_ns()))

    def _move(self, move: Move, step: int | None = None) -> MoveResult | str:
        """Make `move` (`step`: the fusion step that decided it; None for a move outside the
        servo's decisions); its result, or why it failed."""
        not_before = self.last_move + self.terms.min_move_interval_ms / 1000
        while (wait := not_before - time.monotonic()) > 0:
            self._presence()  # a unit lost while pacing is noticed now, not after the move
            if self.stop.wait(min(wait, 0.02)):
                return "stopped"
        self.last_move = time.monotonic()
        cmd = self.io.make(
            MoveCommand,
            command_id=derive_id(
                self.io.id, self.run_id, f"m{self.servo.iteration}", str(self.io.stamper.next_seq)
            ),
            manager_id=self.io.id,
            displacement_mm=move.displacement_mm,
            test_move=move.kind == "test",
            step=step,
            task_id=self.task_id,
            term=self.term,
        )
        # Asked again, same command id, while the deadline lasts: a query lost to a router
        # restart is not the robot's silence, and the sim answers a repeated id without moving.
        # A move refused as too soon is sent again once the robot says it may run.
        deadline = time.monotonic() + self.terms.move_timeout_ms / 1000
        while True:
            got = self.io.ask(
                self.io.keys.robot_move(),
                cmd,
                MoveResult,
                timeout_s=min(MOVE_ATTEMPT_S, max(deadline - time.monotonic(), 0.001)),
                topic="move",
            )
            if not got:
                if self.stop.is_set():
                    return "stopped"
                if time.monotonic() >= deadline:
                    return f"the robot did not answer within {self.terms.move_timeout_ms} ms"
                continue
            result = got[0][1]
            if self.world_id is None:
                self.world_id = result.world_id
            elif result.world_id != self.world_id:
                # A restarted sim is a robot back at its start: servoing on would trust odometry
                # that no longer holds.
                return "the robot restarted mid-task (a new sim answered): its position is unknown"
            if result.accepted:
                self.last_command = cmd.command_id
                self._taken_over("move")
                return result
            if result.refusal is MoveRefusal.TERM:
                self.superseded = True
                return f"a newer term drives the task: {result.reason}"
            if result.refusal is not MoveRefusal.RATE:
                return f"the robot refused the move: {result.reason}"
            self.rate_waits += 1
            if not self._pause_until(time.monotonic() + result.retry_after_s, deadline):
                return f"the robot kept refusing the move as too soon: {result.reason}"

    def _pause_until(self, until: float, deadline: float) -> bool:
        """Wait until `until`, taking joins and leaves; False if that passes `deadline` or the
        agent is stopped."""
        if until >= deadline:
            return False
        while (wait := until - time.monotonic()) > 0:
            self._presence()
            if self.stop.wait(min(wait, 0.02)):
                return False
        return True

    def _telemetry(self, move: Move | None) -> None:
        f = self.servo.estimate
        est, sigma = self.servo.estimate_mm
        xi = (0.0, 0.0, 0.0) if f is None else tuple(map(float, f.xi))
        var = (0.0, 0.0, 0.0) if f is None else tuple(float(max(v, 0.0)) for v in np.diag(f.P))
        self.io.publish(
            self.io.keys.manager_telemetry(self.io.id),
            Telemetry,
            manager_id=self.io.id,
            task_id=self.task_id,
            iteration=self.servo.iteration,
            phase=self.servo.phase,
            xi=xi,
            xi_var=var,
            distance_mm=None if np.isnan(est) else float(est),
            distance_sigma_mm=None if np.isnan(sigma) else float(sigma),
            contractors=tuple(self._active()),
            command_mm=None if move is None else move.displacement_mm,
            rejected_messages=self.io.rejected + self.book.malformed_replies,
            late_replies=self.book.late_replies,
            events=tuple(self.unsent_events.drain()),
            events_dropped=self.unsent_events.dropped - self.unsent_dropped,
        )
        self.unsent_dropped = self.unsent_events.dropped

    def run(self, set_up: TaskSetUp | None = None) -> Outcome:
        """One task; with `set_up` the robot is first reset to it (a fresh world)."""
        self._publish_start()
        deadline = time.monotonic() + self.terms.task_deadline_s
        if set_up is not None and (error := self._reset(set_up)):
            return self._end(False, TaskCode.ROBOT_FAILED, error)
        if set_up is not None and set_up.target_hint is not None:
            self.hint, self.target_known = set_up.target_hint, False
        self._await_units()
        return self._serve(deadline)

    def _publish_start(self) -> None:
        self._published(self.io.publish(
            self.io.keys.manager_task(self.io.id),
            TaskStart,
            manager_id=self.io.id,
            task_id=self.task_id,
            servo=self.servo.config.model_dump(mode="json"),
            servo_version=SERVO_VERSION,
            term=self.term,
            resumes=self.resumes,
        ))

    def _published(self, msg: TaskStart | FusionStep | None) -> None:
        """The task so far, for whoever joins it late: what this manager published (a message
        that could not be put is no part of it)."""
        if msg is not None:
            self.history.take(msg)

    def _serve(self, deadline: float) -> Outcome:
        """Tender, measure, fuse and move until the servo is done or the task fails."""
        # Since when the task has been short of two usable views without a fusion step: a view
        # that churns in and out (awarded, failing, cancelled) must not keep it waiting forever.
        stalled_since: float | None = None
        while not self.stop.is_set():
            if self.paused.is_set():
                deadline += self._hold()  # a paused task's deadline waits with it
                continue
            if time.monotonic() > deadline:
                why = f"task deadline of {self.terms.task_deadline_s:g} s passed"
                return self._end(False, TaskCode.DEADLINE, why)
            self.book = self.book.at_iteration(self.servo.iteration)
            self._presence()
            self._staff()
            if len(self._active()) < MIN_CONTRACTORS:
                stalled_since = stalled_since or time.monotonic()
                if time.monotonic() - stalled_since > self.terms.staffing_timeout_s:
                    why = f"fewer than two usable cameras: {self._staffing()}"
                    return self._end(False, TaskCode.TOO_FEW_VIEWS, why)
                if self.unsent_events:  # a lost contractor must show now, not after the next move
                    self._telemetry(None)
                self.stop.wait(0.05)
                continue
            if not self.target_known:
                if self.hint.camera not in {cam for _, cam in self._active().values()}:
                    stalled_since = stalled_since or time.monotonic()
                    if time.monotonic() - stalled_since > self.terms.staffing_timeout_s:
                        why = f"the camera the target is named in, {self.hint.camera}, is not contracted"
                        return self._end(False, TaskCode.TOO_FEW_VIEWS, why)
                    self.stop.wait(0.05)
                    continue
                stalled_since = None
                ended = self._find_target()
                if ended is not None:
                    return self._end(False, *ended)
                continue
            self._audition()
            frames = self.scenario.frames_for(self.servo.phase)
            observations, failures = self._measure(frames)
            if len(observations) < MIN_CONTRACTORS:
                stalled_since = stalled_since or time.monotonic()
                if time.monotonic() - stalled_since > self.terms.staffing_timeout_s:
                    why = (f"fewer than two usable cameras: no two measurements for "
                           f"{self.terms.staffing_timeout_s:g} s; {self._staffing()}")
                    return self._end(False, TaskCode.TOO_FEW_VIEWS, why)
                # Also mid-task: a spare that joins when a contractor lost the tool must see it
                # move, and the servo makes no move while it is short of two views.
                if FailureCode.TOOL_UNKNOWN in failures and self.reveals < MAX_REVEALS:
                    error = self._reveal_tool()
                    if error:
                        return self._end(False, TaskCode.ROBOT_FAILED, error)
                continue  # failures are counted; measure again (frames newer than the last move)
            stalled_since = None
            if self.auditioning:
                observations = self._end_audition(observations)
            command = self._fuse(observations)
            self._drop_misfits()
            if isinstance(command, Done):
                self._telemetry(None)
                if not command.converged:
                    return self._end(False, TaskCode(command.code), command.reason)
                return self._finish(command)
            result = self._move(command, self.steps - 1)
            self._telemetry(command)
            if isinstance(result, str):
                return self._end(False, TaskCode.ROBOT_FAILED, result)
            self.settled_ns, self.executed = result.settled_ns, result.executed_mm
        return self._end(False, TaskCode.STOPPED, "stopped")

    def _reset(self, set_up: TaskSetUp) -> str | None:
        """Reset the robot to the task's set-up; an error, or None with the fresh world's id,
        its settling time (measurements are of frames after it) and the reset as the command
        the first views follow. The set-up is passed on, never used: the servo knows nothing
        of where start and target are."""
        cmd = self.io.make(
            ResetCommand,
            command_id=derive_id(self.io.id, self.run_id, "reset"),
            manager_id=self.io.id,
            task_id=self.task_id,
            term=self.term,
            seed=set_up.seed,
            start_mm=set_up.start_mm,
            target_mm=set_up.target_mm,
        )
        # Asked again with the same id, as a move: the sim answers a repeat without resetting.
        # Nobody serving the key answers at once: a sim still starting is asked again shortly.
        deadline = time.monotonic() + self.terms.move_timeout_ms / 1000
        while not (got := self.io.ask(
            self.io.keys.robot_reset(), cmd, ResetResult,
            timeout_s=min(MOVE_ATTEMPT_S, max(deadline - time.monotonic(), 0.001)), topic="reset",
        )):
            if time.monotonic() >= deadline:
                return f"the robot did not answer the reset within {self.terms.move_timeout_ms} ms"
            if self.stop.wait(RESET_RETRY_S):
                return "stopped"
        result = got[0][1]
        if not result.accepted:
            return f"the robot refused the reset ({result.refusal}): {result.reason}"
        self.world_id, self.settled_ns, self.last_command = result.world_id, result.settled_ns, cmd.command_id
        return None

    def _await_units(self) -> None:
        """Give the units a moment to announce themselves before the first call, so that the
        first round sees the cell rather than whoever started first."""
        until = time.monotonic() + INITIAL_WAIT_S
        while len(self.alive) < self.terms.max_contractors and time.monotonic() < until:
            self._presence()
            if self.stop.wait(0.05):
                return

    def _staffing(self) -> str:
        alive = ", ".join(sorted(self.alive)) or "none"
        return f"{len(self._active())} contracted, units alive: {alive}"

    def _finish(self, done: Done) -> Outcome:
        reason = done.reason if done.verified else f"{done.reason} (unverified: {done.unverified})"
        if not self.scenario.insert_peg:
            return self._end(True, TaskCode(done.code), reason, done)
        cmd = self.io.make(
            InsertCommand,
            command_id=derive_id(self.io.id, self.run_id, "insert"),
            manager_id=self.io.id,
            task_id=self.task_id,
            term=self.term,
            depth_mm=self.scenario.insert_depth_mm,
            max_force_n=self.scenario.insert_force_n,
        )
        got = self.io.ask(
            self.io.keys.robot_insert(),
            cmd,
            InsertResult,
            timeout_s=self.terms.move_timeout_ms / 1000,
            topic="insert",
        )
        if not got:
            why = f"{reason}; the robot did not answer the insertion"
            return self._end(False, TaskCode.INSERT_UNANSWERED, why, done)
        r = got[0][1]
        self._event(EventKind.AWARD if r.inserted else EventKind.FAILURE, None, f"insert: {r.reason}")
        code = TaskCode.INSERTED if r.inserted else TaskCode.INSERT_FAILED
        return self._end(r.inserted, code, f"{reason}; insertion: {r.reason}", done)

    def _end(self, success: bool, code: TaskCode, reason: str, done: Done | None = None) -> Outcome:
        """Publish the task's result; `done` is the servo's end where its criterion fired."""
        if self.superseded:
            # The task is not over: the manager of the newer term drives it and reports it.
            code, success = TaskCode.SUPERSEDED, False
            self.io.log.warning("task %s: %s", self.task_id, reason)
            for unit in list(self._active()):
                self.apply(self.book.cancel(unit, "superseded", steady_ns()))
            return Outcome(False, reason, self.servo.iteration, (), self.events.snapshot(), code)
        events = self.events.snapshot()
        out = Outcome(success, reason, self.servo.iteration, tuple(self._active()), events, code)
        stated = done is not None and np.isfinite(done.sigma_mm)
        self._await_result_subscriber()
        self.io.publish(
            self.io.keys.manager_result(self.io.id),
            TaskResult,
            must_arrive=True,
            manager_id=self.io.id,
            task_id=self.task_id,
            success=success,
            reason=reason,
            code=code,
            sigma_mm=float(done.sigma_mm) if stated else None,
            verified=bool(done is not None and done.verified),
            unverified="" if done is None else done.unverified,
            iterations=out.iterations,
            contractors=out.contractors,
            events=tuple(events),
            events_dropped=self.events.dropped,
        )
        for unit in list(self._active()):
            self.apply(self.book.cancel(unit, "task ended", steady_ns()))
        return out


    def _await_result_subscriber(self) -> None:
        """A result put while the router is away is lost for good: wait (bounded) until someone
        subscribes to it again. In a running cell the recorder and watchers always do."""
        publisher = self.io.session.declare_publisher(self.io.keys.manager_result(self.io.id))
        try:
            deadline = time.monotonic() + RESULT_WAIT_S
            while not publisher.matching_status.matching and time.monotonic() < deadline:
                if self.stop.wait(0.02):
                    return
        finally:
            publisher.undeclare()

    # --- standby ----------------------------------------------------------------------------
    def standby(self, active_id: str) -> Outcome | None:
        """Follow manager `active_id`'s task, its servo rebuilt step by step from the steps it
        publishes; when its liveliness goes mid-task, take the task over (None: stopped first).
        A task that ended, or none begun, leaves the standby watching."""
        k = self.io.keys
        heard: DropOldest[TaskStart | FusionStep | TaskResult] = DropOldest(MAX_FOLLOWED)
        lost = threading.Event()
        lost_at: list[float] = []

        def on_active(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.DELETE:
                lost_at.append(time.monotonic())
                lost.set()
            else:
                lost.clear()

        for key, cls in ((k.manager_task(active_id), TaskStart), (k.manager_fusion(active_id), FusionStep),
                         (k.manager_result(active_id), TaskResult)):
            self.io.subscribe(key, cls, heard.put)
        self.io.declare(self.io.session.liveliness().declare_subscriber(
            k.alive("manager", active_id), on_active, history=True))
        self.start()  # announced only once it hears everything it follows
        follower = Follower(active_id)
        follower.behind = 0  # started mid-task, maybe: ask for the task so far at once
        self.io.log.info("standby for manager %s", active_id)
        while not self.stop.is_set():
            got_lost = lost.wait(0.01)
            for msg in heard.drain():
                follower.take(msg)
            if not got_lost:
                if follower.behind is not None:  # a step it cannot follow: catch up
                    follower.behind, history = None, ask_history(self.io, active_id)
                    why = history if isinstance(history, str) else follower.catch_up(*history)
                    self.io.log.info("catching up with manager %s: %s", active_id, why or "in step")
                continue
            # The dead manager's last samples may still be on their way behind its token.
            self.stop.wait(STANDBY_GRACE_S)
            for msg in heard.drain():
                follower.take(msg)
            if heard.dropped:
                follower.task = None if follower.task is None else Followed(
                    follower.task.start, None, error="messages of the active manager were dropped")
            task = follower.in_progress()
            if task is None:
                self.io.log.info("manager %s is gone with no task in progress: watching on", active_id)
                lost.clear()
                continue
            return self.take_over(task, lost_at[-1])
        return None

    def take_over(self, followed: Followed, lost_at: float) -> Outcome:
        """Claim the next term of the followed task and continue it from the rebuilt servo:
        the move its last step decided is made only if it never ran, tool-showing moves cut
        short are undone, and no test move is made again."""
        start = followed.start
        self.begin(start.task_id, term=start.term + 1)
        self.lost_at = lost_at
        if followed.servo is not None:
            self.servo, self.steps, self.resumes = followed.servo, followed.steps, start.manager_id
            if followed.last is not None:  # the views it was fusing: their projections are learnt
                known = frozenset(o.camera_id for o in followed.last.observations)
                self.book = replace(self.book, evaluator=KnownFirst(known))
        else:  # steps went unheard: a fresh servo (its test moves) is safe wherever the robot is
            self.io.log.warning("cannot resume task %s (%s): starting it afresh", start.task_id,
                                followed.error)
            self._event(EventKind.FAULT, None, f"resumed afresh: {followed.error}")
            followed = Followed(start, self.servo)
        self._publish_start()
        deadline = time.monotonic() + self.terms.task_deadline_s
        since = "" if followed.last is None else followed.last.command_id
        claim = self._claim(since)
        if isinstance(claim, str):
            return self._end(False, TaskCode.ROBOT_FAILED, claim)
        plan = resume(followed, claim)
        if plan.error:
            return self._end(False, TaskCode.ROBOT_FAILED, f"cannot resume the task: {plan.error}")
        self.world_id, self.settled_ns = claim.world_id, plan.settled_ns
        self.last_command = claim.moves[-1].command_id if claim.moves else since
        self.executed = plan.executed_mm
        last = ("it had decided nothing" if followed.command is None else "its last decision was done"
                if isinstance(followed.command, Done) else "its last move is made now"
                if plan.redo is not None else "its last move had run")
        self._event(EventKind.TAKEOVER, None,
                    f"took task {start.task_id} over from {start.manager_id} in term {self.term} "
                    f"at step {self.steps} ({followed.test_moves} test moves made before; {last})")
        self._await_units()
        if plan.restore_mm is not None:
            result = self._move(Move(displacement_mm=plan.restore_mm, kind="test", iteration=0))
            if isinstance(result, str):
                return self._end(False, TaskCode.ROBOT_FAILED, result)
            self.settled_ns = result.settled_ns
        if plan.redo is not None:
            result = self._move(plan.redo, self.steps - 1)
            self._telemetry(plan.redo)
            if isinstance(result, str):
                return self._end(False, TaskCode.ROBOT_FAILED, result)
            self.settled_ns, self.executed = result.settled_ns, result.executed_mm
        if isinstance(followed.command, Done):
            if not followed.command.converged:
                return self._end(False, TaskCode(followed.command.code), followed.command.reason)
            return self._finish(followed.command)
        return self._serve(deadline)

    def _claim(self, since: str) -> TakeOverResult | str:
        """Claim this term of the task from the robot; its answer, or why there is none."""
        cmd = self.io.make(TakeOver, command_id=derive_id(self.io.id, self.run_id, "claim"),
                           manager_id=self.io.id, task_id=self.task_id, term=self.term,
                           since_command_id=since)
        deadline = time.monotonic() + self.terms.move_timeout_ms / 1000
        while not (got := self.io.ask(
            self.io.keys.robot_take_over(), cmd, TakeOverResult,
            timeout_s=min(MOVE_ATTEMPT_S, max(deadline - time.monotonic(), 0.001)), topic="take_over",
        )):
            if time.monotonic() >= deadline or self.stop.wait(RESET_RETRY_S):
                return f"the robot did not answer the claim of term {self.term} in time"
        result = got[0][1]
        if not result.accepted:
            self.superseded = result.refusal is MoveRefusal.TERM
            return f"the robot refused the claim of term {self.term}: {result.reason}"
        return result

    def _taken_over(self, what: str) -> None:
        """The first accepted award or move of a standby that took over: how long after the
        loss of the manager before it (the takeover time)."""
        if self.lost_at is None:
            return
        elapsed_ms = (time.monotonic() - self.lost_at) * 1000
        self.lost_at = None
        self.io.log.info("taken over: first accepted %s %.0f ms after the loss", what, elapsed_ms)
        self._note(Event(kind=EventKind.TAKEOVER, detail=f"first accepted {what} after the loss",
                         iteration=self.servo.iteration, elapsed_ms=elapsed_ms))


def run_manager(
    scenario: Scenario,
    net: NetworkConfig,
    stop: threading.Event,
    *,
    manager_id: str,
    task_id: str,
    tasks: list[TaskSetUp] | None = None,
    standby_of: str | None = None,
) -> int:
    """Run one task (`task_id`, the robot as it is), or each of `tasks` in turn, the robot reset
    to its set-up first; exit code 0 when every task succeeded, else 1. `standby_of`: instead,
    stand by for that manager and take its task over when it is lost mid-task."""
    failed = 0
    with open_session(net) as session:
        io = AgentIO(session, net.keys, "manager", manager_id)
        agent = ManagerAgent(io, scenario, task_id=task_id if tasks is None else tasks[0].task_id, stop=stop)
        try:
            if standby_of is not None:
                outcome = agent.standby(standby_of)
                if outcome is not None:
                    io.log.info("task %s: %s (%s)", agent.task_id,
                                "success" if outcome.success else "failed", outcome.reason)
                return 0 if outcome is None or outcome.success else 1
            agent.start()
            for i, set_up in enumerate(tasks or [None]):
                if i > 0:
                    agent.begin(set_up.task_id)
                outcome = agent.run(set_up)
                failed += not outcome.success
                io.log.info("task %s: %s (%s)", agent.task_id,
                            "success" if outcome.success else "failed", outcome.reason)
                if stop.is_set():
                    break
        finally:
            io.close()
    return 0 if failed == 0 else 1
