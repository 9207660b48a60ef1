"""Robot kinematics from a URDF: Pinocchio loads the model, NumPy solves IK in batches.

Capability maps need millions of inverse-kinematics solves, so one-at-a-time Python calls into
Pinocchio would take hours. Pinocchio parses the URDF, reduces it to the serial chain that
carries the tool frame, and is the reference forward kinematics; the chain's joint placements
and axes are copied out of the Pinocchio model into arrays so that forward kinematics, the
Jacobian and damped-least-squares steps run on whole batches of targets at once. Tests check
the batched kinematics and every reported IK success against Pinocchio's own FK.
"""

from __future__ import annotations

import hashlib
import importlib.util
import site
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from runtime.errors import ShopfloorError

PANDA_URDF_PARTS = (
    "share", "example-robot-data", "robots", "panda_description", "urdf", "panda.urdf"
)
PANDA_TIP = "panda_hand_tcp"
# Capsule radius of the Panda's links for the self-collision proxy (its casting is ~0.12 m wide).
PANDA_LINK_RADIUS = 0.05
DEFAULT_LINK_RADIUS = 0.04

_REVOLUTE = {"JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned"}
_UNBOUNDED = {
    "JointModelRUBX",
    "JointModelRUBY",
    "JointModelRUBZ",
    "JointModelRevoluteUnboundedUnaligned",
}
_PRISMATIC = {"JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned"}


@dataclass(frozen=True)
class IkSettings:
    """How hard IK tries and when it calls a solution good.

    Success means the tool frame is within `pos_tol` metres and `rot_tol` radians (angle of the
    rotation error) of the target with every joint inside its limits and no self-collision.
    """

    pos_tol: float = 1e-3
    rot_tol: float = 1e-2
    max_iter: int = 60
    restarts: int = 3
    damping: float = 0.03
    max_step: float = 0.8  # largest joint step per iteration, rad
    # Drop a try when its error has not shrunk by this factor over `stall_window` iterations.
    stall_ratio: float = 0.9
    stall_window: int = 8


@dataclass
class IkResult:
    """Per-target outcome of a batched IK solve."""

    success: np.ndarray  # (B,) bool
    q: np.ndarray  # (B, n) joint positions (the last try's for failures)
    pos_err: np.ndarray  # (B,) metres
    rot_err: np.ndarray  # (B,) radians


def find_panda_urdf() -> Path:
    """Locate the Panda URDF that example-robot-data installs under the cmeel prefix.

    The wheel puts it in `<site-packages>/cmeel.prefix/share/...`; Pinocchio itself lives under
    the same prefix, so its location is the most reliable hint, site-packages the fallback.
    """
    candidates: list[Path] = []
    spec = importlib.util.find_spec("pinocchio")
    if spec and spec.origin:
        for parent in Path(spec.origin).resolve().parents:
            if parent.name == "cmeel.prefix":
                candidates.append(parent)
                break
    for entry in [*site.getsitepackages(), site.getusersitepackages(), *sys.path]:
        candidates.append(Path(entry) / "cmeel.prefix")
    for prefix in candidates:
        path = prefix.joinpath(*PANDA_URDF_PARTS)
        if path.is_file():
            return path
    raise ShopfloorError(
        "Panda URDF not found: install example-robot-data (pip install example-robot-data)"
    )


