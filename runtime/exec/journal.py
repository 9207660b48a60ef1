"""Append-only execution journal: one checksummed JSON record a line, fsync'd as it matters.

The daemon writes what it dispatched and heard so that after a crash it can rebuild where
execution stood (docs/journal.md describes the format). Every record carries a sequence
number (1, 2, 3, ... with no gaps) and a CRC-32 of its canonical JSON, so a record that was
altered, lost or damaged is found by name. A kill -9 can tear the last line; reading skips it
with a warning and the next append first cuts it off, so no later record is glued onto it.

A write or fsync that fails (a full disk: ENOSPC, EDQUOT; or any other OSError) never leaves
half a record behind: the file is cut back to its last complete record, the records not on
disk wait in memory in order, `fault` says why, and `retry()` writes them once there is room.
The dispatcher dispatches nothing while `fault` is set.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from runtime.errors import ShopfloorError

log = logging.getLogger(__name__)

# Record kinds. The daemon and dispatcher own their `data`; these names are the vocabulary.
START = "start"  # a run began: its run id, cell, cycles and goal
RESUME = "resume"  # a daemon took the run up again after a restart
END = "end"  # the run ended (goal reached, deadline, no plan); a run without one is unfinished
DISPATCH = "dispatch"  # a command was sent to an agent
STATUS = "status"  # an agent's status was received
KNOWLEDGE = "knowledge"  # an information-level update
PLAN = "plan"  # a new plan version was adopted
REPLAN = "replan"  # replanning was triggered (and why)
GOAL = "goal"  # the goal changed (an order arrived)
DONE = "done"  # an action ended (succeeded or failed) and its effects were applied
LATE = "late"  # a timed-out action's late success: its effects applied (or why not)
REJECTED = "rejected"  # a message refused, or a count of those not journaled
CONTROL = "control"  # an operator's control honoured: pause, resume, cancel, order removed, ...
PROOF = "proof"  # what a background search found about a plan version: proof, bound, better
BAN = "ban"  # a failed (agent, action, place) is avoided, and until when (the retry policy)
UNBAN = "unban"  # bans lifted: expired by the policy, or by an operator
# The factory coordinator's journal (runtime/factory/coordinator.py) shares the format.
FACTORY_ORDER = "factory_order"  # an order came to the factory
QUOTES = "quotes"  # the quotes the cells answered for it
OFFER = "offer"  # the order is being sent to a cell (written ahead of the control)
ASSIGN = "assign"  # the cell took it: its own order id
REFUSE = "refuse"  # no cell could make it, and why
MOVE = "move"  # a lost cell's order not yet started, moved to another cell
KINDS = (START, RESUME, END, DISPATCH, STATUS, KNOWLEDGE, PLAN, REPLAN, GOAL, DONE, LATE,
         REJECTED, CONTROL, PROOF, BAN, UNBAN, FACTORY_ORDER, QUOTES, OFFER, ASSIGN, REFUSE,
         MOVE)

_FIELDS = {"seq", "stamp", "kind", "data", "crc"}
# Unsynced records are made durable at the latest after this many (group commit's bound).
_MAX_UNSYNCED = 1000


class JournalError(ShopfloorError):
    """The journal cannot be trusted (a damaged or missing record, a state it does not prove)
    or cannot be opened."""

    exit_code = 5


@dataclass(frozen=True)
class Problem:
    """What is wrong with one line of a journal."""

    line: int
    seq: int | None
    what: str

    def describe(self, file: str | Path) -> str:
        seq = f" seq {self.seq}:" if self.seq is not None else ""
        return f"{file}:{self.line}:{seq} {self.what}"

    def to_json(self) -> dict[str, Any]:
        return {"line": self.line, "seq": self.seq, "what": self.what}


@dataclass
class Scan:
    """A journal read line by line: its sound records, every problem, and a torn tail."""

    records: list[dict[str, Any]] = field(default_factory=list)
    problems: list[Problem] = field(default_factory=list)
    torn_bytes: int = 0  # an unterminated last line (a write cut short), 0 when none
    good_end: int = 0  # bytes up to the end of the last complete line


def canonical(record: dict[str, Any]) -> bytes:
    """The bytes a record's checksum covers: its fields but `crc`, as sorted, compact JSON."""
    body = {k: record[k] for k in ("seq", "stamp", "kind", "data")}
    return json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def encode(record: dict[str, Any]) -> bytes:
    """One journal line: the canonical JSON with its CRC-32 added (to `record` too), and a
    newline."""
    body = canonical(record)
    record["crc"] = f"{zlib.crc32(body):08x}"
    return body[:-1] + b',"crc":"%s"}\n' % record["crc"].encode()


