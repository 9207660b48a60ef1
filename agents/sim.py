"""A simulated manipulator: runs every action by waiting its nominal duration.

It lets the whole runtime (planning, dispatch, replanning) run without hardware and injects
the faults the dispatcher must survive: a failed action, a hung action, a crashed process
and a silent (unreachable) agent. Each action takes the duration its command carries, which
the daemon has already scaled by its `--time-scale`; the arm's own `time_scale` (default 1)
multiplies it again only for benchmarks and tests that talk to the arm directly (0 = instant).
"""

from __future__ import annotations

import argparse
import hashlib
import logging
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agents.journal import configured_journal
from agents.protocol import Adapter, AgentConfig, Outcome, Report, serve
from runtime.bus.interface import Bus
from runtime.bus.keys import check_id
from runtime.bus.messages import Command
from runtime.errors import ShopfloorError

FAULT_KINDS = ("fail", "hang", "crash", "silent")
PROGRESS_STEPS = 4

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Fault:
    """A fault hitting the `at`-th command (1-based) the agent receives:
    fail -> failed "injected failure"; hang -> never finishes, heartbeats go on;
    crash -> everything stops, as if the process died; silent -> heartbeats and statuses
    stop but the action still completes."""

    kind: str
    at: int

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ShopfloorError(f"fault kind must be one of {FAULT_KINDS}, got {self.kind!r}")
        if type(self.at) is not int or self.at < 1:
            raise ShopfloorError(f"fault 'at' must be a command number >= 1, got {self.at!r}")


def parse_fault(text: str) -> tuple[str, Fault]:
    """Parse "AGENT:KIND:K" (as given to `--inject`), e.g. "robot1:fail:2"."""
    parts = text.split(":")
    if len(parts) != 3 or not parts[2].strip().isdigit():
        raise ShopfloorError(f"fault {text!r}: expected AGENT:KIND:K, e.g. robot1:fail:2")
    agent, kind, at = (p.strip() for p in parts)
    return check_id("agent", agent), Fault(kind, int(at))


def faults_from_config(entries: Any, where: str = "faults") -> list[Fault]:
    """Faults from a config list of {"kind": ..., "at": k}."""
    if entries is None:
        return []
    if not isinstance(entries, list):
        raise ShopfloorError(f"{where}: must be a list of {{kind, at}}")
    faults = []
    for i, entry in enumerate(entries):
        if not isinstance(entry, dict) or set(entry) != {"kind", "at"}:
            raise ShopfloorError(f"{where}[{i}]: must be {{kind: ..., at: k}}, got {entry!r}")
        try:
            faults.append(Fault(entry["kind"], entry["at"]))
        except ShopfloorError as err:
            raise ShopfloorError(f"{where}[{i}]: {err}") from err
    return faults


def learned_pose(location: str) -> list[float]:
    """A reproducible pose [x, y, z, qx, qy, qz, qw] (m, quaternion) for a location, as a
    guided arm would record it: inside a Panda's workspace, gripper pointing down."""
    digest = hashlib.sha256(location.encode()).digest()
    u = [b / 255 for b in digest[:3]]
    return [round(0.3 + 0.4 * u[0], 4), round(-0.3 + 0.6 * u[1], 4), round(0.1 + 0.4 * u[2], 4),
            1.0, 0.0, 0.0, 0.0]


class SimArm(Adapter):
    """A manipulator that sleeps the command's `duration` (times `time_scale`, 1 unless a
    test or benchmark wants it faster) per action, reporting progress."""

    def __init__(self, bus: Bus, agent_id: str, heartbeat_period: float = 0.5, *,
                 time_scale: float = 1.0, faults: Iterable[Fault] = (),
                 journal: str | Path | None = None) -> None:
        super().__init__(bus, agent_id, heartbeat_period, journal=journal)
        if time_scale < 0:
            raise ShopfloorError(f"time_scale must be >= 0, got {time_scale}")
        self.time_scale = time_scale
        self.faults = {f.at: f for f in faults}
        self._armed: dict[str | None, Fault] = {}

    def on_receive(self, cmd: Command, count: int) -> None:
        fault = self.faults.get(count)
        if fault is None:
            return
        if fault.kind == "silent":
            self.mute()  # from now on nobody hears this agent, not even "accepted"
        self._armed[cmd.action_id] = fault

    def execute(self, cmd: Command, report: Report) -> Outcome:
        fault = self._armed.pop(cmd.action_id, None)
        kind = fault.kind if fault else None
        total = cmd.duration * self.time_scale
        if kind == "hang":
            self.stopping.wait()
            return Outcome(False, "adapter stopped")
        if kind in ("fail", "crash"):
            self.stopping.wait(total / 2)
            if kind == "crash":
                self.die()
            return Outcome(False, "injected failure")
        for step in range(1, PROGRESS_STEPS + 1):
            if total > 0:
                if self.stopping.wait(total / PROGRESS_STEPS):
                    return Outcome(False, "adapter stopped")
                report(f"{cmd.action} {step}/{PROGRESS_STEPS}", step / PROGRESS_STEPS)
        return Outcome(True, learned=self._learned(cmd))

    def _learned(self, cmd: Command) -> list[dict[str, Any]]:
        info = cmd.details.get("info")
        if cmd.action != "cooperate" or cmd.role != "lead" or info is None:
            return []
        where = str(cmd.details.get("location") or (cmd.args[-1] if cmd.args else info))
        return [{"item": str(info), "value": learned_pose(where)}]


def main(config_path: str, argv: list[str]) -> int:
    """`shopfloor agent sim --config FILE [--time-scale X] [--inject KIND:K ...]`: one
    simulated arm as its own process until SIGTERM. The YAML holds cell, agent, bus,
    heartbeat_period, time_scale, faults and journal."""
    parser = argparse.ArgumentParser(
        prog="shopfloor agent sim",
        description="Run one simulated arm on the bus until SIGTERM. Each action takes the "
        "duration its command carries (already scaled by the daemon's --time-scale).",
    )
    parser.add_argument("--time-scale", type=float,
                        help="override the config's time_scale: a factor on each command's "
                        "duration, on top of the daemon's scaling (default 1: as commanded; "
                        "0: instant, for benchmarks)")
    parser.add_argument("--inject", action="append", default=[], metavar="KIND:K",
                        help="add a fault for this agent's K-th command (fail|hang|crash|silent)")
    args = parser.parse_args(argv)
    config = AgentConfig.load(config_path)
    opts = dict(config.options)
    faults = faults_from_config(opts.pop("faults", None), f"{config.source}: faults")
    faults += [parse_fault(f"{config.agent}:{spec}")[1] for spec in args.inject]
    journal = configured_journal(opts.pop("journal", None), config.cell, config.agent,
                                 config.source)
    time_scale = opts.pop("time_scale", 1.0)
    if args.time_scale is not None:
        time_scale = args.time_scale
    if type(time_scale) not in (int, float):
        raise ShopfloorError(f"{config.source}: time_scale: must be a number >= 0")
    if opts:
        raise ShopfloorError(f"{config.source}: unknown key(s) {', '.join(sorted(opts))}")
    if time_scale != 1:
        log.info("shopfloor agent sim %s: time_scale %g multiplies the durations the daemon "
                 "already scaled", config.agent, time_scale)

    def make(bus: Bus, conf: AgentConfig) -> SimArm:
        return SimArm(bus, conf.agent, conf.heartbeat_period, time_scale=float(time_scale),
                      faults=faults, journal=journal)

    return serve(config, make, "sim")
