"""The daemon as a process: one per cell, starts that fail leave the journal as it was, a
SIGTERM ends it at any point (planning included), a full disk holds it until there is room,
and `--resume auto` continues only an unfinished run. Real Zenoh on loopback, real Fast
Downward, a real (tmpfs) full disk."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import time
from collections import Counter
from pathlib import Path

import pytest

from runtime.bus.config import BusConfig
from runtime.bus.messages import Status
from runtime.bus.session import ZenohBus
from runtime.exec.journal import DISPATCH, DONE, END, RESUME, START, replay
from tests.support.processes import REPO, SHOPFLOOR, endpoint, spawn, stop, wait_until

pytestmark = pytest.mark.slow
CELL = "domains/paper_cell"


def start_daemon(tmp_path: Path, journal: Path, *args: str, name: str) -> subprocess.Popen:
    """`shopfloor run --json` as a child, its progress lines in `<name>.log`."""
    log = open(tmp_path / f"{name}.log", "w")
    return subprocess.Popen([*SHOPFLOOR, "run", CELL, "--json", "--journal", str(journal),
                             *args], cwd=REPO, env={**os.environ, "PYTHONUNBUFFERED": "1"},
                            stdout=subprocess.PIPE, stderr=log, text=True)


def log_of(tmp_path: Path, name: str) -> str:
    return (tmp_path / f"{name}.log").read_text()


def finished(proc: subprocess.Popen, timeout: float = 120.0) -> dict:
    out, _ = proc.communicate(timeout=timeout)
    return json.loads(out)


def journal_check(journal: Path) -> tuple[int, dict]:
    done = subprocess.run([*SHOPFLOOR, "journal", "check", str(journal), "--json"], cwd=REPO,
                          capture_output=True, text=True, timeout=60)
    return done.returncode, json.loads(done.stdout)


def client_config(tmp_path: Path, router: str) -> str:
    conf = tmp_path / "client.json"
    conf.write_text(json.dumps({"mode": "client", "connect": [router],
                                "scouting": {"multicast": {"enabled": False}}}))
    return str(conf)


def test_a_second_daemon_exits_1_naming_the_first_and_leaves_the_journal(tmp_path, free_port,
                                                                        router):
    bus = ["--bus", client_config(tmp_path, router)]
    journal = tmp_path / "cell.journal"
    first = start_daemon(tmp_path, journal, *bus, "--sim-agents", "--keep-running",
                         name="first")
    try:
        wait_until(lambda: journal.exists() and any(
            r["kind"] == DONE for r in replay(journal)), 60, "the first daemon at work")
        # Same journal: the lock says who holds it. Another journal, same cell on the same
        # router: the liveliness token does. Neither touches its journal.
        other = tmp_path / "other.journal"
        other.write_text("another run's record\n")
        before = journal.read_bytes()
        for name, path in (("same", journal), ("token", other)):
            began = time.monotonic()
            second = subprocess.run([*SHOPFLOOR, "run", CELL, "--journal", str(path), *bus],
                                    cwd=REPO, capture_output=True, text=True, timeout=60)
            assert second.returncode == 1, second.stderr
            assert f"host {socket.gethostname()}, pid {first.pid}, started " in second.stderr, \
                second.stderr
            assert "Traceback" not in second.stderr
            print(f"{name}: refused in {time.monotonic() - began:.2f} s: "
                  f"{second.stderr.strip()}")
        assert other.read_text() == "another run's record\n"
        assert journal.read_bytes()[:len(before)] == before
        assert sorted(p.name for p in tmp_path.glob("*.journal")) == ["cell.journal",
                                                                      "other.journal"]
    finally:
        stop(first)


def test_a_busy_port_fails_the_start_without_moving_the_journal(tmp_path, free_port):
    port = free_port()
    journal = tmp_path / "cell.journal"
    journal.write_text("the last run's record\n")
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", port))
        sock.listen()
        # a new run: the one that would move the earlier journal aside, had it started
        done = subprocess.run([*SHOPFLOOR, "run", CELL, "--journal", str(journal), "--listen",
                               endpoint(port)], cwd=REPO, capture_output=True, text=True,
                              timeout=60)
    assert done.returncode == 1 and "cannot open bus session" in done.stderr, done.stderr
    assert journal.read_text() == "the last run's record\n"
    assert [p.name for p in tmp_path.iterdir() if p.suffix == ".journal"] == ["cell.journal"]


def children(pid: int) -> set[int]:
    found: set[int] = set()
    for path in Path(f"/proc/{pid}/task").glob("*/children"):
        try:
            found |= {int(p) for p in path.read_text().split()}
        except OSError:
            continue
    return found


def running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0]
    except OSError:
        return False
    return state != "Z"


def searching(pids: set[int]) -> bool:
    """Whether one of `pids` is Fast Downward's search (after the translator, the long part)."""
    for pid in pids:
        try:
            if Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0].endswith(b"/downward"):
                return True
        except OSError:
            continue
    return False


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_sigterm_during_a_long_first_plan_ends_the_daemon_promptly(tmp_path, free_port, signum):
    journal = tmp_path / "cell.journal"
    # Monolithic A* on three cycles does not finish within its 120 s.
    proc = start_daemon(tmp_path, journal, "--listen", endpoint(free_port()), "--sim-agents",
                        "--cycles", "3", "--planner", "fd-mono", "--time-limit", "120",
                        name="run")
    planners: set[int] = set()  # every planner process seen, the translator's and the search's

    def seen() -> set[int]:
        planners.update(children(proc.pid))
        return planners

    def ended() -> bool:
        seen()  # the planners it may start meanwhile count too
        return proc.poll() is not None

    try:
        wait_until(lambda: journal.exists() and replay(journal), 60, "the run's start")
        wait_until(lambda: searching(seen()), 60, "the planner's search process")
        began = time.monotonic()
        proc.send_signal(signum)
        wait_until(ended, 30, "the daemon to end")
        report = finished(proc, timeout=30)
        took = time.monotonic() - began
    finally:
        stop(proc)
        for pid in planners:  # had the daemon left one behind, the test must not
            if running(pid):
                os.kill(pid, signal.SIGKILL)
    print(f"{signal.Signals(signum).name} during planning: exit {proc.returncode} after "
          f"{took:.2f} s, {len(planners)} planner processes seen")
    assert took < 5.0 and report["reason"] == "stopped by signal" and report["executed"] == []
    assert not any(running(pid) for pid in planners), "the planner was left running"
    code, verdict = journal_check(journal)
    assert code == 0 and verdict["sound"] and verdict["run"]["finished"] is False
    assert [r["kind"] for r in replay(journal)] == [START]


