"""The Franka adapter: one Franka arm on the bus, driven over libfranka (through franky).

`FrankaAdapter` turns bus commands into the motion layer's primitives (agents.franka.arm)
and keeps the arm's connection: while the arm cannot be reached every command fails at once
with the reason, heartbeats stop (so the dispatcher sees the arm as gone), and a supervisor
reconnects with exponential backoff, resuming heartbeats once the arm answers again.

COOPERATE ends when the human partner's own status for the same action is final (the worker
said "finish" to their HMI); the reached pose is the learned coordinate, returned in the
status's `learned` and published as a Knowledge update on `knowledge/<arm>`.

Run one arm: `shopfloor agent franka --config deploy/franka_robot1.yaml` (docs/franka.md).
"""

from __future__ import annotations

import argparse
import json
import logging
import threading
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from agents.franka.arm import ConnectionLost, FrankaArm, MotionError
from agents.franka.config import ArmConfig, pose_record
from agents.journal import configured_journal
from agents.protocol import Adapter, AgentConfig, Outcome, Report, serve
from runtime.bus.interface import Bus
from runtime.bus.messages import Command, Knowledge, Message, Query, Status
from runtime.errors import ShopfloorError

log = logging.getLogger(__name__)


def pose_value(cell_pose: np.ndarray) -> list[float]:
    """A learned pose as the bus carries it: [x, y, z, qx, qy, qz, qw] in the cell frame."""
    quat = pin.Quaternion(cell_pose[:3, :3]).coeffs()
    return [round(float(v), 5) for v in (*cell_pose[:3, 3], *quat)]


class FrankaAdapter(Adapter):
    """A Franka arm as a bus agent. `execute` runs one primitive on the real (or simulated)
    arm; failures come back as failed statuses with the motion layer's reason."""

    def __init__(self, bus: Bus, config: ArmConfig, heartbeat_period: float = 0.5,
                 arm: FrankaArm | None = None, *, journal: str | Path | None = None) -> None:
        super().__init__(bus, config.arm, heartbeat_period, journal=journal)
        self.config = config
        self.arm = arm or FrankaArm(config)
        self.last_error: str | None = None
        self._arm_lock = threading.Lock()  # one user of the arm at a time
        self._halting = threading.Event()  # set first thing in stop()
        self._supervisor: threading.Thread | None = None

    # -- connection --

    def start(self) -> None:
        """Try the arm once, then take commands; the supervisor keeps the link."""
        with self._arm_lock:
            self._connect()
        super().start()
        self._supervisor = threading.Thread(target=self._supervise, name=f"{self.agent_id}-link",
                                            daemon=True)
        self._supervisor.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Preempt a running motion (its command fails "adapter stopped"), then stop."""
        self._halting.set()
        self.arm.halt()
        super().stop(timeout)
        if self._supervisor is not None:
            self._supervisor.join(timeout)
        self.arm.disconnect()

    def _connect(self) -> bool:
        try:
            self.arm.connect()
        except ConnectionLost as err:
            self._unreachable(err.reason)
            return False
        if self.last_error is not None:
            log.info("%s: robot at %s is back", self.agent_id, self.config.host)
        self.last_error = None
        self.resume_heartbeats()
        return True

    def _unreachable(self, reason: str) -> None:
        if self.last_error is None:
            log.warning("%s: %s; heartbeats paused", self.agent_id, reason)
        self.last_error = reason
        self.pause_heartbeats()

    def _supervise(self) -> None:
        """Probe the idle arm every heartbeat period; reconnect with exponential backoff."""
        delay = self.config.reconnect_initial_s
        while not self.stopping.is_set():
            if self.arm.connected:
                delay = self.config.reconnect_initial_s
                if self._arm_lock.acquire(blocking=False):
                    try:
                        if not self.arm.check_alive():
                            self._unreachable(f"lost robot at {self.config.host}")
                    finally:
                        self._arm_lock.release()
                self.stopping.wait(self.heartbeat_period)
                continue
            if self.stopping.wait(delay):
                return
            with self._arm_lock:
                if not self.arm.connected and not self._connect():
                    delay = min(delay * 2, self.config.reconnect_max_s)

    # -- commands --

    def execute(self, cmd: Command, report: Report) -> Outcome:
        with self._arm_lock:
            if self._halting.is_set():
                return Outcome(False, "adapter stopped")
            if not self.arm.connected:
                return Outcome(False, f"robot unreachable: {self.last_error}")
            self.arm.on_motion_start = lambda label: report(label, None)
            try:
                return self._dispatch(cmd, report)
            except ConnectionLost as err:
                self._unreachable(err.reason)
                return Outcome(False, err.reason)
            except MotionError as err:
                if self._halting.is_set():
                    return Outcome(False, f"adapter stopped ({err.reason})")
                return Outcome(False, err.reason)
            finally:
                self.arm.on_motion_start = None

    def _dispatch(self, cmd: Command, report: Report) -> Outcome:
        d = cmd.details
        if cmd.action == "pick":
            width = self.arm.pick(_text(d, "location"), d.get("part"))
            report(f"holding {d.get('part') or 'a part'} ({width * 1000:.1f} mm)", 1.0)
        elif cmd.action in ("place", "assemble"):
            # ASSEMBLE puts the held part onto the host part: a PLACE at that location.
            self.arm.place(_text(d, "location"))
        elif cmd.action == "move":
            waypoints = d.get("waypoints") or self.config.paths.get(str(d.get("path")), ())
            self.arm.move(_text(d, "from"), _text(d, "to"), _points(waypoints))
        elif cmd.action == "cooperate":
            return self._cooperate(cmd, report)
        else:
            raise MotionError(f"{cmd.action.upper()} is not a Franka primitive")
        return Outcome(True)

    def _cooperate(self, cmd: Command, report: Report) -> Outcome:
        """Compliant until a partner's status for this action is final, then learn the pose."""
        partners = [a for a in cmd.agents if a != self.agent_id]
        if not partners:
            raise MotionError("COOPERATE needs a partner to guide the arm")
        location = cmd.details.get("location")
        finish = threading.Event()
        answers: dict[str, Status] = {}

        def on_status(msg: Message) -> None:
            if isinstance(msg, Status) and msg.action_id == cmd.action_id and msg.final:
                answers[msg.agent] = msg
                finish.set()

        def end_on_stop() -> None:
            while not finish.wait(0.1):
                if self._halting.is_set():
                    finish.set()

        subs = [self.bus.subscribe(self.bus.keys.status(p), on_status) for p in partners]
        threading.Thread(target=end_on_stop, name=f"{self.agent_id}-coop", daemon=True).start()
        try:
            # A partner may have answered before we listened: ask for its recorded status.
            for partner in partners:
                self.bus.publish(self.bus.keys.cmd(partner), Query(
                    cell=self.bus.cell, action_id=cmd.action_id,
                    plan_version=cmd.plan_version, agent=partner))
            report(f"compliant, following {', '.join(partners)} until 'finish'", None)
            learned = self.arm.cooperate(location, finish)
        finally:
            finish.set()
            for sub in subs:
                self.bus.undeclare(sub)
        if self._halting.is_set() and not answers:
            return Outcome(False, "adapter stopped")
        failed = [s for s in answers.values() if s.state != "succeeded"]
        if failed:
            if location is not None:
                self.arm.learned.pop(location, None)
            return Outcome(False, f"{failed[0].agent} ended the guidance: {failed[0].reason}")
        item = str(cmd.details.get("info") or f"pose_{location or 'guided'}")
        value = pose_value(learned)
        self.bus.publish(self.bus.keys.knowledge(self.agent_id), Knowledge(
            cell=self.bus.cell, action_id=cmd.action_id, plan_version=cmd.plan_version,
            agent=self.agent_id, item=item, known=True, value=value,
            source=f"{self.agent_id} guided by {', '.join(sorted(answers))}"))
        report(f"learned {item} at {pose_record(learned)['xyz']}", 1.0)
        return Outcome(True, learned=[{"item": item, "value": value}])


