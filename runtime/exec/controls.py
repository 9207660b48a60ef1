"""What an operator has asked of a run: paused, cancelled, agents out of service, orders.

The dispatcher checks each `Control` here (`refusal`), journals the ones it honours (a
`control` record, or a `goal` record for an order), then applies them here; recovery
replays the same records into a fresh `Controls`, so a restarted daemon is paused, cancelling,
short of the same agents and holding the same orders as before.

Orders get ids `o1`, `o2`, ... in the order they were taken, whether they came as a control
(`order_add`) or on the older `order` key. Goal units of one kind and place are
interchangeable, so removing an order removes as many of its units as are neither achieved
nor in progress (a part bound to them moved, changed or held): those are left, and the
removal says so.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from runtime.exec.knowledge import KnowledgeBase
from runtime.planning.task import State, Unit, achieved, bind_units, kind_chain, locations, parts_in


@dataclass
class OrderEntry:
    """One order: what it asked for, the units it added and those removed since."""

    id: str
    goal: list[dict[str, Any]]  # [{kind, at, count}], as the order gave it
    units: list[Unit]
    by: str = ""
    removed: list[Unit] = field(default_factory=list)

    def kept(self) -> Counter[Unit]:
        return Counter(self.units) - Counter(self.removed)


@dataclass
class Controls:
    """The operator's side of a run's state."""

    paused: bool = False
    cancelled: bool = False
    out_of_service: dict[str, str] = field(default_factory=dict)  # agent -> reason
    orders: dict[str, OrderEntry] = field(default_factory=dict)
    _paused_at: float | None = None  # monotonic, while paused
    _paused_s: float = 0.0  # time paused before the current pause

    def next_order_id(self) -> str:
        return f"o{len(self.orders) + 1}"

    # -- changes (journaled by the caller first) ----------------------------------

    def pause(self) -> None:
        self.paused, self._paused_at = True, time.monotonic()

    def resume(self) -> None:
        if self._paused_at is not None:
            self._paused_s += time.monotonic() - self._paused_at
        self.paused, self._paused_at = False, None

    def paused_seconds(self) -> float:
        """How long the run has been paused in this process (the deadline does not count it)."""
        now = time.monotonic()
        return self._paused_s + (now - self._paused_at if self._paused_at is not None else 0.0)

    def add_order(self, order_id: str, goal: list[dict[str, Any]], units: list[Unit],
                  by: str = "") -> None:
        self.orders[order_id] = OrderEntry(order_id, goal, list(units), by)

    # -- what an order is now ---------------------------------------------------------

    def order_states(self, kb: KnowledgeBase) -> list[dict[str, Any]]:
        """Every order as `status` shows it: {id, goal, state, units, removed, by}, state
        `open`, `done` (every unit kept is achieved) or `removed` (every unit removed).
        Units achieved are credited to the run's own goal first, then to orders by age."""
        done = _achieved(kb)
        credit = Counter(kb.goal) - sum((o.kept() for o in self.orders.values()), Counter())
        for unit, n in credit.items():
            done[unit] -= min(n, done[unit])
        out = []
        for o in self.orders.values():
            kept, reached = o.kept(), 0
            for unit, n in kept.items():
                got = min(n, done[unit])
                done[unit] -= got
                reached += got
            total = sum(kept.values())
            state = "removed" if not total else "done" if reached == total else "open"
            out.append({"id": o.id, "goal": o.goal, "state": state, "units": len(o.units),
                        "achieved": reached, "removed": len(o.removed), "by": o.by})
        return out

    def removable(self, kb: KnowledgeBase, projected: State, order_id: str
                  ) -> tuple[list[Unit], str]:
        """The units of `order_id` that may be removed now (neither achieved nor in
        progress), and why none or not all may be."""
        order = self.orders[order_id]
        kept = order.kept()
        if not kept:
            return [], f"order {order_id} was already removed"
        free = _free(kb, projected)
        units = [u for u, n in kept.items() for _ in range(min(n, free[u]))]
        left = sum(kept.values()) - len(units)
        if not units:
            states = {o["id"]: o["state"] for o in self.order_states(kb)}
            if states[order_id] == "done":
                return [], f"order {order_id} is done: every unit is achieved"
            return [], f"every unit of order {order_id} is achieved or in progress"
        return units, (f"{left} unit(s) kept: achieved or in progress" if left else "")

    def remove(self, order_id: str, units: list[Unit]) -> None:
        self.orders[order_id].removed += units


def _achieved(kb: KnowledgeBase) -> Counter[Unit]:
    """Goal units achieved now, by unit."""
    binding = bind_units(kb.cell, kb.state, kb.goal)
    return Counter(u for i, u in enumerate(kb.goal)
                   if i in binding and achieved(kb.state, u, binding[i]))


def _free(kb: KnowledgeBase, projected: State) -> Counter[Unit]:
    """Goal units nothing has been done for yet: not achieved, and the part bound to them
    (in the state the actions in flight will leave) still raw at its supply place."""
    binding = bind_units(kb.cell, projected, kb.goal)
    kinds, where = parts_in(projected), locations(projected)
    free: Counter[Unit] = Counter()
    for i, unit in enumerate(kb.goal):
        part = binding.get(i)
        if part is None:
            free[unit] += 1
            continue
        chain = kind_chain(kb.cell, unit.kind)
        if kinds.get(part) == chain[0] and where.get(part) in kb.cell.parts[chain[0]].supply \
                and not achieved(kb.state, unit, part):
            free[unit] += 1
    return free


def without(goal: list[Unit], units: list[Unit]) -> list[Unit]:
    """`goal` less one copy of each of `units` (the last copies: units alike are
    interchangeable); raises ValueError when one is not in it."""
    out = list(goal)
    for unit in units:
        for i in range(len(out) - 1, -1, -1):
            if out[i] == unit:
                del out[i]
                break
        else:
            raise ValueError(f"goal unit {unit.kind} at {unit.at} is not in the goal")
    return out
