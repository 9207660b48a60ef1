"""Plans on cells whose reachability comes from the Panda's kinematics (capability maps):
the paper's allocation emerges without a hand-entered D, and moving storage_3 into robot1's
best region changes who carries the finished parts."""

import pytest

from runtime.cli._common import open_cell
from runtime.planning.solve import solve
from runtime.planning.task import goal_units, initial_state

pytestmark = pytest.mark.slow  # the first use computes the 5 cm Panda map (cached after)


def carriers(plan, kind):
    return {s.agents[0] for s in plan.steps if s.action == "pick" and s.args[2] == kind}


@pytest.fixture(scope="module")
def plans():
    out = {}
    for name in ("paper_cell_computed", "paper_cell_computed_s3near"):
        cell = open_cell(f"domains/{name}")
        out[name] = solve(cell, initial_state(cell, 2), goal_units(cell, 2))
    return out


def test_computed_cell_gives_the_papers_allocation(plans):
    plan = plans["paper_cell_computed"]
    assert plan.optimal
    assert carriers(plan, "base") == {"robot1"}
    assert carriers(plan, "ring") == {"robot2"}
    assert carriers(plan, "finished_part") == {"worker"}
    assert [s.action for s in plan.steps if s.action in ("cooperate", "assemble")] == \
        ["cooperate", "assemble"]


def test_storage_3_in_robot1s_best_region_moves_the_finished_parts_to_robot1(plans):
    plan = plans["paper_cell_computed_s3near"]
    assert plan.optimal
    assert carriers(plan, "finished_part") == {"robot1"}