def _text(details: dict[str, Any], key: str) -> str:
    value = details.get(key)
    if not isinstance(value, str) or not value:
        raise MotionError(f"command details need {key!r} (a location name)")
    return value


def _points(waypoints: Any) -> list[Sequence[float]]:
    """Waypoints as [x, y, z] lists in the cell frame."""
    points = list(waypoints or ())
    for point in points:
        if (not isinstance(point, list | tuple) or len(point) != 3
                or not all(isinstance(v, int | float) for v in point)):
            raise MotionError(f"waypoint {point!r} is not [x, y, z]")
    return points


def check(config: ArmConfig) -> dict[str, Any]:
    """Connect once and read the arm's state: what `--check` prints."""
    arm = FrankaArm(config)
    try:
        arm.connect()
    except ConnectionLost as err:
        raise ShopfloorError(err.reason) from err
    try:
        return {"agent": config.arm, "host": config.host,
                "tcp": pose_record(config.to_cell(arm.pose())),
                "gripper_width": round(arm.gripper_width(), 5)}
    finally:
        arm.disconnect()


def main(config_path: str, argv: list[str]) -> int:
    """`shopfloor agent franka --config FILE [--host ADDR] [--check [--json]]`: one arm's
    adapter as its own process until SIGTERM."""
    parser = argparse.ArgumentParser(
        prog="shopfloor agent franka",
        description="Run one Franka arm's adapter on the bus until SIGTERM. The YAML holds "
        "cell, agent, bus, heartbeat_period, journal and the arm: robot.host, base pose, named "
        "poses per location, paths, part widths, motion, gripper, cooperate and reconnect settings "
        "(see deploy/franka_robot1.yaml).",
    )
    parser.add_argument("--host", help="override robot.host, e.g. a simulator's loopback address")
    parser.add_argument("--check", action="store_true",
                        help="connect once, print the arm's TCP pose and gripper width, exit")
    parser.add_argument("--json", action="store_true", help="with --check: print JSON")
    args = parser.parse_args(argv)
    agent_config = AgentConfig.load(config_path)
    arm_config = ArmConfig.load(config_path)
    if args.host:
        arm_config = replace(arm_config, host=args.host)
    if args.check:
        state = check(arm_config)
        if args.json:
            print(json.dumps(state))
        else:
            print(f"{state['agent']} at {state['host']}: TCP {state['tcp']['xyz']} m, "
                  f"rpy {state['tcp']['rpy_deg']} deg, gripper {state['gripper_width']} m")
        return 0

    journal = configured_journal(agent_config.options.get("journal"), agent_config.cell,
                                 agent_config.agent, agent_config.source)

    def make(bus: Bus, conf: AgentConfig) -> FrankaAdapter:
        return FrankaAdapter(bus, arm_config, conf.heartbeat_period, journal=journal)

    return serve(agent_config, make, "franka")
