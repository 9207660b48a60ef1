"""The text fallback HMI: the same dialogue as the speech node, typed at a terminal.

Used on demand (`--console`) and automatically when no audio input device exists. It shows
the current order and accepts `finish`, `repeat`, `problem <reason>`, `status` and `help`.
Input is polled, so a stopping proxy can cancel a pending order without a keypress. Once
its input is gone (end of file, no stdin at all as under systemd, a hung-up terminal)
nobody can answer any more: that order and every later one fail at once, saying so.

A finish counts only for the order on screen (runtime.bus.evidence): whatever was typed
before an order was shown (a second `finish` typed ahead) is discarded when it is shown,
and the worker is told. The order's time left is shown with it and reminded as it runs
down; when it runs out the console says so and what happens next.

The dialogue is the worker's alone: when the console runs inside the daemon (`shopfloor run
--human console`) it talks on the terminal of standard input (`WorkerTerminal`), and the
daemon sends its log elsewhere when that terminal is also its standard error.
"""

from __future__ import annotations

import os
import select
import sys
import threading
import time
from dataclasses import dataclass
from typing import TextIO

from agents.human import PROBLEM_REASON, FinishGate, FinishRefused
from agents.protocol import Outcome
from hmi.phrasing import Phrasebook, order_request
from runtime.bus.messages import Command

HELP = "commands: finish | repeat | problem <reason> | status | help"
CLOSED = "console input closed"
EARLY = "that was typed before this order was shown, so it is ignored; type finish again when done"
REMIND_AT = (0.5, 0.25)  # fractions of an order's time left at which it is reminded
REMIND_LAST_S = 10.0  # and this many seconds before it runs out


@dataclass
class WorkerTerminal:
    """The terminal the worker types at: read from standard input, written directly (not
    through standard output or error, which may go elsewhere)."""

    name: str  # its device, e.g. /dev/pts/3
    stdin: TextIO
    stdout: TextIO

    @classmethod
    def of_stdin(cls) -> WorkerTerminal | None:
        """Standard input's terminal, or None when standard input is not a terminal (a
        pipe, /dev/null, none at all)."""
        try:
            if not os.isatty(0):
                return None
            name = os.ttyname(0)
            return cls(name, sys.stdin, open(name, "w", buffering=1))
        except OSError:
            return None

    def shared_with(self, fd: int) -> bool:
        """True if descriptor `fd` (2: standard error) writes to this same terminal."""
        try:
            return os.isatty(fd) and os.ttyname(fd) == self.name
        except OSError:
            return False

    def close(self) -> None:
        self.stdout.close()


