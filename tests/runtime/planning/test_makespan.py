"""Makespan as the second objective, next to POPF where it is installed."""

import shutil

import pytest

from runtime.cell.loader import load_cell
from runtime.planning.schedule import schedule
from runtime.planning.solve import solve
from runtime.planning.task import goal_units, initial_state


@pytest.fixture(scope="module")
def cell():
    return load_cell("domains/paper_cell")


def _plan(cell, cycles, **kw):
    plan = solve(cell, initial_state(cell, cycles), goal_units(cell, cycles), time_limit=60, **kw)
    return plan, schedule(cell, plan.steps).makespan


def test_deliveries_after_the_next_unit_shorten_the_schedule(cell):
    """Two cycles: every cost-optimal plan ends after 56 s (the ring robot2 must be taught to
    mount comes first). With the makespan objective the worker mounts the first ring itself
    while robot2 fetches the second, and robot1 carries the first product away while the
    worker guides robot2: shorter, and dearer."""
    by_cost, cost_span = _plan(cell, 2)
    by_time, time_span = _plan(cell, 2, objective="makespan")
    assert by_cost.optimal
    assert time_span < cost_span
    assert by_time.total_cost > by_cost.total_cost
    assert by_time.lower_bound <= by_cost.total_cost + 1e-9  # the bound is on cost
    delivered = [s.agents[0] for s in by_time.steps if s.action == "place"
                 and s.args[3] == "storage_3"]
    assert len(set(delivered)) == 2  # both products go out, each with its own carrier


@pytest.mark.skipif(not shutil.which("popf"), reason="no popf binary on PATH (POPF 1, as "
                    "PlanSys2 builds it); benchmarks/planning.py compares when it is")
def test_makespan_no_longer_than_popf_at_no_higher_cost(cell):
    popf, popf_span = _plan(cell, 2, planner="popf")
    ours, span = _plan(cell, 2, objective="makespan")
    assert span <= popf_span and ours.total_cost <= popf.total_cost + 1e-9
