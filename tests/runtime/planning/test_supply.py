"""Several supply locations for one part kind: the plan takes each part from the cheaper
source, whichever is listed first, and still proves its cost optimal."""

import copy
import json

import pytest
import yaml

from runtime.cell.loader import parse_cell
from runtime.cli import main
from runtime.errors import CellError
from runtime.planning.solve import solve
from runtime.planning.task import goal_units, initial_state

PAPER = yaml.safe_load(open("domains/paper_cell/cell.yaml"))


def _cell(kind: str, at: list[str], cheap: str):
    """The paper cell with a second shelf for `kind`: storage_4 for rings (robot2's side),
    storage_5 for bases (robot1's side); `cheap` says which of the two shelves is the cheaper
    one (a pin makes the new shelf cost less than the old one, or the equations cost more)."""
    data = copy.deepcopy(PAPER)
    new, robot, old_path = (("storage_4", "robot2", "path_2") if kind == "ring"
                            else ("storage_5", "robot1", "path_1"))
    data["locations"]["storage_4"] = {"position": [1.0, 0.5, 0.1]}
    data["locations"]["storage_5"] = {"position": [-0.3, -0.5, 0.1]}
    data["paths"]["path_4"] = {"between": ["storage_4", "workspace"]}
    data["paths"]["path_5"] = {"between": ["storage_5", "workspace"]}
    data["agents"]["robot1"]["reachability"].update(storage_5=40, path_5=40)
    data["agents"]["robot2"]["reachability"].update(storage_4=40, path_4=40)
    if cheap == "new":
        data["pinned"] += [
            {"agents": [robot], "actions": ["pick", "place"], "places": [new],
             "terms": {"R_R": 0, "C_S": 0}},
            {"agents": [robot], "actions": ["move"], "places": [f"path_{new[-1]}"],
             "terms": {"R_R": 0, "C_S": 0}}]
    assert old_path in data["paths"]
    data["parts"][kind]["at"] = at if len(at) > 1 else at[0]
    return parse_cell(data, f"{kind}-{'-'.join(at)}.yaml")


def _plan(cell, cycles):
    return solve(cell, initial_state(cell, cycles), goal_units(cell, cycles), time_limit=30)


def _sources(cell, plan, kind):
    """Where the plan picks up the parts of raw `kind` it takes from a shelf."""
    shelves = set(cell.parts[kind].supply)
    return {st.args[3] for st in plan.steps
            if st.action == "pick" and st.args[2] == kind and st.args[3] in shelves}


@pytest.mark.parametrize("kind, new, old", [("ring", "storage_4", "storage_2"),
                                            ("base", "storage_5", "storage_1")])
@pytest.mark.parametrize("cheap", ["new", "old"])
def test_the_plan_takes_parts_from_the_cheaper_source(kind, new, old, cheap):
    alone = {place: _plan(_cell(kind, [place], cheap), 1).total_cost for place in (new, old)}
    assert alone[new] != pytest.approx(alone[old])  # a choice that matters
    best = min(alone, key=alone.get)
    for order in ([new, old], [old, new]):  # listed first or not
        cell = _cell(kind, order, cheap)
        plan = _plan(cell, 1)
        assert plan.total_cost == pytest.approx(alone[best], abs=1e-9)
        assert plan.optimal, plan.detail
        assert _sources(cell, plan, kind) == {best}
        # Over two cycles the plan may take from both (an arm next to one shelf at the start);
        # it costs no more than the better shelf alone, and the flow bound proves it.
        two = _plan(cell, 2)
        assert two.optimal, two.detail
        assert two.total_cost <= _plan(_cell(kind, [best], cheap), 2).total_cost + 1e-9


def test_parts_are_supplied_count_per_cycle_at_each_place():
    cell = _cell("ring", ["storage_2", "storage_4"], "old")
    state = initial_state(cell, 3)
    rings = [a[2] for a in state if a[0] == "at" and a[1].startswith("ring_")]
    assert sorted(rings) == ["storage_2"] * 3 + ["storage_4"] * 3


def test_validate_and_costs_name_every_source(tmp_path, capsys):
    data = copy.deepcopy(PAPER)
    data["locations"]["storage_4"] = {"position": [1.0, 0.5, 0.1]}
    data["agents"]["robot2"]["reachability"]["storage_4"] = 40
    data["parts"]["ring"]["at"] = ["storage_4", "storage_2"]
    path = str(tmp_path / "cell.yaml")
    with open(path, "w") as f:
        yaml.safe_dump(data, f)
    assert main(["validate", path, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["supply"]["ring"] == ["storage_4", "storage_2"]
    assert main(["costs", path, "--kind", "ring", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["from"] == ["storage_4", "storage_2"]
    assert main(["costs", path, "--kind", "ring"]) == 0
    assert "for part kind ring (from storage_4 or storage_2)" in capsys.readouterr().out


@pytest.mark.parametrize("at, problem", [([], "got an empty list"),
                                         (["storage_2", "storage_2"], "'storage_2' is listed twice"),
                                         (["storage_2", "nowhere"], "unknown location 'nowhere'")])
def test_bad_supply_lists_are_refused(at, problem):
    data = copy.deepcopy(PAPER)
    data["parts"]["ring"]["at"] = at
    with pytest.raises(CellError) as err:
        parse_cell(data, "x.yaml")
    assert "parts.ring.at" in str(err.value) and problem in str(err.value)
