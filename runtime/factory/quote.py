"""A cell's side of the factory's call for quotes: what adding an order would cost this cell.

`QuoteDesk` answers queries on the cell's `quote` key (`?kind=K;count=N`) with a quote from
the cell's own planner: it copies what the dispatcher believes (its knowledge base, and who
is missing from its state snapshot), plans from that state to the current goal with and
without the order's units, and answers the difference in cost (the marginal cost) and when
the cell would be done with everything (the completion time of the plan with the order,
scaled as the daemon scales its durations). The order comes with its material, as an order
added at run time does (`with_supply`). A cell that cannot make the order answers why (the
planner's proof: "no agent can carry ...").

Quotes are planned on one thread of their own, never on the dispatcher's or Zenoh's: the
floor goes on while a quote is made, and the dispatcher's state is only read.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from typing import Any

import zenoh

from runtime.bus.keys import Keys
from runtime.cell.model import Cell
from runtime.errors import NoPlanError, PlanningError
from runtime.exec.anytime import Problem
from runtime.exec.dispatcher import Dispatcher
from runtime.planning.schedule import schedule
from runtime.planning.solve import solve
from runtime.planning.task import Unit, with_supply

log = logging.getLogger(__name__)

PENDING = 32  # calls for quotes waiting at most; more are answered busy


class QuoteDesk:
    """Answers the factory's calls for quotes for one cell from its dispatcher's state."""

    def __init__(self, session: zenoh.Session, cell: Cell, dispatcher: Dispatcher,
                 makes: dict[str, str], *, planner: str = "fd-opt", time_limit: float = 1.0,
                 time_scale: float = 1.0) -> None:
        """`makes`: product kind -> where this cell delivers it (the factory file's);
        `time_limit`: the planning budget of each of the two plans of a quote."""
        self.cell, self._dispatcher, self._makes = cell, dispatcher, dict(makes)
        self._planner, self._time_limit, self._time_scale = planner, time_limit, time_scale
        self._calls: queue.Queue[zenoh.Query | None] = queue.Queue(PENDING)
        self._thread = threading.Thread(target=self._serve, name=f"quotes-{cell.name}",
                                        daemon=True)
        self._thread.start()
        self._key = Keys(cell.name).quote()
        self._queryable = session.declare_queryable(self._key, self._on_query)

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            self._calls.put_nowait(query)
        except queue.Full:
            query.reply_err(b"busy: too many calls for quotes waiting")

    def _serve(self) -> None:
        while (query := self._calls.get()) is not None:
            params = query.parameters
            try:
                answer = self.quote(params.get("kind") or "", int(params.get("count") or "1"))
                query.reply(self._key, json.dumps(answer, allow_nan=False).encode())
            except Exception as err:  # a bad call or a bug answers an error, never kills us
                log.exception("quote failed")
                query.reply_err(f"{type(err).__name__}: {err}".encode())
            finally:
                query.drop()

    def quote(self, kind: str, count: int) -> dict[str, Any]:
        """This cell's quote for `count` units of `kind`: able or not (and why), the
        marginal cost, the completion time in seconds from now, and what it was planned on."""
        began = time.monotonic()
        answer: dict[str, Any] = {"cell": self.cell.name, "kind": kind, "count": count}
        at = self._makes.get(kind)
        if at is None:
            return {**answer, "able": False, "reason": f"{self.cell.name} does not make {kind}"}
        if not 1 <= count <= self.cell.execution.max_order_count:
            return {**answer, "able": False, "reason": f"count must be 1 to "
                    f"{self.cell.execution.max_order_count}, got {count}"}
        d = self._dispatcher
        state = d.snapshot()
        unavailable = frozenset(state.get("missing") or {}) | frozenset(state.get("lost") or [])
        problem = Problem.of(d.kb, d.kb.state, unavailable)
        units = [Unit(kind, at)] * count
        try:
            now = self._plan(problem.state, list(problem.goal), problem)
            more = self._plan(with_supply(self.cell, problem.state, units),
                              [*problem.goal, *units], problem)
        except NoPlanError as err:
            return {**answer, "able": False, "reason": err.cause or str(err),
                    "seconds": round(time.monotonic() - began, 4)}
        except PlanningError as err:
            return {**answer, "able": False, "reason": f"no plan within the quote's budget: "
                    f"{err}", "seconds": round(time.monotonic() - began, 4)}
        makespan = schedule(self.cell, more.steps).makespan
        return {**answer, "able": True, "at": at,
                "marginal_cost": round(more.total_cost - now.total_cost, 6),
                "cost": round(more.total_cost, 6), "backlog_cost": round(now.total_cost, 6),
                "completion_s": round(makespan * self._time_scale, 4),
                "makespan": round(makespan, 4), "proven": bool(now.optimal and more.optimal),
                "paused": bool(state.get("paused")), "unavailable": sorted(unavailable),
                "seconds": round(time.monotonic() - began, 4)}

    def _plan(self, start: Any, goal: list[Unit], problem: Problem) -> Any:
        return solve(self.cell, start, goal, planner=self._planner, time_limit=self._time_limit,
                     computed=problem.computed, unavailable=problem.unavailable,
                     banned=problem.banned, relaxation_first=True)

    def close(self) -> None:
        """Stop answering; a quote being planned finishes first."""
        try:
            self._queryable.undeclare()
        except zenoh.ZError:
            pass  # the session is closed already
        try:
            self._calls.put(None, timeout=5.0)
        except queue.Full:
            return  # stuck behind calls: the thread is a daemon thread and ends with us
        self._thread.join(5.0)
