"""sd_notify on a real unix datagram socket, as systemd listens: READY, WATCHDOG at half
the watchdog period while the loop ticks and none once it stops, STOPPING."""

from __future__ import annotations

import os
import subprocess
import time
import uuid

import pytest

from runtime.cli.run import Liveness
from runtime.systemd import Notifier
from tests.support.notify import NotifySocket
from tests.support.processes import REPO, SHOPFLOOR, endpoint, stop


@pytest.fixture
def notify_socket(tmp_path, monkeypatch):
    address = str(tmp_path / "notify")
    sock = NotifySocket(address)
    monkeypatch.setenv("NOTIFY_SOCKET", address)
    yield sock
    sock.close()


def test_the_environment_is_read_once_and_removed(notify_socket, monkeypatch):
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    notifier = Notifier.from_env()
    assert notifier.active and notifier.watchdog_s == 2.0
    assert "NOTIFY_SOCKET" not in os.environ and "WATCHDOG_USEC" not in os.environ
    notifier.ready("up")
    notifier.stopping()
    assert [m for _, m in notify_socket.messages(0.2)] == ["READY=1\nSTATUS=up", "STOPPING=1"]
    assert not Notifier.from_env().active  # a second look finds nothing: children neither


def test_a_watchdog_meant_for_another_process_is_not_pinged(notify_socket, monkeypatch):
    monkeypatch.setenv("WATCHDOG_USEC", "200000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getppid()))
    notifier = Notifier.from_env()
    assert notifier.active and notifier.watchdog_s is None and not notifier.watchdog()


def test_abstract_socket_addresses_work():
    address = f"@shopfloor-test-{uuid.uuid4().hex[:8]}"
    sock = NotifySocket(address)
    try:
        notifier = Notifier(address)
        notifier.ready()
        assert [m for _, m in sock.messages(0.2)] == ["READY=1"]
    finally:
        sock.close()


def test_watchdog_follows_the_ticks_and_stops_with_them(notify_socket, monkeypatch):
    """The dispatcher loop's `on_tick`: READY on the first tick, WATCHDOG at half the period
    while ticks come, nothing once they stop (a hung loop), STATUS now and then."""
    monkeypatch.setenv("WATCHDOG_USEC", "200000")  # pings every 0.1 s
    notifier = Notifier.from_env()
    tick = Liveness(notifier, lambda: "3/11 actions")
    end = time.monotonic() + 0.6
    while time.monotonic() < end:
        tick()
        time.sleep(0.01)
    ticking = [m for _, m in notify_socket.messages(0.1)]
    assert ticking[0] == "READY=1" and ticking[2] == "STATUS=3/11 actions"
    pings = ticking.count("WATCHDOG=1")
    assert 4 <= pings <= 8, ticking
    assert notify_socket.messages(0.5) == []  # the loop hung: no more pings
    tick()
    assert [m for _, m in notify_socket.messages(0.1)] == ["WATCHDOG=1"]  # ticking again


def test_without_systemd_nothing_is_sent(monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    notifier = Notifier.from_env()
    assert not notifier.active and not notifier.watchdog()
    notifier.ready()  # no socket, no error


def test_the_router_is_a_notify_service(tmp_path, free_port):
    """`shopfloor router` under Type=notify: READY once it listens, pings from its wait
    loop, STOPPING on SIGTERM."""
    sock = NotifySocket(str(tmp_path / "notify"))
    ep = endpoint(free_port())
    env = {**os.environ, "NOTIFY_SOCKET": sock.address, "WATCHDOG_USEC": "400000"}
    proc = subprocess.Popen([*SHOPFLOOR, "router", "--listen", ep], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        got = sock.until_pinged(proc)
        assert got[0] == f"READY=1\nSTATUS=listening on {ep}" and got.count("WATCHDOG=1") >= 3
        code, stopping = sock.terminate(proc)
        assert code == 0
        assert "STOPPING=1" in stopping
    finally:
        stop(proc)
        sock.close()
