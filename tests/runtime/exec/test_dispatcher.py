"""The dispatcher in-process: the paper cell planned by Fast Downward, executed by scripted
agents on the memory bus, with failures, stale statuses, knowledge, orders and losses."""

from __future__ import annotations

import json
from collections import Counter

import pytest

from runtime.bus.messages import ActionState, Event, Knowledge, Order, Status
from runtime.exec.journal import DISPATCH, DONE, GOAL, PLAN, REJECTED, REPLAN, STATUS, replay
from runtime.planning.plan import cost_place
from tests.runtime.exec.scripted import (
    EventLog,
    ScriptedTeam,
    dispatcher,
    finish,
    paper_cell,
    run,
    start,
)
from tests.support.memory_bus import MemoryNetwork

GOAL_AT = "storage_3"


def finished_parts(atoms) -> list[str]:
    """The parts at the goal location whose kind is the finished product."""
    state = {tuple(a) for a in atoms}
    return sorted(p for (_, p, loc) in (a for a in state if a[0] == "at")
                  if loc == GOAL_AT and ("kind", p, "finished_part") in state)


def records(tmp_path, kind: str) -> list[dict]:
    return [r["data"] for r in replay(tmp_path / "cell.journal") if r["kind"] == kind]


def test_a_run_reaches_the_goal_with_every_step_dispatched_once(tmp_path):
    network, cell = MemoryNetwork(), paper_cell()
    with ScriptedTeam(network, cell) as team:
        d = dispatcher(network, cell, tmp_path / "cell.journal")
        assert run(d) == "goal reached"
        d.close()
    assert d.kb.goal_reached() and finished_parts(d.kb.atoms()) == ["base_1"]
    dispatched = [r["action_id"] for r in records(tmp_path, DISPATCH)]
    assert len(dispatched) == len(set(dispatched)) == len(d.plan)
    assert sorted(e.action_id for e in d.executed) == sorted(dispatched)
    assert all(e.status == ActionState.SUCCEEDED for e in d.executed)
    # one command per participant: a cooperation reaches both of its agents
    commands = Counter(c.action_id for a in team.agents.values() for c in a.commands)
    run_id = dispatched[0].rpartition("-")[0]
    assert commands == Counter({f"{run_id}-v1s{s.index}": len(s.agents) for s in d.plan})
    (plan,) = records(tmp_path, PLAN)
    assert sum(e.step.cost for e in d.executed) == pytest.approx(plan["cost"])
    snapshot = d.snapshot()
    assert snapshot["done"] == snapshot["total"] == len(d.plan) and snapshot["running"] == []
    # what the guided robot learned in the cooperation is remembered with its value
    (coop,) = [c for c in team["robot2"].commands if c.action == "cooperate"]
    assert d.kb.values == {("robot2", coop.details["info"]): coop.details["location"]}


def test_a_failed_step_is_replanned_around_and_its_place_banned(tmp_path):
    never = {"ban_actions": None, "ban_seconds": None}  # `ban: never`
    network, cell = MemoryNetwork(), paper_cell(retry=never)
    with ScriptedTeam(network, cell, {"robot1": {1: "fail"}}):
        d = dispatcher(network, cell, tmp_path / "cell.journal")
        assert run(d) == "goal reached"
        d.close()
    (failed,) = [e for e in d.executed if e.status == ActionState.FAILED]
    assert failed.step.agents == ("robot1",) and failed.reason == "scripted failure"
    banned = cost_place(failed.step)
    assert banned in d.kb.banned
    assert [r["trigger"] for r in d.replans] == ["failure"] and d.version == 2
    later = [e for e in d.executed if e.plan_version == 2]
    assert later and all(cost_place(e.step) != banned for e in later)
    # the failed step's work was redone by the new plan
    assert any(e.step.action == failed.step.action and e.status == ActionState.SUCCEEDED
               for e in later)
    assert d.kb.goal_reached()


