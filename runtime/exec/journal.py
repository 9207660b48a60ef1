"""Append-only execution journal: one JSON record a line, fsync'd after every write.

The daemon writes what it dispatched and heard so that after a crash it can rebuild where
execution stood. A kill -9 can tear the last line; reading skips it with a warning and the
next append first cuts it off, so no later record is glued onto the fragment.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO

from runtime.errors import ShopfloorError

log = logging.getLogger(__name__)

# Record kinds. The dispatcher owns their `data`; these names are the shared vocabulary.
START = "start"  # a run began: the cell, cycles and goal it started from
DISPATCH = "dispatch"  # a command was sent to an agent
STATUS = "status"  # an agent's status was received
KNOWLEDGE = "knowledge"  # an information-level update
PLAN = "plan"  # a new plan version was adopted
REPLAN = "replan"  # replanning was triggered (and why)
GOAL = "goal"  # the goal changed (an order arrived)
DONE = "done"  # an action ended (succeeded or failed) and its effects were applied
KINDS = (START, DISPATCH, STATUS, KNOWLEDGE, PLAN, REPLAN, GOAL, DONE)


class JournalError(ShopfloorError):
    """The journal cannot be read or written, or holds a corrupt record before its end."""


class Journal:
    """An append-only journal file. Thread-safe; one writer process at a time."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self._seq: int | None = None  # last seq, found lazily on first append
        self._fh: BinaryIO | None = None

    def append(self, kind: str, data: dict[str, Any], *, sync: bool = True) -> dict[str, Any]:
        """Write one record and fsync it; returns the record as written.

        `sync=False` defers the fsync to the next synced append or `sync()` (group commit):
        for records that can be recovered otherwise, so a busy run is not bound by the disk.
        """
        if kind not in KINDS:
            raise JournalError(f"unknown journal record kind {kind!r} (one of {KINDS})")
        with self._lock:
            if self._seq is None:
                self._seq = self._repair_and_last_seq()
            record = {"seq": self._seq + 1, "stamp": time.time(), "kind": kind, "data": data}
            try:
                line = json.dumps(record, separators=(",", ":"), allow_nan=False) + "\n"
            except (TypeError, ValueError) as err:
                raise JournalError(f"journal record {kind!r} is not JSON data: {err}") from err
            try:
                if self._fh is None:
                    self._fh = open(self.path, "ab")
                self._fh.write(line.encode())
                self._fh.flush()
                if sync:
                    os.fsync(self._fh.fileno())
            except OSError as err:
                raise JournalError(f"{self.path}: cannot append: {err.strerror}") from err
            self._seq += 1
            return record

    def sync(self) -> None:
        """Make every record appended so far durable."""
        with self._lock:
            if self._fh is not None:
                os.fsync(self._fh.fileno())

    def close(self) -> None:
        with self._lock:
            if self._fh is not None:
                os.fsync(self._fh.fileno())
                self._fh.close()
                self._fh = None

    def records(self) -> Iterator[dict[str, Any]]:
        """Every complete record in order. A torn last line is skipped with a warning; a
        corrupt line anywhere else means the file was edited or damaged, and is an error."""
        try:
            fh = open(self.path, "rb")
        except FileNotFoundError:
            return
        except OSError as err:
            raise JournalError(f"{self.path}: cannot read: {err.strerror}") from err
        with fh:
            lineno = 0
            for raw in fh:
                lineno += 1
                record = _parse(raw)
                if record is not None:
                    yield record
                    continue
                if raw.endswith(b"\n"):
                    raise JournalError(f"{self.path}:{lineno}: corrupt journal record")
                log.warning("%s:%d: skipping torn last record (%d bytes)", self.path, lineno,
                            len(raw))

    def _repair_and_last_seq(self) -> int:
        """Cut a torn tail so the next record starts on its own line; return the last seq."""
        try:
            fh = open(self.path, "r+b")
        except FileNotFoundError:
            return 0
        except OSError as err:
            raise JournalError(f"{self.path}: cannot open: {err.strerror}") from err
        with fh:
            good_end, last, lineno = 0, 0, 0
            for raw in fh:
                lineno += 1
                record = _parse(raw)
                if record is None:
                    if raw.endswith(b"\n"):
                        raise JournalError(f"{self.path}:{lineno}: corrupt journal record")
                    log.warning("%s: cutting torn last record (%d bytes)", self.path, len(raw))
                    fh.truncate(good_end)
                    os.fsync(fh.fileno())
                    break
                good_end += len(raw)
                last = record["seq"]
        return last


def _parse(raw: bytes) -> dict[str, Any] | None:
    """A complete record line, or None if the line is torn or not a record."""
    if not raw.endswith(b"\n"):
        return None
    try:
        record = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError):
        return None
    if not isinstance(record, dict) or set(record) != {"seq", "stamp", "kind", "data"}:
        return None
    return record


def replay(path: str | Path) -> list[dict[str, Any]]:
    """All complete records of a journal, for rebuilding execution state after a restart."""
    return list(Journal(path).records())
