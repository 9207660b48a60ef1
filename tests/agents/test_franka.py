"""The Franka adapter against franky-sim: real libfranka protocol, MuJoCo physics.

Two simulated arms (robot1, robot2 of the paper cell) run in their own processes on their
own loopback addresses. Every check reads the robot's or gripper's state back over
libfranka; nothing trusts the command that was sent.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("franky")
pytest.importorskip("franky_sim")

from agents.franka.adapter import FrankaAdapter  # noqa: E402
from agents.franka.arm import ConnectionLost, FrankaArm, MotionError  # noqa: E402
from agents.franka.config import ArmConfig, pose_matrix  # noqa: E402
from agents.human import FinishGate, HumanProxy, ScriptedResponder  # noqa: E402
from agents.protocol import Outcome  # noqa: E402
from lab.franka_sim import FrankaSim, Mount, SimPart, free_loopback_address  # noqa: E402
from runtime.bus.messages import Command, Knowledge  # noqa: E402
from tests.support.processes import CELL, Monitor, wait_until  # noqa: E402

pytestmark = pytest.mark.franka

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
CM = 0.01
# How long a guiding worker waits, at most, for the gripper to get where they want it: they
# watch the arm, not a clock, and the simulator's pace follows the machine's load.
GUIDED_WITHIN = 60.0


def fast(config: ArmConfig, host: str) -> ArmConfig:
    """The deploy config pointed at a simulator, with quicker motions for the test budget."""
    return replace(config, host=host, dynamics_factor=0.5, move_speed=0.4, motion_timeout_s=20)


def part_at(config: ArmConfig, location: str, name: str, width: float) -> SimPart:
    """A simulated part where the config says the arm grasps it (base frame)."""
    xyz = config.to_base(config.locations[location].grasp)[:3, 3]
    return SimPart(name, tuple(float(v) for v in xyz), width)


@pytest.fixture(scope="module")
def robot1():
    config = ArmConfig.load(DEPLOY / "franka_robot1.yaml")
    with FrankaSim(parts=[part_at(config, "storage_1", "base_1", 0.04)]) as sim:
        arm = FrankaArm(fast(config, sim.host))
        arm.connect()
        yield arm, sim
        arm.disconnect()


@pytest.fixture(scope="module")
def robot2(robot1):
    config = ArmConfig.load(DEPLOY / "franka_robot2.yaml")
    _, sim1 = robot1
    host = free_loopback_address(exclude=[sim1.host])
    with FrankaSim(host, parts=[part_at(config, "storage_2", "ring_1", 0.03)]) as sim:
        arm = FrankaArm(fast(config, sim.host))
        arm.connect()
        yield arm, sim
        arm.disconnect()


def cell_xyz(arm: FrankaArm) -> np.ndarray:
    """Where the robot's state says the TCP is, in the cell frame."""
    return arm.config.to_cell(arm.pose())[:3, 3]


def assert_at(arm: FrankaArm, cell_pose: np.ndarray) -> None:
    error = np.linalg.norm(cell_xyz(arm) - cell_pose[:3, 3])
    assert error < CM, f"{arm.config.arm} is {error * 100:.2f} cm from its target"


@pytest.mark.slow
def test_two_arms_pick_move_place_at_the_same_time(robot1, robot2):
    """robot1 carries the base part, robot2 the ring, concurrently, each to the workspace."""
    results: dict[str, object] = {}

    def cycle(arm: FrankaArm, source: str, part: str, path: str) -> None:
        try:
            widths = {"held": arm.pick(source, part)}
            assert_at(arm, arm.config.locations[source].approach)
            widths["after_lift"] = arm.gripper_width()
            arm.move(source, "workspace", arm.config.paths[path])
            assert_at(arm, arm.config.locations["workspace"].approach)
            widths["after_move"] = arm.gripper_width()
            arm.place("workspace")
            assert_at(arm, arm.config.locations["workspace"].approach)
            widths["after_place"] = arm.gripper_width()
            results[arm.config.arm] = widths
        except BaseException as err:  # handed to the main thread below
            results[arm.config.arm] = err

    threads = [
        threading.Thread(target=cycle, args=(robot1[0], "storage_1", "base_1", "path_1")),
        threading.Thread(target=cycle, args=(robot2[0], "storage_2", "ring_1", "path_2")),
    ]
    for t in threads:
        t.start()
    for t in threads:  # each motion is bounded by the arm's own limits; this bounds the test
        t.join(timeout=600)
        assert not t.is_alive(), f"{t.name}: a cycle still running after 600 s"
    for arm_name, expected in (("robot1", 0.04), ("robot2", 0.03)):
        outcome = results[arm_name]
        if isinstance(outcome, BaseException):
            raise outcome
        # The fingers stopped on the part, it stayed held through lift and MOVE, then let go.
        assert abs(outcome["held"] - expected) < 0.005
        assert abs(outcome["after_move"] - expected) < 0.005
        assert outcome["after_place"] > 0.075


