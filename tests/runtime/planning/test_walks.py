"""The proof on cells of other shapes: the flow bound's openings (how an agent's walk may start)
and plans carried out from the relaxation's own solution. A bound above the true optimum, or a
plan called optimal where a cheaper one exists, fails against monolithic A* here."""

import copy

import pytest
import yaml

from runtime.cell.loader import parse_cell
from runtime.planning.bound import FlowBound, flow_bound
from runtime.planning.costs import CostModel
from runtime.planning.plan import Step, validate
from runtime.planning.solve import _walked, solve
from runtime.planning.task import bind_units, build_task, goal_units, initial_state, knowledge_of
from runtime.planning.walks import plan_from_walks

THREE = yaml.safe_load(open("domains/three_stage/cell.yaml"))
TAUGHT = yaml.safe_load(open("domains/three_stage_taught/cell.yaml"))
FIVE = yaml.safe_load(open("domains/five_agents/cell.yaml"))


def _moved(data: dict, **starts: str):
    """A cell with some agents starting elsewhere."""
    data = copy.deepcopy(data)
    for agent, at in starts.items():
        data["agents"][agent]["at"] = at
    return parse_cell(data, f"{data['cell']}-{'-'.join(starts.values()) or 'as-given'}.yaml")


def _full(cell, cycles):
    state, units = initial_state(cell, cycles), goal_units(cell, cycles)
    model = CostModel(cell, knowledge=knowledge_of(state))
    bound = bind_units(cell, state, units)
    return build_task(cell, model, state, [(u, bound[i]) for i, u in enumerate(units)]), state, \
        units


# Where a robot starts beside a part that must wait for others (the shaft before the gear is
# on), the counts alone let it mount the shaft first; the openings split that off.
STARTS = [(THREE, {}), (THREE, {"robot2": "cover_shelf"}), (THREE, {"robot2": "gear_shelf"}),
          (THREE, {"robot1": "gear_shelf", "robot2": "fixture"}), (TAUGHT, {}),
          (TAUGHT, {"robot2": "cover_shelf"})]


@pytest.mark.parametrize("data, starts", STARTS,
                         ids=[f"{d['cell']}:{s}" for d, s in STARTS])
def test_proofs_agree_with_monolithic_a_star(data, starts):
    cell = _moved(data, **starts)
    state, units = initial_state(cell, 1), goal_units(cell, 1)
    mono = solve(cell, state, units, planner="fd-mono", time_limit=60)
    assert mono.optimal  # the reference: A* on the whole task, every part in it
    task, _, _ = _full(cell, 1)
    assert flow_bound(task, state, units, upper=mono.total_cost).value <= mono.total_cost + 1e-9
    plan = solve(cell, state, units, time_limit=30)
    assert plan.total_cost >= mono.total_cost - 1e-9
    assert plan.optimal, plan.detail  # the openings close what the counts leave open
    assert plan.total_cost == pytest.approx(mono.total_cost, abs=1e-9)


def test_a_plan_from_the_relaxation_beats_unit_by_unit_and_is_proven():
    """Five agents, two units a cycle: planned unit by unit, agents end each unit where the
    next finds them badly placed; the relaxation's solution, carried out, costs its bound."""
    cell = _moved(FIVE)
    messages = []
    plan = solve(cell, initial_state(cell, 10), goal_units(cell, 10), time_limit=60,
                 progress=messages.append)
    assert any("the relaxation's own solution is a plan" in m for m in messages)
    assert plan.optimal and plan.total_cost == pytest.approx(plan.lower_bound, abs=1e-6)
    _, state, units = _full(cell, 10)
    steps, final = validate(build_task(cell, CostModel(cell), state, []),
                            [Step(s.action, s.args) for s in plan.steps])
    assert sum(s.cost for s in steps) == pytest.approx(plan.total_cost)
    assert all(("at", plan.bindings[i], u.at) in final for i, u in enumerate(units))


def test_walks_that_do_not_reach_the_goal_give_no_plan():
    """The relaxation's solution is carried out; the same walks without the gear's mounting
    leave the goal unreached, and the caller refuses them (no plan, no claim)."""
    cell = _moved(THREE)
    task, state, units = _full(cell, 1)
    model = CostModel(cell, knowledge=knowledge_of(state))
    flow = flow_bound(task, state, units, upper=1e9)
    assert plan_from_walks(task, state, FlowBound(None), cell.execution.durations) is None
    walked = _walked(cell, model, task, state, units, flow)
    assert walked is not None and walked.total_cost == pytest.approx(flow.value, abs=1e-9)
    stuck = tuple((e, n) for e, n in flow.walks
                  if not (e.stage and e.stage[1] == "gear"))
    assert len(stuck) < len(flow.walks)
    assert _walked(cell, model, task, state, units, FlowBound(flow.value, stuck, flow.ends)) is None


HEAVY = yaml.safe_load(open("domains/heavy_line/cell.yaml"))
PAPER = yaml.safe_load(open("domains/paper_cell/cell.yaml"))


@pytest.mark.parametrize("data", [PAPER, HEAVY, THREE, TAUGHT], ids=lambda d: d["cell"])
def test_the_relaxation_first_agrees_with_monolithic_a_star(data):
    """`relaxation_first` (a replan on a running floor): where the relaxation's own plan
    meets its bound it is taken without a search, else the usual search runs; either way the
    cost is A*'s optimum and the claim of optimality holds."""
    cell = _moved(data)
    state, units = initial_state(cell, 1), goal_units(cell, 1)
    mono = solve(cell, state, units, planner="fd-mono", time_limit=60)
    assert mono.optimal
    messages = []
    plan = solve(cell, state, units, time_limit=30, relaxation_first=True,
                 progress=messages.append)
    assert "bound: the flow relaxation first" in messages
    walked = any("the relaxation's own solution is a plan" in m for m in messages)
    assert walked == (data in (PAPER, HEAVY))  # three_stage's walks wait on each other
    assert plan.optimal, plan.detail
    assert plan.total_cost == pytest.approx(mono.total_cost, abs=1e-9)
    task, _, _ = _full(cell, 1)
    steps, _ = validate(task, [Step(s.action, s.args) for s in plan.steps])
    assert sum(s.cost for s in steps) == pytest.approx(plan.total_cost)


def test_the_relaxation_first_on_a_state_it_proves_hopeless():
    """A state the flow relaxation finds infeasible (here: a ring short) has an infinite
    bound; the relaxation first must step aside for the search instead of capping the
    actions at an infinite cost (an OverflowError, seen once in a chaos run). The search
    then says why there is no plan."""
    import time

    from runtime.errors import PlanningError
    from runtime.planning.solve import _relaxation_plan

    cell = _moved(PAPER)
    state, units = initial_state(cell, 1), goal_units(cell, 1)
    ring = min(a[1] for a in state if a[0] == "at" and a[1].startswith("ring"))
    state = frozenset(a for a in state if not (a[0] == "at" and a[1] == ring))
    task, _, _ = _full(cell, 1)
    assert flow_bound(task, state, units).value == float("inf")
    model = CostModel(cell, knowledge=knowledge_of(state))
    said = []
    assert _relaxation_plan(cell, model, task, state, units, time.monotonic() + 30,
                            said.append) == (None, None)
    with pytest.raises(PlanningError):
        solve(cell, state, units, time_limit=30, relaxation_first=True)