def test_a_full_disk_holds_the_daemon_until_there_is_room(tmp_path, free_port, disks):
    disk = disks.mount("1m")
    journal = disk / "cell.journal"
    proc = start_daemon(tmp_path, journal, "--listen", endpoint(free_port()), "--sim-agents",
                        "--time-scale", "0.3", "--cycles", "2", name="run")
    try:
        wait_until(lambda: journal.exists() and sum(
            r["kind"] == DONE for r in replay(journal)) >= 2, 60, "two actions done")
        filler = disks.fill(disk)
        wait_until(lambda: "HOLD: cannot write the journal" in log_of(tmp_path, "run"), 60,
                   "the daemon to hold")
        held_at = log_of(tmp_path, "run").index("HOLD: cannot write the journal")
        time.sleep(2.0)
        during = log_of(tmp_path, "run")[held_at:]
        filler.unlink()
        wait_until(lambda: "writable again" in log_of(tmp_path, "run"), 30, "the daemon to go on")
        report = finished(proc)
    finally:
        stop(proc)
    log = log_of(tmp_path, "run")
    hold_line = next(line for line in log.splitlines() if "HOLD" in line)
    print(hold_line)
    print(next(line for line in log.splitlines() if "writable again" in line))
    assert f"{journal}: ENOSPC (No space left on device)" in hold_line
    assert "[run] -> " not in during.partition("writable again")[0], "nothing dispatched"
    assert report["goal_reached"], log[-3000:]
    code, verdict = journal_check(journal)
    assert code == 0 and verdict["sound"], verdict
    records = replay(journal)
    done = Counter(r["data"]["action_id"] for r in records if r["kind"] == DONE)
    assert set(done.values()) == {1}
    assert len(done) == sum(r["kind"] == DISPATCH for r in records)


