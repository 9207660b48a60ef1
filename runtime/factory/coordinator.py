"""The factory coordinator: orders to the factory go to the cell that quotes best.

Contract net over Zenoh: an order (`shopfloor order add FACTORY ...`, a query on the factory's
`order` key) is a call for quotes to every cell that makes the kind, a query on
each maker's `quote` key, which its `QuoteDesk` answers from its own planner; the best
quote (least marginal cost, or soonest completion, as the factory's `routing.choose` says;
the other breaks ties, then the cell's name) wins and the order is added to that cell as an
operator's order would be (an `order_add` control, its answer awaited). Quotes, the choice
and its reason are journaled before the control leaves (write-ahead), so a restarted
coordinator (`--resume`) knows every order and where it went.

Cells are followed by their daemons' liveliness tokens. When a cell's daemon goes, its
orders not yet started are quoted again among the cells still alive and moved; started ones
stay with it until it resumes from its own journal. "Started" is judged from the cell's
event stream, conservatively: any action the cell dispatched after an order reached it
marks that order started. The moved orders are in the coordinator's state, where the
resumed cell reads them and removes them from its goal before it dispatches anything.

One coordinator per factory (a lock beside its journal and a liveliness token on the bus).
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import zenoh
from cryptography import x509

from runtime.bus.config import BusConfig
from runtime.bus.exchange import exchange
from runtime.bus.keys import FactoryKeys, Keys
from runtime.bus.messages import Control, ControlCommand
from runtime.bus.pki import Role
from runtime.bus.session import ZenohBus, open_session
from runtime.bus.signing import StateVerifier
from runtime.errors import ShopfloorError
from runtime.exec import journal as J
from runtime.exec.lock import DaemonLock, holder, lock_path
from runtime.factory.model import Factory

log = logging.getLogger(__name__)

EVENTS_KEPT = 50  # the last coordinator events its state keeps, for the factory view
POLL_EVERY = 1.0  # s between looks at each cell's orders
CONTROL_TIMEOUT = 5.0  # s a cell has to answer the order it is given


QUOTE_ROUNDS = 3  # calls for quotes before silent cells count as unable, each twice as long

@dataclass
class FactoryOrder:
    """One order to the factory and where it stands."""

    id: str
    kind: str
    count: int
    by: str
    stamp: float
    state: str = "quoting"  # quoting, assigned, refused
    cell: str | None = None
    cell_order: str | None = None  # the id the cell gave it
    offered: str | None = None  # the cell it is being sent to (written ahead)
    reason: str = ""
    quotes: list[dict[str, Any]] = field(default_factory=list)
    started: bool = False  # the cell dispatched something since it took the order
    moved: list[dict[str, str]] = field(default_factory=list)  # {cell, cell_order, reason}
    assigned_s: float | None = None  # seconds from the order to its assignment
    progress: dict[str, Any] = field(default_factory=dict)  # the cell's view of it


class Coordinator:
    """A factory's coordinator on one bus session: call for quotes, assign, move."""

    def __init__(self, factory: Factory, config: BusConfig, journal: Path, *,
                 resume: bool | str = False, say: Any = None) -> None:
        self.factory, self.keys = factory, FactoryKeys(factory.name)
        self._say = say or (lambda msg, level="info": getattr(log, level)(msg))
        self.journal_path = journal
        journal.parent.mkdir(parents=True, exist_ok=True)
        self.identity = holder()
        # A secure factory's cells sign their state answers as `<cell>.daemon`.
        self._ca = config.identity.ca if config.identity is not None else None
        self._lock = DaemonLock.acquire(lock_path(journal), self.identity)
        self._session: zenoh.Session | None = None
        self._declared: list[Any] = []
        try:
            records = J.replay(journal) if journal.exists() else []
            if records and not resume:
                raise ShopfloorError(f"{journal}: a coordinator's journal is there already: "
                                     "--resume continues it (or move it away)")
            self._orders: dict[str, FactoryOrder] = _rebuild(records)
            self._journal = J.Journal(journal)
            self._session = open_session(config)
            self._claim()
        except BaseException:
            self.close()
            raise
        self._mutex = threading.Lock()  # the orders, as state queries read them
        self._alive: dict[str, set[str]] = {}  # cell -> its daemons' tokens
        self._events: deque[dict[str, Any]] = deque(maxlen=EVENTS_KEPT)
        self._work: queue.Queue[tuple[str, Any]] = queue.Queue()
        self._stop = threading.Event()
        s = self._session
        self._publisher = s.declare_publisher(self.keys.events())
        self._declared += [
            self._publisher,
            s.declare_queryable(self.keys.order(), lambda q: self._work.put(("order", q))),
            s.declare_queryable(self.keys.state(), self._on_state_query),
        ]
        # Cell by cell, not `shopfloor/*/...`: the factory's access control grants the
        # coordinator its own cells' keys only.
        for cell in factory.cells:
            keys = Keys(cell)
            self._declared += [
                s.liveliness().declare_subscriber(keys.daemons(), self._on_token, history=True),
                s.declare_subscriber(keys.events(), self._on_cell_event)]
        self._threads = [threading.Thread(target=self._serve, name="coordinator", daemon=True),
                         threading.Thread(target=self._poll, name="coordinator-poll",
                                          daemon=True)]
        for t in self._threads:
            t.start()
        if records:
            self._work.put(("resume", None))

    # -- the bus -------------------------------------------------------------------

    def _claim(self) -> None:
        """One coordinator per factory on a bus."""
        live = self._session.liveliness()
        theirs = [str(r.ok.key_expr) for r in live.get(self.keys.coordinators(), timeout=1.0)
                  if r.ok is not None]
        if theirs:
            raise ShopfloorError(f"another coordinator runs factory {self.factory.name} on "
                                 f"this bus ({theirs[0].rpartition('/')[2]})")
        who = f"{self.identity['host']}-{self.identity['pid']}"
        self._declared.append(live.declare_token(self.keys.coordinator(who)))

    def _on_token(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        cell = FactoryKeys.cell_of(key)
        if cell in self.factory.cells:
            self._work.put(("token", (cell, key, sample.kind == zenoh.SampleKind.PUT)))

    def _on_cell_event(self, sample: zenoh.Sample) -> None:
        cell = FactoryKeys.cell_of(str(sample.key_expr))
        if cell not in self.factory.cells:
            return
        try:
            event = json.loads(sample.payload.to_bytes())
        except (UnicodeDecodeError, json.JSONDecodeError):
            return
        if isinstance(event, dict) and event.get("kind") == "dispatch":
            self._work.put(("dispatch", cell))

    def _on_state_query(self, query: zenoh.Query) -> None:
        query.reply(query.key_expr, json.dumps(self.state(), allow_nan=False).encode())

    def _emit(self, event_kind: str, **data: Any) -> None:
        event = {**data, "event": event_kind, "factory": self.factory.name, "stamp": time.time()}
        with self._mutex:  # state queries copy the events on Zenoh's threads
            self._events.append(event)
        self._publisher.put(json.dumps(event, allow_nan=False))

    # -- the worker ----------------------------------------------------------------

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                what, arg = self._work.get(timeout=0.25)
            except queue.Empty:
                continue
            try:
                match what:
                    case "order":
                        self._on_order(arg)
                    case "token":
                        self._on_cell_token(*arg)
                    case "dispatch":
                        self._on_dispatch(arg)
                    case "resume":
                        self._resume()
            except Exception:  # one bad turn must not end the coordinator
                log.exception("coordinator: %s failed", what)

    def _on_order(self, query: zenoh.Query) -> None:
        try:
            try:
                asked = json.loads(query.payload.to_bytes()) if query.payload else {}
                kind, count = str(asked["kind"]), int(asked.get("count", 1))
                by = str(asked.get("by") or "")[:60]
            except (KeyError, TypeError, ValueError, UnicodeDecodeError) as err:
                query.reply_err(f"bad order: {err}".encode())
                return
            if count < 1:
                query.reply_err(f"bad order: count must be at least 1, got {count}".encode())
                return
            order = self._new_order(kind, count, by)
            self._place(order, exclude=set())
            query.reply(query.key_expr, json.dumps(asdict(order)).encode())
        except Exception as err:
            query.reply_err(f"the coordinator failed: {type(err).__name__}: {err}".encode())
            raise
        finally:
            query.drop()

    def _new_order(self, kind: str, count: int, by: str) -> FactoryOrder:
        with self._mutex:
            order = FactoryOrder(f"f{len(self._orders) + 1}", kind, count, by, time.time())
            self._orders[order.id] = order
        self._journal.append(J.FACTORY_ORDER, {"order": order.id, "kind": kind,
                                               "count": count, "by": by})
        self._emit("order", order=order.id, kind=kind, count=count, by=by)
        return order

    def _place(self, order: FactoryOrder, exclude: set[str], *, refuse: bool = True
               ) -> tuple[str, str] | None:
        """Call for quotes and give the order to the best cell that takes it; journaled.
        Returns (cell, its order id), or None when no cell took it: refused (the order's
        reason says why) if `refuse`."""
        began = time.monotonic()
        quotes, reasons = self._call_for_quotes(order.kind, order.count, exclude)
        self._journal.append(J.QUOTES, {"order": order.id, "quotes": quotes})
        self._emit("quotes", order=order.id, quotes=quotes)
        able = sorted((q for q in quotes if q.get("able")), key=self._rank)
        for best in able:
            # the cells that did not quote, or could not, are part of why this one got it
            reason = "; ".join([self._why(best, able), *reasons])
            with self._mutex:
                order.quotes, order.offered = quotes, best["cell"]
            self._journal.append(J.OFFER, {"order": order.id, "cell": best["cell"],
                                           "reason": reason})
            taken = self._give(order, best["cell"], best["at"])
            if taken is None:
                reasons.append(f"{best['cell']}: did not take the order")
                continue
            with self._mutex:
                order.state, order.cell, order.cell_order = "assigned", best["cell"], taken
                order.reason, order.started = reason, False
                order.assigned_s = round(time.time() - order.stamp, 4)
            self._journal.append(J.ASSIGN, {"order": order.id, "cell": best["cell"],
                                            "cell_order": taken, "reason": reason,
                                            "seconds": round(time.monotonic() - began, 4)})
            self._emit("assign", order=order.id, cell=best["cell"], cell_order=taken,
                       reason=reason, seconds=order.assigned_s)
            self._say(f"order {order.id} ({order.count} {order.kind}) -> {best['cell']} "
                      f"as {taken}: {reason}")
            return best["cell"], taken
        why = "; ".join(reasons) or f"no cell of the factory makes {order.kind}"
        why = f"no cell can make {order.count} {order.kind}: {why}"
        return self._refuse(order, quotes, why) if refuse else None

    def _refuse(self, order: FactoryOrder, quotes: list[dict[str, Any]], why: str) -> None:
        with self._mutex:
            order.state, order.reason, order.quotes, order.offered = "refused", why, quotes, None
        self._journal.append(J.REFUSE, {"order": order.id, "reason": why})
        self._emit("refuse", order=order.id, reason=why)
        self._say(f"order {order.id} refused: {why}", "warning")
        return None

    def _call_for_quotes(self, kind: str, count: int, exclude: set[str]
                         ) -> tuple[list[dict[str, Any]], list[str]]:
        """Every quote the cells that make `kind` answered within the factory's quote
        timeout, and why the others did not quote."""
        makers = {c for c in self.factory.makers(kind) if c not in exclude}
        if not makers:
            known = ", ".join(self.factory.products)
            return [], [f"the factory makes no {kind} (it makes {known})"] if kind not in \
                self.factory.products else ["no other cell makes it"]
        quotes: dict[str, dict[str, Any]] = {}
        began = time.monotonic()
        for calls_made in range(1, QUOTE_ROUNDS + 1):
            # the first call waits the quote timeout, each next one twice as long
            timeout = self.factory.routing.quote_timeout * 2 ** (calls_made - 1)
            called = time.monotonic()
            # One call per cell, all out at once: the cells plan their quotes side by side.
            calls = {cell: self._session.get(f"{Keys(cell).quote()}?kind={kind};count={count}",
                                             timeout=timeout)
                     for cell in sorted(makers - set(quotes))}
            for cell, replies in calls.items():
                for reply in replies:
                    if reply.ok is None:
                        continue
                    try:
                        answer = json.loads(reply.ok.payload.to_bytes())
                    except (UnicodeDecodeError, json.JSONDecodeError):
                        continue
                    if isinstance(answer, dict) and answer.get("cell") == cell:
                        quotes[cell] = answer
            # a busy floor may answer late: ask the silent ones again, with more time,
            # before an order one of them could make is refused
            if any(q.get("able") for q in quotes.values()) or makers <= set(quotes):
                break
            # a call no route reaches ends at once (a cell failing over to its next router):
            # the next one comes only when this one's time is up
            if calls_made < QUOTE_ROUNDS:
                time.sleep(max(0.0, called + timeout - time.monotonic()))
        spent = time.monotonic() - began
        reasons = [f"{c}: {q.get('reason')}" for c, q in sorted(quotes.items())
                   if not q.get("able")]
        reasons += [f"{c}: no quote in {calls_made} call(s) over {spent:.1f} s"
                    for c in sorted(makers - set(quotes))]
        return [quotes[c] for c in sorted(quotes)], reasons

    def _rank(self, quote: dict[str, Any]) -> tuple:
        cost, done = quote["marginal_cost"], quote["completion_s"]
        first = (cost, done) if self.factory.routing.choose == "cost" else (done, cost)
        return (*first, quote["cell"])

    def _why(self, best: dict[str, Any], able: list[dict[str, Any]]) -> str:
        said = (f"marginal cost {best['marginal_cost']:.3f}, done in "
                f"{best['completion_s']:.1f} s")
        others = [f"{q['cell']} {q['marginal_cost']:.3f}/{q['completion_s']:.1f} s"
                  for q in able if q is not best]
        by = "least cost" if self.factory.routing.choose == "cost" else "soonest done"
        return f"{said} ({by}" + (f"; against {', '.join(others)})" if others else
                                  ", the only quote)")

    def _give(self, order: FactoryOrder, cell: str, at: str) -> str | None:
        """Add the order to `cell` as an operator's order; the cell's own id, or None."""
        with self._cell_bus(cell) as bus:
            answer = exchange(bus, Control(
                cell=cell, command=ControlCommand.ORDER_ADD,
                goal=[{"kind": order.kind, "at": at, "count": order.count}],
                by=f"factory {order.id}"), CONTROL_TIMEOUT)
        if answer is None or not answer.get("applied"):
            self._say(f"order {order.id}: {cell} did not take it: "
                      f"{(answer or {}).get('reason') or 'no answer'}", "warning")
            return None
        return answer.get("target")

    def _cell_bus(self, cell: str) -> ZenohBus:
        """A view of one cell on the coordinator's session (closed after use)."""
        verifier = None if self._ca is None else StateVerifier(
            x509.load_pem_x509_certificate(self._ca.read_bytes()), f"{cell}.{Role.DAEMON}")
        return ZenohBus(self._session, cell, verifier=verifier)

    def _on_dispatch(self, cell: str) -> None:
        with self._mutex:
            for o in self._orders.values():
                if o.cell == cell and o.state == "assigned":
                    o.started = True

    def _on_cell_token(self, cell: str, key: str, alive: bool) -> None:
        tokens = self._alive.setdefault(cell, set())
        was = bool(tokens)
        (tokens.add if alive else tokens.discard)(key)
        if was and not tokens:
            self._emit("cell_lost", cell=cell)
            self._say(f"cell {cell}: its daemon is gone; moving its orders not yet started",
                      "warning")
            self._move_from(cell)
        elif tokens and not was:
            self._emit("cell_alive", cell=cell)

    def _move_from(self, cell: str) -> None:
        dead = {c for c in self.factory.cells if not self._alive.get(c)}
        with self._mutex:
            waiting = [o for o in self._orders.values() if o.cell == cell and
                       o.state == "assigned" and not o.started and not _done(o)]
        for order in waiting:
            old, old_id = order.cell, order.cell_order
            taken = self._place_again(order, dead | {cell})
            if taken is None:
                continue
            move = {"cell": old, "cell_order": old_id, "reason": f"{old} lost before it started"}
            with self._mutex:
                order.moved.append(move)
            self._journal.append(J.MOVE, {"order": order.id, **move, "to": taken[0],
                                          "to_order": taken[1]})
            self._emit("move", order=order.id, **move, to=taken[0], to_order=taken[1])
            self._say(f"order {order.id} moved from {old} ({old_id}) to {taken[0]} "
                      f"({taken[1]})", "warning")

    def _place_again(self, order: FactoryOrder, exclude: set[str]) -> tuple[str, str] | None:
        """Quote a lost cell's order among the others; it stays where it is if none takes it."""
        kept = (order.state, order.cell, order.cell_order, order.reason)
        order.state = "moving"
        taken = self._place(order, exclude, refuse=False)
        if taken is None:
            with self._mutex:
                order.state, order.cell, order.cell_order, order.reason = kept
            self._say(f"order {order.id} stays with {order.cell}: no other cell takes it",
                      "warning")
        return taken

    def _resume(self) -> None:
        """After a restart: orders the journal left half placed are placed again (an order
        offered to a cell is looked for there first, by the `by` the control carried)."""
        for order in list(self._orders.values()):
            if order.state != "quoting":
                continue
            found = self._look_for(order) if order.offered else None
            if found is not None:
                with self._mutex:
                    order.state, order.cell, order.cell_order = "assigned", order.offered, found
                self._journal.append(J.ASSIGN, {"order": order.id, "cell": order.offered,
                                                "cell_order": found, "reason": "found at the "
                                                "cell after a restart", "seconds": None})
            else:
                self._place(order, exclude=set())

    def _look_for(self, order: FactoryOrder) -> str | None:
        with self._cell_bus(order.offered) as bus:
            state = bus.query_state(timeout=2.0) or {}
        return next((o["id"] for o in state.get("orders") or []
                     if o.get("by") == f"factory {order.id}"), None)

    # -- following the cells' orders --------------------------------------------------

    def _poll(self) -> None:
        """Each cell's view of its orders (achieved, done), for the state and the view."""
        while not self._stop.wait(POLL_EVERY):
            with self._mutex:
                cells = {o.cell for o in self._orders.values() if o.cell and not _done(o)}
            for cell in sorted(cells):
                if self._stop.is_set() or not self._alive.get(cell):
                    continue
                try:
                    with self._cell_bus(cell) as bus:
                        state = bus.query_state(timeout=1.0)
                except zenoh.ZError:
                    return  # the session closed under us
                views = {o.get("id"): o for o in (state or {}).get("orders") or []}
                with self._mutex:
                    for o in self._orders.values():
                        if o.cell == cell and o.cell_order in views:
                            o.progress = {k: views[o.cell_order].get(k)
                                          for k in ("state", "achieved", "units")}

    def state(self) -> dict[str, Any]:
        """What `shopfloor factory status` shows."""
        with self._mutex:
            orders = [asdict(o) for o in self._orders.values()]
            events = list(self._events)
        counts: dict[str, int] = {}
        for o in orders:
            if o["cell"]:
                counts[o["cell"]] = counts.get(o["cell"], 0) + 1
        return {"factory": self.factory.name, "coordinator": self.identity,
                "journal": str(self.journal_path),
                "cells": {name: {"alive": bool(self._alive.get(name)),
                                 "routers": list(entry.routers), "orders": counts.get(name, 0)}
                          for name, entry in self.factory.cells.items()},
                "orders": orders, "events": events}

    def close(self) -> None:
        """Stop serving, give up the token, close the journal and the lock."""
        stop = getattr(self, "_stop", None)
        if stop is not None:
            stop.set()
            for t in self._threads:
                t.join(5.0)
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except zenoh.ZError:
                pass
        self._declared = []
        if self._session is not None:
            self._session.close()
            self._session = None
        if getattr(self, "_journal", None) is not None:
            self._journal.close()
        if self._lock is not None:
            self._lock.release()
            self._lock = None


def _done(order: FactoryOrder) -> bool:
    return order.progress.get("state") == "done"


def _rebuild(records: list[dict[str, Any]]) -> dict[str, FactoryOrder]:
    """The orders as the journal left them."""
    orders: dict[str, FactoryOrder] = {}
    for rec in records:
        d, kind = rec["data"], rec["kind"]
        if kind == J.FACTORY_ORDER:
            orders[d["order"]] = FactoryOrder(d["order"], d["kind"], d["count"], d["by"],
                                              rec["stamp"])
            continue
        order = orders.get(d.get("order"))
        if order is None:
            continue
        if kind == J.QUOTES:
            order.quotes = d["quotes"]
        elif kind == J.OFFER:
            order.offered = d["cell"]
        elif kind == J.ASSIGN:
            order.state, order.cell, order.cell_order = "assigned", d["cell"], d["cell_order"]
            # Whether it started is not journaled: after a restart, assume it did (it then
            # stays with its cell if that cell is lost, which never makes it twice).
            order.reason, order.offered, order.started = d["reason"], None, True
        elif kind == J.REFUSE:
            order.state, order.reason = "refused", d["reason"]
        elif kind == J.MOVE:
            order.moved.append({k: d[k] for k in ("cell", "cell_order", "reason")})
    return orders
