"""A scripted team for in-process tests of the execution layer: test doubles of the agent
processes on a `MemoryNetwork`, plus a dispatcher and a recorder of its events.

A `ScriptedAgent` answers each command at once with accepted, running and succeeded, or as
its script says for its k-th command (1-based): `fail` (accepted, running, failed), `hang`
(accepted, running, then nothing), `crash` (nothing, and no heartbeat any more) or `cut` (a
network cut begins: it does the work, counts its heartbeats on, but nothing it sends or is
sent arrives, for `cut_for` seconds or until `mend()`). Queries
are answered from its record, "unknown" for an action it never saw, as the real adapters
do (those are tested in tests/agents). The memory bus delivers synchronously, so answers
are queued for the dispatcher before its `publish` returns; only heartbeats come from a
thread, and they decide nothing but liveness. A worker (a human agent) finishes as a real
HMI does, through the finish rule: it reports the order's delivery, then its finish with
the evidence (agents.human.FinishGate).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from pathlib import Path
from typing import Any

from agents.human import FinishGate
from runtime.bus.messages import ActionState, Command, Event, Heartbeat, Message, Query, Status
from runtime.cell.loader import load_cell
from runtime.cell.model import AgentKind, Cell, RetryPolicy
from runtime.exec.dispatcher import Dispatcher, new_run_id
from runtime.exec.journal import Journal
from runtime.exec.knowledge import KnowledgeBase
from runtime.planning.task import goal_units, initial_state
from tests.support.memory_bus import MemoryBus, MemoryNetwork
from tests.support.processes import REPO

PAPER_CELL = REPO / "domains" / "paper_cell"
BEAT_PERIOD = 0.05


# What in-process tests change of the paper cell's execution fields: waits a test would
# otherwise sit through (a failed agent's backoff, an unreachable agent's grace).
QUICK = {"recovery_grace": 0.2}
QUICK_BACKOFF = 0.02


def paper_cell(heartbeat_timeout: float | None = None, *, retry: dict[str, Any] | None = None,
               **execution: float) -> Cell:
    """The paper's cell with QUICK waits; a short `heartbeat_timeout` makes losses and
    timeouts quick; other `execution` fields (recovery_grace, max_order_count, ...) as given;
    `retry` changes the retry policy's rule for every agent (attempts, ban_actions, ...)."""
    cell = load_cell(PAPER_CELL)
    changes: dict = {**QUICK, **execution}
    if heartbeat_timeout is not None:
        changes["heartbeat_timeout"] = heartbeat_timeout
    rule = dataclasses.replace(cell.retry.default, **{"backoff": QUICK_BACKOFF, **(retry or {})})
    return dataclasses.replace(cell, execution=dataclasses.replace(cell.execution, **changes),
                               retry=RetryPolicy(rule))


