"""The dispatcher: runs a plan as events on the bus and replans when the world departs from it.

One thread owns all execution state and consumes one event queue (statuses, heartbeats,
knowledge, orders, operators' controls, and the messages the bus refused), so there is no
locking beyond the queue; planners run beside it (`runtime.exec.anytime`) and hand back
their plans, which it takes up between events. A step is dispatched as soon as the steps it
waits for in the schedule have succeeded and its agents are ready, so agents work in
parallel. Each step is tracked by its action id,
`<run id>-v<plan version>s<step index>`, unique across runs; a status for an action that is
not in flight (a duplicate, a late one, one of an abandoned plan or another run) is journaled
and otherwise ignored, so no effect is ever applied twice.

Events that arrive together are handled together: the queue is drained (bounded in count and
time), every event is checked against the cell and applied, and the plan is redone once for
all of them. A message that fails a check, or whose handling raises, is journaled as refused
and the loop goes on. A control (`runtime.exec.controls`) is answered with a `control` event
whether it is honoured or not, and journaled before it takes effect.

The run's state (`runtime.exec.run_state`) changes only by journal records: `record()`
writes one and applies it, the same transition a resumed daemon replays. This module is the
loop (drain, dispatch, hold, end); the dispatcher's other jobs are its parts, one module
each: planning (`planning_loop`), the commands a step leaves as (`commands`), what agents
say (`on_agents`), what operators ask (`on_operators`), the start after a restart
(`resuming`) and the state answer (`snapshot`).

The journal is written ahead: a command leaves only once its dispatch record is on disk.
Statuses and results are synced with the next dispatch (group commit); after a crash the
agents are asked about whatever was in flight, so nothing needs them on disk sooner. While
the journal cannot be written (a full disk) nothing is handled or dispatched; the dispatcher
retries with a bounded backoff and goes on where it stood.
"""

from __future__ import annotations

import errno
import logging
import queue
import secrets
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from runtime.bus.interface import Bus
from runtime.bus.messages import (
    Command,
    Control,
    Event,
    EventKind,
    Heartbeat,
    Knowledge,
    Message,
    Order,
    Rejected,
    Status,
)
from runtime.exec import journal as J
from runtime.exec.anytime import Background, QuickJob
from runtime.exec.commands import Commands
from runtime.exec.controls import Controls
from runtime.exec.finish import FinishCheck
from runtime.exec.health import Health
from runtime.exec.knowledge import KnowledgeBase
from runtime.exec.on_agents import KNOWLEDGE_EVERY, AgentEvents
from runtime.exec.on_operators import OperatorEvents
from runtime.exec.planning_loop import KNOWLEDGE_REPLAN_EVERY, PlanningLoop
from runtime.exec.resuming import Resuming
from runtime.exec.run_state import Executed, RunState
from runtime.exec.screening import Noise, short
from runtime.exec.snapshot import Asked, Snapshots
from runtime.planning.plan import PlanStep, describe

log = logging.getLogger(__name__)

MAX_BATCH = 10_000  # events handled before the plan is redone, at most
BATCH_SECONDS = 0.25  # and for at most this long
RETRY_FIRST, RETRY_LONGEST = 0.25, 5.0  # waits between attempts to write a held journal, s
HOLDING_EVERY = 10.0  # s between the lines that say who the daemon is waiting for
QUICK_LIMIT = 1.0  # s: the budget of the plan adopted at once (anytime replanning)
ANSWERS_KEPT = 20  # answers to controls the state keeps, for senders that missed the event
TICK_EVERY = 0.25  # s: the longest wait of the loop between two calls of `on_tick`
Say = Callable[..., None]  # say(message, level="info"), level "info", "warning" or "error"


def new_run_id() -> str:
    """A fresh run's id: `r` and 10 hex digits."""
    return "r" + secrets.token_hex(5)


