"""Recovery after a restart: what the journal proves about a run, as a dispatcher's history.

The knowledge base is rebuilt from the journal's records in order: effects of the actions
that succeeded (late ones included), knowledge updates, orders added and removed. So are the
operator's controls (paused, cancelling, agents out of service) and every plan version's
status, a later proof or bound included. Actions dispatched
without a `done` record were in flight when the daemon stopped; they go back into flight so
that the dispatcher asks their agents about them rather than redoing or forgetting them.

Nothing is taken on trust: a record the rest of the journal does not support (a result
without its dispatch, an action finished twice, a success whose preconditions do not hold in
the replayed state, which is also what keeps a part from being in two places) is a
`JournalError` naming the record, and no state is built from it.
"""

from __future__ import annotations

from typing import Any

from runtime.bus.messages import ActionState, ControlCommand
from runtime.exec import journal as J
from runtime.exec.controls import without
from runtime.exec.dispatcher import Executed, Flight, History
from runtime.exec.knowledge import KnowledgeBase
from runtime.planning.plan import PlanStep, describe
from runtime.planning.task import Unit, with_supply


def restore(kb: KnowledgeBase, records: list[dict[str, Any]], where: str = "journal") -> History:
    """Apply the journal's `records` (already checked line by line) to `kb`, the run's
    starting beliefs, and return what the dispatcher had done. `where` names the journal in
    errors."""
    history = History()
    in_flight: dict[str, dict[str, Any]] = {}
    timed_out: dict[str, dict[str, Any]] = {}
    for rec in records:
        try:
            _apply(kb, rec, history, in_flight, timed_out)
        except J.JournalError as err:
            raise J.JournalError(J.Problem(rec["seq"], rec["seq"], str(err)).describe(where)) \
                from None
        except (KeyError, ValueError, TypeError) as err:
            raise J.JournalError(J.Problem(rec["seq"], rec["seq"], (
                f"a {rec['kind']} record without the data it needs "
                f"({type(err).__name__}: {err})")).describe(where)) from None
    for action_id, data in in_flight.items():
        history.in_flight.append(Flight.sent(action_id, _step(data, data["index"]),
                                             data["plan_version"], data["timeout"]))
    for action_id, data in timed_out.items():
        flight = Flight.sent(action_id, _step(data, data["index"]), data["plan_version"],
                             data["timeout"])
        history.timed_out.append(flight)
    return history


def _step(data: dict[str, Any], index: int = 0) -> PlanStep:
    return PlanStep(index, data["action"], tuple(data["args"]), tuple(data["agents"]),
                    data["cost"])


