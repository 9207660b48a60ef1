"""The knowledge base: learning I_k, applying effects, growing the goal, and the costs it
hands the planner."""

from __future__ import annotations

from runtime.cell.actions import NO_INFO
from runtime.exec.knowledge import KnowledgeBase
from runtime.exec.replan import replan
from runtime.planning.task import Unit, goal_units, initial_state
from tests.runtime.exec.scripted import paper_cell

ITEM = "base_pose_at_workspace"


def fresh_kb() -> KnowledgeBase:
    cell = paper_cell()
    return KnowledgeBase(cell, initial_state(cell), goal_units(cell))


def test_learning_reports_a_change_only_when_the_information_level_changes():
    kb = fresh_kb()
    assert ("knows", "robot2", ITEM) not in kb.state
    assert kb.learn("robot2", ITEM, True, [0.5, 0.0, 0.1]) is True
    assert ("knows", "robot2", ITEM) in kb.state
    assert kb.learn("robot2", ITEM, True, [0.6, 0.0, 0.1]) is False
    assert kb.values[("robot2", ITEM)] == [0.6, 0.0, 0.1]  # a new value is kept regardless
    assert kb.learn("robot2", ITEM, False) is True
    assert ("knows", "robot2", ITEM) not in kb.state


def test_the_goal_is_reached_once_the_plans_effects_are_applied():
    kb = fresh_kb()
    plan = replan(kb, kb.state, None, planner="fd-opt", time_limit=30.0).plan
    assert not kb.goal_reached()
    for step in plan.steps[:-1]:
        kb.apply(step)
    assert not kb.goal_reached()
    kb.apply(plan.steps[-1])
    assert kb.goal_reached()
    kb.add_goal([Unit("finished_part", "storage_3")])
    assert len(kb.goal) == 2 and not kb.goal_reached()


def test_costs_follow_learned_knowledge_lost_agents_and_banned_places():
    kb = fresh_kb()
    assert kb.costs().knowledge["robot2"] == {NO_INFO} | kb.cell.agents["robot2"].knows
    kb.learn("robot2", ITEM, True)
    assert ITEM in kb.costs().knowledge["robot2"]
    kb.lost.add("robot1")
    kb.banned.add(("worker", "pick", "storage_1"))
    costs = kb.costs(unavailable=["robot2"])
    assert costs.unavailable == frozenset({"robot1", "robot2"})
    assert costs.banned == frozenset({("worker", "pick", "storage_1")})
    assert costs.computed is False


def test_atoms_are_sorted_json_lists():
    kb = fresh_kb()
    atoms = kb.atoms()
    assert atoms == sorted(atoms) and all(isinstance(a, list) for a in atoms)
    assert {tuple(a) for a in atoms} == kb.state
