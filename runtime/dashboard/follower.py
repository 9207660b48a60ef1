"""Following one cell on the bus: what feeds its `CellView`.

Pushed messages (the daemon's events and plans, the agents' statuses and heartbeats) go
into the view as they arrive, on the bus's threads. What the bus does not push is polled on
one thread of its own: the daemon's liveliness token (gone the moment its session ends,
`kill -9` included) and its state answer (counts, orders, per-agent entries). A poll comes
every `poll_s`, and at once after an event that changes the state (an action done, a
replan, a control), so the map and the counts follow within a query's round trip.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

from runtime.bus.interface import Bus
from runtime.bus.messages import Event, Message
from runtime.dashboard.model import CellView

log = logging.getLogger(__name__)

POLL_S = 1.0  # s between state queries when nothing happens
STATE_TIMEOUT_S = 1.0  # how long a state query waits for the daemon
TOKEN_TIMEOUT_S = 0.5  # how long a liveliness query waits
# events after which the state answer has news (positions, counts, orders)
NEWS = frozenset({"done", "replan", "control", "paused", "resumed", "agent_out", "agent_in",
                  "late", "lost", "back", "finished", "ban", "unban"})


class Follower:
    """Subscribes a view to one cell's bus and polls what is not pushed; `close()` ends it."""

    def __init__(self, bus: Bus, view: CellView, poll_s: float = POLL_S) -> None:
        self.bus, self.view, self.poll_s = bus, view, poll_s
        self._stop = threading.Event()
        self._nudge = threading.Event()
        keys = bus.keys
        self._subscriptions: list[Any] = [
            bus.subscribe(key, self._on_message)
            for key in (keys.events(), keys.plan(), keys.all_status(), keys.all_heartbeats())]
        self._thread = threading.Thread(target=self._poll, name=f"follow-{bus.cell}", daemon=True)
        self._thread.start()

    def _on_message(self, msg: Message) -> None:
        self.view.apply(msg)
        if isinstance(msg, Event) and msg.kind in NEWS:
            self._nudge.set()

    def _poll(self) -> None:
        keys = self.bus.keys
        while not self._stop.is_set():
            self._nudge.clear()
            if self.bus.closed:
                return
            try:
                tokens = self.bus.live_tokens(keys.daemons(), timeout=TOKEN_TIMEOUT_S)
                self.view.apply_daemon(tokens)
                if tokens and not self._stop.is_set():
                    self.view.apply_state(self.bus.query_state(timeout=STATE_TIMEOUT_S))
            except Exception as err:  # a session closing under us; anything else is logged
                if self.bus.closed or self._stop.is_set():
                    return
                log.warning("following %s: %s: %s", self.bus.cell, type(err).__name__, err)
            self._nudge.wait(self.poll_s)

    def close(self) -> None:
        """Stop polling and undeclare the subscriptions (the bus itself stays open: it may
        be the daemon's)."""
        self._stop.set()
        self._nudge.set()
        self._thread.join(STATE_TIMEOUT_S + TOKEN_TIMEOUT_S + 1.0)
        if not self.bus.closed:
            for sub in self._subscriptions:
                self.bus.undeclare(sub)
        self._subscriptions = []