def test_a_duplicate_or_stale_status_is_ignored_and_journaled_as_ignored(tmp_path):
    network, cell = MemoryNetwork(), paper_cell()
    monitor = network.bus(cell.name)
    echoed: list[str] = []

    def echo(ev) -> None:
        """Replay each finished action's success, then a stale "running", to the dispatcher."""
        if not isinstance(ev, Event) or ev.kind != "done":
            return
        echoed.append(ev.data["action_id"])
        for state in (ActionState.SUCCEEDED, ActionState.RUNNING):
            for agent in ev.data["agents"]:
                monitor.publish(monitor.keys.status(agent), Status(
                    cell=cell.name, action_id=ev.data["action_id"], agent=agent,
                    plan_version=ev.data["action_version"], state=state))

    monitor.subscribe(monitor.keys.events(), echo)
    with ScriptedTeam(network, cell):
        d = dispatcher(network, cell, tmp_path / "cell.journal")
        start(d)
        monitor.publish(monitor.keys.status("robot1"), Status(
            cell=cell.name, action_id="v9s9", agent="robot1", plan_version=9,
            state=ActionState.SUCCEEDED))  # never dispatched
        assert finish(d) == "goal reached"
        d.close()
    assert len(echoed) == len(d.plan)
    statuses = records(tmp_path, STATUS)
    ignored = Counter(s["action_id"] for s in statuses if s["ignored"])
    expected = Counter({e.action_id: 2 * len(e.step.agents) for e in d.executed})
    assert ignored == expected + Counter({"v9s9": 1})
    assert all(not s["ignored"] for s in statuses if s["state"] == "accepted")
    done = Counter(r["action_id"] for r in records(tmp_path, DONE))
    assert set(done.values()) == {1} and len(done) == len(d.plan)
    assert finished_parts(d.kb.atoms()) == ["base_1"]


def test_knowledge_that_removes_the_cooperation_changes_the_plan(tmp_path):
    network, cell = MemoryNetwork(), paper_cell()
    monitor = network.bus(cell.name)
    log = EventLog(monitor)
    with ScriptedTeam(network, cell):
        d = dispatcher(network, cell, tmp_path / "cell.journal")
        start(d)
        monitor.publish(monitor.keys.knowledge("robot2"), Knowledge(
            cell=cell.name, agent="robot2", item="base_pose_at_workspace", known=True,
            value=[0.5, 0.0, 0.1], source="calibration"))
        assert finish(d) == "goal reached"
        d.close()
    first, second = records(tmp_path, PLAN)
    assert any(s["action"] == "cooperate" for s in first["steps"])
    assert second["trigger"] == "knowledge" and second["cost"] < first["cost"]
    assert not any(s["action"] == "cooperate" for s in second["steps"])
    assert not any(e.step.action == "cooperate" for e in d.executed)
    assert any(e.step.action == "assemble" and e.step.agents == ("robot2",) for e in d.executed)
    (replanned,) = log.of("replan")
    assert replanned["outcome"] == "adopted" and replanned["reason"].startswith("new plan cheaper")
    assert d.kb.values[("robot2", "base_pose_at_workspace")] == [0.5, 0.0, 0.1]


def test_knowledge_that_brings_no_better_plan_keeps_the_plan(tmp_path):
    network, cell = MemoryNetwork(), paper_cell()
    monitor = network.bus(cell.name)
    log = EventLog(monitor)
    with ScriptedTeam(network, cell):
        d = dispatcher(network, cell, tmp_path / "cell.journal")
        start(d)
        for _ in range(2):  # the second time nothing changes: no replanning at all
            monitor.publish(monitor.keys.knowledge("robot1"), Knowledge(
                cell=cell.name, agent="robot1", item="base_pose_at_workspace", known=True,
                source="calibration"))
        assert finish(d) == "goal reached"
        d.close()
    assert d.version == 1 and d.replans == []
    # both in one batch: taken up as one change, its last word, summing two updates
    assert [(k["changed"], k["updates"]) for k in log.of("knowledge")] == [(True, 2)]
    # robot1 needs no such pose for anything it does: no cost depends on it, no replanning
    assert records(tmp_path, REPLAN) == [] and log.of("replan") == []
    assert ("knows", "robot1", "base_pose_at_workspace") in d.kb.state
    assert any(e.step.action == "cooperate" for e in d.executed)


def test_an_order_adds_goal_units_and_replans(tmp_path):
    network, cell = MemoryNetwork(), paper_cell()
    monitor = network.bus(cell.name)
    with ScriptedTeam(network, cell):
        d = dispatcher(network, cell, tmp_path / "cell.journal")
        start(d)
        monitor.publish(monitor.keys.order(), Order(cell=cell.name, goal=[
            {"kind": "finished_part", "at": GOAL_AT, "count": 1}]))
        assert finish(d) == "goal reached"
        d.close()
    assert len(d.kb.goal) == 2 and len(finished_parts(d.kb.atoms())) == 2
    assert [r["trigger"] for r in d.replans] == ["order"]
    assert records(tmp_path, GOAL) == [{
        "units": [["finished_part", GOAL_AT]], "order": "o1", "by": "",
        "goal": [{"kind": "finished_part", "at": GOAL_AT, "count": 1}]}]


