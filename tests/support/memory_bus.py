"""An in-memory `Bus` (runtime.bus.interface) for in-process tests of the execution layer.

Buses made on one `MemoryNetwork` reach each other like peers of one Zenoh network: a
publication goes to every matching subscription of every bus on it, the state query to the
queryable of any of them. Key expressions take Zenoh's wildcards `*` (exactly one chunk)
and `**` (any number of chunks). Every message is encoded with `to_json` and decoded for
each subscriber, as on the real bus, so what cannot cross the wire fails here too.

Delivery is synchronous: `publish` returns once every subscriber's callback has run, on
the publisher's thread, in subscription order. A test therefore sees a fixed order of
events with no sleeps; the dispatcher's queue still decouples its loop from publishers.
Within `MemoryNetwork.held()` messages are screened as they are sent but reach their
subscribers only when the block ends, all in one go: a burst that arrives at once, however
the threads happen to be scheduled.
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import threading
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

from runtime.bus.keys import Keys
from runtime.bus.messages import MAX_MESSAGE_BYTES, BusMessageError, Message, Rejected
from runtime.bus.screen import RefusalLog, screen

log = logging.getLogger(__name__)


def intersects(a: str, b: str) -> bool:
    """True when key expressions `a` and `b` match at least one key in common."""
    return _meet(tuple(a.split("/")), tuple(b.split("/")))


def _meet(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    if a and a[0] == "**":
        return _meet(a[1:], b) or (bool(b) and _meet(a, b[1:]))
    if b and b[0] == "**":
        return _meet(b, a)
    if not a or not b:
        return not a and not b
    return (a[0] == b[0] or "*" in (a[0], b[0])) and _meet(a[1:], b[1:])


@dataclass(eq=False)
class _Subscription:
    bus: MemoryBus
    key: str
    callback: Callable[[Message], None]
    on_reject: Callable[[Rejected], None] | None = None


@dataclass(eq=False)
class _Token:
    bus: MemoryBus
    key: str


@dataclass(eq=False)
class _Queryable:
    bus: MemoryBus
    key: str
    fn: Callable[[], dict[str, Any]]


_Entity = _Subscription | _Queryable | _Token


class MemoryNetwork:
    """What the buses of one test share: their subscriptions and queryables."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subscriptions: list[_Subscription] = []
        self._queryables: list[_Queryable] = []
        self._tokens: list[_Token] = []
        self._held: list[tuple[_Subscription, Message | Rejected]] | None = None

    def bus(self, cell: str) -> MemoryBus:
        """A new bus of `cell` on this network."""
        return MemoryBus(self, cell)

    @contextlib.contextmanager
    def held(self) -> Iterator[None]:
        """Hold every delivery until the block ends, then make them all, in the order sent.
        Screening (the slow part) happens as each message is sent, so the release is a
        tight loop of callbacks that a consumer thread cannot overtake."""
        self._held = []
        try:
            yield
        finally:
            held, self._held = self._held, None
            for sub, msg in held:
                sub.bus._call(sub, msg)

    def _entities(self, entity: _Entity) -> list:
        if isinstance(entity, _Subscription):
            return self._subscriptions
        return self._queryables if isinstance(entity, _Queryable) else self._tokens

    def _add(self, entity: _Entity) -> None:
        with self._lock:
            self._entities(entity).append(entity)

    def _remove(self, entity: _Entity) -> None:
        with self._lock:
            for entities in (self._subscriptions, self._queryables, self._tokens):
                if entity in entities:
                    entities.remove(entity)

    def _live_tokens(self, key: str) -> list[str]:
        with self._lock:
            return [t.key for t in self._tokens if intersects(t.key, key)]

    def _matching(self, key: str) -> list[_Subscription]:
        with self._lock:
            return [s for s in self._subscriptions if intersects(s.key, key)]

    def _queryable(self, key: str) -> _Queryable | None:
        with self._lock:
            return next((q for q in self._queryables if intersects(q.key, key)), None)


