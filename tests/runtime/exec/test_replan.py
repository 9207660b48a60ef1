"""Replanning decisions on the paper cell with the real planner: adopt, keep, or no plan."""

from __future__ import annotations

import json

from runtime.exec.knowledge import KnowledgeBase
from runtime.exec.replan import Decision, ReplanOutcome, replan
from runtime.planning.plan import cost_place
from runtime.planning.task import goal_units, initial_state
from tests.runtime.exec.scripted import paper_cell

PLANNER = {"planner": "fd-opt", "time_limit": 30.0}


def fresh_kb() -> KnowledgeBase:
    cell = paper_cell()
    return KnowledgeBase(cell, initial_state(cell), goal_units(cell))


def first_plan(kb: KnowledgeBase) -> Decision:
    decision = replan(kb, kb.state, None, **PLANNER)
    assert decision.outcome == ReplanOutcome.ADOPTED and decision.plan is not None
    return decision


def test_the_outcomes_are_the_journal_strings():
    assert [str(o) for o in ReplanOutcome] == ["adopted", "kept", "no_plan", "superseded"]
    assert json.dumps({"outcome": ReplanOutcome.NO_PLAN}) == '{"outcome": "no_plan"}'


def test_a_first_plan_is_adopted_and_reaches_the_goal():
    kb = fresh_kb()
    decision = first_plan(kb)
    assert decision.reason == "" and decision.seconds > 0
    for step in decision.plan.steps:
        kb.apply(step)
    assert kb.goal_reached()


def test_the_remaining_plan_is_kept_when_nothing_is_cheaper():
    kb = fresh_kb()
    plan = first_plan(kb).plan
    decision = replan(kb, kb.state, plan.steps, keep_if_no_worse=True, **PLANNER)
    assert decision.outcome == ReplanOutcome.KEPT and decision.plan is None
    assert decision.reason == f"remaining plan still optimal ({plan.total_cost:.3f})"


def test_knowledge_that_makes_a_cheaper_plan_replaces_the_remaining_one():
    kb = fresh_kb()
    plan = first_plan(kb).plan
    assert any(s.action == "cooperate" for s in plan.steps)
    assert kb.learn("robot2", "base_pose_at_workspace", True)
    decision = replan(kb, kb.state, plan.steps, keep_if_no_worse=True, **PLANNER)
    assert decision.outcome == ReplanOutcome.ADOPTED
    assert decision.plan.total_cost < plan.total_cost
    assert decision.reason.startswith("new plan cheaper")
    assert not any(s.action == "cooperate" for s in decision.plan.steps)


def test_a_remaining_plan_that_needs_a_lost_agent_is_replaced():
    kb = fresh_kb()
    plan = first_plan(kb).plan
    kb.lost.add("robot2")
    decision = replan(kb, kb.state, plan.steps, keep_if_no_worse=True, **PLANNER)
    assert decision.outcome == ReplanOutcome.ADOPTED
    assert decision.reason.startswith("the remaining plan is invalid")
    assert all("robot2" not in s.agents for s in decision.plan.steps)


def test_a_failed_place_is_avoided():
    kb = fresh_kb()
    plan = first_plan(kb).plan
    banned = cost_place(plan.steps[0])
    kb.banned.add(banned)
    decision = replan(kb, kb.state, None, **PLANNER)
    assert decision.outcome == ReplanOutcome.ADOPTED
    assert banned not in {cost_place(s) for s in decision.plan.steps}


def test_when_avoiding_every_failed_place_leaves_no_plan_they_are_tried_again():
    kb = fresh_kb()
    plan = first_plan(kb).plan
    # Ban every agent's pick of the base at its only place: no plan avoids all of them.
    pick = next(s for s in plan.steps if s.action == "pick")
    place = cost_place(pick)[2]
    kb.banned |= {(agent, "pick", place) for agent in kb.cell.agents}
    decision = replan(kb, kb.state, None, **PLANNER)
    assert decision.outcome == ReplanOutcome.ADOPTED
    assert any(cost_place(s)[1:] == ("pick", place) for s in decision.plan.steps)


def test_no_plan_when_every_agent_is_unavailable():
    kb = fresh_kb()
    kb.lost.update(kb.cell.agents)
    decision = replan(kb, kb.state, None, **PLANNER)
    assert decision.outcome == ReplanOutcome.NO_PLAN and decision.plan is None
    assert decision.reason


def test_a_failed_place_is_not_retried_because_the_time_ran_out():
    """Only a proof that avoiding it leaves no plan lets replanning retry a failed place; no
    plan found in time proves nothing (the quick phase then tries again with more time). With
    a budget far too short for any search, the plan is the one constructed in milliseconds,
    and it too avoids the place."""
    kb = fresh_kb()
    plan = first_plan(kb).plan  # cached now: planning with the place allowed takes no search
    # a place no other test bans, so that avoiding it needs a search of its own
    failed = cost_place(next(s for s in plan.steps if s.action == "place"))
    kb.banned.add(failed)
    decision = replan(kb, kb.state, None, planner="fd-opt", time_limit=0.05)
    if decision.outcome == ReplanOutcome.NO_PLAN:
        assert decision.timed_out and "within" in decision.reason
    else:
        assert decision.banned == frozenset({failed})
        assert failed not in {cost_place(s) for s in decision.plan.steps}
