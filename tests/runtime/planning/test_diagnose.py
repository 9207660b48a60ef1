"""No plan: each shape of impossibility names its own cause, and a proven impossibility
(exit 3) is told apart from a plan not found in time (exit 6)."""

import copy

import pytest
import yaml

from runtime.cell.loader import load_cell
from runtime.errors import NoPlanError
from runtime.planning.solve import solve
from runtime.planning.task import goal_units, initial_state

PAPER = yaml.safe_load(open("domains/paper_cell/cell.yaml"))


def without_worker(d: dict) -> dict:
    del d["agents"]["worker"]
    d["pinned"] = [p for p in d["pinned"] if "worker" not in p["agents"]]
    return d


def goal_out_of_range(d: dict) -> dict:
    """No worker; robot2 already knows the pose; storage_3 moved beyond robot1's reach."""
    d = without_worker(d)
    d["agents"]["robot2"]["knows"] = ["base_pose_at_workspace"]
    d["locations"]["storage_3"]["position"] = [0.2, 1.5, 0.1]
    return d


def stage_too_heavy(d: dict) -> dict:
    """Base and ring each liftable; mounted together they weigh more than anyone can carry."""
    d["parts"]["base"]["weight"], d["parts"]["ring"]["weight"] = 2.9, 0.2
    d["agents"]["worker"]["strength"] = 3.0
    return d


CASES = {
    "goal out of every agent's range": (goal_out_of_range, frozenset(), [
        "storage_3 is out of every agent's range: no agent can place finished_part there",
        "robot1: out of range"]),
    "information no one can teach (worker lost)": (lambda d: d, frozenset({"worker"}), [
        "robot2 needs base_pose_at_workspace to mount ring at workspace, and no agent can "
        "teach it", "worker unavailable"]),
    "information no one can teach (no human)": (without_worker, frozenset(), [
        "no agent can teach it", "the cell has none"]),
    "a product stage too heavy for everyone": (stage_too_heavy, frozenset(), [
        "no agent can carry finished_part from workspace to storage_3: it weighs 3.1 kg "
        "(base 2.9 kg + ring 0.2 kg)", "3 kg (worker)"]),
}


@pytest.mark.parametrize("case", CASES)
def test_each_impossibility_names_its_cause(tmp_path, case):
    change, lost, wanted = CASES[case]
    path = tmp_path / "cell.yaml"
    path.write_text(yaml.safe_dump(change(copy.deepcopy(PAPER))))
    cell = load_cell(path)
    with pytest.raises(NoPlanError) as err:
        solve(cell, initial_state(cell), goal_units(cell), unavailable=lost)
    assert err.value.exit_code == 3
    for text in wanted:
        assert text in str(err.value)
    assert "the goal is unreachable from this state" not in str(err.value)


def test_the_causes_differ(tmp_path):
    messages = set()
    for change, lost, _ in CASES.values():
        path = tmp_path / "cell.yaml"
        path.write_text(yaml.safe_dump(change(copy.deepcopy(PAPER))))
        cell = load_cell(path)
        with pytest.raises(NoPlanError) as err:
            solve(cell, initial_state(cell), goal_units(cell), unavailable=lost)
        messages.add(str(err.value))
    assert len(messages) == len(CASES)
