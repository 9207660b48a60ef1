"""The dispatcher: runs a plan as events on the bus and replans when the world departs from it.

One thread owns all execution state and consumes one event queue (statuses, heartbeats,
knowledge, orders), so there is no locking beyond the queue. A step is dispatched as soon as
the steps it waits for in the schedule have succeeded and its agents are free, so agents work
in parallel. Each step is tracked by its action id; a status for an action that is not in
flight (a duplicate, a late one, one of an abandoned plan) is journaled and otherwise ignored,
so no effect is ever applied twice.

The journal is written ahead: a command leaves only once its dispatch record is on disk.
Statuses and results are synced with the next dispatch (group commit); after a crash the
agents are asked about whatever was in flight, so nothing needs them on disk sooner.
"""

from __future__ import annotations

import queue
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
    Order,
    PlanUpdate,
    Query,
    Role,
    Status,
)
from runtime.cell.actions import BY_NAME, NO_INFO, bindings, ground
from runtime.exec import journal as J
from runtime.exec.knowledge import KnowledgeBase
from runtime.exec.replan import ReplanOutcome, replan
from runtime.planning.plan import PlanStep, describe
from runtime.planning.schedule import precedence
from runtime.planning.task import State, Unit, with_supply


@dataclass
class Flight:
    """A step in execution: one command per participant."""

    action_id: str
    step: PlanStep
    plan_version: int
    deadline: float
    states: dict[str, ActionState | None]  # agent -> last state, None until it reports
    learned: list[dict[str, Any]] = field(default_factory=list)

    @classmethod
    def sent(cls, action_id: str, step: PlanStep, plan_version: int, timeout: float) -> Flight:
        """A step whose commands are leaving now (or, after a restart, left earlier)."""
        return cls(action_id, step, plan_version, time.monotonic() + timeout,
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
    (`runtime.exec.recovery`): the last plan version, the replans, the steps that ended and
    those still in flight."""

    version: int = 0
    replans: list[dict[str, Any]] = field(default_factory=list)
    executed: list[Executed] = field(default_factory=list)
    in_flight: list[Flight] = field(default_factory=list)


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
    left (unless `keep_running`), or at `deadline`.

    One thread drives it; only `snapshot` is also called from the bus's threads (it answers
    state queries)."""

    def __init__(self, kb: KnowledgeBase, bus: Bus, journal: J.Journal, *,
                 planner: str = "fd-opt", time_limit: float = 60.0, time_scale: float = 1.0,
                 keep_running: bool = False, say: Callable[[str], None] | None = None) -> None:
        self._kb, self._bus, self._journal = kb, bus, journal
        self._planner, self._time_limit, self._time_scale = planner, time_limit, time_scale
        self._keep_running = keep_running
        self._say = say or (lambda _m: None)
        self._hb_timeout = kb.cell.execution.heartbeat_timeout
        self._version = 0
        self._steps: dict[int, PlanStep] = {}
        self._after: dict[int, set[int]] = {}
        self._waits: dict[int, set[str]] = {}  # new step -> in-flight action ids it waits for
        self._pending: list[int] = []
        self._done_steps: set[int] = set()
        self._flights: dict[str, Flight] = {}
        self._executed: list[Executed] = []
        self._replans: list[dict[str, Any]] = []
        self._last_beat: dict[str, float] = {}
        self._stuck: dict[str, str] = {}  # agent -> action id it timed out on
        self._no_plan: str | None = None
        self._planning_seconds = 0.0  # time spent planning, for the report's timing
        self._events: queue.Queue = bus.queue_subscribe(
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
        first = replan(self._kb, self._kb.state, None, planner=self._planner,
                       time_limit=self._time_limit, unavailable=frozenset())
        self._planning_seconds += first.seconds
        if first.plan is None:
            self._no_plan = first.reason
            self._say(f"NO PLAN: {first.reason}")
        else:
            self._adopt(first.plan.steps, "start", "", first.plan.total_cost)

    def replan(self, trigger: str, detail: str, *, keep_if_no_worse: bool = False) -> None:
        """Plan the rest from the state the actions in flight will leave, and adopt the new
        plan, or keep the current one when `keep_if_no_worse` and it is no dearer."""
        remaining = [self._steps[i] for i in self._pending]
        decision = replan(self._kb, self._projected(), remaining, planner=self._planner,
                          time_limit=self._time_limit, unavailable=frozenset(self._stuck),
                          keep_if_no_worse=keep_if_no_worse)
        self._planning_seconds += decision.seconds
        self._journal.append(J.REPLAN, {"trigger": trigger, "detail": detail,
                                        "outcome": decision.outcome, "reason": decision.reason,
                                        "seconds": round(decision.seconds, 4)})
        self._emit("replan", trigger=trigger, detail=detail, outcome=decision.outcome,
                   reason=decision.reason, seconds=round(decision.seconds, 4))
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
        busy = self._busy() | set(self._kb.lost) | set(self._stuck)
        ready = []
        for index in self._pending:
            step = self._steps[index]
            if not self._after[index] <= self._done_steps or self._waits.get(index, set()) & set(
                    self._flights):
                continue
            if set(step.agents) & busy:
                continue
            ready.append(step)
            busy |= set(step.agents)
        if not ready:
            return
        commands = [self._prepare(step) for step in ready]
        self._journal.sync()
        for step, batch in zip(ready, commands):
            self._pending.remove(step.index)
            for key, cmd in batch:
                self._bus.publish(key, cmd)
            self._emit("dispatch", action_id=batch[0][1].action_id, step=step.index,
                       what=describe(step))
            self._say(f"-> {batch[0][1].action_id} {describe(step)}")

    def _prepare(self, step: PlanStep) -> list[tuple[str, Command]]:
        """Record a step as in flight and build its commands (one per participant)."""
        action_id = f"v{self._version}s{step.index}"
        cell = self._kb.cell
        duration = cell.duration(step.action) * self._time_scale
        timeout = duration * cell.execution.timeout_factor + self._hb_timeout
        details = command_details(self._kb, step)
        roles = {step.agents[0]: Role.PARTNER, step.agents[1]: Role.LEAD} if \
            step.action == "cooperate" else {step.agents[0]: Role.LEAD}
        self._flights[action_id] = Flight.sent(action_id, step, self._version, timeout)
        self._journal.append(J.DISPATCH, {"action_id": action_id, "plan_version": self._version,
                                          "index": step.index, "action": step.action,
                                          "args": list(step.args), "agents": list(step.agents),
                                          "cost": step.cost, "timeout": timeout}, sync=False)
        return [(self._bus.keys.cmd(agent), Command(
            cell=self._bus.cell, action_id=action_id, plan_version=self._version, agent=agent,
            action=step.action, args=list(step.args), agents=list(step.agents), role=role,
            duration=duration, timeout=timeout, details=details)) for agent, role in roles.items()]

    # -- events --------------------------------------------------------------------

    def _on_status(self, st: Status) -> None:
        flight = self._flights.get(st.action_id or "")
        ignored = flight is None or st.plan_version != flight.plan_version or \
            st.agent not in flight.states
        self._journal.append(J.STATUS, {"action_id": st.action_id, "agent": st.agent,
                                        "state": st.state, "reason": st.reason,
                                        "plan_version": st.plan_version, "ignored": ignored},
                             sync=False)
        if st.agent in self._stuck and self._stuck[st.agent] == st.action_id and st.final:
            del self._stuck[st.agent]  # the hung agent has come back
            self._say(f"{st.agent} answered again after its timeout")
        if ignored:
            return
        flight.states[st.agent] = st.state
        flight.learned += st.learned
        if st.state == ActionState.FAILED:
            self._finish(flight, ActionState.FAILED, st.reason or "failed")
            self._kb.banned.add(cost_place(flight.step))
            self.replan("failure", f"{describe(flight.step)} failed: {st.reason}")
        elif all(s == ActionState.SUCCEEDED for s in flight.states.values()):
            self._finish(flight, ActionState.SUCCEEDED)

    def _finish(self, flight: Flight, result: ActionState, reason: str | None = None) -> None:
        del self._flights[flight.action_id]
        if result == ActionState.SUCCEEDED:
            self._kb.apply(flight.step)
            for entry in flight.learned:
                self._kb.values[(flight.step.agents[-1], entry["item"])] = entry.get("value")
            if flight.plan_version == self._version:
                self._done_steps.add(flight.step.index)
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
        self._last_beat[hb.agent] = time.monotonic()
        if hb.agent in self._kb.lost:
            self._kb.lost.discard(hb.agent)
            self._say(f"{hb.agent} is back")
            self.replan("agent_back", f"{hb.agent} sends heartbeats again",
                        keep_if_no_worse=self._no_plan is None)

    def _on_knowledge(self, k: Knowledge) -> None:
        changed = self._kb.learn(k.agent, k.item, k.known, k.value)
        self._journal.append(J.KNOWLEDGE, {"agent": k.agent, "item": k.item, "known": k.known,
                                           "value": k.value, "source": k.source})
        self._emit("knowledge", agent=k.agent, item=k.item, known=k.known, changed=changed)
        if changed:
            verb = "learned" if k.known else "lost"
            self.replan("knowledge", f"{k.agent} {verb} {k.item} ({k.source})",
                        keep_if_no_worse=True)

    def _on_order(self, o: Order) -> None:
        units = [Unit(g["kind"], g["at"]) for g in o.goal for _ in range(g["count"])]
        bad = [u for u in units if u.at not in self._kb.cell.locations
               or u.kind not in self._kb.cell.kinds()]
        if bad:
            self._say(f"order rejected: unknown kind or location in {o.goal}")
            self._emit("order_rejected", goal=o.goal)
            return
        self._kb.add_goal(units)
        self._kb.state = with_supply(self._kb.cell, self._kb.state, units)
        self._journal.append(J.GOAL, {"units": [[u.kind, u.at] for u in units]})
        self.replan("order", f"{len(units)} more: " + ", ".join(
            f"{g['count']} {g['kind']} at {g['at']}" for g in o.goal))

    def _check_time(self) -> None:
        now = time.monotonic()
        for flight in list(self._flights.values()):
            if now > flight.deadline and flight.action_id in self._flights:
                for agent in flight.step.agents:
                    if flight.states.get(agent) != ActionState.SUCCEEDED:
                        self._stuck[agent] = flight.action_id
                self._finish(flight, ActionState.FAILED, "timeout")
                self._kb.banned.add(cost_place(flight.step))
                self.replan("timeout", f"{describe(flight.step)} timed out")
        for agent in self._kb.cell.agents:
            seen = self._last_beat.get(agent)
            if agent in self._kb.lost or seen is None or now - seen <= self._hb_timeout:
                continue
            self._kb.lost.add(agent)
            self._say(f"{agent} lost: no heartbeat for {now - seen:.1f} s")
            for flight in [f for f in self._flights.values() if agent in f.step.agents]:
                self._finish(flight, ActionState.FAILED, f"{agent} lost")
            self.replan("agent_lost", f"no heartbeat from {agent} for {now - seen:.1f} s")

    # -- the loop ------------------------------------------------------------------

    def wait_for_agents(self, timeout: float) -> None:
        """Wait for the first heartbeat of every agent; those silent are lost from the start.
        Then wait (up to 2 s each) for the others to listen for commands, since
        subscriptions travel apart from heartbeats."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and set(self._last_beat) < set(self._kb.cell.agents):
            self._handle(timeout=0.05)
        for agent in set(self._kb.cell.agents) - set(self._last_beat):
            self._kb.lost.add(agent)
            self._say(f"{agent} sent no heartbeat: treated as lost")
        for agent in set(self._kb.cell.agents) - self._kb.lost:
            self._bus.wait_for_subscriber(self._bus.keys.cmd(agent), timeout=2.0)

    def _handle(self, timeout: float) -> None:
        try:
            msg = self._events.get(timeout=timeout)
        except queue.Empty:
            return
        match msg:
            case Status():
                self._on_status(msg)
            case Heartbeat():
                self._on_heartbeat(msg)
            case Knowledge():
                self._on_knowledge(msg)
            case Order():
                self._on_order(msg)

    def _idle(self) -> bool:
        return not self._flights and not self._pending

    def run(self, deadline: float) -> str:
        """Dispatch and react until done; returns the reason it stopped."""
        while True:
            self._dispatch_ready()
            if self._idle() and not self._keep_running:
                if self._no_plan is not None:
                    return f"no plan: {self._no_plan}"
                if self._kb.goal_reached():
                    return "goal reached"
                self.replan("failure", "plan finished but the goal is not reached")
                continue
            if time.monotonic() > deadline:
                return "deadline reached"
            self._handle(timeout=0.02)
            while not self._events.empty():
                self._handle(timeout=0)
            self._check_time()

    # -- after a restart -----------------------------------------------------------

    def resume(self, history: History) -> None:
        """Take over what the journal says happened before a restart; the actions it shows
        in flight are in flight again, to be asked about (`query_in_flight`)."""
        self._version = max(self._version, history.version)
        self._replans += history.replans
        self._executed += history.executed
        self._flights.update((f.action_id, f) for f in history.in_flight)

    def query_in_flight(self, timeout: float) -> None:
        """After a restart: ask each agent about the actions the journal shows in flight."""
        for flight in self._flights.values():
            for agent in flight.step.agents:
                self._bus.publish(self._bus.keys.cmd(agent), Query(
                    cell=self._bus.cell, action_id=flight.action_id,
                    plan_version=flight.plan_version, agent=agent))
        deadline = time.monotonic() + timeout
        while self._flights and time.monotonic() < deadline and any(
                s is None for f in self._flights.values() for s in f.states.values()):
            self._handle(timeout=0.05)
        for flight in list(self._flights.values()):
            states = set(flight.states.values())
            if states & {None, ActionState.UNKNOWN}:
                self._finish(flight, ActionState.FAILED, "not known to its agent after restart")

    # -- reporting -----------------------------------------------------------------

    def announce_end(self, reason: str) -> None:
        """Tell monitors the run is over (`shopfloor watch` ends on this event)."""
        self._emit("finished", reason=reason, goal_reached=self._kb.goal_reached())

    def _emit(self, kind: str, **data: Any) -> None:
        self._bus.publish(self._bus.keys.events(), Event(cell=self._bus.cell, kind=kind,
                                                         plan_version=self._version, data=data))

    def snapshot(self) -> dict[str, Any]:
        """The daemon's state as `shopfloor status` shows it."""
        done = [e for e in self._executed if e.status == ActionState.SUCCEEDED]
        return {"cell": self._kb.cell.name, "plan_version": self._version,
                "done": len(done), "total": len(done) + len(self._flights) + len(self._pending),
                "cost_so_far": round(sum(e.step.cost for e in done), 6),
                "running": [{"action_id": f.action_id, "what": describe(f.step)}
                            for f in self._flights.values()],
                "lost": sorted(self._kb.lost), "no_plan": self._no_plan,
                "goal": [[u.kind, u.at] for u in self._kb.goal], "state": self._kb.atoms()}

    def close(self) -> None:
        """Stop answering state queries and close the journal."""
        self._bus.undeclare(self._state_queryable)
        self._journal.close()
