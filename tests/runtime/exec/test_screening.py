"""No message can crash, hang or poison the dispatcher: impostors and bad content are refused
before anything is journaled, floods are journaled within a budget, a handler's exception is
one refused message, and events that arrive together are planned for once. In-process, on
the memory bus, with Fast Downward."""

from __future__ import annotations

import json

from runtime.bus.messages import ActionState, Event, Knowledge, Order, Status
from runtime.exec.journal import KNOWLEDGE, REJECTED, REPLAN, STATUS, replay
from runtime.exec.knowledge import KnowledgeBase
from runtime.exec.run_state import RunState
from runtime.exec.screening import PER_MINUTE
from runtime.planning.task import goal_units, initial_state
from tests.runtime.exec.scripted import EventLog, ScriptedTeam, dispatcher, finish, paper_cell, start
from tests.support.memory_bus import MemoryNetwork

GOAL_AT = "storage_3"


def records(journal, kind: str) -> list[dict]:
    return [r["data"] for r in replay(journal) if r["kind"] == kind]


def burst(tmp_path, send, cell=None) -> tuple:
    """Run the paper cell to its goal, calling `send(monitor, dispatcher)` right after the
    first plan; returns the dispatcher, its journal and its last snapshot."""
    network, cell = MemoryNetwork(), cell or paper_cell()
    journal = tmp_path / "cell.journal"
    monitor = network.bus(cell.name)
    with ScriptedTeam(network, cell):
        d = dispatcher(network, cell, journal)
        start(d)
        send(monitor, d)
        assert finish(d) == "goal reached"
        snapshot = d.snapshot()
        d.close()
    return d, journal, snapshot


def test_a_status_from_an_agent_the_action_was_not_sent_to_is_a_security_event(tmp_path):
    network, cell = MemoryNetwork(), paper_cell()
    journal = tmp_path / "cell.journal"
    monitor = network.bus(cell.name)
    log = EventLog(monitor)
    forged: list[str] = []

    def forge(ev: Event) -> None:
        """As robot2, on robot2's own key, claim robot1's first action failed; then put the
        same claim on robot1's key (the bus refuses that one itself)."""
        if ev.kind != "dispatch" or forged or not ev.data["what"].startswith("robot1 "):
            return
        forged.append(ev.data["action_id"])
        claim = Status(cell=cell.name, action_id=ev.data["action_id"], agent="robot2",
                       plan_version=ev.plan_version, state=ActionState.FAILED, reason="forged")
        monitor.publish(monitor.keys.status("robot2"), claim)
        monitor.put_raw(monitor.keys.status("robot1"), claim.to_json())

    monitor.subscribe(monitor.keys.events(), forge)
    with ScriptedTeam(network, cell):
        d = dispatcher(network, cell, journal)
        start(d)
        assert finish(d) == "goal reached"
        snapshot = d.snapshot()
        d.close()
    (action_id,) = forged
    assert all(e.status == ActionState.SUCCEEDED for e in d.executed), "the forgery changed nothing"
    assert d.replans == []
    refused = records(journal, REJECTED)
    assert [(r["security"], r["agent"], r["action_id"]) for r in refused] == [
        (True, "robot2", action_id), (True, None, None)]
    assert refused[0]["reason"] == f"status for {action_id} from robot2, but it was " \
        "dispatched to robot1"
    assert "on the key of 'robot1'" in refused[1]["reason"]
    assert refused[1]["key"] == monitor.keys.status("robot1")
    assert all("forged" not in json.dumps(r) for r in refused), "never the payload"
    assert snapshot["rejected"]["count"] == 2 and snapshot["rejected"]["security"] == 2
    assert [e["security"] for e in log.of("rejected")] == [True, True]
    assert not any(s["reason"] == "forged" for s in records(journal, STATUS))


