"""Start the adapters for a whole cell in one process: simulated arms and human proxies.

`shopfloor run --sim-agents` uses this so one command runs a cell end to end; `shopfloor
sim-agents` runs the same team as a separate process (it then survives a daemon restart).
"""

from __future__ import annotations

from agents.human import HumanProxy, ScriptedResponder
from agents.protocol import Adapter
from agents.sim import Fault, SimArm
from runtime.bus import Bus
from runtime.errors import ShopfloorError
from runtime.model import Cell


def start_team(cell: Cell, bus: Bus, *, time_scale: float, faults: dict[str, list[Fault]],
               human_delay: float | None = None) -> list[Adapter]:
    """One SimArm per robot and one scripted HumanProxy per human, all started."""
    period = cell.execution.heartbeat_period
    team: list[Adapter] = []
    for name, agent in cell.agents.items():
        mine = faults.get(name, [])
        if agent.is_robot:
            team.append(SimArm(bus, name, period, time_scale=time_scale, faults=mine))
            continue
        if any(f.kind != "fail" for f in mine):
            raise ShopfloorError(f"--inject {name}: a scripted worker can only 'fail' "
                                 "(answer 'problem'); hang/crash/silent are for robots")
        delay = human_delay if human_delay is not None else time_scale * cell.duration("pick")
        responder = ScriptedResponder(delay, [f.at for f in mine])
        team.append(HumanProxy(bus, name, responder, period))
    for adapter in team:
        adapter.start()
    return team


def stop_team(team: list[Adapter]) -> None:
    for adapter in team:
        if not adapter.dead:
            adapter.stop(timeout=2.0)
