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
from runtime.bus.messages import Command, Event, Heartbeat, Knowledge, Order, PlanUpdate, Query, Status
from runtime.cell.actions import BY_NAME, NO_INFO, bindings, ground
from runtime.exec import journal as J
from runtime.exec.knowledge import Knowledge as KnowledgeBase
from runtime.exec.replan import replan
from runtime.planning.plan import PlanStep, describe
from runtime.planning.schedule import precedence
from runtime.planning.task import Unit, with_supply


@dataclass
class Flight:
    """A step in execution: one command per participant."""

    action_id: str
    step: PlanStep
    plan_version: int
    deadline: float
    states: dict[str, str]  # agent -> last state
    learned: list[dict[str, Any]] = field(default_factory=list)


@dataclass
class Executed:
    action_id: str
    step: PlanStep
    plan_version: int
    status: str
    reason: str | None = None

    def to_json(self) -> dict[str, Any]:
        return {"action_id": self.action_id, "action": self.step.action,
                "agents": list(self.step.agents), "args": list(self.step.args),
                "status": self.status, "plan_version": self.plan_version, "cost": self.step.cost,
                "reason": self.reason}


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
    left (unless `keep_running`), or at `deadline`."""

    def __init__(self, kb: KnowledgeBase, bus: Bus, journal: J.Journal, *,
                 planner: str = "fd-opt", time_limit: float = 60.0, time_scale: float = 1.0,
                 keep_running: bool = False, say: Callable[[str], None] | None = None) -> None:
        self.kb, self.bus, self.journal = kb, bus, journal
        self.planner, self.time_limit, self.time_scale = planner, time_limit, time_scale
        self.keep_running = keep_running
        self.say = say or (lambda _m: None)
        ex = kb.cell.execution
        self.hb_timeout = ex.heartbeat_timeout
        self.version = 0
        self.steps: dict[int, PlanStep] = {}
        self.after: dict[int, set[int]] = {}
        self.waits: dict[int, set[str]] = {}  # new step -> in-flight action ids it waits for
        self.pending: list[int] = []
        self.done_steps: set[int] = set()
        self.flights: dict[str, Flight] = {}
        self.executed: list[Executed] = []
        self.replans: list[dict[str, Any]] = []
        self.last_beat: dict[str, float] = {}
        self.stuck: dict[str, str] = {}  # agent -> action id it timed out on
        self.no_plan: str | None = None
        self.planning_seconds = 0.0  # time spent replanning inside the loop
        self.events: queue.Queue = bus.queue_subscribe(
            [bus.keys.all_status(), bus.keys.all_heartbeats(), bus.keys.all_knowledge(),
             bus.keys.order()])
        self._state_queryable = bus.declare_state_queryable(self.snapshot)

    # -- planning ------------------------------------------------------------------

    def projected(self):
        """The state once every action in flight has succeeded."""
        state = self.kb.state
        for f in self.flights.values():
            state = ground(f.step.action, f.step.args).apply(state)
        return state

    def replan(self, trigger: str, detail: str, *, keep_if_no_worse: bool = False) -> None:
        remaining = [self.steps[i] for i in self.pending]
        decision = replan(self.kb, self.projected(), remaining, planner=self.planner,
                          time_limit=self.time_limit, unavailable=frozenset(self.stuck),
                          keep_if_no_worse=keep_if_no_worse)
        self.planning_seconds += decision.seconds
        self.journal.append(J.REPLAN, {"trigger": trigger, "detail": detail,
                                       "outcome": decision.outcome, "reason": decision.reason,
                                       "seconds": round(decision.seconds, 4)})
        self.emit("replan", trigger=trigger, detail=detail, outcome=decision.outcome,
                  reason=decision.reason, seconds=round(decision.seconds, 4))
        if decision.outcome == "kept":
            self.say(f"replan ({trigger}: {detail}): kept plan v{self.version}, {decision.reason}")
            return
        if decision.outcome == "no_plan":
            self.no_plan = decision.reason
            self.pending, self.steps, self.after = [], {}, {}
            self.say(f"replan ({trigger}: {detail}): NO PLAN: {decision.reason}; holding")
            return
        self.no_plan = None
        self.adopt(decision.plan.steps, trigger, detail, decision.plan.total_cost)

    def adopt(self, steps: list[PlanStep], trigger: str, detail: str, cost: float) -> None:
        self.version += 1
        self.steps = {s.index: s for s in steps}
        self.after = {i: set(p) for i, p in precedence(steps).items()}
        # New steps wait for the in-flight steps they interfere with (same agent or atoms).
        flying = list(self.flights.values())
        self.waits = {}
        if flying:
            carried = [PlanStep(-k - 1, f.step.action, f.step.args, f.step.agents, f.step.cost)
                       for k, f in enumerate(flying)]
            order = precedence(carried + steps)
            for s in steps:
                self.waits[s.index] = {flying[-i - 1].action_id for i in order[s.index] if i < 0}
                self.after[s.index] = {i for i in order[s.index] if i > 0}
        self.pending = [s.index for s in steps]
        self.done_steps = set()
        if trigger != "start":
            self.replans.append({"plan_version": self.version, "trigger": trigger,
                                 "detail": detail})
        doc = [{"index": s.index, "action": s.action, "agents": list(s.agents),
                "args": list(s.args), "cost": s.cost, "after": sorted(self.after[s.index])}
               for s in steps]
        self.journal.append(J.PLAN, {"plan_version": self.version, "trigger": trigger,
                                     "detail": detail, "cost": cost, "steps": doc})
        self.bus.publish(self.bus.keys.plan(), PlanUpdate(
            cell=self.bus.cell, plan_version=self.version, steps=doc, cost=cost))
        self.say(f"plan v{self.version} ({trigger}{': ' + detail if detail else ''}): "
                 f"{len(steps)} steps, cost {cost:.3f}")

    # -- dispatch ------------------------------------------------------------------

    def busy(self) -> set[str]:
        return {a for f in self.flights.values() for a in f.step.agents}

    def dispatch_ready(self) -> None:
        """Send every step that may start now. Their dispatch records are made durable
        together, before any command leaves (write-ahead)."""
        busy = self.busy() | set(self.kb.lost) | set(self.stuck)
        ready = []
        for index in self.pending:
            step = self.steps[index]
            if not self.after[index] <= self.done_steps or self.waits.get(index, set()) & set(
                    self.flights):
                continue
            if set(step.agents) & busy:
                continue
            ready.append(step)
            busy |= set(step.agents)
        if not ready:
            return
        commands = [self.prepare(step) for step in ready]
        self.journal.sync()
        for step, batch in zip(ready, commands):
            self.pending.remove(step.index)
            for key, cmd in batch:
                self.bus.publish(key, cmd)
            self.emit("dispatch", action_id=batch[0][1].action_id, step=step.index,
                      what=describe(step))
            self.say(f"-> {batch[0][1].action_id} {describe(step)}")

    def prepare(self, step: PlanStep) -> list[tuple[str, Command]]:
        """Record a step as in flight and build its commands (one per participant)."""
        action_id = f"v{self.version}s{step.index}"
        cell = self.kb.cell
        duration = cell.duration(step.action) * self.time_scale
        timeout = duration * cell.execution.timeout_factor + self.hb_timeout
        details = command_details(self.kb, step)
        roles = {step.agents[0]: "partner", step.agents[1]: "lead"} if \
            step.action == "cooperate" else {step.agents[0]: "lead"}
        self.flights[action_id] = Flight(action_id, step, self.version,
                                         time.monotonic() + timeout,
                                         dict.fromkeys(step.agents, "sent"))
        self.journal.append(J.DISPATCH, {"action_id": action_id, "plan_version": self.version,
                                         "index": step.index, "action": step.action,
                                         "args": list(step.args), "agents": list(step.agents),
                                         "cost": step.cost, "timeout": timeout}, sync=False)
        return [(self.bus.keys.cmd(agent), Command(
            cell=self.bus.cell, action_id=action_id, plan_version=self.version, agent=agent,
            action=step.action, args=list(step.args), agents=list(step.agents), role=role,
            duration=duration, timeout=timeout, details=details)) for agent, role in roles.items()]

    # -- events --------------------------------------------------------------------

    def on_status(self, st: Status) -> None:
        flight = self.flights.get(st.action_id or "")
        ignored = flight is None or st.plan_version != flight.plan_version or \
            st.agent not in flight.states
        self.journal.append(J.STATUS, {"action_id": st.action_id, "agent": st.agent,
                                       "state": st.state, "reason": st.reason,
                                       "plan_version": st.plan_version, "ignored": ignored},
                            sync=False)
        if st.agent in self.stuck and self.stuck[st.agent] == st.action_id and st.final:
            del self.stuck[st.agent]  # the hung agent has come back
            self.say(f"{st.agent} answered again after its timeout")
        if ignored:
            return
        flight.states[st.agent] = st.state
        flight.learned += st.learned
        if st.state == "failed":
            self.finish(flight, "failed", st.reason or "failed")
            self.kb.banned.add(cost_place(flight.step))
            self.replan("failure", f"{describe(flight.step)} failed: {st.reason}")
        elif all(s == "succeeded" for s in flight.states.values()):
            self.finish(flight, "succeeded")

    def finish(self, flight: Flight, result: str, reason: str | None = None) -> None:
        del self.flights[flight.action_id]
        if result == "succeeded":
            self.kb.apply(flight.step)
            for entry in flight.learned:
                self.kb.values[(flight.step.agents[-1], entry["item"])] = entry.get("value")
            if flight.plan_version == self.version:
                self.done_steps.add(flight.step.index)
        self.executed.append(Executed(flight.action_id, flight.step, flight.plan_version, result,
                                      reason))
        self.journal.append(J.DONE, {"action_id": flight.action_id, "result": result,
                                     "reason": reason, "plan_version": flight.plan_version,
                                     "action": flight.step.action, "args": list(flight.step.args),
                                     "agents": list(flight.step.agents), "cost": flight.step.cost,
                                     "learned": flight.learned}, sync=False)
        self.emit("done", action_id=flight.action_id, result=result, reason=reason,
                  what=describe(flight.step), agents=list(flight.step.agents),
                  action_version=flight.plan_version)
        self.say(f"<- {flight.action_id} {result}{': ' + reason if reason else ''}")

    def on_heartbeat(self, hb: Heartbeat) -> None:
        self.last_beat[hb.agent] = time.monotonic()
        if hb.agent in self.kb.lost:
            self.kb.lost.discard(hb.agent)
            self.say(f"{hb.agent} is back")
            self.replan("agent_back", f"{hb.agent} sends heartbeats again",
                        keep_if_no_worse=self.no_plan is None)

    def on_knowledge(self, k: Knowledge) -> None:
        changed = self.kb.learn(k.agent, k.item, k.known, k.value)
        self.journal.append(J.KNOWLEDGE, {"agent": k.agent, "item": k.item, "known": k.known,
                                          "value": k.value, "source": k.source})
        self.emit("knowledge", agent=k.agent, item=k.item, known=k.known, changed=changed)
        if changed:
            verb = "learned" if k.known else "lost"
            self.replan("knowledge", f"{k.agent} {verb} {k.item} ({k.source})",
                        keep_if_no_worse=True)

    def on_order(self, o: Order) -> None:
        units = [Unit(g["kind"], g["at"]) for g in o.goal for _ in range(g["count"])]
        bad = [u for u in units if u.at not in self.kb.cell.locations
               or u.kind not in self.kb.cell.kinds()]
        if bad:
            self.say(f"order rejected: unknown kind or location in {o.goal}")
            self.emit("order_rejected", goal=o.goal)
            return
        self.kb.add_goal(units)
        self.kb.state = with_supply(self.kb.cell, self.kb.state, units)
        self.journal.append(J.GOAL, {"units": [[u.kind, u.at] for u in units]})
        self.replan("order", f"{len(units)} more: " + ", ".join(
            f"{g['count']} {g['kind']} at {g['at']}" for g in o.goal))

    def check_time(self) -> None:
        now = time.monotonic()
        for flight in list(self.flights.values()):
            if now > flight.deadline and flight.action_id in self.flights:
                for agent in flight.step.agents:
                    if flight.states.get(agent) != "succeeded":
                        self.stuck[agent] = flight.action_id
                self.finish(flight, "failed", "timeout")
                self.kb.banned.add(cost_place(flight.step))
                self.replan("timeout", f"{describe(flight.step)} timed out")
        for agent in self.kb.cell.agents:
            seen = self.last_beat.get(agent)
            if agent in self.kb.lost or seen is None or now - seen <= self.hb_timeout:
                continue
            self.kb.lost.add(agent)
            self.say(f"{agent} lost: no heartbeat for {now - seen:.1f} s")
            for flight in [f for f in self.flights.values() if agent in f.step.agents]:
                self.finish(flight, "failed", f"{agent} lost")
            self.replan("agent_lost", f"no heartbeat from {agent} for {now - seen:.1f} s")

    # -- the loop ------------------------------------------------------------------

    def wait_for_agents(self, timeout: float) -> None:
        """Wait for the first heartbeat of every agent; those silent are lost from the start."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and set(self.last_beat) < set(self.kb.cell.agents):
            self.handle(timeout=0.05)
        for agent in set(self.kb.cell.agents) - set(self.last_beat):
            self.kb.lost.add(agent)
            self.say(f"{agent} sent no heartbeat: treated as lost")

    def handle(self, timeout: float) -> None:
        try:
            msg = self.events.get(timeout=timeout)
        except queue.Empty:
            return
        match msg:
            case Status():
                self.on_status(msg)
            case Heartbeat():
                self.on_heartbeat(msg)
            case Knowledge():
                self.on_knowledge(msg)
            case Order():
                self.on_order(msg)

    def finished(self) -> bool:
        return not self.flights and not self.pending

    def run(self, deadline: float) -> str:
        """Dispatch and react until done; returns the reason it stopped."""
        while True:
            self.dispatch_ready()
            if self.finished() and not self.keep_running:
                if self.no_plan is not None:
                    return f"no plan: {self.no_plan}"
                if self.kb.goal_reached():
                    return "goal reached"
                self.replan("failure", "plan finished but the goal is not reached")
                continue
            if time.monotonic() > deadline:
                return "deadline reached"
            self.handle(timeout=0.02)
            while not self.events.empty():
                self.handle(timeout=0)
            self.check_time()

    def query_in_flight(self, timeout: float) -> None:
        """After a restart: ask each agent about the actions the journal shows in flight."""
        for flight in self.flights.values():
            for agent in flight.step.agents:
                self.bus.publish(self.bus.keys.cmd(agent), Query(
                    cell=self.bus.cell, action_id=flight.action_id,
                    plan_version=flight.plan_version, agent=agent))
        deadline = time.monotonic() + timeout
        while self.flights and time.monotonic() < deadline and any(
                s == "sent" for f in self.flights.values() for s in f.states.values()):
            self.handle(timeout=0.05)
        for flight in list(self.flights.values()):
            states = set(flight.states.values())
            if states & {"sent", "unknown"}:
                self.finish(flight, "failed", "not known to its agent after restart")

    # -- reporting -----------------------------------------------------------------

    def emit(self, kind: str, **data: Any) -> None:
        self.bus.publish(self.bus.keys.events(), Event(cell=self.bus.cell, kind=kind,
                                                       plan_version=self.version, data=data))

    def snapshot(self) -> dict[str, Any]:
        done = [e for e in self.executed if e.status == "succeeded"]
        return {"cell": self.kb.cell.name, "plan_version": self.version,
                "done": len(done), "total": len(done) + len(self.flights) + len(self.pending),
                "cost_so_far": round(sum(e.step.cost for e in done), 6),
                "running": [{"action_id": f.action_id, "what": describe(f.step)}
                            for f in self.flights.values()],
                "lost": sorted(self.kb.lost), "no_plan": self.no_plan,
                "goal": [[u.kind, u.at] for u in self.kb.goal], "state": self.kb.atoms()}

    def close(self) -> None:
        self.bus.undeclare(self._state_queryable)
        self.journal.close()


