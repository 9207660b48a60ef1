"""The adapter kinds: one table that `shopfloor agent KIND` (and its --help), the in-process
team (`shopfloor run --sim-agents`, `shopfloor sim-agents`) and `docs/bus.md` read.

Each row names the module whose `main(config, argv)` runs the kind as its own process, says
which agents of a cell it can stand for (robots or workers) and how the team builds it. A cell
picks an agent's kind with `adapter:` (runtime.cell.loader reads the field; `choices` here
judges it); without one a robot gets `sim` and a worker `human`. A new kind is its module
plus one row, with the row's builder of a few lines beside it. The builders import their
kind's module only when called, so reading the table loads no adapter (franka's loads
hardware bindings).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

from runtime.bus.interface import Bus
from runtime.cell.model import AdapterChoice, AgentKind, Cell
from runtime.errors import CellError, ShopfloorError

if TYPE_CHECKING:
    from agents.human import Responder
    from agents.protocol import Adapter
    from agents.sim import Fault


@dataclass(frozen=True)
class Seat:
    """One agent's place in a team: what its kind's builder gets."""

    bus: Bus
    agent: str
    heartbeat_period: float
    choice: AdapterChoice
    journal: Path | None = None
    faults: tuple[Fault, ...] = ()  # --inject for this agent
    responder: Callable[[], Responder] | None = None  # a worker's answers; None: scripted


@dataclass(frozen=True)
class AdapterKind:
    """One row of the table."""

    name: str
    module: str  # its `main(config, argv)` runs one adapter as a process
    description: str  # one line, for --help and the docs
    stands_for: AgentKind  # the cell agents it can be
    build: Callable[[Seat], Adapter]  # one adapter of an in-process team, not yet started
    config: str | None = None  # what its own file is, where it needs one (`adapter: {config}`)


def _sim(seat: Seat) -> Adapter:
    from agents.sim import SimArm

    return SimArm(seat.bus, seat.agent, seat.heartbeat_period, faults=list(seat.faults),
                  journal=seat.journal)


def _human(seat: Seat) -> Adapter:
    from agents.human import HumanProxy, ScriptedResponder

    if any(f.kind != "fail" for f in seat.faults):
        raise ShopfloorError(f"--inject {seat.agent}: a scripted worker can only 'fail' "
                             "(answer 'problem'); hang/crash/silent are for robots")
    answers = seat.responder() if seat.responder is not None else ScriptedResponder(
        None, [f.at for f in seat.faults])
    return HumanProxy(seat.bus, seat.agent, answers, seat.heartbeat_period, journal=seat.journal)


def _franka(seat: Seat) -> Adapter:
    # The arm file is checked before the adapter loads franky, so a bad one fails without
    # the bindings.
    from agents.franka.config import ArmConfig

    config = str(seat.choice.config)
    if seat.faults:
        raise ShopfloorError(f"--inject {seat.agent}: faults are for simulated agents; "
                             f"{seat.agent} is a Franka arm")
    arm = ArmConfig.load(config)
    if arm.arm != seat.agent:
        raise ShopfloorError(f"{config}: agent is {arm.arm!r}, but it was given for "
                             f"{seat.agent!r}")
    from agents.franka.adapter import FrankaAdapter

    if seat.choice.host:
        arm = replace(arm, host=seat.choice.host)
    return FrankaAdapter(seat.bus, arm, seat.heartbeat_period, journal=seat.journal)


KINDS: dict[str, AdapterKind] = {k.name: k for k in (
    AdapterKind("sim", "agents.sim",
                "simulated arm: sleeps each action's duration, injects faults",
                AgentKind.ROBOT, _sim),
    AdapterKind("franka", "agents.franka.adapter", "Franka arm through libfranka (franky)",
                AgentKind.ROBOT, _franka, config="its arm file, e.g. deploy/franka_robot1.yaml"),
    AdapterKind("human", "agents.human", "human worker proxy: orders through a responder",
                AgentKind.HUMAN, _human),
)}
DEFAULT = {AgentKind.ROBOT: "sim", AgentKind.HUMAN: "human"}  # an agent without `adapter:`


def _check(file: str, where: str, agent_kind: AgentKind, choice: AdapterChoice) -> AdapterKind:
    """The row `choice` names, if it can stand for an agent of `agent_kind` with what it
    was given; else a CellError naming `file` and the field `where`."""
    kind = KINDS.get(choice.kind)
    fits = [k.name for k in KINDS.values() if k.stands_for is agent_kind]
    if kind is None:
        raise CellError(file, where, f"unknown adapter kind {choice.kind!r} ({agent_kind} "
                        f"adapters: {', '.join(fits)})")
    if kind.stands_for is not agent_kind:
        raise CellError(file, where, f"{kind.name!r} is an adapter for a {kind.stands_for}, "
                        f"not a {agent_kind} ({agent_kind} adapters: {', '.join(fits)})")
    if kind.config and not choice.config:
        raise CellError(file, where, f"the {kind.name} adapter needs {kind.config}: "
                        f"{{kind: {kind.name}, config: FILE}}")
    if choice.config and not kind.config:
        raise CellError(file, f"{where}.config", f"the {kind.name} adapter takes no file")
    if choice.host and not kind.config:
        raise CellError(file, f"{where}.host", f"the {kind.name} adapter has no host")
    return kind


def choices(cell: Cell, overrides: Mapping[str, AdapterChoice] | None = None
            ) -> dict[str, tuple[AdapterKind, AdapterChoice]]:
    """Each agent's adapter: from `overrides` (the command line's, e.g. --franka), else its
    `adapter:` in the cell file, else its kind's default; every one checked."""
    out = {}
    for name, agent in cell.agents.items():
        if overrides and name in overrides:
            choice, file, where = overrides[name], "command line", f"adapter of {name}"
        else:
            choice = agent.adapter or AdapterChoice(DEFAULT[agent.kind])
            file, where = cell.source, f"agents.{name}.adapter"
        out[name] = (_check(file, where, agent.kind, choice), choice)
    return out
