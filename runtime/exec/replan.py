"""Replanning: given what the knowledge base now believes, keep the current plan or make a new one,
and judge a better plan found later in the background.

The dispatcher calls `replan` on every trigger (a failure, a timeout, a lost agent, new
knowledge, a new order, an operator's control). Actions still running are assumed to succeed:
the caller passes the state they will leave (`projected`). A plan is kept only when its
remaining steps are still valid under the new costs and no dearer than a fresh plan;
otherwise the fresh plan is adopted.

Replanning is anytime (docs/journal.md, *Plan versions*): `replan` is given a short budget,
so that a valid plan is adopted within about a second, and a plan not proven optimal is
handed to a background search from the same start state with the full budget
(`runtime.exec.anytime`). What that search returns is judged by `improvement`: the steps of
the adopted plan dispatched meanwhile must be steps of the better plan, and the rest of the
better plan must be valid from the state now projected and cheaper than what remains.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from enum import StrEnum

from runtime.errors import NoPlanError, PlanningError
from runtime.exec.knowledge import KnowledgeBase
from runtime.planning.costs import CostModel
from runtime.planning.plan import Plan, PlanStep, Step, validate
from runtime.planning.solve import solve
from runtime.planning.task import State, achieved, bind_units, build_task, knowledge_of

_EPS = 1e-6


class ReplanOutcome(StrEnum):
    """What replanning decided; journaled and sent in `replan` events as its value.
    `superseded`: the plan came, but the world changed while it was made and it no longer
    holds; the replan that follows accounts for the change."""

    ADOPTED = "adopted"
    KEPT = "kept"
    NO_PLAN = "no_plan"
    SUPERSEDED = "superseded"


@dataclass
class Decision:
    """The outcome of one replanning: the plan to adopt (None when kept or when there is
    none), why, and how long planning took. `banned` is the set of failed places the plan
    avoids (the background search must avoid the same); `timed_out` says that no plan was
    found in time, which is no proof that none exists."""

    outcome: ReplanOutcome
    plan: Plan | None
    reason: str
    seconds: float
    banned: frozenset[tuple[str, str, str]] = frozenset()
    timed_out: bool = False


def replan(kb: KnowledgeBase, projected: State, remaining: list[PlanStep] | None, *,
           planner: str, time_limit: float, unavailable: frozenset[str] = frozenset(),
           keep_if_no_worse: bool = False, relaxation_first: bool = False) -> Decision:
    """Plan from `projected`; `remaining` are the old plan's steps not yet started.
    `relaxation_first`: see `solve` (a replan on a running floor)."""
    start = time.monotonic()
    goal = list(kb.goal)
    attempts = [frozenset(kb.banned), frozenset()] if kb.banned else [frozenset()]
    fresh, reason, timed_out, used = None, "", False, frozenset()
    # First avoid what just failed; only if that is proven to leave no plan, retry it (no
    # plan found in time proves nothing: the caller may try again with more time).
    for banned in attempts:
        try:
            fresh = solve(kb.cell, projected, goal, planner=planner, time_limit=time_limit,
                          computed=kb.computed, unavailable=frozenset(kb.lost) | unavailable,
                          banned=banned, relaxation_first=relaxation_first)
            used = banned
            break
        except NoPlanError as err:
            reason = str(err)
        except PlanningError as err:
            reason, timed_out = str(err), True
            break
    if fresh is None:
        return Decision(ReplanOutcome.NO_PLAN, None, reason, time.monotonic() - start,
                        timed_out=timed_out)
    return _decide(kb, projected, remaining, fresh, used, keep_if_no_worse=keep_if_no_worse,
                   unavailable=unavailable, started=start)


def _decide(kb: KnowledgeBase, projected: State, remaining: list[PlanStep] | None,
            fresh: Plan, banned: frozenset[tuple[str, str, str]], *,
            keep_if_no_worse: bool = False, unavailable: frozenset[str] = frozenset(),
            started: float | None = None) -> Decision:
    """Adopt `fresh` (a plan from `projected` avoiding `banned`), or keep the remaining steps
    when `keep_if_no_worse` and they are still valid and no dearer. `started`: when planning
    began (monotonic), for the decision's seconds."""
    start = time.monotonic() if started is None else started
    if keep_if_no_worse and remaining:
        try:
            steps = valid_from(kb, projected, remaining, unavailable)
        except PlanningError as err:
            return Decision(ReplanOutcome.ADOPTED, fresh, f"the remaining plan is invalid: {err}",
                            time.monotonic() - start, banned)
        old = sum(s.cost for s in steps)
        if old <= fresh.total_cost + _EPS:
            return Decision(ReplanOutcome.KEPT, None, f"remaining plan still optimal ({old:.3f})",
                            time.monotonic() - start, banned)
        return Decision(ReplanOutcome.ADOPTED, fresh,
                        f"new plan cheaper: {fresh.total_cost:.3f} < {old:.3f}",
                        time.monotonic() - start, banned)
    return Decision(ReplanOutcome.ADOPTED, fresh, "", time.monotonic() - start, banned)