class Dispatcher(PlanningLoop, Commands, AgentEvents, OperatorEvents, Resuming, Snapshots):
    """Executes plans for one cell. `run()` returns when the goal is reached or no plan is
    left while no agent is missing (unless `keep_running`), when an operator's cancel has let
    the actions in flight finish, at `deadline`, or on `stop()`.

    Planning is anytime: a plan found within `quick_limit` seconds is adopted at once and, if
    it is not proven optimal, a background search with the full `time_limit` from the same
    start state proves it or replaces it at a safe point (`runtime.exec.anytime`). The loop
    never waits for a planner: it goes on hearing agents and operators, and calls `on_tick`
    at least every 0.5 s while it is sound (a watchdog's ping: no wait of its own is longer
    than TICK_EVERY, and a batch of events is handled within BATCH_SECONDS).

    One thread drives it; only `snapshot` (state queries, answered by the loop between two
    events) and `stop` are called from others.
    """

    def __init__(self, kb: KnowledgeBase, bus: Bus, journal: J.Journal, *, run_id: str,
                 planner: str = "fd-opt", time_limit: float = 60.0,
                 quick_limit: float = QUICK_LIMIT, time_scale: float = 1.0,
                 keep_running: bool = False, say: Say | None = None,
                 identity: dict[str, Any] | None = None,
                 on_tick: Callable[[], None] | None = None,
                 state: RunState | None = None) -> None:
        self._kb, self._bus, self._journal = kb, bus, journal
        # Everything the journal determines changes only through `record` (run_state.py).
        self._run = state if state is not None else RunState(kb)
        if self._run.kb is not kb:
            raise ValueError("the run state must hold the dispatcher's knowledge base")
        self._run_id, self._identity = run_id, identity or {}
        self._planner, self._time_limit, self._time_scale = planner, time_limit, time_scale
        self._quick_limit = min(quick_limit, time_limit)
        self._keep_running = keep_running
        self._say: Say = say if say is not None else (lambda _m, _level="info": None)
        self._on_tick = on_tick or (lambda: None)
        self._hb_timeout = kb.cell.execution.heartbeat_timeout
        self._items = kb.items()
        self._outbox: list[tuple[PlanStep, list[tuple[str, Command]]]] = []  # not sent yet
        self._wanted: list[tuple[str, str, bool]] = []  # replan triggers not acted on yet
        self._knowledge: dict[tuple[str, str], tuple[Knowledge, int]] = {}  # this batch's
        self._knowledge_replan = -KNOWLEDGE_REPLAN_EVERY  # monotonic: the last one for it
        self._knowledge_due = 0.0  # monotonic: when the pending knowledge is taken up
        self._knowledge_taken = -KNOWLEDGE_EVERY  # monotonic: when it last was
        # per agent, the items a cost of it depends on: a change of any other costs nothing
        self._costed = {n: frozenset(a.requires.values()) for n, a in kb.cell.agents.items()
                        if a.is_robot}
        self._recovering: dict[str, dict[str, Status]] | None = None  # while reconciling
        self._answered: set[str] = set()  # agents whose account of the run is complete
        self._answers: deque[dict[str, Any]] = deque(maxlen=ANSWERS_KEPT)  # to controls
        self._job: QuickJob | None = None  # a plan being made; nothing new leaves meanwhile
        self._job_for: dict[str, Any] = {}  # what that plan answers: trigger, detail, ...
        self._background: Background | None = None  # proving or bettering the current plan
        self._bg_for: dict[str, Any] = {}  # its failed places, what had left before it, ...
        self._no_plan: str | None = None
        self._held: str | None = None  # why the journal cannot be written, while it cannot
        self._said_holding = 0.0
        self._planning_seconds = 0.0  # time spent planning, for the report's timing
        self._stop = threading.Event()
        self._health = Health(kb.cell, kb.lost)
        self._finishes = FinishCheck(kb.cell)  # a worker's finish, checked again here
        self._noise = Noise(self.record, self._emit, self._say)
        self._events: queue.Queue[Message | Rejected | Asked] = bus.queue_subscribe(
            [bus.keys.all_status(), bus.keys.all_heartbeats(), bus.keys.all_knowledge(),
             bus.keys.order(), bus.keys.control()])
        self._state_queryable = bus.declare_state_queryable(self.snapshot)

    # -- what the daemon reads -----------------------------------------------------

    @property
    def kb(self) -> KnowledgeBase:
        """What the dispatcher believes; its effects and knowledge are applied here."""
        return self._kb

    @property
    def version(self) -> int:
        """The current plan version (0 before the first plan)."""
        return self._run.version

    @property
    def plan(self) -> list[PlanStep]:
        """The steps of the current plan, dispatched or not."""
        return list(self._run.steps.values())

    @property
    def replans(self) -> list[dict[str, Any]]:
        """Every plan adopted after the first: {plan_version, trigger, detail}."""
        return list(self._run.replans)

    @property
    def executed(self) -> list[Executed]:
        """The steps that ended, in the order they ended."""
        return list(self._run.executed)

    @property
    def in_flight(self) -> list[str]:
        """The action ids dispatched and not yet ended."""
        return list(self._run.flights)

    @property
    def plan_versions(self) -> list[dict[str, Any]]:
        """Every plan version's status: {version, trigger, detail, cost_before, cost, proven,
        lower_bound}; a later proof or bound updates its version's entry."""
        return [dict(v) for v in self._run.versions]

    @property
    def controls(self) -> Controls:
        """What the operator has asked of the run."""
        return self._run.controls

    @property
    def planning_seconds(self) -> float:
        """Time spent planning so far."""
        return self._planning_seconds

    @property
    def no_plan(self) -> str | None:
        """Why there is no plan, while there is none."""
        return self._no_plan

    @property
    def state(self) -> RunState:
        """The run's journaled state (read it on the dispatcher's thread only)."""
        return self._run

    def record(self, kind: str, data: dict[str, Any], *, sync: bool = True) -> dict[str, Any]:
        """Journal a record, then apply it to the run state: the one way that state changes,
        live as on replay."""
        rec = self._journal.append(kind, data, sync=sync)
        self._run.apply(rec)
        return rec


















    # -- dispatch ------------------------------------------------------------------

    def _dispatch_ready(self) -> None:
        """Send every step that may start now. Their dispatch records are made durable
        together, before any command leaves (write-ahead). Nothing leaves while paused,
        cancelling, or while a plan is being made (the current one is about to go)."""
        if self._journal.fault is not None or self._outbox or self._job is not None \
                or self._run.controls.paused or self._run.controls.cancelled:
            return
        out = self._run.controls.out_of_service
        now = time.monotonic()
        busy = self._busy()
        ready = []
        for index in self._run.pending:
            step = self._run.steps[index]
            if not self._run.after[index] <= self._run.done_steps or self._run.waits.get(index, set()) & set(
                    self._run.flights):
                continue
            if set(step.agents) & busy or not all(self._health.ready(a, now) and a not in out
                                                  for a in step.agents):
                continue
            ready.append(step)
            busy |= set(step.agents)
        if not ready:
            return
        self._outbox = [(step, self._prepare(step)) for step in ready]
        self._send_outbox()

    def _send_outbox(self) -> None:
        """Publish the prepared commands once their dispatch records are durable; while the
        journal cannot be written they wait."""
        if not self._outbox or not self._journal.sync():
            return
        now = time.monotonic()
        for step, batch in self._outbox:
            flight = self._run.flights.get(batch[0][1].action_id)
            if flight is not None:
                flight.deadline = now + flight.timeout  # from when it really leaves
            # announced first: a monitor (the factory's coordinator) never sees work begun
            # that it was not told of, even if the daemon dies between the two
            self._emit(EventKind.DISPATCH, action_id=batch[0][1].action_id, step=step.index,
                       what=describe(step))
            for key, cmd in batch:
                self._bus.publish(key, cmd)
            self._say(f"-> {batch[0][1].action_id} {describe(step)}")
        self._outbox = []






    # -- events --------------------------------------------------------------------

    def _handle(self, msg: Message | Rejected | Asked) -> None:
        """Apply one event. Whatever goes wrong is journaled as a refused message; only a
        journal that cannot be used at all ends the loop."""
        try:
            match msg:
                case Asked():  # a state query from another thread: answered here, safely
                    msg.answer = self._snapshot()
                    msg.done.set()
                case Rejected():
                    self._noise.refuse(msg.reason, security=msg.impostor, key=msg.key,
                                       size=msg.size)
                case Status():
                    self._on_status(msg)
                case Heartbeat():
                    self._on_heartbeat(msg)
                case Knowledge():
                    self._on_knowledge(msg)
                case Order():
                    self._on_order(msg)
                case Control():
                    self._on_control(msg)
                case _:
                    self._noise.refuse(f"a {msg.type} message where the daemon listens for "
                                       "statuses, heartbeats, knowledge, orders and controls",
                                       security=False, msg_type=msg.type)
        except J.JournalError:
            raise
        except Exception as err:  # a bug or a message no check foresaw: never the loop's end
            log.debug("handling %r failed", msg, exc_info=True)
            self._noise.refuse(f"{type(err).__name__} while handling it: {err}", security=False,
                               msg_type=getattr(msg, "type", None),
                               agent=getattr(msg, "agent", None),
                               action_id=getattr(msg, "action_id", None))






















    # -- the loop ------------------------------------------------------------------

    def wait_for_agents(self, timeout: float) -> None:
        """Wait for the first heartbeat of every agent; those silent are lost from the start.
        Then wait (up to 2 s each) for the others to listen for commands, since
        subscriptions travel apart from heartbeats."""
        agents = self._kb.cell.agents
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not self._stop.is_set() and not all(
                self._health.heard(a) for a in agents):
            self._on_tick()
            self._drain(timeout=0.05)
        for agent in agents:
            if not self._health.heard(agent):
                self._health.mark_lost(agent)
                self._say(f"{agent} sent no heartbeat: treated as lost", "warning")
        for agent in sorted(set(agents) - self._kb.lost):
            until = time.monotonic() + 2.0
            while not self._stop.is_set():  # in slices: the ticks go on meanwhile
                self._on_tick()
                left = until - time.monotonic()
                if left <= 0 or self._bus.wait_for_subscriber(self._bus.keys.cmd(agent),
                                                              timeout=min(TICK_EVERY, left)):
                    break

    def _drain(self, timeout: float) -> None:
        """Handle what is queued: the first event waits up to `timeout`, then up to
        MAX_BATCH more for at most BATCH_SECONDS, stopping at once if the journal fails;
        then take up the batch's knowledge."""
        self._loop_thread, self._drained_at = threading.get_ident(), time.monotonic()
        try:
            msg = self._events.get(timeout=timeout)
        except queue.Empty:
            msg = None
        if msg is not None:
            self._handle(msg)
            end = time.monotonic() + BATCH_SECONDS
            for _ in range(MAX_BATCH):
                if self._journal.fault is not None or time.monotonic() > end:
                    break
                try:
                    msg = self._events.get_nowait()
                except queue.Empty:
                    break
                self._handle(msg)
        self._drained_at = time.monotonic()
        if self._knowledge and self._journal.fault is None and \
                time.monotonic() >= self._knowledge_due:
            self._take_knowledge()

    def _idle(self) -> bool:
        return not self._run.flights and not self._run.pending and self._job is None \
            and not self._knowledge  # news not taken up yet may change the plan

    def _cycle(self) -> None:
        """One turn of the loop after dispatching: hear what came, watch the clock, take up
        what the planners found, and replan for what happened."""
        self._on_tick()
        self._drain(timeout=0.02)
        self._check_time(time.monotonic())
        self._poll_planning()
        self._replan_if_wanted()

    def run(self, deadline: float) -> str:
        """Dispatch and react until done; returns the reason it stopped. Time paused does
        not count against `deadline`."""
        try:
            return self._loop(deadline)
        finally:  # what agents said last is journaled, however the run ends
            if self._knowledge and self._journal.fault is None:
                self._take_knowledge()
            self._drained_at = float("-inf")  # no loop to answer state queries: read them

    def _loop(self, deadline: float) -> str:
        while not self._stop.is_set():
            if self._journal.fault is not None:
                ended = self._hold_journal(deadline)
                if ended:
                    return ended
            self._dispatch_ready()
            if self._run.controls.cancelled and not self._run.flights:
                return "cancelled"
            if self._idle():
                if self._no_plan is not None:
                    missing = self._missing(time.monotonic())
                    if missing:  # they may come back: hold rather than end
                        self._holding(missing, deadline)
                    elif not self._keep_running:
                        return f"no plan: {self._no_plan}"
                elif not self._keep_running:
                    if self._kb.goal_reached():
                        return "goal reached"
                    if not self._wanted:
                        self._want("failure", "plan finished but the goal is not reached")
            if time.monotonic() > deadline + self._run.controls.paused_seconds():
                return "deadline reached"
            self._cycle()
        return "stopped"

    def stop(self) -> None:
        """End `run()` (and a held journal's wait) at its next step, and any background
        search at once; from any thread."""
        self._stop.set()
        for planning in (self._job, self._background):
            if planning is not None:
                planning.cancel()

    def _holding(self, missing: dict[str, str], deadline: float) -> None:
        """Say now and then who the cell waits for while there is no plan without them."""
        now = time.monotonic()
        if now - self._said_holding < HOLDING_EVERY:
            return
        self._said_holding = now
        who = "; ".join(f"{a} ({why})" for a, why in sorted(missing.items()))
        left = f"until the deadline in {deadline - now:.0f} s" if deadline < float("inf") \
            else "until it is stopped"
        self._say(f"holding: no plan without {who}; waiting for them {left}", "warning")
        self._emit(EventKind.HOLDING, missing=missing, reason=short(self._no_plan or ""))

    def _hold_journal(self, deadline: float) -> str | None:
        """The journal cannot be written: handle and dispatch nothing, retry with a bounded
        backoff, and go on where things stood once it can. Returns why the run ends, if it
        ends meanwhile."""
        err = self._journal.fault
        code = errno.errorcode.get(err.errno or 0, "error")
        self._held = f"{self._journal.path}: {code} ({err.strerror or err})"
        self._say(f"HOLD: cannot write the journal {self._held}; nothing new is dispatched "
                  "until it can be written (retrying)", "warning")
        self._emit(EventKind.JOURNAL_HELD, journal=str(self._journal.path), error=self._held)
        began, wait = time.monotonic(), RETRY_FIRST
        while not self._journal.retry():
            if time.monotonic() + wait > deadline:
                return "deadline reached"
            # Still sound, only waiting: a watchdog restart would lose the records waiting
            # in memory, so the ticks go on.
            until = time.monotonic() + wait
            while time.monotonic() < until:
                self._on_tick()
                if self._stop.wait(min(TICK_EVERY, until - time.monotonic())):
                    return "stopped"
            wait = min(wait * 2, RETRY_LONGEST)
        held = time.monotonic() - began
        for flight in self._run.flights.values():
            flight.deadline += held  # nothing was watched meanwhile
        self._held = None
        self._say(f"journal {self._journal.path} writable again after {held:.1f} s: going on")
        self._emit(EventKind.JOURNAL_OK, journal=str(self._journal.path), held_s=round(held, 1))
        self._send_outbox()
        return None







    # -- reporting -----------------------------------------------------------------

    def end(self, reason: str) -> None:
        """The run is over: journal its end (a later `--resume auto` starts afresh) and tell
        monitors (`shopfloor watch` ends on this event)."""
        self._noise.close()
        self.record(J.END, {"run_id": self._run_id, "reason": short(reason),
                             "goal_reached": self._kb.goal_reached()})
        self.announce_end(reason)

    def announce_end(self, reason: str) -> None:
        """Tell monitors the run is over."""
        self._emit(EventKind.FINISHED, reason=reason, goal_reached=self._kb.goal_reached())

    def _emit(self, kind: EventKind, **data: Any) -> None:
        self._bus.publish(self._bus.keys.events(), Event(cell=self._bus.cell, kind=kind,
                                                         plan_version=self._run.version, data=data))

    def close(self) -> None:
        """End any background search, stop answering state queries, journal the count of
        what was left out, and close the journal."""
        if self._job is not None:
            self._job.cancel()
        if self._background is not None:
            self._background.cancel(wait=2.0)
            self._background = None
        self._bus.undeclare(self._state_queryable)
        self._noise.close()
        self._journal.close()
