"""The text console HMI: typed answers, and a real terminal session under tmux."""

from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import sys
import threading
import time
import uuid

import pytest
import yaml

from agents.human import PROBLEM_REASON, FinishGate
from hmi.console import ConsoleResponder, WorkerTerminal
from runtime.bus.config import BusConfig
from runtime.bus.messages import Command
from runtime.bus.session import ZenohBus
from tests.runtime.cli.support import LOG_LINE
from tests.runtime.cli.support import Terminal as PseudoTerminal
from tests.support.processes import CELL, REPO, SHOPFLOOR, Monitor, endpoint, stop, wait_until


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
    """Give the order; type the lines once it is shown (what came before is discarded)."""
    result, shown = {}, threading.Event()
    gate = FinishGate(cmd, lambda _delivery: shown.set())
    worker = threading.Thread(target=lambda: result.setdefault("o", console.order(cmd, gate)))
    worker.start()
    assert shown.wait(10), "the order was not shown"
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
    assert (gone.succeeded, gone.reason) == (False, "console input closed (end of input)")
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
        "journal": str(tmp_path / "human1.journal"),  # a fresh agent: no earlier run's t1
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
            # typed twice: the second must not confirm the next order when it appears
            subprocess.run([*tmux, "send-keys", "finish", "Enter", "finish", "Enter"],
                           check=True)
            assert monitor.wait_final("t1", 10).state == "succeeded"
            assert "Got it, finished." in pane()
            time.sleep(0.5)  # the second "finish" waits in the terminal
            monitor.send(command("t2"))
            wait_until(lambda: "ORDER 2 [t2]" in pane(), 10, "the next order on screen")
            wait_until(lambda: "typed before this order was shown" in pane(), 10,
                       "the worker told the early finish is ignored")
            time.sleep(1.0)
            assert not any(s.final for s in monitor.statuses if s.action_id == "t2")
            assert pane().count("Got it, finished.") == 1
            subprocess.run([*tmux, "send-keys", "finish", "Enter"], check=True)
            final = monitor.wait_final("t2", 10)
            assert final.state == "succeeded" and final.evidence["channel"] == "console"
            assert pane().count("Got it, finished.") == 2
        finally:
            bus.close()
    finally:
        subprocess.run([*tmux, "kill-server"], capture_output=True)


def test_a_console_without_input_fails_every_order_at_once(monkeypatch, tmp_path) -> None:
    """No stdin (fd 0 closed, as a service may run), a closed stream, end of input: each
    order fails at once, naming why, and so does every later one (no spinning)."""
    term = Terminal()
    term.hang_up()
    closed = open(tmp_path / "x", "w+")
    closed.close()
    monkeypatch.setattr("sys.stdin", None)
    consoles = {"no standard input": ConsoleResponder(stdout=term.stdout),
                "ValueError": ConsoleResponder(stdin=closed, stdout=term.stdout),
                "end of input": ConsoleResponder(stdin=term.stdin, stdout=term.stdout)}
    for why, console in consoles.items():
        for n in (1, 2):
            start = time.monotonic()
            outcome = console.order(command(f"c{n}"))
            assert time.monotonic() - start < 0.5
            assert not outcome.succeeded and outcome.reason.startswith("console input closed (")
            assert why in outcome.reason
    assert term.screen().count("cannot take the order: console input closed") == 6


def test_a_timed_out_order_is_said_and_a_late_finish_is_not_published() -> None:
    """The order's time runs out at the console before the daemon gives up on it: the
    worker is told, the action fails as timed out, and a finish typed then is taken for
    no order (none is shown), never as the action's success."""
    from agents.human import HumanProxy
    from tests.support.memory_bus import MemoryNetwork

    network = MemoryNetwork()
    term = Terminal()
    console = ConsoleResponder(stdin=term.stdin, stdout=term.stdout, poll_s=0.02)
    monitor = Monitor(network.bus(CELL), "human1")
    with HumanProxy(network.bus(CELL), "human1", console, 0.05):
        late = Command(cell=CELL, action_id="run7-v1s3", plan_version=1, agent="human1",
                       action="move", args=["human1"], timeout=0.3,
                       details={"kind": "ring", "from": "storage_2", "to": "workspace"})
        monitor.send(late)
        final = monitor.wait_final("run7-v1s3")
        term.type("finish")
        time.sleep(0.3)
    assert (final.state, final.reason) == ("failed", "the worker did not answer in time (0 s)")
    assert [s.state for s in monitor.statuses if s.final] == ["failed"]
    delivered = [s for s in monitor.statuses if s.evidence]
    assert [s.evidence["kind"] for s in delivered] == ["delivered"]
    screen = term.screen()
    assert "timed out: no answer within 0 s" in screen and "wait for the next order" in screen
    assert "answer within 0 s" in screen and screen.count("0 s left to answer") == 2  # 1/2, 1/4


def test_typed_ahead_finish_is_discarded_and_the_worker_told() -> None:
    """`finish` typed twice: the first settles the order shown; the second, typed before
    the next order was shown, is discarded when it is shown, and that order waits."""
    term = Terminal()
    console = ConsoleResponder(stdin=term.stdin, stdout=term.stdout, poll_s=0.05)
    assert run_order(console, command("c1"), ["finish", "finish"], term).succeeded
    time.sleep(0.2)  # the second line is in the pipe (or the console's buffer) by now
    result, shown = {}, threading.Event()
    worker = threading.Thread(target=lambda: result.setdefault(
        "o", console.order(command("c2"), FinishGate(command("c2"), lambda _d: shown.set()))))
    worker.start()
    assert shown.wait(10)
    time.sleep(0.5)
    assert "o" not in result  # the early finish did not answer the new order
    term.type("finish")
    worker.join(10)
    assert result["o"].succeeded
    screen = term.screen()
    assert "(finish: that was typed before this order was shown" in screen
    assert screen.count("Got it, finished.") == 2


