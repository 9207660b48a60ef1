"""The daemon: one run of a cell's plan on a bus, from its journal to its report.

`shopfloor run` parses its flags, opens the bus, starts an in-process team when asked, and
drives this API:

    daemon = Daemon(cell, RunOptions(...), say=say)  # a fresh journal, or the one to resume
    daemon.attach(bus)                                # follow the agents, answer state queries
    daemon.wait_for_agents()                          # once the agents' processes are up
    daemon.start()                                    # the first plan, or the journal's run
    report = daemon.run_until(stop)                   # until done, the deadline or a signal
    daemon.close()
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from runtime.bus.interface import Bus
from runtime.bus.messages import ActionState
from runtime.cell.model import Cell
from runtime.errors import ShopfloorError
from runtime.exec import journal as J
from runtime.exec.dispatcher import Dispatcher, Executed
from runtime.exec.knowledge import KnowledgeBase
from runtime.exec.recovery import restore
from runtime.planning.task import goal_units, initial_state
from runtime.signals import Shutdown


@dataclass(frozen=True)
class RunOptions:
    """How to run a cell: the goal's size, the planner and its budget, the pace, when to stop,
    and the journal."""

    cycles: int = 1  # production cycles; a resumed run takes its cycles from the journal
    computed: bool = False  # costs without pinned terms; a resumed run takes it from the journal
    planner: str = "fd-opt"
    time_limit: float = 60.0  # planning budget per plan, s
    time_scale: float = 1.0  # multiplies the cell's action durations
    keep_running: bool = False  # stay up after the goal is reached, waiting for orders
    max_seconds: float | None = None  # give up after this long (None: generous)
    journal: Path | None = None  # None: default_journal(cell)
    resume: bool = False  # continue the run recorded in the journal


def default_journal(cell: Cell) -> Path:
    """Where a cell's journal goes unless told otherwise."""
    return Path(f".shopfloor/{cell.name}.journal")


@dataclass(frozen=True)
class RunReport:
    """How a run ended; `to_json()` is the report `shopfloor run --json` prints."""

    goal_reached: bool
    reason: str
    plan_versions: int
    replans: list[dict[str, Any]]
    executed: list[Executed]
    final_state: list[list[str]]
    journal: Path
    planning_seconds: float
    execution_seconds: float  # the run's time without planning

    @property
    def cost(self) -> float:
        """What the steps that succeeded cost."""
        return sum(e.step.cost for e in self.executed if e.status == ActionState.SUCCEEDED)

    def to_json(self) -> dict[str, Any]:
        return {
            "goal_reached": self.goal_reached, "reason": self.reason,
            "plan_versions": self.plan_versions, "replans": self.replans,
            "executed": [e.to_json() for e in self.executed], "cost": round(self.cost, 6),
            "final_state": self.final_state, "journal": str(self.journal),
            "timing": {"planning_s": round(self.planning_seconds, 4),
                       "execution_s": round(self.execution_seconds, 4)},
        }


