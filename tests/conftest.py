"""Shared fixtures: free loopback ports, loopback bus configs, connected buses, a router.

Everything here stays on 127.0.0.1 with scouting off (BusConfig enforces both), and every
wait is bounded.
"""

from __future__ import annotations

import json
import os
import selectors
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import pytest

from runtime.bus import Bus, BusConfig, Heartbeat, Message, Status, free_port

REPO = Path(__file__).resolve().parent.parent
# The CLI in a child process, independent of where the console script was installed.
SHOPFLOOR = [sys.executable, "-c", "import sys; from runtime.cli import main; sys.exit(main())"]
CELL = "testcell"

_handed_out: set[int] = set()


def _free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now and that no other test got."""
    for _ in range(100):
        port = free_port()
        if port not in _handed_out:
            _handed_out.add(port)
            return port
    raise RuntimeError("no free loopback port found")


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


@pytest.fixture(name="free_port")
def free_port_fixture() -> Callable[[], int]:
    """Call it for each port you need."""
    return _free_port


@pytest.fixture
def loopback_config() -> Callable[..., BusConfig]:
    """`loopback_config(mode, listen=[ports], connect=[ports])` -> a BusConfig on 127.0.0.1."""

    def make(mode: str = "peer", listen: Sequence[int] = (), connect: Sequence[int] = (),
             connect_timeout: float = 5.0) -> BusConfig:
        return BusConfig(mode=mode, listen=[endpoint(p) for p in listen],
                         connect=[endpoint(p) for p in connect], connect_timeout=connect_timeout)

    return make


@pytest.fixture
def bus_pair(free_port, loopback_config) -> Iterator[tuple[Bus, Bus]]:
    """Two peer buses of cell `testcell`, the first listening, the second connected to it."""
    port = free_port()
    first = Bus.open(loopback_config("peer", listen=[port]), CELL)
    second = Bus.open(loopback_config("peer", connect=[port]), CELL)
    try:
        wait_until(lambda: second.session.info.peers_zid(), 5.0, "peers connected")
        yield first, second
    finally:
        second.close()
        first.close()


@pytest.fixture
def router(free_port) -> Iterator[str]:
    """A `shopfloor router` process on a free loopback port; yields its endpoint."""
    ep = endpoint(free_port())
    proc = spawn([*SHOPFLOOR, "router", "--listen", ep, "--json"])
    try:
        info = json.loads(read_line(proc, 20.0))
        assert info["listen"] == [ep]
        yield ep
    finally:
        stop(proc)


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
