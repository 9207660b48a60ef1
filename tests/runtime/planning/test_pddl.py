"""The generated PDDL parses in an independent reader (unified-planning) in both forms."""

import pytest

from runtime.cli import main


@pytest.fixture(scope="module")
def pddl_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("pddl")
    assert main(["pddl", "domains/paper_cell", "--out", str(out), "--cycles", "2"]) == 0
    return out


def test_classical_form_parses_with_costs_and_goal(pddl_dir):
    from unified_planning.io import PDDLReader

    problem = PDDLReader().parse_problem(str(pddl_dir / "domain.pddl"),
                                         str(pddl_dir / "problem.pddl"))
    names = {a.name for a in problem.actions}
    assert {"pick", "place", "assemble", "cooperate", "move"} <= names
    assert len(problem.goals) >= 1
    assert problem.quality_metrics, "minimize (total-cost) must be declared"
    text = (pddl_dir / "problem.pddl").read_text()
    # 2.9832 needs four decimals: the scale is the coarsest that keeps every cost exact
    assert text.startswith("; action costs in units of 1/10000, exactly")
    assert "(= (guide-cost worker robot2 ring workspace) 29832)" in text
    # infeasible groundings are left out: robot1 cannot pick at storage_2
    assert "(can-pick robot1 ring storage_2)" not in text


def test_temporal_form_parses_as_durative(pddl_dir):
    from unified_planning.io import PDDLReader

    problem = PDDLReader().parse_problem(str(pddl_dir / "domain-temporal.pddl"),
                                         str(pddl_dir / "problem-temporal.pddl"))
    assert all(hasattr(a, "duration") for a in problem.actions)
    domain = (pddl_dir / "domain-temporal.pddl").read_text()
    assert ":action-costs" not in domain and " - number" not in domain  # POPF's dialect
