"""The chaos suite: the multi-process topology of the README on loopback (`shopfloor
router`, `shopfloor run`, `shopfloor sim-agents`), one fault class per test, every moment
drawn from a seeded `random.Random`, every process killed by pid when the test ends
(lab/chaos.py). Each run must end with the goal reached, or with a clean refusal
naming the fault, and every plan step physically executed exactly once, counted from the
agents' own journals, never from the daemon's.

`benchmarks/chaos.py` runs the same scenarios with more seeds and tabulates them.
"""

from __future__ import annotations

import json
import random
import signal
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from agents.journal import journal_file
from lab.chaos import (
    KNOWLEDGE_FAULTS,
    MUTATIONS,
    Cluster,
    Result,
    agents_restarts,
    bad_message_run,
    daemon_kills,
    fresh_run,
    journal_mutation,
    knowledge_run,
    rolled_back_tail,
    router_down,
    two_daemons,
)
from runtime.exec.journal import DONE, PLAN, REJECTED, START, STATUS

pytestmark = [pytest.mark.slow, pytest.mark.chaos]
SEED = 20240611  # one base seed; each test offsets it, so every run can be replayed


def check(result: Result, tmp: Path) -> None:
    """The verdict holds: a failure shows what went wrong and where the logs are."""
    v = result.verdict
    assert not v.problems, (f"{result.scenario} (seed {result.seed}), logs in {tmp}:\n"
                            + "\n".join(v.problems) + "\nnotes: " + "; ".join(result.notes))
    assert v.goal_reached and v.executed > 0 and v.exactly_once


def cluster(tmp_path: Path, topology: str = "router", **kw: Any) -> Cluster:
    return Cluster(tmp_path / "cluster", topology=topology, **kw)


def play(c: Cluster, scenario: Callable[..., Result], offset: int, *args: Any) -> Result:
    """Run a scenario with the seed SEED + offset."""
    result = scenario(c, random.Random(SEED + offset), *args)
    result.seed = SEED + offset
    return result


@pytest.mark.parametrize("topology", ["router", "peer"])
def test_daemon_killed_at_ten_random_moments_and_resumed(tmp_path, topology) -> None:
    with cluster(tmp_path, topology, cycles=3, time_scale=0.05) as c:
        result = play(c, daemon_kills, 1, 10)
        starts = [r for r in c.records() if r["kind"] == START]
    check(result, tmp_path)
    assert result.faults >= 10, result.notes
    assert len(starts) == 1, "every restart resumed the one run"
    mid_run = [n for n in result.notes if n.startswith("killed with") and
               not n.startswith("killed with 0 done")]
    assert len(mid_run) >= 3, f"too few kills while actions ran: {result.notes}"


@pytest.mark.parametrize("sig, topology", [(signal.SIGKILL, "router"),
                                           (signal.SIGKILL, "peer"),
                                           (signal.SIGTERM, "router")])
def test_agents_process_restarted_at_once(tmp_path, sig, topology) -> None:
    with cluster(tmp_path, topology, cycles=2) as c:
        result = play(c, agents_restarts, 2, sig, 3)
        failed = [r["data"] for r in c.records()
                  if r["kind"] == STATUS and r["data"].get("state") == "failed"]
    check(result, tmp_path)
    assert result.faults == 3
    # A restart is not the agent's failure: nothing it was doing is banned or held against it.
    assert all(d.get("interrupted") for d in failed), failed
    # A blip, not a loss: each new process was up before the daemon's heartbeat timeout.
    # How long it took (about half a second here) is the machine's start-up time.
    silence = c.cell.execution.heartbeat_timeout
    assert max(result.downtime_s) < silence, f"agents were away {result.downtime_s} s"


@pytest.mark.parametrize("seconds", [1.0, 5.0])
def test_router_down_and_back_on_the_same_port(tmp_path, seconds) -> None:
    with cluster(tmp_path, cycles=2) as c:
        result = play(c, router_down, 3, seconds)
    check(result, tmp_path)
    assert result.downtime_s[0] >= seconds


def test_every_class_of_bad_message(tmp_path) -> None:
    with cluster(tmp_path, cycles=2) as c:
        result = play(c, bad_message_run, 4)
        refused = [r for r in c.records() if r["kind"] == REJECTED]
        agents_up = c.agents is not None and c.agents.alive
    check(result, tmp_path)
    assert result.faults > 10_000 and agents_up, result.notes
    assert refused, "the daemon journaled none of the messages it refused"


