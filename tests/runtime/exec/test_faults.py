"""Faults the dispatcher survives without --keep-running, in-process on the memory bus with
Fast Downward: network cuts shorter and longer than a heartbeat timeout, agents lost and
back, an agent that keeps failing, late results of timed-out actions."""

from __future__ import annotations

import threading

from runtime.bus.messages import ActionState, Event, Knowledge, Status
from runtime.exec.journal import CONTROL, DISPATCH, LATE, replay
from runtime.exec.knowledge import KnowledgeBase
from runtime.exec.run_state import RunState
from runtime.planning.task import goal_units, initial_state
from tests.runtime.exec.scripted import EventLog, Said, ScriptedTeam, dispatcher, paper_cell, run
from tests.support.memory_bus import MemoryNetwork


def records(journal, kind: str) -> list[dict]:
    return [r["data"] for r in replay(journal) if r["kind"] == kind]


def test_a_cut_shorter_than_the_heartbeat_timeout_loses_nothing(tmp_path):
    """Statuses sent during the cut are gone; the skipped heartbeat numbers make the
    dispatcher ask, and the agent's answer finishes the action: no timeout, no replan."""
    network, cell = MemoryNetwork(), paper_cell(heartbeat_timeout=1.0)
    with ScriptedTeam(network, cell, {"robot2": {1: "cut"}}) as team:
        team["robot2"].cut_for = 0.4
        d = dispatcher(network, cell, tmp_path / "cell.journal", time_scale=0.2)
        assert run(d) == "goal reached"
        d.close()
    first = team["robot2"].commands[0].action_id
    assert first in {q.action_id for q in team["robot2"].queries}, "robot2 was asked about it"
    assert d.replans == [] and d.version == 1 and d.kb.lost == set()
    assert all(e.status == ActionState.SUCCEEDED for e in d.executed)


def test_an_unreachable_agent_keeps_its_action_through_the_grace(tmp_path):
    network, cell = MemoryNetwork(), paper_cell(heartbeat_timeout=0.1, recovery_grace=3.0)
    said = Said()
    with ScriptedTeam(network, cell, {"robot2": {1: "cut"}}) as team:
        d = dispatcher(network, cell, tmp_path / "cell.journal", time_scale=0.0)
        d._say = said
        log = EventLog(network.bus(cell.name))
        team["robot2"].cut_for = 0.4  # several heartbeat timeouts, within the grace
        assert run(d) == "goal reached"
        d.close()
    (cut,) = [e for e in d.executed if e.step.agents == ("robot2",)][:1]
    assert cut.status == ActionState.SUCCEEDED, "its action was neither timed out nor redone"
    assert d.replans == [] and d.kb.lost == set()
    # Only robot2's count is asserted: on a loaded machine another agent's 0.1 s heartbeat
    # timeout can lapse too, which is the same path and as harmless.
    assert [e["agent"] for e in log.of("unreachable")].count("robot2") == 1
    assert [e["agent"] for e in log.of("reachable")].count("robot2") == 1
    assert any(line.startswith("robot2 unreachable: no heartbeat for") and
               "stay in flight for up to 3 s" in line for line in said)
    assert len(team["robot2"].queries) >= 1


def test_with_no_plan_without_a_lost_agent_the_run_holds_until_it_is_back(tmp_path):
    network, cell = MemoryNetwork(), paper_cell(heartbeat_timeout=0.1, recovery_grace=0.1)
    said = Said()
    with ScriptedTeam(network, cell, {"worker": {1: "cut"}}) as team:
        d = dispatcher(network, cell, tmp_path / "cell.journal")
        d._say = said
        log = EventLog(network.bus(cell.name))
        holding = threading.Event()

        def on_hold(ev: Event) -> None:
            """The worker's network comes back once the dispatcher holds for it."""
            if ev.kind == "holding" and not holding.is_set():
                holding.set()
                team["worker"].mend()

        network.bus(cell.name).subscribe(network.bus(cell.name).keys.events(), on_hold)
        assert run(d) == "goal reached"
        d.close()
    assert holding.is_set()
    (hold,) = log.of("holding")[:1]
    assert list(hold["missing"]) == ["worker"] and hold["missing"]["worker"].startswith("lost")
    assert any(line.startswith("holding: no plan without worker (lost") for line in said)
    assert [r["trigger"] for r in d.replans][-1] == "agent_back"
    assert d.kb.lost == set()


def test_holding_ends_at_the_deadline_when_the_agent_never_returns(tmp_path):
    network, cell = MemoryNetwork(), paper_cell(heartbeat_timeout=0.1, recovery_grace=0.1)
    with ScriptedTeam(network, cell, {"worker": {1: "crash"}}):
        d = dispatcher(network, cell, tmp_path / "cell.journal")
        assert run(d, seconds=0.5) == "deadline reached"
        snapshot = d.snapshot()
        d.close()
    assert d.no_plan and snapshot["missing"]["worker"].startswith("lost")


