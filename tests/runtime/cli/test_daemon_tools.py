"""The daemon as systemd and an operator see it: sd_notify on a real notify socket, log
lines with time and level (text and JSON), `status` per agent, `watch` ending with the run
or reporting a hung (SIGSTOP) or `kill -9`'d daemon, and the dashboard served by `run
--http`. Real Zenoh on loopback, real Fast Downward, the paper cell with its simulated team."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time
import urllib.request
from pathlib import Path

import pytest

from runtime.bus.config import BusConfig
from runtime.bus.session import ZenohBus
from tests.runtime.cli.support import LOG_LINE, Terminal
from tests.support.notify import NotifySocket
from tests.support.processes import REPO, SHOPFLOOR, endpoint, stop, wait_until

pytestmark = pytest.mark.slow
CELL = "domains/paper_cell"
DAEMON_GONE = 7  # the exit code of `watch` for a daemon that stopped answering
WATCHDOG_S = 1.5


def start_daemon(tmp_path: Path, port: int, notify: NotifySocket, *extra: str) -> subprocess.Popen:
    """`shopfloor run --keep-running` under a notify socket with a 1.5 s watchdog (pings
    every 0.75 s); its stdout and stderr in files."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "NOTIFY_SOCKET": notify.address,
           "WATCHDOG_USEC": str(int(WATCHDOG_S * 1e6))}
    with open(tmp_path / "run.out", "w") as out, open(tmp_path / "run.log", "w") as err:
        return subprocess.Popen(
            [*SHOPFLOOR, "run", CELL, "--sim-agents", "--keep-running", "--time-scale", "0.1",
             "--listen", endpoint(port), "--journal", str(tmp_path / "cell.journal"), *extra],
            cwd=REPO, env=env, stdout=out, stderr=err, stdin=subprocess.DEVNULL)


def spawn_tool(tmp_path: Path, name: str, *argv: str, **kw) -> subprocess.Popen:
    """A `shopfloor` tool whose stdout and stderr go to `<name>.out` and `<name>.err`."""
    with open(tmp_path / f"{name}.out", "w") as out, open(tmp_path / f"{name}.err", "w") as err:
        return subprocess.Popen([*SHOPFLOOR, *argv], cwd=REPO, stdout=kw.pop("stdout", out),
                                stderr=err, stdin=subprocess.DEVNULL, **kw)


def wait_for(notify: NotifySocket, message: str, timeout: float) -> list[str]:
    """The notifications up to and including the one with `message` among its lines (a
    test failure after `timeout`)."""
    got: list[str] = []
    end = time.monotonic() + timeout
    while not any(message in m.split("\n") for m in got):
        assert time.monotonic() < end, f"no {message} within {timeout} s: {got}"
        got += [m for _, m in notify.messages(0.1)]
    return got