def test_resume_auto_continues_a_killed_run_then_starts_anew(tmp_path, free_port):
    port = free_port()
    agents = spawn([*SHOPFLOOR, "sim-agents", CELL, "--connect", endpoint(port),
                    "--journal-dir", str(tmp_path / "agents")])
    journal = tmp_path / "cell.journal"
    auto = ("--listen", endpoint(port), "--time-scale", "0.1", "--resume", "auto")
    try:
        first = start_daemon(tmp_path, journal, *auto, "--cycles", "2", name="first")
        wait_until(lambda: journal.exists() and sum(
            r["kind"] == DONE for r in replay(journal)) >= 5, 90, "5 actions done")
        first.send_signal(signal.SIGKILL)
        first.wait(10)
        first.stdout.close()
        run_id = replay(journal)[0]["data"]["run_id"]
        resumed = finished(start_daemon(tmp_path, journal, *auto, name="second"))
        assert resumed["goal_reached"] and resumed["run_id"] == run_id
        anew = finished(start_daemon(tmp_path, journal, *auto, name="third"))
    finally:
        stop(agents)
    assert anew["goal_reached"] and anew["run_id"] != run_id
    (kept,) = tmp_path.glob("cell.*.journal")
    kinds = [r["kind"] for r in replay(kept)]
    assert kinds.count(START) == kinds.count(RESUME) == 1 and kinds[-1] == END
    done = Counter(r["data"]["action_id"] for r in replay(kept) if r["kind"] == DONE)
    assert set(done.values()) == {1}, "an action was finished twice"
    assert [r["kind"] for r in replay(journal)].count(START) == 1


def test_refused_messages_show_in_status_and_watch(tmp_path, free_port):
    port = free_port()
    journal = tmp_path / "cell.journal"
    proc = start_daemon(tmp_path, journal, "--listen", endpoint(port), "--sim-agents",
                        "--keep-running", name="run")
    connect = ["--connect", endpoint(port)]
    try:
        with ZenohBus.open(BusConfig(mode="peer", connect=[endpoint(port)]), "paper_cell") as bus:
            wait_until(lambda: (bus.query_state(timeout=0.5) or {}).get("done", 0) >= 1, 60,
                       "an action done")
            progress = tmp_path / "watch.err"
            watch = subprocess.Popen([*SHOPFLOOR, "watch", CELL, *connect, "--seconds", "8"],
                                     cwd=REPO, stdout=subprocess.PIPE,
                                     stderr=open(progress, "w"), text=True)
            try:  # its first progress line comes once it listens for events
                wait_until(lambda: "[progress]" in progress.read_text(), 20, "watch to listen")
                done = next(r["data"] for r in replay(journal) if r["kind"] == DONE)
                owner = done["agents"][0]
                impostor = next(a for a in ("robot1", "robot2", "worker") if a != owner)
                bus.publish(bus.keys.status(impostor), Status(
                    cell="paper_cell", action_id=done["action_id"], agent=impostor,
                    plan_version=done["plan_version"], state="failed", reason="forged"))
                bus.session.put(bus.keys.knowledge("robot2"), b"\xff not json")
                wait_until(lambda: (bus.query_state(timeout=0.5) or {}).get(
                    "rejected", {}).get("count", 0) >= 2, 20, "the refusals counted")
                watched, _ = watch.communicate(timeout=30)
            finally:
                stop(watch)
        status = subprocess.run([*SHOPFLOOR, "status", CELL, *connect], cwd=REPO,
                                capture_output=True, text=True, timeout=60)
    finally:
        stop(proc)
    print(status.stdout)
    assert "refused 2 message(s), 1 of them security events" in status.stdout, status.stdout
    assert f"SECURITY status {impostor}: status for {done['action_id']} from {impostor}" \
        in status.stdout
    assert f"SECURITY refused status {impostor}: status for {done['action_id']}" in watched
    assert "refused message shopfloor/paper_cell/knowledge/robot2: not JSON" in watched
    assert "forged" not in status.stdout + watched
