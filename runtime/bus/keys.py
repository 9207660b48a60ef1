"""Key expressions: the one place that names every key of a cell on the bus.

Every key lives under `shopfloor/<cell>/`; ids inside keys are checked so that one id
names exactly one key chunk and can never address other keys.
"""

from __future__ import annotations

from runtime.cell.ids import KEY_SPECIALS, id_problem
from runtime.errors import ShopfloorError

ROOT = "shopfloor"
# A factory's own keys live under a root of their own, so no cell name can reach them.
FACTORY_ROOT = "shopfloor-factory"
__all__ = ["FACTORY_ROOT", "KEY_SPECIALS", "ROOT", "FactoryKeys", "Keys", "check_id"]


def check_id(kind: str, value: str) -> str:
    """Validate an id used inside a key expression, so it names exactly one key chunk (the
    rule `shopfloor validate` applies to the cell's names, `runtime.cell.ids`)."""
    problem = id_problem(value)
    if problem:
        raise ShopfloorError(f"invalid {kind} id {value!r}: {problem}")
    return value


class Keys:
    """Key expressions of one cell, all under `shopfloor/<cell>/`."""

    def __init__(self, cell: str) -> None:
        self.cell = check_id("cell", cell)
        self.prefix = f"{ROOT}/{cell}"

    def cmd(self, agent: str) -> str:
        """Commands and queries for one agent."""
        return f"{self.prefix}/agent/{check_id('agent', agent)}/cmd"

    def status(self, agent: str = "*") -> str:
        """Status replies of one agent (default: every agent)."""
        return f"{self.prefix}/agent/{_id_or_star(agent)}/status"

    def heartbeat(self, agent: str = "*") -> str:
        """Liveness of one agent (default: every agent)."""
        return f"{self.prefix}/agent/{_id_or_star(agent)}/heartbeat"

    def knowledge(self, agent: str = "*") -> str:
        """Information-level updates of one agent (default: every agent)."""
        return f"{self.prefix}/knowledge/{_id_or_star(agent)}"

    def plan(self) -> str:
        """The current plan and schedule."""
        return f"{self.prefix}/plan"

    def events(self) -> str:
        """The daemon's monitor stream."""
        return f"{self.prefix}/events"

    def state(self) -> str:
        """The queryable that answers the daemon's current state."""
        return f"{self.prefix}/state"

    def order(self) -> str:
        """New goals submitted at run time."""
        return f"{self.prefix}/order"

    def control(self) -> str:
        """An operator's controls of a run: pause, resume, cancel, orders, agents in or out
        of service."""
        return f"{self.prefix}/control"

    def quote(self) -> str:
        """The queryable that answers a factory's call for quotes for an order."""
        return f"{self.prefix}/quote"

    def all_status(self) -> str:
        """Every agent's statuses: what the dispatcher follows."""
        return self.status("*")

    def all_heartbeats(self) -> str:
        """Every agent's heartbeats: how the dispatcher tells who is alive."""
        return self.heartbeat("*")

    def all_knowledge(self) -> str:
        """Every agent's knowledge updates: what triggers replanning."""
        return self.knowledge("*")

    def daemon(self, holder: str) -> str:
        """The liveliness token of the cell's one running daemon; `holder` says who it is."""
        return f"{self.prefix}/daemon/{check_id('daemon', holder)}"

    def daemons(self) -> str:
        """Every daemon token of the cell: more than one means two daemons."""
        return f"{self.prefix}/daemon/*"

    def agent_in(self, key: str) -> str | None:
        """The agent a key belongs to (`agent/<id>/...` or `knowledge/<id>`), or None."""
        chunks = key.removeprefix(self.prefix + "/").split("/")
        if len(chunks) >= 2 and chunks[0] in ("agent", "knowledge"):
            return chunks[1]
        return None

    def channel_of(self, key: str) -> str | None:
        """What a key of this cell carries: cmd, status, heartbeat, knowledge, plan, events,
        order, control or state (None for a key outside the scheme)."""
        chunks = key.removeprefix(self.prefix + "/").split("/")
        if len(chunks) == 3 and chunks[0] == "agent" and chunks[2] in ("cmd", "status", "heartbeat"):
            return chunks[2]
        if len(chunks) == 2 and chunks[0] == "knowledge":
            return "knowledge"
        if len(chunks) == 1 and chunks[0] in ("plan", "events", "order", "control", "state",
                                                "quote"):
            return chunks[0]
        return None

    def everything(self) -> str:
        """Every key of the cell, for monitors and recorders."""
        return f"{self.prefix}/**"


class FactoryKeys:
    """Key expressions of one factory: its coordinator's, all under
    `shopfloor-factory/<factory>/`, and the cells' own keys it reaches across cells."""

    def __init__(self, factory: str) -> None:
        self.factory = check_id("factory", factory)
        self.prefix = f"{FACTORY_ROOT}/{factory}"

    def order(self) -> str:
        """The coordinator's queryable that takes an order for the factory."""
        return f"{self.prefix}/order"

    def state(self) -> str:
        """The coordinator's queryable that answers its state (orders, quotes, cells)."""
        return f"{self.prefix}/state"

    def events(self) -> str:
        """The coordinator's stream: quotes, assignments, refusals, moves."""
        return f"{self.prefix}/events"

    def coordinator(self, holder: str) -> str:
        """The liveliness token of the factory's one coordinator."""
        return f"{self.prefix}/coordinator/{check_id('coordinator', holder)}"

    def coordinators(self) -> str:
        return f"{self.prefix}/coordinator/*"

    @staticmethod
    def cell_of(key: str) -> str | None:
        """The cell a cell key (`shopfloor/<cell>/...`) belongs to, or None."""
        chunks = key.split("/")
        return chunks[1] if len(chunks) > 2 and chunks[0] == ROOT else None

    def everything(self) -> str:
        return f"{self.prefix}/**"


def _id_or_star(agent: str) -> str:
    return agent if agent == "*" else check_id("agent", agent)
