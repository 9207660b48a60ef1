"""The dispatcher: runs a plan as events on the bus and replans when the world departs from it.

One thread owns all execution state and consumes one event queue (statuses, heartbeats,
knowledge, orders, operators' controls, and the messages the bus refused), so there is no
locking beyond the queue; planners run beside it (`runtime.exec.anytime`) and hand back
their plans, which it takes up between events. A step is dispatched as soon as the steps it
waits for in the schedule have succeeded and its agents are ready, so agents work in
parallel. Each step is tracked by its action id,
`<run id>-v<plan version>s<step index>`, unique across runs; a status for an action that is
not in flight (a duplicate, a late one, one of an abandoned plan or another run) is journaled
and otherwise ignored, so no effect is ever applied twice.

Events that arrive together are handled together: the queue is drained (bounded in count and
time), every event is checked against the cell and applied, and the plan is redone once for
all of them. A message that fails a check, or whose handling raises, is journaled as refused
and the loop goes on. A control (`runtime.exec.controls`) is answered with a `control` event
whether it is honoured or not, and journaled before it takes effect.

The journal is written ahead: a command leaves only once its dispatch record is on disk.
Statuses and results are synced with the next dispatch (group commit); after a crash the
agents are asked about whatever was in flight, so nothing needs them on disk sooner. While
the journal cannot be written (a full disk) nothing is handled or dispatched; the dispatcher
retries with a bounded backoff and goes on where it stood.
"""

from __future__ import annotations

import dataclasses
import errno
import logging
import queue
import secrets
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from runtime.bus.interface import Bus
from runtime.bus.messages import (
    ActionState,
    Command,
    Control,
    ControlCommand,
    Event,
    Heartbeat,
    Knowledge,
    Message,
    Order,
    PlanUpdate,
    Query,
    Rejected,
    Role,
    Status,
    action_id,
    parse_action_id,
)
from runtime.cell.actions import NO_INFO, bindings, ground
from runtime.errors import PlanningError
from runtime.exec import journal as J
from runtime.exec.anytime import Background, Problem, QuickJob
from runtime.exec.controls import Controls
from runtime.exec.finish import LATE_FINISH, FinishCheck
from runtime.exec.health import Change, Health
from runtime.exec.knowledge import KnowledgeBase
from runtime.exec.replan import ReplanOutcome, improvement, valid_from
from runtime.exec.run_state import Executed, Flight, Place, RunState
from runtime.exec.screening import Noise, order_problem, short
from runtime.planning.plan import PlanStep, cost_place, describe
from runtime.planning.schedule import precedence
from runtime.planning.solve import gap_closed
from runtime.planning.task import State, Unit

log = logging.getLogger(__name__)

MAX_BATCH = 10_000  # events handled before the plan is redone, at most
BATCH_SECONDS = 0.25  # and for at most this long
RETRY_FIRST, RETRY_LONGEST = 0.25, 5.0  # waits between attempts to write a held journal, s
HOLDING_EVERY = 10.0  # s between the lines that say who the daemon is waiting for
QUICK_LIMIT = 1.0  # s: the budget of the plan adopted at once (anytime replanning)
ANSWERS_KEPT = 20  # answers to controls the state keeps, for senders that missed the event
TICK_EVERY = 0.25  # s: the longest wait of the loop between two calls of `on_tick`
KNOWLEDGE_EVERY = 0.25  # s: knowledge updates that come within it are taken up together
KNOWLEDGE_REPLAN_EVERY = 2.0  # s: at most one replan for knowledge alone this often
Say = Callable[..., None]  # say(message, level="info"), level "info", "warning" or "error"


def _num(value: float | None) -> str:
    return "none" if value is None else f"{value:.3f}"


def new_run_id() -> str:
    """A fresh run's id: `r` and 10 hex digits."""
    return "r" + secrets.token_hex(5)


_DETAILS = {"?p": "part", "?k": "kind", "?h": "host", "?r": "result", "?l": "location",
            "?i": "info", "?g": "guide", "?w": "path", "?from": "from", "?to": "to"}


def command_details(kb: KnowledgeBase, step: PlanStep) -> dict[str, Any]:
    """What an adapter needs beyond the PDDL arguments: places, parts, waypoints, info."""
    b = bindings(step.action, step.args)
    details: dict[str, Any] = {key: b[var] for var, key in _DETAILS.items() if var in b}
    if details.get("info") == NO_INFO:
        details["info"] = None
    if "guide" in details:
        details["lead"] = b["?a"]
    if step.action == "move":
        path = kb.cell.paths[b["?w"]]
        # Only the points between the two locations: the adapter knows each location's own
        # approach pose, and the location points themselves lie on the table surface.
        inner = list(path.points[1:-1])
        points = inner if (b["?from"], b["?to"]) == path.ends else inner[::-1]
        details["waypoints"] = [list(p) for p in points]
    return details


