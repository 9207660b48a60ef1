"""Child processes and waits for tests: every wait is bounded, every child is reaped.

Everything here stays on 127.0.0.1 with scouting off (BusConfig enforces both).
"""

from __future__ import annotations

import os
import selectors
import signal
import subprocess
import threading
import time
from collections.abc import Callable

import pytest

from lab import REPO, SHOPFLOOR
from lab.loopback import claim_port as _free_port
from lab.loopback import endpoint
from runtime.bus.interface import Bus
from runtime.bus.messages import Heartbeat, Message, Status

# The lab's names the tests import from here with the helpers below.
__all__ = ["CELL", "REPO", "SHOPFLOOR", "Monitor", "_free_port", "endpoint", "read_line", "spawn",
           "stop", "wait_until"]

CELL = "testcell"


def wait_until(predicate: Callable[[], object], timeout: float, what: str) -> None:
    """Poll `predicate` until truthy, failing the test after `timeout` seconds."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout}s waiting for {what}")
        time.sleep(0.01)


def spawn(argv: list[str]) -> subprocess.Popen:
    """Start a child with line-buffered text output and the repo as working directory."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(argv, cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def read_line(proc: subprocess.Popen, timeout: float) -> str:
    """The child's next stdout line, or a test failure (with its stderr) after `timeout`."""
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdout, selectors.EVENT_READ)
        if not sel.select(timeout):
            stop(proc)
            pytest.fail(f"no output from {proc.args} within {timeout}s: {proc.stderr.read()}")
    line = proc.stdout.readline()
    if not line:
        proc.wait(5)
        pytest.fail(f"{proc.args} exited {proc.returncode}: {proc.stderr.read()}")
    return line


def stop(proc: subprocess.Popen, timeout: float = 10.0) -> int:
    """SIGTERM the child and reap it (SIGKILL if it does not stop in time)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout)
    for stream in (proc.stdout, proc.stderr):
        if stream:
            stream.close()
    return proc.returncode


class Monitor:
    """The daemon's side: sends commands and records what comes back, in arrival order."""

    def __init__(self, bus: Bus, agent: str = "robot1") -> None:
        self.bus, self.agent = bus, agent
        self.statuses: list[Status] = []
        self.beats: list[Heartbeat] = []
        self._lock = threading.Lock()
        bus.subscribe(bus.keys.status(agent), self._on)
        bus.subscribe(bus.keys.heartbeat(agent), self._on)

    def _on(self, msg: Message) -> None:
        with self._lock:
            (self.beats if isinstance(msg, Heartbeat) else self.statuses).append(msg)

    def send(self, msg: Message, wait: bool = True) -> None:
        if wait:
            assert self.bus.wait_for_subscriber(self.bus.keys.cmd(self.agent), 5.0)
        self.bus.publish(self.bus.keys.cmd(self.agent), msg)

    def states(self, action_id: str) -> list[str]:
        with self._lock:
            return [s.state for s in self.statuses if s.action_id == action_id]

    def wait_final(self, action_id: str, timeout: float = 5.0) -> Status:
        def final() -> Status | None:
            with self._lock:
                return next((s for s in self.statuses
                             if s.action_id == action_id and s.final), None)

        wait_until(final, timeout, f"final status of {action_id}")
        return final()

