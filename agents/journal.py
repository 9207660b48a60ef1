"""An agent's own execution journal: what it received, started and finished, per action id.

Every adapter given a journal path writes one (append-only JSON lines) so that after its
own restart it answers truthfully: a finished action with its recorded result, an action
that was running when the process died as failed (it did not complete), and no action id
is ever run twice. It is also the ground truth of what was physically done: the chaos tests
count executions from these files (`read_executions`), never from the daemon's journal.

One record a line, each with `event`, `action_id` and `stamp` (`time.time()`):

    accept  the command arrived: plan_version, agent, action, args, agents, role
            (flushed to the OS, not fsync'd: losing it only makes the answer "unknown")
    start   execution begins; fsync'd before the agent acts
    end     how it ended: result (succeeded | failed), reason, learned; fsync'd before the
            final status is published

An `end` without a `start` is an action that never ran. Loading closes every action left
open by a dead process with an `end` saying so (`INTERRUPTED`, `NOT_STARTED`).
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO, Any

from runtime.bus.messages import Command
from runtime.errors import ShopfloorError

log = logging.getLogger(__name__)

DEFAULT_DIR = Path(".shopfloor/agents")
EVENTS = ("accept", "start", "end")
RESULTS = ("succeeded", "failed")
INTERRUPTED = "interrupted: {agent} restarted while running it; it did not complete"
NOT_STARTED = "not started: {agent} restarted before it began; it was not executed"


class AgentJournalError(ShopfloorError):
    """The agent journal cannot be opened, read or written, or it is damaged."""


@dataclass
class Execution:
    """One action id as the journal knows it. `started` and `finished` are stamps (None:
    not yet or never); `result` is None while the action is open."""

    action_id: str
    agent: str
    action: str
    args: list[str]
    agents: list[str]
    role: str
    plan_version: int | None
    accepted: float
    started: float | None = None
    finished: float | None = None
    result: str | None = None
    reason: str | None = None
    learned: list[dict[str, Any]] = field(default_factory=list)
    evidence: dict[str, Any] | None = None  # a worker's finish (runtime.bus.evidence)
    interrupted: bool = False  # stopped or restarted before it completed: not its failure


def journal_file(directory: str | Path, cell: str, agent: str) -> Path:
    """Where an agent of a cell keeps its journal inside `directory`."""
    return Path(directory) / f"{cell}.{agent}.journal"


def configured_journal(value: Any, cell: str, agent: str, source: str) -> Path:
    """The journal path an agent config asks for with `journal:` (relative to the config
    file), or the default `.shopfloor/agents/<cell>.<agent>.journal` when left out."""
    if value is None:
        return journal_file(DEFAULT_DIR, cell, agent)
    if not isinstance(value, str) or not value:
        raise AgentJournalError(f"{source}: journal: must be a file path")
    return Path(source).parent / value


def read_executions(path: str | Path) -> list[dict[str, Any]]:
    """Every action the journal shows started, in start order: action_id, agent, action,
    args, agents, role, plan_version, started, finished, result, reason, learned (result
    None while it runs). Read-only: safe while the agent writes; a torn last line is
    skipped."""
    try:
        raw = Path(path).read_bytes()
    except FileNotFoundError:
        return []
    except OSError as err:
        raise AgentJournalError(f"{path}: cannot read: {err.strerror}") from err
    entries, _ = _parse(raw, str(path))
    started = sorted((e for e in entries.values() if e.started is not None),
                     key=lambda e: e.started)
    return [{k: v for k, v in asdict(e).items() if k != "accepted"} for e in started]


class ExecutionJournal:
    """The open journal of one adapter: loaded, repaired and locked on construction.

    `entries` is every action id seen, in arrival order; `closed_out` the ones this load
    had to end because the previous process died with them open. An exclusive lock keeps a
    second process for the same agent from writing the same file.
    """

    def __init__(self, path: str | Path, agent: str) -> None:
        self.path = Path(path)
        self.agent = agent
        self._lock = threading.Lock()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh: IO[bytes] | None = open(self.path, "a+b")
        except OSError as err:
            raise AgentJournalError(f"agent journal {self.path}: cannot open: {err.strerror} "
                                    "(set `journal:` in the agent config)") from err
        try:
            fcntl.flock(self._fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._fh.close()
            raise AgentJournalError(f"agent journal {self.path} is in use by another process "
                                    f"(is {agent} already running?)") from None
        try:
            self.entries, self.closed_out = self._load()
        except BaseException:
            self.close()
            raise

    def _load(self) -> tuple[dict[str, Execution], list[Execution]]:
        assert self._fh is not None
        self._fh.seek(0)
        raw = self._fh.read()
        entries, good = _parse(raw, str(self.path))
        if good < len(raw):  # a torn last line (killed mid-write): cut it off
            log.warning("%s: cutting a torn last record (%d bytes)", self.path, len(raw) - good)
            os.ftruncate(self._fh.fileno(), good)
        closed: list[Execution] = []
        for entry in entries.values():
            if entry.result is None:
                reason = (INTERRUPTED if entry.started is not None else NOT_STARTED).format(
                    agent=self.agent)
                self._end(entry, "failed", reason, [], interrupted=True)
                closed.append(entry)
        return entries, closed

    def accept(self, cmd: Command) -> None:
        """Record a new command (before "accepted" is published)."""
        if cmd.action_id is None:
            raise AgentJournalError("a command without an action id cannot be journaled")
        entry = Execution(cmd.action_id, cmd.agent, cmd.action, list(cmd.args),
                          list(cmd.agents), str(cmd.role), cmd.plan_version, time.time())
        record = {"event": "accept", **{k: v for k, v in asdict(entry).items()
                                         if k in _ACCEPT_FIELDS}, "stamp": entry.accepted}
        with self._lock:
            if entry.action_id in self.entries:
                raise AgentJournalError(f"{self.path}: action {entry.action_id} already recorded")
            self._write(record, sync=False)
            self.entries[entry.action_id] = entry

    def start(self, action_id: str) -> None:
        """Record that execution begins; durable before this returns."""
        with self._lock:
            entry = self.entries[action_id]
            entry.started = time.time()
            self._write({"event": "start", "action_id": action_id, "stamp": entry.started},
                        sync=True)

    def end(self, action_id: str, result: str, reason: str | None,
            learned: list[dict[str, Any]], evidence: dict[str, Any] | None = None,
            interrupted: bool = False) -> None:
        """Record how an action ended (a worker's finish with its evidence, so a restarted
        agent re-sends a finish the daemon can check); durable before this returns."""
        with self._lock:
            self._end(self.entries[action_id], result, reason, learned, evidence, interrupted)

    def _end(self, entry: Execution, result: str, reason: str | None,
             learned: list[dict[str, Any]], evidence: dict[str, Any] | None = None,
             interrupted: bool = False) -> None:
        entry.finished, entry.result, entry.reason, entry.learned, entry.evidence = (
            time.time(), result, reason, list(learned), evidence)
        entry.interrupted = interrupted
        self._write({"event": "end", "action_id": entry.action_id, "result": result,
                     "reason": reason, "learned": entry.learned, "stamp": entry.finished,
                     **({"evidence": evidence} if evidence else {}),
                     **({"interrupted": True} if interrupted else {})}, sync=True)

    def _write(self, record: dict[str, Any], sync: bool) -> None:
        if self._fh is None:
            raise AgentJournalError(f"{self.path}: journal is closed")
        try:
            line = json.dumps(record, separators=(",", ":"), allow_nan=False) + "\n"
        except (TypeError, ValueError) as err:
            raise AgentJournalError(f"{self.path}: record is not JSON data: {err}") from err
        try:
            self._fh.write(line.encode())
            self._fh.flush()
            if sync:
                os.fsync(self._fh.fileno())
        except OSError as err:
            raise AgentJournalError(f"{self.path}: cannot append: {err.strerror}") from err

    def close(self) -> None:
        """Release the file (and its lock); later writes raise AgentJournalError."""
        with self._lock:
            if self._fh is not None:
                self._fh.close()
                self._fh = None


_ACCEPT_FIELDS = ("action_id", "agent", "action", "args", "agents", "role", "plan_version")


def _parse(raw: bytes, where: str) -> tuple[dict[str, Execution], int]:
    """The entries in a journal's bytes and the length of its complete lines. A line
    without its newline at the end is a torn write and ignored; any other damage (bad JSON,
    a record out of order) is an error naming the line."""
    entries: dict[str, Execution] = {}
    good, lineno = 0, 0
    for line in raw.split(b"\n")[:-1]:  # the part after the last newline is torn or empty
        lineno += 1
        try:
            rec = json.loads(line)
            _apply(entries, rec)
        except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError,
                ValueError) as err:
            raise AgentJournalError(f"{where}:{lineno}: damaged agent journal record: "
                                    f"{err}") from None
        good += len(line) + 1
    return entries, good


def _apply(entries: dict[str, Execution], rec: Any) -> None:
    if not isinstance(rec, dict) or rec.get("event") not in EVENTS:
        raise ValueError("not a journal record")
    action_id, stamp, event = rec["action_id"], float(rec["stamp"]), rec["event"]
    if not isinstance(action_id, str):
        raise ValueError("action_id is not a string")
    entry = entries.get(action_id)
    if event == "accept":
        if entry is not None:
            raise ValueError(f"{action_id} accepted twice")
        entries[action_id] = Execution(**{k: rec[k] for k in _ACCEPT_FIELDS}, accepted=stamp)
        return
    if entry is None or entry.result is not None:
        raise ValueError(f"{event} for {action_id}, which is not open")
    if event == "start":
        if entry.started is not None:
            raise ValueError(f"{action_id} started twice")
        entry.started = stamp
        return
    if rec["result"] not in RESULTS or not isinstance(rec["learned"], list):
        raise ValueError(f"end of {action_id} has no valid result")
    entry.finished, entry.result, entry.reason, entry.learned = (
        stamp, rec["result"], rec["reason"], rec["learned"])
    entry.evidence = rec.get("evidence")
    entry.interrupted = rec.get("interrupted") is True
