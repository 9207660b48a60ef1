"""Closed-form IK of the Panda, checked against Pinocchio's forward kinematics.

Targets are poses of random configurations computed by Pinocchio; the solver must give back
the configuration itself among its solutions (same q7), and every solution it returns must
put the tool at the target within 1e-6 m and 1e-6 rad by Pinocchio's own FK.
"""

from __future__ import annotations

import numpy as np
import pytest

from runtime.errors import ShopfloorError
from runtime.robots import capability
from runtime.robots.kinematics import find_panda_urdf, load_robot
from runtime.robots.panda_ik import PandaIk, panda_ik_for


@pytest.fixture(scope="module")
def panda():
    return load_robot("panda")


def poses_of(arm, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tool positions and rotations of configurations, one Pinocchio FK call each."""
    poses = np.array([arm.fk(qi) for qi in q])
    return poses[:, :3, 3], poses[:, :3, :3]


def check_exact(arm, ik: PandaIk, q_true: np.ndarray) -> None:
    pos, rot = poses_of(arm, q_true)
    sol = ik.solve(pos, rot, q_true[:, 6])
    assert np.all((sol.q >= arm.lower) & (sol.q <= arm.upper))
    pos_err, rot_err = arm.pinocchio_errors(sol.q, pos[sol.rows], rot[sol.rows])
    assert pos_err.max() < 1e-6 and rot_err.max() < 1e-6
    # The configuration that made each pose is among that pose's solutions.
    same = np.abs(sol.q - q_true[sol.rows]).max(axis=1) < 1e-6
    assert set(sol.rows[same]) == set(range(len(q_true)))
    # The joint origins handed to the self-collision proxy are the arm's own.
    origins, _, _, _ = arm._chain(sol.q)
    assert np.allclose(sol.origins, origins, atol=1e-9)


def test_every_solution_matches_pinocchio_fk_and_the_true_one_is_found(panda):
    ik = panda_ik_for(panda)
    assert ik is not None
    q_true = panda.random_q(np.random.default_rng(5), 2000)
    check_exact(panda, ik, q_true)
    pos, rot = poses_of(panda, q_true)
    counts = np.bincount(ik.solve(pos, rot, q_true[:, 6]).rows, minlength=len(q_true))
    assert counts.max() > 1  # other branches (elbow side, shoulder flip) exist too


def test_one_q7_for_all_poses_and_unreachable_poses(panda):
    ik = panda_ik_for(panda)
    q_true = panda.random_q(np.random.default_rng(8), 500)
    q_true[:, 6] = 0.4
    pos, rot = poses_of(panda, q_true)
    sol = ik.solve(pos, rot, 0.4)
    assert set(sol.rows) == set(range(len(q_true)))
    far = pos + np.array([2.0, 0.0, 0.0])  # beyond the arm's reach
    assert ik.solve(far, rot, 0.4).rows.size == 0


def test_the_elbow_filter_never_drops_a_pose_that_has_a_solution(panda):
    ik = panda_ik_for(panda)
    rng = np.random.default_rng(2)
    q_true = panda.random_q(rng, 400)
    pos, rot = poses_of(panda, q_true)
    # In `elbow_possible` terms the turn that gives joint 7 the angle q7 at roll 0:
    tool_yaw = np.arctan2(panda.tip_rot[1, 0], panda.tip_rot[0, 0])
    turns = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    possible = ik.elbow_possible(pos, rot, turns)
    for m, turn in enumerate(turns):
        q7 = -tool_yaw - turn
        q7 -= 2 * np.pi * np.round(q7 / (2 * np.pi))
        if not panda.lower[6] <= q7 <= panda.upper[6]:
            continue
        rows = ik.solve(pos, rot, q7).rows
        assert np.all(possible[rows, m])
    assert not possible.all()  # it does drop some


def test_a_panda_with_other_lengths_and_limits_is_still_closed_form(tmp_path):
    text = find_panda_urdf().read_text()
    longer = text.replace('xyz="-0.0825 0.384 0"', 'xyz="-0.0825 0.42 0"')
    longer = longer.replace('lower="-3.0718" upper="-0.0698"', 'lower="-2.5" upper="-0.2"')
    assert longer.count("0.42") == 1
    urdf = tmp_path / "panda_long.urdf"
    urdf.write_text(longer)
    arm = load_robot(f"{urdf}#panda_hand_tcp")
    ik = panda_ik_for(arm)
    assert ik is not None and arm.lower[3] == -2.5
    check_exact(arm, ik, arm.random_q(np.random.default_rng(4), 500))


def test_other_arms_use_the_numerical_solver(tmp_path, panda):
    text = find_panda_urdf().read_text()
    # Joint 3 off the shoulder's axis: the ZYZ shoulder is gone.
    skewed = text.replace('xyz="0 -0.316 0"', 'xyz="0.03 -0.316 0"')
    urdf = tmp_path / "panda_skewed.urdf"
    urdf.write_text(skewed)
    arm = load_robot(f"{urdf}#panda_hand_tcp")
    assert "shoulder" in PandaIk.mismatch(arm)
    assert panda_ik_for(arm) is None
    params = capability.MapParams(resolution=0.2, directions=6)
    assert params.resolved(arm).solver == "numerical"
    assert params.resolved(panda).solver == "analytic"
    with pytest.raises(ShopfloorError, match="no closed-form IK"):
        capability.MapParams(solver="analytic").resolved(arm)


def test_the_closed_form_map_counts_only_pinocchio_checked_solutions(tmp_path, monkeypatch):
    monkeypatch.setenv("SHOPFLOOR_CACHE", str(tmp_path))
    cmap = capability.load_or_compute("panda", resolution=0.2, directions=12, progress=False,
                                      workers=1)
    meta = cmap.meta
    assert meta["params"]["solver"] == "analytic"
    assert meta["fk_checked"] >= cmap.index.sum() * 12 / 100  # one check per counted direction
    assert 0 < meta["fk_worst_error"] < capability.FK_TOL
