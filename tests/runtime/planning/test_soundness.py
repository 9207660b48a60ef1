"""Every "proven optimal" is true, and every bound is at or below the optimum: checked against
monolithic A* on LM-cut (`runtime.planning.differential`) on random valid cells and reachable
mid-run states, from the kept corpus and from fresh seeds; and the cases found by hand."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from runtime.cell.actions import ground
from runtime.cell.loader import load_cell, parse_cell
from runtime.errors import CellError, NoPlanError, PlanningError
from runtime.planning.bound import flow_bound
from runtime.planning.costs import CostModel
from runtime.planning.differential import TOL, Case, Reference, check, make_case, reference
from runtime.planning.solve import solve
from runtime.planning.task import bind_units, build_task, goal_units, initial_state, knowledge_of

REPO = Path(__file__).resolve().parents[3]
CORPUS = REPO / "tests" / "corpora" / "planning_bounds.json"


def _inf(x):
    return math.inf if x == "inf" else x


def _corpus() -> list[dict]:
    return json.loads(CORPUS.read_text())["cases"]


def test_the_corpus_is_large_and_was_clean_when_written():
    """At least 500 cases, most with a reference optimum, and none wrong when written."""
    cases = _corpus()
    known = [c for c in cases if c["reference"]["upper"] is not None]
    assert len(cases) >= 500 and len(known) >= 400
    assert [c["case"]["seed"] for c in cases if c["wrong"]] == []
    # inputs of many shapes, not the cells we tuned for
    sizes = {len(c["case"]["doc"]["agents"]) for c in cases}
    assert min(sizes) == 2 and max(sizes) >= 10
    assert sum(bool(c["case"]["banned"]) for c in cases) >= 50
    assert sum(c["reference"]["upper"] == "inf" for c in cases) >= 10  # cells with no plan


@pytest.mark.slow
def test_every_flow_bound_of_the_corpus_is_at_or_below_its_optimum():
    """The bounds recomputed now (the code may have changed since the corpus was written)."""
    wrong = []
    for entry in _corpus():
        ref = Reference(_inf(entry["reference"]["upper"]), _inf(entry["reference"]["lower"]))
        if not ref.known or math.isinf(ref.upper):
            continue
        verdict = check(Case(**entry["case"]), ref, solve_too=False)
        wrong += [f"seed {entry['case']['seed']}: {w}" for w in verdict.wrong]
    assert wrong == []


@pytest.mark.slow
@pytest.mark.parametrize("seed", [90_001, 90_002, 90_003, 90_004, 90_005, 90_006])
def test_fresh_seeds_agree_with_monolithic_a_star(seed):
    """Cases the corpus does not hold: the planner's proofs and bounds against A*."""
    case = make_case(seed)
    ref = reference(case, 20)
    verdict = check(case, ref, time_limit=5)
    assert verdict.wrong == []


def _states_along_a_plan(cell, cycles=1):
    state, units = initial_state(cell, cycles), goal_units(cell, cycles)
    plan = solve(cell, state, units, time_limit=30)
    now = set(state)
    for step in plan.steps:
        g = ground(step.action, step.args)
        now = (now - g.delete) | g.add
        yield frozenset(now), units


@pytest.mark.slow
def test_a_host_already_carrying_a_stage_needs_no_second_mount():
    """three_stage_taught: once robot1 has mounted the gear, robot2 is taught while it mounts
    the shaft. The bound used to require the gear stage mounted again by someone who needs
    no teaching (35.06 against an optimum of 24.004): at every state along the plan the bound
    now stays at or below monolithic A*'s optimum."""
    cell = load_cell(REPO / "domains" / "three_stage_taught")
    for state, units in _states_along_a_plan(cell):
        model = CostModel(cell, knowledge=knowledge_of(state))
        binding = bind_units(cell, state, units)
        task = build_task(cell, model, state, [(u, binding[i]) for i, u in enumerate(units)])
        mono = solve(cell, state, units, planner="fd-mono", time_limit=20)
        assert mono.optimal
        for openings in (False, True):
            bound = flow_bound(task, state, units, None, None, openings).value
            assert bound <= mono.total_cost + TOL


def _many_learners(n: int) -> dict:
    """A cell where n robots each need their own information to place at the jig."""
    doc = {"cell": "learners", "locations": {"shelf": {"position": [0.3, 0, 0.1]},
                                             "jig": {"position": [0, 0.3, 0.1]},
                                             "out": {"position": [-0.3, 0, 0.1]}},
           "paths": {"a": {"between": ["shelf", "jig"]}, "b": {"between": ["jig", "out"]}},
           "parts": {"base": {"weight": 0.5, "at": "shelf"}, "ring": {"weight": 0.2, "at": "shelf"}},
           "products": {"p": {"host": "base", "add": ["ring"], "at": "jig"}},
           "goal": [{"kind": "p", "at": "out"}], "agents": {"worker": {"kind": "human",
                                                                      "strength": 10, "at": "out"}}}
    for i in range(n):
        doc["agents"][f"r{i}"] = {"kind": "robot", "payload": 3, "reach": 1.0,
                                  "base": {"position": [0, 0, 0]}, "at": "shelf",
                                  "reachability": {"shelf": 90, "jig": 80, "out": 50},
                                  "requires": {"place": {"jig": f"pose_{i}"}}}
    return doc


