"""Closed-form inverse kinematics of the Franka Panda, vectorised over batches of tool poses.

The Panda has seven joints, so a tool pose leaves one degree of freedom; as in He & Liu (2021,
"Analytical inverse kinematics for Franka Emika Panda") the last joint q7 is that free
parameter. Once q7 is fixed the rest follows from geometry, without iteration:

1. q7 and the tool pose give the frame of joint 6 and the wrist point W (joint 6's origin).
2. The shoulder S (joint 2's origin) and W are a fixed distance apart for a given elbow
   angle q4: |W - S|^2 = K + a cos q4 + b sin q4 gives up to two q4.
3. The forearm axis (joint 5's) must make the angle with W -> S that q4 implies; the axis
   turns with q6 about joint 6, which gives up to two q6.
4. Two directions (W - S and the forearm axis) are now known both in the world and in the
   frame of joint 3: they fix that frame's rotation, which is Rz(q1) Ry(q2) Rz(q3) for the
   Panda, a ZYZ Euler triple with two solutions (q2 and -q2).
5. q5 is what is left of the rotation between frames 4 and 6.

So one pose and q7 give up to 8 candidates; joint limits usually leave 2 to 4. Every length
and joint placement is read from the Pinocchio model of the URDF, and the model is checked to
have the Panda's structure (which joints intersect, which axes are perpendicular), so a Panda
URDF with other limits or link lengths still gets closed-form IK; anything else does not.
Solutions are exact up to rounding; callers check them with forward kinematics anyway.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime.robots.kinematics import KinematicChain, apply_fixed, times_fixed

_TOL = 1e-9  # structure checks on the model's placements
_EZ = np.array([0.0, 0.0, 1.0])


def _rot_z(angle: np.ndarray) -> np.ndarray:
    """Rotations (B,3,3) about z by `angle` (B,)."""
    return _rot_z_cs(np.cos(angle), np.sin(angle))


def _rot_z_cs(c: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Rotations (B,3,3) about z from their cosines and sines (B,)."""
    out = np.zeros((len(c), 3, 3))
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = c, -s, s, c
    out[:, 2, 2] = 1.0
    return out


def _turn_z(c: np.ndarray, s: np.ndarray, vec: np.ndarray) -> np.ndarray:
    """Rz(angle) @ vec (B,3) for one vector, given the angles' cosines and sines (B,)."""
    return np.stack([c * vec[0] - s * vec[1], s * vec[0] + c * vec[1],
                     np.full_like(c, vec[2])], axis=1)


