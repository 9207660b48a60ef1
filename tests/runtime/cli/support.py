"""What the CLI tests share: the log line's shape and a terminal."""

from __future__ import annotations

import fcntl
import os
import re
import select
import struct
import termios
import threading

# A text log line: UTC time with milliseconds, the level, the source in brackets.
LOG_LINE = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z (DEBUG|INFO|WARNING|ERROR|CRITICAL)"
                      r" +\[[\w.-]+\] ")


class Terminal:
    """A pseudo-terminal: `slave` for the child's stdin/stdout/stderr; what the child
    shows is read continuously (so it never blocks on a full terminal) into `screen()`."""

    def __init__(self, rows: int = 40, columns: int = 160) -> None:
        self.master, self.slave = os.openpty()
        fcntl.ioctl(self.slave, termios.TIOCSWINSZ, struct.pack("HHHH", rows, columns, 0, 0))
        self._shown = b""
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        while True:
            try:
                ready, _, _ = select.select([self.master], [], [], 0.05)
                data = os.read(self.master, 65536) if ready else b""
            except (OSError, ValueError):  # closed: by us, or the last child left
                return
            with self._lock:
                self._shown += data

    def type(self, line: str) -> None:
        os.write(self.master, line.encode() + b"\n")

    def screen(self) -> str:
        with self._lock:
            return self._shown.decode(errors="replace").replace("\r\n", "\n")

    def release_slave(self) -> None:
        """Once the child has it: the child alone holds the terminal open."""
        if self.slave is not None:
            os.close(self.slave)
            self.slave = None

    def close(self) -> None:
        self.release_slave()
        os.close(self.master)
        self._reader.join(1.0)
