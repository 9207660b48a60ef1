"""The dispatcher: runs a plan as events on the bus and replans when the world departs from it.

One thread owns all execution state and consumes one event queue (statuses, heartbeats,
knowledge, orders, and the messages the bus refused), so there is no locking beyond the
queue. A step is dispatched as soon as the steps it waits for in the schedule have succeeded
and its agents are ready, so agents work in parallel. Each step is tracked by its action id,
`<run id>-v<plan version>s<step index>`, unique across runs; a status for an action that is
not in flight (a duplicate, a late one, one of an abandoned plan or another run) is journaled
and otherwise ignored, so no effect is ever applied twice.

Events that arrive together are handled together: the queue is drained (bounded in count and
time), every event is checked against the cell and applied, and the plan is redone once for
all of them. A message that fails a check, or whose handling raises, is journaled as refused
and the loop goes on.

The journal is written ahead: a command leaves only once its dispatch record is on disk.
Statuses and results are synced with the next dispatch (group commit); after a crash the
agents are asked about whatever was in flight, so nothing needs them on disk sooner. While
the journal cannot be written (a full disk) nothing is handled or dispatched; the dispatcher
retries with a bounded backoff and goes on where it stood.
"""

from __future__ import annotations

import errno
import logging
import queue
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from runtime.bus.interface import Bus
from runtime.bus.messages import (
    ActionState,
    Command,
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
)
from runtime.cell.actions import BY_NAME, NO_INFO, bindings, ground
from runtime.exec import journal as J
from runtime.exec.health import Change, Health
from runtime.exec.knowledge import KnowledgeBase
from runtime.exec.replan import ReplanOutcome, replan
from runtime.exec.screening import Noise, order_problem, short
from runtime.planning.plan import PlanStep, describe
from runtime.planning.schedule import precedence
from runtime.planning.task import State, Unit, with_supply

log = logging.getLogger(__name__)

MAX_BATCH = 10_000  # events handled before the plan is redone, at most
BATCH_SECONDS = 0.25  # and for at most this long
MAX_TIMED_OUT = 100  # timed-out actions remembered, for their late statuses
RETRY_FIRST, RETRY_LONGEST = 0.25, 5.0  # waits between attempts to write a held journal, s
HOLDING_EVERY = 10.0  # s between the lines that say who the daemon is waiting for


def new_run_id() -> str:
    """A fresh run's id: `r` and 10 hex digits."""
    return "r" + secrets.token_hex(5)


def action_id(run_id: str, version: int, index: int) -> str:
    """The id of step `index` of plan `version` of a run (agents key their records by it)."""
    return f"{run_id}-v{version}s{index}"


@dataclass
class Flight:
    """A step in execution: one command per participant."""

    action_id: str
    step: PlanStep
    plan_version: int
    timeout: float
    deadline: float
    states: dict[str, ActionState | None]  # agent -> last state, None until it reports
    learned: list[dict[str, Any]] = field(default_factory=list)
    asked: bool = False  # its agents were asked about it once its deadline passed
    requery: str = ""  # when its agents were last asked about it ("after restart", ...)

    @classmethod
    def sent(cls, action_id: str, step: PlanStep, plan_version: int, timeout: float) -> Flight:
        """A step whose commands are leaving now (or, after a restart, left earlier)."""
        return cls(action_id, step, plan_version, timeout, time.monotonic() + timeout,
                   dict.fromkeys(step.agents))


@dataclass
class Executed:
    """A step that ended, as the run report lists it."""

    action_id: str
    step: PlanStep
    plan_version: int
    status: ActionState  # succeeded or failed
    reason: str | None = None

    def to_json(self) -> dict[str, Any]:
        return {"action_id": self.action_id, "action": self.step.action,
                "agents": list(self.step.agents), "args": list(self.step.args),
                "status": self.status, "plan_version": self.plan_version, "cost": self.step.cost,
                "reason": self.reason}


