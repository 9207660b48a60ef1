"""The paper cell with computed reachability: the capability maps reproduce the paper's regions.

Section V sets robot1's storage_1 in its best region, the workspace in its suitable region and
storage_3 in its unsuitable one, with storage_2 out of its reach; robot2 has storage_2 best,
the workspace suitable and storage_1/storage_3 out of reach. Here no D is entered: the cell
only places the bases and storages, and D comes from the Panda's URDF.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from runtime.cell.loader import load_cell
from runtime.cli import main as cli_main
from runtime.robots import capability

DOMAINS = Path(__file__).resolve().parents[3] / "domains"
RES, DIRS = 0.1, 20  # coarse map for speed; the regions hold at the default 0.05 m / 50 too

PAPER = {
    "robot1": {"storage_1": "best", "workspace": "suitable", "storage_3": "unsuitable",
               "storage_2": "unreachable"},
    "robot2": {"storage_2": "best", "workspace": "suitable", "storage_1": "unreachable",
               "storage_3": "unreachable"},
}


@pytest.fixture(scope="module", autouse=True)
def cache(tmp_path_factory):
    path = tmp_path_factory.getbasetemp() / "capability-cache"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SHOPFLOOR_CACHE", str(path))
        yield path


def d_at(cell, robot: str, place: str) -> np.ndarray:
    """D at every point of a place (a location, or all waypoints of a path) for one robot."""
    agent = cell.agents[robot]
    points = np.asarray(cell.place_points(place), dtype=float)
    return capability.reachability_for(agent.robot_model, agent.base_position, agent.base_rpy,
                                       points, resolution=RES, directions=DIRS, progress=False)


def test_both_cells_declare_computed_reachability():
    for name in ("paper_cell_computed", "paper_cell_computed_s3near"):
        cell = load_cell(DOMAINS / name)
        robots = [a for a in cell.agents.values() if a.is_robot]
        assert {a.name for a in robots} == {"robot1", "robot2"}
        assert all(a.computed_reachability and not a.reachability for a in robots)


@pytest.mark.slow
@pytest.mark.parametrize("robot", sorted(PAPER))
def test_locations_land_in_the_papers_regions(robot):
    cell = load_cell(DOMAINS / "paper_cell_computed")
    for place, region in PAPER[robot].items():
        d = d_at(cell, robot, place)[0]
        assert capability.region_of(d) == region, (robot, place, d)


@pytest.mark.slow
def test_each_robots_paths_stay_in_reach_and_the_others_do_not():
    cell = load_cell(DOMAINS / "paper_cell_computed")
    for robot, path in [("robot1", "path_1"), ("robot1", "path_3"), ("robot2", "path_2")]:
        assert np.all(d_at(cell, robot, path) > 0), (robot, path)
    for robot, path in [("robot1", "path_2"), ("robot2", "path_1"), ("robot2", "path_3")]:
        assert np.any(d_at(cell, robot, path) == 0), (robot, path)


@pytest.mark.slow
def test_moving_storage_3_near_robot1_makes_it_best():
    far = load_cell(DOMAINS / "paper_cell_computed")
    near = load_cell(DOMAINS / "paper_cell_computed_s3near")
    assert capability.region_of(d_at(near, "robot1", "storage_3")[0]) == "best"
    assert d_at(near, "robot2", "storage_3")[0] == 0
    assert np.all(d_at(near, "robot1", "path_3") > 0)
    for robot, places in PAPER.items():
        for place in places:
            if place != "storage_3":
                assert d_at(near, robot, place)[0] == d_at(far, robot, place)[0]


@pytest.mark.slow
def test_cli_reports_d_per_place_of_a_cell(capsys):
    code = cli_main(["capability", str(DOMAINS / "paper_cell_computed"), "--resolution",
                     str(RES), "--directions", str(DIRS), "--json", "--quiet"])
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert out["cell"] == "paper_cell_computed"
    by_agent = {r["agent"]: r for r in out["robots"]}
    for robot, places in PAPER.items():
        for place, region in places.items():
            assert by_agent[robot]["places"][place]["region"] == region
