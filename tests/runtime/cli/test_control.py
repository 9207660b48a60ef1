"""`shopfloor pause | resume | cancel | order | service` against a daemon on a real Zenoh bus on
loopback: each waits for the daemon's answer and exits 0 applied, 1 refused, 7 no daemon."""

from __future__ import annotations

import json
import os
import subprocess
import time

import pytest

from runtime.cli import main
from runtime.exec.journal import CONTROL, END, GOAL, replay
from tests.support.processes import REPO, SHOPFLOOR, endpoint, stop, wait_until

CELL = "domains/paper_cell"


def shopfloor(capsys, *argv: str) -> tuple[int, str]:
    """One command in this process (a session of its own); its exit code and output."""
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out + out.err


def test_no_daemon_answers(capsys, free_port):
    code, out = shopfloor(capsys, "pause", CELL, "--connect", endpoint(free_port()),
                          "--timeout", "1")
    assert code == 7 and "no daemon of cell paper_cell answered within 1 s" in out


def test_usage_errors_are_caught_before_anything_is_sent(capsys, free_port):
    ep = endpoint(free_port())
    code, out = shopfloor(capsys, "service", "out", CELL, "nobody", "--connect", ep)
    assert code == 1 and "unknown agent 'nobody'" in out
    code, out = shopfloor(capsys, "order", "add", CELL, "--kind", "gear", "--at", "storage_3",
                          "--connect", ep)
    assert code == 1 and "unknown kind 'gear'" in out


@pytest.mark.slow
def test_an_operator_pauses_orders_services_and_cancels_a_run(capsys, tmp_path, free_port):
    port = free_port()
    journal = tmp_path / "cell.journal"
    log = open(tmp_path / "run.log", "w")
    proc = subprocess.Popen(
        [*SHOPFLOOR, "run", CELL, "--sim-agents", "--time-scale", "0.3", "--keep-running",
         "--json", "--journal", str(journal), "--listen", endpoint(port)],
        cwd=REPO, env={**os.environ, "PYTHONUNBUFFERED": "1"}, stdout=subprocess.PIPE,
        stderr=log, text=True)
    ep = ("--connect", endpoint(port))
    try:
        code, out = shopfloor(capsys, "pause", CELL, *ep, "--reason", "inspection", "--json")
        assert code == 0, out
        answer = json.loads(out)
        assert answer["applied"] and answer["command"] == "pause" and answer["by"]
        code, out = shopfloor(capsys, "pause", CELL, *ep)
        assert (code, out.strip()) == (1, "refused: already paused")
        code, out = shopfloor(capsys, "order", "add", CELL, "finished_part", "storage_3", *ep,
                              "--count", "2")
        assert code == 0 and out.startswith("order o1: 2 finished_part at storage_3"), out
        code, out = shopfloor(capsys, "order", "remove", CELL, "o7", *ep)
        assert code == 1 and "unknown order 'o7' (orders: o1)" in out
        code, out = shopfloor(capsys, "service", "out", CELL, "robot1", *ep, "--reason", "oil")
        assert code == 0 and out.startswith("robot1 out of service"), out
        code, out = shopfloor(capsys, "order", "list", CELL, *ep, "--json")
        assert code == 0 and [o["id"] for o in json.loads(out)] == ["o1"]
        # the first plan is made while paused, in the background: on a loaded machine it may
        # still be on its way when the first status is answered
        state = {}

        def planned() -> bool:
            nonlocal state
            code, out = shopfloor(capsys, "status", CELL, *ep, "--json")
            assert code == 0, out
            state = json.loads(out)
            return bool(state["plan_versions"]) or time.sleep(0.2)

        wait_until(planned, 120, "a first plan version")
        assert state["paused"] and state["agents"]["robot1"]["out_of_service"]
        assert {"version", "trigger", "cost", "proven", "lower_bound"} <= set(
            state["plan_versions"][-1])
        code, out = shopfloor(capsys, "service", "in", CELL, "robot1", *ep)
        assert code == 0, out
        code, out = shopfloor(capsys, "resume", CELL, *ep)
        assert (code, out.strip()) == (0, "resumed")
        code, out = shopfloor(capsys, "cancel", CELL, *ep)
        assert code == 0 and out.startswith("cancelling"), out
        wait_until(lambda: proc.poll() is not None, 60, "the cancelled run to end")
        report = json.loads(proc.stdout.read())
    finally:
        stop(proc)
        log.close()
    assert proc.returncode == 4 and report["reason"] == "cancelled"
    records = replay(journal)
    assert records[-1]["kind"] == END and records[-1]["data"]["reason"] == "cancelled"
    assert [r["data"]["command"] for r in records if r["kind"] == CONTROL] == [
        "pause", "agent_out", "agent_in", "resume", "cancel"]
    assert [r["data"]["order"] for r in records if r["kind"] == GOAL] == ["o1"]
