"""Start the adapters for a whole cell in one process: arms and human proxies.

`shopfloor run --sim-agents` uses this so one command runs a cell end to end; `shopfloor
sim-agents` runs the same team as a separate process (it then survives a daemon restart).
A robot with a Franka config gets the libfranka adapter instead of a simulated arm. Every
adapter follows each command's duration as the daemon sent it, and with a journal directory
keeps its execution record there (agents.journal), one file per agent.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from agents.human import HumanProxy, Responder, ScriptedResponder
from agents.journal import journal_file
from agents.protocol import Adapter
from agents.sim import Fault, SimArm
from runtime.bus.interface import Bus
from runtime.cell.model import Cell
from runtime.errors import ShopfloorError


def start_team(cell: Cell, bus: Bus, *, faults: dict[str, list[Fault]],
               franka: dict[str, tuple[str, str | None]] | None = None,
               responder: Callable[[], Responder] | None = None,
               journal_dir: str | Path | None = None) -> list[Adapter]:
    """Per robot a SimArm, or a FrankaAdapter where `franka` maps it to (config file, host or
    None); per human a HumanProxy answered by a new `responder()` (the console or speech,
    which the caller builds from `hmi`), or by a script (answering after each order's
    duration) when there is none. With `journal_dir` each keeps its journal there. All
    started. Durations are not scaled here: commands carry durations the daemon scaled."""
    team: list[Adapter] = []
    try:
        _build(team, cell, bus, faults, franka, responder, journal_dir)
    except BaseException:
        stop_team(team)  # releases the journals already opened
        raise
    for adapter in team:
        adapter.start()
    return team


def _build(team: list[Adapter], cell: Cell, bus: Bus, faults: dict[str, list[Fault]],
           franka: dict[str, tuple[str, str | None]] | None,
           responder: Callable[[], Responder] | None, journal_dir: str | Path | None) -> None:
    period = cell.execution.heartbeat_period
    for name, agent in cell.agents.items():
        mine = faults.get(name, [])
        journal = journal_file(journal_dir, cell.name, name) if journal_dir is not None else None
        if agent.is_robot and franka and name in franka:
            team.append(_franka(bus, name, *franka[name], period, journal))
            continue
        if agent.is_robot:
            team.append(SimArm(bus, name, period, faults=mine, journal=journal))
            continue
        if any(f.kind != "fail" for f in mine):
            raise ShopfloorError(f"--inject {name}: a scripted worker can only 'fail' "
                                 "(answer 'problem'); hang/crash/silent are for robots")
        answers = responder() if responder is not None else ScriptedResponder(
            None, [f.at for f in mine])
        team.append(HumanProxy(bus, name, answers, period, journal=journal))


def _franka(bus: Bus, name: str, config: str, host: str | None, period: float,
            journal: Path | None) -> Adapter:
    # Both load only when a Franka is asked for: the config pinocchio, the adapter franky.
    # The file is checked before franky loads, so a bad one fails without the bindings.
    from agents.franka.config import ArmConfig

    arm = ArmConfig.load(config)
    if arm.arm != name:
        raise ShopfloorError(f"{config}: agent is {arm.arm!r}, but it was given for {name!r}")
    from agents.franka.adapter import FrankaAdapter

    return FrankaAdapter(bus, replace(arm, host=host) if host else arm, period, journal=journal)


def stop_team(team: list[Adapter]) -> None:
    """Stop every adapter still alive (a crashed one already stopped itself)."""
    for adapter in team:
        if not adapter.dead:
            adapter.stop(timeout=2.0)
