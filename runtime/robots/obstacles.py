"""Obstacles around a robot for its capability map, checked with Pinocchio's collision layer.

A robot's map in its cell counts a direction only if the IK pose clears the cell's static
obstacles (boxes, cylinders, spheres, meshes from `obstacles:` in the cell file) and every
other robot of the cell, standing at its base in its parked pose. The obstacles are carried as
`Solid`s in the robot's base frame: plain numbers, so they go into the map's cache key and to
worker processes as they are.

The check itself is Pinocchio's: the arm's collision geometry from its URDF (the Panda's
meshes from example-robot-data) against the solids, with coal (`pin.computeCollisions`). It
costs about 25 us per configuration, so a broad phase in NumPy runs first: the arm lies
within `cover` metres of the polyline through its joint origins (measured once from the
meshes), and a configuration whose polyline stays farther than that from every solid's
bounding box clears them without coal. The base link is not checked: what it touches is what
it is mounted on.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import coal
import numpy as np
import pinocchio as pin
from scipy.spatial import Delaunay

from runtime.cell.model import Agent, Cell, Obstacle
from runtime.errors import ShopfloorError
from runtime.robots.kinematics import KinematicChain, find_panda_urdf, load_robot
from runtime.robots.panda_ik import panda_ik_for

# The Panda's "ready" pose (Franka's default): folded over its base, hand ahead and down.
PANDA_PARK = (0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4)
SEGMENT_SAMPLES = 6  # points per polyline segment in the broad phase


@dataclass(frozen=True)
class Solid:
    """One obstacle solid in a robot's base frame."""

    owner: str  # the obstacle's name in the cell, or the other robot's agent name
    shape: str  # box, cylinder, sphere, mesh or convex (a mesh's convex hull)
    size: tuple[float, ...]  # as `Obstacle.size`
    rotation: tuple[float, ...]  # 3x3, row-major
    translation: tuple[float, ...]
    mesh: str = ""
    mesh_sha256: str = ""

    def identity(self) -> dict:
        """What changes the map: everything but the mesh file's location."""
        return {"owner": self.owner, "shape": self.shape, "size": list(self.size),
                "rotation": [round(v, 9) for v in self.rotation],
                "translation": [round(v, 9) for v in self.translation],
                "mesh_sha256": self.mesh_sha256}

    def placement(self) -> pin.SE3:
        return pin.SE3(np.array(self.rotation).reshape(3, 3), np.array(self.translation))

    def geometry(self) -> coal.CollisionGeometry:
        if self.shape == "box":
            return coal.Box(*self.size)
        if self.shape == "cylinder":
            return coal.Cylinder(self.size[0], self.size[1])
        if self.shape == "sphere":
            return coal.Sphere(self.size[0])
        mesh = coal.MeshLoader().load(self.mesh, np.array(self.size))
        if self.shape == "convex":
            mesh = _convex(mesh)
        mesh.computeLocalAABB()
        return mesh


def _solid(owner: str, shape: str, size, placement: pin.SE3, mesh: str = "") -> Solid:
    digest = hashlib.sha256(Path(mesh).read_bytes()).hexdigest() if mesh else ""
    return Solid(owner, shape, tuple(float(v) for v in size),
                 tuple(float(v) for v in placement.rotation.reshape(-1)),
                 tuple(float(v) for v in placement.translation), mesh, digest)


def base_placement(agent: Agent) -> pin.SE3:
    """The robot's base in the cell frame (URDF roll-pitch-yaw)."""
    rot = pin.rpy.rpyToMatrix(*np.asarray(agent.base_rpy, dtype=float))
    return pin.SE3(rot, np.asarray(agent.base_position, dtype=float))


def park_q(chain: KinematicChain) -> np.ndarray:
    """Where a robot waits when it is someone else's obstacle: the Panda's ready pose for an
    arm with the Panda's structure, else the middle of every joint range."""
    q = np.array(PANDA_PARK) if panda_ik_for(chain) is not None else chain.middle_q()
    return np.clip(q, chain.lower, chain.upper)


