"""Exact optimality: costs that differ below a planner's integer resolution are never rounded
into a wrong plan, a false `optimal` or a bound above the true optimum."""

import math
from dataclasses import replace

import pytest

from runtime.cell.loader import load_cell
from runtime.planning import pddl
from runtime.planning.costs import CostModel
from runtime.planning.pddl import cost_scale
from runtime.planning.solve import solve
from runtime.planning.task import goal_units, initial_state

CELL = "tests/runtime/planning/cells/two_robots.yaml"


@pytest.fixture(scope="module")
def cell():
    return load_cell(CELL)


def by_robot(cell, robot: str) -> float:
    """The independent reference: one robot picks, carries and places, costed by the model."""
    m = CostModel(cell)
    return (m.cost(robot, "pick", "part", "inlet").total + m.cost(robot, "move", "part", "belt").total
            + m.cost(robot, "place", "part", "outlet").total)


def test_the_cell_differs_by_1e4_only(cell):
    assert by_robot(cell, "ra") - by_robot(cell, "rb") == pytest.approx(1e-4, abs=1e-12)
    # at the old fixed scale of 1000 the dearer robot looked cheaper: the case this file guards
    assert sum(round(c * 1000) for c in (1.0004, 1.0, 1.0004)) < \
        sum(round(c * 1000) for c in (1.0007, 1.0, 1.0))


@pytest.mark.parametrize("planner", ["fd-opt", "fd-mono"])
def test_a_1e4_cheaper_robot_gets_the_work(cell, planner):
    plan = solve(cell, initial_state(cell), goal_units(cell), planner=planner)
    best = min(by_robot(cell, "ra"), by_robot(cell, "rb"))
    assert {a for s in plan.steps for a in s.agents} == {"rb"}
    assert plan.total_cost == pytest.approx(best, abs=1e-12)
    assert plan.optimal and plan.lower_bound <= best + 1e-9


def test_costs_that_no_scale_represents_get_no_false_claim(cell, monkeypatch):
    """With integers too coarse for the costs (at most 3 decimals), A* prefers the dearer
    robot (it looks cheaper rounded down); the plan it finds must not be called optimal and
    no bound may exceed the true optimum."""
    monkeypatch.setattr(pddl, "MAX_DECIMALS", 3)
    pins = list(cell.pins)  # ra: 1.0009 (1000 units) twice; rb: 1.0010 (1001) and 1.0 (1000)
    pins[1] = replace(pins[1], terms={"C_S": 0.0009})
    pins[2] = replace(pins[2], terms={"C_S": 0.0010})
    coarse = replace(cell, pins=tuple(pins))
    best = by_robot(coarse, "rb")
    assert by_robot(coarse, "ra") > best
    plan = solve(coarse, initial_state(coarse), goal_units(coarse), time_limit=20)
    assert plan.lower_bound <= best + 1e-9
    if plan.optimal:
        assert plan.total_cost == pytest.approx(best, abs=1e-12)
    else:  # the wrong robot, honestly reported: the exact flow bound shows the gap
        assert plan.total_cost == pytest.approx(by_robot(coarse, "ra"), abs=1e-12)
        assert "not proven optimal" in plan.detail


def test_scale_is_exact_where_decimals_allow_and_rounds_down_elsewhere():
    exact = cost_scale([1.0, 2.9832, 10.09], horizon=100)
    assert (exact.factor, exact.exact) == (10_000, True)
    assert exact.units(2.9832) == 29832  # float noise (2.98320000000004) is not a unit
    awkward = [100 / 11.1, 1 + 1 / 3]
    scale = cost_scale(awkward, horizon=100)
    assert not scale.exact and scale.factor == 10**pddl.MAX_DECIMALS
    for c in awkward:
        assert scale.units(c) <= c * scale.factor and scale.lower_bound(scale.units(c)) <= c
    # a long horizon keeps plan costs inside Fast Downward's ints by choosing a coarser scale
    long = cost_scale(awkward, horizon=10**6)
    assert long.factor < scale.factor and long.factor * 10 * 10**6 <= 2**31
    assert math.isclose(cost_scale([], 10).factor, 1)
