"""Start the adapters for a whole cell in one process: arms and human proxies.

`shopfloor run --sim-agents` uses this so one command runs a cell end to end; `shopfloor
sim-agents` runs the same team as a separate process (it then survives a daemon restart).
A robot with a Franka config gets the libfranka adapter instead of a simulated arm.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

from agents.human import HumanProxy, Responder, ScriptedResponder
from agents.protocol import Adapter
from agents.sim import Fault, SimArm
from runtime.bus.interface import Bus
from runtime.cell.model import Cell
from runtime.errors import ShopfloorError


def start_team(cell: Cell, bus: Bus, *, time_scale: float, faults: dict[str, list[Fault]],
               human_delay: float | None = None,
               franka: dict[str, tuple[str, str | None]] | None = None,
               responder: Callable[[], Responder] | None = None) -> list[Adapter]:
    """Per robot a SimArm, or a FrankaAdapter where `franka` maps it to (config file, host or
    None); per human a HumanProxy answered by a new `responder()` (the console or speech,
    which the caller builds from `hmi`), or by a script when there is none. All started."""
    period = cell.execution.heartbeat_period
    team: list[Adapter] = []
    for name, agent in cell.agents.items():
        mine = faults.get(name, [])
        if agent.is_robot and franka and name in franka:
            team.append(_franka(bus, name, *franka[name], period))
            continue
        if agent.is_robot:
            team.append(SimArm(bus, name, period, time_scale=time_scale, faults=mine))
            continue
        if any(f.kind != "fail" for f in mine):
            raise ShopfloorError(f"--inject {name}: a scripted worker can only 'fail' "
                                 "(answer 'problem'); hang/crash/silent are for robots")
        if responder is not None:
            answers = responder()
        else:
            delay = human_delay if human_delay is not None else time_scale * cell.duration("pick")
            answers = ScriptedResponder(delay, [f.at for f in mine])
        team.append(HumanProxy(bus, name, answers, period))
    for adapter in team:
        adapter.start()
    return team


def _franka(bus: Bus, name: str, config: str, host: str | None, period: float) -> Adapter:
    # Both load only when a Franka is asked for: the config pinocchio, the adapter franky.
    # The file is checked before franky loads, so a bad one fails without the bindings.
    from agents.franka.config import ArmConfig

    arm = ArmConfig.load(config)
    if arm.arm != name:
        raise ShopfloorError(f"{config}: agent is {arm.arm!r}, but it was given for {name!r}")
    from agents.franka.adapter import FrankaAdapter

    return FrankaAdapter(bus, replace(arm, host=host) if host else arm, period)


def stop_team(team: list[Adapter]) -> None:
    for adapter in team:
        if not adapter.dead:
            adapter.stop(timeout=2.0)