@pytest.mark.parametrize("kind", KNOWLEDGE_FAULTS)
def test_hostile_knowledge_and_orders_reach_the_daemon_and_change_nothing(tmp_path,
                                                                          kind) -> None:
    with cluster(tmp_path) as c:
        result = play(c, knowledge_run, 5, kind)
        plans = [r for r in c.records() if r["kind"] == PLAN]
    check(result, tmp_path)
    if kind == "knowledge toggle flood":
        # 4,000 changes, but replans coalesce: a handful of plans, not thousands.
        assert len(plans) <= 10, f"{len(plans)} plans for one flood"
    elif kind == "order with count 100000":
        assert "100000" in result.end.log and "refused order" in result.end.log
    else:
        assert "refused knowledge" in result.end.log


def test_a_fresh_run_against_agents_that_stayed_up_executes_every_step(tmp_path) -> None:
    with cluster(tmp_path) as c:
        result = play(c, fresh_run, 6)
        runs = [next(r["data"]["run_id"] for r in c.records(j) if r["kind"] == START)
                for j in (c.tmp / "first.journal", c.journal)]
        counted = {r["data"]["action_id"] for r in c.records() if r["kind"] == DONE
                   and r["data"]["result"] == "succeeded"}
        second = {e["action_id"] for e in c.executions() if e["result"] == "succeeded"
                  and e["action_id"].startswith(f"{runs[1]}-")}
    check(result, tmp_path)
    assert len(set(runs)) == 2, "two runs, two run ids"
    assert counted and second == counted, "the second run's steps were executed, not replayed"


def test_a_second_daemon_for_the_cell_is_refused_naming_the_first(tmp_path) -> None:
    with cluster(tmp_path, cycles=3, time_scale=0.05) as c:
        result = play(c, two_daemons, 7)
    check(result, tmp_path)


# Damage that a valid seq and checksum hide is refused by its meaning: a success deleted or
# flipped that a later one builds on, and the last success flipped to a failure (its agents'
# statuses, journaled, said it succeeded).
@pytest.mark.parametrize("reseal", [False, True], ids=["edited", "resealed"])
@pytest.mark.parametrize("how", MUTATIONS)
def test_a_damaged_journal_is_refused_on_resume(tmp_path, how, reseal) -> None:
    with cluster(tmp_path) as c:
        result = play(c, journal_mutation, 8, how, reseal)
    assert not result.verdict.problems, "\n".join(result.verdict.problems + result.notes)


@pytest.mark.parametrize("seed", [3, 11])
def test_a_journal_tail_lost_is_taken_up_from_the_agents_records(tmp_path, seed) -> None:
    with cluster(tmp_path) as c:
        result = play(c, rolled_back_tail, seed)
    check(result, tmp_path)
    assert not result.verdict.twice and not result.verdict.lost


def test_the_verdict_sees_what_the_daemon_did_not(tmp_path) -> None:
    """The harness's own check: a clean run passes; the same run with an agent journal
    showing one success undone, or one extra execution, fails."""
    with cluster(tmp_path) as c:
        c.start()
        end = c.finish(c.daemon())
        c.close()
        assert c.verdict(end).problems == []
        path = journal_file(c.agent_dir, c.cell.name, "robot1")
        clean = path.read_text()
        lines = clean.splitlines()
        ended = next(i for i, line in enumerate(lines) if '"result":"succeeded"' in line)
        lines[ended] = lines[ended].replace('"result":"succeeded"', '"result":"failed"')
        path.write_text("\n".join(lines) + "\n")
        undone = c.verdict(end)
        extra = {"event": "accept", "action_id": "ghost-v1s0", "agent": "robot1",
                 "action": "pick", "args": ["robot1"], "agents": ["robot1"], "role": "lead",
                 "plan_version": 1, "stamp": 1.0}
        path.write_text(clean + "\n".join(json.dumps(r) for r in (
            extra, {"event": "start", "action_id": "ghost-v1s0", "stamp": 2.0},
            {"event": "end", "action_id": "ghost-v1s0", "result": "succeeded", "reason": None,
             "learned": [], "stamp": 3.0})) + "\n")
        behind = c.verdict(end)
    assert len(undone.lost) == 1 and not undone.twice and not undone.exactly_once
    assert behind.twice == ["ghost-v1s0"] and not behind.lost