def test_an_agent_failing_the_same_way_is_retried_with_backoff_then_held_out(tmp_path):
    network, cell = MemoryNetwork(), paper_cell(retry={"attempts": 3})
    journal = tmp_path / "cell.journal"
    said = Said()
    monitor = network.bus(cell.name)
    snapshots: list[dict] = []

    def on_hold(ev: Event) -> None:
        """The operator's answer to the hold: robot2 is told where the base lies."""
        if ev.kind == "holding" and not snapshots:
            snapshots.append(d.snapshot())
            monitor.publish(monitor.keys.knowledge("robot2"), Knowledge(
                cell=cell.name, agent="robot2", item="base_pose_at_workspace", known=True,
                source="operator"))

    monitor.subscribe(monitor.keys.events(), on_hold)
    always = {k: "fail" for k in range(1, 20)}  # a console whose stdin is closed
    with ScriptedTeam(network, cell, {"worker": always}) as team:
        d = dispatcher(network, cell, journal)
        d._say = said
        assert run(d) == "goal reached"
        d.close()
    assert len(team["worker"].commands) == 4, "one try and three retries"
    stamps = [r["stamp"] for r in replay(journal)
              if r["kind"] == DISPATCH and r["data"]["agents"] == ["worker"]]
    gaps = [b - a for a, b in zip(stamps, stamps[1:])]
    assert all(gap >= 0.02 * 2 ** i * 0.9 for i, gap in enumerate(gaps)), gaps
    (snapshot,) = snapshots
    assert snapshot["failing"] == {"worker": "scripted failure (4 times)"}
    assert snapshot["missing"]["worker"] == "failing: scripted failure (4 times)"
    assert any(line.startswith("worker keeps failing: scripted failure (4 times)")
               for line in said)
    # escalated: out of service by the retry policy, journaled, until an operator says
    (out,) = [r["data"] for r in replay(journal) if r["kind"] == CONTROL]
    assert (out["command"], out["target"], out["by"]) == ("agent_out", "worker", "retry policy")
    assert d.controls.out_of_service == {"worker": out["reason"]}
    assert all("worker" not in e.step.agents for e in d.executed
               if e.status == ActionState.SUCCEEDED)


def late_run(tmp_path, when) -> tuple:
    """robot1 hangs on its first command (a pick) and times out; its success is sent late,
    at the first event for which `when(event)` holds. Returns the dispatcher, the team, the
    journal and the hung action's id."""
    network, cell = MemoryNetwork(), paper_cell(heartbeat_timeout=0.1)
    journal = tmp_path / "cell.journal"
    monitor = network.bus(cell.name)
    hung: list[str] = []
    sent: list[bool] = []

    def on_event(ev: Event) -> None:
        if ev.kind == "dispatch" and not hung and ev.data["what"].startswith("robot1 picks"):
            hung.append(ev.data["action_id"])
        if hung and not sent and when(ev):
            sent.append(True)
            monitor.publish(monitor.keys.status("robot1"), Status(
                cell=cell.name, action_id=hung[0], agent="robot1", plan_version=1,
                state=ActionState.SUCCEEDED))

    monitor.subscribe(monitor.keys.events(), on_event)
    with ScriptedTeam(network, cell, {"robot1": {1: "hang"}}) as team:
        d = dispatcher(network, cell, journal)
        assert run(d) == "goal reached"
        d.close()
    assert sent
    kb = KnowledgeBase(cell, initial_state(cell), goal_units(cell))
    RunState.replay(kb, replay(journal))
    assert kb.state == d.kb.state, "the journal proves the state the run reached"
    return d, team, journal, hung[0]


def test_a_late_success_is_applied_and_planned_from(tmp_path):
    """The success comes before anyone else touched the part: the pick counts, nobody
    redoes it."""
    d, team, journal, hung = late_run(tmp_path, lambda ev: ev.kind == "replan"
                                      and ev.data["trigger"] == "timeout")
    (late,) = records(journal, LATE)
    assert late["action_id"] == hung and late["applied"] is True
    assert [(e.status, e.reason) for e in d.executed if e.action_id == hung] == [
        (ActionState.FAILED, "timeout"), (ActionState.SUCCEEDED, "late: after its timeout")]
    picks = [e for e in d.executed if e.step.action == "pick" and e.status == "succeeded"
             and e.step.args[1:3] == ("base_1", "base")]
    assert [e.action_id for e in picks] == [hung], "the base was picked once"
    assert [r["trigger"] for r in d.replans][:2] == ["timeout", "late_success"]
    assert len(team["robot1"].commands) > 1, "robot1 got work again"


def test_a_late_success_that_no_longer_fits_is_recorded_not_applied(tmp_path):
    """The success comes after the worker picked the base: both cannot be true."""
    d, _, journal, hung = late_run(tmp_path, lambda ev: ev.kind == "done" and ev.data[
        "what"].startswith("worker picks base_1") and ev.data["result"] == "succeeded")
    (late,) = records(journal, LATE)
    assert late["applied"] is False
    assert late["reason"].startswith("its preconditions no longer hold: ")
    assert [e.status for e in d.executed if e.action_id == hung] == [ActionState.FAILED]
    assert ("holding", "robot1", "base_1") not in d.kb.state


def test_commands_carry_durations_scaled_once(tmp_path):
    """Durations and a robot's timeout follow --time-scale; an action with a worker in it
    times out after the cell's human_timeout, in the person's own (unscaled) seconds."""
    network, cell = MemoryNetwork(), paper_cell(human_timeout=42.0)
    with ScriptedTeam(network, cell) as team:
        d = dispatcher(network, cell, tmp_path / "cell.journal", time_scale=0.01)
        assert run(d) == "goal reached"
        d.close()
    e = cell.execution
    commands = [c for a in team.agents.values() for c in a.commands]
    for cmd in commands:
        assert cmd.duration == cell.duration(cmd.action) * 0.01
        human = "worker" in cmd.agents
        assert cmd.timeout == (e.human_timeout + e.heartbeat_timeout if human else
                               cmd.duration * e.timeout_factor + e.heartbeat_timeout)
    assert {"worker" in c.agents for c in commands} == {True, False}