@pytest.mark.slow
def test_arms_sharing_one_world_hand_parts_over():
    """robot1 leaves the base part on the workspace; robot2, in the same world, picks it up."""
    config1 = ArmConfig.load(DEPLOY / "franka_robot1.yaml")
    config2 = ArmConfig.load(DEPLOY / "franka_robot2.yaml")
    base = config1.locations["storage_1"].grasp[:3, 3]
    workspace = config1.locations["workspace"].grasp[:3, 3]
    hosts = [free_loopback_address()]
    hosts.append(free_loopback_address(exclude=hosts))
    mounts = [Mount(hosts[0], tuple(config1.base[:3, 3]), 0.0),
              Mount(hosts[1], tuple(config2.base[:3, 3]), 180.0)]
    with FrankaSim(mounts=mounts, parts=[SimPart("base_1", tuple(base), 0.04)],
                   surfaces=[(workspace[0], workspace[1], workspace[2] - 0.02)]) as sim:
        arm1 = FrankaArm(fast(config1, sim.mounts[0].host))
        arm2 = FrankaArm(fast(config2, sim.mounts[1].host))
        arm1.connect()
        arm2.connect()
        arm1.pick("storage_1", "base_1")
        arm1.move("storage_1", "workspace", config1.paths["path_1"])
        arm1.place("workspace")
        arm1.move("workspace", "storage_1", config1.paths["path_1"])  # out of robot2's way
        # robot2 grasps where robot1 left the part (what a guided COOPERATE would teach it).
        arm2.learned["workspace"] = config1.locations["workspace"].grasp
        held = arm2.pick("workspace", "base_1")
        assert abs(held - 0.04) < 0.005
        assert_at(arm2, arm2.location("workspace").approach)
        arm1.disconnect()
        arm2.disconnect()


def test_opening_an_arm_leaves_the_caller_time_shared(robot1):
    """libfranka makes the thread that opens a robot SCHED_FIFO 99, even with realtime
    ignored: the fixture opened robot1 on this thread, and a process it spawned would
    inherit that (a planner at FIFO 99 starves the machine)."""
    arm, _ = robot1
    assert arm.connected
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


def test_grasp_on_nothing_fails_with_a_reason(robot1):
    arm, _ = robot1
    with pytest.raises(MotionError, match="closed on nothing"):
        arm.pick("storage_3", "base_2")
    # It failed at the grasp: the arm is still down at the grasp pose, not lifted.
    assert_at(arm, arm.config.locations["storage_3"].grasp)


def test_unreachable_pose_fails_before_moving(robot1):
    arm, _ = robot1
    far = {"far": type(arm.config.locations["storage_1"])(
        pose_matrix([1.3, 0.0, 0.4]), pose_matrix([1.3, 0.0, 0.3]))}
    arm.config = replace(arm.config, locations={**arm.config.locations, **far})
    before = cell_xyz(arm)
    with pytest.raises(MotionError, match="out of reach"):
        arm.pick("far")
    assert np.linalg.norm(cell_xyz(arm) - before) < 0.002