def scan(path: str | Path) -> Scan:
    """Read a journal and judge every line (a missing file is an empty journal)."""
    result = Scan()
    try:
        fh = open(path, "rb")
    except FileNotFoundError:
        return result
    except OSError as err:
        raise JournalError(f"{path}: cannot read: {err.strerror}") from err
    with fh:
        last_seq, last_line, lineno = 0, 0, 0
        for raw in fh:
            lineno += 1
            if not raw.endswith(b"\n"):
                result.torn_bytes = len(raw)  # only the last line can lack its newline
                break
            result.good_end += len(raw)
            record, what = _judge(raw)
            if record is None:
                result.problems.append(Problem(lineno, None, what))
                continue
            seq = record["seq"]
            expected = last_seq + (lineno - last_line)  # one record a line
            if seq != expected:
                missing = seq - expected
                result.problems.append(Problem(lineno, seq, (
                    f"gap: seq {seq} follows seq {last_seq} ({missing} record(s) missing)"
                    if missing > 0 else f"seq {seq} out of order (after seq {last_seq})")))
            last_seq, last_line = seq, lineno
            result.records.append(record)
    return result


def _judge(raw: bytes) -> tuple[dict[str, Any] | None, str]:
    """A complete line as a sound record, or None and what is wrong with it."""
    try:
        record = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError):
        return None, "corrupt record: not JSON"
    if not isinstance(record, dict) or not {"seq", "stamp", "kind", "data"} <= set(record):
        return None, "corrupt record: not a journal record"
    if "crc" not in record:
        return None, "record without a checksum (written by an older shopfloor): not trusted"
    if set(record) != _FIELDS:
        return None, f"corrupt record: unknown field(s) {sorted(set(record) - _FIELDS)}"
    if type(record["seq"]) is not int or not isinstance(record["data"], dict):
        return None, "corrupt record: seq or data of the wrong type"
    try:
        crc = zlib.crc32(canonical(record))
    except (TypeError, ValueError):
        return None, "corrupt record: not canonical JSON"
    if record["crc"] != f"{crc:08x}":
        return None, "checksum mismatch: the record was altered or damaged"
    if record["kind"] not in KINDS:
        return None, f"unknown record kind {record['kind']!r}"
    return record, ""