@pytest.mark.slow
@pytest.mark.parametrize("how", ["devnull", "no-stdin"])
@pytest.mark.parametrize("hmi", ["console", "hmi"])
def test_a_console_process_without_input_fails_orders_at_once(tmp_path, free_port, how,
                                                              hmi) -> None:
    """`shopfloor console`, and `shopfloor hmi` falling back to the console when there is no
    audio device, with stdin at /dev/null or closed altogether (as under systemd)."""
    from hmi.audio import find_input_device

    if hmi == "hmi" and find_input_device() is not None:
        pytest.skip("an audio input device exists: hmi would not fall back to the console")
    port = free_port()
    config = tmp_path / "human1.yaml"
    config.write_text(yaml.safe_dump({
        "cell": CELL, "agent": "human1", "heartbeat_period": 0.2,
        "bus": {"mode": "peer", "listen": [endpoint(port)]},
        "journal": str(tmp_path / "human1.journal")}))
    proc = subprocess.Popen(
        [*SHOPFLOOR, hmi, "--config", str(config)], cwd=REPO, text=True,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        stdin=subprocess.DEVNULL if how == "devnull" else None,
        preexec_fn=(lambda: os.close(0)) if how == "no-stdin" else None)
    try:
        with ZenohBus.open(BusConfig(mode="peer", connect=[endpoint(port)]), CELL) as bus:
            monitor = Monitor(bus, "human1")
            wait_until(lambda: monitor.beats, 60, "the HMI's first heartbeat")
            for n in (1, 2):
                start = time.monotonic()
                monitor.send(command(f"n{n}"))
                final = monitor.wait_final(f"n{n}", 5)
                assert final.state == "failed" and final.reason.startswith("console input closed")
                assert time.monotonic() - start < 2.0
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    if hmi == "console":  # the dialogue alone on stdout, the process's log on stderr
        assert "ORDER 2 [n2]" in out and not any(LOG_LINE.match(line) for line in
                                                 out.splitlines()), out
        assert all(LOG_LINE.match(line) for line in err.splitlines()), err


@pytest.mark.slow
def test_run_with_the_console_keeps_the_log_off_the_workers_terminal(tmp_path, free_port):
    """`shopfloor run --human console` on a real pseudo-terminal that is stdin and stderr:
    the orders and answers are alone on it, the log goes to <journal>.log, and the worker
    finishes the run by typing."""
    term = PseudoTerminal()
    report = tmp_path / "report.json"
    with open(report, "w") as out:
        proc = subprocess.Popen(
            [*SHOPFLOOR, "run", "domains/paper_cell", "--sim-agents", "--human", "console",
             "--listen", endpoint(free_port()), "--journal", str(tmp_path / "cell.journal"),
             "--json"], cwd=REPO, stdin=term.slave, stdout=out, stderr=term.slave,
            start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    term.release_slave()
    answered = 0
    try:
        deadline = time.monotonic() + 60
        while proc.poll() is None and time.monotonic() < deadline:
            orders = term.screen().count("ORDER ")
            if orders > answered:  # a new order on screen: the worker answers it
                term.type("finish")
                answered = orders
            time.sleep(0.05)
        assert proc.wait(10) == 0, term.screen()[-2000:]
    finally:
        stop(proc)
        screen = term.screen()
        term.close()
    log = (tmp_path / "cell.log").read_text()
    assert f"the daemon logs to {tmp_path / 'cell.log'}" in screen
    assert answered > 0 and screen.count("Got it, finished.") == answered
    assert not [line for line in screen.splitlines() if LOG_LINE.match(line)], screen
    assert "[run] ->" not in screen and "[run] -> " in log
    assert all(LOG_LINE.match(line) for line in log.splitlines()), log[-2000:]
    rep = json.loads(report.read_text())
    assert rep["goal_reached"] and answered == sum("worker" in e["agents"]
                                                   for e in rep["executed"])


def test_run_refuses_the_console_without_a_terminal():
    done = subprocess.run([*SHOPFLOOR, "run", "domains/paper_cell", "--sim-agents", "--human",
                           "console"], cwd=REPO, stdin=subprocess.DEVNULL, capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 1 and "Traceback" not in done.stderr
    assert "--human console: standard input is not a terminal" in done.stderr
    assert "shopfloor console --config" in done.stderr


def test_the_workers_terminal_knows_whether_a_descriptor_writes_to_it():
    """What decides where `run --human console` logs: stderr on the worker's terminal
    itself (the log must go elsewhere), on another terminal or a pipe (it may stay)."""
    ours, other = PseudoTerminal(), PseudoTerminal()
    r, w = os.pipe()
    try:
        with open(os.ttyname(ours.slave), "w") as out:
            terminal = WorkerTerminal(os.ttyname(ours.slave), sys.stdin, out)
            assert terminal.shared_with(ours.slave)
            assert not terminal.shared_with(other.slave) and not terminal.shared_with(w)
    finally:
        ours.close()
        other.close()
        os.close(r)
        os.close(w)
