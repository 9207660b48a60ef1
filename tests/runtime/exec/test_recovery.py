"""Recovery from the journal: a run interrupted with an action in flight is rebuilt, its
agents are asked about what was in flight, and the run ends without redoing anything."""

from __future__ import annotations

import re
import shutil
from collections import Counter
from pathlib import Path

import pytest

from runtime.bus.messages import ActionState, Knowledge, Order
from runtime.exec.dispatcher import Dispatcher, new_run_id
from runtime.exec.journal import DISPATCH, DONE, PLAN, Journal, JournalError, replay
from runtime.exec.knowledge import KnowledgeBase
from runtime.exec.run_state import RunState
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
        assert run(d, seconds=0.3) == "deadline reached"  # the rest is done well before
        d.close()
    return d


@pytest.fixture(scope="module")
def interrupted_once(tmp_path_factory) -> tuple[Path, Dispatcher]:
    """One interrupted run for the whole module (each run waits out its deadline)."""
    journal = tmp_path_factory.mktemp("interrupted") / "cell.journal"
    return journal, interrupted_run(journal)


@pytest.fixture
def interrupted(tmp_path, interrupted_once) -> tuple[Path, Dispatcher]:
    """The interrupted run's journal, copied for a test that writes to it, and the
    dispatcher that wrote it."""
    journal, before = interrupted_once
    copy = tmp_path / "cell.journal"
    shutil.copyfile(journal, copy)
    return copy, before


def fresh_kb() -> KnowledgeBase:
    cell = paper_cell()
    return KnowledgeBase(cell, initial_state(cell), goal_units(cell))


def test_a_journal_written_mid_run_restores_state_executed_and_in_flight(interrupted):
    journal, before = interrupted
    (hung,) = before.in_flight
    dispatched = {r["data"]["action_id"] for r in replay(journal) if r["kind"] == DISPATCH}
    done = {r["data"]["action_id"] for r in replay(journal) if r["kind"] == DONE}
    assert dispatched - done == {hung}
    kb = fresh_kb()
    history = RunState.replay(kb, replay(journal))
    assert kb.state == before.kb.state and kb.state != fresh_kb().state
    assert [(e.action_id, e.status, e.step.args) for e in history.executed] == \
        [(e.action_id, e.status, e.step.args) for e in before.executed]
    assert list(history.flights) == [hung]
    (flight,) = history.flights.values()
    # what its agent last said of it, as the live dispatcher heard it
    assert flight.step.agents == ("robot2",)
    assert flight.states == before.state.flights[hung].states == {"robot2": "running"}
    assert history.version == 1 and history.replans == []


@pytest.mark.parametrize("answer", ["unknown", "silent"])
def test_query_in_flight_fails_actions_unknown_to_the_agent(interrupted, answer):
    journal, before = interrupted
    hung = before.in_flight[0]
    network, kb = MemoryNetwork(), fresh_kb()
    with ScriptedTeam(network, kb.cell) as team:
        d = Dispatcher(kb, network.bus(kb.cell.name), Journal(journal), run_id=new_run_id(),
                       time_scale=0.0, state=RunState.replay(kb, replay(journal)))
        d.wait_for_agents(timeout=2.0)
        d.resume()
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


def test_a_restarted_dispatcher_neither_redoes_nor_forgets_an_action(interrupted):
    journal, before = interrupted
    hung = before.in_flight[0]
    network, kb = MemoryNetwork(), fresh_kb()
    with ScriptedTeam(network, kb.cell) as team:
        team["robot2"].remember(hung, 1, ActionState.SUCCEEDED)  # it finished meanwhile
        d = Dispatcher(kb, network.bus(kb.cell.name), Journal(journal), run_id=new_run_id(),
                       time_scale=0.0, state=RunState.replay(kb, replay(journal)))
        d.wait_for_agents(timeout=2.0)
        d.resume()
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
    history = RunState.replay(kb, replay(journal))
    assert kb.goal == d.kb.goal and len(kb.goal) == 2
    assert kb.state == d.kb.state and ("knows", "robot2", "base_pose_at_workspace") in kb.state
    # the knowledge and the order arrived together: one replan answered both
    assert history.replans == d.replans and history.version == d.version == 2
    detail = d.replans[0]["detail"]
    assert "(and 1 more: " in detail and "order" in detail and "knowledge" in detail
    assert history.flights == {} and len(history.executed) == len(d.executed)


