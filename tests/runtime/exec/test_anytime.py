"""Anytime replanning with the real planner: a better plan from the same start replaces the
rest of the adopted one only where the steps already dispatched allow it, the background
search ends with its planner processes when cancelled, and every plan version's status is the
same in the report, the journal and the events."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from agents.sim import Fault
from agents.team import start_team, stop_team
from runtime.cell.loader import load_cell
from runtime.cli.journal import verdict
from runtime.exec.anytime import Background, Problem, QuickJob
from runtime.exec.daemon import Daemon, RunOptions
from runtime.exec.dispatcher import Dispatcher, new_run_id
from runtime.exec.journal import PLAN, PROOF, Journal, replay
from runtime.exec.knowledge import KnowledgeBase
from runtime.exec.replan import Improvement, improvement, valid_from
from runtime.exec.run_state import RunState
from runtime.planning import solve as solving
from runtime.planning.plan import cost_place
from runtime.planning.solve import gap_closed, solve
from runtime.signals import Shutdown
from tests.runtime.exec.scripted import EventLog, ScriptedTeam, paper_cell
from tests.support.memory_bus import MemoryNetwork
from tests.support.processes import REPO, wait_until

FIVE_AGENTS = REPO / "domains" / "five_agents"


def plans(kb: KnowledgeBase):
    """The optimal plan, and a dearer one (its first step's place banned), from the start."""
    best = solve(kb.cell, kb.state, kb.goal, time_limit=30)
    banned = frozenset({cost_place(best.steps[0])})
    dearer = solve(kb.cell, kb.state, kb.goal, time_limit=30, banned=banned)
    assert best.optimal and dearer.total_cost > best.total_cost + 1e-6
    return best, dearer


def test_a_better_plan_replaces_the_rest_only_if_it_holds_what_was_dispatched():
    cell = paper_cell()
    kb = KnowledgeBase.at_start(cell, 1)
    best, dearer = plans(kb)
    assert valid_from(kb, kb.state, dearer.steps)  # valid without the ban too
    # nothing dispatched yet: all of the better plan
    found = improvement(kb, kb.state, best, [], dearer.steps)
    assert isinstance(found, Improvement) and found.cost == pytest.approx(best.total_cost)
    assert [(s.action, s.args) for s in found.steps] == [(s.action, s.args) for s in best.steps]
    # a step both plans share has left: the rest of the better plan, from where it leaves us
    shared = next(s for s in dearer.steps if (s.action, s.args) in
                  {(b.action, b.args) for b in best.steps})
    kb2 = KnowledgeBase.at_start(cell, 1)
    kb2.apply(shared)
    rest = [s for s in dearer.steps if s is not shared]
    found = improvement(kb2, kb2.state, best, [shared], rest)
    assert isinstance(found, Improvement)
    assert found.cost == pytest.approx(best.total_cost - shared.cost)
    assert found.lower_bound == pytest.approx(best.lower_bound - shared.cost)
    # a dispatched step the better plan does not have: it cannot be used
    own = next(s for s in dearer.steps if (s.action, s.args) not in
               {(b.action, b.args) for b in best.steps})
    assert "not in the better plan" in improvement(kb, kb.state, best, [own], dearer.steps)
    # and it must be cheaper than what remains
    assert "not cheaper" in improvement(kb, kb.state, dearer, [], best.steps)


def test_the_quick_plan_is_the_planners_within_its_budget_and_the_background_proves_it():
    cell = paper_cell()
    kb = KnowledgeBase.at_start(cell, 2)
    problem = Problem.of(kb, kb.state, frozenset())
    job = QuickJob(problem, None, planner="fd-opt", quick=1.0, full=30.0,
                   keep_if_no_worse=False)
    assert job.wait(60) and job.decision.plan is not None
    background = Background(problem, planner="fd-opt", time_limit=30.0, plan_version=1)
    assert background.wait(60), "the background search answers within its budget"
    plan = background.outcome.plan
    assert plan is not None and plan.total_cost == pytest.approx(job.decision.plan.total_cost)
    assert plan.optimal == gap_closed(plan.total_cost, plan.lower_bound)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(") ")[1][0] != "Z"
    except OSError:
        return False


def _descendants(pid: int) -> set[int]:
    found, todo = set(), [pid]
    while todo:
        for path in Path(f"/proc/{todo.pop()}/task").glob("*/children"):
            try:
                kids = {int(p) for p in path.read_text().split()}
            except OSError:
                continue
            todo += list(kids - found)
            found |= kids
    return found


@pytest.mark.slow
def test_a_cancelled_background_search_ends_with_its_planners():
    cell = load_cell(FIVE_AGENTS)
    kb = KnowledgeBase.at_start(cell, 1)
    # monolithic A* on this cell takes far longer than the wait below
    background = Background(Problem.of(kb, kb.state, frozenset()), planner="fd-mono",
                            time_limit=60.0, plan_version=1)
    wait_until(lambda: any(_alive(p) for p in _descendants(background.pid)), 30,
               "a planner process under the background search")
    planners = _descendants(background.pid)
    began = time.monotonic()
    background.cancel(wait=5.0)
    wait_until(lambda: not _alive(background.pid), 5, "the search process to end")
    wait_until(lambda: not any(_alive(p) for p in planners), 5, "its planners to end")
    assert time.monotonic() - began < 5
    assert background.wait(5) and background.outcome.plan is None
    assert os.getpid() not in planners


@pytest.mark.slow
def test_every_plan_versions_status_agrees_in_report_journal_and_events(tmp_path):
    """The three-robot cell, a failure injected: each version's proof status is recorded
    once in the journal (plan, then proof records), and the report and the events say the
    same; a better plan found in the background starts a version of its own."""
    cell = load_cell(FIVE_AGENTS)
    network, journal = MemoryNetwork(), tmp_path / "cell.journal"
    log = EventLog(network.bus(cell.name))
    daemon = Daemon(cell, RunOptions(time_scale=0.05, journal=journal, quick_limit=0.5,
                                     time_limit=15.0))
    team: list = []
    try:
        daemon.attach(network.bus(cell.name))
        team = start_team(cell, network.bus(cell.name), faults={"arm_mid": [Fault("fail", 1)]},
                          journal_dir=tmp_path / "agents")
        report = daemon.run_until(Shutdown())
    finally:
        stop_team(team)
        daemon.close()
    assert report.goal_reached, report.reason
    history = report.plan_history
    assert [v["version"] for v in history] == list(range(1, report.plan_versions + 1))
    assert history[0]["trigger"] == "start" and "failure" in [v["trigger"] for v in history]
    for v in history:
        assert v["lower_bound"] is None or v["lower_bound"] <= v["cost"] + 1e-6
        assert not v["proven"] or gap_closed(v["cost"], v["lower_bound"])
    # the journal rebuilds the same statuses, and its plan records are the plan events
    kb = KnowledgeBase.at_start(cell, 1)
    assert RunState.replay(kb, replay(journal)).versions == history
    assert verdict(journal)["sound"], verdict(journal)["problems"]
    planned = [r["data"] for r in replay(journal) if r["kind"] == PLAN]
    assert [(p["cost"], p["proven"]) for p in planned] == [
        (e["cost"], e["proven"]) for e in log.of("plan")]
    for proof in (r["data"] for r in replay(journal) if r["kind"] == PROOF):
        if proof["outcome"] == "improved":
            after = history[proof["plan_version"]]  # the version it started
            assert after["trigger"] == "improved" and after["cost_before"] > after["cost"]
    replans = [e for e in log.of("replan") if e["outcome"] == "adopted"]
    assert all({"cost_before", "cost_after", "proven", "lower_bound"} <= set(e) for e in replans)


@pytest.mark.slow
def test_the_loop_goes_on_ticking_while_a_plan_is_made(tmp_path):
    """`on_tick` is a watchdog's ping: planning (here the three-robot cell's first plan, which
    takes the planner a second or more) must not hold it up."""
    cell = load_cell(FIVE_AGENTS)
    network = MemoryNetwork()
    ticks: list[float] = []
    solving._SOLVED.clear()  # the planner's cache would make this plan instant
    with ScriptedTeam(network, cell):
        kb = KnowledgeBase.at_start(cell, 1)
        d = Dispatcher(kb, network.bus(cell.name), Journal(tmp_path / "cell.journal"),
                       run_id=new_run_id(), time_scale=0.0, time_limit=5.0,
                       on_tick=lambda: ticks.append(time.monotonic()))
        d.wait_for_agents(timeout=2.0)
        before = len(ticks)
        began = time.monotonic()
        d.first_plan()
        planned = time.monotonic() - began
        d.close()
    during = [began, *ticks[before:]]
    gaps = [b - a for a, b in zip(during, during[1:])]
    assert d.version == 1 and len(during) - 1 >= planned / 0.5
    # the contract is a tick at least every 0.5 s; twice that leaves room for a loaded machine
    assert max(gaps) < 1.0, gaps
