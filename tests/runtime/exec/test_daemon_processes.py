"""The daemon end to end over a real Zenoh bus on loopback: plans run, faults are absorbed,
knowledge updates trigger replanning, and a killed daemon resumes from its journal."""

from __future__ import annotations

import json
import os
import signal
import subprocess
from collections import Counter
from pathlib import Path

import pytest

from runtime.bus.config import BusConfig
from runtime.bus.interface import Bus
from runtime.bus.messages import Event, Knowledge, Status
from runtime.bus.session import ZenohBus
from runtime.exec.journal import DONE, PLAN, STATUS, JournalError, replay
from tests.support.processes import REPO, SHOPFLOOR, endpoint, spawn, stop, wait_until

pytestmark = pytest.mark.slow
CELL = "domains/paper_cell"


def daemon(tmp_path: Path, port: int, *extra: str, name: str = "run") -> subprocess.Popen:
    """`shopfloor run` as a child; progress goes to a log file so no pipe can fill up."""
    log = open(tmp_path / f"{name}.log", "w")
    return subprocess.Popen(
        [*SHOPFLOOR, "run", CELL, "--json", "--journal", str(tmp_path / "cell.journal"),
         *(["--listen", endpoint(port)] if port else []), *extra],
        cwd=REPO, env={**os.environ, "PYTHONUNBUFFERED": "1"}, stdout=subprocess.PIPE,
        stderr=log, text=True)


def report(proc: subprocess.Popen, tmp_path: Path, timeout: float = 120.0, name: str = "run"):
    out, _ = proc.communicate(timeout=timeout)
    log = (tmp_path / f"{name}.log").read_text()
    assert out.strip(), f"no report; log:\n{log[-3000:]}"
    return json.loads(out), log


def planned(journal: Path) -> bool:
    """The journal holds a plan (read while it is written: a half-written line is no plan)."""
    try:
        return any(r["kind"] == PLAN for r in replay(journal))
    except (JournalError, OSError):
        return False


def stored(rep: dict) -> list[str]:
    return sorted(p for k, p, loc in (a[:3] for a in rep["final_state"] if a[0] == "at")
                  if loc == "storage_3")


def test_paper_cell_two_cycles(tmp_path, free_port):
    rep, _ = report(daemon(tmp_path, free_port(), "--cycles", "2", "--sim-agents"), tmp_path)
    assert rep["goal_reached"] and rep["reason"] == "goal reached"
    assert len(stored(rep)) == 2
    assert ["kind", "base_1", "finished_part"] in rep["final_state"]
    assert all(e["status"] == "succeeded" for e in rep["executed"])
    records = replay(tmp_path / "cell.journal")
    done = [r["data"]["action_id"] for r in records if r["kind"] == DONE]
    assert len(done) == len(set(done)) == len(rep["executed"])


def plans_in(journal: Path) -> list[dict]:
    return [r["data"] for r in replay(journal) if r["kind"] == PLAN]


def wait_for_plan(bus: Bus, timeout: float) -> None:
    """Until the daemon answers its state query with a plan (so it subscribes to everything)."""
    wait_until(lambda: (bus.query_state(timeout=0.5) or {}).get("plan_version", 0) >= 1,
               timeout, "the daemon's first plan")


def test_knowledge_message_removes_the_cooperation(tmp_path, free_port):
    port = free_port()
    proc = daemon(tmp_path, port, "--sim-agents", "--time-scale", "0.5")
    with ZenohBus.open(BusConfig(mode="peer", connect=[endpoint(port)]), "paper_cell") as bus:
        wait_for_plan(bus, 60)
        assert bus.wait_for_subscriber(bus.keys.knowledge("robot2"), 10)
        bus.publish(bus.keys.knowledge("robot2"), Knowledge(
            cell="paper_cell", agent="robot2", item="base_pose_at_workspace", known=True,
            value=[0.5, 0.0, 0.1], source="calibration"))
        rep, log = report(proc, tmp_path)
    first, second = plans_in(tmp_path / "cell.journal")
    assert any(s["action"] == "cooperate" for s in first["steps"])
    assert second["plan_version"] == 2 and second["trigger"] == "knowledge"
    assert not any(s["action"] == "cooperate" for s in second["steps"])
    assert rep["goal_reached"], log[-3000:]
    assert [r["trigger"] for r in rep["replans"]] == ["knowledge"]
    assert not any(e["action"] == "cooperate" for e in rep["executed"])
    assert any(e["action"] == "assemble" and e["agents"] == ["robot2"] for e in rep["executed"])


@pytest.mark.parametrize("fault, trigger", [
    ("robot1:fail:1", "failure"),
    ("robot2:crash:2", "agent_lost"),
    ("robot1:hang:1", "timeout"),
])
def test_faults_are_absorbed(tmp_path, free_port, fault, trigger):
    agent = fault.split(":")[0]
    rep, log = report(daemon(tmp_path, free_port(), "--sim-agents", "--inject", fault), tmp_path)
    assert rep["goal_reached"], log[-3000:]
    assert trigger in [r["trigger"] for r in rep["replans"]]
    failed = [e for e in rep["executed"] if e["status"] == "failed"]
    assert failed and failed[0]["agents"][-1] == agent
    # the failed action was redone by someone else, or by the same agent elsewhere
    redo = [e for e in rep["executed"] if e["status"] == "succeeded"
            and e["action"] == failed[0]["action"] and e["plan_version"] > 1]
    assert redo


