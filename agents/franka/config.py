"""One Franka arm's configuration (deploy/franka_<arm>.yaml): read and checked without franky,
so a bad file is reported before any hardware binding loads.

Poses are 4x4 matrices in the cell frame; `ArmConfig` converts them to the arm's base frame,
which is what libfranka speaks.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from runtime.config import FieldReader, load_yaml

KNOWN_KEYS = {
    "cell", "agent", "bus", "heartbeat_period", "journal",  # the agent process
    "robot", "base", "locations", "paths", "parts", "motion", "gripper", "cooperate",
    "reconnect",
}
GRIPPER_DOWN = (180.0, 0.0, 0.0)  # rpy in degrees: the gripper points straight down


def pose_matrix(xyz: Sequence[float], rpy_deg: Sequence[float] = GRIPPER_DOWN) -> np.ndarray:
    """A 4x4 pose; the default orientation points the gripper straight down."""
    out = np.eye(4)
    out[:3, :3] = pin.rpy.rpyToMatrix(*(math.radians(a) for a in rpy_deg))
    out[:3, 3] = xyz
    return out


def pose_record(cell_pose: np.ndarray) -> dict[str, list[float]]:
    """A cell-frame pose as JSON-ready xyz (m) and rpy (degrees)."""
    rpy = pin.rpy.matrixToRpy(cell_pose[:3, :3])
    return {
        "xyz": [round(float(v), 5) for v in cell_pose[:3, 3]],
        "rpy_deg": [round(math.degrees(float(v)), 3) for v in rpy],
    }


@dataclass(frozen=True)
class LocationPoses:
    """Where the gripper goes at one location, in the cell frame: above it, and at it."""

    approach: np.ndarray
    grasp: np.ndarray


@dataclass(frozen=True)
class GripperSettings:
    """Widths in metres, speed in m/s, force in N; a grasp 'holds' within `held_tolerance`."""

    open_width: float = 0.08
    speed: float = 0.1
    force: float = 20.0
    held_tolerance: float = 0.01
    empty_width: float = 0.005
    timeout_s: float = 10.0


@dataclass(frozen=True)
class CooperateSettings:
    """Compliance while a human guides the arm (N/m, Nm/rad) and how long to wait at most."""

    translational_stiffness: float = 60.0
    rotational_stiffness: float = 10.0
    timeout_s: float = 120.0


@dataclass(frozen=True)
class ArmConfig:
    """Everything one arm's adapter needs; loaded from deploy/franka_<arm>.yaml."""

    arm: str
    cell: str
    host: str
    base: np.ndarray  # the arm's base pose in the cell frame
    locations: Mapping[str, LocationPoses]
    paths: Mapping[str, tuple[tuple[float, float, float], ...]] = field(default_factory=dict)
    part_widths: Mapping[str, float] = field(default_factory=dict)
    dynamics_factor: float = 0.2
    move_speed: float = 0.15  # m/s while cruising along a MOVE path
    lift: float = 0.05
    tolerance: float = 0.01
    motion_timeout_s: float = 30.0
    gripper: GripperSettings = GripperSettings()
    cooperate: CooperateSettings = CooperateSettings()
    reconnect_initial_s: float = 0.5
    reconnect_max_s: float = 10.0
    enforce_realtime: bool = False  # True on a real arm's PREEMPT_RT controller PC

    def to_base(self, cell_pose: np.ndarray) -> np.ndarray:
        """A cell-frame pose in this arm's base frame (what libfranka speaks)."""
        return np.linalg.inv(self.base) @ cell_pose

    def to_cell(self, base_pose: np.ndarray) -> np.ndarray:
        """A base-frame pose in the cell frame (what the planner and knowledge speak)."""
        return self.base @ base_pose

    @classmethod
    def load(cls, path: str | Path) -> ArmConfig:
        """Read and validate an arm file; any problem is a ConfigError naming the field."""
        return cls.from_dict(load_yaml(path), str(path))

    @classmethod
    def from_dict(cls, raw: Any, file: str = "<config>") -> ArmConfig:
        """Validate a parsed arm file (see deploy/franka_robot1.yaml for every field).

        `cell`, `agent`, `bus`, `heartbeat_period` and `journal` are the agent-process keys
        (agents.protocol.AgentConfig, agents.journal); the rest describe the arm."""
        r = FieldReader(file)
        top = r.mapping(raw, "(top level)")
        r.only(top, KNOWN_KEYS, "")

        def section(key: str) -> dict:
            """An optional settings mapping (motion, gripper, ...); empty when left out."""
            return r.mapping(top.get(key) or {}, key)

        def number(name: str, key: str, low: float, high: float, default: float) -> float:
            return r.number(section(name).get(key, default), f"{name}.{key}",
                            minimum=low, maximum=high)

        def pose(spec: Any, where: str) -> np.ndarray:
            spec = r.mapping(spec, where)
            rpy = (r.vector(spec["rpy_deg"], f"{where}.rpy_deg") if "rpy_deg" in spec
                   else GRIPPER_DOWN)
            return pose_matrix(r.vector(r.get(spec, "xyz", where), f"{where}.xyz"), rpy)

        robot = r.mapping(r.get(top, "robot", ""), "robot")
        host = r.get(robot, "host", "robot")
        if not isinstance(host, str) or not host:
            raise r.fail("robot.host", "must name the robot's address")
        enforce_realtime = r.boolean(robot.get("enforce_realtime", False),
                                     "robot.enforce_realtime")
        base = r.mapping(r.get(top, "base", ""), "base")
        base_pose = pose_matrix(r.vector(r.get(base, "xyz", "base"), "base.xyz"),
                                (0.0, 0.0, r.number(base.get("yaw_deg", 0.0), "base.yaw_deg")))
        locations = {}
        for name, poses in r.mapping(r.get(top, "locations", ""), "locations").items():
            where = f"locations.{name}"
            poses = r.mapping(poses, where)
            locations[name] = LocationPoses(
                pose(r.get(poses, "approach", where), f"{where}.approach"),
                pose(r.get(poses, "grasp", where), f"{where}.grasp"),
            )
        paths = {
            name: tuple(r.vector(p, f"paths.{name}[{i}]")
                        for i, p in enumerate(r.seq(points, f"paths.{name}")))
            for name, points in section("paths").items()
        }
        return cls(
            arm=r.text(r.get(top, "agent", ""), "agent"),
            cell=r.text(r.get(top, "cell", ""), "cell"),
            host=host,
            base=base_pose,
            locations=locations,
            paths=paths,
            part_widths={str(k): r.number(v, f"parts.{k}", minimum=0.0, maximum=0.08)
                         for k, v in section("parts").items()},
            dynamics_factor=number("motion", "dynamics_factor", 0.01, 1.0, 0.2),
            move_speed=number("motion", "move_speed", 0.01, 1.0, 0.15),
            lift=number("motion", "lift", 0.0, 0.3, 0.05),
            tolerance=number("motion", "tolerance", 0.0005, 0.1, 0.01),
            motion_timeout_s=number("motion", "timeout_s", 1, 600, 30),
            gripper=GripperSettings(**{k: number("gripper", k, 0.0, 200.0, v)
                                       for k, v in vars(GripperSettings()).items()}),
            cooperate=CooperateSettings(**{k: number("cooperate", k, 0.0, 3600.0, v)
                                           for k, v in vars(CooperateSettings()).items()}),
            reconnect_initial_s=number("reconnect", "initial_s", 0.05, 60, 0.5),
            reconnect_max_s=number("reconnect", "max_s", 0.1, 600, 10),
            enforce_realtime=enforce_realtime,
        )