def collision_model(chain: KinematicChain, required: bool = True) -> pin.GeometryModel:
    """The arm's collision geometry from its URDF, on the chain's (reduced) model; an error
    when there is none and it is `required`."""
    dirs = [str(chain.urdf.parent), str(chain.urdf.parent.parent)]
    share = find_panda_urdf().parents[4]  # example-robot-data's package:// root
    try:
        geom = pin.buildGeomFromUrdf(chain.model, str(chain.urdf), pin.COLLISION,
                                     package_dirs=[*dirs, str(share)])
    except ValueError as err:  # a mesh the URDF names is missing
        raise ShopfloorError(f"{chain.urdf}: collision geometry: {err}") from err
    if geom.ngeoms == 0 and required:
        raise ShopfloorError(f"{chain.urdf}: no collision geometry, which obstacles need")
    for obj in geom.geometryObjects:
        if isinstance(obj.geometry, coal.BVHModelBase):
            obj.geometry = _convex(obj.geometry)
    return geom


def _convex(mesh: coal.BVHModelBase) -> coal.ConvexBase:
    """A mesh's convex hull: GJK on hulls is about 100 times faster than mesh against mesh,
    and a hull only errs on the safe side (it is never smaller than the link)."""
    mesh.buildConvexRepresentation(False)
    return mesh.convex


def solids_for(cell: Cell, agent: Agent) -> tuple[Solid, ...]:
    """The cell's obstacles and every other robot (base and parked pose) in `agent`'s base
    frame, in a stable order."""
    to_base = base_placement(agent).inverse()
    out = [_obstacle_solid(o, to_base) for o in cell.obstacles.values()]
    for other in cell.agents.values():
        if other.is_robot and other.name != agent.name:
            out.extend(_robot_solids(other, to_base))
    return tuple(out)


def _obstacle_solid(obstacle: Obstacle, to_base: pin.SE3) -> Solid:
    rot = pin.rpy.rpyToMatrix(*np.asarray(obstacle.rpy, dtype=float))
    placement = to_base * pin.SE3(rot, np.asarray(obstacle.position, dtype=float))
    return _solid(obstacle.name, obstacle.shape, obstacle.size, placement, obstacle.mesh)


def _robot_solids(robot: Agent, to_base: pin.SE3) -> list[Solid]:
    """Every collision body of another robot at its parked pose, base link included (none
    when its URDF has no collision geometry: such a robot is no one's obstacle)."""
    chain = load_robot(robot.robot_model)
    geom = collision_model(chain, required=False)
    data = chain.model.createData()
    gdata = geom.createData()
    pin.forwardKinematics(chain.model, data, chain.to_pinocchio_q(park_q(chain)))
    pin.updateGeometryPlacements(chain.model, data, geom, gdata)
    where = to_base * base_placement(robot)
    out = []
    for i, obj in enumerate(geom.geometryObjects):
        placement = where * gdata.oMg[i]
        shape = obj.geometry
        if isinstance(shape, coal.ConvexBase):
            out.append(_solid(robot.name, "convex", obj.meshScale, placement, obj.meshPath))
        elif isinstance(shape, coal.Box):
            out.append(_solid(robot.name, "box", 2 * shape.halfSide, placement))
        elif isinstance(shape, coal.Cylinder):
            out.append(_solid(robot.name, "cylinder", (shape.radius, 2 * shape.halfLength),
                              placement))
        elif isinstance(shape, coal.Sphere):
            out.append(_solid(robot.name, "sphere", (shape.radius,), placement))
        else:
            raise ShopfloorError(f"{chain.urdf}: collision shape {type(shape).__name__} of "
                                 f"{obj.name} is not supported as an obstacle")
    return out


def bounding_box(
    solid: Solid, geometry: coal.CollisionGeometry | None = None
) -> tuple[np.ndarray, ...]:
    """Centre (3,), axes (3,3) as columns and half extents (3,) of a box around the solid
    (its own box for a box; `geometry` saves loading a mesh again)."""
    rot = np.array(solid.rotation).reshape(3, 3)
    pos = np.array(solid.translation)
    if solid.shape == "box":
        return pos, rot, np.array(solid.size) / 2
    if solid.shape == "cylinder":
        r, length = solid.size
        return pos, rot, np.array([r, r, length / 2])
    if solid.shape == "sphere":
        return pos, rot, np.full(3, solid.size[0])
    box = (geometry or solid.geometry()).aabb_local
    lo, hi = np.array(box.min_), np.array(box.max_)
    return pos + rot @ ((lo + hi) / 2), rot, (hi - lo) / 2


