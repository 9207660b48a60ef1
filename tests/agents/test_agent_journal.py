"""An agent's own execution journal: it survives the adapter, answers for it after a restart
and never lets an action id run twice. In-process on the memory bus, and one real process
killed with SIGKILL on loopback Zenoh."""

from __future__ import annotations

import json
import signal
import threading
import time
from pathlib import Path

import pytest
import yaml

from agents.human import HumanProxy
from agents.journal import (
    INTERRUPTED,
    NOT_STARTED,
    AgentJournalError,
    configured_journal,
    journal_file,
    read_executions,
)
from agents.protocol import Adapter, Outcome, Report
from agents.sim import Fault, SimArm
from agents.team import start_team, stop_team
from runtime.bus.messages import Command, Query
from runtime.bus.session import ZenohBus
from runtime.cell.loader import load_cell
from tests.support.memory_bus import MemoryBus, MemoryNetwork
from tests.support.processes import (
    CELL,
    REPO,
    SHOPFLOOR,
    Monitor,
    endpoint,
    read_line,
    spawn,
    stop,
    wait_until,
)


def command(action_id: str, duration: float = 0.0, agent: str = "robot1", **kw) -> Command:
    return Command(cell=CELL, action_id=action_id, plan_version=3, agent=agent,
                   action="pick", args=[agent, "base", "storage_1"], duration=duration, **kw)


def query(action_id: str, agent: str = "robot1") -> Query:
    return Query(cell=CELL, action_id=action_id, plan_version=3, agent=agent)


@pytest.fixture
def net():
    """(monitor on the daemon's bus, the agent's bus) on one memory network."""
    network = MemoryNetwork()
    daemon, agent_bus = network.bus(CELL), network.bus(CELL)
    yield Monitor(daemon), agent_bus
    agent_bus.close()
    daemon.close()


def test_the_journal_records_each_execution_once(net, tmp_path: Path) -> None:
    monitor, bus = net
    path = tmp_path / "robot1.journal"
    with SimArm(bus, "robot1", 0.05, journal=path) as arm:
        monitor.send(command("a1", details={"info": "x"}))
        monitor.send(command("a2"))
        monitor.send(command("a1"))  # a duplicate: answered, not run
        monitor.wait_final("a2")
        assert arm.journal_path == path
    runs = read_executions(path)
    assert [(r["action_id"], r["result"]) for r in runs] == [("a1", "succeeded"),
                                                              ("a2", "succeeded")]
    first = runs[0]
    assert first["action"] == "pick" and first["args"] == ["robot1", "base", "storage_1"]
    assert first["agents"] == ["robot1"] and first["plan_version"] == 3
    assert first["started"] <= first["finished"]
    assert monitor.states("a1").count("running") == 1


class Gate(Adapter):
    """Runs until the test opens the gate; counts what it really executed."""

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self.gate = threading.Event()
        self.executed: list[str] = []

    def execute(self, cmd: Command, report: Report) -> Outcome:
        self.executed.append(cmd.action_id)
        if cmd.action_id.startswith("wait"):
            self.gate.wait(10)
        return Outcome(True, learned=[{"item": "pose", "value": [1, 2]}])


def test_after_a_restart_finished_actions_are_answered_and_interrupted_ones_fail(
        net, tmp_path: Path) -> None:
    monitor, bus = net
    path = tmp_path / "robot1.journal"
    first = Gate(bus, "robot1", 0.05, journal=path)
    first.start()
    monitor.send(command("done1"))
    monitor.wait_final("done1")
    monitor.send(command("wait1"))
    monitor.send(command("queued1"))
    wait_until(lambda: "running" in monitor.states("wait1"), 5, "wait1 running")
    first.die()  # as kill -9: the running and the queued actions are left open
    first.gate.set()

    second = Gate(bus, "robot1", 0.05, journal=path)
    second.start()
    try:
        # Announced at once, without being asked: the daemon may be waiting for them.
        interrupted = monitor.wait_final("wait1")
        assert (interrupted.state, interrupted.reason, interrupted.interrupted) == (
            "failed", INTERRUPTED.format(agent="robot1"), True)
        assert interrupted.plan_version == 3
        queued = monitor.wait_final("queued1")
        assert (queued.reason, queued.interrupted) == (NOT_STARTED.format(agent="robot1"), True)
        for action_id in ("done1", "wait1", "queued1", "never"):
            monitor.send(query(action_id))
            monitor.send(command(action_id) if action_id != "never" else query(action_id))
        wait_until(lambda: monitor.states("never") == ["unknown", "unknown"], 5, "unknown")
        done = [s for s in monitor.statuses if s.action_id == "done1" and s.final]
        assert len(done) == 3 and all(s.state == "succeeded" for s in done)
        assert all(s.learned == [{"item": "pose", "value": [1, 2]}] for s in done)
        assert monitor.states("wait1").count("failed") == 3
        assert second.executed == [], "nothing known is executed again"
    finally:
        second.stop()
    runs = read_executions(path)
    assert [(r["action_id"], r["result"]) for r in runs] == [("done1", "succeeded"),
                                                              ("wait1", "failed")]
    assert runs[1]["reason"] == INTERRUPTED.format(agent="robot1")