def _cos_sin_roots(a: np.ndarray, b: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Both x with a cos x + b sin x = rhs, as (B,2); NaN where there is none."""
    r = np.hypot(a, b)
    ratio = rhs / np.where(r > 1e-12, r, np.nan)
    spread = np.arccos(np.where(np.abs(ratio) <= 1.0, ratio, np.nan))
    base = np.arctan2(b, a)
    return np.stack([base + spread, base - spread], axis=1)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _triad(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """Orthonormal frames (B,3,3) whose x is along `first` and whose xy-plane holds `second`."""
    e1 = _unit(first)
    e2 = _unit(second - np.sum(second * e1, axis=-1, keepdims=True) * e1)
    return np.stack([e1, e2, np.cross(e1, e2)], axis=-1)


@dataclass
class Solutions:
    """Closed-form solutions of a batch of poses, several per pose or none."""

    rows: np.ndarray  # (K,) index of each solution's pose in the batch
    q: np.ndarray  # (K,7) joint angles
    origins: np.ndarray  # (K,7,3) joint origins, base frame (for the self-collision proxy)


class PandaIk:
    """Closed-form IK for a chain with the Panda's structure (see the module docstring)."""

    def __init__(self, chain: KinematicChain) -> None:
        problem = self.mismatch(chain)
        if problem:
            raise ValueError(f"{chain.urdf}: not a Panda-like chain ({problem})")
        self.chain = chain
        self.lower, self.upper = chain.lower, chain.upper
        t, j = chain.joint_trans, chain.joint_rot
        self.shoulder = t[0]  # joint 1 origin = joint 2 origin
        self.j4, self.j5, self.j6, self.j7 = j[3], j[4], j[5], j[6]
        self.t4, self.t5, self.t7 = t[3], t[4], t[6]
        # Shoulder in joint 3's frame: on that joint's axis, so q3 does not move it.
        self.shoulder_3 = -(j[2].T @ t[2])
        self.elbow_from_shoulder = t[3] - self.shoulder_3  # joint 4's origin, frame 3
        # |W - S|^2 = k + a cos q4 + b sin q4 (W - S = elbow + J4 Rz(q4) t5, frame 3).
        e = j[3].T @ self.elbow_from_shoulder
        self.k4 = float(self.elbow_from_shoulder @ self.elbow_from_shoulder + t[4] @ t[4])
        self.a4 = float(2.0 * (e[0] * t[4][0] + e[1] * t[4][1]))
        self.b4 = float(2.0 * (e[1] * t[4][0] - e[0] * t[4][1]))
        self.z5_in_6 = j[5].T @ _EZ  # joint 5's axis seen from frame 6 at q6 = 0
        self.tip_rot, self.tip_trans = chain.tip_rot, chain.tip_trans
        # Range of |W - S|^2 over the elbow's limits, sampled finely and widened a little
        # (it only decides which poses are worth solving).
        q4 = np.linspace(self.lower[3], self.upper[3], 4097)
        dist2 = self.k4 + self.a4 * np.cos(q4) + self.b4 * np.sin(q4)
        self.wrist_dist2 = (float(dist2.min()) - 1e-4, float(dist2.max()) + 1e-4)
        self.wrist_offset = j[6].T @ t[6]  # joint 7's origin from frame 6, before q7 turns it

    @staticmethod
    def mismatch(chain: KinematicChain) -> str:
        """Why the chain lacks the Panda's structure, or "" when it has it."""
        if chain.dof != 7 or np.any(chain.kinds != 0):
            return "not seven revolute joints"
        if not np.allclose(chain.axes, _EZ, atol=_TOL):
            return "joint axes are not the joint frames' z"
        t, j = chain.joint_trans, chain.joint_rot
        if not np.allclose(j[0], np.eye(3), atol=_TOL):
            return "joint 1 is turned against the base"
        if np.linalg.norm(t[1]) > _TOL or np.linalg.norm(t[5]) > _TOL:
            return "joints 1-2 or 5-6 do not intersect"
        if abs(t[0][0]) > _TOL or abs(t[0][1]) > _TOL:
            return "joint 2 is not on joint 1's axis"
        if not np.allclose(j[1] @ j[2], np.eye(3), atol=_TOL) or not np.allclose(
            j[1] @ _EZ, [0.0, 1.0, 0.0], atol=_TOL
        ):
            return "joints 1-3 are not a ZYZ wrist"
        if np.linalg.norm(np.cross(j[2].T @ t[2], _EZ)) > _TOL:
            return "joint 3's axis does not pass through the shoulder"
        if abs((j[5].T @ _EZ)[2]) > _TOL:
            return "joints 5 and 6 are not perpendicular"
        if abs(t[6][2]) > _TOL or abs((j[6] @ _EZ) @ t[6]) > _TOL:
            return "joint 7 is not offset perpendicular to its axis"
        if not np.allclose(chain.tip_rot @ _EZ, _EZ, atol=_TOL) or np.linalg.norm(
            chain.tip_trans[:2]
        ) > _TOL:
            return "the tool frame is not on joint 7's axis"
        return ""

    def elbow_possible(self, pos: np.ndarray, rot: np.ndarray, turns: np.ndarray) -> np.ndarray:
        """(B, M) bool: whether some elbow angle within its limits puts the wrist at the
        distance from the shoulder that tool pose b and wrist turn m need.

        The turn is the angle about the tool axis from the frame `rot` to joint 6's frame
        (turn = roll - tool yaw - q7; see `solve`). A cheap filter before `solve`.
        """
        # Joint 7's origin is fixed by the pose; the wrist circles it as the turn changes.
        d = pos - rot[:, :, 2] * self.tip_trans[2] - self.shoulder
        dx, dy, dz = (np.einsum("bi,bi->b", d, rot[:, :, k]) for k in range(3))
        w = self.wrist_offset
        c, s = np.cos(turns)[None], np.sin(turns)[None]
        along = (c * (w[0] * dx + w[1] * dy)[:, None] + s * (w[0] * dy - w[1] * dx)[:, None]
                 + (w[2] * dz)[:, None])
        dist2 = (np.sum(d * d, axis=1) + w @ w)[:, None] - 2.0 * along
        return (dist2 >= self.wrist_dist2[0]) & (dist2 <= self.wrist_dist2[1])

    def solve(self, pos: np.ndarray, rot: np.ndarray, q7: float | np.ndarray) -> Solutions:
        """Every solution within the joint limits for tool poses (B,3), (B,3,3) and q7.

        q7 is one angle for all poses or one per pose (B,), inside its limits.
        """
        count = len(pos)
        q7 = np.broadcast_to(np.asarray(q7, dtype=float), (count,))
        rot7 = times_fixed(rot, self.tip_rot.T)
        p7 = pos - apply_fixed(rot7, self.tip_trans)
        # Frame 6 = frame 7 turned back by q7 about its axis, then by joint 7's placement.
        if np.all(q7 == q7[0]):
            rot6 = times_fixed(rot7, _rot_z(-q7[:1])[0] @ self.j7.T)
        else:
            rot6 = rot7 @ _rot_z(-q7) @ self.j7.T
        wrist = p7 - apply_fixed(rot6, self.t7)
        to_wrist = wrist - self.shoulder
        dist2 = np.sum(to_wrist * to_wrist, axis=1)

        # Step 2: elbow q4 from the shoulder-wrist distance.
        q4 = _cos_sin_roots(np.full(count, self.a4), np.full(count, self.b4), dist2 - self.k4)
        rows, q4 = self._within(q4, 3)
        c4, s4 = np.cos(q4), np.sin(q4)
        # W - S and joint 5's axis in frame 3 (both fixed by q4).
        u = self.elbow_from_shoulder + _turn_z(c4, s4, self.t5) @ self.j4.T
        v = _turn_z(c4, s4, self.j5 @ _EZ) @ self.j4.T

        # Step 3: q6 from the angle between the forearm axis and W -> S.
        back = np.einsum("bji,bj->bi", rot6[rows], -to_wrist[rows])  # S - W in frame 6
        g = self.z5_in_6
        target = -np.sum(u * v, axis=1)
        a = g[0] * back[:, 0] + g[1] * back[:, 1]
        b = g[1] * back[:, 0] - g[0] * back[:, 1]
        q6 = _cos_sin_roots(a, b, target - g[2] * back[:, 2])
        pick, q6 = self._within(q6, 5)
        rows, q4, c4, s4, u, v = rows[pick], q4[pick], c4[pick], s4[pick], u[pick], v[pick]
        rot6 = rot6[rows]
        c6, s6 = np.cos(q6), np.sin(q6)
        z5 = np.einsum("bij,bj->bi", rot6, _turn_z(c6, -s6, g))

        # Step 4: frame 3's rotation from two directions, then its ZYZ angles (two branches,
        # the same rotation, so the same q5).
        rot3 = _triad(to_wrist[rows], z5) @ _triad(u, v).transpose(0, 2, 1)
        q2 = np.arccos(np.clip(rot3[:, 2, 2], -1.0, 1.0))
        # Step 5: q5 is the rest of the rotation from frame 4 to frame 6: its first column is
        # frame 5's x axis seen from frame 4 turned by joint 5's placement.
        x5 = np.einsum("bij,bj->bi", rot6, _turn_z(c6, -s6, self.j6.T[:, 0]))
        rot5 = times_fixed(times_fixed(rot3, self.j4) @ _rot_z_cs(c4, s4), self.j5)
        q5 = np.arctan2(np.einsum("bi,bi->b", rot5[:, :, 1], x5),
                        np.einsum("bi,bi->b", rot5[:, :, 0], x5))
        # Both branches put every joint origin at the same place.
        elbow = self.shoulder - apply_fixed(rot3, self.shoulder_3)  # joint 3's origin
        origins = np.stack([np.broadcast_to(self.shoulder, elbow.shape)] * 2
                           + [elbow, elbow + apply_fixed(rot3, self.t4)]
                           + [wrist[rows]] * 2 + [p7[rows]], axis=1)
        sols = []
        for sign in (1.0, -1.0):
            q1 = np.arctan2(sign * rot3[:, 1, 2], sign * rot3[:, 0, 2])
            q3 = np.arctan2(sign * rot3[:, 2, 1], -sign * rot3[:, 2, 0])
            sols.append(np.stack([q1, sign * q2, q3, q4, q5, q6, q7[rows]], axis=1))
        q = self._wrap(np.concatenate(sols))
        ok = np.all((q >= self.lower) & (q <= self.upper), axis=1)
        both = np.concatenate([np.arange(len(rows))] * 2)[ok]
        return Solutions(rows[both], q[ok], origins[both])

    def _wrap(self, q: np.ndarray) -> np.ndarray:
        """Angles moved by whole turns to the representative nearest the joint range's middle."""
        mid = (self.lower + self.upper) / 2.0
        return q - 2.0 * np.pi * np.round((q - mid) / (2.0 * np.pi))

    def _within(self, values: np.ndarray, joint: int) -> tuple[np.ndarray, np.ndarray]:
        """(rows, angles) of the candidates (B,2) that exist and fit joint `joint`'s limits."""
        lo, hi = self.lower[joint], self.upper[joint]
        mid = (lo + hi) / 2.0
        wrapped = values - 2.0 * np.pi * np.round((values - mid) / (2.0 * np.pi))
        ok = (wrapped >= lo) & (wrapped <= hi)  # NaN compares false
        rows, col = np.nonzero(ok)
        return rows, wrapped[rows, col]


def panda_ik_for(chain: KinematicChain) -> PandaIk | None:
    """The closed-form solver when the chain has the Panda's structure, else None."""
    return None if PandaIk.mismatch(chain) else PandaIk(chain)