class ObstacleChecker:
    """Whether configurations of one arm clear a set of solids (see the module docstring)."""

    def __init__(self, chain: KinematicChain, solids: tuple[Solid, ...]) -> None:
        self.chain = chain
        self.geom = collision_model(chain)
        arm = [i for i, o in enumerate(self.geom.geometryObjects) if o.parentJoint != 0]
        self.cover = self._cover(arm) + 0.02
        self.arm = arm
        # Each arm body's bounding box in its joint's frame: (joint index, centre, axes, half).
        self.arm_boxes = []
        for i in arm:
            obj = self.geom.geometryObjects[i]
            obj.geometry.computeLocalAABB()
            lo, hi = np.array(obj.geometry.aabb_local.min_), np.array(obj.geometry.aabb_local.max_)
            # Copies: Pinocchio's arrays are views into a temporary.
            rot, trans = obj.placement.rotation.copy(), obj.placement.translation.copy()
            self.arm_boxes.append((obj.parentJoint - 1, trans + rot @ ((lo + hi) / 2), rot,
                                   (hi - lo) / 2))
        self.owners: list[str] = []
        self.boxes = []
        groups: dict[str, list[int]] = {}
        for k, solid in enumerate(solids):
            groups.setdefault(solid.owner, []).append(k)
            geometry = solid.geometry()
            obj = pin.GeometryObject(f"obstacle_{k}_{solid.owner}", 0, 0, solid.placement(),
                                     geometry)
            index = self.geom.addGeometryObject(obj)
            for i in arm:  # pair k * len(arm) + (position of i in arm)
                self.geom.addCollisionPair(pin.CollisionPair(i, index))
                self.owners.append(solid.owner)
            self.boxes.append(bounding_box(solid, geometry))
        # Per owner (an obstacle, or all bodies of another robot) one axis-aligned box around
        # its members' boxes, tested first.
        self.groups = [(_enclosing_box([self.boxes[k] for k in members]), members)
                       for members in groups.values()]
        self.gdata = self.geom.createData()
        self.data = chain.model.createData()
        self.inner = self._inner_points(arm)
        self.primitives = [k for k, solid in enumerate(solids)
                           if solid.shape in ("box", "cylinder", "sphere")]
        self.solids = solids

    def _inner_points(self, arm: list[int], samples: int = 11, per_hull: int = 60
                      ) -> list[np.ndarray]:
        """Per joint frame, points inside that joint's own collision hulls: rigid in the
        frame, so found once. One of them inside an obstacle means a collision for certain,
        without coal. They are the points of the segment to the next joint's origin (or to
        the tool) that a hull holds, and each hull's vertices pulled 10 % towards its centroid
        (inside it, since it is convex)."""
        chain, out = self.chain, []
        ends = [*chain.joint_trans[1:], chain.tip_trans]
        for j, end in enumerate(ends):
            segment = np.linspace(0.0, 1.0, samples)[:, None] * end
            inside = np.zeros(samples, dtype=bool)
            points = []
            for i in arm:
                obj = self.geom.geometryObjects[i]
                if obj.parentJoint != j + 1 or not isinstance(obj.geometry, coal.ConvexBase):
                    continue
                rot, trans = obj.placement.rotation.copy(), obj.placement.translation.copy()
                verts = np.array(obj.geometry.points())
                inside |= Delaunay(verts).find_simplex((segment - trans) @ rot) >= 0
                pick = verts[:: max(1, len(verts) // per_hull)]
                centre = verts.mean(axis=0)
                pulled = centre + 0.9 * (pick - centre)
                points.append(pulled @ rot.T + trans)
            out.append(np.concatenate([segment[inside], *points]))
        return out

    def surely_colliding(self, rot: np.ndarray, pos: np.ndarray, pairs: np.ndarray
                         ) -> np.ndarray:
        """(K,) bool: a point inside the arm's hulls is inside a box, cylinder or sphere, for
        joint frames (K,n,3,3), (K,n,3); only joints whose bodies' boxes overlap the solid's
        (`pairs`, as from `overlapping_pairs`) are looked at."""
        out = np.zeros(len(rot), dtype=bool)
        pairs = pairs.reshape(len(rot), len(self.boxes), len(self.arm_boxes))
        for k in self.primitives:
            solid = self.solids[k]
            rot_k = np.array(solid.rotation).reshape(3, 3)
            for j, pts in enumerate(self.inner):
                bodies = [a for a, box in enumerate(self.arm_boxes) if box[0] == j]
                rows = np.flatnonzero(pairs[:, k, bodies].any(axis=1) & ~out) if bodies else []
                if len(pts) == 0 or len(rows) == 0:
                    continue
                world = pos[rows, j, None] + pts @ rot[rows, j].transpose(0, 2, 1)
                local = (world - np.array(solid.translation)) @ rot_k
                if solid.shape == "box":
                    inside = np.all(np.abs(local) < np.array(solid.size) / 2, axis=-1)
                elif solid.shape == "cylinder":
                    inside = ((np.hypot(local[..., 0], local[..., 1]) < solid.size[0])
                              & (np.abs(local[..., 2]) < solid.size[1] / 2))
                else:
                    inside = np.linalg.norm(local, axis=-1) < solid.size[0]
                out[rows] |= inside.any(axis=1)
        return out

    def _cover(self, arm: list[int], samples: int = 64) -> float:
        """Largest distance of any collision-mesh vertex of the arm from its joint polyline,
        over random configurations."""
        geom, chain = self.geom, self.chain
        gdata, data = geom.createData(), chain.model.createData()
        local = []
        for i in arm:
            shape = geom.geometryObjects[i].geometry
            if isinstance(shape, coal.ConvexBase):
                local.append(np.array(shape.points()))
            else:  # primitives: the corners of their local bounding box
                shape.computeLocalAABB()
                lo, hi = np.array(shape.aabb_local.min_), np.array(shape.aabb_local.max_)
                local.append(np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                                       for z in (lo[2], hi[2])]))
        worst = 0.0
        for q in chain.random_q(np.random.default_rng(0), samples):
            pin.forwardKinematics(chain.model, data, chain.to_pinocchio_q(q))
            pin.updateGeometryPlacements(chain.model, data, geom, gdata)
            line = self.polyline(*chain.origins_and_tip(q))[0]
            for i, verts in zip(arm, local):
                placed = verts @ gdata.oMg[i].rotation.T + gdata.oMg[i].translation
                worst = max(worst, float(_distance_to_polyline(placed, line).max()))
        return worst

    @staticmethod
    def polyline(origins: np.ndarray, tip: np.ndarray) -> np.ndarray:
        """(K,P,3): base origin, joint origins and tool point of each configuration."""
        return np.concatenate([np.zeros_like(tip)[:, None], origins, tip[:, None]], axis=1)

    def near(self, line: np.ndarray) -> np.ndarray:
        """(K, owners) bool: the arm may touch one of that owner's solids (broad phase; False
        means it clears them all)."""
        t = np.linspace(0.0, 1.0, SEGMENT_SAMPLES)[None, None, :, None]
        a, b = line[:, :-1, None], line[:, 1:, None]
        points = (a + t * (b - a)).reshape(len(line), -1, 3)
        spacing = np.linalg.norm(b - a, axis=-1).max() / (SEGMENT_SAMPLES - 1)
        margin = self.cover + spacing / 2
        out = np.zeros((len(line), len(self.groups)), dtype=bool)
        for g, (outer, members) in enumerate(self.groups):
            close = np.flatnonzero(_box_distance(points, *outer) <= margin)
            if len(members) == 1 or close.size == 0:
                out[close, g] = True
                continue
            hit = np.zeros(close.size, dtype=bool)
            for k in members:
                hit |= _box_distance(points[close], *self.boxes[k]) <= margin
            out[close[hit], g] = True
        return out

    def collides(self, q: np.ndarray, pairs: np.ndarray | None = None) -> bool:
        """Coal's verdict for one configuration, on the given collision pairs (default all)."""
        model, data, geom, gdata = self.chain.model, self.data, self.geom, self.gdata
        if pairs is None:
            return bool(pin.computeCollisions(model, data, geom, gdata,
                                              self.chain.to_pinocchio_q(q), True))
        pin.updateGeometryPlacements(model, data, geom, gdata, self.chain.to_pinocchio_q(q))
        return any(pin.computeCollision(geom, gdata, int(k)) for k in pairs)

    def overlapping_pairs(self, rot: np.ndarray, pos: np.ndarray, near: np.ndarray
                          ) -> np.ndarray:
        """(K, pairs) bool: whether each arm body's bounding box overlaps each solid's (an
        exact separating-axis test on boxes; coal then decides the overlapping pairs), for
        joint frames (K,n,3,3), (K,n,3) and the owners `near` (K, owners) says may be touched."""
        out = np.zeros((len(rot), len(self.boxes), len(self.arm_boxes)), dtype=bool)
        for a, (joint, centre, axes, half) in enumerate(self.arm_boxes):
            c = pos[:, joint] + rot[:, joint] @ centre
            r = rot[:, joint] @ axes
            radius = float(np.linalg.norm(half))
            for g, (_, members) in enumerate(self.groups):
                rows = np.flatnonzero(near[:, g])
                for k in members if rows.size else ():
                    cb, rb, hb = self.boxes[k]
                    # Bounding spheres first: most pairs are far apart.
                    gap = np.linalg.norm(c[rows] - cb, axis=1) - radius - np.linalg.norm(hb)
                    test = rows[gap <= 0]
                    out[test, k, a] = _boxes_overlap(c[test], r[test], half, cb, rb, hb)
        return out.reshape(len(rot), -1)

    def blockers(self, q: np.ndarray) -> set[str]:
        """Owners of every solid the arm touches in configuration q."""
        pin.computeCollisions(self.chain.model, self.data, self.geom, self.gdata,
                              self.chain.to_pinocchio_q(q), False)
        return {self.owners[k] for k, result in enumerate(self.gdata.collisionResults)
                if result.isCollision()}

    def first_free(self, rows: np.ndarray, q: np.ndarray, line: np.ndarray) -> np.ndarray:
        """(K,) bool over candidate configurations of several poses (`rows`): True for those
        known to clear every solid. Candidates the broad phase clears count at once; for a
        pose without such a one, its others go to coal in order until one clears."""
        near = self.near(line)
        free = ~near.any(axis=1)
        close = np.flatnonzero(~free)
        if close.size:
            rot, pos = self.chain.joint_frames(q[close])
            pairs = self.overlapping_pairs(rot, pos, near[close])
            apart = ~pairs.any(axis=1)
            free[close[apart]] = True
            unsure = ~apart
            unsure[unsure] = ~self.surely_colliding(rot[unsure], pos[unsure], pairs[unsure])
            close, pairs = close[unsure], pairs[unsure]
        settled = np.zeros(int(rows.max()) + 1 if len(rows) else 0, dtype=bool)
        settled[rows[free]] = True
        for i, touching in zip(close, pairs if close.size else []):
            if not settled[rows[i]] and not self.collides(q[i], np.flatnonzero(touching)):
                free[i] = settled[rows[i]] = True
        return free


