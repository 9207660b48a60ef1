"""The adapter protocol: what every agent process (sim arm, Franka, human HMI) does alike.

An adapter listens for `Command`s on its cmd key, runs them one at a time on a worker
thread and reports accepted -> running -> (progress) -> succeeded/failed. Heartbeats go on
while an action runs. Subclasses only implement `execute`. The bus contract is in
docs/bus.md; `serve` runs one adapter as a process for `shopfloor agent KIND`.
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from agents.journal import AgentJournalError, Execution, ExecutionJournal
from runtime.bus.config import BusConfig, Security
from runtime.bus.interface import Bus
from runtime.bus.keys import check_id
from runtime.bus.messages import Command, Heartbeat, Message, Query, Status
from runtime.bus.session import ZenohBus
from runtime.config import FieldReader, load_yaml
from runtime.errors import ConfigError, ShopfloorError
from runtime.signals import Shutdown
from runtime.systemd import Notifier

log = logging.getLogger(__name__)

Report = Callable[[str, float | None], None]
"""`report(note, progress)`: publish a progress status; progress is a fraction in [0, 1]."""


@dataclass
class Outcome:
    """How an action ended. `learned` entries are {"item": str, "value": any}; `evidence`
    is a worker's finish (runtime.bus.evidence.Finish as JSON data)."""

    succeeded: bool
    reason: str | None = None
    learned: list[dict[str, Any]] = field(default_factory=list)
    evidence: dict[str, Any] | None = None


