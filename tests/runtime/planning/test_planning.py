"""Plans for the paper cell: optimal, agent-aware, and checked against the monolithic search."""

import shutil
from dataclasses import replace

import pytest

from runtime.cell.actions import ground
from runtime.cell.loader import load_cell
from runtime.errors import PlanningError
from runtime.planning.bound import lower_bound
from runtime.planning.costs import CostModel
from runtime.planning.plan import Step, validate
from runtime.planning.solve import solve
from runtime.planning.task import bind_units, build_task, goal_units, initial_state


@pytest.fixture(scope="module")
def cell():
    return load_cell("domains/paper_cell")


@pytest.fixture(scope="module")
def plans(cell):
    return {n: solve(cell, initial_state(cell, n), goal_units(cell, n)) for n in (1, 2)}


def carriers(plan, kind):
    """Agents that pick a part of `kind` (the kind at pick time)."""
    return {s.agents[0] for s in plan.steps if s.action == "pick" and s.args[2] == kind}


@pytest.mark.parametrize("cycles", [1, 2])
def test_paper_allocation(plans, cycles):
    plan = plans[cycles]
    assert plan.optimal
    assert carriers(plan, "base") == {"robot1"}
    assert carriers(plan, "ring") == {"robot2"}
    assert carriers(plan, "finished_part") == {"worker"}
    stored = [s for s in plan.steps if s.action == "place" and s.args[3] == "storage_3"]
    assert len(stored) == cycles and {s.agents[0] for s in stored} == {"worker"}
    mounts = [s for s in plan.steps if s.action in ("cooperate", "assemble")]
    assert len(mounts) == cycles
    first = mounts[0]
    assert first.action == "cooperate" and first.agents == ("worker", "robot2")


def test_cycle_two_robot2_places_alone(plans):
    mounts = [s for s in plans[2].steps if s.action in ("cooperate", "assemble")]
    assert mounts[1].action == "assemble" and mounts[1].agents == ("robot2",)


@pytest.mark.parametrize("cycles", [1, 2])
def test_by_unit_matches_monolithic_optimum(cell, plans, cycles):
    mono = solve(cell, initial_state(cell, cycles), goal_units(cell, cycles), planner="fd-mono")
    assert mono.optimal
    assert plans[cycles].total_cost == pytest.approx(mono.total_cost, abs=1e-6)


def test_by_unit_matches_monolithic_on_computed_costs(cell):
    s, u = initial_state(cell, 2), goal_units(cell, 2)
    ours = solve(cell, s, u, computed=True)
    mono = solve(cell, s, u, computed=True, planner="fd-mono")
    assert ours.total_cost == pytest.approx(mono.total_cost, abs=1e-6)


def test_bound_never_exceeds_the_proven_optimum(cell):
    """The flow relaxation is a lower bound: check it against A* optima on varied tasks."""
    for knowledge, unavailable, computed in [
        (None, frozenset(), False),
        ({"robot2": frozenset({"none", "base_pose_at_workspace"})}, frozenset(), False),
        (None, frozenset(), True),
        (None, frozenset({"robot1"}), False),
    ]:
        state = initial_state(cell, 1)
        if knowledge:
            state = state | {("knows", "robot2", "base_pose_at_workspace")}
        units = goal_units(cell, 1)
        mono = solve(cell, state, units, planner="fd-mono", computed=computed,
                     unavailable=unavailable)
        model = CostModel(cell, computed=computed, unavailable=unavailable)
        binding = bind_units(cell, state, units)
        task = build_task(cell, model, state, [(units[0], binding[0])])
        assert lower_bound(task, state, units) <= mono.total_cost + 1e-6


def test_informed_robot2_needs_no_guidance(cell):
    state = initial_state(cell, 1) | {("knows", "robot2", "base_pose_at_workspace")}
    plan = solve(cell, state, goal_units(cell, 1))
    assert not any(s.action == "cooperate" for s in plan.steps)
    assert any(s.action == "assemble" and s.agents == ("robot2",) for s in plan.steps)


def test_replan_from_mid_run_state(cell, plans):
    """Halfway through cycle 1 (base placed), the rest of the plan is planned from there."""
    state = initial_state(cell, 1)
    for s in plans[1].steps[:3]:
        state = ground(s.action, s.args).apply(state)
    rest = solve(cell, state, goal_units(cell, 1))
    assert rest.total_cost == pytest.approx(plans[1].total_cost - sum(
        s.cost for s in plans[1].steps[:3]))


def test_lama_is_valid_and_no_cheaper_than_optimal(cell, plans):
    lama = solve(cell, initial_state(cell, 1), goal_units(cell, 1), planner="lama", time_limit=20)
    assert lama.total_cost >= plans[1].total_cost - 1e-6


def test_lost_worker_leaves_no_plan_and_says_why(cell):
    with pytest.raises(PlanningError) as err:
        solve(cell, initial_state(cell, 1), goal_units(cell, 1),
              unavailable=frozenset({"worker"}))
    assert "no plan" in str(err.value)


def test_heavy_part_names_the_cause(cell):
    heavy = replace(cell, parts={**cell.parts, "base": replace(cell.parts["base"], weight=25.0)})
    with pytest.raises(PlanningError) as err:
        solve(heavy, initial_state(heavy, 1), goal_units(heavy, 1))
    assert "no agent can lift part base: it weighs 25 kg" in str(err.value)
    assert "3 kg (robot1)" in str(err.value) and "23 kg (worker)" in str(err.value)


def test_validator_rejects_a_broken_plan(cell, plans):
    state, units = initial_state(cell, 1), goal_units(cell, 1)
    task = build_task(cell, CostModel(cell), state, [(units[0], plans[1].bindings[0])])
    steps = [Step(s.action, s.args) for s in plans[1].steps]
    with pytest.raises(PlanningError, match="precondition not met"):
        validate(task, steps[1:])  # moving before picking: robot1 holds nothing
    with pytest.raises(PlanningError, match="goal not reached"):
        validate(task, steps[:-1])


@pytest.mark.popf
@pytest.mark.skipif(shutil.which("popf") is None, reason="no popf binary on PATH")
def test_popf_plan_is_valid(cell, plans):
    plan = solve(cell, initial_state(cell, 1), goal_units(cell, 1), planner="popf", time_limit=60)
    assert plan.total_cost >= plans[1].total_cost - 1e-6
