"""Recovery after a restart: what the journal proves about a run, as a dispatcher's history.

The knowledge base is rebuilt from the journal's records in order: effects of the actions
that succeeded (late ones included), knowledge updates and added goals. Actions dispatched
without a `done` record were in flight when the daemon stopped; they go back into flight so
that the dispatcher asks their agents about them rather than redoing or forgetting them.

Nothing is taken on trust: a record the rest of the journal does not support (a result
without its dispatch, an action finished twice, a success whose preconditions do not hold in
the replayed state, which is also what keeps a part from being in two places) is a
`JournalError` naming the record, and no state is built from it.
"""

from __future__ import annotations

from typing import Any

from runtime.bus.messages import ActionState
from runtime.exec import journal as J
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
    elif kind == J.KNOWLEDGE:
        if data["agent"] not in kb.cell.agents:
            raise J.JournalError(f"knowledge for {data['agent']!r}, not an agent of the cell")
        kb.learn(data["agent"], data["item"], data["known"], data["value"])
    elif kind == J.GOAL:
        units = [Unit(k, at) for k, at in data["units"]]
        kb.add_goal(units)
        kb.state = with_supply(kb.cell, kb.state, units)
    elif kind == J.REJECTED and "left_out" not in data:
        history.refused += 1
        history.security += bool(data["security"])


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