class Adapter:
    """Base of every agent adapter. Subclasses implement `execute`.

    Guarantees the dispatcher can rely on: each action_id runs at most once (a repeated
    command is answered with its recorded status), commands run one at a time in arrival
    order, an exception in `execute` becomes a failed status, and a `Query` is answered
    from the record (state "unknown" for an action never seen).

    With a `journal` path the record survives the process (agents.journal): after a
    restart finished actions are answered with their result, an action the dead process
    left running or queued is failed with a reason saying so (never re-run), and those are
    announced once on the status key, so a daemon waiting for them hears at once.
    """

    def __init__(self, bus: Bus, agent_id: str, heartbeat_period: float = 0.5, *,
                 journal: str | Path | None = None) -> None:
        if heartbeat_period <= 0:
            raise ShopfloorError(f"heartbeat_period must be > 0, got {heartbeat_period}")
        self.bus = bus
        self.agent_id = check_id("agent", agent_id)
        self.heartbeat_period = heartbeat_period
        self.stopping = threading.Event()  # set by stop()/die(); long actions wait on it
        self._lock = threading.Lock()
        self._records: dict[str | None, Status] = {}
        self._executions: dict[str, dict[str, Any]] = {}  # action id -> the step it names
        self._journal = ExecutionJournal(journal, self.agent_id) if journal is not None else None
        self._announce: list[Status] = []
        if self._journal is not None:
            for entry in self._journal.entries.values():
                self._records[entry.action_id] = self._recorded(entry)
                self._executions[entry.action_id] = {
                    "action": entry.action, "args": list(entry.args),
                    "agents": list(entry.agents), "finished": entry.finished}
            self._announce = [self._records[e.action_id] for e in self._journal.closed_out]
        self._received = 0
        self._queue: queue.Queue[Command | None] = queue.Queue()
        self._busy: str | None = None
        self._beating = threading.Event()
        self._beating.set()
        self._muted = False
        self._dead = False
        self._seq = 0
        self._boot = secrets.token_hex(8)  # this process's heartbeats, told from any other's
        self._threads: list[threading.Thread] = []
        self._sub: Any = None

    # -- to implement --------------------------------------------------------------

    def execute(self, cmd: Command, report: Report) -> Outcome:
        """Carry out one command, blocking until it ends. Long actions should return early
        (failed) when `self.stopping` is set."""
        raise NotImplementedError

    def on_receive(self, cmd: Command, count: int) -> None:
        """Hook called once per new command, in arrival order, before it is accepted;
        `count` is 1 for the first command this adapter received."""

    # -- lifecycle -----------------------------------------------------------------

    def start(self) -> None:
        """Listen for commands and queries, start the worker and the heartbeat."""
        if self._threads:
            raise ShopfloorError(f"adapter {self.agent_id} already started")
        # Listening first: a daemon that hears this adapter (a heartbeat, an announcement)
        # and answers at once must find its command key subscribed. Early commands queue.
        self._sub = self.bus.subscribe(self.bus.keys.cmd(self.agent_id), self._on_message)
        for name, target in (("worker", self._work), ("heartbeat", self._heartbeat)):
            thread = threading.Thread(target=target, name=f"{self.agent_id}-{name}", daemon=True)
            thread.start()
            self._threads.append(thread)

    def stop(self, timeout: float = 5.0) -> None:
        """Stop taking commands; a running action is asked to end (via `stopping`) and,
        like every command still queued, reports failed "adapter stopped"."""
        if self.stopping.is_set():
            return
        self.stopping.set()  # first: a message still in flight is then ignored
        self._unsubscribe()
        self._queue.put(None)
        for thread in self._threads:
            thread.join(timeout)
        while True:
            try:
                cmd = self._queue.get_nowait()
            except queue.Empty:
                break
            if cmd is not None:
                self._end(cmd, self._status(cmd, "failed", reason="adapter stopped",
                                            interrupted=True))
        if self._journal is not None:
            self._journal.close()

    def die(self) -> None:
        """Stop everything at once, as if the process had died: no more statuses,
        heartbeats or answers, and the running action is abandoned silently."""
        with self._lock:
            self._dead = True
        self._beating.clear()
        self.stopping.set()
        self._unsubscribe()
        self._queue.put(None)
        if self._journal is not None:
            self._journal.close()  # a dead process writes nothing more, not even the end

    @property
    def journal_path(self) -> Path | None:
        """The file this adapter's record survives in (None: kept in memory only)."""
        return self._journal.path if self._journal is not None else None

    @property
    def dead(self) -> bool:
        """True after `die()`: a process serving this adapter exits non-zero."""
        return self._dead

    def __enter__(self) -> Adapter:
        self.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop()

    # -- fault injection and unreachable hardware ---------------------------------

    def pause_heartbeats(self) -> None:
        """Stop heartbeating (the agent looks unreachable) while commands still run."""
        self._beating.clear()

    def resume_heartbeats(self) -> None:
        """Heartbeat again (the hardware is back); a dead adapter stays silent."""
        if not self._dead:
            self._beating.set()

    def mute(self) -> None:
        """Publish nothing at all (no statuses, heartbeats or answers) while work goes on,
        as behind a network partition."""
        with self._lock:
            self._muted = True
        self.pause_heartbeats()

    def unmute(self) -> None:
        """End `mute()`: publish and heartbeat again; queries get the true record."""
        with self._lock:
            self._muted = False
        self.resume_heartbeats()

    # -- record --------------------------------------------------------------------

    def last_status(self, action_id: str | None) -> Status | None:
        """The last status this adapter published (or would have) for an action."""
        with self._lock:
            return self._records.get(action_id)

    # -- internals -----------------------------------------------------------------

    def _unsubscribe(self) -> None:
        with self._lock:  # stop() and die() may race; undeclare once, outside the lock
            sub, self._sub = self._sub, None
        if sub is not None and not self.bus.closed:
            self.bus.undeclare(sub)

    def _on_message(self, msg: Message) -> None:
        if self.stopping.is_set():
            return
        if isinstance(msg, Query):
            self._answer(msg)
        elif isinstance(msg, Command):
            self._receive(msg)
        else:
            log.warning("%s: ignoring %s on the cmd key", self.agent_id, msg.type)

    def _answer(self, query: Query) -> None:
        if query.agent != self.agent_id:
            return
        if query.run is not None:  # everything of that run: each status with its step
            prefix = f"{query.run}-"
            with self._lock:
                mine = [(s, dict(self._executions[a])) for a, s in self._records.items()
                        if a is not None and a.startswith(prefix) and a in self._executions]
            for status, execution in mine:
                self._send(dataclasses.replace(status, stamp=time.time(), execution=execution))
            # the end of the answer, so the daemon need not wait for more
            self._send(Status(cell=self.bus.cell, agent=self.agent_id, state="unknown",
                              execution={"answered": len(mine), "run": query.run}))
            return
        with self._lock:
            recorded = self._records.get(query.action_id)
        if recorded is None:
            recorded = Status(
                cell=self.bus.cell, action_id=query.action_id, plan_version=query.plan_version,
                agent=self.agent_id, state="unknown",
            )
        self._send(dataclasses.replace(recorded, stamp=time.time()))

    def _receive(self, cmd: Command) -> None:
        if cmd.agent != self.agent_id:
            log.warning("%s: ignoring command addressed to %s", self.agent_id, cmd.agent)
            return
        with self._lock:
            recorded = self._records.get(cmd.action_id)
            if recorded is None:
                self._received += 1
                count = self._received
                # Reserve the id now so a duplicate arriving meanwhile is not run again.
                self._records[cmd.action_id] = self._status(cmd, "accepted")
                self._executions[cmd.action_id] = {"action": cmd.action, "args": list(cmd.args),
                                                   "agents": list(cmd.agents), "finished": None}
        if recorded is not None:
            log.info("%s: duplicate command %s, re-sending its status", self.agent_id,
                     cmd.action_id)
            self._send(dataclasses.replace(recorded, stamp=time.time()))
            return
        problem = self._journaled(lambda j: j.accept(cmd))
        if problem is not None:  # not recorded, so not run: a restart could not answer for it
            self._record(self._status(cmd, "failed", reason=f"not executed: {problem}"))
            return
        self.on_receive(cmd, count)
        self._send(self._records[cmd.action_id])
        self._queue.put(cmd)

    def _journaled(self, write: Callable[[ExecutionJournal], None]) -> str | None:
        """Write to the journal if there is one; the problem, if it failed."""
        if self._journal is None:
            return None
        try:
            write(self._journal)
        except AgentJournalError as err:
            log.error("%s: %s", self.agent_id, err)
            return str(err)
        return None

    def _recorded(self, entry: Execution) -> Status:
        """The final status a journal entry stands for, as the last status sent."""
        return Status(cell=self.bus.cell, action_id=entry.action_id,
                      plan_version=entry.plan_version, agent=self.agent_id,
                      state=entry.result or "failed", reason=entry.reason,
                      learned=entry.learned, evidence=entry.evidence,
                      interrupted=entry.interrupted)

    def _work(self) -> None:
        if self._announce:  # what a dead predecessor left open: say so once somebody listens
            self.bus.wait_for_subscriber(self.bus.keys.status(self.agent_id), timeout=2.0)
            for status in self._announce:
                self._send(dataclasses.replace(status, stamp=time.time()))
        while True:
            cmd = self._queue.get()
            if cmd is None or self.stopping.is_set():
                if cmd is not None:
                    self._queue.put(cmd)  # stop() reports it
                return
            self._run(cmd)

    def _run(self, cmd: Command) -> None:
        problem = self._journaled(lambda j: j.start(cmd.action_id))
        if problem is not None:
            self._end(cmd, self._status(cmd, "failed", reason=f"not executed: {problem}"))
            return
        self._busy = cmd.action_id
        self._publish(cmd, "running")

        def report(note: str, progress: float | None = None) -> None:
            if progress is not None:
                progress = min(1.0, max(0.0, float(progress)))
            self._publish(cmd, "progress", reason=note, progress=progress)

        try:
            outcome = self.execute(cmd, report)
            if not isinstance(outcome, Outcome):
                raise TypeError(f"execute returned {type(outcome).__name__}, not Outcome")
            # Built here so that a malformed outcome (say, bad `learned`) also fails cleanly.
            # Failing while being stopped is the stop's doing, not the action's.
            final = self._status(cmd, "succeeded" if outcome.succeeded else "failed",
                                 reason=outcome.reason, learned=outcome.learned,
                                 evidence=outcome.evidence,
                                 interrupted=not outcome.succeeded and self.stopping.is_set())
            final.to_json()  # a value the bus cannot carry (NaN) fails here, not on the wire
        except Exception as err:
            log.exception("%s: %s %s raised", self.agent_id, cmd.action, cmd.action_id)
            final = self._status(cmd, "failed", reason=f"{type(err).__name__}: {err}")
        self._busy = None
        self._end(cmd, final)

    def _end(self, cmd: Command, final: Status) -> None:
        """Journal a final status, then publish it: a result anyone heard is on disk. A dead
        adapter does neither (as a killed process would not)."""
        if self._dead:
            return
        # A journal that fails now cannot be helped: the truth still goes out on the bus.
        self._journaled(lambda j: j.end(cmd.action_id, final.state, final.reason, final.learned,
                                        final.evidence, final.interrupted))
        with self._lock:
            if cmd.action_id in self._executions:
                self._executions[cmd.action_id]["finished"] = time.time()
        self._record(final)

    def _status(self, cmd: Command, state: str, **fields: Any) -> Status:
        return Status(
            cell=self.bus.cell, action_id=cmd.action_id, plan_version=cmd.plan_version,
            agent=self.agent_id, state=state, **fields,
        )

    def _publish(self, cmd: Command, state: str, **fields: Any) -> None:
        self._record(self._status(cmd, state, **fields))

    def _record(self, status: Status) -> None:
        with self._lock:
            if self._dead:
                return
            self._records[status.action_id] = status
        self._send(status)

    def _send(self, msg: Message) -> None:
        with self._lock:
            if self._dead or self._muted:
                return
        try:
            self.bus.publish(self._key_for(msg), msg)
        except Exception as err:  # a closed session must not kill the worker
            log.warning("%s: cannot publish %s: %s", self.agent_id, msg.type, err)

    def _key_for(self, msg: Message) -> str:
        if isinstance(msg, Heartbeat):
            return self.bus.keys.heartbeat(self.agent_id)
        return self.bus.keys.status(self.agent_id)

    def _heartbeat(self) -> None:
        while not self.stopping.is_set():
            if self._beating.is_set():
                self._seq += 1
                self._send(Heartbeat(cell=self.bus.cell, agent=self.agent_id, seq=self._seq,
                                     busy=self._busy, boot=self._boot))
            self.stopping.wait(self.heartbeat_period)


