"""What a receiver lets through: one check for every bus implementation.

A message is refused before anything acts on it when it is oversized, undecodable (including
NaN, infinities, deep nesting and broken Unicode), of another cell, or names another agent
than the key it arrived on (agent X's key carries only agent X's statuses and knowledge), or
is not the kind of message its key carries (an order on a status key).
"""

from __future__ import annotations

import logging
import threading
import time

from runtime.bus.keys import Keys
from runtime.bus.messages import (
    BusMessageError,
    Command,
    Control,
    Event,
    Heartbeat,
    Knowledge,
    Message,
    Order,
    PlanUpdate,
    Query,
    Rejected,
    Status,
    decode,
)

# The message types each channel of the key scheme carries.
CARRIES: dict[str, tuple[type[Message], ...]] = {
    "cmd": (Command, Query), "status": (Status,), "heartbeat": (Heartbeat,),
    "knowledge": (Knowledge,), "plan": (PlanUpdate,), "events": (Event,), "order": (Order,),
    "control": (Control,),
}


log = logging.getLogger(__name__)


class RefusalLog:
    """Logs refused messages without letting a flood flood the log: the first `burst` in
    each `period` seconds one line each, then one line with how many were left out."""

    def __init__(self, burst: int = 20, period: float = 60.0) -> None:
        self.burst, self.period = burst, period
        self._lock = threading.Lock()
        self._window_start = time.monotonic()
        self._logged = self._left_out = 0

    def __call__(self, rejected: Rejected) -> None:
        with self._lock:
            now = time.monotonic()
            if now - self._window_start >= self.period:
                if self._left_out:
                    log.warning("%d more refused messages not logged in the last %.0f s",
                                self._left_out, self.period)
                self._window_start, self._logged, self._left_out = now, 0, 0
            if self._logged >= self.burst:
                self._left_out += 1
                return
            self._logged += 1
        log.warning("dropped message on %s: %s", rejected.key, rejected.reason)


def screen(keys: Keys, key: str, payload: bytes, max_bytes: int) -> Message | Rejected:
    """The message in `payload`, received on `key`, or why it is refused."""
    try:
        msg = decode(payload, max_bytes)
    except BusMessageError as err:
        return Rejected(key, str(err), len(payload))
    if msg.cell != keys.cell:
        return Rejected(key, f"{msg.type} for cell {msg.cell!r}", len(payload))
    channel = keys.channel_of(key)
    if channel in CARRIES and not isinstance(msg, CARRIES[channel]):
        return Rejected(key, f"a {msg.type} message on a {channel} key", len(payload))
    owner = keys.agent_in(key)
    sender = getattr(msg, "agent", None)
    if owner is not None and sender is not None and sender != owner:
        return Rejected(key, f"{msg.type} from agent {sender!r} on the key of {owner!r}",
                        len(payload), impostor=True)
    return msg
