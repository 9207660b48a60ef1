"""Obstacles in capability maps: the cell's solids and the other robots, checked with coal.

The shelf cell (domains/paper_cell_computed_shelf) is the s3near cell with a shelf board over
storage_3: without the board robot1 carries the finished parts there (its best region), with
it the place is unsuitable for robot1 and the worker carries them. Nothing else differs, so a
change of D, costs and plan comes from the board alone.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from runtime.cell.loader import load_cell, parse_cell
from runtime.cli import main as cli_main
from runtime.cli._common import open_cell
from runtime.errors import CellError
from runtime.planning.solve import solve
from runtime.planning.task import goal_units, initial_state
from runtime.robots import capability
from runtime.robots.kinematics import load_robot
from runtime.robots.obstacles import ObstacleChecker, solids_for

DOMAINS = Path(__file__).resolve().parents[3] / "domains"
SHELF = DOMAINS / "paper_cell_computed_shelf"
NEAR = DOMAINS / "paper_cell_computed_s3near"
RES, DIRS = 0.1, 20  # coarse maps for the map-level tests


@pytest.fixture(scope="module", autouse=True)
def cache(tmp_path_factory):
    path = tmp_path_factory.getbasetemp() / "capability-cache"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SHOPFLOOR_CACHE", str(path))
        yield path


def cell_with(obstacles: dict):
    data = yaml.safe_load(NEAR.joinpath("cell.yaml").read_text())
    data["obstacles"] = obstacles
    return parse_cell(data, str(NEAR / "cell.yaml"))


def test_obstacles_are_read_and_bad_ones_named():
    cell = load_cell(SHELF)
    shelf = cell.obstacles["shelf"]
    assert shelf.shape == "box" and shelf.size == (0.5, 0.5, 0.03)
    assert shelf.position == (0.0, 0.40, 0.19)
    bad = [
        ({"a": {"box": [1, 1], "position": [0, 0, 0]}}, "obstacles.a.box", "expected [x, y, z]"),
        ({"a": {"box": [1, 1, 1], "sphere": 1, "position": [0, 0, 0]}}, "obstacles.a",
         "exactly one shape"),
        ({"a": {"cylinder": [0.1, -1], "position": [0, 0, 0]}}, "obstacles.a.cylinder",
         "positive"),
        ({"a": {"mesh": "nothing.stl", "position": [0, 0, 0]}}, "obstacles.a.mesh",
         "no such file"),
        ({"a": {"sphere": 0.1}}, "obstacles.a", "position"),
    ]
    for obstacles, field, problem in bad:
        with pytest.raises(CellError) as err:
            cell_with(obstacles)
        assert field in str(err.value) and problem in str(err.value), str(err.value)


def test_other_robots_are_obstacles_in_the_base_frame():
    cell = load_cell(SHELF)
    solids = solids_for(cell, cell.agents["robot1"])
    owners = [s.owner for s in solids]
    assert owners[0] == "shelf" and set(owners) == {"shelf", "robot2"}
    # robot2's base link stands 1.44 m ahead of robot1; seen from robot2 robot1 is 1.44 m
    # ahead too (robot2 faces robot1).
    base2 = next(s for s in solids if s.owner == "robot2")
    assert np.isclose(base2.translation[0], 1.44, atol=0.1)
    seen = next(s for s in solids_for(cell, cell.agents["robot2"]) if s.owner == "robot1")
    assert np.isclose(seen.translation[0], 1.44, atol=0.1)
    # Parked 1.44 m away robot2 is out of robot1's way; 0.9 m away it blocks an arm stretched
    # towards it at its hand's height.
    arm = load_robot("panda")
    stretched = np.array([0.0, 1.0, 0.0, -0.3, 0.0, 1.7, 0.0])
    assert not ObstacleChecker(arm, solids).blockers(stretched)
    data = yaml.safe_load(SHELF.joinpath("cell.yaml").read_text())
    data["agents"]["robot2"]["base"]["position"] = [0.9, 0.0, 0.0]
    close = parse_cell(data, str(SHELF / "cell.yaml"))
    assert ObstacleChecker(arm, solids_for(close, close.agents["robot1"])).blockers(
        stretched) == {"robot2"}


def test_the_fast_checks_agree_with_coal():
    cell = cell_with({"board": {"box": [0.5, 0.5, 0.03], "position": [0.0, 0.40, 0.19]},
                      "post": {"cylinder": [0.05, 0.8], "position": [0.4, -0.2, 0.4],
                               "rpy": [0.3, 0.0, 0.0]}})
    arm = load_robot("panda")
    checker = ObstacleChecker(arm, solids_for(cell, cell.agents["robot1"]))
    q = arm.random_q(np.random.default_rng(12), 1500)
    truth = np.array([checker.collides(x) for x in q])  # coal on every pair
    assert 0.05 < truth.mean() < 0.95
    line = checker.polyline(*arm.origins_and_tip(q))
    free = checker.first_free(np.arange(len(q)), q, line)  # broad phase, boxes, then coal
    assert np.array_equal(free, ~truth)
    rot, pos = arm.joint_frames(q)
    pairs = checker.overlapping_pairs(rot, pos, checker.near(line))
    sure = checker.surely_colliding(rot, pos, pairs)
    assert sure.any() and not np.any(sure & ~truth)


def test_a_shelf_lowers_d_under_it_names_itself_and_keys_its_own_cache():
    near, shelf = load_cell(NEAR), load_cell(SHELF)
    agent = shelf.agents["robot1"]
    point = np.array([shelf.locations["storage_3"].position])
    pose = ("panda", agent.base_position, agent.base_rpy, point)
    opts = dict(resolution=RES, directions=DIRS, progress=False)
    alone = capability.reachability_for(*pose, **opts)[0]
    among_robot2 = capability.reachability_for(*pose, solids=solids_for(near, agent), **opts)[0]
    among_all = capability.reachability_for(*pose, solids=solids_for(shelf, agent), **opts)[0]
    assert capability.region_of(alone) == "best" and among_robot2 == alone
    assert capability.region_of(among_all) == "unsuitable"
    params = capability.MapParams(RES, DIRS)
    paths = {capability.cache_path(load_robot("panda"), params, s)
             for s in ((), solids_for(near, agent), solids_for(shelf, agent))}
    assert len(paths) == 3
    base_point = capability.to_base_frame(agent.base_position, agent.base_rpy, point)
    assert capability.blockers_at("panda", params, solids_for(shelf, agent),
                                  base_point) == [{"shelf"}]


def test_the_numerical_solver_keeps_clear_of_obstacles_too():
    shelf = load_cell(SHELF)
    agent = shelf.agents["robot1"]
    params = capability.MapParams(resolution=0.2, directions=12, solver="numerical")
    solids = solids_for(shelf, agent)
    alone = capability.compute("panda", params, progress=False, workers=1)
    among = capability.compute("panda", params, progress=False, workers=1, solids=solids)
    point = capability.to_base_frame(agent.base_position, agent.base_rpy,
                                     [shelf.locations["storage_3"].position])
    assert among.meta["params"]["solver"] == "numerical"
    assert among.index_at(point)[0] < alone.index_at(point)[0]


@pytest.mark.slow
def test_cli_reports_and_draws_the_obstacles(tmp_path, capsys):
    png = tmp_path / "shelf.png"
    code = cli_main(["capability", str(SHELF), "--resolution", str(RES), "--directions",
                     str(DIRS), "--json", "--quiet", "--plot", str(png)])
    assert code == 0
    out = {r["agent"]: r for r in json.loads(capsys.readouterr().out)["robots"]}
    assert out["robot1"]["obstacles"] == ["robot2", "shelf"]
    assert out["robot1"]["voxels_lowered"] > 0
    assert out["robot1"]["places"]["storage_3"]["region"] == "unsuitable"
    assert png.stat().st_size > 10_000


@pytest.fixture(scope="module")
def plans():
    """Both cells opened as the CLI opens them (default maps) and planned."""
    out = {}
    for path in (NEAR, SHELF):
        cell = open_cell(path)
        out[path.name] = (cell, solve(cell, initial_state(cell, 2), goal_units(cell, 2)))
    return out


def carriers(plan, kind):
    return {s.agents[0] for s in plan.steps if s.action == "pick" and s.args[2] == kind}


@pytest.mark.slow
def test_the_shelf_moves_the_finished_parts_from_robot1_to_the_worker(plans):
    _, free = plans[NEAR.name]
    cell, blocked = plans[SHELF.name]
    assert free.optimal and blocked.optimal
    assert carriers(free, "finished_part") == {"robot1"}
    assert carriers(blocked, "finished_part") == {"worker"}
    assert carriers(blocked, "base") == {"robot1"}  # the rest of the allocation stays
    d = cell.agents["robot1"].mapped_reachability["storage_3"][0]
    assert capability.region_of(d) == "unsuitable"
    assert cell.agents["robot1"].lowered_by["storage_3"] == ("shelf",)


@pytest.mark.slow
def test_costs_name_the_shelf_as_the_origin_of_the_lower_d(plans, capsys):
    assert cli_main(["costs", str(SHELF), "--computed", "--json"]) == 0
    entries = json.loads(capsys.readouterr().out)["entries"]
    by = {(e["agent"], e["action"], e["place"]): e for e in entries}
    for action in ("pick", "place"):
        source = by[("robot1", action, "storage_3")]["D"]["source"]
        assert source == "capability map, lowered by shelf"
    assert by[("robot1", "pick", "storage_1")]["D"]["source"] == "capability map"
    assert by[("robot2", "pick", "storage_2")]["D"]["source"] == "capability map"
