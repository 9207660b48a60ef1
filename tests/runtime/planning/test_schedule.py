"""The partial-order schedule: every linearization respecting it is a valid plan."""

import random

import pytest

from runtime.cell.loader import load_cell
from runtime.planning.costs import CostModel
from runtime.planning.plan import Step, validate
from runtime.planning.schedule import schedule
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
