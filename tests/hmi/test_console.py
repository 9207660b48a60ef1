"""The text console HMI: typed answers, and a real terminal session under tmux."""

from __future__ import annotations

import os
import shlex
import shutil
import subprocess
import threading
import time
import uuid

import pytest
import yaml

from agents.human import PROBLEM_REASON
from hmi.console import ConsoleResponder
from runtime.bus.config import BusConfig
from runtime.bus.messages import Command
from runtime.bus.session import ZenohBus
from tests.support.processes import CELL, REPO, SHOPFLOOR, Monitor, endpoint, wait_until


def command(action_id: str) -> Command:
    return Command(cell=CELL, action_id=action_id, plan_version=1, agent="human1",
                   action="move", args=["human1"],
                   details={"kind": "ring", "from": "storage_2", "to": "workspace"})


class Terminal:
    """The worker's side of a pipe pair: type lines, read what the console printed."""

    def __init__(self) -> None:
        r_in, self._w_in = os.pipe()
        self._r_out, w_out = os.pipe()
        self.stdin = os.fdopen(r_in, "r")
        self.stdout = os.fdopen(w_out, "w")
        self._typed = os.fdopen(self._w_in, "w")
        self._screen = os.fdopen(self._r_out, "r")

    def type(self, line: str) -> None:
        self._typed.write(line + "\n")
        self._typed.flush()

    def hang_up(self) -> None:
        self._typed.close()

    def screen(self) -> str:
        self.stdout.close()
        return self._screen.read()


def run_order(console: ConsoleResponder, cmd: Command, lines: list[str], term: Terminal):
    result = {}
    worker = threading.Thread(target=lambda: result.setdefault("o", console.order(cmd)))
    worker.start()
    for line in lines:
        term.type(line)
    worker.join(10)
    assert not worker.is_alive(), "console did not answer"
    return result["o"]


def test_console_dialogue() -> None:
    term = Terminal()
    console = ConsoleResponder(stdin=term.stdin, stdout=term.stdout, poll_s=0.05)
    assert run_order(console, command("c1"), ["status", "dance", "repeat", "finish"],
                     term).succeeded
    failed = run_order(console, command("c2"), ["problem the ring is cracked"], term)
    assert (failed.succeeded, failed.reason) == (False, f"{PROBLEM_REASON}: the ring is cracked")
    bare = run_order(console, command("c3"), ["cannot"], term)
    assert bare.reason == PROBLEM_REASON
    term.hang_up()
    gone = console.order(command("c4"))
    assert (gone.succeeded, gone.reason) == (False, "console input closed")
    screen = term.screen()
    order = "Worker, please carry the ring from storage two to the workspace."
    assert screen.count(f"ORDER 1 [c1]: {order}") == 2  # shown, then repeated
    assert "current order 1 (move by human1, role lead)" in screen
    assert "unknown command 'dance'" in screen
    assert "Got it, finished." in screen and "ORDER 4 [c4]" in screen


def test_cancel_ends_a_pending_console_order() -> None:
    term = Terminal()
    console = ConsoleResponder(stdin=term.stdin, stdout=term.stdout, poll_s=0.05)
    threading.Timer(0.2, console.cancel).start()
    start = time.monotonic()
    assert console.order(command("c1")).reason == "order cancelled"
    assert time.monotonic() - start < 3


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux is not installed")
def test_console_in_a_real_terminal(tmp_path, free_port) -> None:
    port = free_port()
    config = tmp_path / "human1.yaml"
    config.write_text(yaml.safe_dump({
        "cell": CELL, "agent": "human1", "heartbeat_period": 0.2,
        "bus": {"mode": "peer", "listen": [endpoint(port)]},
    }))
    socket = f"shopfloor-test-{uuid.uuid4().hex[:8]}"
    tmux = ["tmux", "-L", socket]
    shell = f"cd {shlex.quote(str(REPO))} && " + shlex.join(
        [*SHOPFLOOR, "console", "--config", str(config)])
    subprocess.run([*tmux, "new-session", "-d", "-x", "200", "-y", "50", shell], check=True)

    def pane() -> str:
        return subprocess.run([*tmux, "capture-pane", "-p", "-J"], capture_output=True,
                              text=True).stdout

    try:
        wait_until(lambda: "ready on cell" in pane(), 30, "the hmi to come up")
        bus = ZenohBus.open(BusConfig(mode="peer", connect=[endpoint(port)]), CELL)
        try:
            monitor = Monitor(bus, "human1")
            monitor.send(command("t1"))
            wait_until(lambda: "ORDER 1 [t1]" in pane(), 10, "the order on screen")
            assert "carry the ring from storage two to the workspace" in pane()
            subprocess.run([*tmux, "send-keys", "status", "Enter"], check=True)
            wait_until(lambda: "current order 1" in pane(), 10, "the status line")
            assert monitor.states("t1")[-1] == "progress"  # still waiting for the worker
            subprocess.run([*tmux, "send-keys", "finish", "Enter"], check=True)
            assert monitor.wait_final("t1", 10).state == "succeeded"
            assert "Got it, finished." in pane()
        finally:
            bus.close()
    finally:
        subprocess.run([*tmux, "kill-server"], capture_output=True)
