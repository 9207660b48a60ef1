"""The partial-order schedule: every linearization respecting it is a valid plan."""

import random

import pytest

from runtime.cell.actions import ground
from runtime.cell.loader import load_cell
from runtime.planning.costs import CostModel
from runtime.planning.plan import Step, validate
from runtime.planning.schedule import Timeline, precedence, schedule
from runtime.planning.solve import solve
from runtime.planning.task import build_task, goal_units, initial_state


@pytest.fixture(scope="module")
def setup():
    cell = load_cell("domains/paper_cell")
    state, units = initial_state(cell, 2), goal_units(cell, 2)
    plan = solve(cell, state, units)
    return cell, state, units, plan


def test_agents_work_in_parallel(setup):
    cell, _, _, plan = setup
    sched = schedule(cell, plan.steps)
    sequential = sum(cell.duration(s.action) for s in plan.steps)
    assert 0 < sched.makespan < sequential
    for slot in sched.slots:  # no agent does two things at once
        for other in sched.slots:
            if other is not slot and set(slot.step.agents) & set(other.step.agents):
                assert other.end <= slot.start or slot.end <= other.start


def test_random_linearizations_are_valid(setup):
    cell, state, units, plan = setup
    sched = schedule(cell, plan.steps)
    task = build_task(cell, CostModel(cell), state,
                      [(u, plan.bindings[i]) for i, u in enumerate(units)])
    rng = random.Random(7)
    by_index = {s.step.index: s for s in sched.slots}
    for _ in range(20):
        done, order = set(), []
        while len(order) < len(by_index):
            ready = [i for i, s in by_index.items() if i not in done and s.after <= done]
            pick = rng.choice(ready)
            done.add(pick)
            order.append(by_index[pick].step)
        validate(task, [Step(s.action, s.args) for s in order])


def pairwise(steps):
    """The ordering as defined, pair by pair (quadratic): the reference for `precedence`."""
    g = {s.index: ground(s.action, s.args) for s in steps}
    direct = {}
    for j, sj in enumerate(steps):
        gj = g[sj.index]
        direct[sj.index] = {si.index for si in steps[:j]
                            if set(si.agents) & set(sj.agents)
                            or (g[si.index].add | g[si.index].delete) & gj.pre
                            or g[si.index].pre & gj.delete
                            or (g[si.index].add | g[si.index].delete) & (gj.add | gj.delete)}
    closure = {}
    for s in steps:
        closure[s.index] = set(direct[s.index]).union(*(closure[i] for i in direct[s.index]))
    return {j: {i for i in p if not any(i in closure[k] for k in p if k != i)}
            for j, p in direct.items()}


@pytest.mark.parametrize("name, cycles", [("paper_cell", 2), ("three_stage_taught", 7)])
def test_linear_precedence_equals_the_pairwise_definition(name, cycles):  # 7 units: no fallback
    cell = load_cell(f"domains/{name}")
    plan = solve(cell, initial_state(cell, cycles), goal_units(cell, cycles), time_limit=20)
    for steps in (plan.steps, plan.steps[7:]):  # a tail too: the dispatcher orders those
        assert precedence(steps) == pairwise(steps)


def test_timeline_trials_agree_with_the_schedule_and_leave_no_trace(setup):
    cell, _, _, plan = setup
    timeline = Timeline(cell)
    timeline.add(plan.steps[:9])
    rest = plan.steps[9:]
    assert timeline.finish(rest) == timeline.finish(rest) == schedule(cell, plan.steps).makespan
    assert timeline.makespan == schedule(cell, plan.steps[:9]).makespan
    assert timeline.add(rest) == schedule(cell, plan.steps).makespan


@pytest.mark.slow  # three cycles, each leg with every allocation searched
def test_makespan_objective_trades_cost_for_a_shorter_schedule():
    cell = load_cell("domains/three_stage")
    state, units = initial_state(cell, 3), goal_units(cell, 3)
    # a budget, not a speed target: the makespan objective searches every leg (13 unit
    # searches here, ~4.5 s on two loaded cores)
    by_cost = solve(cell, state, units, time_limit=30)
    by_time = solve(cell, state, units, time_limit=30, objective="makespan")
    assert by_time.objective == "makespan"
    assert schedule(cell, by_time.steps).makespan < schedule(cell, by_cost.steps).makespan
    assert by_time.total_cost >= by_cost.total_cost - 1e-9
    assert by_cost.lower_bound <= by_time.total_cost  # one bound for both: it is on cost
