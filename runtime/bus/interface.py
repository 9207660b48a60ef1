"""The `Bus` interface: what the daemon, the agent adapters and the HMI need from a bus.

`runtime.bus.session.ZenohBus` is the implementation for real runs; tests use an in-memory
implementation of the same interface (`tests/support/memory_bus.py`), so the dispatcher can
be tested in-process without a network.
"""

from __future__ import annotations

import queue
from collections.abc import Callable, Iterable
from typing import Any, Protocol

from runtime.bus.keys import Keys
from runtime.bus.messages import Message, Rejected


class Bus(Protocol):
    """A bus bound to one cell. Callbacks may run on other threads: they must be quick and
    must not block on the bus."""

    keys: Keys
    cell: str

    @property
    def closed(self) -> bool:
        """True after `close()`: adapters stop publishing rather than raise."""

    def publish(self, key: str, msg: Message) -> None:
        """Publish a message; its `cell` must be this bus's cell."""

    def subscribe(self, key: str, callback: Callable[[Message], None],
                  on_reject: Callable[[Rejected], None] | None = None) -> Any:
        """Deliver every message on `key` (wildcards allowed) that passes
        `runtime.bus.screen.screen` to `callback`, the refused ones to `on_reject`; returns a
        handle for `undeclare`."""

    def queue_subscribe(self, keys: Iterable[str]) -> queue.Queue[Message | Rejected]:
        """One thread-safe queue fed by subscriptions on all `keys`, refusals included."""

    def declare_token(self, key: str) -> Any:
        """Declare a liveliness token (gone when this bus closes or its process dies);
        returns a handle for `undeclare`."""

    def live_tokens(self, key: str, timeout: float = 1.0) -> list[str]:
        """The keys of the live tokens matching `key`."""

    def declare_state_queryable(self, fn: Callable[[], dict[str, Any]]) -> Any:
        """Answer state queries with `fn()`; returns a handle for `undeclare`."""

    def query_state(self, timeout: float = 1.0) -> dict[str, Any] | None:
        """The current state from whoever answers the state query, or None."""

    def wait_for_subscriber(self, key: str, timeout: float) -> bool:
        """Wait until some subscriber matches `key`; True if one did within `timeout`."""

    def undeclare(self, entity: Any) -> None:
        """Undeclare one subscriber or queryable made by this bus."""

    def close(self) -> None:
        """Undeclare everything and release the bus."""
