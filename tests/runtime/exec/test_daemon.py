"""The daemon API in-process: its journal handling, its report, and a resumed run."""

from __future__ import annotations

import json
import os
import re
import socket

import pytest

from runtime.errors import ShopfloorError
from runtime.exec.daemon import Daemon, RunOptions, RunReport
from runtime.exec.journal import END, PLAN, RESUME, START, JournalError, replay
from runtime.signals import Shutdown
from tests.runtime.exec.scripted import EventLog, Said, ScriptedTeam, paper_cell
from tests.support.memory_bus import MemoryNetwork

REPORT_KEYS = ["goal_reached", "reason", "plan_versions", "replans", "plan_history", "executed",
               "cost", "final_state", "journal", "run_id", "timing"]


def daemon_run(daemon: Daemon, scripts: dict | None = None) -> tuple[RunReport, EventLog]:
    """The CLI's sequence, with a scripted team on a memory bus."""
    network = MemoryNetwork()
    bus = network.bus(daemon.cell.name)
    log = EventLog(network.bus(daemon.cell.name))
    try:
        daemon.attach(bus)
        with ScriptedTeam(network, daemon.cell, scripts):
            report = daemon.run_until(Shutdown())  # not entered: no signal handlers
    finally:
        daemon.close()
    return report, log


def test_a_run_reports_what_shopfloor_run_prints(tmp_path):
    journal = tmp_path / "cell.journal"
    said = Said()
    daemon = Daemon(paper_cell(), RunOptions(time_scale=0.0, journal=journal), say=said)
    report, log = daemon_run(daemon)
    data = report.to_json()
    assert list(data) == REPORT_KEYS and list(data["timing"]) == ["planning_s", "execution_s"]
    assert data["goal_reached"] is True and data["reason"] == "goal reached"
    assert data["plan_versions"] == 1 and data["replans"] == [] and data["journal"] == str(journal)
    assert json.loads(json.dumps(data)) == data  # JSON data only, enums as their strings
    assert {e["status"] for e in json.loads(json.dumps(data))["executed"]} == {"succeeded"}
    records = replay(journal)
    assert records[0]["kind"] == START and records[-1]["kind"] == END
    assert re.fullmatch(r"r[0-9a-f]{10}", report.run_id)
    assert records[0]["data"] == {"run_id": report.run_id, "cell": "paper_cell",
                                  "source": daemon.cell.source, "cycles": 1, "computed": False,
                                  "goal": [["finished_part", "storage_3"]],
                                  "host": socket.gethostname(), "pid": os.getpid()}
    assert records[-1]["data"] == {"run_id": report.run_id, "reason": "goal reached",
                                   "goal_reached": True}
    assert {e.action_id.rpartition("-")[0] for e in report.executed} == {report.run_id}
    plan = next(r["data"] for r in records if r["kind"] == PLAN)
    assert data["cost"] == pytest.approx(plan["cost"])
    assert log.of("finished") == [{"reason": "goal reached", "goal_reached": True}]
    assert said[0] == f"run {report.run_id}: journal {journal}"
    assert said[1].startswith(f"plan v1 (start): {len(plan['steps'])} steps, cost ")


def test_a_new_run_keeps_the_earlier_journal_once_it_is_the_cells_daemon(tmp_path):
    journal = tmp_path / "cell.journal"
    journal.write_text("an earlier run\n")
    daemon = Daemon(paper_cell(), RunOptions(journal=journal))
    assert journal.read_text() == "an earlier run\n", "nothing moves before the bus is ours"
    daemon.attach(MemoryNetwork().bus("paper_cell"))
    daemon.close()
    (kept,) = tmp_path.glob("cell.*.journal")
    assert kept.read_text() == "an earlier run\n" and not journal.exists()


def test_resuming_without_a_recorded_run_is_refused(tmp_path):
    with pytest.raises(ShopfloorError, match="nothing to resume"):
        Daemon(paper_cell(), RunOptions(journal=tmp_path / "none.journal", resume=True))


