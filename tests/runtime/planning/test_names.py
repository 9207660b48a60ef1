"""Any name the cell schema accepts plans: the paper cell renamed, class by class, gives the
same optimal cost and the same allocation as the original (the independent reference)."""

import copy

import pytest
import yaml

from runtime.cell.actions import bindings
from runtime.cell.loader import load_cell
from runtime.errors import CellError
from runtime.planning.costs import CostModel
from runtime.planning.pddl import names_for
from runtime.planning.solve import solve
from runtime.planning.task import bind_units, build_task, goal_units, initial_state

PAPER = "domains/paper_cell/cell.yaml"

CLASSES = {
    "agent named like a product": {"worker": "finished_part"},
    # agents name bus keys: no spaces there (runtime.cell.ids); every other name may have them
    "names with spaces": {"storage_1": "storage 1", "robot1": "Robot-One", "path_3": "path 3",
                          "base_pose_at_workspace": "base pose"},
    "location named nothing": {"workspace": "nothing"},
    "part named none": {"ring": "none"},
    "mixed case, equal but for case": {"robot1": "Robot", "robot2": "robot", "base": "BASE"},
    "PDDL words and leading digits": {"path_1": "and", "storage_3": "at", "base": "object",
                                      "storage_2": "2nd storage", "worker": "agent"},
    "a part named like another kind's instance": {"ring": "base_1"},
}


def renamed(data: dict, names: dict[str, str]) -> dict:
    """The paper cell with every identifier in `names` renamed, references included."""
    r = lambda n: names.get(n, n)  # noqa: E731
    d = copy.deepcopy(data)
    for section in ("locations", "paths", "parts", "products", "agents"):
        d[section] = {r(k): v for k, v in d[section].items()}
    for p in d["paths"].values():
        p["between"] = [r(x) for x in p["between"]]
    for p in d["parts"].values():
        p["at"] = r(p["at"])
    for p in d["products"].values():
        p.update(host=r(p["host"]), add=[r(x) for x in p["add"]], at=r(p["at"]))
    for g in d["goal"]:
        g.update(kind=r(g["kind"]), at=r(g["at"]))
    for a in d["agents"].values():
        a["at"] = r(a["at"])
        a["reachability"] = {r(k): v for k, v in a.get("reachability", {}).items()}
        if "requires" in a:
            a["requires"] = {act: {r(k): r(v) for k, v in places.items()}
                             for act, places in a["requires"].items()}
        if not a["reachability"]:
            del a["reachability"]
    for pin in d.get("pinned", []):
        pin.update(agents=[r(x) for x in pin["agents"]], places=[r(x) for x in pin["places"]])
    return d


@pytest.fixture(scope="module")
def paper():
    data = yaml.safe_load(open(PAPER))
    cell = load_cell(PAPER)
    return data, solve(cell, initial_state(cell), goal_units(cell))


def allocation(plan, data: dict, names: dict[str, str]) -> set:
    """(action, agents, kind) of every step, in the original cell's names (`data`)."""
    agents = {names.get(a, a): a for a in data["agents"]}
    kinds = {names.get(k, k): k for k in (*data["parts"], *data["products"])}
    return {(s.action, tuple(agents[a] for a in s.agents), kinds[bindings(s.action, s.args)["?k"]])
            for s in plan.steps
            if s.action in ("pick", "place", "assemble", "cooperate")}


@pytest.mark.parametrize("case", CLASSES)
def test_renamed_cell_plans_like_the_original(paper, tmp_path, case):
    data, reference = paper
    names = CLASSES[case]
    path = tmp_path / "cell.yaml"
    path.write_text(yaml.safe_dump(renamed(data, names)))
    cell = load_cell(path)
    plan = solve(cell, initial_state(cell), goal_units(cell))
    assert plan.optimal
    assert plan.total_cost == pytest.approx(reference.total_cost, abs=1e-9)
    assert allocation(plan, data, names) == allocation(reference, data, {})


def test_identifiers_are_unique_lower_case_and_keep_safe_names(tmp_path, paper):
    data, _ = paper
    path = tmp_path / "cell.yaml"
    path.write_text(yaml.safe_dump(renamed(data, {**CLASSES["mixed case, equal but for case"],
                                                  "workspace": "nothing", "ring": "none"})))
    cell = load_cell(path)
    state, units = initial_state(cell), goal_units(cell)
    binding = bind_units(cell, state, units)
    task = build_task(cell, CostModel(cell), state, [(units[0], binding[0])])
    names = names_for(task)
    idents = list(names.ids.values())
    assert len(idents) == len(set(idents)) and all(i == i.lower() for i in idents)
    assert names.ids[("agent", "Robot")] != names.ids[("agent", "robot")]
    assert names.ids[("location", "nothing")] != "nothing"  # the empty hand's constant
    assert names.ids[("parttype", "none")] != "none"  # the "no information" constant
    assert names.ids[("location", "storage_1")] == "storage_1"  # safe names are kept


def test_a_part_named_like_a_generated_stage(tmp_path):
    """`gearbox_stage1` would be the kind of a housing with its gear on: a part of that name
    gets the name, the stage another one, and the plan is the original's."""
    data = yaml.safe_load(open("domains/three_stage/cell.yaml"))
    original = load_cell("domains/three_stage")
    reference = solve(original, initial_state(original), goal_units(original))
    names = {"gear": "gearbox_stage1"}
    path = tmp_path / "cell.yaml"
    path.write_text(yaml.safe_dump(renamed(data, names)))
    cell = load_cell(path)
    stage_kinds = [after for _, _, after in cell.products["gearbox"].stages()][:-1]
    assert "gearbox_stage1" in cell.parts and "gearbox_stage1" not in stage_kinds
    assert len(set(cell.kinds())) == len(cell.kinds())
    plan = solve(cell, initial_state(cell), goal_units(cell))
    assert plan.optimal and plan.total_cost == pytest.approx(reference.total_cost, abs=1e-9)
    assert allocation(plan, data, names) == allocation(reference, data, {})


@pytest.mark.parametrize("field, names", [
    ("parts.nothing", {"ring": "nothing"}),
    ("products.nothing", {"finished_part": "nothing"}),
    ("agents.robot2.requires.place.workspace", {"base_pose_at_workspace": "none"}),
    ("agents.robot1.knows", {"__knows": "none"}),
])
def test_the_two_reserved_names_are_refused_naming_the_field(tmp_path, paper, field, names):
    """`nothing` is the kind an empty hand carries and `none` the information every agent
    has: a cell that uses them otherwise is refused, exit 2, with the field."""
    data = renamed(paper[0], names)
    if "__knows" in names:
        data["agents"]["robot1"]["knows"] = [names["__knows"]]
    path = tmp_path / "cell.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(CellError) as err:
        load_cell(path)
    assert err.value.exit_code == 2 and err.value.field == field and "reserved" in str(err.value)
