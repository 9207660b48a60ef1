"""Franka arm motion layer over libfranka (through franky): the paper's four primitives.

This module knows nothing about the bus. `FrankaArm` turns PICK, PLACE, MOVE and COOPERATE
into franky motions, checks every result by reading the robot's state (never by trusting the
command), and turns every failure into a `MotionError` with a reason a person can act on.
The same code drives a real arm and franky-sim: both speak the libfranka protocol. Its
configuration is `agents.franka.config.ArmConfig`.

Never import pylibfranka in a process that imports this module: the two bindings clash.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import franky
import numpy as np

from agents.franka.config import ArmConfig, LocationPoses
from runtime.robots.kinematics import KinematicChain

log = logging.getLogger(__name__)
FLANGE_FRAME = "link8"
POLL_S = 0.02
PLANNER_FAILED = "Motion planner failed"  # franky's message for a trajectory it cannot plan
PLANNER_ATTEMPTS, PLANNER_SETTLE_S = 2, 0.2
# Motion and gripper time limits count the robot's own time (its state's clock): on an arm
# that is the wall clock; a simulator short of CPU runs slower than the wall, and a limit in
# wall time would fail its motions for the machine's load. The wall clock still bounds every
# wait, at this many times the limit, should the robot's clock stop.
WALL_BACKSTOP = 10.0


class MotionError(Exception):
    """A primitive did not do what it was asked; `reason` says why, in one line."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)


class ConnectionLost(MotionError):
    """The arm cannot be reached: refused, timed out or dropped mid-motion."""


def _translation_error(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3]))


