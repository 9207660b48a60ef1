"""Kinematics of the Panda from its URDF: batched NumPy FK/IK checked against Pinocchio."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from runtime.errors import ShopfloorError
from runtime.robots.kinematics import IkSettings, find_panda_urdf, load_robot, log3_batch


@pytest.fixture(scope="module")
def panda():
    return load_robot("panda")


def test_panda_urdf_is_found_and_fingers_are_locked(panda):
    assert find_panda_urdf().name == "panda.urdf"
    assert panda.dof == 7  # 9 in the URDF: the two finger joints are locked
    assert panda.tip == "panda_hand_tcp"
    assert np.all(panda.lower < panda.upper)


def test_batched_fk_matches_pinocchio(panda):
    rng = np.random.default_rng(7)
    q = panda.random_q(rng, 50)
    batched = panda.fk_batch(q)
    for qi, pose in zip(q, batched, strict=True):
        assert np.allclose(pose, panda.fk(qi), atol=1e-9)


def test_log3_inverts_pinocchio_exp(panda):
    rng = np.random.default_rng(3)
    vectors = rng.normal(size=(40, 3))
    vectors *= (rng.uniform(0, np.pi - 1e-3, 40) / np.linalg.norm(vectors, axis=1))[:, None]
    vectors[0] = [0.0, 0.0, np.pi]  # exactly half a turn: the axis comes from R + I
    rots = np.array([pin.exp3(v) for v in vectors])
    back = log3_batch(rots)
    for v, w in zip(vectors, back, strict=True):
        assert np.allclose(pin.exp3(w), pin.exp3(v), atol=1e-9)


def test_ik_solves_poses_the_arm_can_take_and_fk_confirms_them(panda):
    rng = np.random.default_rng(11)
    q_true = panda.random_q(rng, 300)
    q_true = q_true[panda.collision_free(q_true)]
    targets = panda.fk_batch(q_true)
    settings = IkSettings()
    result = panda.solve_ik(targets[:, :3, 3], targets[:, :3, :3], settings=settings, rng=rng)
    # Numerical IK with a handful of restarts: most reachable poses, not necessarily all.
    assert result.success.mean() > 0.8
    for i in np.flatnonzero(result.success):
        assert np.all(result.q[i] >= panda.lower - 1e-12)
        assert np.all(result.q[i] <= panda.upper + 1e-12)
        pose = panda.fk(result.q[i])  # Pinocchio, not the batched chain that IK used
        assert np.linalg.norm(pose[:3, 3] - targets[i, :3, 3]) <= settings.pos_tol
        angle = np.linalg.norm(pin.log3(targets[i, :3, :3] @ pose[:3, :3].T))
        assert angle <= settings.rot_tol


def test_ik_fails_beyond_reach(panda):
    rng = np.random.default_rng(5)
    direction = rng.normal(size=(50, 3))
    direction /= np.linalg.norm(direction, axis=1)[:, None]
    far = panda.reach_center() + direction * (panda.max_reach() + 0.05)
    rots = np.tile(np.eye(3), (50, 1, 1))
    result = panda.solve_ik(far, rots, rng=rng)
    assert not result.success.any()
    assert np.all(result.pos_err > 0.04)


def test_reach_bounds_follow_link_lengths(panda):
    # Shoulder-elbow and elbow-wrist offsets of the Panda's URDF, plus the flange offset.
    upper_arm = np.hypot(0.316, 0.0825)
    forearm = np.hypot(0.384, 0.0825)
    assert panda.arm_reach() == pytest.approx(upper_arm + forearm + 0.088, abs=0.012)
    assert panda.wrist_offset() == pytest.approx(0.107 + 0.1034, abs=1e-9)


def test_self_collision_proxy_rejects_tool_in_base(panda):
    rng = np.random.default_rng(2)
    q = panda.random_q(rng, 4000)
    pos = panda.fk_batch(q)[:, :3, 3]
    in_column = (np.hypot(pos[:, 0], pos[:, 1]) < 0.05) & (pos[:, 2] < 0.3)
    assert in_column.any()
    assert not panda.collision_free(q[in_column]).any()
    assert panda.collision_free(q).mean() > 0.9


def test_unknown_robot_is_a_user_error(tmp_path):
    with pytest.raises(ShopfloorError):
        load_robot("no-such-robot")
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'/>")
    with pytest.raises(ShopfloorError):
        load_robot(str(bad))


def test_any_serial_urdf_with_a_named_tool_frame():
    # The UR5 from example-robot-data: 6 joints, tool frame tool0, a different geometry.
    urdf = find_panda_urdf().parents[2] / "ur_description" / "urdf" / "ur5_robot.urdf"
    ur5 = load_robot(f"{urdf}#tool0")
    assert (ur5.name, ur5.dof, ur5.tip) == ("ur5_robot", 6, "tool0")
    rng = np.random.default_rng(4)
    q = ur5.random_q(rng, 40)
    for qi, pose in zip(q, ur5.fk_batch(q), strict=True):
        assert np.allclose(pose, ur5.fk(qi), atol=1e-9)
    targets = ur5.fk_batch(q[ur5.collision_free(q)])
    result = ur5.solve_ik(targets[:, :3, 3], targets[:, :3, :3], rng=rng)
    assert result.success.any()
    for i in np.flatnonzero(result.success):
        assert np.linalg.norm(ur5.fk(result.q[i])[:3, 3] - targets[i, :3, 3]) <= 1e-3
    with pytest.raises(ShopfloorError):
        load_robot(f"{urdf}#no_such_frame")