class ScriptedAgent:
    """One agent process, as scripted (see the module docstring)."""

    def __init__(self, bus: MemoryBus, name: str, script: dict[int, str] | None = None,
                 worker: bool = False) -> None:
        self.bus, self.name, self.worker = bus, name, worker
        self.script = dict(script or {})
        self.commands: list[Command] = []
        self.queries: list[Query] = []
        self.records: dict[str, Status] = {}  # action id -> last status sent
        self.alive = True
        self.connected = True  # False during a network cut
        self.cut_for: float | None = None  # how long a scripted cut lasts (None: until mend)
        self._mending: threading.Timer | None = None
        self._seq = 0
        self._lock = threading.Lock()
        bus.subscribe(bus.keys.cmd(name), self._on_message)

    def beat(self) -> None:
        with self._lock:
            if not self.alive:
                return
            self._seq += 1
            seq = self._seq
            if not self.connected:
                return
        self.bus.publish(self.bus.keys.heartbeat(self.name),
                         Heartbeat(cell=self.bus.cell, agent=self.name, seq=seq))

    def mend(self) -> None:
        """End a network cut: what it sends arrives again."""
        with self._lock:
            self.connected = True

    def close(self) -> None:
        if self._mending is not None:
            self._mending.cancel()
        self.bus.close()

    def remember(self, action_id: str, plan_version: int, state: ActionState) -> None:
        """Hold a status for `action_id` as if it had been sent before a restart."""
        self.records[action_id] = Status(cell=self.bus.cell, action_id=action_id,
                                         plan_version=plan_version, agent=self.name, state=state)

    def _on_message(self, msg: Message) -> None:
        if not self.alive or not self.connected:
            return
        if isinstance(msg, Query):
            self.queries.append(msg)
            known = self.records.get(msg.action_id or "")
            self._publish(known or Status(cell=self.bus.cell, action_id=msg.action_id,
                                          plan_version=msg.plan_version, agent=self.name,
                                          state=ActionState.UNKNOWN))
            return
        assert isinstance(msg, Command)
        self.commands.append(msg)
        fault = self.script.get(len(self.commands))
        if fault == "crash":
            with self._lock:
                self.alive = False
            return
        if fault == "cut":
            with self._lock:
                self.connected = False
            if self.cut_for is not None:
                self._mending = threading.Timer(self.cut_for, self.mend)
                self._mending.start()
        for state in (ActionState.ACCEPTED, ActionState.RUNNING):
            self._answer(msg, state)
        if fault == "hang":
            return
        if fault == "fail":
            self._answer(msg, ActionState.FAILED, reason="scripted failure")
            return
        info = msg.details.get("info")
        learned = [{"item": info, "value": msg.details["location"]}] if (
            msg.action == "cooperate" and msg.role == "lead" and info) else []
        evidence = None
        if self.worker:
            gate = FinishGate(msg, lambda d: self._answer(msg, ActionState.PROGRESS,
                                                          evidence=d.to_json()))
            evidence = gate.finish(gate.deliver("scripted").nonce, self.name).evidence
        self._answer(msg, ActionState.SUCCEEDED, learned=learned, evidence=evidence)

    def _answer(self, cmd: Command, state: ActionState, reason: str | None = None,
                learned: list[dict[str, Any]] | None = None,
                evidence: dict[str, Any] | None = None) -> None:
        status = Status(cell=self.bus.cell, action_id=cmd.action_id,
                        plan_version=cmd.plan_version, agent=self.name, state=state,
                        reason=reason, learned=learned or [], evidence=evidence)
        self.records[cmd.action_id] = status
        self._publish(status)

    def _publish(self, status: Status) -> None:
        if self.connected:
            self.bus.publish(self.bus.keys.status(self.name), status)


class ScriptedTeam:
    """A `ScriptedAgent` for every agent of a cell, each on its own bus, all beating."""

    def __init__(self, network: MemoryNetwork, cell: Cell,
                 scripts: dict[str, dict[int, str]] | None = None) -> None:
        scripts = scripts or {}
        self.agents = {name: ScriptedAgent(network.bus(cell.name), name, scripts.get(name),
                                           agent.kind is AgentKind.HUMAN)
                       for name, agent in cell.agents.items()}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True)

    def __getitem__(self, name: str) -> ScriptedAgent:
        return self.agents[name]

    def __enter__(self) -> ScriptedTeam:
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._stop.set()
        self._thread.join(5.0)
        for agent in self.agents.values():
            agent.close()

    def _beat(self) -> None:
        while True:
            for agent in self.agents.values():
                agent.beat()
            if self._stop.wait(BEAT_PERIOD):
                return


class Said(list):
    """The daemon's progress lines, as `say(message, level)` gets them; `levels` beside."""

    def __init__(self) -> None:
        super().__init__()
        self.levels: list[str] = []

    def __call__(self, message: str, level: str = "info") -> None:
        self.append(message)
        self.levels.append(level)


class EventLog:
    """Every event the dispatcher emits, as a monitor receives them."""

    def __init__(self, bus: MemoryBus) -> None:
        self.events: list[Event] = []
        bus.subscribe(bus.keys.events(), self._on)

    def _on(self, msg: Message) -> None:
        if isinstance(msg, Event):
            self.events.append(msg)

    def of(self, kind: str) -> list[dict]:
        return [e.data for e in self.events if e.kind == kind]


def dispatcher(network: MemoryNetwork, cell: Cell, journal: Path, *, cycles: int = 1,
               time_scale: float = 0.0) -> Dispatcher:
    """A dispatcher for a new run of `cell` on its own bus; `time_scale` 0 gives timeouts of
    one heartbeat timeout."""
    kb = KnowledgeBase(cell, initial_state(cell, cycles), goal_units(cell, cycles))
    return Dispatcher(kb, network.bus(cell.name), Journal(journal), run_id=new_run_id(),
                      time_scale=time_scale)


def start(d: Dispatcher) -> None:
    """Wait for the agents and make the first plan, as the daemon does."""
    d.wait_for_agents(timeout=2.0)
    d.first_plan()


def finish(d: Dispatcher, seconds: float = 20.0) -> str:
    """Run until the end, or for at most `seconds`; returns why it stopped."""
    return d.run(time.monotonic() + seconds)


def run(d: Dispatcher, seconds: float = 20.0) -> str:
    """`start` and `finish`."""
    start(d)
    return finish(d, seconds)