def valid_from(kb: KnowledgeBase, state: State, steps: Iterable[PlanStep | Step],
               unavailable: frozenset[str] = frozenset(),
               banned: frozenset[tuple[str, str, str]] | None = None) -> list[PlanStep]:
    """`steps` checked from `state` under the costs there (what the agents know in `state`;
    `banned` failed places, default the knowledge base's), renumbered from 1 and costed anew,
    and the knowledge base's goal reached at the end by some part for each unit (units alike
    are interchangeable); raises PlanningError naming what does not hold."""
    costs = CostModel(kb.cell, knowledge=knowledge_of(state), computed=kb.computed,
                      unavailable=frozenset(kb.lost) | unavailable,
                      banned=frozenset(kb.banned if banned is None else banned))
    checked, final = validate(build_task(kb.cell, costs, state, []),
                              [Step(s.action, s.args) for s in steps])
    binding = bind_units(kb.cell, final, kb.goal)
    missed = [u for i, u in enumerate(kb.goal) if i not in binding
              or not achieved(final, u, binding[i])]
    if missed:
        raise PlanningError("invalid plan", f"goal not reached: {len(missed)} unit(s), e.g. "
                            f"{missed[0].kind} at {missed[0].at}")
    return checked


@dataclass(frozen=True)
class Improvement:
    """A better plan's remainder, ready to adopt: its steps from the state now projected,
    their cost, and its lower bound there (the better plan's bound less what was dispatched)."""

    steps: list[PlanStep]
    cost: float
    lower_bound: float | None


def improvement(kb: KnowledgeBase, projected: State, better: Plan, dispatched: list[PlanStep],
                pending: list[PlanStep], unavailable: frozenset[str] = frozenset(),
                banned: frozenset[tuple[str, str, str]] | None = None) -> Improvement | str:
    """Whether `better` (a plan from the start state S0 of the adopted plan) can replace what
    remains of the adopted plan now: every step `dispatched` since S0 must be one of its
    steps, the rest of it must be valid from `projected`, and cheaper than `pending` (the
    adopted plan's steps not started). Returns the remainder, or why not.

    Sound because the dispatched steps are common to both: if `better` is optimal from S0,
    its remainder is optimal from `projected` (a cheaper remainder would make a plan from S0
    cheaper than `better`), and its bound less their cost bounds every plan from there."""
    left = Counter((s.action, s.args) for s in dispatched)
    rest: list[PlanStep] = []
    for step in better.steps:
        key = (step.action, step.args)
        if left[key]:
            left[key] -= 1
        else:
            rest.append(step)
    if +left:
        return (f"{sum(left.values())} step(s) already dispatched are not in the better plan")
    try:
        steps = valid_from(kb, projected, rest, unavailable, banned)
    except PlanningError as err:
        return f"its remainder is not valid from the state now projected: {err}"
    cost, old = sum(s.cost for s in steps), sum(s.cost for s in pending)
    if cost >= old - _EPS:
        return f"its remainder ({cost:.3f}) is not cheaper than the plan's ({old:.3f})"
    done = sum(s.cost for s in dispatched)
    bound = None if better.lower_bound is None else max(0.0, better.lower_bound - done)
    return Improvement(steps, cost, bound)
