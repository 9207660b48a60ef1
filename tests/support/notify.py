"""systemd's side of sd_notify, for tests of the services that speak it."""

from __future__ import annotations

import signal
import socket
import time


class NotifySocket:
    """systemd's side of sd_notify: a bound AF_UNIX datagram socket (`@name`: abstract)."""

    def __init__(self, address: str) -> None:
        self.address = address
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind("\0" + address[1:] if address.startswith("@") else address)
        self.sock.settimeout(0.05)

    def messages(self, seconds: float = 0.1) -> list[tuple[float, str]]:
        """What arrives within `seconds`, each with its arrival time (monotonic)."""
        got, end = [], time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                got.append((time.monotonic(), self.sock.recv(4096).decode()))
            except TimeoutError:
                continue
        return got

    def close(self) -> None:
        self.sock.close()

    def until_pinged(self, proc, pings: int = 3, timeout: float = 30.0) -> list[str]:
        """What a service `proc` sends until `pings` watchdog pings have come (or it ended,
        or `timeout` passed)."""
        got: list[str] = []
        deadline = time.monotonic() + timeout
        while got.count("WATCHDOG=1") < pings and time.monotonic() < deadline and \
                proc.poll() is None:
            got += [m for _, m in self.messages(0.1)]
        return got

    def terminate(self, proc, timeout: float = 15.0) -> tuple[int, list[str]]:
        """SIGTERM the service `proc`, as systemd stops it: its exit code, and what it sent
        while it stopped."""
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout)
        return code, [m for _, m in self.messages(0.2)]
