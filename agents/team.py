"""Start the adapters for a whole cell in one process: arms and human proxies.

`shopfloor run --sim-agents` uses this so one command runs a cell end to end; `shopfloor
sim-agents` runs the same team as a separate process (it then survives a daemon restart).
Each agent gets the adapter kind its `adapter:` in the cell file names (agents/kinds.py; a
simulated arm per robot and a human proxy per worker by default), or the command line's
choice (`--franka`). Every adapter follows each command's duration as the daemon sent it,
and with a journal directory keeps its execution record there (agents.journal), one file per
agent.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path

from agents.human import Responder
from agents.journal import journal_file
from agents.kinds import Seat, choices
from agents.protocol import Adapter
from agents.sim import Fault
from runtime.bus.interface import Bus
from runtime.cell.model import AdapterChoice, Cell


def start_team(cell: Cell, bus: Bus, *, faults: dict[str, list[Fault]],
               adapters: Mapping[str, AdapterChoice] | None = None,
               responder: Callable[[], Responder] | None = None,
               journal_dir: str | Path | None = None) -> list[Adapter]:
    """One adapter per agent of the cell, of the kind `adapters` (the command line's
    choices) or the cell file gives it. A worker's proxy is answered by a new `responder()`
    (the console or speech, which the caller builds from `hmi`), or by a script (answering
    after each order's duration) when there is none. With `journal_dir` each keeps its
    journal there. All started. Durations are not scaled here: commands carry durations the
    daemon scaled."""
    chosen = choices(cell, adapters)  # every choice checked before the first is built
    team: list[Adapter] = []
    try:
        for name, (kind, choice) in chosen.items():
            journal = journal_file(journal_dir, cell.name, name) if journal_dir is not None \
                else None
            team.append(kind.build(Seat(bus, name, cell.execution.heartbeat_period, choice,
                                        journal, tuple(faults.get(name, ())), responder)))
    except BaseException:
        stop_team(team)  # releases the journals already opened
        raise
    for adapter in team:
        adapter.start()
    return team


def stop_team(team: list[Adapter]) -> None:
    """Stop every adapter still alive (a crashed one already stopped itself)."""
    for adapter in team:
        if not adapter.dead:
            adapter.stop(timeout=2.0)