def test_a_resumed_daemon_finishes_the_journals_run(tmp_path):
    journal = tmp_path / "cell.journal"
    first = Daemon(paper_cell(), RunOptions(time_scale=0.0, journal=journal, max_seconds=0.5))
    before, _ = daemon_run(first, {"robot2": {1: "hang"}})
    assert before.reason == "deadline reached" and not before.goal_reached
    # cycles come from the journal, not the options
    said = Said()
    again = Daemon(paper_cell(), RunOptions(time_scale=0.0, journal=journal, resume=True,
                                            cycles=3), say=said)
    report, _ = daemon_run(again)
    assert report.goal_reached and len(again.kb.goal) == 1
    assert [r["trigger"] for r in report.replans] == ["resume"]
    assert report.run_id == before.run_id
    assert f"resumed run {before.run_id} from {journal}: {len(before.executed)} actions " \
        "recorded, 1 in flight" in said
    # the hung action was not known to the new team: failed once, redone in plan v2
    failed = [e for e in report.executed if e.status == "failed"]
    assert [e.reason for e in failed] == ["not known to its agent after restart"]


def test_a_second_daemon_on_the_journal_names_the_first_and_touches_nothing(tmp_path):
    journal = tmp_path / "cell.journal"
    journal.write_text("an earlier run\n")
    first = Daemon(paper_cell(), RunOptions(journal=journal))
    try:
        with pytest.raises(ShopfloorError) as err:
            Daemon(paper_cell(), RunOptions(journal=journal))
    finally:
        first.close()
    assert f"host {socket.gethostname()}, pid {os.getpid()}, started " \
        f"{first.identity['started']}" in str(err.value)
    assert journal.read_text() == "an earlier run\n" and len(list(tmp_path.iterdir())) == 2
    Daemon(paper_cell(), RunOptions(journal=journal)).close()  # the lock is free again


def test_a_second_daemon_of_the_cell_on_the_bus_is_refused_before_its_journal_moves(tmp_path):
    network = MemoryNetwork()
    first = Daemon(paper_cell(), RunOptions(journal=tmp_path / "a.journal"))
    first.attach(network.bus("paper_cell"))
    other = tmp_path / "b.journal"
    other.write_text("b's earlier run\n")
    second = Daemon(paper_cell(), RunOptions(journal=other))
    try:
        with pytest.raises(ShopfloorError, match=(
                rf"another daemon runs cell paper_cell on this bus \(host "
                rf"{socket.gethostname()}, pid {os.getpid()}, started ")):
            second.attach(network.bus("paper_cell"))
    finally:
        second.close()
        first.close()
    assert other.read_text() == "b's earlier run\n" and not list(tmp_path.glob("b.*.journal"))


def test_resume_auto_continues_an_unfinished_run_and_starts_after_an_ended_one(tmp_path):
    journal = tmp_path / "cell.journal"
    auto = RunOptions(time_scale=0.0, journal=journal, resume="auto")
    fresh, _ = daemon_run(Daemon(paper_cell(), auto))  # no journal yet: a new run
    assert fresh.goal_reached and replay(journal)[-1]["kind"] == END
    again, _ = daemon_run(Daemon(paper_cell(), auto))  # it ended: another new run
    assert again.run_id != fresh.run_id and len(list(tmp_path.glob("cell.*.journal"))) == 1
    # cut the END off, as a kill -9 before it would: the run is unfinished
    lines = journal.read_bytes().splitlines(keepends=True)
    journal.write_bytes(b"".join(lines[:-1]))
    resumed, _ = daemon_run(Daemon(paper_cell(), auto))
    assert resumed.run_id == again.run_id and [r["trigger"] for r in resumed.replans] == [
        "resume"]
    kinds = [r["kind"] for r in replay(journal)]
    assert kinds.count(START) == 1 and kinds.count(RESUME) == 1 and kinds[-1] == END


def test_resuming_a_damaged_journal_is_refused_before_the_bus(tmp_path):
    journal = tmp_path / "cell.journal"
    daemon_run(Daemon(paper_cell(), RunOptions(time_scale=0.0, journal=journal)))
    lines = journal.read_bytes().splitlines(keepends=True)
    journal.write_bytes(b"".join(lines[:3] + lines[4:]))
    for resume in (True, "auto"):
        with pytest.raises(JournalError, match=r"cell\.journal:4: seq 5: gap") as err:
            Daemon(paper_cell(), RunOptions(journal=journal, resume=resume))
        assert err.value.exit_code == 5
    assert journal.read_bytes() == b"".join(lines[:3] + lines[4:])