def test_duplicate_and_out_of_order_statuses_are_ignored(tmp_path, free_port):
    port = free_port()
    proc = daemon(tmp_path, port, "--sim-agents", "--time-scale", "0.1")
    echoed: list[str] = []
    with ZenohBus.open(BusConfig(mode="peer", connect=[endpoint(port)]), "paper_cell") as bus:

        def echo(ev) -> None:
            """Replay each finished action's success, then a stale "running", to the daemon."""
            if not isinstance(ev, Event) or ev.kind != "done" or len(echoed) >= 5:
                return
            echoed.append(ev.data["action_id"])
            for state in ("succeeded", "running"):
                for agent in ev.data["agents"]:
                    bus.publish(bus.keys.status(agent), Status(
                        cell="paper_cell", action_id=ev.data["action_id"], agent=agent,
                        plan_version=ev.data["action_version"], state=state))

        bus.subscribe(bus.keys.events(), echo)
        rep, _ = report(proc, tmp_path)
    assert rep["goal_reached"] and echoed
    records = replay(tmp_path / "cell.journal")
    assert any(r["kind"] == STATUS and r["data"]["ignored"] for r in records)
    done = Counter(r["data"]["action_id"] for r in records if r["kind"] == DONE)
    assert max(done.values()) == 1
    assert len(stored(rep)) == 1


def test_killed_daemon_resumes_without_redoing(tmp_path, free_port):
    port = free_port()
    agents = spawn([*SHOPFLOOR, "sim-agents", CELL, "--connect", endpoint(port),
                    "--journal-dir", str(tmp_path / "agents")])
    journal = tmp_path / "cell.journal"
    try:
        first = daemon(tmp_path, port, "--cycles", "2", "--time-scale", "0.1", name="first")
        wait_until(lambda: journal.exists() and sum(
            r["kind"] == DONE for r in replay(journal)) >= 8, 90, "8 actions done")
        first.send_signal(signal.SIGKILL)
        first.wait(10)
        before = [r["data"] for r in replay(journal) if r["kind"] == DONE]
        second = daemon(tmp_path, port, "--resume", "--time-scale", "0.1", name="second")
        rep, log = report(second, tmp_path, name="second")
    finally:
        stop(agents)
    assert rep["goal_reached"], log[-3000:]
    assert "resume" in [r["trigger"] for r in rep["replans"]]
    records = replay(journal)
    done = Counter(r["data"]["action_id"] for r in records if r["kind"] == DONE)
    assert max(done.values()) == 1, "an action id was finished twice"
    assert {d["action_id"] for d in before} <= set(done), "an action was forgotten"
    # Nothing redone: what succeeded costs exactly the optimal plan of the uninterrupted run.
    planned = next(r["data"]["cost"] for r in records if r["kind"] == PLAN)
    assert rep["cost"] == pytest.approx(planned, abs=1e-6)
    assert len(stored(rep)) == 2


@pytest.mark.parametrize("via_router", [False, True])
def test_daemon_and_agents_in_two_processes(tmp_path, free_port, router, via_router):
    if via_router:
        conf = tmp_path / "client.json"
        conf.write_text(json.dumps({"mode": "client", "connect": [router],
                                    "scouting": {"multicast": {"enabled": False}}}))
        bus_args, port = ["--bus", str(conf)], 0
    else:
        port = free_port()
        bus_args = ["--connect", endpoint(port)]
    agents = spawn([*SHOPFLOOR, "sim-agents", CELL, "--journal-dir", str(tmp_path / "agents"),
                    *bus_args])
    try:
        proc = daemon(tmp_path, port, *(["--bus", bus_args[1]] if via_router else []))
        rep, log = report(proc, tmp_path)
    finally:
        stop(agents)
    assert rep["goal_reached"], log[-3000:]
    assert len(stored(rep)) == 1


def test_order_added_at_run_time(tmp_path, free_port):
    port = free_port()
    proc = daemon(tmp_path, port, "--sim-agents", "--time-scale", "0.2")
    # after the first plan (an order that comes before it is planned with it, no replan)
    wait_until(lambda: planned(tmp_path / "cell.journal"), 60, "the first plan")
    order = subprocess.run([*SHOPFLOOR, "order", "add", CELL, "finished_part", "storage_3",
                            "--connect", endpoint(port)], cwd=REPO, capture_output=True,
                           text=True, timeout=60)
    rep, log = report(proc, tmp_path)
    assert order.returncode == 0, order.stderr
    assert rep["goal_reached"], log[-3000:]
    assert "order" in [r["trigger"] for r in rep["replans"]]
    assert len(stored(rep)) == 2


def test_status_and_watch_follow_a_running_daemon(tmp_path, free_port):
    port = free_port()
    proc = daemon(tmp_path, port, "--sim-agents", "--time-scale", "0.6")
    with ZenohBus.open(BusConfig(mode="peer", connect=[endpoint(port)]), "paper_cell") as bus:
        wait_for_plan(bus, 60)
    status = subprocess.run([*SHOPFLOOR, "status", CELL, "--connect", endpoint(port), "--json"],
                            cwd=REPO, capture_output=True, text=True, timeout=60)
    watch = subprocess.run([*SHOPFLOOR, "watch", CELL, "--connect", endpoint(port),
                            "--seconds", "90"], cwd=REPO, capture_output=True, text=True,
                           timeout=120)
    rep, log = report(proc, tmp_path)
    assert rep["goal_reached"], log[-3000:]
    state = json.loads(status.stdout)
    assert state["plan_version"] == 1 and state["total"] == len(rep["executed"])
    assert "finished: goal reached" in watch.stdout
    assert f"<- {rep['run_id']}-v1s" in watch.stdout and "[progress]" in watch.stderr