class MemoryBus:
    """A bus of one cell on a `MemoryNetwork`; see the module docstring for its semantics."""

    def __init__(self, network: MemoryNetwork, cell: str) -> None:
        self.network = network
        self.keys = Keys(cell)
        self.cell = cell
        self._lock = threading.Lock()
        self._declared: list[_Entity] = []
        self._closed = False
        self._refusals = RefusalLog()

    def __enter__(self) -> MemoryBus:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def publish(self, key: str, msg: Message) -> None:
        if self._closed:
            raise RuntimeError(f"publish on {key} after the bus was closed")
        if msg.cell != self.cell:
            raise BusMessageError(f"message for cell {msg.cell!r} on the bus of {self.cell!r}")
        if "*" in key:
            raise ValueError(f"publish needs a key without wildcards, got {key!r}")
        self.put_raw(key, msg.to_json())

    def put_raw(self, key: str, payload: bytes) -> None:
        """Send bytes as they are, as any client of a real bus could (for tests of what the
        receivers refuse)."""
        for sub in self.network._matching(key):
            sub.bus._deliver(sub, key, payload)

    def subscribe(self, key: str, callback: Callable[[Message], None],
                  on_reject: Callable[[Rejected], None] | None = None) -> Any:
        sub = _Subscription(self, key, callback, on_reject)
        self._declare(sub)
        return sub

    def queue_subscribe(self, keys: Iterable[str]) -> queue.Queue[Message | Rejected]:
        events: queue.Queue[Message | Rejected] = queue.Queue()
        for key in keys:
            self.subscribe(key, events.put, events.put)
        return events

    def declare_token(self, key: str) -> Any:
        token = _Token(self, key)
        self._declare(token)
        return token

    def live_tokens(self, key: str, timeout: float = 1.0) -> list[str]:
        return self.network._live_tokens(key)

    def declare_state_queryable(self, fn: Callable[[], dict[str, Any]]) -> Any:
        qbl = _Queryable(self, self.keys.state(), fn)
        self._declare(qbl)
        return qbl

    def query_state(self, timeout: float = 1.0) -> dict[str, Any] | None:
        """The answer of the first state queryable on the network, through JSON; None when
        there is none or it fails (as ZenohBus, which logs the error reply)."""
        qbl = self.network._queryable(self.keys.state())
        if qbl is None:
            return None
        try:
            data = json.loads(json.dumps(qbl.fn(), allow_nan=False))
        except Exception:
            log.exception("state queryable failed")
            return None
        return data if isinstance(data, dict) else None

    def wait_for_subscriber(self, key: str, timeout: float) -> bool:
        """Subscriptions are in place when declared: no waiting, just whether one matches."""
        return bool(self.network._matching(key))

    def undeclare(self, entity: Any) -> None:
        with self._lock:
            if entity in self._declared:
                self._declared.remove(entity)
        self.network._remove(entity)

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            declared, self._declared = self._declared, []
        for entity in declared:
            self.network._remove(entity)

    def _declare(self, entity: _Entity) -> None:
        if self._closed:
            raise RuntimeError("declare on a closed bus")
        with self._lock:
            self._declared.append(entity)
        self.network._add(entity)

    def _deliver(self, sub: _Subscription, key: str, payload: bytes) -> None:
        """Screen for one subscriber and call it (at once, or when the network's hold ends),
        as ZenohBus does: refused messages go to `on_reject` (or are only logged), and a
        failing callback is only logged."""
        msg = screen(self.keys, key, payload, MAX_MESSAGE_BYTES)
        held = self.network._held
        if held is not None:
            held.append((sub, msg))
        else:
            self._call(sub, msg)

    def _call(self, sub: _Subscription, msg: Message | Rejected) -> None:
        try:
            if isinstance(msg, Rejected):
                self._refusals(msg)
                if sub.on_reject is not None:
                    sub.on_reject(msg)
            else:
                sub.callback(msg)
        except Exception:
            log.exception("subscriber callback for %s failed", sub.key)
