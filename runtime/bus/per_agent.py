"""A `Bus` for several agents in one process, each speaking through its own session.

On a secure bus every agent has its own identity, and access control lets a session say
only what its identity may. A team of adapters in one process (`shopfloor sim-agents`,
`shopfloor run --sim-agents`) therefore gets one session per agent; `PerAgentBus` hands
each call to the session of the agent whose key it names, so the team's code is the same
on one shared session or on many.
"""

from __future__ import annotations

import queue
from collections.abc import Callable, Iterable, Mapping
from typing import Any

from runtime.bus.interface import Bus
from runtime.bus.keys import Keys
from runtime.bus.messages import Message, Rejected
from runtime.errors import ShopfloorError


class PerAgentBus:
    """Routes each call to the bus of the agent its key belongs to (`agent/<id>/...`,
    `knowledge/<id>`); keys of no agent (plan, events, order, state) are refused, and so are
    the daemon's own calls (the event queue, the state query): no agent may use them.
    Closes every bus on `close()`."""

    def __init__(self, cell: str, buses: Mapping[str, Bus]) -> None:
        if not buses:
            raise ShopfloorError("a per-agent bus needs at least one agent")
        self.keys = Keys(cell)
        self.cell = cell
        self._buses = dict(buses)
        self._owner: dict[int, Bus] = {}  # id(handle) -> the bus that made it

    def __enter__(self) -> PerAgentBus:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def _bus(self, key: str) -> Bus:
        agent = self.keys.agent_in(key)
        if agent not in self._buses:
            raise ShopfloorError(f"{key}: not a key of one of the agents {', '.join(self._buses)}")
        return self._buses[agent]

    def _made(self, bus: Bus, handle: Any) -> Any:
        self._owner[id(handle)] = bus
        return handle

    @property
    def closed(self) -> bool:
        return all(bus.closed for bus in self._buses.values())

    def publish(self, key: str, msg: Message) -> None:
        self._bus(key).publish(key, msg)

    def subscribe(self, key: str, callback: Callable[[Message], None],
                  on_reject: Callable[[Rejected], None] | None = None) -> Any:
        bus = self._bus(key)
        return self._made(bus, bus.subscribe(key, callback, on_reject))

    def queue_subscribe(self, keys: Iterable[str]) -> queue.Queue[Message | Rejected]:
        raise ShopfloorError("agents take callbacks; the event queue is the daemon's")

    def declare_token(self, key: str) -> Any:
        bus = self._bus(key)
        return self._made(bus, bus.declare_token(key))

    def live_tokens(self, key: str, timeout: float = 1.0) -> list[str]:
        return self._bus(key).live_tokens(key, timeout)

    def declare_state_queryable(self, fn: Callable[[], dict[str, Any]]) -> Any:
        raise ShopfloorError("agents do not answer the state query")

    def query_state(self, timeout: float = 1.0) -> dict[str, Any] | None:
        raise ShopfloorError("agents do not query the daemon's state")

    def wait_for_subscriber(self, key: str, timeout: float) -> bool:
        return self._bus(key).wait_for_subscriber(key, timeout)

    def undeclare(self, entity: Any) -> None:
        bus = self._owner.pop(id(entity), None)
        if bus is not None:
            bus.undeclare(entity)

    def close(self) -> None:
        for bus in self._buses.values():
            bus.close()