def started_arm(bus: MemoryBus, path: Path, fault: str) -> SimArm:
    """A journaling arm whose first command meets `fault`."""
    arm = SimArm(bus, "robot1", 0.05, faults=[Fault(fault, 1)], journal=path)
    arm.start()
    return arm


def test_a_stopped_adapter_records_why_and_answers_so_after_restart(net, tmp_path) -> None:
    monitor, bus = net
    path = tmp_path / "robot1.journal"
    arm = started_arm(bus, path, "hang")
    monitor.send(command("h1", duration=1.0))
    wait_until(lambda: "running" in monitor.states("h1"), 5, "h1 running")
    arm.stop()  # SIGTERM: the hung action is told to end
    final = monitor.wait_final("h1")
    assert (final.reason, final.interrupted) == ("adapter stopped", True)
    with SimArm(bus, "robot1", 0.05, journal=path) as again:
        monitor.send(command("h1", duration=1.0))
        wait_until(lambda: monitor.states("h1").count("failed") == 2, 5, "the recorded answer")
        assert again.last_status("h1").interrupted  # not the arm's failure, after a restart too
    assert monitor.states("h1").count("running") == 1
    assert [r["reason"] for r in read_executions(path)] == ["adapter stopped"]


def test_a_crash_leaves_no_end_record(net, tmp_path) -> None:
    monitor, bus = net
    path = tmp_path / "robot1.journal"
    arm = started_arm(bus, path, "crash")
    monitor.send(command("x1", duration=0.1))
    wait_until(lambda: arm.dead, 5, "the crash")  # from now on nothing can be written
    (run,) = read_executions(path)
    assert run["action_id"] == "x1" and run["result"] is None and run["finished"] is None


def test_damaged_journals_are_refused_and_torn_tails_cut(net, tmp_path) -> None:
    _, bus = net
    path = tmp_path / "robot1.journal"
    with SimArm(bus, "robot1", 0.05, journal=path):
        with pytest.raises(AgentJournalError, match="in use by another process"):
            SimArm(bus, "robot1", 0.05, journal=path)
    lines = path.read_bytes()
    assert lines == b"", "nothing happened, nothing recorded"
    accept = {"event": "accept", "action_id": "a1", "agent": "robot1", "action": "pick",
              "args": [], "agents": ["robot1"], "role": "lead", "plan_version": 1, "stamp": 1.0}
    good = (json.dumps(accept) + "\n" + json.dumps(
        {"event": "start", "action_id": "a1", "stamp": 2.0}) + "\n").encode()
    path.write_bytes(good + b'{"event": "end", "acti')  # torn by a kill mid-write
    arm = SimArm(bus, "robot1", 0.05, journal=path)
    arm.stop()
    assert path.read_bytes().startswith(good)
    assert read_executions(path)[0]["reason"] == INTERRUPTED.format(agent="robot1")
    for damage, what in ((b"not json\n", ":3: damaged"),
                         (json.dumps({**accept, "event": "start"}).encode() + b"\n", ":3: damaged"),
                         (json.dumps(accept).encode() + b"\n", "accepted twice")):
        path.write_bytes(good + damage)
        with pytest.raises(AgentJournalError, match=what):
            SimArm(bus, "robot1", 0.05, journal=path)