def restore(d: Dispatcher, records: list[dict[str, Any]]) -> int:
    """Rebuild a dispatcher from a journal: state, goal, knowledge, what was executed, and the
    actions that were in flight when the daemon stopped (they go back into flight, to be asked
    about). Returns how many actions were in flight."""
    in_flight: dict[str, dict[str, Any]] = {}
    for rec in records:
        data, kind = rec["data"], rec["kind"]
        if kind == J.PLAN:
            d.version = max(d.version, data["plan_version"])
            if data["trigger"] != "start":
                d.replans.append({"plan_version": data["plan_version"],
                                  "trigger": data["trigger"], "detail": data["detail"]})
        elif kind == J.DISPATCH:
            in_flight[data["action_id"]] = data
        elif kind == J.DONE:
            in_flight.pop(data["action_id"], None)
            step = PlanStep(0, data["action"], tuple(data["args"]), tuple(data["agents"]),
                            data["cost"])
            if data["result"] == "succeeded":
                d.kb.apply(step)
            d.executed.append(Executed(data["action_id"], step, data["plan_version"],
                                       data["result"], data["reason"]))
        elif kind == J.KNOWLEDGE:
            d.kb.learn(data["agent"], data["item"], data["known"], data["value"])
        elif kind == J.GOAL:
            units = [Unit(k, at) for k, at in data["units"]]
            d.kb.add_goal(units)
            d.kb.state = with_supply(d.kb.cell, d.kb.state, units)
    for action_id, data in in_flight.items():
        step = PlanStep(data["index"], data["action"], tuple(data["args"]),
                        tuple(data["agents"]), data["cost"])
        d.flights[action_id] = Flight(action_id, step, data["plan_version"],
                                      time.monotonic() + data["timeout"],
                                      dict.fromkeys(step.agents, "sent"))
    return len(in_flight)