def rewritten(journal: Path, out: Path, edit) -> list[dict]:
    """The journal's records as `edit` changes them, written anew with sound sequence numbers
    and checksums: what a buggy writer (not a damaged disk) would leave."""
    j = Journal(out)
    for rec in edit(replay(journal)):
        j.append(rec["kind"], rec["data"])
    j.close()
    return replay(out)


def first_of(records: list[dict], kind: str, what: str) -> int:
    """The first record of `kind` for one of robot1's `what` actions."""
    return next(i for i, r in enumerate(records) if r["kind"] == kind
                and r["data"]["action"] == what and r["data"]["agents"] == ["robot1"])


@pytest.mark.parametrize("edit, problem", [
    (lambda rs: [r for r in rs if r["kind"] != DISPATCH or r["data"]["action"] != "pick"],
     r"(a status for|done) \S+-v1s\d+(, which is not in flight| without its dispatch)"),
    (lambda rs: rs + [r for r in rs if r["kind"] == DONE][:1],
     r"done \S+ a second time"),
    (lambda rs: [moved_first(r) if i == first_of(rs, DONE, "pick") else r
                 for i, r in enumerate(rs)],
     r"done \S+ says robot1 moves storage_1 -> workspace along path_1 carrying base, but "
     r"robot1 picks \S+ \(base\) at storage_1 was dispatched"),
    (lambda rs: [moved_first(r) if i in (first_of(rs, DISPATCH, "pick"), first_of(rs, DONE, "pick"))
                 else r for i, r in enumerate(rs)],
     r"robot1 moves storage_1 -> workspace along path_1 carrying base\) succeeded, but its "
     r"preconditions do not hold: carries robot1 base"),
    (lambda rs: [failed(r) if i == last_success(rs) else r for i, r in enumerate(rs)],
     r"done \S+ failed, though each of its agents had said it succeeded"),
])
def test_a_journal_that_does_not_prove_its_state_is_refused(tmp_path, interrupted, edit,
                                                           problem):
    bad = rewritten(interrupted[0], tmp_path / "bad.journal", edit)
    with pytest.raises(JournalError, match=problem) as err:
        RunState.replay(fresh_kb(), bad, "bad.journal")
    assert re.match(r"bad\.journal:(\d+): seq \1: ", str(err.value))


def test_what_agents_said_before_a_restart_is_set_aside(tmp_path, interrupted):
    """An action whose agents all said it succeeded, its `done` not yet written when the
    daemon died, may fail after the restart (its agents, asked again, do not answer)."""
    def edit(rs: list[dict]) -> list[dict]:
        i = last_success(rs)
        resume = {"kind": "resume", "data": {"run_id": "r1", "host": "h", "pid": 1}}
        return [*rs[:i], resume, failed(rs[i]), *rs[i + 1:]]

    state = RunState.replay(fresh_kb(), rewritten(interrupted[0], tmp_path / "ok.journal", edit),
                            "ok.journal")
    assert [e.status for e in state.executed].count(ActionState.FAILED) == 1


def last_success(records: list[dict]) -> int:
    return max(i for i, r in enumerate(records)
               if r["kind"] == DONE and r["data"]["result"] == "succeeded")


def failed(done: dict) -> dict:
    return {**done, "data": {**done["data"], "result": "failed", "reason": NOT_KNOWN}}


def moved_first(done: dict) -> dict:
    """robot1's first result, claiming it moved with the base it has not picked yet."""
    data = {**done["data"], "action": "move",
            "args": ["robot1", "base", "path_1", "storage_1", "workspace"]}
    return {**done, "data": data}
