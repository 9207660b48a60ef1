"""Replanning: given what the knowledge base now believes, keep the current plan or make a new one.

The dispatcher calls this on every trigger (a failure, a timeout, a lost agent, new knowledge,
a new order). Actions still running are assumed to succeed: the caller passes the state they
will leave (`projected`). A plan is kept only when its remaining steps are still valid under
the new costs and no dearer than a fresh plan; otherwise the fresh plan is adopted.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from enum import StrEnum

from runtime.errors import PlanningError
from runtime.exec.knowledge import KnowledgeBase
from runtime.planning.plan import Plan, PlanStep, Step, validate
from runtime.planning.solve import solve
from runtime.planning.task import State, build_task

_EPS = 1e-6


class ReplanOutcome(StrEnum):
    """What replanning decided; journaled and sent in `replan` events as its value."""

    ADOPTED = "adopted"
    KEPT = "kept"
    NO_PLAN = "no_plan"


@dataclass
class Decision:
    """The outcome of one replanning: the plan to adopt (None when kept or when there is
    none), why, and how long planning took."""

    outcome: ReplanOutcome
    plan: Plan | None
    reason: str
    seconds: float


def replan(kb: KnowledgeBase, projected: State, remaining: list[PlanStep] | None, *,
           planner: str, time_limit: float, unavailable: frozenset[str] = frozenset(),
           keep_if_no_worse: bool = False) -> Decision:
    """Plan from `projected`; `remaining` are the old plan's steps not yet started."""
    start = time.monotonic()
    goal = list(kb.goal)
    attempts = [frozenset(kb.banned), frozenset()] if kb.banned else [frozenset()]
    fresh, reason = None, ""
    for banned in attempts:  # first avoid what just failed; if that leaves no plan, retry it
        try:
            fresh = solve(kb.cell, projected, goal, planner=planner, time_limit=time_limit,
                          computed=kb.computed, unavailable=frozenset(kb.lost) | unavailable,
                          banned=banned)
            break
        except PlanningError as err:
            reason = str(err)
    if fresh is None:
        return Decision(ReplanOutcome.NO_PLAN, None, reason, time.monotonic() - start)
    if keep_if_no_worse and remaining:
        task = build_task(kb.cell, kb.costs(unavailable), projected,
                          [(u, fresh.bindings[i]) for i, u in enumerate(goal)])
        try:
            steps, _ = validate(task, [Step(s.action, s.args) for s in remaining])
        except PlanningError as err:
            return Decision(ReplanOutcome.ADOPTED, fresh, f"the remaining plan is invalid: {err}",
                            time.monotonic() - start)
        old = sum(s.cost for s in steps)
        if old <= fresh.total_cost + _EPS:
            return Decision(ReplanOutcome.KEPT, None, f"remaining plan still optimal ({old:.3f})",
                            time.monotonic() - start)
        return Decision(ReplanOutcome.ADOPTED, fresh,
                        f"new plan cheaper: {fresh.total_cost:.3f} < {old:.3f}",
                        time.monotonic() - start)
    return Decision(ReplanOutcome.ADOPTED, fresh, "", time.monotonic() - start)
