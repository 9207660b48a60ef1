"""A control sent to a cell's daemon and its answer: what the operator's commands and the
factory's coordinator both do to a running daemon."""

from __future__ import annotations

import queue
import time
from typing import Any

from runtime.bus.interface import Bus
from runtime.bus.messages import Control, Event


def exchange(bus: Bus, control: Control, timeout: float) -> dict[str, Any] | None:
    """Publish `control` and wait up to `timeout` s for the daemon's answer to it (the event,
    or, should that not arrive, the daemon's state, which keeps the last answers)."""
    events = bus.queue_subscribe([bus.keys.events()])
    deadline = time.monotonic() + timeout
    if not bus.wait_for_subscriber(bus.keys.control(), timeout=timeout):
        return None
    bus.publish(bus.keys.control(), control)
    asked_at = time.monotonic()
    while time.monotonic() < deadline:
        try:
            msg = events.get(timeout=min(0.5, max(0.0, deadline - time.monotonic())))
        except queue.Empty:
            msg = None
        if isinstance(msg, Event) and msg.kind == "control" and _answers(msg.data, control):
            return msg.data
        if msg is None and time.monotonic() - asked_at > 1.0:  # the event may never come
            state = bus.query_state(timeout=min(1.0, max(0.1, deadline - time.monotonic())))
            for answer in (state or {}).get("controls") or []:
                if _answers(answer, control):
                    return answer
    return None


def _answers(data: dict[str, Any], control: Control) -> bool:
    return data.get("stamp") == control.stamp and data.get("command") == control.command
