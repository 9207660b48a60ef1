"""What the dispatcher refuses, and how much of the refused and the ignored it journals.

The bus has already screened every message (size, depth, encoding, names, an agent's key
carrying only that agent's messages); what reaches here is checked against the cell before
anything is journaled or acted on: knowledge only for the cell's agents and the information
items it declares, orders within the cell's caps. A message that claims an agent it cannot
speak for (an impostor) is a security event.

Refused and ignored messages are journaled up to a budget a minute; past it they are only
counted, and one summary record a minute says how many were left out, so a flood cannot grow
the journal without bound. `snapshot()` is what `shopfloor status` shows of them.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from typing import Any

from runtime.bus.messages import EventKind, Order, shorten
from runtime.exec import journal as J
from runtime.exec.knowledge import KnowledgeBase
from runtime.planning.task import achieved, bind_units

MAX_REASON = 200  # characters of a reason kept in the journal and the events
PER_MINUTE = 300  # refused or ignored messages journaled a minute; the rest are counted
SAID_PER_MINUTE = 10  # of those, the ones also printed
LAST = 5  # refusals `status` shows


def short(text: str, limit: int = MAX_REASON) -> str:
    """A reason as the journal keeps it: never more than `limit` characters."""
    return shorten(text, limit)


def order_problem(kb: KnowledgeBase, order: Order) -> str | None:
    """Why an order cannot be taken, or None. Checked before it is journaled."""
    cell, e = kb.cell, kb.cell.execution
    kinds = cell.kinds()
    for g in order.goal:
        if g["kind"] not in kinds:
            return f"unknown kind {short(g['kind'], 60)!r}"
        if g["at"] not in cell.locations:
            return f"unknown location {short(g['at'], 60)!r}"
    units = sum(g["count"] for g in order.goal)
    if units == 0:
        return "the order asks for nothing"
    if units > e.max_order_count:
        return (f"{units} goal units in one order, over the cell's cap of {e.max_order_count} "
                "(execution.max_order_count)")
    binding = bind_units(cell, kb.state, kb.goal)
    reached = sum(1 for i, u in enumerate(kb.goal) if i in binding
                  and achieved(kb.state, u, binding[i]))
    open_goals = len(kb.goal) - reached
    if open_goals + units > e.max_open_goals:
        return (f"{units} more goal units on top of {open_goals} open would pass the cell's cap "
                f"of {e.max_open_goals} (execution.max_open_goals)")
    return None


class Noise:
    """The refused and ignored messages of one run: journaled within the budget, counted
    beyond it."""

    def __init__(self, record: Callable[..., object],
                 emit: Callable[..., None], say: Callable[..., None], *,
                 per_minute: int = PER_MINUTE) -> None:
        """`record(kind, data, sync=False)` journals a record, unsynced, and applies it (the
        dispatcher's)."""
        self._record, self._emit, self._say = record, emit, say
        self._per_minute = per_minute
        self._window = 0.0  # monotonic start of the current minute
        self._journaled = self._said = 0  # in the current minute
        self._left_out = self._left_out_security = 0  # in the current minute
        self.refused = self.security = self.ignored_count = 0  # in this run
        self.last: deque[dict[str, Any]] = deque(maxlen=LAST)

    def restore(self, refused: int, security: int) -> None:
        """Counts of an earlier part of the run, from its journal."""
        self.refused += refused
        self.security += security

    def refuse(self, reason: str, *, security: bool, key: str | None = None,
               msg_type: str | None = None, agent: str | None = None,
               action_id: str | None = None, size: int | None = None,
               event: EventKind = EventKind.REJECTED) -> None:
        """Record a refused message: its key, type, sender and reason, never its payload;
        monitors hear of it as `event`."""
        self.refused += 1
        self.security += security
        entry = {"reason": short(reason), "security": security, "key": key and short(key, 120),
                 "type": msg_type, "agent": agent, "action_id": action_id, "size": size}
        self.last.append({**entry, "stamp": round(time.time(), 3)})
        if not self._admit(security):
            return
        self._record(J.REJECTED, entry, sync=False)
        self._emit(event, **entry)
        if self._said < SAID_PER_MINUTE:
            self._said += 1
            tag = "SECURITY: " if security else ""
            self._say(f"{tag}refused {msg_type or 'message'}"
                      f"{' from ' + agent if agent else ''}"
                      f"{' on ' + entry['key'] if key else ''}: {entry['reason']}",
                      "error" if security else "warning")

    def ignored(self, kind: str, data: dict[str, Any]) -> None:
        """A record of a message that changes nothing (a duplicate, late or foreign status,
        a repeated knowledge update)."""
        self.ignored_count += 1
        if self._admit(False):
            self._record(kind, data, sync=False)

    def tick(self, now: float) -> None:
        """Close the minute once it is over: one summary record for what was left out."""
        if now - self._window < 60.0:
            return
        if self._left_out:
            summary = {"reason": f"{self._left_out} more refused or ignored messages were not "
                       f"journaled (over {self._per_minute} a minute)", "security": False,
                       "left_out": self._left_out, "left_out_security": self._left_out_security}
            self._record(J.REJECTED, summary, sync=False)
            self._emit(EventKind.REJECTED, **summary)
            self._say(summary["reason"], "warning")
        self._window, self._journaled, self._said = now, 0, 0
        self._left_out = self._left_out_security = 0

    def _admit(self, security: bool) -> bool:
        self.tick(time.monotonic())
        if self._journaled < self._per_minute:
            self._journaled += 1
            return True
        self._left_out += 1
        self._left_out_security += security
        return False

    def snapshot(self) -> dict[str, Any]:
        return {"count": self.refused, "security": self.security, "ignored": self.ignored_count,
                "last": list(self.last)}

    def close(self) -> None:
        """Journal the count of a minute cut short."""
        self._window = -60.0
        self.tick(time.monotonic())
