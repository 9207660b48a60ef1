"""The daemon: one run of a cell's plan on a bus, from its journal to its report.

`shopfloor run` parses its flags, opens the bus, starts an in-process team when asked, and
drives this API:

    daemon = Daemon(cell, RunOptions(...), say=say, on_tick=ping)  # the lock; the journal read
    daemon.attach(bus)                                # the only daemon of the cell? then the journal
    report = daemon.run_until(stop)                   # agents, plan, run: until done or a signal
    daemon.close()

A start that fails (the lock held, another daemon's token on the bus, a bus that cannot be
opened, a journal that does not prove its state) changes nothing on disk: a fresh run moves
the earlier journal aside only once the lock, the bus and the token are its own.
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
from runtime.exec.dispatcher import QUICK_LIMIT, Dispatcher, Say, new_run_id
from runtime.exec.knowledge import KnowledgeBase
from runtime.exec.lock import DaemonLock, describe, holder, lock_path
from runtime.exec.run_state import Executed, RunState
from runtime.signals import Shutdown

AUTO = "auto"
# Run-ending reasons that leave the run unfinished in the journal (a restart resumes it).
INTERRUPTED = ("stopped by signal", "stopped", "dispatcher failed")
STOP_GRACE = 5.0  # s: a stopped loop ends within a step; past this, close() goes on anyway


@dataclass(frozen=True)
class RunOptions:
    """How to run a cell: the goal's size, the planner and its budget, the pace, when to stop,
    and the journal."""

    cycles: int = 1  # production cycles; a resumed run takes its cycles from the journal
    computed: bool = False  # costs without pinned terms; a resumed run takes it from the journal
    planner: str = "fd-opt"
    time_limit: float = 60.0  # planning budget per plan, s (the background search's)
    quick_limit: float = QUICK_LIMIT  # s: the budget of the plan adopted at once
    time_scale: float = 1.0  # multiplies the cell's action durations
    keep_running: bool = False  # stay up after the goal is reached, waiting for orders
    max_seconds: float | None = None  # give up after this long (None: generous; none at all
    # with keep_running)
    journal: Path | None = None  # None: default_journal(cell)
    resume: bool | str = False  # True: continue the journal's run; "auto": if it is unfinished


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
    plan_history: list[dict[str, Any]]  # every version: trigger, cost_before, cost, proven, bound
    executed: list[Executed]
    final_state: list[list[str]]
    journal: Path
    planning_seconds: float
    execution_seconds: float  # the run's time without planning
    run_id: str

    @property
    def cost(self) -> float:
        """What the steps that succeeded cost."""
        return sum(e.step.cost for e in self.executed if e.status == ActionState.SUCCEEDED)

    def to_json(self) -> dict[str, Any]:
        return {
            "goal_reached": self.goal_reached, "reason": self.reason,
            "plan_versions": self.plan_versions, "replans": self.replans,
            "plan_history": self.plan_history,
            "executed": [e.to_json() for e in self.executed], "cost": round(self.cost, 6),
            "final_state": self.final_state, "journal": str(self.journal),
            "run_id": self.run_id,
            "timing": {"planning_s": round(self.planning_seconds, 4),
                       "execution_s": round(self.execution_seconds, 4)},
        }


class Daemon:
    """One run of a cell: its lock, journal, knowledge base and dispatcher."""

    def __init__(self, cell: Cell, options: RunOptions, *, say: Say | None = None,
                 on_tick: Callable[[], None] | None = None) -> None:
        """`say(message, level="info")` gets the daemon's progress lines, level "info",
        "warning" (a failure, a lost agent, a held journal, a refusal) or "error";
        `on_tick()` is called from the dispatcher's loop at least every 0.5 s while it is
        sound, planning included (a hung loop stops calling it: a watchdog's ping)."""
        self.cell, self.options = cell, options
        if not options.quick_limit > 0:
            raise ShopfloorError(f"the quick planning budget must be > 0 s, got "
                                 f"{options.quick_limit}")
        self._say: Say = say if say is not None else (lambda _m, _level="info": None)
        self._on_tick = on_tick
        self.journal_path = options.journal or default_journal(cell)
        self.journal_path.parent.mkdir(parents=True, exist_ok=True)
        self.identity = holder()
        self._journal: J.Journal | None = None
        self._dispatcher: Dispatcher | None = None
        self._bus: Bus | None = None
        self._token: Any = None
        self._lock: DaemonLock | None = DaemonLock.acquire(lock_path(self.journal_path),
                                                           self.identity)
        try:
            self._settle()
        except BaseException:
            self.close()
            raise

    def _settle(self) -> None:
        """Decide between a new run and the journal's, reading (never writing) the journal:
        a resumed run must be one the records prove."""
        records: list[dict[str, Any]] = []
        if self.options.resume:
            records = J.replay(self.journal_path)
        self.resuming = bool(self.options.resume is True or (
            self.options.resume == AUTO and J.unfinished(records)))
        start = next((r["data"] for r in records if r["kind"] == J.START), None)
        if self.resuming and start is None:
            raise ShopfloorError(f"{self.journal_path}: nothing to resume (no run recorded)")
        if self.resuming:
            self._cycles, self._computed = start["cycles"], start["computed"]
        else:
            self._cycles, self._computed = self.options.cycles, self.options.computed
        self.kb = KnowledgeBase.at_start(self.cell, self._cycles, self._computed)
        self._state = RunState.replay(self.kb, records, str(self.journal_path)) \
            if self.resuming else RunState(self.kb)
        self.run_id = self._state.run_id or new_run_id()
        self.identity["run_id"] = self.run_id

    @property
    def dispatcher(self) -> Dispatcher:
        """The dispatcher on the attached bus."""
        if self._dispatcher is None:
            raise RuntimeError("the daemon has no bus yet: call attach(bus) first")
        return self._dispatcher

    def attach(self, bus: Bus) -> None:
        """Make sure no other daemon of the cell is on `bus`, claim it with a liveliness
        token, then settle the journal (a new run keeps an earlier run's journal under a
        timestamped name) and follow the agents. Before the agents start, so none of their
        news is missed."""
        if self._dispatcher is not None:
            raise RuntimeError("the daemon is already attached to a bus")
        self._bus = bus
        self._claim(bus)
        if not self.resuming:
            _keep_earlier_run(self.journal_path)
        self._journal = J.Journal(self.journal_path)
        o = self.options
        self._dispatcher = Dispatcher(self.kb, bus, self._journal, run_id=self.run_id,
                                      planner=o.planner, time_limit=o.time_limit,
                                      quick_limit=o.quick_limit, time_scale=o.time_scale,
                                      keep_running=o.keep_running, say=self._say,
                                      identity=dict(self.identity), on_tick=self._on_tick,
                                      state=self._state)
        if self.resuming:
            self._dispatcher.resume()

    def _claim(self, bus: Bus) -> None:
        """One daemon per cell on a bus: refuse to start beside a live token, then declare
        ours, and look again (two daemons starting at once: the greater name gives way)."""
        ours = bus.keys.daemon(f"{self.identity['host']}-{self.identity['pid']}")
        others = bus.live_tokens(bus.keys.daemons())
        if others:
            raise ShopfloorError(self._other_daemon(bus, others))
        self._token = bus.declare_token(ours)
        others = [k for k in bus.live_tokens(bus.keys.daemons()) if k != ours]
        if others and min(others) < ours:
            bus.undeclare(self._token)
            self._token = None
            raise ShopfloorError(self._other_daemon(bus, others))

    def _other_daemon(self, bus: Bus, tokens: list[str]) -> str:
        """Who the other daemon is: its token names host and pid; its state the start."""
        host, _, pid = tokens[0].rpartition("/")[2].rpartition("-")
        who = {"host": host, "pid": pid}
        state = bus.query_state(timeout=1.0) or {}
        theirs = state.get("daemon") if isinstance(state.get("daemon"), dict) else {}
        if str(theirs.get("pid")) == pid:
            who = theirs
        return f"another daemon runs cell {self.cell.name} on this bus ({describe(who)})"

    def run_until(self, stop: Shutdown) -> RunReport:
        """Wait for the agents, plan (or take up the journal's run) and execute until the
        run ends: the goal reached, no plan while no agent is missing (unless
        `keep_running`), the time budget spent, or a signal caught by `stop`. All of it runs
        on a worker thread, so a signal ends it at any point, planning included."""
        d = self.dispatcher
        outcome: dict[str, Any] = {}
        worker = threading.Thread(target=self._work, args=(outcome,), daemon=True)
        worker.start()
        if stop.wait(until=lambda: not worker.is_alive()):
            reason = "stopped by signal"
            d.stop()  # ends the planner processes at once, and the loop at its next step
            worker.join(STOP_GRACE)  # so that close() comes after the loop's last step
        else:
            reason = outcome.get("reason", "dispatcher failed")
        if reason.startswith(INTERRUPTED):
            d.announce_end(reason)  # monitors stop watching; the journal stays unfinished
        else:
            d.end(reason)
        began = outcome.get("began", time.monotonic())
        loop_s = time.monotonic() - began - (d.planning_seconds - outcome.get("planned", 0.0))
        return RunReport(goal_reached=self.kb.goal_reached(), reason=reason,
                         plan_versions=d.version, replans=d.replans,
                         plan_history=d.plan_versions, executed=d.executed,
                         final_state=self.kb.atoms(), journal=self.journal_path,
                         planning_seconds=d.planning_seconds,
                         execution_seconds=max(0.0, loop_s), run_id=self.run_id)

    def _work(self, outcome: dict[str, Any]) -> None:
        """The worker thread: the whole run; its reason (or its failure) goes to `outcome`."""
        d = self.dispatcher
        try:
            d.wait_for_agents(timeout=max(5.0, 3 * self.cell.execution.heartbeat_timeout))
            self._begin()
            o = self.options
            # Generous by default: ten times the plan's pace, plus time to replan and recover.
            budget = o.max_seconds or (float("inf") if o.keep_running else (
                120.0 + 10 * o.time_scale * sum(self.cell.duration(s.action) for s in d.plan)
                + self.cell.execution.recovery_grace))
            outcome["began"], outcome["planned"] = time.monotonic(), d.planning_seconds
            outcome["reason"] = d.run(time.monotonic() + budget)
        except Exception as err:  # reported in the run's reason, not as a traceback
            outcome["reason"] = f"dispatcher failed: {type(err).__name__}: {err}"
            self._say(outcome["reason"], "error")

    def _begin(self) -> None:
        """A new run is journaled and planned; a resumed one asks the agents about the
        actions that were in flight, and replans."""
        d = self.dispatcher
        who = {k: self.identity[k] for k in ("host", "pid")}
        if self.resuming:  # its `resume` record is written: the dispatcher took the run up
            self._say(f"resumed run {self.run_id} from {self.journal_path}: "
                      f"{len(d.executed)} actions recorded, {len(d.in_flight)} in flight")
            d.reconcile(timeout=self.cell.execution.heartbeat_timeout)
            d.query_in_flight(timeout=self.cell.execution.heartbeat_timeout)
            d.replan("resume", f"restart with {len(d.in_flight)} actions still running")
            return
        d.record(J.START, {"run_id": self.run_id, "cell": self.cell.name,
                           "source": self.cell.source, "cycles": self._cycles,
                           "computed": self._computed,
                           "goal": [[u.kind, u.at] for u in self.kb.goal], **who})
        self._say(f"run {self.run_id}: journal {self.journal_path}")
        d.first_plan()

    def close(self) -> None:
        """Stop answering state queries, close the journal, give up the token and the lock.
        Safe to call more than once."""
        if self._dispatcher is not None:
            self._dispatcher.close()
            self._dispatcher = None
        if self._token is not None and self._bus is not None and not self._bus.closed:
            self._bus.undeclare(self._token)
        self._token = None
        if self._lock is not None:
            self._lock.release()
            self._lock = None


def _keep_earlier_run(path: Path) -> None:
    """Never lose an earlier run's record: move a non-empty journal aside, under a name
    no other kept journal has."""
    if not (path.exists() and path.stat().st_size):
        return
    stem = f"{path.stem}.{time.strftime('%Y%m%d-%H%M%S')}"
    kept = path.with_name(f"{stem}{path.suffix}")
    for n in range(1, 1000):
        if not kept.exists():
            break
        kept = path.with_name(f"{stem}-{n}{path.suffix}")
    else:
        raise ShopfloorError(f"{path}: cannot find a free name to keep the earlier run under")
    path.rename(kept)