@pytest.mark.slow
def test_cooperate_learns_where_the_human_left_the_arm(robot2):
    arm, sim = robot2
    target_cell = np.array([0.52, 0.05, 0.18])
    target_base = arm.config.to_base(pose_matrix(target_cell))[:3, 3]
    finish = threading.Event()

    def human() -> None:
        time.sleep(0.3)
        sim.guide(target_base)
        deadline = time.monotonic() + GUIDED_WITHIN
        # The worker says "finish" once the gripper is where they want it.
        while time.monotonic() < deadline:
            if arm.connected and np.linalg.norm(cell_xyz(arm) - target_cell) < 0.015:
                break
            time.sleep(0.05)
        finish.set()

    helper = threading.Thread(target=human)
    helper.start()
    try:
        learned = arm.cooperate("workspace", finish)
    finally:
        helper.join()
        sim.release()
    reached = arm.config.to_cell(arm.pose())
    assert np.linalg.norm(learned[:3, 3] - reached[:3, 3]) < 0.003
    assert np.linalg.norm(learned[:3, 3] - target_cell) < 0.02
    # The arm holds the learned pose after the human lets go, and uses it from now on.
    time.sleep(0.5)
    assert np.linalg.norm(cell_xyz(arm) - learned[:3, 3]) < 0.005
    assert np.allclose(arm.location("workspace").grasp, learned)


def test_simulator_not_running_is_a_clear_failure():
    config = ArmConfig.load(DEPLOY / "franka_robot1.yaml")
    arm = FrankaArm(replace(config, host=free_loopback_address()))
    started = time.monotonic()
    with pytest.raises(ConnectionLost, match="cannot reach robot"):
        arm.connect()
    assert time.monotonic() - started < 5
    with pytest.raises(ConnectionLost, match="not connected"):
        arm.pick("storage_1")


@pytest.mark.slow
def test_simulator_killed_mid_motion_fails_without_hanging():
    config = ArmConfig.load(DEPLOY / "franka_robot1.yaml")
    with FrankaSim() as sim:
        arm = FrankaArm(replace(config, host=sim.host, dynamics_factor=0.05))
        arm.connect()
        killer = threading.Timer(0.5, sim.kill)
        killer.start()
        started = time.monotonic()
        with pytest.raises(ConnectionLost, match="lost robot"):
            arm.move("storage_1", "workspace", config.paths["path_1"])
        killer.join()
        assert time.monotonic() - started < 10
        assert not arm.connected
        assert not arm.check_alive()


# ---- the adapter on the bus ----------------------------------------------------------


def command(agent: str, action_id: str, action: str, agents: list[str] | None = None,
            **details) -> Command:
    return Command(cell=CELL, action_id=action_id, plan_version=1, agent=agent, action=action,
                   agents=agents or [agent], details=details)


def beats_in(monitor: Monitor, seconds: float) -> int:
    """Heartbeats that arrive within the next `seconds`."""
    before = len(monitor.beats)
    time.sleep(seconds)
    return len(monitor.beats) - before


def heartbeats_stop(monitor: Monitor, within: float = 5.0) -> bool:
    """True once a whole 0.6 s window passes without a heartbeat (beats already in flight
    may still arrive at first)."""
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        if beats_in(monitor, 0.6) == 0:
            return True
    return False


class GuidingWorker(ScriptedResponder):
    """A worker who guides the arm and says "finish" once `arrived()` (at most after
    `GUIDED_WITHIN` s), as a person watching the arm does."""

    def __init__(self, arrived: Callable[[], bool]) -> None:
        super().__init__(delay=0.0)
        self.arrived = arrived

    def order(self, cmd: Command, gate: FinishGate | None = None) -> Outcome:
        deadline = time.monotonic() + GUIDED_WITHIN
        while not self.arrived() and time.monotonic() < deadline:
            time.sleep(0.05)
        return super().order(cmd, gate)


@pytest.mark.slow
def test_adapter_cooperates_with_a_worker_and_publishes_what_it_learned(bus_pair, robot2):
    daemon, agent_bus = bus_pair
    arm, sim = robot2
    monitor = Monitor(daemon, "robot2")
    knowledge: list[Knowledge] = []
    daemon.subscribe(daemon.keys.knowledge("robot2"), knowledge.append)
    adapter = FrankaAdapter(agent_bus, arm.config, 0.1, arm=arm)
    target_cell = np.array([0.47, -0.04, 0.2])
    worker = HumanProxy(agent_bus, "worker", GuidingWorker(
        lambda: arm.connected and np.linalg.norm(cell_xyz(arm) - target_cell) < 0.015), 0.1)
    with adapter, worker:
        sim.guide(arm.config.to_base(pose_matrix(target_cell))[:3, 3])
        try:
            for agent in ("worker", "robot2"):
                monitor.bus.wait_for_subscriber(daemon.keys.cmd(agent), 5.0)
                daemon.publish(daemon.keys.cmd(agent), command(
                    agent, "c1", "cooperate", ["worker", "robot2"], location="workspace",
                    info="base_pose_at_workspace"))
            final = monitor.wait_final("c1", timeout=GUIDED_WITHIN + 60)
        finally:
            sim.release()
        reached = arm.config.to_cell(arm.pose())
    assert final.state == "succeeded", final.reason
    [entry] = final.learned
    assert entry["item"] == "base_pose_at_workspace"
    value = np.array(entry["value"])
    assert np.linalg.norm(value[:3] - reached[:3, 3]) < 0.003
    assert np.linalg.norm(value[:3] - target_cell) < 0.02
    wait_until(lambda: knowledge, 5.0, "knowledge update")
    assert knowledge[0].known and knowledge[0].value == entry["value"]
    assert knowledge[0].item == "base_pose_at_workspace"


