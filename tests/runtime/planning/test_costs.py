"""Each equation of the paper's Section IV, its edge cases, and the paper's Tables II and III."""

import math

import pytest

from runtime.cell.loader import load_cell
from runtime.planning import costs as c
from runtime.planning.costs import CostModel, cost_table

INF = math.inf


def test_strength_at_and_over_the_limit():
    assert c.strength_term(3.0, 3.0) == 0.0  # W_P = S_L is still liftable
    assert c.strength_term(3.0001, 3.0) == INF
    assert c.strength_criterion(1.5, 3.0) == pytest.approx(0.5)
    assert c.strength_criterion(3.0, 3.0) == 0.0


def test_information_level():
    assert c.information_term(None, []) == 0.0
    assert c.information_term("pose", {"pose"}) == 0.0
    assert c.information_term("pose", {"other"}) == INF


def test_range_uses_every_point():
    assert c.range_term([True, True]) == 0.0
    assert c.range_term([True, False, True]) == INF


@pytest.mark.parametrize("d, expected", [
    (100, 0.0), (60.0001, 0.0), (60, 0.4), (55.5, 0.445), (20.0001, 1 - 0.200001),
    (20, 5.0), (11.1, 100 / 11.1), (1, 100.0), (0, INF),
])
def test_reachability_regions(d, expected):
    assert c.reachability_term(d) == pytest.approx(expected)


def test_safety_robot_and_human():
    assert c.robot_safety(0.4, 55.5) == pytest.approx(1.4 * 0.555)
    assert c.human_safety(3.0, 0.1, 96) == pytest.approx(2.976)  # the paper's 2.976
    assert c.human_safety(0.0, 0.1, 0) == 0.0
    assert c.intersection_term(True, 3.0) == 3.0
    assert c.intersection_term(False, 3.0) == 0.0


@pytest.mark.parametrize("kinds, expected", [
    (["human"], 1.0), (["robot"], 1.0),
    (["human", "human"], 1.2), (["robot", "robot"], 2.0), (["human", "robot"], 1.6),
    (["human", "human", "human"], 1.2 ** 2), (["robot"] * 3, 4.0),
    (["human", "robot", "robot"], 1.6 ** 2),
])
def test_cooperation_level(kinds, expected):
    assert c.cooperation_level(kinds, 0.2, 1.0) == pytest.approx(expected)


def test_cooperation_level_needs_a_team():
    with pytest.raises(ValueError):
        c.cooperation_level([], 0.2, 1.0)


def test_totals_and_infinity():
    terms = {"F_S": 0, "F_I": 0, "F_R": 0, "R_R": 0.455, "C_I": 3.0, "C_S": 0.637}
    assert c.agent_total(terms) == pytest.approx(2.092)  # C_I counts inside C_S only
    assert c.agent_total({**terms, "F_I": INF}) == INF
    assert c.team_total(1.6, [1.637, 2.092]) == pytest.approx(2.9832)
    assert c.team_total(1.6, [1.637, INF]) == INF


@pytest.fixture(scope="module")
def paper():
    return load_cell("domains/paper_cell")


TABLE_II = {  # the paper's Table II (PICK/PLACE); robot2 at the workspace places once informed
    "robot1": {"storage_1": 1, "storage_2": INF, "storage_3": 10.09, "workspace": 2.092},
    "robot2": {"storage_1": INF, "storage_2": 1, "storage_3": INF, "workspace": 2.092},
    "worker": {"storage_1": 3.976, "storage_2": 3.976, "storage_3": 1.404, "workspace": 1.637},
}
TABLE_III = {
    "robot1": {"path_1": 1.637, "path_2": INF, "path_3": 10.09},
    "robot2": {"path_1": INF, "path_2": 1.637, "path_3": INF},
    "worker": {"path_1": 3.976, "path_2": 3.976, "path_3": 1.637},
}


def test_paper_tables_reproduced(paper):
    doc = cost_table(CostModel(paper))
    got = {(e["agent"], e["action"], e["place"]): e for e in doc["entries"]}
    for agent, row in TABLE_II.items():
        for place, want in row.items():
            for action in ("pick", "place"):
                e = got[(agent, action, place)]
                value = e["informed_total"]
                assert (value == "inf") if math.isinf(want) else value == pytest.approx(want), \
                    (agent, action, place)
    for agent, row in TABLE_III.items():
        for place, want in row.items():
            value = got[(agent, "move", place)]["total"]
            assert (value == "inf") if math.isinf(want) else value == pytest.approx(want)


def test_robot2_lacks_the_workspace_coordinate(paper):
    model = CostModel(paper)
    place = model.cost("robot2", "place", "ring", "workspace")
    assert place.total == INF and place.terms["F_I"] == INF
    assert place.informed_total == pytest.approx(2.092)
    informed = CostModel(paper, knowledge={"robot2": frozenset({"base_pose_at_workspace"})})
    assert informed.cost("robot2", "place", "ring", "workspace").total == pytest.approx(2.092)


def test_cooperative_cost_is_2_98(paper):
    team = CostModel(paper).team("worker", "robot2", "ring", "workspace")
    assert team.C_P == pytest.approx(1.6)
    assert round(team.total, 2) == 2.98
    assert team.members[1].terms["F_I"] == 0.0  # the human supplies the missing information


def test_pins_are_marked_and_computed_mode_ignores_them(paper):
    pinned = CostModel(paper).cost("robot1", "pick", "base", "storage_1")
    assert pinned.origin["C_S"] == "pinned" and pinned.terms["C_S"] == 0
    computed = CostModel(paper, computed=True).cost("robot1", "pick", "base", "storage_1")
    assert computed.origin["C_S"] == "computed"
    assert computed.terms["C_S"] == pytest.approx(1.4 * 0.96)  # (1 + C_K) * D / 100, D = 96


def test_human_intersection_and_dmax_come_from_geometry(paper):
    worker = CostModel(paper, computed=True).cost("worker", "pick", "base", "storage_1")
    assert worker.terms["C_I"] == paper.K_C  # storage_1 lies inside robot1's range
    assert worker.terms["C_S"] == pytest.approx((3 + 0.1) * 96 / 100)


def test_unavailable_agent_is_infeasible(paper):
    model = CostModel(paper, unavailable=frozenset({"robot1"}))
    assert model.cost("robot1", "pick", "base", "storage_1").total == INF


def test_strength_makes_heavy_parts_infeasible(paper):
    from dataclasses import replace

    heavy = replace(paper, parts={**paper.parts, "base": replace(paper.parts["base"], weight=25)})
    model = CostModel(heavy)
    assert model.cost("robot1", "pick", "base", "storage_1").terms["F_S"] == INF
    assert model.cost("worker", "pick", "base", "storage_1").terms["F_S"] == INF  # 23 kg limit
    assert model.cost("worker", "pick", "ring", "storage_2").terms["F_S"] == 0