@dataclass
class History:
    """What a dispatcher did before a restart, rebuilt from its journal
    (`runtime.exec.recovery`): the run id, the last plan version, the replans, the steps that
    ended, those still in flight, those that timed out (a late status may still come), which
    agents each action was sent to, and how many messages were refused."""

    run_id: str | None = None
    version: int = 0
    replans: list[dict[str, Any]] = field(default_factory=list)
    executed: list[Executed] = field(default_factory=list)
    in_flight: list[Flight] = field(default_factory=list)
    timed_out: list[Flight] = field(default_factory=list)
    dispatched: dict[str, tuple[str, ...]] = field(default_factory=dict)
    refused: int = 0
    security: int = 0
    ended: bool = False


def cost_place(step: PlanStep) -> tuple[str, str, str]:
    """The (agent, action, place) cost entry a step used: what to ban if it fails. A guided
    or mounting step is the acting agent's PLACE there."""
    b = bindings(step.action, step.args)
    kind = BY_NAME[step.action].kind
    if kind == "move":
        return (b["?a"], "move", b["?w"])
    return (b["?a"], "pick" if kind == "pick" else "place", b["?l"])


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
    left while no agent is missing (unless `keep_running`), at `deadline`, or on `stop()`.

    One thread drives it; only `snapshot` (state queries) and `stop` are called from others.
    """

    def __init__(self, kb: KnowledgeBase, bus: Bus, journal: J.Journal, *, run_id: str,
                 planner: str = "fd-opt", time_limit: float = 60.0, time_scale: float = 1.0,
                 keep_running: bool = False, say: Callable[[str], None] | None = None,
                 identity: dict[str, Any] | None = None) -> None:
        self._kb, self._bus, self._journal = kb, bus, journal
        self._run_id, self._identity = run_id, identity or {}
        self._planner, self._time_limit, self._time_scale = planner, time_limit, time_scale
        self._keep_running = keep_running
        self._say = say or (lambda _m: None)
        self._hb_timeout = kb.cell.execution.heartbeat_timeout
        self._items = kb.items()
        self._version = 0
        self._steps: dict[int, PlanStep] = {}
        self._after: dict[int, set[int]] = {}
        self._waits: dict[int, set[str]] = {}  # new step -> in-flight action ids it waits for
        self._pending: list[int] = []
        self._done_steps: set[int] = set()
        self._flights: dict[str, Flight] = {}
        self._timed_out: dict[str, Flight] = {}  # oldest first, at most MAX_TIMED_OUT
        self._dispatched: dict[str, tuple[str, ...]] = {}  # this run's action ids -> agents
        self._outbox: list[tuple[PlanStep, list[tuple[str, Command]]]] = []  # not sent yet
        self._wanted: list[tuple[str, str, bool]] = []  # replan triggers not acted on yet
        self._executed: list[Executed] = []
        self._replans: list[dict[str, Any]] = []
        self._no_plan: str | None = None
        self._held: str | None = None  # why the journal cannot be written, while it cannot
        self._said_holding = 0.0
        self._planning_seconds = 0.0  # time spent planning, for the report's timing
        self._stop = threading.Event()
        self._health = Health(kb.cell, kb.lost)
        self._noise = Noise(journal, self._emit, self._say)
        self._events: queue.Queue[Message | Rejected] = bus.queue_subscribe(
            [bus.keys.all_status(), bus.keys.all_heartbeats(), bus.keys.all_knowledge(),
             bus.keys.order()])
        self._state_queryable = bus.declare_state_queryable(self.snapshot)

    # -- what the daemon reads -----------------------------------------------------

    @property
    def kb(self) -> KnowledgeBase:
        """What the dispatcher believes; its effects and knowledge are applied here."""
        return self._kb

    @property
    def version(self) -> int:
        """The current plan version (0 before the first plan)."""
        return self._version

    @property
    def plan(self) -> list[PlanStep]:
        """The steps of the current plan, dispatched or not."""
        return list(self._steps.values())

    @property
    def replans(self) -> list[dict[str, Any]]:
        """Every plan adopted after the first: {plan_version, trigger, detail}."""
        return list(self._replans)

    @property
    def executed(self) -> list[Executed]:
        """The steps that ended, in the order they ended."""
        return list(self._executed)

    @property
    def in_flight(self) -> list[str]:
        """The action ids dispatched and not yet ended."""
        return list(self._flights)

    @property
    def planning_seconds(self) -> float:
        """Time spent planning so far."""
        return self._planning_seconds

    @property
    def no_plan(self) -> str | None:
        """Why there is no plan, while there is none."""
        return self._no_plan

    # -- planning ------------------------------------------------------------------

    def first_plan(self) -> None:
        """Plan a new run. Unlike `replan`, nothing is journaled as a replan: there is no
        plan to replace."""
        self._wanted = []
        first = replan(self._kb, self._kb.state, None, planner=self._planner,
                       time_limit=self._time_limit, unavailable=self._health.held_out())
        self._planning_seconds += first.seconds
        if first.plan is None:
            self._no_plan = first.reason
            self._say(f"NO PLAN: {first.reason}")
        else:
            self._adopt(first.plan.steps, "start", "", first.plan.total_cost)

    def replan(self, trigger: str, detail: str, *, keep_if_no_worse: bool = False,
               events: int = 1) -> None:
        """Plan the rest from the state the actions in flight will leave, and adopt the new
        plan, or keep the current one when `keep_if_no_worse` and it is no dearer. `events`
        counts the triggers it answers (they arrived together)."""
        self._wanted = []  # this plan accounts for every event so far
        remaining = [self._steps[i] for i in self._pending]
        decision = replan(self._kb, self._projected(), remaining, planner=self._planner,
                          time_limit=self._time_limit, unavailable=self._health.held_out(),
                          keep_if_no_worse=keep_if_no_worse)
        self._planning_seconds += decision.seconds
        detail = short(detail)
        self._journal.append(J.REPLAN, {"trigger": trigger, "detail": detail, "events": events,
                                        "outcome": decision.outcome, "reason": decision.reason,
                                        "seconds": round(decision.seconds, 4)})
        self._emit("replan", trigger=trigger, detail=detail, events=events,
                   outcome=decision.outcome, reason=decision.reason,
                   seconds=round(decision.seconds, 4))
        if decision.outcome == ReplanOutcome.KEPT:
            self._say(f"replan ({trigger}: {detail}): kept plan v{self._version}, "
                      f"{decision.reason}")
            return
        if decision.outcome == ReplanOutcome.NO_PLAN:
            self._no_plan = decision.reason
            self._pending, self._steps, self._after = [], {}, {}
            self._say(f"replan ({trigger}: {detail}): NO PLAN: {decision.reason}; holding")
            return
        self._no_plan = None
        self._adopt(decision.plan.steps, trigger, detail, decision.plan.total_cost)

    def _want(self, trigger: str, detail: str, keep_if_no_worse: bool = False) -> None:
        """Ask for a replan once the events that arrived together are all applied."""
        self._wanted.append((trigger, detail, keep_if_no_worse))

    def _replan_if_wanted(self) -> None:
        if not self._wanted:
            return
        wanted = self._wanted
        trigger, detail, _ = wanted[0]
        if len(wanted) > 1:
            others = sorted({t for t, _, _ in wanted[1:]})
            detail = f"{detail} (and {len(wanted) - 1} more: {', '.join(others)})"
        self.replan(trigger, detail, keep_if_no_worse=all(keep for *_, keep in wanted),
                    events=len(wanted))

    def _projected(self) -> State:
        """The state once every action in flight has succeeded."""
        state = self._kb.state
        for f in self._flights.values():
            state = ground(f.step.action, f.step.args).apply(state)
        return state

    def _adopt(self, steps: list[PlanStep], trigger: str, detail: str, cost: float) -> None:
        self._version += 1
        self._steps = {s.index: s for s in steps}
        self._after = {i: set(p) for i, p in precedence(steps).items()}
        # New steps wait for the in-flight steps they interfere with (same agent or atoms).
        flying = list(self._flights.values())
        self._waits = {}
        if flying:
            carried = [PlanStep(-k - 1, f.step.action, f.step.args, f.step.agents, f.step.cost)
                       for k, f in enumerate(flying)]
            order = precedence(carried + steps)
            for s in steps:
                self._waits[s.index] = {flying[-i - 1].action_id for i in order[s.index] if i < 0}
                self._after[s.index] = {i for i in order[s.index] if i > 0}
        self._pending = [s.index for s in steps]
        self._done_steps = set()
        if trigger != "start":
            self._replans.append({"plan_version": self._version, "trigger": trigger,
                                  "detail": detail})
        doc = [{"index": s.index, "action": s.action, "agents": list(s.agents),
                "args": list(s.args), "cost": s.cost, "after": sorted(self._after[s.index])}
               for s in steps]
        self._journal.append(J.PLAN, {"plan_version": self._version, "trigger": trigger,
                                      "detail": detail, "cost": cost, "steps": doc})
        self._bus.publish(self._bus.keys.plan(), PlanUpdate(
            cell=self._bus.cell, plan_version=self._version, steps=doc, cost=cost))
        self._say(f"plan v{self._version} ({trigger}{': ' + detail if detail else ''}): "
                  f"{len(steps)} steps, cost {cost:.3f}")

    # -- dispatch ------------------------------------------------------------------

    def _busy(self) -> set[str]:
        return {a for f in self._flights.values() for a in f.step.agents}

    def _dispatch_ready(self) -> None:
        """Send every step that may start now. Their dispatch records are made durable
        together, before any command leaves (write-ahead)."""
        if self._journal.fault is not None or self._outbox:
            return
        now = time.monotonic()
        busy = self._busy()
        ready = []
        for index in self._pending:
            step = self._steps[index]
            if not self._after[index] <= self._done_steps or self._waits.get(index, set()) & set(
                    self._flights):
                continue
            if set(step.agents) & busy or not all(self._health.ready(a, now)
                                                  for a in step.agents):
                continue
            ready.append(step)
            busy |= set(step.agents)
        if not ready:
            return
        self._outbox = [(step, self._prepare(step)) for step in ready]
        for step in ready:
            self._pending.remove(step.index)
        self._send_outbox()

    def _send_outbox(self) -> None:
        """Publish the prepared commands once their dispatch records are durable; while the
        journal cannot be written they wait."""
        if not self._outbox or not self._journal.sync():
            return
        now = time.monotonic()
        for step, batch in self._outbox:
            flight = self._flights.get(batch[0][1].action_id)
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
        aid = action_id(self._run_id, self._version, step.index)
        cell = self._kb.cell
        # The one place durations are scaled: an adapter runs a command's duration as given.
        duration = cell.duration(step.action) * self._time_scale
        timeout = duration * cell.execution.timeout_factor + self._hb_timeout
        details = command_details(self._kb, step)
        roles = {step.agents[0]: Role.PARTNER, step.agents[1]: Role.LEAD} if \
            step.action == "cooperate" else {step.agents[0]: Role.LEAD}
        self._flights[aid] = Flight.sent(aid, step, self._version, timeout)
        self._dispatched[aid] = step.agents
        self._journal.append(J.DISPATCH, {"action_id": aid, "plan_version": self._version,
                                          "index": step.index, "action": step.action,
                                          "args": list(step.args), "agents": list(step.agents),
                                          "cost": step.cost, "timeout": timeout}, sync=False)
        return [(self._bus.keys.cmd(agent), Command(
            cell=self._bus.cell, action_id=aid, plan_version=self._version, agent=agent,
            action=step.action, args=list(step.args), agents=list(step.agents), role=role,
            duration=duration, timeout=timeout, details=details)) for agent, role in roles.items()]

    def _query(self, flight: Flight, agents: list[str] | tuple[str, ...]) -> None:
        for agent in agents:
            self._bus.publish(self._bus.keys.cmd(agent), Query(
                cell=self._bus.cell, action_id=flight.action_id,
                plan_version=flight.plan_version, agent=agent))

    def _requery(self, agent: str, why: str) -> None:
        """Ask an agent about its actions in flight (and one it timed out on): statuses may
        have been lost while it could not be heard."""
        for flight in self._flights.values():
            if agent in flight.step.agents:
                flight.requery = why
                self._query(flight, [agent])
        stuck = self._health.stuck().get(agent)
        if stuck in self._timed_out:
            self._query(self._timed_out[stuck], [agent])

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
                case _:
                    self._noise.refuse(f"a {msg.type} message where the daemon listens for "
                                       "statuses, heartbeats, knowledge and orders",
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
        owners = self._dispatched.get(aid)
        if owners is not None and st.agent not in owners:
            return self._impostor(st, f"status for {aid} from {st.agent}, but it was "
                                      f"dispatched to {', '.join(owners)}")
        record = {"action_id": st.action_id, "agent": st.agent, "state": st.state,
                  "reason": st.reason and short(st.reason), "plan_version": st.plan_version}
        flight = self._flights.get(aid)
        if flight is None:
            late = self._timed_out.get(aid)
            if late is not None and st.plan_version == late.plan_version:
                self._journal.append(J.STATUS, {**record, "ignored": False, "late": True},
                                     sync=False)
                return self._on_late(late, st)
        if flight is None or st.plan_version != flight.plan_version:
            return self._noise.ignored(J.STATUS, {**record, "ignored": True})
        self._journal.append(J.STATUS, {**record, "ignored": False}, sync=False)
        flight.states[st.agent] = st.state
        flight.learned += st.learned
        if st.state == ActionState.FAILED:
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
        self._kb.banned.add(cost_place(flight.step))
        self._backoff(agent, reason)
        self._want("failure", f"{describe(flight.step)} failed: {reason}")

    def _backoff(self, agent: str, reason: str) -> None:
        if self._health.failed(agent, reason, time.monotonic()) is None:
            cause = self._health.failing()[agent]
            self._say(f"{agent} keeps failing: {short(cause, 120)}; held out until it succeeds, "
                      "restarts or an order comes")
            self._emit("failing", agent=agent, cause=short(cause))

    def _on_late(self, flight: Flight, st: Status) -> None:
        """A status for an action that timed out: its agent is free once it is final, and a
        success is applied (the work was done) when the state still allows it."""
        aid = flight.action_id
        flight.states[st.agent] = st.state
        flight.learned += st.learned
        if not st.final:
            self._health.stick(st.agent, aid)  # still at it (as its agent says after a restart)
            return
        self._health.unstick(st.agent, aid)
        if st.state == ActionState.FAILED:
            del self._timed_out[aid]
            self._backoff(st.agent, st.reason or "failed")
            self._say(f"{st.agent} answered {aid} after its timeout: failed")
            self._want("late_status", f"{st.agent} failed {aid} after its timeout")
            return
        if not all(s == ActionState.SUCCEEDED for s in flight.states.values()):
            return
        del self._timed_out[aid]
        for agent in flight.step.agents:
            self._health.unstick(agent, aid)
            self._health.succeeded(agent)
        step = flight.step
        problem = self._late_conflict(step)
        self._journal.append(J.LATE, {"action_id": aid, "applied": problem is None,
                                      "reason": problem, "plan_version": flight.plan_version,
                                      "action": step.action, "args": list(step.args),
                                      "agents": list(step.agents), "cost": step.cost,
                                      "learned": flight.learned}, sync=False)
        self._emit("late", action_id=aid, what=describe(step), applied=problem is None,
                   reason=problem)
        if problem is not None:
            self._say(f"<- {aid} succeeded after its timeout, NOT applied: {problem}")
            self._want("late_status", f"{describe(step)} succeeded after its timeout")
            return
        self._kb.apply(step)
        self._learn(flight)
        self._executed.append(Executed(aid, step, flight.plan_version, ActionState.SUCCEEDED,
                                       "late: after its timeout"))
        self._say(f"<- {aid} succeeded after its timeout: applied")
        self._want("late_success", f"{describe(step)} succeeded after its timeout")

    def _late_conflict(self, step: PlanStep) -> str | None:
        """Why a late success cannot be applied now, or None: its preconditions must still
        hold, and applying it must not take anything from an action in flight."""
        unmet = self._kb.unmet(step)
        if unmet:
            return "its preconditions no longer hold: " + ", ".join(" ".join(a) for a in unmet)
        after = ground(step.action, step.args).apply(self._kb.state)
        for f in self._flights.values():
            if self._kb.unmet(f.step, after):
                return f"it conflicts with {f.action_id} ({describe(f.step)}), in flight"
        return None

    def _learn(self, flight: Flight) -> None:
        for entry in flight.learned:
            self._kb.values[(flight.step.agents[-1], entry["item"])] = entry.get("value")

    def _finish(self, flight: Flight, result: ActionState, reason: str | None = None) -> None:
        del self._flights[flight.action_id]
        if result == ActionState.SUCCEEDED:
            self._kb.apply(flight.step)
            self._learn(flight)
            if flight.plan_version == self._version:
                self._done_steps.add(flight.step.index)
        reason = reason and short(reason)
        self._executed.append(Executed(flight.action_id, flight.step, flight.plan_version,
                                       result, reason))
        self._journal.append(J.DONE, {"action_id": flight.action_id, "result": result,
                                      "reason": reason, "plan_version": flight.plan_version,
                                      "action": flight.step.action,
                                      "args": list(flight.step.args),
                                      "agents": list(flight.step.agents),
                                      "cost": flight.step.cost, "learned": flight.learned},
                             sync=False)
        self._emit("done", action_id=flight.action_id, result=result, reason=reason,
                   what=describe(flight.step), agents=list(flight.step.agents),
                   action_version=flight.plan_version)
        self._say(f"<- {flight.action_id} {result}{': ' + reason if reason else ''}")

    def _on_heartbeat(self, hb: Heartbeat) -> None:
        agent = hb.agent
        if agent not in self._kb.cell.agents:
            return self._impostor(hb, f"heartbeat from {agent!r}, not an agent of the cell")
        now = time.monotonic()
        outage = self._health.outage(agent, now)
        change = self._health.beat(agent, hb.seq, now)
        if change == Change.BACK:
            self._say(f"{agent} is back")
            self._emit("back", agent=agent)
            self._want("agent_back", f"{agent} sends heartbeats again", self._no_plan is None)
        elif change == Change.REACHABLE:
            for flight in self._flights.values():
                if agent in flight.step.agents:
                    flight.deadline += outage  # the time it could not be heard is not its fault
            self._say(f"{agent} answers again after {outage:.1f} s: asking about its actions")
            self._emit("reachable", agent=agent, silent_s=round(outage, 1))
            self._requery(agent, "after it came back")
        elif change == Change.RESTARTED:
            self._say(f"{agent} restarted (heartbeat {hb.seq}): asking about its actions")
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
        old = self._kb.values.get((k.agent, k.item))
        changed = self._kb.learn(k.agent, k.item, k.known, k.value)
        data = {"agent": k.agent, "item": k.item, "known": k.known, "value": k.value,
                "source": short(k.source, 120)}
        if changed or (k.value is not None and k.value != old):
            self._journal.append(J.KNOWLEDGE, data, sync=False)
        else:  # nothing new: a repeat, journaled within the budget for such
            self._noise.ignored(J.KNOWLEDGE, data)
        self._emit("knowledge", agent=k.agent, item=k.item, known=k.known, changed=changed)
        if changed:
            verb = "learned" if k.known else "lost"
            self._want("knowledge", f"{k.agent} {verb} {k.item} ({data['source']})", True)

    def _on_order(self, o: Order) -> None:
        problem = order_problem(self._kb, o)
        if problem is not None:
            self._noise.refuse(problem, security=False, msg_type=o.type, event="order_rejected")
            return
        units = [Unit(g["kind"], g["at"]) for g in o.goal for _ in range(g["count"])]
        self._kb.add_goal(units)
        self._kb.state = with_supply(self._kb.cell, self._kb.state, units)
        self._journal.append(J.GOAL, {"units": [[u.kind, u.at] for u in units]})
        cleared = self._health.clear_failing()
        if cleared:
            self._say(f"the order gives {', '.join(cleared)} another chance")
        self._want("order", f"{len(units)} more: " + ", ".join(
            f"{g['count']} {g['kind']} at {g['at']}" for g in o.goal if g["count"]))

    def _check_time(self, now: float) -> None:
        unreachable = set(self._health.unreachable())
        for flight in list(self._flights.values()):
            if now <= flight.deadline or set(flight.step.agents) & unreachable:
                continue  # an unreachable agent's actions wait for it, through its grace
            if not flight.asked:  # its final status may have been lost: ask before giving up
                flight.asked, flight.deadline = True, now + self._hb_timeout
                self._query(flight, [a for a in flight.step.agents
                                     if flight.states.get(a) != ActionState.SUCCEEDED])
                continue
            self._time_out(flight)
        for agent, change, silent in self._health.check(now):
            mine = [f for f in self._flights.values() if agent in f.step.agents]
            if change == Change.UNREACHABLE:
                self._say(f"{agent} unreachable: no heartbeat for {silent:.1f} s; its "
                          f"{len(mine)} action(s) stay in flight for up to "
                          f"{self._health.grace:g} s")
                self._emit("unreachable", agent=agent, silent_s=round(silent, 1))
                continue
            self._say(f"{agent} lost: no heartbeat for {silent:.1f} s")
            self._emit("lost", agent=agent, silent_s=round(silent, 1))
            for flight in mine:
                self._finish(flight, ActionState.FAILED, f"{agent} lost")
            self._want("agent_lost", f"no heartbeat from {agent} for {silent:.1f} s")
        self._noise.tick(now)

    def _time_out(self, flight: Flight) -> None:
        for agent in flight.step.agents:
            if flight.states.get(agent) != ActionState.SUCCEEDED:
                self._health.stick(agent, flight.action_id)
        self._finish(flight, ActionState.FAILED, "timeout")
        self._timed_out[flight.action_id] = flight
        while len(self._timed_out) > MAX_TIMED_OUT:
            del self._timed_out[next(iter(self._timed_out))]
        self._kb.banned.add(cost_place(flight.step))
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
            self._drain(timeout=0.05)
        for agent in agents:
            if not self._health.heard(agent):
                self._health.mark_lost(agent)
                self._say(f"{agent} sent no heartbeat: treated as lost")
        for agent in set(agents) - self._kb.lost:
            self._bus.wait_for_subscriber(self._bus.keys.cmd(agent), timeout=2.0)

    def _drain(self, timeout: float) -> None:
        """Handle what is queued: the first event waits up to `timeout`, then up to
        MAX_BATCH more for at most BATCH_SECONDS, stopping at once if the journal fails."""
        try:
            msg = self._events.get(timeout=timeout)
        except queue.Empty:
            return
        self._handle(msg)
        end = time.monotonic() + BATCH_SECONDS
        for _ in range(MAX_BATCH):
            if self._journal.fault is not None or time.monotonic() > end:
                return
            try:
                msg = self._events.get_nowait()
            except queue.Empty:
                return
            self._handle(msg)

    def _idle(self) -> bool:
        return not self._flights and not self._pending

    def run(self, deadline: float) -> str:
        """Dispatch and react until done; returns the reason it stopped."""
        while not self._stop.is_set():
            if self._journal.fault is not None:
                ended = self._hold_journal(deadline)
                if ended:
                    return ended
            self._dispatch_ready()
            if self._idle():
                if self._no_plan is not None:
                    missing = self._health.missing(time.monotonic())
                    if missing:  # they may come back: hold rather than end
                        self._holding(missing, deadline)
                    elif not self._keep_running:
                        return f"no plan: {self._no_plan}"
                elif not self._keep_running:
                    if self._kb.goal_reached():
                        return "goal reached"
                    if not self._wanted:
                        self._want("failure", "plan finished but the goal is not reached")
            if time.monotonic() > deadline:
                return "deadline reached"
            self._drain(timeout=0.02)
            self._check_time(time.monotonic())
            self._replan_if_wanted()
        return "stopped"

    def stop(self) -> None:
        """End `run()` (and a held journal's wait) at its next step; from any thread."""
        self._stop.set()

    def _holding(self, missing: dict[str, str], deadline: float) -> None:
        """Say now and then who the cell waits for while there is no plan without them."""
        now = time.monotonic()
        if now - self._said_holding < HOLDING_EVERY:
            return
        self._said_holding = now
        who = "; ".join(f"{a} ({why})" for a, why in sorted(missing.items()))
        left = f"until the deadline in {deadline - now:.0f} s" if deadline < float("inf") \
            else "until it is stopped"
        self._say(f"holding: no plan without {who}; waiting for them {left}")
        self._emit("holding", missing=missing, reason=short(self._no_plan or ""))

    def _hold_journal(self, deadline: float) -> str | None:
        """The journal cannot be written: handle and dispatch nothing, retry with a bounded
        backoff, and go on where things stood once it can. Returns why the run ends, if it
        ends meanwhile."""
        err = self._journal.fault
        code = errno.errorcode.get(err.errno or 0, "error")
        self._held = f"{self._journal.path}: {code} ({err.strerror or err})"
        self._say(f"HOLD: cannot write the journal {self._held}; nothing new is dispatched "
                  "until it can be written (retrying)")
        self._emit("journal_held", journal=str(self._journal.path), error=self._held)
        began, wait = time.monotonic(), RETRY_FIRST
        while not self._journal.retry():
            if time.monotonic() + wait > deadline:
                return "deadline reached"
            if self._stop.wait(wait):
                return "stopped"
            wait = min(wait * 2, RETRY_LONGEST)
        held = time.monotonic() - began
        for flight in self._flights.values():
            flight.deadline += held  # nothing was watched meanwhile
        self._held = None
        self._say(f"journal {self._journal.path} writable again after {held:.1f} s: going on")
        self._emit("journal_ok", journal=str(self._journal.path), held_s=round(held, 1))
        self._send_outbox()
        return None

    # -- after a restart -----------------------------------------------------------

    def resume(self, history: History) -> None:
        """Take over what the journal says happened before a restart; the actions it shows
        in flight are in flight again, to be asked about (`query_in_flight`)."""
        self._version = max(self._version, history.version)
        self._replans += history.replans
        self._executed += history.executed
        self._flights.update((f.action_id, f) for f in history.in_flight)
        self._timed_out.update((f.action_id, f) for f in history.timed_out)
        self._dispatched.update(history.dispatched)
        self._noise.restore(history.refused, history.security)

    def query_in_flight(self, timeout: float) -> None:
        """After a restart: ask each agent about the actions the journal shows in flight
        (and those that timed out, whose success may have come meanwhile)."""
        for flight in self._flights.values():
            flight.requery = "after restart"
            self._query(flight, flight.step.agents)
        for flight in self._timed_out.values():
            self._query(flight, [a for a in flight.step.agents
                                 if flight.states.get(a) != ActionState.SUCCEEDED])
        deadline = time.monotonic() + timeout
        while self._flights and time.monotonic() < deadline and not self._stop.is_set() and any(
                s is None for f in self._flights.values() for s in f.states.values()):
            self._drain(timeout=0.05)
        for flight in list(self._flights.values()):
            if None in flight.states.values():
                self._finish(flight, ActionState.FAILED, "not known to its agent after restart")

    # -- reporting -----------------------------------------------------------------

    def end(self, reason: str) -> None:
        """The run is over: journal its end (a later `--resume auto` starts afresh) and tell
        monitors (`shopfloor watch` ends on this event)."""
        self._noise.close()
        self._journal.append(J.END, {"run_id": self._run_id, "reason": short(reason),
                                     "goal_reached": self._kb.goal_reached()})
        self.announce_end(reason)

    def announce_end(self, reason: str) -> None:
        """Tell monitors the run is over."""
        self._emit("finished", reason=reason, goal_reached=self._kb.goal_reached())

    def _emit(self, kind: str, **data: Any) -> None:
        self._bus.publish(self._bus.keys.events(), Event(cell=self._bus.cell, kind=kind,
                                                         plan_version=self._version, data=data))

    def snapshot(self) -> dict[str, Any]:
        """The daemon's state as `shopfloor status` shows it."""
        for _ in range(3):
            try:
                return self._snapshot()
            except RuntimeError:  # changed by the dispatcher's thread meanwhile: read again
                continue
        return self._snapshot()

    def _snapshot(self) -> dict[str, Any]:
        done = [e for e in list(self._executed) if e.status == ActionState.SUCCEEDED]
        flights = list(self._flights.values())
        now = time.monotonic()
        return {"cell": self._kb.cell.name, "run_id": self._run_id, "daemon": self._identity,
                "plan_version": self._version,
                "done": len(done), "total": len(done) + len(flights) + len(self._pending),
                "cost_so_far": round(sum(e.step.cost for e in done), 6),
                "running": [{"action_id": f.action_id, "what": describe(f.step)}
                            for f in flights],
                "lost": sorted(self._kb.lost), "unreachable": sorted(self._health.unreachable()),
                "stuck": self._health.stuck(), "failing": self._health.failing(),
                "missing": self._health.missing(now), "no_plan": self._no_plan,
                "held": self._held, "rejected": self._noise.snapshot(),
                "goal": [[u.kind, u.at] for u in list(self._kb.goal)], "state": self._kb.atoms()}

    def close(self) -> None:
        """Stop answering state queries, journal the count of what was left out, and close
        the journal."""
        self._bus.undeclare(self._state_queryable)
        self._noise.close()
        self._journal.close()