@pytest.mark.slow
def test_adapter_fails_clearly_reconnects_and_stops_heartbeats_when_the_arm_goes(bus_pair):
    daemon, agent_bus = bus_pair
    monitor = Monitor(daemon, "robot1")
    config = fast(ArmConfig.load(DEPLOY / "franka_robot1.yaml"), free_loopback_address())
    config = replace(config, reconnect_initial_s=0.2, reconnect_max_s=1.0)
    with FrankaAdapter(agent_bus, config, 0.1) as adapter:
        # Nothing serves the arm's address: commands fail at once, no heartbeats.
        monitor.send(command("robot1", "p1", "place", location="storage_1"))
        final = monitor.wait_final("p1", timeout=5)
        assert final.state == "failed" and "cannot reach robot" in final.reason, final.reason
        assert beats_in(monitor, 0.6) == 0, "heartbeats while the arm was never reached"
        # The arm comes up: the supervisor reconnects and heartbeats resume.
        with FrankaSim(config.host) as sim:
            wait_until(lambda: adapter.arm.connected, 15, "reconnect")
            resumed = len(monitor.beats)
            wait_until(lambda: len(monitor.beats) >= resumed + 3, 5, "heartbeats to resume")
            monitor.send(command("robot1", "p2", "place", location="storage_1"))
            # Bounded by the arm's own limits, which count the simulator's time, not the wall's.
            assert monitor.wait_final("p2", timeout=120).state == "succeeded"
            monitor.send(command("robot1", "p3", "pick", location="nowhere"))
            final = monitor.wait_final("p3", timeout=5)
            assert final.state == "failed" and "no poses configured" in final.reason
            # Killed mid-motion: the MOVE fails with the reason and heartbeats stop.
            adapter.config = adapter.arm.config = replace(config, dynamics_factor=0.05)
            monitor.send(command("robot1", "m1", "move", **{"from": "storage_1",
                                                           "to": "workspace", "path": "path_1"}))
            wait_until(lambda: "progress" in monitor.states("m1"), 10, "motion start")
            sim.kill()
            final = monitor.wait_final("m1", timeout=10)
            assert final.state == "failed" and "lost robot" in final.reason, final.reason
            assert heartbeats_stop(monitor), "heartbeats went on after the arm was lost"
            assert not adapter.arm.connected


def test_stopping_the_adapter_preempts_a_running_motion(bus_pair, robot1):
    """SIGTERM's path: the motion is preempted, libfranka raises a control exception in
    the control loop, and the command fails with both facts instead of running on."""
    daemon, agent_bus = bus_pair
    arm, _ = robot1
    monitor = Monitor(daemon, "robot1")
    arm.config = replace(arm.config, dynamics_factor=0.05)
    adapter = FrankaAdapter(agent_bus, arm.config, 0.1, arm=arm)
    adapter.start()
    monitor.send(command("robot1", "s1", "move", **{"from": "storage_3", "to": "storage_1",
                                                    "path": "path_3"}))
    wait_until(lambda: "progress" in monitor.states("s1"), 10, "motion start")
    started = time.monotonic()
    adapter.stop()
    final = monitor.wait_final("s1", timeout=5)
    assert final.state == "failed" and final.reason.startswith("adapter stopped"), final.reason
    assert "control exception" in final.reason and "preempted" in final.reason, final.reason
    assert time.monotonic() - started < 5