class ConsoleResponder:
    """Shows each order on a terminal and waits for the worker to type the answer."""

    def __init__(self, phrasebook: Phrasebook | None = None, stdin: TextIO | None = None,
                 stdout: TextIO | None = None, addressee: str = "Worker",
                 poll_s: float = 0.2) -> None:
        self.phrasebook = phrasebook or Phrasebook()
        self.stdin = stdin or sys.stdin  # None when the process has no stdin at all
        self.stdout = stdout or sys.stdout
        self.addressee = addressee
        self.poll_s = poll_s
        self.orders = 0
        self.closed: str | None = None  # why the input is gone, once it is
        self._cancel = threading.Event()
        self._buffer = b""
        self._eof = False  # end of input seen while dropping typed-ahead lines

    def order(self, cmd: Command, gate: FinishGate | None = None) -> Outcome:
        """Print the order, then read lines until finish or problem (or cancel, or the
        order's time running out)."""
        gate = gate or FinishGate(cmd)
        self.orders += 1
        text = self.phrasebook.order(order_request(cmd), self.addressee)
        started = time.monotonic()
        early = self._typed_ahead()
        delivery = gate.deliver("console")
        self._show(f"ORDER {self.orders} [{cmd.action_id}]: {text}")
        if self.closed is not None:
            return self._gone()
        self._show(f"answer within {gate.left():.0f} s; {HELP}")
        if early:
            self._show(f"({' / '.join(early)}: {EARLY})")
        total = gate.left()
        reminders = sorted((r for r in {total * f for f in REMIND_AT} | {REMIND_LAST_S}
                            if r < total), reverse=True)
        while not self._cancel.is_set():
            left = gate.left()
            if left <= 0:
                self._show(f"ORDER {self.orders} [{cmd.action_id}] timed out: no answer within "
                           f"{gate.timeout:.0f} s. The cell plans on without it; do not finish "
                           "it now, wait for the next order.")
                return gate.timed_out()
            if reminders and left <= reminders[0]:
                self._show(f"ORDER {self.orders}: {left:.0f} s left to answer")
                reminders = [r for r in reminders if r < left]
            line = self._readline()
            if line is None:
                continue
            if line == "":  # end of input: nobody can answer any more
                self.closed = self.closed or "end of input"
                return self._gone()
            word, _, rest = line.strip().partition(" ")
            word = word.lower()
            if word == "finish":
                try:
                    outcome = gate.finish(delivery.nonce, gate.agent)
                except FinishRefused as err:
                    self._show(f"not taken: {err}")
                    continue
                self._show("Got it, finished.")
                return outcome
            if word in ("problem", "cannot"):
                reason = rest.strip()
                self._show("Got it, problem reported.")
                return Outcome(False, f"{PROBLEM_REASON}: {reason}" if reason else PROBLEM_REASON)
            if word == "repeat":
                self._show(f"ORDER {self.orders} [{cmd.action_id}]: {text}")
            elif word == "status":
                waited = time.monotonic() - started
                self._show(f"current order {self.orders} ({cmd.action} by {cmd.agent}, "
                           f"role {cmd.role}), waiting {waited:.0f} s, {gate.left():.0f} s "
                           f"left: {text}")
            elif word:
                self._show(HELP if word == "help" else f"unknown command {word!r}; {HELP}")
        return Outcome(False, "order cancelled")

    def cancel(self) -> None:
        """End a pending order at once (the proxy is stopping)."""
        self._cancel.set()

    def _gone(self) -> Outcome:
        self._show(f"cannot take the order: {CLOSED} ({self.closed})")
        return Outcome(False, f"{CLOSED} ({self.closed})")

    def _readline(self) -> str | None:
        """One line, "" at end of input (or input that is gone), or None if nothing arrived
        within `poll_s`."""
        if self.stdin is None:
            self.closed = "no standard input"
            return ""
        try:
            return self._read_fd()
        except (OSError, ValueError) as err:  # a closed stream, a hung-up terminal (EIO)
            self.closed = f"{type(err).__name__}: {err}"
            return ""

    def _typed_ahead(self) -> list[str]:
        """Drop what was typed before the order is shown: lines already read and those still
        waiting in the terminal. Returns them, to tell the worker. Input that is not a real
        descriptor (a test's text stream) is a script, read as it comes."""
        try:
            fd = self.stdin.fileno() if self.stdin is not None else -1
        except (OSError, ValueError):
            return []
        try:
            while fd >= 0 and select.select([fd], [], [], 0)[0]:
                data = os.read(fd, 4096)
                if not data:  # end of input: the next read says so
                    self._eof = True
                    break
                self._buffer += data
        except (OSError, ValueError):
            return []  # the next read reports the closed input
        typed, self._buffer = self._buffer.decode(errors="replace"), b""
        return [line.strip() for line in typed.splitlines() if line.strip()]

    def _read_fd(self) -> str | None:
        """Reads the descriptor itself: a buffered text stream can hold typed lines that
        `select` no longer sees, which would leave the worker's answer unread."""
        try:
            fd = self.stdin.fileno()
        except OSError:  # not a real file (e.g. StringIO): plain blocking read
            return self.stdin.readline()
        while b"\n" not in self._buffer:
            if self._eof:
                self._eof = False
                return ""
            ready, _, _ = select.select([fd], [], [], self.poll_s)
            if not ready:
                return None
            data = os.read(fd, 4096)
            if not data:  # end of input; a last unterminated line still counts
                line, self._buffer = self._buffer, b""
                return line.decode(errors="replace") + "\n" if line else ""
            self._buffer += data
        line, _, self._buffer = self._buffer.partition(b"\n")
        return line.decode(errors="replace") + "\n"

    def _show(self, text: str) -> None:
        print(text, file=self.stdout, flush=True)
