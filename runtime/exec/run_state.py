"""A run's state, changed only by its journal's records: the one copy of every transition.

Live, the dispatcher writes a record and hands it to `RunState.apply`; after a restart the
same `apply` runs over the journal (`RunState.replay`), so a resumed daemon holds exactly
what the live one held when the last record was written: the plan and what of it is
pending, the actions in flight and timed out, what ended, the bans, what agents learned,
the operator's controls and orders, and every plan version's status. What is not in the
journal (heartbeats, the planners at work, the outbox) is the dispatcher's own and starts
afresh.

Nothing is taken on trust: a record the rest of the journal does not support (a result
without its dispatch, an action finished twice, a success whose preconditions do not hold
in the replayed state, which is also what keeps a part from being in two places) raises
`RunStateError`, and `replay` names the record.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

from runtime.bus.messages import ActionState, ControlCommand
from runtime.errors import ShopfloorError
from runtime.exec import journal as J
from runtime.exec.controls import Controls, without
from runtime.exec.knowledge import KnowledgeBase
from runtime.planning.plan import PlanStep, describe
from runtime.planning.task import Unit, with_supply

MAX_TIMED_OUT = 100  # timed-out actions remembered, for their late statuses
Place = tuple[str, str, str]  # (agent, action, place): what a failure bans


class RunStateError(ShopfloorError):
    """A record the state it is applied to does not support."""


@dataclass
class Flight:
    """A step in execution: one command per participant."""

    action_id: str
    step: PlanStep
    plan_version: int
    timeout: float
    deadline: float  # monotonic; not journaled (set anew when the command leaves)
    states: dict[str, ActionState | None]  # agent -> last state, None until it reports
    learned: list[dict[str, Any]] = field(default_factory=list)
    progress: float | None = None  # the last fraction done its lead reported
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
class Ban:
    """A (agent, action, place) the planner avoids after it failed there, and until when:
    `until_done` successes in all (None: no count), `until` a wall-clock stamp (None: no
    time). Neither set: until an operator lifts it."""

    place: Place
    reason: str
    stamp: float
    until_done: int | None = None
    until: float | None = None

    def expired(self, done: int, now: float) -> bool:
        return (self.until_done is not None and done >= self.until_done) or (
            self.until is not None and now >= self.until)

    def to_json(self) -> dict[str, Any]:
        return {"agent": self.place[0], "action": self.place[1], "place": self.place[2],
                "reason": self.reason, "stamp": self.stamp, "until_done": self.until_done,
                "until": self.until}


def step_of(data: dict[str, Any], index: int | None = None) -> PlanStep:
    """The plan step a dispatch, done or late record names."""
    return PlanStep(data.get("index", 0) if index is None else index, data["action"],
                    tuple(data["args"]), tuple(data["agents"]), data["cost"])


class RunState:
    """Everything the journal of one run determines (see the module docstring)."""

    def __init__(self, kb: KnowledgeBase) -> None:
        self.kb = kb
        self.run_id: str | None = None
        self.ended = False
        self.version = 0
        self.steps: dict[int, PlanStep] = {}  # the current plan version's steps
        self.after: dict[int, set[int]] = {}  # step -> the steps it waits for
        self.waits: dict[int, set[str]] = {}  # step -> the in-flight action ids it waits for
        self.pending: list[int] = []  # steps not dispatched yet
        self.done_steps: set[int] = set()  # steps of this version that succeeded
        self.flights: dict[str, Flight] = {}
        self.timed_out: dict[str, Flight] = {}  # oldest first, at most MAX_TIMED_OUT
        self.dispatched: dict[str, tuple[str, ...]] = {}  # this run's action ids -> agents
        self.executed: list[Executed] = []
        self.replans: list[dict[str, Any]] = []
        self.versions: list[dict[str, Any]] = []  # every plan version's status, in order
        self.controls = Controls()
        self.bans: dict[Place, Ban] = {}
        self.refused = self.security = 0  # journaled refusals
        self.evidence: list[dict[str, Any]] = []  # workers' status records with evidence

    @classmethod
    def replay(cls, kb: KnowledgeBase, records: list[dict[str, Any]],
               where: str = "journal") -> RunState:
        """The state `records` (already checked line by line) lead to from `kb`, the run's
        starting beliefs; `where` names the journal in errors."""
        state = cls(kb)
        for rec in records:
            try:
                state.apply(rec)
            except RunStateError as err:
                raise J.JournalError(J.Problem(rec["seq"], rec["seq"], str(err))
                                     .describe(where)) from None
            except (KeyError, ValueError, TypeError, AttributeError) as err:
                raise J.JournalError(J.Problem(rec["seq"], rec["seq"], (
                    f"a {rec['kind']} record without the data it needs "
                    f"({type(err).__name__}: {err})")).describe(where)) from None
        return state

    # -- what it holds, for reports and the live-equals-replayed check --------------

    @property
    def succeeded(self) -> int:
        """How many actions have succeeded in this run (late ones included)."""
        return sum(e.status == ActionState.SUCCEEDED for e in self.executed)

    def view(self) -> dict[str, Any]:
        """Every journaled field as JSON data (times that are not journaled left out)."""
        kb = self.kb
        return {
            "run_id": self.run_id, "ended": self.ended, "version": self.version,
            "steps": {i: [s.action, list(s.args), list(s.agents), s.cost]
                      for i, s in sorted(self.steps.items())},
            "after": {i: sorted(a) for i, a in sorted(self.after.items())},
            "waits": {i: sorted(w) for i, w in sorted(self.waits.items()) if w},
            "pending": list(self.pending), "done_steps": sorted(self.done_steps),
            "flights": {a: _flight(f) for a, f in self.flights.items()},
            "timed_out": {a: _flight(f) for a, f in self.timed_out.items()},
            "dispatched": {a: list(v) for a, v in self.dispatched.items()},
            "executed": [e.to_json() for e in self.executed],
            "replans": self.replans, "versions": self.versions,
            "controls": {"paused": self.controls.paused, "cancelled": self.controls.cancelled,
                         "out_of_service": dict(self.controls.out_of_service),
                         "orders": self.controls.order_states(kb)},
            "bans": [b.to_json() for b in self.bans.values()],
            "banned": sorted(kb.banned), "refused": self.refused, "security": self.security,
            "evidence": len(self.evidence),
            "state": kb.atoms(), "goal": [[u.kind, u.at] for u in kb.goal],
            "values": sorted([list(k), v] for k, v in kb.values.items()),
        }

    # -- the transitions -------------------------------------------------------------

    def apply(self, rec: dict[str, Any]) -> None:
        """One record's change; a record of a kind without one changes nothing."""
        kind, data = rec["kind"], rec["data"]
        handler = _HANDLERS.get(kind)
        if handler is not None:
            handler(self, data, rec.get("stamp", 0.0))

    def _start(self, data: dict[str, Any], _stamp: float) -> None:
        if self.run_id is not None:
            raise RunStateError("a second start record: a journal holds one run")
        if data["cell"] != self.kb.cell.name:
            raise RunStateError(f"the run is of cell {data['cell']!r}, not {self.kb.cell.name!r}")
        self.run_id = data["run_id"]

    def _end(self, _data: dict[str, Any], _stamp: float) -> None:
        self.ended = True

    def _resume(self, _data: dict[str, Any], _stamp: float) -> None:
        self.ended = False
        for flight in self.flights.values():  # what its agents say after the restart counts
            flight.states = dict.fromkeys(flight.step.agents)

    def _plan(self, data: dict[str, Any], _stamp: float) -> None:
        version = data["plan_version"]
        if version <= self.version:
            raise RunStateError(f"plan version {version} after version {self.version}")
        self.version = version
        steps = [PlanStep(s["index"], s["action"], tuple(s["args"]), tuple(s["agents"]),
                          s["cost"]) for s in data.get("steps", [])]
        self.steps = {s.index: s for s in steps}
        self.after = {s["index"]: set(s.get("after", [])) for s in data.get("steps", [])}
        self.waits = {int(i): set(w) for i, w in data.get("waits", {}).items()}
        self.pending = [s.index for s in steps]
        self.done_steps = set()
        if data["trigger"] != "start":
            self.replans.append({"plan_version": version, "trigger": data["trigger"],
                                 "detail": data["detail"]})
        # plans journaled before anytime replanning carry no proof status: not proven
        self.versions.append({
            "version": version, "trigger": data["trigger"], "detail": data["detail"],
            "cost_before": data.get("cost_before"), "cost": data["cost"],
            "proven": bool(data.get("proven", False)), "lower_bound": data.get("lower_bound")})

    def _replan(self, data: dict[str, Any], _stamp: float) -> None:
        if data.get("outcome") == "no_plan":  # nothing left to dispatch until a plan comes
            self.steps, self.after, self.waits, self.pending = {}, {}, {}, []

    def _proof(self, data: dict[str, Any], _stamp: float) -> None:
        entry = next((v for v in self.versions if v["version"] == data["plan_version"]), None)
        if entry is None:
            raise RunStateError(f"a proof for plan version {data['plan_version']}, which was "
                                "never adopted")
        entry["proven"], entry["lower_bound"] = bool(data["proven"]), data["lower_bound"]

    def _dispatch(self, data: dict[str, Any], _stamp: float) -> None:
        action_id = data["action_id"]
        if action_id in self.dispatched:
            raise RunStateError(f"{action_id} dispatched twice")
        for agent in data["agents"]:
            if agent not in self.kb.cell.agents:
                raise RunStateError(f"{action_id} dispatched to {agent!r}, not an agent of "
                                    "the cell")
        step = step_of(data)
        self.dispatched[action_id] = step.agents
        self.flights[action_id] = Flight.sent(action_id, step, data["plan_version"],
                                              data["timeout"])
        if data["plan_version"] == self.version and step.index in self.pending:
            self.pending.remove(step.index)

    def _status(self, data: dict[str, Any], _stamp: float) -> None:
        if data.get("ignored"):
            return
        if data.get("evidence") is not None:
            self.evidence.append(data)  # a worker's delivery or finish, checked when taken
        action_id, agent, state = data["action_id"], data["agent"], ActionState(data["state"])
        late = data.get("late", False)
        flight = (self.timed_out if late else self.flights).get(action_id)
        if flight is None:
            raise RunStateError(f"a status for {action_id}, which is not "
                                f"{'timed out' if late else 'in flight'}")
        flight.states[agent] = state
        flight.learned += data.get("learned", [])
        if data.get("progress") is not None:
            flight.progress = data["progress"]
        if late and state == ActionState.FAILED:
            del self.timed_out[action_id]

    def _done(self, data: dict[str, Any], _stamp: float) -> None:
        action_id = data["action_id"]
        if action_id not in self.dispatched:
            raise RunStateError(f"done {action_id} without its dispatch")
        flight = self.flights.pop(action_id, None)
        if flight is None:
            raise RunStateError(f"done {action_id} a second time")
        named = step_of(data, flight.step.index)
        if (named.action, named.args, named.agents) != (
                flight.step.action, flight.step.args, flight.step.agents):
            raise RunStateError(f"done {action_id} says {describe(named)}, but "
                                f"{describe(flight.step)} was dispatched")
        result = ActionState(data["result"])
        if result == ActionState.FAILED and all(
                s == ActionState.SUCCEEDED for s in flight.states.values()):
            raise RunStateError(f"done {action_id} failed, though each of its agents had said "
                                "it succeeded")
        if result == ActionState.SUCCEEDED:
            self._succeed(flight.step, action_id, data.get("learned", []))
            if flight.plan_version == self.version:
                self.done_steps.add(flight.step.index)
        elif data["reason"] == "timeout":
            self.timed_out[action_id] = flight
            while len(self.timed_out) > MAX_TIMED_OUT:
                del self.timed_out[next(iter(self.timed_out))]
        self.executed.append(Executed(action_id, flight.step, flight.plan_version, result,
                                      data["reason"]))

    def _late(self, data: dict[str, Any], _stamp: float) -> None:
        action_id = data["action_id"]
        flight = self.timed_out.pop(action_id, None)
        if flight is None:
            raise RunStateError(f"a late result for {action_id}, which had not timed out")
        if data["applied"]:
            self._succeed(flight.step, action_id, data.get("learned", []))
            self.executed.append(Executed(action_id, flight.step, data["plan_version"],
                                          ActionState.SUCCEEDED, "late: after its timeout"))

    def _knowledge(self, data: dict[str, Any], _stamp: float) -> None:
        if data["agent"] not in self.kb.cell.agents:
            raise RunStateError(f"knowledge for {data['agent']!r}, not an agent of the cell")
        self.kb.learn(data["agent"], data["item"], data["known"], data["value"])

    def _goal(self, data: dict[str, Any], _stamp: float) -> None:
        kb, controls = self.kb, self.controls
        units = [Unit(k, at) for k, at in data["units"]]
        # journals from before order ids: the order gets the id it would have had
        order_id = data.get("order") or controls.next_order_id()
        if order_id in controls.orders:
            raise RunStateError(f"order {order_id} added twice")
        kb.add_goal(units)
        kb.state = with_supply(kb.cell, kb.state, units)
        goal = data.get("goal") or [{"kind": u.kind, "at": u.at, "count": 1} for u in units]
        controls.add_order(order_id, goal, units, data.get("by", ""))

    def _rejected(self, data: dict[str, Any], _stamp: float) -> None:
        if "left_out" not in data:
            self.refused += 1
            self.security += bool(data["security"])

    def _ban(self, data: dict[str, Any], stamp: float) -> None:
        place = (data["agent"], data["action"], data["place"])
        if place[0] not in self.kb.cell.agents:
            raise RunStateError(f"a ban for {place[0]!r}, not an agent of the cell")
        self.bans[place] = Ban(place, data["reason"], stamp, data.get("until_done"),
                               data.get("until"))
        self.kb.banned.add(place)

    def _unban(self, data: dict[str, Any], _stamp: float) -> None:
        for place in data["places"]:
            place = tuple(place)
            if self.bans.pop(place, None) is None:
                raise RunStateError(f"{' '.join(place)} lifted, but it was not banned")
            self.kb.banned.discard(place)

    def _control(self, data: dict[str, Any], _stamp: float) -> None:
        """An operator's control, honoured live and again on replay."""
        kb, controls, target = self.kb, self.controls, data["target"]
        command = ControlCommand(data["command"])
        if command in (ControlCommand.AGENT_OUT, ControlCommand.AGENT_IN) and \
                target not in kb.cell.agents:
            raise RunStateError(f"{command} of {target!r}, not an agent of the cell")
        match command:
            case ControlCommand.PAUSE:
                controls.pause()
            case ControlCommand.RESUME:
                controls.resume()
            case ControlCommand.CANCEL:
                controls.cancelled = True
            case ControlCommand.AGENT_OUT:
                controls.out_of_service[target] = data["reason"]
            case ControlCommand.AGENT_IN:
                controls.out_of_service.pop(target, None)
            case ControlCommand.ORDER_REMOVE:
                if target not in controls.orders:
                    raise RunStateError(f"order {target!r} removed, but never added")
                units = [Unit(k, at) for k, at in data["units"]]
                kept = controls.orders[target].kept()
                if any(kept[u] < units.count(u) for u in set(units)):
                    raise RunStateError(f"order {target} loses units it does not have")
                try:
                    kb.goal[:] = without(kb.goal, units)
                except ValueError as err:
                    raise RunStateError(f"order {target} removed: {err}") from None
                controls.remove(target, units)
            case ControlCommand.UNBAN:
                pass  # its `unban` record lifts the bans
            case _:
                raise RunStateError(f"a control record for {command}, which is journaled as "
                                    "a goal")

    def _succeed(self, step: PlanStep, action_id: str, learned: list[dict[str, Any]]) -> None:
        """Apply a success the state must allow. Checking every precondition is what keeps
        a part (or an agent) from being in two places: each action says where what it moves
        is, so a state can only split one if a precondition failed first."""
        unmet = self.kb.unmet(step)
        if unmet:
            raise RunStateError(f"{action_id} ({describe(step)}) succeeded, but its "
                                "preconditions do not hold: "
                                + ", ".join(" ".join(a) for a in unmet))
        self.kb.apply(step)
        for entry in learned:  # what the lead learned doing it (a guided pose, say)
            self.kb.values[(step.agents[-1], entry["item"])] = entry.get("value")


def _flight(f: Flight) -> dict[str, Any]:
    return {"step": f.step.index, "plan_version": f.plan_version, "timeout": f.timeout,
            "states": {a: s and str(s) for a, s in f.states.items()}, "learned": f.learned,
            "progress": f.progress}


_HANDLERS = {
    J.START: RunState._start, J.END: RunState._end, J.RESUME: RunState._resume,
    J.PLAN: RunState._plan, J.REPLAN: RunState._replan, J.PROOF: RunState._proof,
    J.DISPATCH: RunState._dispatch, J.STATUS: RunState._status, J.DONE: RunState._done,
    J.LATE: RunState._late, J.KNOWLEDGE: RunState._knowledge, J.GOAL: RunState._goal,
    J.REJECTED: RunState._rejected, J.BAN: RunState._ban, J.UNBAN: RunState._unban,
    J.CONTROL: RunState._control,
}
