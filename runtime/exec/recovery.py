"""Recovery after a restart: what the journal says about a run, as a dispatcher's history.

The knowledge base is rebuilt from the journal's records in order: effects of the actions
that succeeded, knowledge updates and added goals. Actions dispatched without a `done`
record were in flight when the daemon stopped; they go back into flight so that the
dispatcher asks their agents about them rather than redoing or forgetting them.
"""

from __future__ import annotations

from typing import Any

from runtime.bus.messages import ActionState
from runtime.exec import journal as J
from runtime.exec.dispatcher import Executed, Flight, History
from runtime.exec.knowledge import KnowledgeBase
from runtime.planning.plan import PlanStep
from runtime.planning.task import Unit, with_supply


def restore(kb: KnowledgeBase, records: list[dict[str, Any]]) -> History:
    """Apply the journal's `records` to `kb` (the run's starting beliefs) and return what the
    dispatcher had done: plan version, replans, executed steps and the steps in flight."""
    history = History()
    in_flight: dict[str, dict[str, Any]] = {}
    for rec in records:
        data, kind = rec["data"], rec["kind"]
        if kind == J.PLAN:
            history.version = max(history.version, data["plan_version"])
            if data["trigger"] != "start":
                history.replans.append({"plan_version": data["plan_version"],
                                        "trigger": data["trigger"], "detail": data["detail"]})
        elif kind == J.DISPATCH:
            in_flight[data["action_id"]] = data
        elif kind == J.DONE:
            in_flight.pop(data["action_id"], None)
            step = PlanStep(0, data["action"], tuple(data["args"]), tuple(data["agents"]),
                            data["cost"])
            result = ActionState(data["result"])
            if result == ActionState.SUCCEEDED:
                kb.apply(step)
            history.executed.append(Executed(data["action_id"], step, data["plan_version"],
                                             result, data["reason"]))
        elif kind == J.KNOWLEDGE:
            kb.learn(data["agent"], data["item"], data["known"], data["value"])
        elif kind == J.GOAL:
            units = [Unit(k, at) for k, at in data["units"]]
            kb.add_goal(units)
            kb.state = with_supply(kb.cell, kb.state, units)
    for action_id, data in in_flight.items():
        step = PlanStep(data["index"], data["action"], tuple(data["args"]),
                        tuple(data["agents"]), data["cost"])
        history.in_flight.append(Flight.sent(action_id, step, data["plan_version"],
                                             data["timeout"]))
    return history
