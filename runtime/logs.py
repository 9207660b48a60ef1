"""One log format for every shopfloor process: a timestamp and a level on every line.

Processes log through the standard `logging` module; `setup()` (called once by the CLI)
sends every record to standard error in one of two formats:

- `text`: `2026-12-15T07:15:02.123Z INFO    [run] plan v1 (start): 11 steps` (UTC, ms);
  continuation lines (a traceback) repeat the prefix, so every line carries both.
- `json`: one object per line: `ts`, `level`, `logger`, `msg`, the process's context
  (`bind(cell=..., run_id=...)`) and a record's own structured fields (`extra=`).

Standard output stays free for what a command answers (a report, a ready line).

Under systemd, when standard error *is* the journal (`$JOURNAL_STREAM` names its device and
inode), text lines drop the timestamp, which the journal records itself, and start with the
syslog priority `<N>`, so `journalctl -p warning` filters by level. JSON lines stay as they
are: they carry their own `ts` and `level`.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, TextIO

from runtime.errors import ShopfloorError

FORMATS = ("text", "json")
LEVELS = ("debug", "info", "warning", "error")
FORMAT_ENV, LEVEL_ENV = "SHOPFLOOR_LOG_FORMAT", "SHOPFLOOR_LOG_LEVEL"
# syslog priorities (sd-daemon(3)): what journald files each level under.
SYSLOG = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3,
          logging.CRITICAL: 2}
# Attributes every LogRecord has; anything else on a record came from `extra=`.
_STANDARD = set(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {"message", "asctime"}
_context: dict[str, Any] = {}


def timestamp(seconds: float | None = None) -> str:
    """ISO 8601 in UTC with milliseconds, e.g. `2026-12-15T07:15:02.123Z`."""
    seconds = time.time() if seconds is None else seconds
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(seconds)) + \
        f".{int(seconds * 1000) % 1000:03d}Z"


def bind(**fields: Any) -> None:
    """Add fields to every JSON line of this process from now on (cell, run_id, agent);
    a None value removes one."""
    for key, value in fields.items():
        if value is None:
            _context.pop(key, None)
        else:
            _context[key] = value


def fields_of(record: logging.LogRecord) -> dict[str, Any]:
    """The structured fields a record was given with `extra=`."""
    return {k: v for k, v in vars(record).items() if k not in _STANDARD and not k.startswith("_")}


class TextFormatter(logging.Formatter):
    """`TS LEVEL [logger] message`, the prefix on every line of a multi-line record."""

    def format(self, record: logging.LogRecord) -> str:
        prefix = f"{timestamp(record.created)} {record.levelname:<7} [{record.name}] "
        return "\n".join(prefix + line for line in _full_text(self, record).splitlines() or [""])


class JournalFormatter(logging.Formatter):
    """`<N>[logger] message` on every line: journald takes the priority from `<N>` and
    stamps the time itself."""

    def format(self, record: logging.LogRecord) -> str:
        prefix = f"<{SYSLOG.get(record.levelno, 6)}>[{record.name}] "
        return "\n".join(prefix + line for line in _full_text(self, record).splitlines() or [""])


class JsonFormatter(logging.Formatter):
    """One JSON object per record, on one line; a traceback goes into `exc`."""

    def format(self, record: logging.LogRecord) -> str:
        doc: dict[str, Any] = {"ts": timestamp(record.created), "level": _level(record),
                               "logger": record.name, "msg": record.getMessage()}
        doc.update(_context)
        doc.update(fields_of(record))
        if record.exc_info:
            doc["exc"] = self.formatException(record.exc_info)
        return json.dumps(doc, default=str)


def _level(record: logging.LogRecord) -> str:
    return "error" if record.levelno >= logging.ERROR else record.levelname.lower()


def _full_text(formatter: logging.Formatter, record: logging.LogRecord) -> str:
    text = record.getMessage()
    if record.exc_info:
        text += "\n" + formatter.formatException(record.exc_info)
    if record.stack_info:
        text += "\n" + formatter.formatStack(record.stack_info)
    return text


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever `sys.stderr` is at the time (a test's capture, a redirect)."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property
    def stream(self) -> TextIO:  # type: ignore[override]
        return sys.stderr

    @stream.setter
    def stream(self, _value: TextIO) -> None:
        pass


def is_journal(stream: TextIO) -> bool:
    """True if `stream` is connected to the systemd journal ($JOURNAL_STREAM names it)."""
    dev, _, ino = os.environ.get("JOURNAL_STREAM", "").partition(":")
    try:
        st = os.fstat(stream.fileno())
        return (st.st_dev, st.st_ino) == (int(dev), int(ino))
    except (ValueError, OSError, AttributeError):
        return False


def choose(fmt: str | None, level: str | None) -> tuple[str, str]:
    """The format and level from the options, else $SHOPFLOOR_LOG_FORMAT/_LEVEL, else
    text and info; a bad value is a one-line error naming where it came from."""
    picked = []
    for value, env, allowed, default in ((fmt, FORMAT_ENV, FORMATS, "text"),
                                         (level, LEVEL_ENV, LEVELS, "info")):
        where = "the option"
        if value is None and os.environ.get(env):
            value, where = os.environ[env], f"${env}"
        value = (value or default).lower()
        if value not in allowed:
            raise ShopfloorError(f"{where}: log {'format' if env == FORMAT_ENV else 'level'} "
                                 f"{value!r} is not one of {', '.join(allowed)}")
        picked.append(value)
    return picked[0], picked[1]


def setup(fmt: str = "text", level: str = "info") -> None:
    """Send every record of this process to standard error, formatted as `fmt`, from
    `level` up. Called again, it replaces its own handler and keeps anyone else's (a test
    runner's capture)."""
    root = logging.getLogger()
    for handler in [h for h in root.handlers if isinstance(h, _StderrHandler)]:
        root.removeHandler(handler)
    handler = _StderrHandler()
    if fmt == "json":
        handler.setFormatter(JsonFormatter())
    elif is_journal(sys.stderr):
        handler.setFormatter(JournalFormatter())
    else:
        handler.setFormatter(TextFormatter())
    root.addHandler(handler)
    root.setLevel(getattr(logging, level.upper()))
    logging.captureWarnings(True)  # warnings.warn(...) become records like the rest


@contextmanager
def diverted(handler: logging.Handler) -> Iterator[None]:
    """This process's records go to `handler` instead of standard error until the block
    ends: for a full-screen view that lines written across it would tear."""
    root = logging.getLogger()
    mine = [h for h in root.handlers if isinstance(h, _StderrHandler)]
    for h in mine:
        root.removeHandler(h)
    root.addHandler(handler)
    try:
        yield
    finally:
        root.removeHandler(handler)
        for h in mine:
            root.addHandler(h)


def current_format() -> str:
    """`json`, `journal` or `text`: how this process's log lines look (after `setup`)."""
    for handler in logging.getLogger().handlers:
        if isinstance(handler, _StderrHandler):
            if isinstance(handler.formatter, JsonFormatter):
                return "json"
            return "journal" if isinstance(handler.formatter, JournalFormatter) else "text"
    return "text"