def test_watch_reports_a_hung_then_a_killed_daemon_within_seconds(tmp_path, free_port):
    port = free_port()
    notify = NotifySocket(str(tmp_path / "notify"))
    daemon = start_daemon(tmp_path, port, notify)
    connect = ["--connect", endpoint(port)]
    watch = hung = None
    try:
        assert wait_for(notify, "READY=1", 60)[0] == "READY=1"  # before any ping
        pings = [t for t, m in notify.messages(2.5) if m == "WATCHDOG=1"]
        gaps = [b - a for a, b in zip(pings, pings[1:])]
        assert len(pings) >= 3 and max(gaps) < WATCHDOG_S, gaps  # systemd would never fire
        status = subprocess.run([*SHOPFLOOR, "status", CELL, *connect], cwd=REPO,
                                capture_output=True, text=True, timeout=30)
        assert status.returncode == 0, status.stderr
        rows = status.stdout.splitlines()
        header = next(i for i, line in enumerate(rows) if line.split()[:2] == ["agent", "state"])
        assert sorted(line.split()[0] for line in rows[header + 1:header + 4]) == [
            "robot1", "robot2", "worker"]
        assert "proven optimal" in status.stdout, status.stdout
        # Hung: the process stops (SIGSTOP), its bus session stays up for its lease (10 s).
        hung = spawn_tool(tmp_path, "hung", "watch", CELL, *connect, "--lines", "--stale", "2")
        wait_until(lambda: "[progress]" in (tmp_path / "hung.err").read_text(), 30,
                   "watch to follow the daemon")
        daemon.send_signal(signal.SIGSTOP)
        stopped = time.monotonic()
        try:
            assert hung.wait(15) == DAEMON_GONE
            silent = time.monotonic() - stopped
        finally:
            daemon.send_signal(signal.SIGCONT)
        wait_until(lambda: subprocess.run([*SHOPFLOOR, "status", CELL, *connect], cwd=REPO,
                                          capture_output=True, timeout=30).returncode == 0,
                   30, "the daemon to answer again")
        watch = spawn_tool(tmp_path, "watch", "watch", CELL, *connect, "--lines")
        wait_until(lambda: "[progress]" in (tmp_path / "watch.err").read_text(), 30,
                   "watch to follow the daemon")
        daemon.send_signal(signal.SIGKILL)
        killed = time.monotonic()
        assert watch.wait(15) == DAEMON_GONE
        took = time.monotonic() - killed
    finally:
        for proc in (hung, watch, daemon):
            if proc is not None:
                stop(proc)
        notify.close()
    unanswered = (tmp_path / "hung.err").read_text()
    print(f"watch ended {silent:.2f} s after the daemon hung: {unanswered.splitlines()[-1]}")
    assert silent < 6.0 and "stopped answering: no answer to its state query" in unanswered
    err = (tmp_path / "watch.err").read_text()
    print(f"watch ended {took:.2f} s after the kill: {err.splitlines()[-1]}")
    assert took < 5.0 and "the daemon stopped answering" in err and "Traceback" not in err
    progress = [line for line in err.splitlines() if line.startswith("[progress]")]
    assert len(progress) == len(set(progress)), "a progress line repeated"
    log = (tmp_path / "run.log").read_text().splitlines()
    assert log and all(LOG_LINE.match(line) for line in log), log[:5]
    assert any("[run] plan v1 (start)" in line for line in log)


def test_run_serves_the_dashboard_logs_json_and_tells_systemd_it_stops(tmp_path, free_port):
    port = free_port()
    notify = NotifySocket(str(tmp_path / "notify"))
    daemon = start_daemon(tmp_path, port, notify, "--http", "127.0.0.1:0", "--log-format",
                          "json", "--json")
    term = Terminal()
    panel = None
    try:
        wait_for(notify, "READY=1", 60)
        log = tmp_path / "run.log"
        wait_until(lambda: "dashboard on http" in log.read_text(), 10, "the dashboard's address")
        url = re.search(r"dashboard on (http://127\.0\.0\.1:\d+)/", log.read_text()).group(1)
        with urllib.request.urlopen(url + "/", timeout=10) as page:
            assert page.status == 200 and "text/html" in page.headers["Content-Type"]
        with urllib.request.urlopen(url + "/metrics", timeout=10) as metrics:
            assert re.search(r'^shopfloor_\w+\{[^}]*cell="paper_cell"',
                             metrics.read().decode(), re.M)
        panel = spawn_tool(tmp_path, "panel", "watch", CELL, "--connect", endpoint(port),
                           stdout=term.slave)
        term.release_slave()
        with ZenohBus.open(BusConfig(mode="peer", connect=[endpoint(port)]), "paper_cell") as bus:
            wait_until(lambda: (lambda s: s and s["total"] and s["done"] == s["total"])(
                bus.query_state(timeout=0.5)), 60, "the goal reached")
        time.sleep(1.5)  # the panel redraws at least once a second
        daemon.send_signal(signal.SIGTERM)
        got = wait_for(notify, "STOPPING=1", 20)
        assert daemon.wait(20) == 0
        assert panel.wait(15) == 0
    finally:
        for proc in (panel, daemon):
            if proc is not None:
                stop(proc)
        screen = term.screen()
        term.close()
        notify.close()
    assert any(m.startswith("STATUS=run ") for m in got), got
    report = json.loads((tmp_path / "run.out").read_text())
    assert report["goal_reached"] and report["reason"] == "stopped by signal"
    lines = [json.loads(line) for line in (tmp_path / "run.log").read_text().splitlines()]
    assert lines and all({"ts", "level", "logger", "msg"} <= set(d) for d in lines)
    run = [d for d in lines if d["logger"] == "run"]
    assert all(d["cell"] == "paper_cell" and d["run_id"] == report["run_id"] for d in run)
    assert any(d.get("action_id", "").startswith(report["run_id"] + "-v1s") for d in run)
    assert screen.count("\x1b[J") >= 2 and "last events:" in screen  # redrawn in place
    assert re.search(r"robot1 +idle", screen) and "finished: stopped by signal" in screen