def test_more_learnable_items_than_the_case_split_still_give_a_bound():
    """Eight learnable (robot, item) pairs: once "no lower bound" and nothing proven; now a
    weaker sound bound (the items taken as free), at or below the plan found."""
    cell = parse_cell(_many_learners(8), "learners.yaml")
    state, units = initial_state(cell, 1), goal_units(cell, 1)
    plan = solve(cell, state, units, time_limit=30)
    assert plan.lower_bound is not None and plan.lower_bound <= plan.total_cost + TOL
    model = CostModel(cell)
    binding = bind_units(cell, state, units)
    task = build_task(cell, model, state, [(units[0], binding[0])])
    assert flow_bound(task, state, units).value <= plan.total_cost + TOL


def test_failed_here_overrides_a_pinned_range_term():
    """A pinned F_R = 0 must not send robot1 back to the pick that just failed there."""
    cell = load_cell(REPO / "domains" / "paper_cell")
    doc = json.loads(json.dumps(_paper_doc()))
    doc["pinned"].append({"agents": ["robot1"], "actions": ["pick"], "places": ["storage_1"],
                          "terms": {"F_R": 0}})
    cell = parse_cell(doc, "paper_cell.yaml")
    banned = frozenset({("robot1", "pick", "storage_1")})
    cost = CostModel(cell, banned=banned).cost("robot1", "pick", "base", "storage_1")
    assert math.isinf(cost.total) and cost.origin["F_R"] == "failed here at run time"
    lost = CostModel(cell, unavailable=frozenset({"robot1"})).cost("robot1", "pick", "base",
                                                                   "storage_1")
    assert math.isinf(lost.total) and lost.origin["F_R"] == "agent unavailable"
    plan = solve(cell, initial_state(cell, 1), goal_units(cell, 1), banned=banned, time_limit=30)
    assert not any(s.action == "pick" and s.args[0] == "robot1" and s.args[3] == "storage_1"
                   for s in plan.steps)


def _paper_doc() -> dict:
    import yaml

    return yaml.safe_load((REPO / "domains" / "paper_cell" / "cell.yaml").read_text())


@pytest.mark.parametrize("name", ["robot one", "robot/2", "arm*", "a#b", "x" * 129])
def test_validate_refuses_the_agent_ids_the_bus_refuses(name):
    """One rule for the names that become key chunks: `validate` says what `run` would."""
    from runtime.bus.keys import check_id
    from runtime.errors import ShopfloorError

    doc = _paper_doc()
    doc["agents"][name] = doc["agents"].pop("worker")
    with pytest.raises(CellError) as err:
        parse_cell(doc, "cell.yaml")
    with pytest.raises(ShopfloorError) as bus:
        check_id("agent", name)
    assert f"agents.{name}" in str(err.value)
    assert str(bus.value).split(": ", 1)[1] in str(err.value)


def test_a_single_robot_that_needs_information_names_the_missing_teacher():
    doc = _paper_doc()
    doc["agents"] = {"robot1": {"kind": "robot", "payload": 3.0, "reach": 1.5,
                                "base": {"position": [0.5, 0, 0]}, "at": "storage_1",
                                "reachability": {"storage_1": 96, "storage_2": 96,
                                                 "storage_3": 80, "workspace": 90},
                                "requires": {"place": {"workspace": "base_pose"}}}}
    doc.pop("pinned")
    cell = parse_cell(doc, "cell.yaml")
    with pytest.raises(NoPlanError) as err:
        solve(cell, initial_state(cell, 1), goal_units(cell, 1), time_limit=10)
    assert "robot1 needs base_pose to place base at workspace" in str(err.value)
    assert "the cell has none" in str(err.value)


def _constructed(cell, state, units, model=None):
    from runtime.planning.solve import _constructed as constructed

    model = model or CostModel(cell, knowledge=knowledge_of(state))
    binding = bind_units(cell, state, units)
    task = build_task(cell, model, state, [(u, binding[i]) for i, u in enumerate(units)])
    return constructed(cell, model, task, state, units, binding)


@pytest.mark.parametrize("name", ["paper_cell", "three_stage", "three_stage_taught",
                                  "five_agents", "heavy_line"])
def test_the_constructed_plan_is_valid_and_near_the_optimum(name):
    """The first plan in hand, built without a search: valid (it is validated like any plan)
    and, on the cells we know, within 10 % of the proven optimum."""
    cell = load_cell(REPO / "domains" / name)
    state, units = initial_state(cell, 3), goal_units(cell, 3)
    built = _constructed(cell, state, units)
    best = solve(cell, state, units, time_limit=60)
    assert built is not None and best.optimal
    assert best.total_cost - TOL <= built.total_cost <= 1.10 * best.total_cost


def test_a_plan_is_constructed_for_nearly_every_random_cell_that_has_one():
    """On cells nobody tuned it for: where the planner finds a plan, the construction has one
    too, in all but a few (measured: 83 of 85 on seeds 2000-2099)."""
    planned = built = 0
    for seed in range(3000, 3040):
        case = make_case(seed)
        cell, state, units, model = case.problem()
        try:
            solve(cell, state, units, time_limit=5, relaxation_first=True,
                  unavailable=model.unavailable, banned=model.banned)
        except PlanningError:  # no plan, or none in time: nothing to compare with
            continue
        planned += 1
        built += _constructed(cell, state, units, model) is not None
    assert planned >= 25 and built >= 0.9 * planned
