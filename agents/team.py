"""Start the adapters for a whole cell in one process: arms and human proxies.

`shopfloor run --sim-agents` uses this so one command runs a cell end to end; `shopfloor
sim-agents` runs the same team as a separate process (it then survives a daemon restart).
A robot with a Franka config gets the libfranka adapter instead of a simulated arm.
"""

from __future__ import annotations

import sys

from agents.human import HumanProxy, ScriptedResponder
from agents.protocol import Adapter
from agents.sim import Fault, SimArm
from runtime.bus import Bus
from runtime.errors import ShopfloorError
from runtime.model import Cell


def start_team(cell: Cell, bus: Bus, *, time_scale: float, faults: dict[str, list[Fault]],
               human_delay: float | None = None,
               franka: dict[str, tuple[str, str | None]] | None = None,
               human: str = "scripted", audio_in: str | None = None,
               audio_out: str | None = None) -> list[Adapter]:
    """Per robot a SimArm, or a FrankaAdapter where `franka` maps it to (config file, host or
    None); per human a HumanProxy answered by a script, the text console or speech
    (`human`). All started."""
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
        if human == "scripted":
            delay = human_delay if human_delay is not None else time_scale * cell.duration("pick")
            responder = ScriptedResponder(delay, [f.at for f in mine])
        else:
            from hmi.node import build_responder  # the speech stack loads only when asked for
            from hmi.phrasing import Phrasebook

            responder = build_responder(Phrasebook(cell.hmi_templates), console=human == "console",
                                        audio_in=audio_in, audio_out=audio_out,
                                        console_out=sys.stderr)
        team.append(HumanProxy(bus, name, responder, period))
    for adapter in team:
        adapter.start()
    return team


def _franka(bus: Bus, name: str, config: str, host: str | None, period: float) -> Adapter:
    from dataclasses import replace

    from agents.franka import FrankaAdapter  # imports franky: only when a Franka is asked for
    from agents.franka_motion import ArmConfig

    arm = ArmConfig.load(config)
    if arm.arm != name:
        raise ShopfloorError(f"{config}: agent is {arm.arm!r}, but it was given for {name!r}")
    return FrankaAdapter(bus, replace(arm, host=host) if host else arm, period)


def stop_team(team: list[Adapter]) -> None:
    for adapter in team:
        if not adapter.dead:
            adapter.stop(timeout=2.0)