def _apply(kb: KnowledgeBase, rec: dict[str, Any], history: History,
           in_flight: dict[str, dict[str, Any]], timed_out: dict[str, dict[str, Any]]) -> None:
    data, kind = rec["data"], rec["kind"]
    if kind == J.START:
        if history.run_id is not None:
            raise J.JournalError("a second start record: a journal holds one run")
        if data["cell"] != kb.cell.name:
            raise J.JournalError(f"the run is of cell {data['cell']!r}, not {kb.cell.name!r}")
        history.run_id = data["run_id"]
    elif kind == J.END:
        history.ended = True
    elif kind == J.RESUME:
        history.ended = False
    elif kind == J.PLAN:
        if data["plan_version"] <= history.version:
            raise J.JournalError(f"plan version {data['plan_version']} after version "
                                 f"{history.version}")
        history.version = data["plan_version"]
        if data["trigger"] != "start":
            history.replans.append({"plan_version": data["plan_version"],
                                    "trigger": data["trigger"], "detail": data["detail"]})
        # plans journaled before anytime replanning carry no proof status: not proven
        history.plan_versions.append({
            "version": data["plan_version"], "trigger": data["trigger"],
            "detail": data["detail"], "cost_before": data.get("cost_before"),
            "cost": data["cost"], "proven": bool(data.get("proven", False)),
            "lower_bound": data.get("lower_bound")})
    elif kind == J.PROOF:
        entry = next((v for v in history.plan_versions
                      if v["version"] == data["plan_version"]), None)
        if entry is None:
            raise J.JournalError(f"a proof for plan version {data['plan_version']}, which was "
                                 "never adopted")
        entry["proven"], entry["lower_bound"] = bool(data["proven"]), data["lower_bound"]
    elif kind == J.CONTROL:
        _control(kb, data, history)
    elif kind == J.DISPATCH:
        action_id = data["action_id"]
        if action_id in history.dispatched:
            raise J.JournalError(f"{action_id} dispatched twice")
        for agent in data["agents"]:
            if agent not in kb.cell.agents:
                raise J.JournalError(f"{action_id} dispatched to {agent!r}, not an agent of "
                                     "the cell")
        history.dispatched[action_id] = tuple(data["agents"])
        in_flight[action_id] = data
    elif kind == J.DONE:
        action_id = data["action_id"]
        if action_id not in history.dispatched:
            raise J.JournalError(f"done {action_id} without its dispatch")
        sent = in_flight.pop(action_id, None)
        if sent is None:
            raise J.JournalError(f"done {action_id} a second time")
        result = ActionState(data["result"])
        step = _step(data)
        if result == ActionState.SUCCEEDED:
            _succeed(kb, step, action_id)
        elif data["reason"] == "timeout":
            timed_out[action_id] = sent
        history.executed.append(Executed(action_id, step, data["plan_version"], result,
                                         data["reason"]))
    elif kind == J.LATE:
        action_id = data["action_id"]
        if timed_out.pop(action_id, None) is None:
            raise J.JournalError(f"a late result for {action_id}, which had not timed out")
        if data["applied"]:
            step = _step(data)
            _succeed(kb, step, action_id)
            history.executed.append(Executed(action_id, step, data["plan_version"],
                                             ActionState.SUCCEEDED, "late: after its timeout"))
    elif kind == J.STATUS and data.get("evidence") is not None and not data.get("ignored"):
        history.evidence.append(data)  # a worker's delivery or finish, checked when taken
    elif kind == J.KNOWLEDGE:
        if data["agent"] not in kb.cell.agents:
            raise J.JournalError(f"knowledge for {data['agent']!r}, not an agent of the cell")
        kb.learn(data["agent"], data["item"], data["known"], data["value"])
    elif kind == J.GOAL:
        units = [Unit(k, at) for k, at in data["units"]]
        kb.add_goal(units)
        kb.state = with_supply(kb.cell, kb.state, units)
        controls = history.controls
        # journals from before order ids: the order gets the id it would have had
        order_id = data.get("order") or controls.next_order_id()
        if order_id in controls.orders:
            raise J.JournalError(f"order {order_id} added twice")
        goal = data.get("goal") or [{"kind": u.kind, "at": u.at, "count": 1} for u in units]
        controls.add_order(order_id, goal, units, data.get("by", ""))
    elif kind == J.REJECTED and "left_out" not in data:
        history.refused += 1
        history.security += bool(data["security"])


def _control(kb: KnowledgeBase, data: dict[str, Any], history: History) -> None:
    """An operator's control, honoured before the restart, honoured again."""
    controls, target = history.controls, data["target"]
    command = ControlCommand(data["command"])
    if command in (ControlCommand.AGENT_OUT, ControlCommand.AGENT_IN) and \
            target not in kb.cell.agents:
        raise J.JournalError(f"{command} of {target!r}, not an agent of the cell")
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
                raise J.JournalError(f"order {target!r} removed, but never added")
            units = [Unit(k, at) for k, at in data["units"]]
            kept = controls.orders[target].kept()
            if any(kept[u] < units.count(u) for u in set(units)):
                raise J.JournalError(f"order {target} loses units it does not have")
            try:
                kb.goal[:] = without(kb.goal, units)
            except ValueError as err:
                raise J.JournalError(f"order {target} removed: {err}") from None
            controls.remove(target, units)
        case _:
            raise J.JournalError(f"a control record for {command}, which is journaled as a goal")


def _succeed(kb: KnowledgeBase, step: PlanStep, action_id: str) -> None:
    """Apply a success the replayed state must allow. Checking every precondition is what
    keeps a part (or an agent) from being in two places: each action says where what it
    moves is, so a replayed state can only split one if a precondition failed first."""
    unmet = kb.unmet(step)
    if unmet:
        raise J.JournalError(f"{action_id} ({describe(step)}) succeeded, but its preconditions "
                             "do not hold in the replayed state: "
                             + ", ".join(" ".join(a) for a in unmet))
    kb.apply(step)