class FrankaArm:
    """One Franka arm through franky. Primitives block, check the reached state, and raise
    MotionError (ConnectionLost when the arm is unreachable) instead of ever hanging.

    `on_motion_start(label)` is called once libfranka reports the arm in control of each
    motion: the adapter turns it into a progress status, the benchmark into a latency.
    """

    def __init__(self, config: ArmConfig,
                 on_motion_start: Callable[[str], None] | None = None) -> None:
        self.config = config
        self.on_motion_start = on_motion_start
        self.robot: franky.Robot | None = None
        self.gripper: franky.Gripper | None = None
        self._ik: KinematicChain | None = None
        self._flange_to_tcp = np.eye(4)
        self._lock = threading.RLock()
        self.learned: dict[str, np.ndarray] = {}

    # -- connection --

    @property
    def connected(self) -> bool:
        """True while libfranka has a live session with the arm."""
        return self.robot is not None

    def connect(self) -> None:
        """Open the arm and gripper sessions; ConnectionLost if the robot cannot be reached."""
        with self._lock:
            self.disconnect()
            try:
                realtime = (franky.RealtimeConfig.Enforce if self.config.enforce_realtime
                            else franky.RealtimeConfig.Ignore)
                with _time_shared(not self.config.enforce_realtime):
                    robot = franky.Robot(self.config.host, realtime_config=realtime)
                    robot.relative_dynamics_factor = self.config.dynamics_factor
                    robot.recover_from_errors()
                    gripper = franky.Gripper(self.config.host)
                self._flange_to_tcp = robot.state.F_T_EE.matrix
                self._ik = self._ik or self._load_chain(robot.model_urdf)
            except (franky.NetworkException, franky.IncompatibleVersionException,
                    franky.ProtocolException, RuntimeError) as err:
                raise ConnectionLost(f"cannot reach robot at {self.config.host}: {err}") from err
            self.robot, self.gripper = robot, gripper

    @staticmethod
    def _load_chain(urdf: str) -> KinematicChain:
        """IK on the URDF the robot itself reports, so the check matches the real kinematics."""
        digest = hashlib.sha256(urdf.encode()).hexdigest()[:16]
        path = Path(tempfile.gettempdir()) / f"shopfloor-franka-{digest}.urdf"
        path.write_text(urdf)
        return KinematicChain("franka", path, FLANGE_FRAME)

    def halt(self) -> None:
        """Preempt the running motion from another thread (it then fails with a reason)."""
        robot = self.robot
        if robot is not None:
            try:
                robot.stop()
            except (franky.CommandException, franky.NetworkException, RuntimeError) as err:
                log.warning("halting %s: %s", self.config.host, err)

    def disconnect(self) -> None:
        """Drop the sessions (libfranka closes them when the objects go)."""
        self.robot = self.gripper = None

    def check_alive(self) -> bool:
        """Read the state once; a failure marks the arm disconnected."""
        with self._lock:
            if self.robot is None:
                return False
            try:
                self.robot.state  # noqa: B018 - the read is the probe
                return True
            except (franky.NetworkException, RuntimeError):
                self.disconnect()
                return False

    def _require(self) -> tuple[franky.Robot, franky.Gripper]:
        if self.robot is None or self.gripper is None:
            raise ConnectionLost(f"robot at {self.config.host} is not connected")
        return self.robot, self.gripper

    # -- state --

    def pose(self) -> np.ndarray:
        """The TCP pose in the base frame, read from the robot's state."""
        robot, _ = self._require()
        try:
            return np.array(robot.current_pose.end_effector_pose.matrix)
        except (franky.NetworkException, RuntimeError) as err:
            self.disconnect()
            raise ConnectionLost(f"lost robot at {self.config.host}: {err}") from err

    def gripper_width(self) -> float:
        """The finger opening in metres, read from the gripper's state."""
        _, gripper = self._require()
        try:
            return float(gripper.width)
        except (franky.NetworkException, RuntimeError) as err:
            self.disconnect()
            raise ConnectionLost(f"lost gripper at {self.config.host}: {err}") from err

    def location(self, name: str) -> LocationPoses:
        """A location's poses (a learned grasp replaces the configured one)."""
        try:
            poses = self.config.locations[name]
        except KeyError:
            raise MotionError(f"no poses configured for location {name!r}") from None
        if name in self.learned:
            grasp = self.learned[name]
            approach = grasp.copy()
            approach[2, 3] += poses.approach[2, 3] - poses.grasp[2, 3]
            return LocationPoses(approach, grasp)
        return poses

    # -- low-level motion --

    def reachable(self, base_pose: np.ndarray) -> bool:
        """IK (Pinocchio, the robot's own URDF) finds joints for this TCP pose."""
        if self._ik is None:
            return True
        flange = base_pose @ np.linalg.inv(self._flange_to_tcp)
        seed = None
        if self.robot is not None:
            seed = np.asarray(self.robot.current_joint_positions, dtype=float)
        result = self._ik.solve_ik(flange[None, :3, 3], flange[None, :3, :3], seed_q=seed)
        return bool(result.success[0])

    def _run(self, make_motion: Callable[[], Any], label: str,
             targets: Sequence[np.ndarray] = ()) -> None:
        """Execute one franky motion, bounded in time, then check the last target was reached.
        `make_motion` builds it: franky motions run once, so a retry needs a new one."""
        robot, _ = self._require()
        for target in targets:
            if not self.reachable(target):
                xyz = ", ".join(f"{v:.3f}" for v in self.config.to_cell(target)[:3, 3])
                raise MotionError(f"{label}: pose ({xyz}) is out of reach (no IK solution)")
        for attempt in range(PLANNER_ATTEMPTS):
            try:
                robot.move(make_motion(), asynchronous=True)
                self._announce_start(robot, label)
                if not self._within(lambda: robot.join_motion(timeout=POLL_S * 5),
                                    self.config.motion_timeout_s):
                    robot.stop()
                    raise MotionError(
                        f"{label}: timed out after {self.config.motion_timeout_s}s")
                break
            except (franky.ControlException, franky.CommandException,
                    franky.InvalidOperationException) as err:
                self._recover()
                raise MotionError(f"{label}: control exception: {err}") from err
            except RuntimeError as err:
                # franky reports Ruckig's numerical failures (e.g. -111, synchronization)
                # as a RuntimeError: the link is fine, and the absolute targets can be
                # retried from wherever the arm stopped once it has settled.
                if PLANNER_FAILED not in str(err):
                    self.disconnect()
                    raise ConnectionLost(
                        f"{label}: lost robot at {self.config.host}: {err}") from err
                self._recover()
                if attempt + 1 == PLANNER_ATTEMPTS:
                    raise MotionError(f"{label}: {err}") from err
                log.warning("%s: %s; retrying", label, err)
                time.sleep(PLANNER_SETTLE_S)
            except franky.NetworkException as err:
                self.disconnect()
                raise ConnectionLost(f"{label}: lost robot at {self.config.host}: {err}") from err
        if targets:
            reached = self.pose()
            error = _translation_error(reached, targets[-1])
            if error > self.config.tolerance:
                raise MotionError(f"{label}: stopped {error * 100:.1f} cm from the target")

    def _within(self, done: Callable[[], bool], limit_s: float) -> bool:
        """Call `done()` (a bounded wait) until it returns True, or False once `limit_s` s
        of the robot's time have passed (or `WALL_BACKSTOP` times that of the wall's)."""
        robot, _ = self._require()
        began, backstop = robot.state.time.to_sec(), time.monotonic() + WALL_BACKSTOP * limit_s
        while not done():
            if robot.state.time.to_sec() - began > limit_s or time.monotonic() > backstop:
                return False
        return True

    def _announce_start(self, robot: franky.Robot, label: str) -> None:
        """Report motion start once the state shows the arm in control (bounded wait)."""
        if self.on_motion_start is None:
            return
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline and not robot.is_in_control:
            time.sleep(0.001)
        self.on_motion_start(label)

    def _recover(self) -> None:
        try:
            if self.robot is not None:
                self.robot.recover_from_errors()
        except (franky.NetworkException, franky.CommandException, RuntimeError):
            self.disconnect()

    def go(self, base_pose: np.ndarray, label: str, factor: float | None = None) -> None:
        """Point-to-point Cartesian motion to a base-frame pose."""
        self._run(lambda: franky.CartesianMotion(
            franky.Affine(base_pose), relative_dynamics_factor=factor or 1.0
        ), label, [base_pose])

    def _gripper_call(self, label: str, call: Callable[[], franky.BoolFuture]) -> bool:
        """Run a gripper command with a deadline; a hung gripper becomes a MotionError."""
        try:
            future = call()
            if not self._within(lambda: future.wait(POLL_S * 5), self.config.gripper.timeout_s):
                raise MotionError(f"{label}: gripper did not answer within "
                                  f"{self.config.gripper.timeout_s}s")
            return bool(future.get())
        except franky.GripperException as err:
            raise MotionError(f"{label}: gripper error: {err}") from err
        except (franky.NetworkException, RuntimeError) as err:
            self.disconnect()
            raise ConnectionLost(f"{label}: lost gripper at {self.config.host}: {err}") from err

    def open_gripper(self, label: str = "open") -> None:
        """Open to the configured width and check the fingers got there."""
        _, gripper = self._require()
        g = self.config.gripper
        self._gripper_call(label, lambda: gripper.move_async(g.open_width, g.speed))
        width = self.gripper_width()
        if width < g.open_width - g.held_tolerance:
            raise MotionError(f"{label}: gripper opened only to {width * 1000:.1f} mm")

    def close_gripper(self, part: str | None, label: str = "grasp") -> float:
        """Close with the grasp force and check the width says a part is held."""
        _, gripper = self._require()
        g = self.config.gripper
        # Close fully; the fingers stop on the part, and the width tells whether one is there.
        self._gripper_call(
            label, lambda: gripper.grasp_async(0.0, g.speed, g.force, 0.0, g.open_width)
        )
        width = self.gripper_width()
        expected = self.expected_width(part)
        if width <= g.empty_width:
            raise MotionError(f"{label}: gripper closed on nothing (width {width * 1000:.1f} mm)")
        if expected is not None and abs(width - expected) > g.held_tolerance:
            raise MotionError(f"{label}: holding {width * 1000:.1f} mm, expected {part} of "
                              f"{expected * 1000:.1f} mm")
        return width

    def expected_width(self, part: str | None) -> float | None:
        """A part's width by its name or its kind (`base_1` is a `base`), if configured."""
        widths = self.config.part_widths
        if not part:
            return None
        return widths.get(part, widths.get(part.rsplit("_", 1)[0]))

    # -- the paper's primitives --

    def pick(self, location: str, part: str | None = None) -> float:
        """PICK: approach, open, descend, grasp (checked), lift. Returns the held width."""
        poses = self.location(location)
        approach, grasp = self.config.to_base(poses.approach), self.config.to_base(poses.grasp)
        self.go(approach, f"PICK {location}: approach")
        self.open_gripper(f"PICK {location}: open")
        self.go(grasp, f"PICK {location}: descend")
        width = self.close_gripper(part, f"PICK {location}: grasp")
        self.go(approach, f"PICK {location}: lift")
        return width

    def place(self, location: str) -> None:
        """PLACE: approach, descend, open, retract."""
        poses = self.location(location)
        approach, grasp = self.config.to_base(poses.approach), self.config.to_base(poses.grasp)
        self.go(approach, f"PLACE {location}: approach")
        self.go(grasp, f"PLACE {location}: descend")
        self.open_gripper(f"PLACE {location}: open")
        self.go(approach, f"PLACE {location}: retract")

    def move(self, source: str, destination: str,
             waypoints: Sequence[Sequence[float]] = ()) -> None:
        """MOVE: lift 5 cm, then cruise at constant speed through the waypoints (cell frame)
        to the destination's approach pose."""
        label = f"MOVE {source}->{destination}"
        end = self.config.to_base(self.location(destination).approach)
        if source in self.config.locations:
            # The plan says the arm is at `source`; after start-up (arms boot folded) or a
            # reassignment it may not be, and a Cartesian path from elsewhere can stall.
            start = self.config.to_base(self.config.locations[source].approach)
            if np.linalg.norm(self.pose()[:3, 3] - start[:3, 3]) > self.config.tolerance:
                self.go(start, f"{label}: to {source}")
        lifted = self.config.to_cell(self.pose())
        lifted[2, 3] += self.config.lift  # straight up in the cell, off the storage surface
        self.go(self.config.to_base(lifted), f"{label}: lift")
        targets = []
        for point in waypoints:
            pose = end.copy()
            pose[:3, 3] = (np.linalg.inv(self.config.base) @ np.append(point, 1.0))[:3]
            targets.append(pose)
        targets.append(end)
        robot, _ = self._require()
        factor = self._cruise_factor(robot)
        self._run(lambda: franky.CartesianWaypointMotion(
            [franky.CartesianWaypoint(franky.Affine(t)) for t in targets],
            relative_dynamics_factor=factor,
        ), f"{label}: path", targets)

    def _cruise_factor(self, robot: franky.Robot) -> franky.RelativeDynamicsFactor:
        """Scale franky's velocity limit so the path cruises at `move_speed`."""
        global_factor = self.config.dynamics_factor
        limit = float(robot.translation_velocity_limit.max) * global_factor
        velocity = min(1.0, self.config.move_speed / max(limit, 1e-6))
        return franky.RelativeDynamicsFactor(velocity, 1.0, 1.0)

    def cooperate(self, location: str | None, finish: threading.Event) -> np.ndarray:
        """COOPERATE: go compliant, follow the human's guidance until `finish` is set, then
        hold and return the reached TCP pose in the cell frame (the learned coordinate)."""
        label = f"COOPERATE {location or ''}".strip()
        if location in self.config.locations:
            self.go(self.config.to_base(self.config.locations[location].approach),
                    f"{label}: approach")
        robot, _ = self._require()
        c = self.config.cooperate
        motion = franky.CartesianImpedanceTrackingMotion(
            translational_stiffness=c.translational_stiffness,
            rotational_stiffness=c.rotational_stiffness,
        )
        motion.set_reference(franky.CartesianReference(franky.Affine(self.pose())))
        deadline = time.monotonic() + c.timeout_s
        try:
            robot.move(motion, asynchronous=True)
            # The reference trails the arm, so the arm stays wherever the human leaves it.
            while not finish.wait(POLL_S):
                if time.monotonic() > deadline:
                    raise MotionError(f"{label}: no 'finish' within {c.timeout_s:.0f}s")
                robot.poll_motion()  # raises what the control loop hit
                if not robot.is_in_control:
                    raise MotionError(f"{label}: compliant motion ended on its own")
                motion.set_reference(franky.CartesianReference(franky.Affine(self.pose())))
            reached = self.pose()
        except franky.ControlException as err:
            self._recover()
            raise MotionError(f"{label}: control exception: {err}") from err
        except (franky.NetworkException, RuntimeError) as err:
            self.disconnect()
            raise ConnectionLost(f"{label}: lost robot at {self.config.host}: {err}") from err
        finally:
            self._stop_quietly(robot)
        learned = self.config.to_cell(reached)
        if location is not None:
            self.learned[location] = learned
        return learned

    def _stop_quietly(self, robot: franky.Robot) -> None:
        """End a running motion; errors here mean the arm is gone, which callers see next."""
        try:
            robot.stop()
            robot.join_motion(timeout=2.0)
        except (franky.ControlException, franky.NetworkException, RuntimeError):
            self._recover()


@contextlib.contextmanager
def _time_shared(keep: bool) -> Iterator[None]:
    """Keep the calling thread's scheduling (`keep`) across opening a robot: libfranka makes
    the thread that opens one SCHED_FIFO 99 even with RealtimeConfig.Ignore (it succeeds as
    root), and every process later spawned from that thread inherits it: a planner or a
    browser at FIFO 99 then starves everything else on the machine."""
    if not keep or not hasattr(os, "sched_getscheduler"):
        yield
        return
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, policy, param)