class Daemon:
    """One run of a cell: its journal, knowledge base and dispatcher.

    Constructing it settles the journal before any bus is opened: a new run keeps an
    earlier run's journal under a timestamped name; a resumed run needs a recorded start.
    """

    def __init__(self, cell: Cell, options: RunOptions, *,
                 say: Callable[[str], None] | None = None) -> None:
        self.cell, self.options = cell, options
        self._say = say or (lambda _m: None)
        self.journal_path = options.journal or default_journal(cell)
        self.journal_path.parent.mkdir(parents=True, exist_ok=True)
        self._records: list[dict[str, Any]] = []
        if options.resume:
            self._records = J.replay(self.journal_path)
            start = next((r["data"] for r in self._records if r["kind"] == J.START), None)
            if start is None:
                raise ShopfloorError(f"{self.journal_path}: nothing to resume (no run recorded)")
            self._cycles, self._computed = start["cycles"], start["computed"]
        else:
            _keep_earlier_run(self.journal_path)
            self._cycles, self._computed = options.cycles, options.computed
        self._journal = J.Journal(self.journal_path)
        self.kb = KnowledgeBase(cell, initial_state(cell, self._cycles),
                                goal_units(cell, self._cycles), computed=self._computed)
        self._dispatcher: Dispatcher | None = None

    @property
    def dispatcher(self) -> Dispatcher:
        """The dispatcher on the attached bus."""
        if self._dispatcher is None:
            raise RuntimeError("the daemon has no bus yet: call attach(bus) first")
        return self._dispatcher

    def attach(self, bus: Bus) -> None:
        """Follow the agents' statuses, heartbeats and knowledge and the orders on `bus`, and
        answer its state queries. Before the agents start, so none of their news is missed."""
        if self._dispatcher is not None:
            raise RuntimeError("the daemon is already attached to a bus")
        o = self.options
        self._dispatcher = Dispatcher(self.kb, bus, self._journal, planner=o.planner,
                                      time_limit=o.time_limit, time_scale=o.time_scale,
                                      keep_running=o.keep_running, say=self._say)

    def wait_for_agents(self) -> None:
        """Wait for every agent's first heartbeat (the silent ones are lost from the start),
        then for the live ones to listen for commands."""
        self.dispatcher.wait_for_agents(
            timeout=max(5.0, 3 * self.cell.execution.heartbeat_timeout))

    def start(self) -> None:
        """Begin the run: a new run is journaled and planned; a resumed one takes up the
        journal's state, asks the agents about the actions that were in flight, and replans."""
        d = self.dispatcher
        if self.options.resume:
            history = restore(self.kb, self._records)
            d.resume(history)
            self._say(f"resumed from {self.journal_path}: {len(d.executed)} actions recorded, "
                      f"{len(history.in_flight)} in flight")
            d.query_in_flight(timeout=self.cell.execution.heartbeat_timeout)
            d.replan("resume", f"restart with {len(d.in_flight)} actions still running")
            return
        self._journal.append(J.START, {"cell": self.cell.name, "source": self.cell.source,
                                       "cycles": self._cycles, "computed": self._computed,
                                       "goal": [[u.kind, u.at] for u in self.kb.goal]})
        d.first_plan()

    def run_until(self, stop: Shutdown) -> RunReport:
        """Execute until the run ends: the goal reached or no plan left (unless
        `keep_running`), the time budget spent, or a signal caught by `stop`."""
        d = self.dispatcher
        # Generous by default: ten times the plan's pace, plus time to replan and recover.
        budget = self.options.max_seconds or 120.0 + 10 * self.options.time_scale * sum(
            self.cell.duration(s.action) for s in d.plan)
        began, planned_before = time.monotonic(), d.planning_seconds
        reason = _run_in_thread(d, began + budget, stop)
        loop_s = time.monotonic() - began - (d.planning_seconds - planned_before)
        d.announce_end(reason)
        return RunReport(goal_reached=self.kb.goal_reached(), reason=reason,
                         plan_versions=d.version, replans=d.replans, executed=d.executed,
                         final_state=self.kb.atoms(), journal=self.journal_path,
                         planning_seconds=d.planning_seconds, execution_seconds=loop_s)

    def close(self) -> None:
        """Stop answering state queries and close the journal."""
        if self._dispatcher is not None:
            self._dispatcher.close()
        else:
            self._journal.close()


def _keep_earlier_run(path: Path) -> None:
    """Never lose an earlier run's record: move a non-empty journal aside."""
    if path.exists() and path.stat().st_size:
        path.rename(path.with_suffix(f".{time.strftime('%Y%m%d-%H%M%S')}.journal"))


def _run_in_thread(d: Dispatcher, deadline: float, stop: Shutdown) -> str:
    """Run the dispatcher on a worker thread, so that this thread sees signals; a SIGTERM
    ends the run between events (the journal is complete)."""
    result: list[str] = []
    worker = threading.Thread(target=lambda: result.append(d.run(deadline)), daemon=True)
    worker.start()
    if stop.wait(until=lambda: not worker.is_alive()):
        return "stopped by signal"
    return result[0] if result else "dispatcher stopped"
