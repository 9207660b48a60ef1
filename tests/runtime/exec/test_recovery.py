"""Recovery from the journal: a run interrupted with an action in flight is rebuilt, its
agents are asked about what was in flight, and the run ends without redoing anything."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest

from runtime.bus.messages import ActionState, Knowledge, Order
from runtime.exec.dispatcher import Dispatcher
from runtime.exec.journal import DISPATCH, DONE, PLAN, Journal, replay
from runtime.exec.knowledge import KnowledgeBase
from runtime.exec.recovery import restore
from runtime.planning.task import goal_units, initial_state
from tests.runtime.exec.scripted import ScriptedTeam, dispatcher, finish, paper_cell, run, start
from tests.support.memory_bus import MemoryNetwork

NOT_KNOWN = "not known to its agent after restart"


def interrupted_run(journal: Path) -> Dispatcher:
    """A run stopped while robot2's first command hangs: what needs robot2 is still pending,
    its command in flight, everything else done."""
    network, cell = MemoryNetwork(), paper_cell()
    with ScriptedTeam(network, cell, {"robot2": {1: "hang"}}):
        d = dispatcher(network, cell, journal)
        assert run(d, seconds=0.8) == "deadline reached"
        d.close()
    return d


def fresh_kb() -> KnowledgeBase:
    cell = paper_cell()
    return KnowledgeBase(cell, initial_state(cell), goal_units(cell))


def test_a_journal_written_mid_run_restores_state_executed_and_in_flight(tmp_path):
    journal = tmp_path / "cell.journal"
    before = interrupted_run(journal)
    (hung,) = before.in_flight
    dispatched = {r["data"]["action_id"] for r in replay(journal) if r["kind"] == DISPATCH}
    done = {r["data"]["action_id"] for r in replay(journal) if r["kind"] == DONE}
    assert dispatched - done == {hung}
    kb = fresh_kb()
    history = restore(kb, replay(journal))
    assert kb.state == before.kb.state and kb.state != fresh_kb().state
    assert [(e.action_id, e.status, e.step.args) for e in history.executed] == \
        [(e.action_id, e.status, e.step.args) for e in before.executed]
    assert [f.action_id for f in history.in_flight] == [hung]
    (flight,) = history.in_flight
    assert flight.step.agents == ("robot2",) and flight.states == {"robot2": None}
    assert history.version == 1 and history.replans == []


@pytest.mark.parametrize("answer", ["unknown", "silent"])
def test_query_in_flight_fails_actions_unknown_to_the_agent(tmp_path, answer):
    journal = tmp_path / "cell.journal"
    hung = interrupted_run(journal).in_flight[0]
    network, kb = MemoryNetwork(), fresh_kb()
    with ScriptedTeam(network, kb.cell) as team:
        d = Dispatcher(kb, network.bus(kb.cell.name), Journal(journal), time_scale=0.0)
        d.wait_for_agents(timeout=2.0)
        d.resume(restore(kb, replay(journal)))
        state = kb.state
        team["robot2"].alive = answer != "silent"
        d.query_in_flight(timeout=0.3)
        d.close()
    assert d.in_flight == []
    assert (d.executed[-1].action_id, d.executed[-1].status, d.executed[-1].reason) == \
        (hung, ActionState.FAILED, NOT_KNOWN)
    assert kb.state == state  # a failed action has no effect
    if answer == "unknown":
        assert [(q.action_id, q.plan_version) for q in team["robot2"].queries] == [(hung, 1)]


def test_a_restarted_dispatcher_neither_redoes_nor_forgets_an_action(tmp_path):
    journal = tmp_path / "cell.journal"
    before = interrupted_run(journal)
    hung = before.in_flight[0]
    network, kb = MemoryNetwork(), fresh_kb()
    with ScriptedTeam(network, kb.cell) as team:
        team["robot2"].remember(hung, 1, ActionState.SUCCEEDED)  # it finished meanwhile
        d = Dispatcher(kb, network.bus(kb.cell.name), Journal(journal), time_scale=0.0)
        d.wait_for_agents(timeout=2.0)
        d.resume(restore(kb, replay(journal)))
        d.query_in_flight(timeout=1.0)
        assert d.in_flight == [] and d.executed[-1].action_id == hung
        assert d.executed[-1].status == ActionState.SUCCEEDED
        d.replan("resume", "restart with 0 actions still running")
        assert finish(d) == "goal reached"
        d.close()
    assert [r["trigger"] for r in d.replans] == ["resume"] and d.version == 2
    records = replay(journal)
    done = Counter(r["data"]["action_id"] for r in records if r["kind"] == DONE)
    assert set(done.values()) == {1}
    assert {e.action_id for e in before.executed} | {hung} <= set(done)
    # Nothing redone: what succeeded costs exactly the first plan.
    first = next(r["data"] for r in records if r["kind"] == PLAN)
    succeeded = [e for e in d.executed if e.status == ActionState.SUCCEEDED]
    assert sum(e.step.cost for e in succeeded) == pytest.approx(first["cost"])
    assert kb.goal_reached()


def test_knowledge_and_orders_are_replayed_from_the_journal(tmp_path):
    journal = tmp_path / "cell.journal"
    network, cell = MemoryNetwork(), paper_cell()
    monitor = network.bus(cell.name)
    with ScriptedTeam(network, cell):
        d = dispatcher(network, cell, journal)
        start(d)
        monitor.publish(monitor.keys.knowledge("robot2"), Knowledge(
            cell=cell.name, agent="robot2", item="base_pose_at_workspace", known=True,
            source="calibration"))
        monitor.publish(monitor.keys.order(), Order(cell=cell.name, goal=[
            {"kind": "finished_part", "at": "storage_3", "count": 1}]))
        assert finish(d) == "goal reached"
        d.close()
    kb = fresh_kb()
    history = restore(kb, replay(journal))
    assert kb.goal == d.kb.goal and len(kb.goal) == 2
    assert kb.state == d.kb.state and ("knows", "robot2", "base_pose_at_workspace") in kb.state
    assert history.replans == d.replans and history.version == d.version == 3
    assert history.in_flight == [] and len(history.executed) == len(d.executed)