class Dispatcher:
    """Executes plans for one cell. `run()` returns when the goal is reached or no plan is
    left while no agent is missing (unless `keep_running`), when an operator's cancel has let
    the actions in flight finish, at `deadline`, or on `stop()`.

    Planning is anytime: a plan found within `quick_limit` seconds is adopted at once and, if
    it is not proven optimal, a background search with the full `time_limit` from the same
    start state proves it or replaces it at a safe point (`runtime.exec.anytime`). The loop
    never waits for a planner: it goes on hearing agents and operators, and calls `on_tick`
    at least every 0.5 s while it is sound (a watchdog's ping: no wait of its own is longer
    than TICK_EVERY, and a batch of events is handled within BATCH_SECONDS).

    One thread drives it; only `snapshot` (state queries) and `stop` are called from others.
    """

    def __init__(self, kb: KnowledgeBase, bus: Bus, journal: J.Journal, *, run_id: str,
                 planner: str = "fd-opt", time_limit: float = 60.0,
                 quick_limit: float = QUICK_LIMIT, time_scale: float = 1.0,
                 keep_running: bool = False, say: Say | None = None,
                 identity: dict[str, Any] | None = None,
                 on_tick: Callable[[], None] | None = None,
                 state: RunState | None = None) -> None:
        self._kb, self._bus, self._journal = kb, bus, journal
        # Everything the journal determines changes only through `_record` (run_state.py).
        self._run = state if state is not None else RunState(kb)
        if self._run.kb is not kb:
            raise ValueError("the run state must hold the dispatcher's knowledge base")
        self._run_id, self._identity = run_id, identity or {}
        self._planner, self._time_limit, self._time_scale = planner, time_limit, time_scale
        self._quick_limit = min(quick_limit, time_limit)
        self._keep_running = keep_running
        self._say: Say = say if say is not None else (lambda _m, _level="info": None)
        self._on_tick = on_tick or (lambda: None)
        self._hb_timeout = kb.cell.execution.heartbeat_timeout
        self._items = kb.items()
        self._outbox: list[tuple[PlanStep, list[tuple[str, Command]]]] = []  # not sent yet
        self._wanted: list[tuple[str, str, bool]] = []  # replan triggers not acted on yet
        self._knowledge: dict[tuple[str, str], tuple[Knowledge, int]] = {}  # this batch's
        self._knowledge_replan = -KNOWLEDGE_REPLAN_EVERY  # monotonic: the last one for it
        self._knowledge_due = 0.0  # monotonic: when the pending knowledge is taken up
        self._knowledge_taken = -KNOWLEDGE_EVERY  # monotonic: when it last was
        # per agent, the items a cost of it depends on: a change of any other costs nothing
        self._costed = {n: frozenset(a.requires.values()) for n, a in kb.cell.agents.items()
                        if a.is_robot}
        self._recovering: dict[str, dict[str, Status]] | None = None  # while reconciling
        self._answered: set[str] = set()  # agents whose account of the run is complete
        self._answers: deque[dict[str, Any]] = deque(maxlen=ANSWERS_KEPT)  # to controls
        self._job: QuickJob | None = None  # a plan being made; nothing new leaves meanwhile
        self._job_for: dict[str, Any] = {}  # what that plan answers: trigger, detail, ...
        self._background: Background | None = None  # proving or bettering the current plan
        self._bg_for: dict[str, Any] = {}  # its failed places, what had left before it, ...
        self._no_plan: str | None = None
        self._held: str | None = None  # why the journal cannot be written, while it cannot
        self._said_holding = 0.0
        self._planning_seconds = 0.0  # time spent planning, for the report's timing
        self._stop = threading.Event()
        self._health = Health(kb.cell, kb.lost)
        self._finishes = FinishCheck(kb.cell)  # a worker's finish, checked again here
        self._noise = Noise(self._record, self._emit, self._say)
        self._events: queue.Queue[Message | Rejected] = bus.queue_subscribe(
            [bus.keys.all_status(), bus.keys.all_heartbeats(), bus.keys.all_knowledge(),
             bus.keys.order(), bus.keys.control()])
        self._state_queryable = bus.declare_state_queryable(self.snapshot)

    # -- what the daemon reads -----------------------------------------------------

    @property
    def kb(self) -> KnowledgeBase:
        """What the dispatcher believes; its effects and knowledge are applied here."""
        return self._kb

    @property
    def version(self) -> int:
        """The current plan version (0 before the first plan)."""
        return self._run.version

    @property
    def plan(self) -> list[PlanStep]:
        """The steps of the current plan, dispatched or not."""
        return list(self._run.steps.values())

    @property
    def replans(self) -> list[dict[str, Any]]:
        """Every plan adopted after the first: {plan_version, trigger, detail}."""
        return list(self._run.replans)

    @property
    def executed(self) -> list[Executed]:
        """The steps that ended, in the order they ended."""
        return list(self._run.executed)

    @property
    def in_flight(self) -> list[str]:
        """The action ids dispatched and not yet ended."""
        return list(self._run.flights)

    @property
    def plan_versions(self) -> list[dict[str, Any]]:
        """Every plan version's status: {version, trigger, detail, cost_before, cost, proven,
        lower_bound}; a later proof or bound updates its version's entry."""
        return [dict(v) for v in self._run.versions]

    @property
    def controls(self) -> Controls:
        """What the operator has asked of the run."""
        return self._run.controls

    @property
    def planning_seconds(self) -> float:
        """Time spent planning so far."""
        return self._planning_seconds

    @property
    def no_plan(self) -> str | None:
        """Why there is no plan, while there is none."""
        return self._no_plan

    @property
    def state(self) -> RunState:
        """The run's journaled state (read it on the dispatcher's thread only)."""
        return self._run

    def record(self, kind: str, data: dict[str, Any], *, sync: bool = True) -> dict[str, Any]:
        """Journal a record, then apply it to the run state: the one way that state changes,
        live as on replay."""
        rec = self._journal.append(kind, data, sync=sync)
        self._run.apply(rec)
        return rec

    def _record(self, kind: str, data: dict[str, Any], sync: bool = True) -> None:
        self.record(kind, data, sync=sync)

    # -- planning ------------------------------------------------------------------

    def first_plan(self) -> None:
        """Plan a new run, hearing agents and operators until the quick plan is adopted (or
        there is none). Unlike `replan`, nothing is journaled as a replan: there is no plan
        to replace."""
        self._wanted = []
        self._start_planning("start", "", keep_if_no_worse=False, events=0)
        self.await_plan()

    def replan(self, trigger: str, detail: str, *, keep_if_no_worse: bool = False,
               events: int = 1) -> None:
        """Plan the rest from the state the actions in flight will leave, and adopt the new
        plan, or keep the current one when `keep_if_no_worse` and it is no dearer. `events`
        counts the triggers it answers (they arrived together). Returns once decided."""
        self._wanted = []  # this plan accounts for every event so far
        self._start_planning(trigger, detail, keep_if_no_worse=keep_if_no_worse, events=events)
        self.await_plan()

    def await_plan(self) -> None:
        """Go on hearing agents and operators until the plan being made is decided."""
        while self._job is not None and not self._stop.is_set():
            self._cycle()

    def _start_planning(self, trigger: str, detail: str, *, keep_if_no_worse: bool,
                        events: int) -> None:
        """Start the quick plan for a trigger; a better plan being sought for the current
        version is moot now."""
        self._cancel_background()
        remaining = [self._run.steps[i] for i in self._run.pending] if trigger != "start" else None
        problem = Problem.of(self._kb, self._projected(), self._unavailable())
        # The quick budget is fixed: the planner is anytime and hands back the best valid
        # plan it has when the budget ends, so the floor never idles for a proof (the proof,
        # or a better plan, is the background's).
        quick = self._quick_limit
        # A replan on a running floor tries the relaxation's own plan first: proven in a
        # fraction of a second where it applies (the run's first plan keeps the makespan
        # tie-break of the unit-by-unit search).
        self._job = QuickJob(problem, remaining, planner=self._planner, quick=quick,
                             full=self._time_limit, keep_if_no_worse=keep_if_no_worse,
                             relaxation_first=trigger != "start")
        self._job_for = {"trigger": trigger, "detail": short(detail), "events": events,
                         "cost_before": round(sum(s.cost for s in remaining), 6)
                         if remaining and self._run.steps else None}

    def _want(self, trigger: str, detail: str, keep_if_no_worse: bool = False) -> None:
        """Ask for a replan once the events that arrived together are all applied."""
        self._wanted.append((trigger, detail, keep_if_no_worse))

    def _replan_if_wanted(self) -> None:
        if not self._wanted or self._job is not None:  # a plan being made: its turn first
            return
        if all(t == "knowledge" for t, _, _ in self._wanted) and \
                time.monotonic() < self._knowledge_replan + KNOWLEDGE_REPLAN_EVERY:
            return  # the current plan stays valid: dispatch it meanwhile, replan once later
        if any(t == "knowledge" for t, _, _ in self._wanted):
            self._knowledge_replan = time.monotonic()
        wanted = self._wanted
        self._wanted = []
        trigger, detail, _ = wanted[0]
        if len(wanted) > 1:
            others = sorted({t for t, _, _ in wanted[1:]})
            detail = f"{detail} (and {len(wanted) - 1} more: {', '.join(others)})"
        self._start_planning(trigger, detail, keep_if_no_worse=all(k for *_, k in wanted),
                             events=len(wanted))

    def _poll_planning(self) -> None:
        """Take up what the planners have found: the quick plan, or the background's for
        the current version."""
        job = self._job
        if job is not None and job.done:
            self._job = None
            self._decided(job)
        background = self._background
        if background is not None and background.done and not self._wanted:
            self._background = None
            self._judge(background)

    def _decided(self, job: QuickJob) -> None:
        """Journal and apply the quick plan's decision. A plan that no longer holds (the
        world changed while it was made) is superseded: the replan that follows accounts for
        the change."""
        d, meta = job.decision, self._job_for
        self._planning_seconds += d.seconds
        trigger, detail, outcome, reason = meta["trigger"], meta["detail"], d.outcome, d.reason
        steps: list[PlanStep] = []
        if outcome == ReplanOutcome.ADOPTED:
            try:
                steps = valid_from(self._kb, self._projected(), d.plan.steps,
                                   self._unavailable(), d.banned)
            except PlanningError as err:
                outcome, reason = ReplanOutcome.SUPERSEDED, f"the world changed meanwhile: {err}"
                if not self._wanted:
                    self._want("failure", "the plan made no longer holds")
        cost = round(sum(s.cost for s in steps), 6) if outcome == ReplanOutcome.ADOPTED else None
        proven = bool(d.plan and d.plan.optimal and outcome == ReplanOutcome.ADOPTED)
        bound = d.plan.lower_bound if d.plan and outcome == ReplanOutcome.ADOPTED else None
        if trigger != "start":
            status = {"cost_before": meta["cost_before"],
                      "cost_after": meta["cost_before"] if outcome == ReplanOutcome.KEPT else cost,
                      "proven": proven, "lower_bound": bound}
            self._record(J.REPLAN, {"trigger": trigger, "detail": detail,
                                    "events": meta["events"], "outcome": outcome,
                                    "reason": reason, "seconds": round(d.seconds, 4), **status})
            self._emit("replan", trigger=trigger, detail=detail, events=meta["events"],
                       outcome=outcome, reason=reason, seconds=round(d.seconds, 4), **status)
        if outcome == ReplanOutcome.KEPT:
            self._say(f"replan ({trigger}: {detail}): kept plan v{self._run.version}, {reason}")
            return
        if outcome == ReplanOutcome.SUPERSEDED:
            self._say(f"replan ({trigger}: {detail}): plan dropped, {reason}", "warning")
            return
        if outcome == ReplanOutcome.NO_PLAN:
            self._no_plan = reason  # the replan record cleared the plan (a first one had none)
            self._say(f"{'' if trigger == 'start' else f'replan ({trigger}: {detail}): '}"
                      f"NO PLAN: {reason}; holding", "warning")
            return
        self._no_plan = None
        self._adopt(steps, trigger, detail, cost, proven=proven, lower_bound=bound,
                    cost_before=meta["cost_before"])
        if not proven and job.budget < self._time_limit:
            self._start_background(dataclasses.replace(job.problem, banned=d.banned))
            self._say(f"plan v{self._run.version} not proven optimal (bound {_num(bound)}): "
                      f"searching on in the background for up to {self._time_limit:g} s")

    def _start_background(self, problem: Problem, restart: bool = False) -> None:
        """Search from `problem.state` with the full budget for the current version.
        `restart`: from the state now projected, after a better plan from the version's own
        start could not be used."""
        self._cancel_background()
        self._background = Background(problem, planner=self._planner,
                                      time_limit=self._time_limit, plan_version=self._run.version)
        self._bg_for = {"banned": problem.banned, "restart": restart,
                        "before": self._dispatched_ids()}

    def _dispatched_ids(self) -> set[str]:
        """The action ids dispatched so far (a background search's start state has them)."""
        return set(self._run.flights) | {e.action_id for e in self._run.executed}

    def _judge(self, background: Background) -> None:
        """The background search from S0 is back: record what it proves about the current
        plan version, or adopt its better plan's remainder as a new version ("improved")."""
        out, version = background.outcome, background.plan_version
        if version != self._run.version or not self._run.versions:
            return  # a later plan replaced the one it worked for
        entry, restart, before = self._run.versions[-1], self._bg_for["restart"], self._bg_for["before"]
        if out.plan is None:
            self._record_proof(entry, "failed", out.seconds, reason=short(out.error),
                               restart=restart)
            return
        better = out.plan
        pending = [self._run.steps[i] for i in self._run.pending]
        bound = entry["lower_bound"]
        if not restart:  # a plan from the version's own start: its bound bounds the version
            bounds = [b for b in (entry["lower_bound"], better.lower_bound) if b is not None]
            bound = round(min(max(bounds), entry["cost"]), 6) if bounds else None
            if better.total_cost >= entry["cost"] - 1e-6:
                proven = gap_closed(entry["cost"], bound)
                self._record_proof(entry, "proven" if proven else "bound", out.seconds,
                                   better_cost=round(better.total_cost, 6), proven=proven,
                                   lower_bound=bound)
                return
        dispatched = [f.step for a, f in self._run.flights.items()
                      if f.plan_version == version and a not in before] + [
            e.step for e in self._run.executed if e.plan_version == version
            and e.status == ActionState.SUCCEEDED and e.action_id not in before]
        found = improvement(self._kb, self._projected(), better, dispatched, pending,
                            self._unavailable(), self._bg_for["banned"])
        if isinstance(found, str):
            self._record_proof(entry, "discarded", out.seconds, reason=found,
                               better_cost=round(better.total_cost, 6), restart=restart,
                               lower_bound=bound)
            if not restart and pending:  # once: search on from where the run stands now
                now = Problem.of(self._kb, self._projected(), self._unavailable())
                self._start_background(dataclasses.replace(now, banned=self._bg_for["banned"]),
                                       restart=True)
                self._say(f"plan v{version}: searching on from the state the run is in now")
            return
        self._record_proof(entry, "improved", out.seconds, better_cost=round(better.total_cost, 6),
                           restart=restart, lower_bound=bound)
        left = round(sum(s.cost for s in pending), 6)
        detail = (f"the background search found a plan of {better.total_cost:.3f} from the "
                  f"{'state of its restart' if restart else 'same start'} (this one "
                  f"{entry['cost']:.3f})")
        status = {"cost_before": left, "cost_after": round(found.cost, 6),
                  "proven": better.optimal, "lower_bound": found.lower_bound}
        self._record(J.REPLAN, {"trigger": "improved", "detail": detail, "events": 0,
                                "outcome": ReplanOutcome.ADOPTED, "reason": "",
                                "seconds": round(out.seconds, 4), **status})
        self._emit("replan", trigger="improved", detail=detail, events=0,
                   outcome=ReplanOutcome.ADOPTED, reason="", seconds=round(out.seconds, 4),
                   **status)
        self._adopt(found.steps, "improved", detail, round(found.cost, 6), proven=better.optimal,
                    lower_bound=found.lower_bound, cost_before=left)

    def _record_proof(self, entry: dict[str, Any], outcome: str, seconds: float, *,
                      reason: str = "", better_cost: float | None = None,
                      restart: bool = False, proven: bool | None = None,
                      lower_bound: float | None | object = ...) -> None:
        """Journal and announce what a background search found about a plan version
        (`restart`: a search from a later state, which proves nothing of the version);
        `proven` and `lower_bound` are the version's now (default: as they were)."""
        data = {"plan_version": entry["version"], "outcome": outcome,
                "proven": entry["proven"] if proven is None else proven,
                "lower_bound": entry["lower_bound"] if lower_bound is ... else lower_bound,
                "cost": entry["cost"], "better_cost": better_cost, "reason": reason,
                "seconds": round(seconds, 4), "restart": restart}
        self._record(J.PROOF, data)
        self._emit("proof", **data)
        what = {"proven": "proven optimal", "bound": f"not proven, lower bound "
                f"{_num(entry['lower_bound'])}", "improved": f"a cheaper plan ({better_cost})",
                "discarded": f"a cheaper plan ({better_cost}) not adoptable: {reason}",
                "failed": f"no answer: {reason}"}[outcome]
        self._say(f"plan v{entry['version']} (cost {entry['cost']:.3f}): background search "
                  f"after {seconds:.1f} s: {what}")

    def _cancel_background(self) -> None:
        if self._background is not None:
            self._background.cancel()
            self._background = None
        self._bg_for = {}

    def _unavailable(self) -> frozenset[str]:
        """Agents planning must do without besides the lost: held out or out of service."""
        return self._health.held_out() | frozenset(self._run.controls.out_of_service)

    def _projected(self) -> State:
        """The state once every action in flight has succeeded."""
        state = self._kb.state
        for f in self._run.flights.values():
            state = ground(f.step.action, f.step.args).apply(state)
        return state

    def _adopt(self, steps: list[PlanStep], trigger: str, detail: str, cost: float, *,
               proven: bool = False, lower_bound: float | None = None,
               cost_before: float | None = None) -> None:
        after = {i: set(p) for i, p in precedence(steps).items()}
        # New steps wait for the in-flight steps they interfere with (same agent or atoms).
        flying = list(self._run.flights.values())
        waits: dict[int, list[str]] = {}
        if flying:
            carried = [PlanStep(-k - 1, f.step.action, f.step.args, f.step.agents, f.step.cost)
                       for k, f in enumerate(flying)]
            order = precedence(carried + steps)
            for s in steps:
                waits[s.index] = [flying[-i - 1].action_id for i in order[s.index] if i < 0]
                after[s.index] = {i for i in order[s.index] if i > 0}
        version = self._run.version + 1
        status = {"cost_before": cost_before, "cost": cost, "proven": proven,
                  "lower_bound": None if lower_bound is None else round(lower_bound, 6)}
        doc = [{"index": s.index, "action": s.action, "agents": list(s.agents),
                "args": list(s.args), "cost": s.cost, "after": sorted(after[s.index])}
               for s in steps]
        self._record(J.PLAN, {"plan_version": version, "trigger": trigger, "detail": detail,
                              **status, "steps": doc,
                              "waits": {str(i): w for i, w in waits.items() if w}})
        self._bus.publish(self._bus.keys.plan(), PlanUpdate(
            cell=self._bus.cell, plan_version=version, steps=doc, cost=cost))
        self._emit("plan", plan_version=self._run.version, trigger=trigger, steps=len(steps),
                   **status)
        proof = "proven optimal" if proven else f"not proven (bound {_num(lower_bound)})"
        self._say(f"plan v{self._run.version} ({trigger}{': ' + detail if detail else ''}): "
                  f"{len(steps)} steps, cost {cost:.3f}, {proof}")

    # -- dispatch ------------------------------------------------------------------

    def _busy(self) -> set[str]:
        return {a for f in self._run.flights.values() for a in f.step.agents}

    def _dispatch_ready(self) -> None:
        """Send every step that may start now. Their dispatch records are made durable
        together, before any command leaves (write-ahead). Nothing leaves while paused,
        cancelling, or while a plan is being made (the current one is about to go)."""
        if self._journal.fault is not None or self._outbox or self._job is not None \
                or self._run.controls.paused or self._run.controls.cancelled:
            return
        out = self._run.controls.out_of_service
        now = time.monotonic()
        busy = self._busy()
        ready = []
        for index in self._run.pending:
            step = self._run.steps[index]
            if not self._run.after[index] <= self._run.done_steps or self._run.waits.get(index, set()) & set(
                    self._run.flights):
                continue
            if set(step.agents) & busy or not all(self._health.ready(a, now) and a not in out
                                                  for a in step.agents):
                continue
            ready.append(step)
            busy |= set(step.agents)
        if not ready:
            return
        self._outbox = [(step, self._prepare(step)) for step in ready]
        self._send_outbox()

    def _send_outbox(self) -> None:
        """Publish the prepared commands once their dispatch records are durable; while the
        journal cannot be written they wait."""
        if not self._outbox or not self._journal.sync():
            return
        now = time.monotonic()
        for step, batch in self._outbox:
            flight = self._run.flights.get(batch[0][1].action_id)
            if flight is not None:
                flight.deadline = now + flight.timeout  # from when it really leaves
            for key, cmd in batch:
                self._bus.publish(key, cmd)
            self._emit("dispatch", action_id=batch[0][1].action_id, step=step.index,
                       what=describe(step))
            self._say(f"-> {batch[0][1].action_id} {describe(step)}")
        self._outbox = []

    def _prepare(self, step: PlanStep) -> list[tuple[str, Command]]:
        """Record a step as in flight and build its commands (one per participant)."""
        aid = action_id(self._run_id, self._run.version, step.index)
        duration, timeout = self._duration(step), self._timeout(step)
        details = command_details(self._kb, step)
        roles = {step.agents[0]: Role.PARTNER, step.agents[1]: Role.LEAD} if \
            step.action == "cooperate" else {step.agents[0]: Role.LEAD}
        self._record(J.DISPATCH, {"action_id": aid, "plan_version": self._run.version,
                                  "index": step.index, "action": step.action,
                                  "args": list(step.args), "agents": list(step.agents),
                                  "cost": step.cost, "timeout": timeout}, sync=False)
        return [(self._bus.keys.cmd(agent), Command(
            cell=self._bus.cell, action_id=aid, plan_version=self._run.version, agent=agent,
            action=step.action, args=list(step.args), agents=list(step.agents), role=role,
            duration=duration, timeout=timeout, details=details)) for agent, role in roles.items()]

    def _duration(self, step: PlanStep) -> float:
        # The one place durations are scaled: an adapter runs a command's duration as given.
        return self._kb.cell.duration(step.action) * self._time_scale

    def _timeout(self, step: PlanStep) -> float:
        e = self._kb.cell.execution
        if any(self._finishes.is_worker(agent) for agent in step.agents):
            return e.human_timeout + self._hb_timeout  # a person's seconds
        return self._duration(step) * e.timeout_factor + self._hb_timeout

    def _query(self, flight: Flight, agents: list[str] | tuple[str, ...]) -> None:
        for agent in agents:
            self._bus.publish(self._bus.keys.cmd(agent), Query(
                cell=self._bus.cell, action_id=flight.action_id,
                plan_version=flight.plan_version, agent=agent))

    def _requery(self, agent: str, why: str) -> None:
        """Ask an agent about its actions in flight (and one it timed out on): statuses may
        have been lost while it could not be heard."""
        for flight in self._run.flights.values():
            if agent in flight.step.agents:
                flight.requery = why
                self._query(flight, [agent])
        stuck = self._health.stuck().get(agent)
        if stuck in self._run.timed_out:
            self._query(self._run.timed_out[stuck], [agent])

    # -- events --------------------------------------------------------------------

    def _handle(self, msg: Message | Rejected) -> None:
        """Apply one event. Whatever goes wrong is journaled as a refused message; only a
        journal that cannot be used at all ends the loop."""
        try:
            match msg:
                case Rejected():
                    self._noise.refuse(msg.reason, security=msg.impostor, key=msg.key,
                                       size=msg.size)
                case Status():
                    self._on_status(msg)
                case Heartbeat():
                    self._on_heartbeat(msg)
                case Knowledge():
                    self._on_knowledge(msg)
                case Order():
                    self._on_order(msg)
                case Control():
                    self._on_control(msg)
                case _:
                    self._noise.refuse(f"a {msg.type} message where the daemon listens for "
                                       "statuses, heartbeats, knowledge, orders and controls",
                                       security=False, msg_type=msg.type)
        except J.JournalError:
            raise
        except Exception as err:  # a bug or a message no check foresaw: never the loop's end
            log.debug("handling %r failed", msg, exc_info=True)
            self._noise.refuse(f"{type(err).__name__} while handling it: {err}", security=False,
                               msg_type=getattr(msg, "type", None),
                               agent=getattr(msg, "agent", None),
                               action_id=getattr(msg, "action_id", None))

    def _impostor(self, msg: Status | Heartbeat | Knowledge, reason: str) -> None:
        self._noise.refuse(reason, security=True, msg_type=msg.type, agent=msg.agent,
                           action_id=msg.action_id)

    def _on_status(self, st: Status) -> None:
        aid = st.action_id or ""
        if st.agent not in self._kb.cell.agents:
            return self._impostor(st, f"status from {st.agent!r}, not an agent of the cell")
        if st.execution is not None:
            return self._on_execution(st)
        owners = self._run.dispatched.get(aid)
        if owners is not None and st.agent not in owners:
            return self._impostor(st, f"status for {aid} from {st.agent}, but it was "
                                      f"dispatched to {', '.join(owners)}")
        record = {"action_id": st.action_id, "agent": st.agent, "state": st.state,
                  "reason": st.reason and short(st.reason), "plan_version": st.plan_version,
                  **({"interrupted": True} if st.interrupted else {})}
        flight = self._run.flights.get(aid)
        if flight is None:
            late = self._run.timed_out.get(aid)
            if late is not None and st.plan_version == late.plan_version:
                self._record(J.STATUS, {**record, "ignored": False, "late": True,
                                        "learned": st.learned}, sync=False)
                return self._on_late(late, st)
        if flight is None or st.plan_version != flight.plan_version:
            return self._noise.ignored(J.STATUS, {**record, "ignored": True})
        refused = self._finishes.refusal(st)
        if refused is not None:
            self._say(f"{st.agent}'s finish of {aid} NOT taken: {refused}", "warning")
            return self._impostor(st, f"finish refused: {refused}")
        if self._finishes.delivered(st) is not None or st.state == ActionState.SUCCEEDED \
                and self._finishes.is_worker(st.agent):
            record["evidence"] = st.evidence  # checked: the order's delivery, or its finish
        self._record(J.STATUS, {**record, "ignored": False, "learned": st.learned,
                                "progress": st.progress}, sync=False)
        if st.state == ActionState.FAILED and st.interrupted:  # stopped, not failing: retry
            self._finish(flight, ActionState.FAILED, st.reason or "interrupted")
            self._want("interrupted", f"{describe(flight.step)} interrupted: {st.reason}")
        elif st.state == ActionState.FAILED:
            self._failed(flight, st.agent, st.reason or "failed")
        elif st.state == ActionState.UNKNOWN:  # the command never reached it: not its failure
            reason = " ".join(["not known to its agent", flight.requery]).strip()
            self._finish(flight, ActionState.FAILED, reason)
            self._want("failure", f"{describe(flight.step)}: {reason}")
        elif all(s == ActionState.SUCCEEDED for s in flight.states.values()):
            self._finish(flight, ActionState.SUCCEEDED)
            for agent in flight.step.agents:
                if self._health.succeeded(agent):
                    self._say(f"{agent} succeeded again: no longer held out")
                    self._want("agent_back", f"{agent} succeeded again", True)

    def _failed(self, flight: Flight, agent: str, reason: str) -> None:
        """An action failed: record it, avoid what failed, slow down a failing agent."""
        self._finish(flight, ActionState.FAILED, reason)
        self._ban(flight.step, agent, reason)
        self._backoff(agent, reason)
        self._want("failure", f"{describe(flight.step)} failed: {reason}")

    def _ban(self, step: PlanStep, agent: str, reason: str) -> None:
        """Keep plans off what failed, for as long as the agent's retry rule says."""
        rule, place = self._kb.cell.retry.of(agent), cost_place(step)
        until_done = None if rule.ban_actions is None else self._run.succeeded + rule.ban_actions
        until = None if rule.ban_seconds is None else round(time.time() + rule.ban_seconds, 3)
        self._record(J.BAN, {"agent": place[0], "action": place[1], "place": place[2],
                             "reason": short(reason), "until_done": until_done, "until": until},
                     sync=False)
        self._emit("ban", **self._run.bans[place].to_json())

    def _lift_bans(self, places: list[Place], why: str, by: str = "") -> None:
        """Lift bans (expired, or an operator's); the plan may use those places again."""
        if not places:
            return
        self._record(J.UNBAN, {"places": [list(p) for p in places], "why": short(why),
                               "by": short(by, 60)}, sync=False)
        what = ", ".join(" ".join(p) for p in places)
        self._emit("unban", places=[list(p) for p in places], why=short(why), by=short(by, 60))
        self._say(f"ban lifted ({why}): {what}")
        self._want("unban", f"ban lifted ({why}): {what}", True)

    def _expire_bans(self) -> None:
        done, now = self._run.succeeded, time.time()
        self._lift_bans([p for p, b in self._run.bans.items() if b.expired(done, now)],
                        "expired by the retry policy")

    def _backoff(self, agent: str, reason: str) -> None:
        if self._health.failed(agent, reason, time.monotonic()) is None:
            cause = self._health.failing()[agent]
            self._say(f"{agent} keeps failing: {short(cause, 120)}; held out until it succeeds, "
                      "restarts or an order comes", "warning")
            self._emit("failing", agent=agent, cause=short(cause))

    def _on_late(self, flight: Flight, st: Status) -> None:
        """A status for an action that timed out: its agent is free once it is final, and a
        success is applied (the work was done) when the state still allows it."""
        aid = flight.action_id
        if not st.final:
            self._health.stick(st.agent, aid)  # still at it (as its agent says after a restart)
            return
        self._health.unstick(st.agent, aid)
        if st.state == ActionState.FAILED:  # its status record ended its wait
            if not st.interrupted:
                self._backoff(st.agent, st.reason or "failed")
            self._say(f"{st.agent} answered {aid} after its timeout: failed", "warning")
            self._want("late_status", f"{st.agent} failed {aid} after its timeout")
            return
        if not all(s == ActionState.SUCCEEDED for s in flight.states.values()):
            return
        for agent in flight.step.agents:
            self._health.unstick(agent, aid)
            self._health.succeeded(agent)
        step = flight.step
        problem = self._late_conflict(step)
        self._record(J.LATE, {"action_id": aid, "applied": problem is None,
                              "reason": problem, "plan_version": flight.plan_version,
                              "action": step.action, "args": list(step.args),
                              "agents": list(step.agents), "cost": step.cost,
                              "learned": flight.learned}, sync=False)
        self._emit("late", action_id=aid, what=describe(step), applied=problem is None,
                   reason=problem)
        if problem is not None:
            self._say(f"<- {aid} succeeded after its timeout, NOT applied: {problem}", "warning")
            self._want("late_status", f"{describe(step)} succeeded after its timeout")
            return
        self._say(f"<- {aid} succeeded after its timeout: applied")
        self._want("late_success", f"{describe(step)} succeeded after its timeout")

    def _late_conflict(self, step: PlanStep) -> str | None:
        """Why a late success cannot be applied now, or None: its preconditions must still
        hold, applying it must not take anything from an action in flight, and no worker
        took part (the plan went on without them, maybe with a robot in their place)."""
        if any(self._finishes.is_worker(agent) for agent in step.agents):
            return LATE_FINISH
        unmet = self._kb.unmet(step)
        if unmet:
            return "its preconditions no longer hold: " + ", ".join(" ".join(a) for a in unmet)
        after = ground(step.action, step.args).apply(self._kb.state)
        for f in self._run.flights.values():
            if self._kb.unmet(f.step, after):
                return f"it conflicts with {f.action_id} ({describe(f.step)}), in flight"
        return None

    def _finish(self, flight: Flight, result: ActionState, reason: str | None = None) -> None:
        reason = reason and short(reason)
        self._record(J.DONE, {"action_id": flight.action_id, "result": result,
                              "reason": reason, "plan_version": flight.plan_version,
                              "action": flight.step.action, "args": list(flight.step.args),
                              "agents": list(flight.step.agents), "cost": flight.step.cost,
                              "learned": flight.learned}, sync=False)
        if result == ActionState.SUCCEEDED:  # a ban may count successes down
            self._expire_bans()
        self._emit("done", action_id=flight.action_id, result=result, reason=reason,
                   what=describe(flight.step), agents=list(flight.step.agents),
                   action_version=flight.plan_version)
        self._say(f"<- {flight.action_id} {result}{': ' + reason if reason else ''}",
                  "warning" if result == ActionState.FAILED else "info")

    def _on_heartbeat(self, hb: Heartbeat) -> None:
        agent = hb.agent
        if agent not in self._kb.cell.agents:
            return self._impostor(hb, f"heartbeat from {agent!r}, not an agent of the cell")
        now = time.monotonic()
        outage = self._health.outage(agent, now)
        change = self._health.beat(agent, hb.seq, hb.boot, now)
        if change == Change.STALE:
            return self._noise.refuse(f"stale heartbeat {hb.seq} (boot {short(hb.boot, 20)!r}): "
                                      "from a replaced process or back in its sequence",
                                      security=False, msg_type=hb.type, agent=agent)
        if change == Change.BACK:
            self._say(f"{agent} is back")
            self._emit("back", agent=agent)
            self._want("agent_back", f"{agent} sends heartbeats again", self._no_plan is None)
        elif change == Change.REACHABLE:
            for flight in self._run.flights.values():
                if agent in flight.step.agents:
                    flight.deadline += outage  # the time it could not be heard is not its fault
            self._say(f"{agent} answers again after {outage:.1f} s: asking about its actions")
            self._emit("reachable", agent=agent, silent_s=round(outage, 1))
            self._requery(agent, "after it came back")
        elif change == Change.RESTARTED:
            self._say(f"{agent} restarted (heartbeat {hb.seq}): asking about its actions",
                      "warning")
            self._emit("restarted", agent=agent)
            self._requery(agent, "after its restart")
            self._want("agent_back", f"{agent} restarted", self._no_plan is None)
        elif change == Change.MISSED:
            self._requery(agent, "after missed heartbeats")

    def _on_knowledge(self, k: Knowledge) -> None:
        if k.agent not in self._kb.cell.agents:
            return self._impostor(k, f"knowledge for {k.agent!r}, not an agent of the cell")
        if k.item not in self._items:
            return self._noise.refuse(f"knowledge of {short(k.item, 60)!r}, an item no agent of "
                                      "the cell knows or requires", security=False,
                                      msg_type=k.type, agent=k.agent)
        key = (k.agent, k.item)
        if not self._knowledge:  # at once, unless taken up less than KNOWLEDGE_EVERY ago:
            self._knowledge_due = self._knowledge_taken + KNOWLEDGE_EVERY  # then together
        _, count = self._knowledge.pop(key, (k, 0))
        self._knowledge[key] = (k, count + 1)  # the last word counts

    def _take_knowledge(self) -> None:
        """What agents said they know within the last KNOWLEDGE_EVERY: one record per item
        that changed (its last word, and how many updates it sums), so a flood of updates
        is a few records a second; a change of what any cost depends on asks for a replan."""
        pending, self._knowledge = self._knowledge, {}
        self._knowledge_taken = time.monotonic()
        for (agent, item), (k, count) in pending.items():
            old = self._kb.values.get((agent, item))
            changed = k.known != (("knows", agent, item) in self._kb.state)
            data = {"agent": agent, "item": item, "known": k.known, "value": k.value,
                    "source": short(k.source, 120), **({"updates": count} if count > 1 else {})}
            if changed or (k.value is not None and k.value != old):
                self._record(J.KNOWLEDGE, data, sync=False)
            else:  # nothing new: a repeat, journaled within the budget for such
                self._noise.ignored(J.KNOWLEDGE, data)
            self._emit("knowledge", agent=agent, item=item, known=k.known, changed=changed,
                       updates=count)
            if changed and item in self._costed.get(agent, ()):
                verb = "learned" if k.known else "lost"
                self._want("knowledge", f"{agent} {verb} {item} ({data['source']})", True)

    def _on_order(self, o: Order) -> None:
        """An order on the `order` key: an `order_add` control by its older name."""
        problem = order_problem(self._kb, o)
        if problem is None and self._run.controls.cancelled:
            problem = "the run is being cancelled"
        if problem is not None:
            self._noise.refuse(problem, security=False, msg_type=o.type, event="order_rejected")
            self._answer(ControlCommand.ORDER_ADD, None, False, problem, "", o.stamp)
            return
        self._add_order(o.goal, "", o.stamp)

    def _add_order(self, goal: list[dict[str, Any]], by: str, stamp: float) -> None:
        units = [Unit(g["kind"], g["at"]) for g in goal for _ in range(g["count"])]
        order_id = self._run.controls.next_order_id()
        self._record(J.GOAL, {"units": [[u.kind, u.at] for u in units], "order": order_id,
                              "goal": goal, "by": short(by, 60)})
        cleared = self._health.clear_failing()
        if cleared:
            self._say(f"the order gives {', '.join(cleared)} another chance")
        what = ", ".join(f"{g['count']} {g['kind']} at {g['at']}" for g in goal if g["count"])
        self._answer(ControlCommand.ORDER_ADD, order_id, True, "", by, stamp,
                     f"order {order_id}: {what}")
        self._want("order", f"order {order_id}, {len(units)} more: {what}")

    def _answer(self, command: str, target: str | None, applied: bool, reason: str, by: str,
                stamp: float, detail: str = "") -> None:
        """The `control` event that answers a control (`stamp`: the control's own, so its
        sender can tell its answer from others')."""
        answer = {"command": str(command), "target": target, "applied": applied,
                  "reason": short(reason), "by": short(by, 60), "stamp": stamp,
                  "detail": short(detail)}
        self._answers.append(answer)
        self._emit("control", **answer)

    def _on_control(self, c: Control) -> None:
        """An operator's control: refused with a reason, or journaled, then applied."""
        problem = self._control_problem(c)
        who = short(c.by, 60) or "an operator"
        if problem is not None:
            self._say(f"refused {c.command}{' ' + c.target if c.target else ''} from {who}: "
                      f"{problem}", "warning")
            self._answer(c.command, c.target, False, problem, c.by, c.stamp)
            return
        if c.command == ControlCommand.ORDER_ADD:
            return self._add_order(c.goal, c.by, c.stamp)
        record = {"command": str(c.command), "target": c.target, "reason": short(c.reason),
                  "by": short(c.by, 60)}
        why = f" ({short(c.reason, 120)})" if c.reason else ""
        match c.command:
            case ControlCommand.PAUSE:
                self._record(J.CONTROL, record)
                detail = f"paused: nothing new is dispatched; {len(self._run.flights)} in flight finish"
                self._emit("paused", reason=record["reason"], by=record["by"],
                           in_flight=len(self._run.flights))
            case ControlCommand.RESUME:
                self._record(J.CONTROL, record)
                detail = "resumed"
                self._emit("resumed", reason=record["reason"], by=record["by"])
            case ControlCommand.CANCEL:
                self._record(J.CONTROL, record)
                self._cancel_background()
                detail = f"cancelling: the run ends once {len(self._run.flights)} in flight finish"
            case ControlCommand.ORDER_REMOVE:
                units, left = self._run.controls.removable(self._kb, self._projected(), c.target)
                self._record(J.CONTROL, {**record, "units": [[u.kind, u.at] for u in units]})
                detail = f"order {c.target}: {len(units)} unit(s) removed" + (
                    f"; {left}" if left else "")
                self._want("order_removed", detail + why)
            case ControlCommand.AGENT_OUT:
                self._record(J.CONTROL, record)
                busy = [f.action_id for f in self._run.flights.values() if c.target in f.step.agents]
                detail = f"{c.target} out of service" + (
                    f"; {', '.join(busy)} in flight finishes" if busy else "")
                self._emit("agent_out", agent=c.target, reason=record["reason"], by=record["by"])
                self._want("agent_out", f"{c.target} out of service{why}")
            case ControlCommand.AGENT_IN:
                self._record(J.CONTROL, record)
                self._lift_bans(self._bans_of(c.target), f"{c.target} back in service", c.by)
                detail = f"{c.target} back in service"
                self._emit("agent_in", agent=c.target, reason=record["reason"], by=record["by"])
                self._want("agent_in", f"{c.target} back in service{why}", self._no_plan is None)
            case ControlCommand.UNBAN:
                places = self._bans_of(c.target)
                self._record(J.CONTROL, record)
                self._lift_bans(places, "lifted by an operator", c.by)
                detail = f"{len(places)} ban(s) lifted: " + ", ".join(" ".join(p) for p in places)
        self._say(f"{who}: {detail}{why}", "warning" if c.command in (
            ControlCommand.CANCEL, ControlCommand.AGENT_OUT) else "info")
        self._answer(c.command, c.target, True, c.reason, c.by, c.stamp, detail)

    def _control_problem(self, c: Control) -> str | None:
        """Why a control cannot be honoured now, or None."""
        controls, agents = self._run.controls, self._kb.cell.agents
        if controls.cancelled and c.command != ControlCommand.AGENT_IN:
            return "the run is being cancelled" if c.command != ControlCommand.CANCEL else \
                "already cancelling"
        match c.command:
            case ControlCommand.PAUSE:
                return "already paused" if controls.paused else None
            case ControlCommand.RESUME:
                return None if controls.paused else "not paused"
            case ControlCommand.ORDER_ADD:
                return order_problem(self._kb, Order(cell=c.cell, goal=c.goal))
            case ControlCommand.ORDER_REMOVE:
                if c.target not in controls.orders:
                    known = ", ".join(controls.orders) or "none yet"
                    return f"unknown order {short(c.target, 60)!r} (orders: {known})"
                units, why = controls.removable(self._kb, self._projected(), c.target)
                return None if units else why
            case ControlCommand.UNBAN:
                if not self._bans_of(c.target):
                    banned = ", ".join(" ".join(p) for p in self._run.bans) or "none"
                    return f"nothing banned for {short(c.target, 60)!r} (bans: {banned})"
            case ControlCommand.AGENT_OUT | ControlCommand.AGENT_IN:
                if c.target not in agents:
                    return f"unknown agent {short(c.target, 60)!r} (agents: {', '.join(agents)})"
                out = c.target in controls.out_of_service
                if c.command == ControlCommand.AGENT_OUT and out:
                    return f"{c.target} is already out of service"
                if c.command == ControlCommand.AGENT_IN and not out:
                    return f"{c.target} is not out of service"
        return None

    def _bans_of(self, target: str | None) -> list[Place]:
        """The bans an unban names: an agent's, or one "agent:action:place"."""
        wanted = tuple((target or "").split(":"))
        return [p for p in self._run.bans if p == wanted or p[0] == target]

    def _check_time(self, now: float) -> None:
        unreachable = set(self._health.unreachable())
        for flight in list(self._run.flights.values()):
            if now <= flight.deadline or set(flight.step.agents) & unreachable:
                continue  # an unreachable agent's actions wait for it, through its grace
            if not flight.asked:  # its final status may have been lost: ask before giving up
                flight.asked, flight.deadline = True, now + self._hb_timeout
                self._query(flight, [a for a in flight.step.agents
                                     if flight.states.get(a) != ActionState.SUCCEEDED])
                continue
            self._time_out(flight)
        for agent, change, silent in self._health.check(now):
            mine = [f for f in self._run.flights.values() if agent in f.step.agents]
            if change == Change.UNREACHABLE:
                self._say(f"{agent} unreachable: no heartbeat for {silent:.1f} s; its "
                          f"{len(mine)} action(s) stay in flight for up to "
                          f"{self._health.grace:g} s", "warning")
                self._emit("unreachable", agent=agent, silent_s=round(silent, 1))
                continue
            self._say(f"{agent} lost: no heartbeat for {silent:.1f} s", "warning")
            self._emit("lost", agent=agent, silent_s=round(silent, 1))
            for flight in mine:
                self._finish(flight, ActionState.FAILED, f"{agent} lost")
            self._want("agent_lost", f"no heartbeat from {agent} for {silent:.1f} s")
        self._expire_bans()
        self._noise.tick(now)

    def _time_out(self, flight: Flight) -> None:
        for agent in flight.step.agents:
            if flight.states.get(agent) != ActionState.SUCCEEDED:
                self._health.stick(agent, flight.action_id)
        self._finish(flight, ActionState.FAILED, "timeout")  # now waiting for a late status
        self._ban(flight.step, flight.step.agents[-1], "timeout")
        self._want("timeout", f"{describe(flight.step)} timed out")

    # -- the loop ------------------------------------------------------------------

    def wait_for_agents(self, timeout: float) -> None:
        """Wait for the first heartbeat of every agent; those silent are lost from the start.
        Then wait (up to 2 s each) for the others to listen for commands, since
        subscriptions travel apart from heartbeats."""
        agents = self._kb.cell.agents
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not self._stop.is_set() and not all(
                self._health.heard(a) for a in agents):
            self._on_tick()
            self._drain(timeout=0.05)
        for agent in agents:
            if not self._health.heard(agent):
                self._health.mark_lost(agent)
                self._say(f"{agent} sent no heartbeat: treated as lost", "warning")
        for agent in sorted(set(agents) - self._kb.lost):
            until = time.monotonic() + 2.0
            while not self._stop.is_set():  # in slices: the ticks go on meanwhile
                self._on_tick()
                left = until - time.monotonic()
                if left <= 0 or self._bus.wait_for_subscriber(self._bus.keys.cmd(agent),
                                                              timeout=min(TICK_EVERY, left)):
                    break

    def _drain(self, timeout: float) -> None:
        """Handle what is queued: the first event waits up to `timeout`, then up to
        MAX_BATCH more for at most BATCH_SECONDS, stopping at once if the journal fails;
        then take up the batch's knowledge."""
        try:
            msg = self._events.get(timeout=timeout)
        except queue.Empty:
            msg = None
        if msg is not None:
            self._handle(msg)
            end = time.monotonic() + BATCH_SECONDS
            for _ in range(MAX_BATCH):
                if self._journal.fault is not None or time.monotonic() > end:
                    break
                try:
                    msg = self._events.get_nowait()
                except queue.Empty:
                    break
                self._handle(msg)
        if self._knowledge and self._journal.fault is None and \
                time.monotonic() >= self._knowledge_due:
            self._take_knowledge()

    def _idle(self) -> bool:
        return not self._run.flights and not self._run.pending and self._job is None \
            and not self._knowledge  # news not taken up yet may change the plan

    def _cycle(self) -> None:
        """One turn of the loop after dispatching: hear what came, watch the clock, take up
        what the planners found, and replan for what happened."""
        self._on_tick()
        self._drain(timeout=0.02)
        self._check_time(time.monotonic())
        self._poll_planning()
        self._replan_if_wanted()

    def run(self, deadline: float) -> str:
        """Dispatch and react until done; returns the reason it stopped. Time paused does
        not count against `deadline`."""
        try:
            return self._loop(deadline)
        finally:  # what agents said last is journaled, however the run ends
            if self._knowledge and self._journal.fault is None:
                self._take_knowledge()

    def _loop(self, deadline: float) -> str:
        while not self._stop.is_set():
            if self._journal.fault is not None:
                ended = self._hold_journal(deadline)
                if ended:
                    return ended
            self._dispatch_ready()
            if self._run.controls.cancelled and not self._run.flights:
                return "cancelled"
            if self._idle():
                if self._no_plan is not None:
                    missing = self._missing(time.monotonic())
                    if missing:  # they may come back: hold rather than end
                        self._holding(missing, deadline)
                    elif not self._keep_running:
                        return f"no plan: {self._no_plan}"
                elif not self._keep_running:
                    if self._kb.goal_reached():
                        return "goal reached"
                    if not self._wanted:
                        self._want("failure", "plan finished but the goal is not reached")
            if time.monotonic() > deadline + self._run.controls.paused_seconds():
                return "deadline reached"
            self._cycle()
        return "stopped"

    def stop(self) -> None:
        """End `run()` (and a held journal's wait) at its next step, and any background
        search at once; from any thread."""
        self._stop.set()
        for planning in (self._job, self._background):
            if planning is not None:
                planning.cancel()

    def _holding(self, missing: dict[str, str], deadline: float) -> None:
        """Say now and then who the cell waits for while there is no plan without them."""
        now = time.monotonic()
        if now - self._said_holding < HOLDING_EVERY:
            return
        self._said_holding = now
        who = "; ".join(f"{a} ({why})" for a, why in sorted(missing.items()))
        left = f"until the deadline in {deadline - now:.0f} s" if deadline < float("inf") \
            else "until it is stopped"
        self._say(f"holding: no plan without {who}; waiting for them {left}", "warning")
        self._emit("holding", missing=missing, reason=short(self._no_plan or ""))

    def _hold_journal(self, deadline: float) -> str | None:
        """The journal cannot be written: handle and dispatch nothing, retry with a bounded
        backoff, and go on where things stood once it can. Returns why the run ends, if it
        ends meanwhile."""
        err = self._journal.fault
        code = errno.errorcode.get(err.errno or 0, "error")
        self._held = f"{self._journal.path}: {code} ({err.strerror or err})"
        self._say(f"HOLD: cannot write the journal {self._held}; nothing new is dispatched "
                  "until it can be written (retrying)", "warning")
        self._emit("journal_held", journal=str(self._journal.path), error=self._held)
        began, wait = time.monotonic(), RETRY_FIRST
        while not self._journal.retry():
            if time.monotonic() + wait > deadline:
                return "deadline reached"
            # Still sound, only waiting: a watchdog restart would lose the records waiting
            # in memory, so the ticks go on.
            until = time.monotonic() + wait
            while time.monotonic() < until:
                self._on_tick()
                if self._stop.wait(min(TICK_EVERY, until - time.monotonic())):
                    return "stopped"
            wait = min(wait * 2, RETRY_LONGEST)
        held = time.monotonic() - began
        for flight in self._run.flights.values():
            flight.deadline += held  # nothing was watched meanwhile
        self._held = None
        self._say(f"journal {self._journal.path} writable again after {held:.1f} s: going on")
        self._emit("journal_ok", journal=str(self._journal.path), held_s=round(held, 1))
        self._send_outbox()
        return None

    # -- after a restart -----------------------------------------------------------

    def resume(self) -> None:
        """Take up a run replayed from its journal (the state given at construction): its
        refusal counts and the workers' evidence it holds; the actions it shows in flight
        are to be asked about (`query_in_flight`)."""
        self._noise.restore(self._run.refused, self._run.security)
        self._finishes.restore(self._run.evidence)

    def reconcile(self, timeout: float) -> None:
        """After a restart, before anything is dispatched: ask every agent what it has
        recorded of this run, and take up what the journal does not hold (a tail the disk
        lost, fsync'd dispatches included): a success is applied, a failure recorded, a
        step still running goes back into flight, and plan versions go on past any an agent
        has seen, so no action id is given twice. Each is journaled as its dispatch and its
        end, in the order the agents finished them."""
        self._recovering, self._answered = {}, set()
        asked = set(self._kb.cell.agents) - self._kb.lost
        for agent in sorted(asked):
            self._bus.publish(self._bus.keys.cmd(agent), Query(
                cell=self._bus.cell, agent=agent, run=self._run_id))
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not self._stop.is_set() and \
                not asked <= self._answered:
            self._on_tick()
            self._drain(timeout=0.05)
        if asked - self._answered:
            self._say(f"no full account of this run from {', '.join(sorted(asked - self._answered))}"
                      f" within {timeout:g} s: going on with what the journal and the others "
                      "say", "warning")
        found, self._recovering = self._recovering, None
        if found:
            self._take_up(found)

    def _on_execution(self, st: Status) -> None:
        """An agent's record of an action of this run, answering `reconcile`'s question;
        only one the journal does not know is of use."""
        aid = st.action_id or ""
        if self._recovering is not None and not aid and st.execution.get("run") == self._run_id:
            self._answered.add(st.agent)  # its account is complete
            return
        try:
            ours = parse_action_id(aid)[0] == self._run_id
        except ValueError:
            ours = False
        known = aid in self._run.dispatched and aid not in self._run.flights
        if self._recovering is None or known or not ours:
            return self._noise.ignored(J.STATUS, {"action_id": aid, "agent": st.agent,
                                                  "state": st.state, "ignored": True,
                                                  "recovered": False})
        if st.agent not in (st.execution or {}).get("agents", []):
            return self._impostor(st, f"{st.agent} answers for {aid} it took no part in")
        self._recovering.setdefault(aid, {})[st.agent] = st

    def _take_up(self, found: dict[str, dict[str, Status]]) -> None:
        def finished(statuses: dict[str, Status]) -> float:
            stamps = [s.execution.get("finished") for s in statuses.values() if s.execution]
            return max((t for t in stamps if isinstance(t, int | float)), default=float("inf"))

        ids = sorted(found, key=lambda a: finished(found[a]))
        versions = [parse_action_id(a)[1] for a in ids]
        if max(versions) > self._run.version:  # ids of those versions are spoken for
            self._record(J.PLAN, {"plan_version": max(versions), "trigger": "reconciled",
                                  "detail": f"{len(ids)} action(s) the journal had lost, as "
                                  "the agents recorded them", "cost": 0.0, "steps": []})
        for aid in ids:
            self._take_up_one(aid, found[aid])

    def _take_up_one(self, aid: str, statuses: dict[str, Status]) -> None:
        lead = next(iter(statuses.values()))
        e = lead.execution or {}
        _, version, index = parse_action_id(aid)
        step = PlanStep(index, str(e.get("action")), tuple(e.get("args", [])),
                        tuple(e.get("agents", [])), 0.0)  # the agents record no cost
        states = {a: statuses[a].state if a in statuses else None for a in step.agents}
        flight = self._run.flights.get(aid)  # in flight when the journal ends: it knows it
        if flight is not None:
            step = flight.step
        succeeded = all(s == ActionState.SUCCEEDED for s in states.values())
        problem = None
        if succeeded and self._kb.unmet(step):
            problem = "it does not fit the journal's state"
        for st in statuses.values():
            if problem is None and succeeded and self._finishes.is_worker(st.agent):
                problem = self._finishes.recovered(st)
        if problem is not None:
            self._say(f"{aid} ({describe(step)}): its agents say it succeeded, but {problem}: "
                      "not taken up", "warning")
            return self._noise.refuse(f"recovered {aid}: {problem}", security=False,
                                      msg_type="status", action_id=aid)
        if flight is None:
            self._record(J.DISPATCH, {"action_id": aid, "plan_version": version, "index": index,
                                      "action": step.action, "args": list(step.args),
                                      "agents": list(step.agents), "cost": 0.0,
                                      "timeout": self._timeout(step), "recovered": True})
            flight = self._run.flights[aid]
        for st in statuses.values():  # what each said, as a live status would be journaled
            self._record(J.STATUS, {
                "action_id": aid, "agent": st.agent, "state": st.state,
                "reason": st.reason and short(st.reason), "plan_version": flight.plan_version,
                "ignored": False, "learned": st.learned, "progress": None, "recovered": True,
                **({"evidence": st.evidence} if self._finishes.is_worker(st.agent) and
                   st.evidence else {}),
                **({"interrupted": True} if st.interrupted else {})}, sync=False)
        if succeeded:
            self._finish(flight, ActionState.SUCCEEDED, "recovered from its agents' records")
        elif any(s == ActionState.FAILED for s in states.values()):
            self._finish(flight, ActionState.FAILED, "recovered from its agents' records: "
                         + "; ".join(s.reason or "failed" for s in statuses.values()))
        else:
            self._say(f"{aid} ({describe(step)}): still running, as its agents say: in flight")

    def query_in_flight(self, timeout: float) -> None:
        """After a restart: ask each agent about the actions the journal shows in flight
        (and those that timed out, whose success may have come meanwhile)."""
        for flight in self._run.flights.values():
            flight.requery = "after restart"
            flight.states = dict.fromkeys(flight.step.agents)  # what they say now counts
            self._query(flight, flight.step.agents)
        for flight in self._run.timed_out.values():
            self._query(flight, [a for a in flight.step.agents
                                 if flight.states.get(a) != ActionState.SUCCEEDED])
        deadline = time.monotonic() + timeout
        while self._run.flights and time.monotonic() < deadline and not self._stop.is_set() and any(
                s is None for f in self._run.flights.values() for s in f.states.values()):
            self._on_tick()
            self._drain(timeout=0.05)
        for flight in list(self._run.flights.values()):
            if None in flight.states.values():
                self._finish(flight, ActionState.FAILED, "not known to its agent after restart")

    # -- reporting -----------------------------------------------------------------

    def end(self, reason: str) -> None:
        """The run is over: journal its end (a later `--resume auto` starts afresh) and tell
        monitors (`shopfloor watch` ends on this event)."""
        self._noise.close()
        self._record(J.END, {"run_id": self._run_id, "reason": short(reason),
                             "goal_reached": self._kb.goal_reached()})
        self.announce_end(reason)

    def announce_end(self, reason: str) -> None:
        """Tell monitors the run is over."""
        self._emit("finished", reason=reason, goal_reached=self._kb.goal_reached())

    def _emit(self, kind: str, **data: Any) -> None:
        self._bus.publish(self._bus.keys.events(), Event(cell=self._bus.cell, kind=kind,
                                                         plan_version=self._run.version, data=data))

    def snapshot(self) -> dict[str, Any]:
        """The daemon's state as `shopfloor status` shows it."""
        for _ in range(3):
            try:
                return self._snapshot()
            except RuntimeError:  # changed by the dispatcher's thread meanwhile: read again
                continue
        return self._snapshot()

    def _snapshot(self) -> dict[str, Any]:
        done = [e for e in list(self._run.executed) if e.status == ActionState.SUCCEEDED]
        flights = list(self._run.flights.values())
        now = time.monotonic()
        return {"cell": self._kb.cell.name, "run_id": self._run_id, "daemon": self._identity,
                "plan_version": self._run.version,
                "done": len(done), "total": len(done) + len(flights) + len(self._run.pending),
                "cost_so_far": round(sum(e.step.cost for e in done), 6),
                "running": [{"action_id": f.action_id, "what": describe(f.step)}
                            for f in flights],
                "lost": sorted(self._kb.lost), "unreachable": sorted(self._health.unreachable()),
                "stuck": self._health.stuck(), "failing": self._health.failing(),
                "missing": self._missing(now), "no_plan": self._no_plan,
                "held": self._held, "rejected": self._noise.snapshot(),
                "goal": [[u.kind, u.at] for u in list(self._kb.goal)], "state": self._kb.atoms(),
                "agents": self._agents_snapshot(flights, now),
                "paused": self._run.controls.paused, "cancelling": self._run.controls.cancelled,
                "planning": self._planning_snapshot(now),
                "planning_seconds": round(self._planning_seconds, 4),
                "plan_versions": [dict(v) for v in list(self._run.versions)],
                "orders": self._run.controls.order_states(self._kb),
                "bans": [b.to_json() for b in list(self._run.bans.values())],
                "retry": self._kb.cell.retry.default.describe(),
                "controls": list(self._answers)}

    def _agents_snapshot(self, flights: list[Flight], now: float) -> dict[str, Any]:
        """Each agent: state (idle, busy, lost, unreachable, held_out, out_of_service), its
        action in flight, what it is, how far along (as its lead reported), how old its
        last heartbeat is, and whether it is out of service."""
        lost, unreachable = self._kb.lost, set(self._health.unreachable())
        held, out = self._health.held_out(), self._run.controls.out_of_service
        doing = {a: f for f in flights for a in f.step.agents}
        agents = {}
        for name in self._kb.cell.agents:
            flight = doing.get(name)
            state = "lost" if name in lost else "unreachable" if name in unreachable else \
                "busy" if flight else "out_of_service" if name in out else \
                "held_out" if name in held else "idle"
            age = self._health.heartbeat_age(name, now)
            agents[name] = {"state": state, "action": flight and flight.action_id,
                            "step": flight and describe(flight.step),
                            "progress": flight and flight.progress,
                            "heartbeat_age": None if age is None else round(age, 3),
                            "out_of_service": name in out,
                            "out_of_service_reason": out.get(name)}
        return agents

    def _planning_snapshot(self, now: float) -> dict[str, Any]:
        """What the planners are doing: a plan being made (nothing new leaves meanwhile),
        and a background search for the current version."""
        job, background = self._job, self._background
        return {"planning": job is not None, "trigger": self._job_for.get("trigger") if job
                else None,
                "background": None if background is None else {
                    "plan_version": background.plan_version,
                    "seconds": round(now - background.started, 1)}}

    def _missing(self, now: float) -> dict[str, str]:
        """Every agent the cell waits for, and why: the health's, and those out of service."""
        missing = self._health.missing(now)
        for agent, reason in self._run.controls.out_of_service.items():
            missing.setdefault(agent, "out of service" + (f": {reason}" if reason else ""))
        return missing

    def close(self) -> None:
        """End any background search, stop answering state queries, journal the count of
        what was left out, and close the journal."""
        if self._job is not None:
            self._job.cancel()
        if self._background is not None:
            self._background.cancel(wait=2.0)
            self._background = None
        self._bus.undeclare(self._state_queryable)
        self._noise.close()
        self._journal.close()
