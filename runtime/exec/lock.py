"""One daemon per journal: an exclusive, non-blocking flock on a lock file next to it.

The lock file names its holder (host, pid, start time) so that a second daemon can say who
runs the cell. The kernel drops the lock when the holder's process ends, however it ends,
so a stale file never blocks a restart.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from pathlib import Path
from typing import Any

from runtime.errors import ShopfloorError


def lock_path(journal: Path) -> Path:
    """Where the lock for a journal lives: `<journal>.lock`."""
    return journal.with_name(journal.name + ".lock")


def holder() -> dict[str, Any]:
    """Who this process is, as the lock file and the daemon's state tell others."""
    return {"host": socket.gethostname(), "pid": os.getpid(),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


def describe(who: dict[str, Any]) -> str:
    """A holder in one phrase: `host H, pid P, started T`."""
    return (f"host {who.get('host', '?')}, pid {who.get('pid', '?')}, "
            f"started {who.get('started', '?')}")


class DaemonLock:
    """The held lock; `release()` (or the end of the process) frees it."""

    def __init__(self, path: Path, fd: int, who: dict[str, Any]) -> None:
        self.path, self.who = path, who
        self._fd: int | None = fd

    @classmethod
    def acquire(cls, path: Path, who: dict[str, Any]) -> DaemonLock:
        """Take the lock or raise, naming the daemon that holds it. Touches nothing else."""
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            raise ShopfloorError(f"{path}: cannot open the daemon lock: {err.strerror}") from err
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            other = _read(fd)
            os.close(fd)
            raise ShopfloorError(f"another daemon runs this journal ({describe(other)}); "
                                 f"lock {path} is held") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(who) + "\n").encode(), 0)
        return cls(path, fd, who)

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None


def _read(fd: int) -> dict[str, Any]:
    try:
        data = json.loads(os.pread(fd, 4096, 0) or b"{}")
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}