def _boxes_overlap(ca: np.ndarray, ra: np.ndarray, ha: np.ndarray, cb: np.ndarray,
                   rb: np.ndarray, hb: np.ndarray) -> np.ndarray:
    """(K,) bool: oriented boxes A (centres (K,3), axes as columns (K,3,3), half extents (3,))
    and one box B (centre, axes, half extents) overlap: no separating axis among the 15."""
    rel = ra.transpose(0, 2, 1) @ rb  # A's axes against B's
    t = ((cb - ca)[:, None, :] @ ra)[:, 0]  # B's centre in A's frame
    absr = np.abs(rel) + 1e-9
    sep = np.any(np.abs(t) > ha + absr @ hb, axis=1)
    tb = (t[:, None, :] @ rel)[:, 0]
    sep |= np.any(np.abs(tb) > ha @ absr + hb, axis=1)
    for i in range(3):
        i1, i2 = (i + 1) % 3, (i + 2) % 3
        for j in range(3):
            j1, j2 = (j + 1) % 3, (j + 2) % 3
            reach = (ha[i1] * absr[:, i2, j] + ha[i2] * absr[:, i1, j]
                     + hb[j1] * absr[:, i, j2] + hb[j2] * absr[:, i, j1])
            sep |= np.abs(t[:, i2] * rel[:, i1, j] - t[:, i1] * rel[:, i2, j]) > reach
    return ~sep


def _box_distance(points: np.ndarray, centre: np.ndarray, axes: np.ndarray,
                  half: np.ndarray) -> np.ndarray:
    """(K,) distance from the nearest of each row's points (K,S,3) to an oriented box."""
    local = np.abs((points - centre) @ axes) - half
    return np.sqrt(np.sum(np.maximum(local, 0.0) ** 2, axis=-1)).min(axis=1)


def _enclosing_box(boxes: list[tuple[np.ndarray, ...]]) -> tuple[np.ndarray, ...]:
    """An axis-aligned box (centre, axes, half extents) around oriented boxes."""
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
    corners = np.concatenate([c + (signs * h) @ r.T for c, r, h in boxes])
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    return (lo + hi) / 2, np.eye(3), (hi - lo) / 2


def _distance_to_polyline(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Distance (n,) of points (n,3) to a polyline (P,3)."""
    best = np.full(len(points), np.inf)
    for a, b in zip(line[:-1], line[1:]):
        ab = b - a
        t = np.clip((points - a) @ ab / max(float(ab @ ab), 1e-12), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(a + t[:, None] * ab - points, axis=1))
    return best