def test_an_order_for_an_unknown_place_is_rejected_without_replanning(tmp_path):
    network, cell = MemoryNetwork(), paper_cell()
    monitor = network.bus(cell.name)
    log = EventLog(monitor)
    with ScriptedTeam(network, cell):
        d = dispatcher(network, cell, tmp_path / "cell.journal")
        start(d)
        goal = [{"kind": "finished_part", "at": "the_moon", "count": 1}]
        monitor.publish(monitor.keys.order(), Order(cell=cell.name, goal=goal))
        assert finish(d) == "goal reached"
        d.close()
    (event,) = log.of("order_rejected")
    assert event["reason"] == "unknown location 'the_moon'" and event["type"] == "order"
    assert [r["reason"] for r in records(tmp_path, REJECTED)] == [event["reason"]]
    assert len(d.kb.goal) == 1 and d.replans == [] and records(tmp_path, GOAL) == []


def test_a_lost_agent_is_replanned_around(tmp_path):
    network, cell = MemoryNetwork(), paper_cell(heartbeat_timeout=0.3)
    # Actions long enough that the agent's loss, not its command's timeout, is noticed first.
    with ScriptedTeam(network, cell, {"robot2": {1: "crash"}}) as team:
        d = dispatcher(network, cell, tmp_path / "cell.journal", time_scale=0.1)
        assert run(d) == "goal reached"
        d.close()
    assert d.kb.lost == {"robot2"} and len(team["robot2"].commands) == 1
    assert [r["trigger"] for r in d.replans] == ["agent_lost"]
    (failed,) = [e for e in d.executed if e.status == ActionState.FAILED]
    assert "robot2" in failed.step.agents and failed.reason == "robot2 lost"
    assert all("robot2" not in e.step.agents for e in d.executed if e.plan_version == 2)
    assert d.snapshot()["lost"] == ["robot2"]


def test_a_step_that_times_out_is_replanned_without_its_agent(tmp_path):
    network, cell = MemoryNetwork(), paper_cell(heartbeat_timeout=0.3)
    with ScriptedTeam(network, cell, {"robot1": {1: "hang"}}) as team:
        d = dispatcher(network, cell, tmp_path / "cell.journal")
        assert run(d) == "goal reached"
        d.close()
    (failed,) = [e for e in d.executed if e.status == ActionState.FAILED]
    assert failed.step.agents == ("robot1",) and failed.reason == "timeout"
    assert [r["trigger"] for r in d.replans] == ["timeout"]
    # robot1 never answered: nothing more was sent to it, though it is not lost
    assert len(team["robot1"].commands) == 1 and d.kb.lost == set()
    assert d.kb.goal_reached()


def test_statuses_and_outcomes_stay_plain_strings_in_the_journal(tmp_path):
    network, cell = MemoryNetwork(), paper_cell()
    with ScriptedTeam(network, cell, {"robot1": {1: "fail"}}):
        d = dispatcher(network, cell, tmp_path / "cell.journal")
        run(d)
        d.close()
    lines = [json.loads(line) for line in (tmp_path / "cell.journal").read_text().splitlines()]
    states = {r["data"]["state"] for r in lines if r["kind"] == STATUS}
    results = {r["data"]["result"] for r in lines if r["kind"] == DONE}
    assert states == {"accepted", "running", "progress", "succeeded", "failed"}
    assert results == {"succeeded", "failed"}
    assert {r["data"]["outcome"] for r in lines if r["kind"] == REPLAN} == {"adopted"}


def test_a_status_for_another_plan_version_is_ignored(tmp_path):
    network, cell = MemoryNetwork(), paper_cell(heartbeat_timeout=0.3)
    monitor = network.bus(cell.name)
    forged: list[str] = []

    def forge(ev) -> None:
        """Claim success for robot1's hanging first action, but for the wrong plan version."""
        if isinstance(ev, Event) and ev.kind == "dispatch" and not forged and \
                ev.data["what"].startswith("robot1 "):
            forged.append(ev.data["action_id"])
            monitor.publish(monitor.keys.status("robot1"), Status(
                cell=cell.name, action_id=ev.data["action_id"], agent="robot1",
                plan_version=ev.plan_version + 1, state=ActionState.SUCCEEDED))

    monitor.subscribe(monitor.keys.events(), forge)
    with ScriptedTeam(network, cell, {"robot1": {1: "hang"}}):
        d = dispatcher(network, cell, tmp_path / "cell.journal")
        assert run(d) == "goal reached"
        d.close()
    (action_id,) = forged
    assert [(e.status, e.reason) for e in d.executed if e.action_id == action_id] == \
        [(ActionState.FAILED, "timeout")]
    assert [s["ignored"] for s in records(tmp_path, STATUS) if s["action_id"] == action_id
            and s["state"] == "succeeded"] == [True]