def test_knowledge_and_orders_the_cell_does_not_allow_are_refused_before_journaling(tmp_path):
    orders = (4, 0, 3, 3)  # over one order's cap; nothing; 1 open + 3 fits; then 7 would be open
    logs: list[EventLog] = []

    def send(monitor, _d) -> None:
        logs.append(EventLog(monitor))
        for agent, item in (("robot2", "the_moon_pose"), ("robot9", "base_pose_at_workspace")):
            monitor.publish(monitor.keys.knowledge(agent), Knowledge(
                cell=monitor.cell, agent=agent, item=item, known=True, source="anyone"))
        for count in orders:
            monitor.publish(monitor.keys.order(), Order(cell=monitor.cell, goal=[
                {"kind": "finished_part", "at": GOAL_AT, "count": count}]))

    d, journal, _ = burst(tmp_path, send, paper_cell(max_order_count=3, max_open_goals=4))
    assert records(journal, KNOWLEDGE) == [] and len(d.kb.goal) == 4
    reasons = [r["reason"] for r in records(journal, REJECTED)]
    assert reasons == [
        "knowledge of 'the_moon_pose', an item no agent of the cell knows or requires",
        "knowledge for 'robot9', not an agent of the cell",
        "4 goal units in one order, over the cell's cap of 3 (execution.max_order_count)",
        "the order asks for nothing",
        "3 more goal units on top of 4 open would pass the cell's cap of 4 "
        "(execution.max_open_goals)"]
    assert [r["security"] for r in records(journal, REJECTED)] == [False, True, False, False,
                                                                  False]
    assert [e["reason"] for e in logs[0].of("order_rejected")] == reasons[2:]
    assert [r["trigger"] for r in d.replans] == ["order"]


def test_a_flood_of_garbage_is_journaled_within_its_budget_and_the_run_goes_on(tmp_path):
    def flood(monitor, _d) -> None:
        for i in range(10_000):
            monitor.put_raw(monitor.keys.status("robot1"), b'{"not": "a message", "i": %d}' % i)

    d, journal, snapshot = burst(tmp_path, flood)
    refused = records(journal, REJECTED)
    assert len(refused) == PER_MINUTE + 1, "the budget, then one count of the rest"
    assert refused[-1]["left_out"] == 10_000 - PER_MINUTE
    assert snapshot["rejected"]["count"] == 10_000 and len(snapshot["rejected"]["last"]) == 5
    assert d.kb.goal_reached()


def test_an_exception_in_a_handler_is_one_refused_message(tmp_path):
    _, journal, _ = burst(tmp_path, lambda _monitor, d: d._events.put(
        Status.__new__(Status)))  # a status without fields: its handler raises
    (refused,) = records(journal, REJECTED)
    assert refused["reason"].startswith("AttributeError while handling it: ")
    assert refused["security"] is False


def test_knowledge_toggled_4000_times_at_once_makes_a_few_replans_and_resumes(tmp_path):
    def toggle(monitor, _d) -> None:
        with monitor.network.held():  # all 4,000 reach the daemon's queue together
            for i in range(4000):  # ends with "known": the cooperation is no longer needed
                monitor.publish(monitor.keys.knowledge("robot2"), Knowledge(
                    cell=monitor.cell, agent="robot2", item="base_pose_at_workspace",
                    known=i % 2 == 1, source="flapping sensor"))

    d, journal, _ = burst(tmp_path, toggle)
    replans = records(journal, REPLAN)
    # The daemon handles queued events for at most BATCH_SECONDS, then replans once for all
    # of them; what comes meanwhile waits for that plan. So a few replans, each taking in
    # many changes: how many replans depends on the machine's speed, not on the messages.
    assert len(replans) <= 10, replans
    # journaled compactly: one record per batch, its last word and how many updates it sums
    knowledge = records(journal, KNOWLEDGE)
    assert len(knowledge) <= 20 and sum(k.get("updates", 1) for k in knowledge) == 4000
    assert not any(e.step.action == "cooperate" for e in d.executed)
    cell = d.kb.cell
    kb = KnowledgeBase(cell, initial_state(cell), goal_units(cell))
    RunState.replay(kb, replay(journal))  # a journal full of such messages still resumes
    assert kb.state == d.kb.state
