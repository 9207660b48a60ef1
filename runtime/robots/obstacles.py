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


def collision_model(chain: KinematicChain) -> pin.GeometryModel:
    """The arm's collision geometry from its URDF, on the chain's (reduced) model."""
    dirs = [str(chain.urdf.parent), str(chain.urdf.parent.parent)]
    share = find_panda_urdf().parents[4]  # example-robot-data's package:// root
    try:
        geom = pin.buildGeomFromUrdf(chain.model, str(chain.urdf), pin.COLLISION,
                                     package_dirs=[*dirs, str(share)])
    except ValueError as err:  # a mesh the URDF names is missing
        raise ShopfloorError(f"{chain.urdf}: collision geometry: {err}") from err
    if geom.ngeoms == 0:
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
    """Every collision body of another robot at its parked pose, base link included."""
    chain = load_robot(robot.robot_model)
    geom = collision_model(chain)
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


def _bounding_box(solid: Solid, geometry: coal.CollisionGeometry) -> tuple[np.ndarray, ...]:
    """Centre (3,), axes (3,3) as columns and half extents (3,) of a box around the solid."""
    rot = np.array(solid.rotation).reshape(3, 3)
    pos = np.array(solid.translation)
    if solid.shape == "box":
        return pos, rot, np.array(solid.size) / 2
    if solid.shape == "cylinder":
        r, length = solid.size
        return pos, rot, np.array([r, r, length / 2])
    if solid.shape == "sphere":
        return pos, rot, np.full(3, solid.size[0])
    box = geometry.aabb_local
    lo, hi = np.array(box.min_), np.array(box.max_)
    return pos + rot @ ((lo + hi) / 2), rot, (hi - lo) / 2


class ObstacleChecker:
    """Whether configurations of one arm clear a set of solids (see the module docstring)."""

    def __init__(self, chain: KinematicChain, solids: tuple[Solid, ...]) -> None:
        self.chain = chain
        self.geom = collision_model(chain)
        arm = [i for i, o in enumerate(self.geom.geometryObjects) if o.parentJoint != 0]
        self.cover = self._cover(arm) + 0.02
        self.owners: list[str] = []
        self.boxes = []
        groups: dict[str, list[int]] = {}
        for k, solid in enumerate(solids):
            groups.setdefault(solid.owner, []).append(k)
            geometry = solid.geometry()
            obj = pin.GeometryObject(f"obstacle_{k}_{solid.owner}", 0, 0, solid.placement(),
                                     geometry)
            index = self.geom.addGeometryObject(obj)
            for i in arm:
                self.geom.addCollisionPair(pin.CollisionPair(i, index))
                self.owners.append(solid.owner)
            self.boxes.append(_bounding_box(solid, geometry))
        # Per owner (an obstacle, or all bodies of another robot) one axis-aligned box around
        # its members' boxes, tested first.
        self.groups = [(_enclosing_box([self.boxes[k] for k in members]), members)
                       for members in groups.values()]
        self.gdata = self.geom.createData()
        self.data = chain.model.createData()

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
        """(K,) bool: the arm may touch some solid (broad phase; False means it clears all)."""
        t = np.linspace(0.0, 1.0, SEGMENT_SAMPLES)[None, None, :, None]
        a, b = line[:, :-1, None], line[:, 1:, None]
        points = (a + t * (b - a)).reshape(len(line), -1, 3)
        spacing = np.linalg.norm(b - a, axis=-1).max() / (SEGMENT_SAMPLES - 1)
        margin = self.cover + spacing / 2
        out = np.zeros(len(line), dtype=bool)
        for outer, members in self.groups:
            close = np.flatnonzero(_box_distance(points, *outer) <= margin)
            if len(members) == 1 or close.size == 0:
                out[close] = True
                continue
            for k in members:
                out[close] |= _box_distance(points[close], *self.boxes[k]) <= margin
        return out

    def collides(self, q: np.ndarray) -> bool:
        """Coal's verdict for one configuration."""
        return bool(pin.computeCollisions(self.chain.model, self.data, self.geom, self.gdata,
                                          self.chain.to_pinocchio_q(q), True))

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
        free = ~self.near(line)
        settled = np.zeros(int(rows.max()) + 1 if len(rows) else 0, dtype=bool)
        settled[rows[free]] = True
        for i in np.flatnonzero(~free):
            if not settled[rows[i]] and not self.collides(q[i]):
                free[i] = settled[rows[i]] = True
        return free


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