# --------------------------------------------------------------------------- processes


class AgentConfigError(ConfigError):
    """A bad agent process config: names the file, the field and the problem."""

    exit_code = 1  # what a bad agent file exited with before the shared ConfigError


@dataclass
class AgentConfig:
    """One agent process's YAML config: `cell`, `agent`, `bus` (a mapping or a path to a
    bus config file), `heartbeat_period`, and kind-specific keys kept in `options`."""

    cell: str
    agent: str
    bus: BusConfig
    heartbeat_period: float = 0.5
    options: dict[str, Any] = field(default_factory=dict)
    source: str = "<config>"
    # `--secure/--as/--insecure` of `shopfloor agent`: the kinds' `main`s load their config
    # themselves, so the command sets this for the process before calling them.
    security: ClassVar[Security] = Security()

    @classmethod
    def load(cls, path: str | Path, security: Security | None = None) -> AgentConfig:
        """Read and check an agent YAML; errors name the file and the field. The bus is
        secured as `security` (default: the process's) says, as the agent's own identity
        unless `--as` names another."""
        path = Path(path)
        sec = security or cls.security
        r = FieldReader(str(path), AgentConfigError)
        data = r.mapping(load_yaml(path, AgentConfigError), "(top level)")
        for key in ("cell", "agent"):
            if not isinstance(data.get(key), str):
                raise r.fail(key, "required, a string")
        bus_conf = data.get("bus", {})
        if isinstance(bus_conf, str):
            bus = BusConfig.load(path.parent / bus_conf, insecure=sec.insecure)
        else:
            bus = BusConfig.from_dict(bus_conf, f"{path}: bus", insecure=sec.insecure,
                                      base=path.parent)
        bus = sec.apply(bus, check_id("agent", data["agent"]), data["cell"])
        period = r.number(data.get("heartbeat_period", 0.5), "heartbeat_period", positive=True)
        options = {k: v for k, v in data.items()
                   if k not in ("cell", "agent", "bus", "heartbeat_period")}
        return cls(data["cell"], check_id("agent", data["agent"]), bus, period, options,
                   str(path))


def serve(config: AgentConfig, make: Callable[[Bus, AgentConfig], Adapter], kind: str) -> int:
    """Run one adapter until SIGTERM/SIGINT (exit 0) or until it dies (exit 1, as a
    crashed process would). Prints one "ready" line once commands are accepted."""
    notifier = Notifier.from_env()  # under a Type=notify unit: READY, WATCHDOG, STOPPING
    with Shutdown() as shutdown, ZenohBus.open(config.bus, config.cell) as bus:
        adapter = make(bus, config)
        adapter.start()
        print(f"shopfloor agent {kind} {config.agent}: ready on cell {config.cell} "
              f"({config.bus.describe()})", flush=True)
        notifier.ready(f"{kind} {config.agent} on cell {config.cell}")
        if not shutdown.wait(until=notifier.pinging(lambda: adapter.dead)):
            log.error("shopfloor agent %s %s: died", kind, config.agent)
            return 1
        notifier.stopping()
        adapter.stop()
        return 0
