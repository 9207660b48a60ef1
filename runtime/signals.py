"""SIGINT/SIGTERM for processes that serve until told to stop (daemon, agents, router)."""

from __future__ import annotations

import signal
import time
from collections.abc import Callable
from typing import Any


class Shutdown:
    """SIGINT/SIGTERM as a flag, for processes that serve the bus until told to stop.

    The handler only sets an attribute: calling `Event.set()` from a signal handler can
    deadlock, because the handler runs in the main thread, possibly while that thread
    holds the same event's lock inside `Event.wait()`.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> Shutdown:
        for sig in self.SIGNALS:
            self._previous[sig] = signal.signal(sig, self._on_signal)
        return self

    def __exit__(self, *_exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def _on_signal(self, signum: int, _frame: object) -> None:
        self.signum = signum

    def wait(self, until: Callable[[], bool] = lambda: False, period: float = 0.1) -> bool:
        """Block until a signal arrives (True) or `until()` holds (False)."""
        while self.signum is None:
            if until():
                return False
            time.sleep(period)
        return True