def test_journal_paths_from_configs_and_teams(net, tmp_path) -> None:
    _, bus = net
    assert configured_journal(None, "c", "r1", "x/a.yaml") == Path(".shopfloor/agents/c.r1.journal")
    assert configured_journal("j/r1.journal", "c", "r1", "x/a.yaml") == Path("x/j/r1.journal")
    with pytest.raises(AgentJournalError, match="journal: must be a file path"):
        configured_journal(3, "c", "r1", "x/a.yaml")
    cell = load_cell(REPO / "domains/paper_cell")
    team = start_team(cell, bus, faults={}, journal_dir=tmp_path / "team")
    try:
        assert [a.journal_path for a in team] == [
            journal_file(tmp_path / "team", cell.name, name) for name in cell.agents]
    finally:
        stop_team(team)


def test_the_arm_takes_the_commanded_duration_once(net) -> None:
    """The daemon scales durations into the command; the team must not scale them again."""
    monitor, bus = net
    cell = load_cell(REPO / "domains/paper_cell")
    team = start_team(cell, bus, faults={})
    try:
        for kind, duration in ((SimArm, 0.25), (HumanProxy, 0.2)):
            agent = next(a for a in team if isinstance(a, kind))
            watch = Monitor(monitor.bus, agent.agent_id)
            began = time.monotonic()
            watch.send(command("t1", duration=duration, agent=agent.agent_id))
            watch.wait_final("t1")
            assert duration <= time.monotonic() - began < duration + 0.4, kind.__name__
    finally:
        stop_team(team)


@pytest.mark.slow
def test_a_killed_agent_process_answers_from_its_journal(tmp_path, free_port,
                                                         loopback_config) -> None:
    port = free_port()
    config = tmp_path / "robot1.yaml"
    config.write_text(yaml.safe_dump({
        "cell": CELL, "agent": "robot1", "heartbeat_period": 0.05, "journal": "r1.journal",
        "bus": {"mode": "peer", "connect": [endpoint(port)]}}))
    argv = [*SHOPFLOOR, "agent", "sim", "--config", str(config)]
    with ZenohBus.open(loopback_config("peer", listen=[port]), CELL) as bus:
        monitor = Monitor(bus)
        proc = spawn(argv)
        try:
            assert "ready" in read_line(proc, 30)
            monitor.send(command("k1", duration=0.0))
            assert monitor.wait_final("k1", 10).state == "succeeded"
            monitor.send(command("k2", duration=30.0))
            wait_until(lambda: "running" in monitor.states("k2"), 10, "k2 running")
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
        finally:
            stop(proc)
        again = spawn(argv)
        try:
            assert "ready" in read_line(again, 30)
            assert monitor.wait_final("k2", 10).reason == INTERRUPTED.format(agent="robot1")
            monitor.send(command("k1", duration=0.0))
            monitor.send(command("k2", duration=0.0))
            wait_until(lambda: len([s for s in monitor.statuses if s.final]) == 4, 10,
                       "answers from the journal")
        finally:
            assert stop(again) == 0
    assert monitor.states("k2").count("running") == 1
    runs = read_executions(tmp_path / "r1.journal")
    assert [(r["action_id"], r["result"]) for r in runs] == [("k1", "succeeded"),
                                                              ("k2", "failed")]


def test_a_restarted_worker_answers_with_its_finish_and_the_evidence(net, tmp_path) -> None:
    """A worker's finish is journaled with its evidence, so the agent restarted answers
    the daemon's query with a finish the daemon can check, not a bare success."""
    from agents.human import ScriptedResponder

    monitor, bus = Monitor(net[0].bus, "worker"), net[1]
    path = tmp_path / "worker.journal"
    cmd = command("w1", agent="worker")
    with HumanProxy(bus, "worker", ScriptedResponder(0.0), 0.05, journal=path):
        monitor.send(cmd)
        first = monitor.wait_final("w1")
    assert first.evidence and first.evidence["identity"] == "worker"
    with HumanProxy(bus, "worker", ScriptedResponder(0.0), 0.05, journal=path):
        monitor.send(query("w1", agent="worker"))
        wait_until(lambda: len([s for s in monitor.statuses if s.final]) == 2, 5, "the answer")
    again = [s for s in monitor.statuses if s.final][-1]
    assert (again.state, again.evidence) == ("succeeded", first.evidence)