class Journal:
    """An append-only journal file. Thread-safe; one writer process at a time (the daemon's
    lock file sees to that)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self._fd: int | None = None
        self._seq: int | None = None  # last seq given out, found on the first append
        self._end = 0  # bytes of complete records on disk
        self._synced = 0  # bytes known durable
        self._unsynced: list[bytes] = []  # lines written since the last fsync
        self._backlog: list[bytes] = []  # lines not on disk yet, in order (while `fault`)
        self._fault: OSError | None = None
        self._closed = False

    @property
    def fault(self) -> OSError | None:
        """Why records are waiting in memory instead of on disk, or None."""
        return self._fault

    def append(self, kind: str, data: dict[str, Any], *, sync: bool = True) -> dict[str, Any]:
        """Write one record (fsync'd unless `sync=False`); returns the record. While `fault`
        is set the record waits in memory for `retry()`, keeping its place in the sequence.

        `sync=False` defers the fsync to the next synced append or `sync()` (group commit):
        for records that can be recovered otherwise, so a busy run is not bound by the disk.
        """
        if kind not in KINDS:
            raise JournalError(f"unknown journal record kind {kind!r} (one of {KINDS})")
        with self._lock:
            if self._closed:
                raise JournalError(f"{self.path}: the journal is closed")
            if self._seq is None:
                self._open()
            record = {"seq": self._seq + 1, "stamp": time.time(), "kind": kind, "data": data}
            try:
                line = encode(record)
            except (TypeError, ValueError) as err:
                raise JournalError(f"journal record {kind!r} is not JSON data: {err}") from err
            self._seq += 1
            if self._fault is not None:
                self._backlog.append(line)
                return record
            try:
                self._write(line)
            except OSError as err:
                self._backlog.append(line)
                self._fail(err)
                return record
            if sync or len(self._unsynced) >= _MAX_UNSYNCED:
                self._fsync()
            return record

    def sync(self) -> bool:
        """Make every record appended so far durable; False while they cannot be."""
        with self._lock:
            if self._fault is None and self._fd is not None and self._unsynced:
                self._fsync()
            return self._fault is None

    def retry(self) -> bool:
        """Write the records waiting since a failure; True once they are all durable."""
        with self._lock:
            if self._fault is None:
                return True
            if self._fd is None:
                return False
            self._fault = None
            try:
                while self._backlog:
                    self._write(self._backlog[0])
                    self._backlog.pop(0)
            except OSError as err:
                self._fail(err)
                return False
            self._fsync()
            return self._fault is None

    def close(self) -> None:
        """Write what waits (if the disk lets it), fsync and close; later appends fail."""
        if self._fault is not None and not self.retry():
            log.error("%s: %d record(s) could not be written: %s", self.path,
                      len(self._backlog), self._fault)
        with self._lock:
            self._closed = True
            if self._fd is not None:
                if self._unsynced:
                    self._fsync()
                os.close(self._fd)
                self._fd = None

    def records(self) -> Iterator[dict[str, Any]]:
        """Every record in order. A torn last line is skipped with a warning; anything else
        wrong (a damaged record, a gap in the sequence) is a `JournalError` naming the line."""
        result = scan(self.path)
        if result.problems:
            raise JournalError(result.problems[0].describe(self.path))
        if result.torn_bytes:
            log.warning("%s: skipping torn last record (%d bytes)", self.path, result.torn_bytes)
        yield from result.records

    # -- internals (called with the lock held) --------------------------------------------

    def _open(self) -> None:
        """Check the file, cut a torn tail so the next record starts on its own line, and
        continue its sequence."""
        result = scan(self.path)
        if result.problems:
            raise JournalError(result.problems[0].describe(self.path))
        try:
            self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            if result.torn_bytes:
                log.warning("%s: cutting torn last record (%d bytes)", self.path,
                            result.torn_bytes)
                os.ftruncate(self._fd, result.good_end)
                os.fsync(self._fd)
        except OSError as err:
            raise JournalError(f"{self.path}: cannot open for appending: {err.strerror}") from err
        self._seq = result.records[-1]["seq"] if result.records else 0
        self._end = self._synced = result.good_end

    def _write(self, line: bytes) -> None:
        """Write one whole line or, on failure, cut the file back to its last whole line."""
        view = memoryview(line)
        try:
            while view:
                view = view[os.write(self._fd, view):]
        except OSError:
            _cut(self._fd, self._end)
            raise
        self._end += len(line)
        self._unsynced.append(line)

    def _fsync(self) -> None:
        """Make the written lines durable. If fsync fails they may be lost, so they are cut
        off and wait again, ahead of the backlog."""
        try:
            os.fsync(self._fd)
        except OSError as err:
            _cut(self._fd, self._synced)
            self._backlog[:0] = self._unsynced
            self._end = self._synced
            self._unsynced = []
            self._fail(err)
            return
        self._synced = self._end
        self._unsynced = []

    def _fail(self, err: OSError) -> None:
        if self._fault is None:
            log.error("%s: cannot write: %s", self.path, err)
        self._fault = err


def _cut(fd: int, size: int) -> None:
    """Truncate to `size` (needs no free space); a failure here leaves a torn tail, which
    the next reader cuts."""
    try:
        os.ftruncate(fd, size)
    except OSError as err:
        log.error("cannot cut the journal back to %d bytes: %s", size, err)


def replay(path: str | Path) -> list[dict[str, Any]]:
    """All records of a journal, for rebuilding execution state after a restart."""
    return list(Journal(path).records())


def unfinished(records: list[dict[str, Any]]) -> bool:
    """True when the journal holds a run that began and did not end."""
    return any(r["kind"] == START for r in records) and records[-1]["kind"] != END
