"""The daemon's own check of a worker's finish: forged, replayed, early, foreign and late
finishes are refused and nothing is applied; `journal check` finds a finish without its
evidence. The paper cell planned by Fast Downward, its agents scripted on the memory bus;
the honest worker finishes through the real FinishGate, so each attack differs from an
accepted finish in one thing only."""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import pytest

from runtime.bus.messages import ActionState, Command, Event, Status
from runtime.exec import journal as J
from runtime.exec.finish import LATE_FINISH, journal_problems
from tests.runtime.exec.scripted import Said, ScriptedTeam, dispatcher, paper_cell, run
from tests.support.memory_bus import MemoryNetwork


def forging(answer: Callable[..., None], how: str) -> Callable[..., None]:
    """The worker's key in other hands: each success sent through `answer` (a scripted
    worker's, which finishes honestly) is forged as `how` says."""
    first: list[dict[str, Any] | None] = []

    def forged(cmd: Command, state: ActionState, reason: str | None = None,
               learned: list | None = None, evidence: dict | None = None) -> None:
        if state == ActionState.SUCCEEDED:
            first.append(evidence)
            evidence = dict(evidence or {})
            if how == "no evidence":
                evidence = None
            elif how == "another nonce":
                evidence["nonce"] = "0123456789abcdef"
            elif how == "another identity":
                evidence["identity"] = "robot1"
            elif how == "before the delivery":
                evidence["answered"] = evidence["delivered"] - 5.0
            elif how == "replayed":
                evidence = first[0]  # the first order's finish, sent again for each later one
        answer(cmd, state, reason, learned, evidence)

    return forged


def forged_run(tmp_path, how: str):
    network = MemoryNetwork()
    cell = paper_cell(heartbeat_timeout=0.1, human_timeout=0.3)
    said = Said()
    with ScriptedTeam(network, cell) as team:
        worker = team["worker"]
        worker._answer = forging(worker._answer, how)
        d = dispatcher(network, cell, tmp_path / "cell.journal")
        d._say = said
        run(d, 5.0)
        d.close()
    return d, said, tmp_path / "cell.journal"


@pytest.mark.parametrize("how", ["no evidence", "another nonce", "another identity",
                                 "before the delivery"])
def test_a_forged_finish_is_refused_and_nothing_is_applied(tmp_path, how):
    d, said, journal = forged_run(tmp_path, how)
    assert not [e for e in d.executed if "worker" in e.step.agents
                and e.status == ActionState.SUCCEEDED]
    refused = [r["data"] for r in J.replay(journal) if r["kind"] == J.REJECTED
               and "finish refused" in r["data"].get("reason", "")]
    assert refused and all(r["agent"] == "worker" and r["security"] for r in refused)
    assert any("worker's finish of" in line and "NOT taken" in line for line in said)
    assert journal_problems(d.kb.cell, J.replay(journal), "j") == []


def test_the_same_finish_replayed_for_a_later_order_is_refused(tmp_path):
    d, said, journal = forged_run(tmp_path, "replayed")
    worker_done = [e for e in d.executed if "worker" in e.step.agents
                   and e.status == ActionState.SUCCEEDED]
    assert len(worker_done) == 1  # the first order's own finish counted, and only that
    assert any("but the order delivered is" in line for line in said)


def test_an_honest_workers_finishes_carry_their_evidence_into_the_journal(tmp_path):
    network, cell = MemoryNetwork(), paper_cell()
    with ScriptedTeam(network, cell):
        d = dispatcher(network, cell, tmp_path / "cell.journal")
        assert run(d) == "goal reached"
        d.close()
    journal = tmp_path / "cell.journal"
    records = J.replay(journal)
    finishes = [r["data"] for r in records if r["kind"] == J.STATUS
                and r["data"]["agent"] == "worker" and r["data"]["state"] == "succeeded"]
    assert finishes and all(f["evidence"]["identity"] == "worker" for f in finishes)
    nonces = [f["evidence"]["nonce"] for f in finishes]
    assert len(set(nonces)) == len(nonces)
    assert journal_problems(cell, records, "j") == []

    # the journal rewritten without one finish's evidence (checksums made good again)
    lines, cut = journal.read_bytes().splitlines(keepends=True), None
    for i, line in enumerate(lines):
        rec = json.loads(line)
        if rec["kind"] == J.STATUS and rec["data"].get("evidence", {}).get("kind") == "finished":
            del rec["data"]["evidence"]
            lines[i], cut = J.encode({k: v for k, v in rec.items() if k != "crc"}), i
            break
    journal.write_bytes(b"".join(lines))
    found = journal_problems(cell, J.replay(journal), "j")
    assert any(f"record {cut + 1}:" in p and "without valid evidence" not in p
               and "expected finished evidence" in p for p in found), found
    assert any("succeeded without a finish from worker" in p for p in found), found


def test_a_finish_after_the_order_timed_out_is_refused_with_a_message(tmp_path):
    """The worker's order times out (its human_timeout) and the plan goes on; the
    finish that comes then, valid as it is, is journaled as late and not applied."""
    network = MemoryNetwork()
    cell = paper_cell(heartbeat_timeout=0.1, human_timeout=0.2)
    monitor = network.bus(cell.name)
    said, hung, sent = Said(), [], []

    def on_event(ev: Event) -> None:
        if ev.kind == "dispatch" and not hung and ev.data["what"].startswith("worker"):
            hung.append(ev.data["action_id"])
        if hung and not sent and ev.kind == "replan" and ev.data["trigger"] == "timeout":
            sent.append(True)
            monitor.publish(monitor.keys.status("worker"), Status(
                cell=cell.name, action_id=hung[0], agent="worker", plan_version=1,
                state=ActionState.SUCCEEDED))

    monitor.subscribe(monitor.keys.events(), on_event)
    with ScriptedTeam(network, cell, {"worker": {1: "hang"}}):
        d = dispatcher(network, cell, tmp_path / "cell.journal")
        d._say = said
        run(d, 6.0)
        d.close()
    assert sent
    (late,) = [r["data"] for r in J.replay(tmp_path / "cell.journal") if r["kind"] == J.LATE]
    assert (late["action_id"], late["applied"], late["reason"]) == (hung[0], False, LATE_FINISH)
    assert [e.status for e in d.executed if e.action_id == hung[0]] == [ActionState.FAILED]
    assert any(line.startswith(f"<- {hung[0]} succeeded after its timeout, NOT applied: "
                               "a worker's finish") for line in said)