def _rotation_about(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """K and K^2 of the cross-product matrix of `axis` (Rodrigues' formula, constant per joint)."""
    x, y, z = axis
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return k, k @ k


def log3_batch(rot: np.ndarray) -> np.ndarray:
    """Rotation vectors (B,3) of rotation matrices (B,3,3), robust near 0 and near pi."""
    cos = np.clip((np.trace(rot, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    skew = np.stack(
        [rot[:, 2, 1] - rot[:, 1, 2], rot[:, 0, 2] - rot[:, 2, 0], rot[:, 1, 0] - rot[:, 0, 1]],
        axis=1,
    )
    sin = np.sin(angle)
    small = sin < 1e-6
    scale = np.where(small, 0.5, angle / (2.0 * np.where(small, 1.0, sin)))
    out = skew * scale[:, None]
    near_pi = small & (angle > np.pi / 2)
    if near_pi.any():
        # R + I has columns proportional to the axis when the angle is pi.
        sym = rot[near_pi] + np.eye(3)
        cols = np.linalg.norm(sym, axis=1)
        best = np.argmax(cols, axis=1)
        axis = sym[np.arange(len(best)), :, best] / cols[np.arange(len(best)), best][:, None]
        out[near_pi] = axis * angle[near_pi][:, None]
    return out


def times_fixed(rot: np.ndarray, fixed: np.ndarray) -> np.ndarray:
    """rot (B,3,3) @ fixed (3,3) as one matrix product (much faster than a stacked matmul)."""
    return (np.ascontiguousarray(rot).reshape(-1, 3) @ fixed).reshape(rot.shape)


def apply_fixed(rot: np.ndarray, vec: np.ndarray) -> np.ndarray:
    """rot (B,3,3) @ vec (3,) -> (B,3), as one matrix-vector product."""
    return (np.ascontiguousarray(rot).reshape(-1, 3) @ vec).reshape(-1, 3)


def _segment_distance(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """Shortest distance between segments p0-p1 and q0-q1, batched over the first axis."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a = np.einsum("ij,ij->i", d1, d1)
    e = np.einsum("ij,ij->i", d2, d2)
    f = np.einsum("ij,ij->i", d2, r)
    c = np.einsum("ij,ij->i", d1, r)
    b = np.einsum("ij,ij->i", d1, d2)
    denom = a * e - b * b
    safe_a, safe_e = np.maximum(a, 1e-12), np.maximum(e, 1e-12)
    s = np.where(denom > 1e-12, np.clip((b * f - c * e) / np.maximum(denom, 1e-12), 0, 1), 0.0)
    t = (b * s + f) / safe_e
    s = np.where(
        t < 0, np.clip(-c / safe_a, 0, 1), np.where(t > 1, np.clip((b - c) / safe_a, 0, 1), s)
    )
    t = np.clip(t, 0, 1)
    gap = (p0 + d1 * s[:, None]) - (q0 + d2 * t[:, None])
    return np.linalg.norm(gap, axis=1)


class KinematicChain:
    """A serial arm: its Pinocchio model reduced to the chain that carries the tool frame."""

    def __init__(
        self,
        name: str,
        urdf: Path,
        tip: str | None = None,
        link_radius: float = DEFAULT_LINK_RADIUS,
    ) -> None:
        self.name = name
        self.urdf = Path(urdf)
        self.urdf_sha256 = hashlib.sha256(self.urdf.read_bytes()).hexdigest()
        self.link_radius = link_radius
        try:
            full = pin.buildModelFromUrdf(str(self.urdf))
        except Exception as err:  # Pinocchio raises plain ValueError/RuntimeError on bad URDFs
            raise ShopfloorError(f"cannot load URDF {self.urdf}: {err}") from err
        tip = tip or full.frames[len(full.frames) - 1].name
        if not full.existFrame(tip):
            raise ShopfloorError(f"{self.urdf}: no frame named {tip!r}")
        support = list(full.supports[full.frames[full.getFrameId(tip)].parentJoint])
        # Lock every joint that does not move the tool frame (e.g. the Panda's fingers).
        locked = [j for j in range(1, full.njoints) if j not in support]
        self.model = pin.buildReducedModel(full, locked, pin.neutral(full)) if locked else full
        self.data = self.model.createData()
        self.tip = tip
        self.tip_id = self.model.getFrameId(tip)
        self._build_chain()

    def _build_chain(self) -> None:
        """Copy placements, axes and limits of the chain out of the Pinocchio model."""
        model = self.model
        kinds, axes, rots, trans, lower, upper = [], [], [], [], [], []
        data = model.createData()
        pin.computeJointJacobians(model, data, pin.neutral(model))
        for j in range(1, model.njoints):
            if model.parents[j] != j - 1:
                raise ShopfloorError(f"{self.urdf}: the tool frame's chain is not serial")
            kind = model.joints[j].shortname()
            iv = model.joints[j].idx_v
            motion = pin.getJointJacobian(model, data, j, pin.LOCAL)[:, iv]
            if kind in _REVOLUTE | _UNBOUNDED:
                kinds.append(0)
                axes.append(motion[3:])
            elif kind in _PRISMATIC:
                kinds.append(1)
                axes.append(motion[:3])
            else:
                raise ShopfloorError(f"{self.urdf}: joint {model.names[j]} ({kind}) unsupported")
            if kind in _UNBOUNDED:
                lower.append(-np.pi)
                upper.append(np.pi)
            else:
                iq = model.joints[j].idx_q
                lower.append(model.lowerPositionLimit[iq])
                upper.append(model.upperPositionLimit[iq])
            placement = model.jointPlacements[j]
            rots.append(placement.rotation.copy())
            trans.append(placement.translation.copy())
        self.kinds = np.array(kinds)
        self.axes = np.array(axes)
        self._rk = [_rotation_about(a) for a in self.axes]
        self.joint_rot = np.array(rots)
        self.joint_trans = np.array(trans)
        self.lower = np.array(lower)
        self.upper = np.array(upper)
        self.unbounded = np.array([model.joints[j].shortname() in _UNBOUNDED
                                   for j in range(1, model.njoints)])
        tip_frame = model.frames[self.tip_id]
        if tip_frame.parentJoint != model.njoints - 1:
            raise ShopfloorError(f"{self.urdf}: frame {self.tip} is not on the last joint")
        self.tip_rot = tip_frame.placement.rotation.copy()
        self.tip_trans = tip_frame.placement.translation.copy()

    @property
    def dof(self) -> int:
        """Number of joints in the chain."""
        return len(self.kinds)

    def reach_center(self) -> np.ndarray:
        """Origin of the first joint in the base frame: the centre of the reach sphere."""
        return self.joint_trans[0].copy()

    def wrist_offset(self) -> float:
        """Distance from the last joint's origin to the tool frame (fixed by the tool pose)."""
        return float(np.linalg.norm(self.tip_trans))

    def arm_reach(self, samples: int = 20000) -> float:
        """Distance from the first joint beyond which the last joint's origin never gets.

        The triangle inequality over the offsets between joint origins is a hard bound but
        loose for offset elbows (0.88 m against 0.81 m for the Panda), so the bound is the
        sampled maximum, sharpened by hill climbing and padded by 1 cm, capped by the hard one.
        Beyond it a target is skipped without trying IK.
        """
        stroke = np.where(self.kinds == 1, np.maximum(abs(self.lower), abs(self.upper)), 0)
        hard = float(np.linalg.norm(self.joint_trans[1:], axis=1).sum() + stroke.sum())
        rng = np.random.default_rng(0)

        def spread(q: np.ndarray) -> np.ndarray:
            origins = self._chain(q)[0]
            return np.linalg.norm(origins[:, -1] - origins[:, 0], axis=1)

        q = self.random_q(rng, samples)
        dist = spread(q)
        order = np.argsort(dist)[-32:]
        top, best = q[order], dist[order]
        for _ in range(40):
            trial = np.clip(top + rng.normal(scale=0.05, size=top.shape), self.lower, self.upper)
            value = spread(trial)
            better = value > best
            top[better], best[better] = trial[better], value[better]
        return min(hard, float(best.max()) + 0.01)

    def max_reach(self) -> float:
        """Upper bound on the distance from the first joint to the tool frame."""
        return self.arm_reach() + self.wrist_offset()

    def random_q(self, rng: np.random.Generator, count: int) -> np.ndarray:
        """Joint positions drawn uniformly inside the limits."""
        return rng.uniform(self.lower, self.upper, size=(count, self.dof))

    def middle_q(self) -> np.ndarray:
        """Centre of every joint range: a neutral first seed that respects the limits."""
        return (self.lower + self.upper) / 2.0

    def to_pinocchio_q(self, q: np.ndarray) -> np.ndarray:
        """Map chain angles to Pinocchio's configuration vector (cos/sin for unbounded joints)."""
        out = []
        for value, unbounded in zip(q, self.unbounded, strict=True):
            out.extend([np.cos(value), np.sin(value)] if unbounded else [value])
        return np.array(out)

    def fk(self, q: np.ndarray) -> np.ndarray:
        """Tool-frame pose (4x4, base frame) for one configuration, computed by Pinocchio."""
        pin.framesForwardKinematics(self.model, self.data, self.to_pinocchio_q(np.asarray(q)))
        return self.data.oMf[self.tip_id].homogeneous.copy()

    def pinocchio_errors(
        self, q: np.ndarray, target_pos: np.ndarray, target_rot: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Position (m) and rotation (rad) errors (B,) of configurations against tool poses,
        from Pinocchio's own forward kinematics, one configuration at a time (about 1.5 us each).
        """
        # The last joint's placement from Pinocchio, the fixed tool offset then in one product.
        last = np.empty((len(q), 4, 4))
        model, data, placements = self.model, self.data, self.data.oMi
        forward, joint = pin.forwardKinematics, self.model.njoints - 1
        bounded = not self.unbounded.any()
        for i, qi in enumerate(q):
            forward(model, data, qi if bounded else self.to_pinocchio_q(qi))
            last[i] = placements[joint].homogeneous
        tool = self.model.frames[self.tip_id].placement
        pos = last[:, :3, 3] + apply_fixed(last[:, :3, :3], tool.translation)
        rot = times_fixed(last[:, :3, :3], tool.rotation)
        pos_err = np.linalg.norm(pos - target_pos, axis=1)
        rot_err = np.linalg.norm(log3_batch(target_rot @ rot.transpose(0, 2, 1)), axis=1)
        return pos_err, rot_err

    def joint_frames(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rotations (B,n,3,3) and origins (B,n,3) of every joint's frame after its motion
        (Pinocchio's `oMi`, where the links' collision geometry hangs), by batched FK."""
        frames: list[tuple[np.ndarray, np.ndarray]] = []
        self._chain(np.atleast_2d(q), frames)
        return (np.stack([f[0] for f in frames], axis=1),
                np.stack([f[1] for f in frames], axis=1))

    def _chain(
        self, q: np.ndarray, frames: list | None = None
    ) -> tuple[np.ndarray, ...]:
        """Batched FK: joint origins and axes (world) plus the tool position and rotation;
        each joint's frame after its motion is appended to `frames` when one is given."""
        count = q.shape[0]
        rot = np.broadcast_to(np.eye(3), (count, 3, 3))
        pos = np.zeros((count, 3))
        origins = np.empty((count, self.dof, 3))
        zaxes = np.empty((count, self.dof, 3))
        for j in range(self.dof):
            pos = pos + apply_fixed(rot, self.joint_trans[j])
            rot = times_fixed(rot, self.joint_rot[j])
            origins[:, j] = pos
            zaxes[:, j] = apply_fixed(rot, self.axes[j])
            if self.kinds[j] == 0:
                k, k2 = self._rk[j]
                s, c = np.sin(q[:, j])[:, None, None], np.cos(q[:, j])[:, None, None]
                rot = rot + s * times_fixed(rot, k) + (1.0 - c) * times_fixed(rot, k2)
            else:
                pos = pos + zaxes[:, j] * q[:, j : j + 1]
            if frames is not None:
                frames.append((rot, pos))
        tip_pos = pos + apply_fixed(rot, self.tip_trans)
        tip_rot = times_fixed(rot, self.tip_rot)
        return origins, zaxes, tip_pos, tip_rot

    def fk_batch(self, q: np.ndarray) -> np.ndarray:
        """Tool-frame poses (B,4,4) for configurations (B,n), vectorized with NumPy."""
        _, _, pos, rot = self._chain(np.atleast_2d(q))
        out = np.tile(np.eye(4), (len(pos), 1, 1))
        out[:, :3, :3] = rot
        out[:, :3, 3] = pos
        return out

    def collision_free(self, q: np.ndarray) -> np.ndarray:
        """Self-collision proxy (B,) bool for configurations (B,n); see `capsules_apart`."""
        q = np.atleast_2d(q)
        if len(q) == 0:
            return np.zeros(0, dtype=bool)
        return self.capsules_apart(*self.origins_and_tip(q))

    def origins_and_tip(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Joint origins (B,n,3) and tool points (B,3), base frame, by batched FK."""
        origins, _, tip_pos, _ = self._chain(np.atleast_2d(q))
        return origins, tip_pos

    def capsules_apart(self, origins: np.ndarray, tip_pos: np.ndarray) -> np.ndarray:
        """Self-collision proxy (B,) bool from joint origins (B,n,3) and tool points (B,3):
        links as capsules between joint origins.

        Capsules three or more links apart must not touch; closer pairs are kept apart by the
        joint limits. This rules out the tool inside the base column, which plain IK allows.
        """
        if len(tip_pos) == 0:
            return np.zeros(0, dtype=bool)
        pts = np.concatenate([np.zeros_like(tip_pos)[:, None], origins, tip_pos[:, None]], axis=1)
        # Drop joints that share an origin with the previous point (same for every q).
        keep = [0] + [i for i in range(1, pts.shape[1])
                      if np.linalg.norm(pts[0, i] - pts[0, i - 1]) > 1e-6]
        pts = pts[:, keep]
        segments = pts.shape[1] - 1
        ok = np.ones(len(pts), dtype=bool)
        for i in range(segments):
            for j in range(i + 3, segments):
                dist = _segment_distance(pts[:, i], pts[:, i + 1], pts[:, j], pts[:, j + 1])
                ok &= dist > 2 * self.link_radius
        return ok

    def _jacobian(self, origins: np.ndarray, zaxes: np.ndarray, tip: np.ndarray) -> np.ndarray:
        """Geometric Jacobian (B,6,n) of the tool point, world-aligned: [linear; angular]."""
        revolute = (self.kinds == 0)[None, :, None]
        linear = np.where(revolute, np.cross(zaxes, tip[:, None, :] - origins), zaxes)
        angular = np.where(revolute, zaxes, 0.0)
        return np.concatenate([linear, angular], axis=2).transpose(0, 2, 1)

    def solve_ik(
        self,
        target_pos: np.ndarray,
        target_rot: np.ndarray,
        *,
        settings: IkSettings | None = None,
        rng: np.random.Generator | None = None,
        seed_q: np.ndarray | None = None,
    ) -> IkResult:
        """Damped-least-squares IK for a batch of tool poses (positions (B,3), rotations (B,3,3)).

        The first try starts from `seed_q` ((n,) or (B,n); default: the middle of the joint
        ranges), each of `settings.restarts` further tries from random joints. Steps are clipped
        to the joint limits; tries that stall are dropped early so unreachable targets cost
        little. Success needs both tolerances and a collision-free configuration.
        """
        settings = settings or IkSettings()
        rng = rng or np.random.default_rng(0)
        count = len(target_pos)
        first = self.middle_q() if seed_q is None else seed_q
        best_q = np.broadcast_to(first, (count, self.dof)).copy()
        success = np.zeros(count, dtype=bool)
        pos_err = np.full(count, np.inf)
        rot_err = np.full(count, np.inf)
        for attempt in range(settings.restarts + 1):
            todo = np.flatnonzero(~success)
            if todo.size == 0:
                break
            q = best_q[todo] if attempt == 0 else self.random_q(rng, todo.size)
            done, q, pe, re = self._dls(q, target_pos[todo], target_rot[todo], settings)
            best_q[todo] = q
            pos_err[todo], rot_err[todo] = pe, re
            success[todo] = done
        return IkResult(success, best_q, pos_err, rot_err)

    def _dls(
        self, q: np.ndarray, tpos: np.ndarray, trot: np.ndarray, st: IkSettings
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One IK try for every row; returns success, q and the last errors."""
        count = len(q)
        q = q.copy()
        success = np.zeros(count, dtype=bool)
        pos_err = np.full(count, np.inf)
        rot_err = np.full(count, np.inf)
        active = np.arange(count)
        ref = np.full(count, np.inf)
        damp = st.damping**2 * np.eye(6)
        for it in range(st.max_iter + 1):
            if active.size == 0:
                break
            qa = q[active]
            origins, zaxes, pos, rot = self._chain(qa)
            err = np.empty((active.size, 6))
            err[:, :3] = tpos[active] - pos
            err[:, 3:] = log3_batch(trot[active] @ rot.transpose(0, 2, 1))
            pe = np.linalg.norm(err[:, :3], axis=1)
            re = np.linalg.norm(err[:, 3:], axis=1)
            pos_err[active], rot_err[active] = pe, re
            close = (pe < st.pos_tol) & (re < st.rot_tol)
            if close.any():
                good = self.collision_free(qa[close])
                idx = active[close]
                success[idx[good]] = True
            norm = pe + re
            drop = close.copy()
            if it % st.stall_window == 0:
                stalled = norm > st.stall_ratio * ref[active]
                drop |= stalled
                ref[active] = norm
            if it == st.max_iter:
                break
            keep = ~drop
            active, qa, err = active[keep], qa[keep], err[keep]
            origins, zaxes, pos = origins[keep], zaxes[keep], pos[keep]
            if active.size == 0:
                break
            jac = self._jacobian(origins, zaxes, pos)
            jjt = jac @ jac.transpose(0, 2, 1) + damp
            step = (jac.transpose(0, 2, 1) @ np.linalg.solve(jjt, err[:, :, None]))[:, :, 0]
            size = np.abs(step).max(axis=1, keepdims=True)
            step *= np.minimum(1.0, st.max_step / np.maximum(size, 1e-12))
            q[active] = np.clip(qa + step, self.lower, self.upper)
        return success, q, pos_err, rot_err


def load_robot(spec: str) -> KinematicChain:
    """Load "panda" (Franka Panda from example-robot-data, fingers locked) or a URDF path.

    `path/arm.urdf#tool0` names the tool frame; without it the last frame Pinocchio lists is
    used. The frame lives in the string so that caches, worker processes and cell files
    (`model:`) all carry it.
    """
    name, _, tip = spec.partition("#")
    if name == "panda":
        return KinematicChain("panda", find_panda_urdf(), tip or PANDA_TIP, PANDA_LINK_RADIUS)
    path = Path(name)
    if not path.is_file():
        raise ShopfloorError(f"robot {spec!r}: not 'panda' and not a URDF file")
    return KinematicChain(path.stem, path, tip or None)
