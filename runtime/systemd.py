"""sd_notify: telling systemd that a service is ready, alive, or stopping (stdlib only).

A unit with `Type=notify` waits for `READY=1` before it counts the service as started;
with `WatchdogSec=` it expects `WATCHDOG=1` at least that often and restarts the service
when the pings stop, which is how a hung daemon (alive, but its loop stuck) is found. The
protocol is one datagram per message on the unix socket named by `$NOTIFY_SOCKET`
(`@name` for the abstract namespace), `$WATCHDOG_USEC` giving the watchdog's period.
Outside systemd nothing is set and every call does nothing.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Callable

log = logging.getLogger(__name__)


class Notifier:
    """The service's line to systemd. Build it with `from_env()`."""

    def __init__(self, address: str | None, watchdog_s: float | None = None) -> None:
        self.address = address
        self.watchdog_s = watchdog_s  # systemd's period; pings go at half of it
        self._socket: socket.socket | None = None
        self._lock = threading.Lock()
        self._last_ping = float("-inf")
        if address:
            self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            self._socket.setblocking(False)  # a full socket must never stall the daemon
            self._target = "\0" + address[1:] if address.startswith("@") else address

    @classmethod
    def from_env(cls) -> Notifier:
        """The notifier systemd set up for this process, and the variables removed from the
        environment, so that child processes (planners, a shell) cannot speak for it."""
        address = os.environ.pop("NOTIFY_SOCKET", None)
        usec = os.environ.pop("WATCHDOG_USEC", None)
        pid = os.environ.pop("WATCHDOG_PID", None)
        watchdog_s = None
        if usec and usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid())):
            watchdog_s = int(usec) / 1e6
        return cls(address, watchdog_s)

    @property
    def active(self) -> bool:
        """True under a unit that listens (Type=notify)."""
        return self._socket is not None

    def send(self, *assignments: str) -> None:
        """One notification, e.g. `send("READY=1", "STATUS=planning")`. Failures are logged
        (at debug level) and otherwise ignored: systemd gone must not end the service."""
        if self._socket is None:
            return
        try:
            self._socket.sendto("\n".join(assignments).encode(), self._target)
        except OSError as err:
            log.debug("sd_notify %s: %s", self.address, err)

    def ready(self, status: str | None = None) -> None:
        """The service is up: systemd ends its start-up wait (and starts units after it)."""
        self.send("READY=1", *([f"STATUS={status}"] if status else []))

    def status(self, text: str) -> None:
        """A one-line status `systemctl status` shows."""
        self.send(f"STATUS={text}")

    def stopping(self, status: str | None = None) -> None:
        """The service is shutting down on purpose."""
        self.send("STOPPING=1", *([f"STATUS={status}"] if status else []))

    def watchdog(self) -> bool:
        """Ping the watchdog if half its period has passed since the last ping (call it as
        often as you like from the loop whose liveness it vouches for); True if it pinged."""
        if self._socket is None or self.watchdog_s is None:
            return False
        now = time.monotonic()
        with self._lock:
            if now - self._last_ping < self.watchdog_s / 2:
                return False
            self._last_ping = now
        self.send("WATCHDOG=1")
        return True

    def pinging(self, until: Callable[[], bool] = lambda: False) -> Callable[[], bool]:
        """`until`, pinging the watchdog each time it is asked: for the `until=` of a wait
        loop (`Shutdown.wait`) whose turning vouches that the process is alive."""

        def check() -> bool:
            self.watchdog()
            return until()

        return check

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close()
            self._socket = None
