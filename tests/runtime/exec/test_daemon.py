"""The daemon API in-process: its journal handling, its report, and a resumed run."""

from __future__ import annotations

import json

import pytest

from runtime.errors import ShopfloorError
from runtime.exec.daemon import Daemon, RunOptions, RunReport
from runtime.exec.journal import PLAN, START, replay
from runtime.signals import Shutdown
from tests.runtime.exec.scripted import EventLog, ScriptedTeam, paper_cell
from tests.support.memory_bus import MemoryNetwork

REPORT_KEYS = ["goal_reached", "reason", "plan_versions", "replans", "executed", "cost",
               "final_state", "journal", "timing"]


def daemon_run(daemon: Daemon, scripts: dict | None = None) -> tuple[RunReport, EventLog]:
    """The CLI's sequence, with a scripted team on a memory bus."""
    network = MemoryNetwork()
    bus = network.bus(daemon.cell.name)
    log = EventLog(network.bus(daemon.cell.name))
    daemon.attach(bus)
    with ScriptedTeam(network, daemon.cell, scripts):
        try:
            daemon.wait_for_agents()
            daemon.start()
            report = daemon.run_until(Shutdown())  # not entered: no signal handlers
        finally:
            daemon.close()
    return report, log


def test_a_run_reports_what_shopfloor_run_prints(tmp_path):
    journal = tmp_path / "cell.journal"
    said: list[str] = []
    daemon = Daemon(paper_cell(), RunOptions(time_scale=0.0, journal=journal), say=said.append)
    report, log = daemon_run(daemon)
    data = report.to_json()
    assert list(data) == REPORT_KEYS and list(data["timing"]) == ["planning_s", "execution_s"]
    assert data["goal_reached"] is True and data["reason"] == "goal reached"
    assert data["plan_versions"] == 1 and data["replans"] == [] and data["journal"] == str(journal)
    assert json.loads(json.dumps(data)) == data  # JSON data only, enums as their strings
    assert {e["status"] for e in json.loads(json.dumps(data))["executed"]} == {"succeeded"}
    records = replay(journal)
    assert records[0]["kind"] == START
    assert records[0]["data"] == {"cell": "paper_cell", "source": daemon.cell.source,
                                  "cycles": 1, "computed": False,
                                  "goal": [["finished_part", "storage_3"]]}
    plan = next(r["data"] for r in records if r["kind"] == PLAN)
    assert data["cost"] == pytest.approx(plan["cost"])
    assert log.of("finished") == [{"reason": "goal reached", "goal_reached": True}]
    assert said[0].startswith(f"plan v1 (start): {len(plan['steps'])} steps, cost ")


def test_a_new_run_keeps_the_earlier_journal(tmp_path):
    journal = tmp_path / "cell.journal"
    journal.write_text("an earlier run\n")
    Daemon(paper_cell(), RunOptions(journal=journal)).close()
    (kept,) = tmp_path.glob("cell.*.journal")
    assert kept.read_text() == "an earlier run\n" and not journal.exists()


def test_resuming_without_a_recorded_run_is_refused(tmp_path):
    with pytest.raises(ShopfloorError, match="nothing to resume"):
        Daemon(paper_cell(), RunOptions(journal=tmp_path / "none.journal", resume=True))


def test_a_resumed_daemon_finishes_the_journals_run(tmp_path):
    journal = tmp_path / "cell.journal"
    first = Daemon(paper_cell(), RunOptions(time_scale=0.0, journal=journal, max_seconds=0.5))
    report, _ = daemon_run(first, {"robot2": {1: "hang"}})
    assert report.reason == "deadline reached" and not report.goal_reached
    # cycles come from the journal, not the options
    said: list[str] = []
    again = Daemon(paper_cell(), RunOptions(time_scale=0.0, journal=journal, resume=True,
                                            cycles=3), say=said.append)
    report, _ = daemon_run(again)
    assert report.goal_reached and len(again.kb.goal) == 1
    assert [r["trigger"] for r in report.replans] == ["resume"]
    assert f"resumed from {journal}: {len(first.dispatcher.executed)} actions recorded, " \
        "1 in flight" in said
    # the hung action was not known to the new team: failed once, redone in plan v2
    failed = [e for e in report.executed if e.status == "failed"]
    assert [e.reason for e in failed] == ["not known to its agent after restart"]
