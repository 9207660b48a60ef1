"""The text report of `shopfloor run`: it says what happened to each plan's proof and
never contradicts `shopfloor plan` (a run may end before its background proof)."""

from __future__ import annotations

import json
import re
import subprocess

from runtime.cli.run import report_lines
from tests.support.processes import REPO, SHOPFLOOR, endpoint

PLAN = "shopfloor plan domains/paper_cell --cycles 2 --planner fd-opt"


def report(**changes) -> dict:
    base = {"executed": [], "replans": [], "final_state": [["at", "base_1", "storage_3"]],
            "goal_reached": True, "reason": "goal reached", "cost": 37.3482, "plan_versions": 1,
            "run_id": "r0123456789", "journal": "x.journal",
            "plan_history": [{"version": 1, "trigger": "start", "detail": "", "cost": 37.3482,
                              "proven": False, "lower_bound": None}]}
    return {**base, **changes}


def test_a_proof_the_run_ended_before_is_said_so_with_the_command_that_finishes_it():
    text = "\n".join(report_lines(report(), PLAN))
    assert "plan v1 (start): cost 37.348, proof not finished when the run ended" in text
    assert f"`{PLAN}` plans the same start to the end" in text
    assert "not proven" not in text  # the words `plan` contradicts


def test_proven_bounded_and_the_outcome_said_once():
    history = [{"version": 1, "trigger": "start", "detail": "", "cost": 37.3, "proven": True,
                "lower_bound": 37.3},
               {"version": 2, "trigger": "failure", "detail": "x", "cost": 40.0,
                "proven": False, "lower_bound": 38.5},
               {"version": 3, "trigger": "failure", "detail": "y", "cost": 41.0,
                "proven": False, "lower_bound": None}]
    lines = report_lines(report(plan_history=history, plan_versions=3), PLAN)
    assert "plan v1 (start): cost 37.300, proven optimal" in lines
    assert "plan v2 (failure): cost 40.000, not proven optimal: lower bound 38.500" in lines
    assert "plan v3 (failure): cost 41.000, proof not finished when the run ended " \
        "(the background search stops with the run)" in lines
    assert "goal reached; cost 37.348; 3 plan version(s)" in lines
    cancelled = report_lines(report(reason="cancelled"), PLAN)
    assert "goal reached (cancelled); cost 37.348; 1 plan version(s)" in cancelled
    missed = report_lines(report(reason="cancelled", goal_reached=False), PLAN)
    assert "goal NOT reached: cancelled; cost 37.348; 1 plan version(s)" in missed


def test_a_real_run_and_plan_agree(tmp_path, free_port):
    """However the race between the run's end and its proof goes, the report and `plan`
    never contradict each other, and the outcome is said once."""
    planned = subprocess.run([*SHOPFLOOR, "plan", "domains/paper_cell", "--cycles", "2",
                              "--json"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert json.loads(planned.stdout)["optimal"] is True
    ran = subprocess.run([*SHOPFLOOR, "run", "domains/paper_cell", "--cycles", "2",
                          "--sim-agents", "--time-scale", "0.01", "--quick-limit", "0.05",
                          "--journal", str(tmp_path / "run.journal"),
                          "--listen", endpoint(free_port())],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert ran.returncode == 0, ran.stderr[-2000:]
    (line,) = [ln for ln in ran.stdout.splitlines() if ln.startswith("plan v1 ")]
    assert re.search(r", (proven optimal|proof not finished when the run ended .*"
                     r"shopfloor plan domains/paper_cell --cycles 2)", line), line
    assert "goal reached: goal reached" not in ran.stdout
    assert re.search(r"^goal reached; cost ", ran.stdout, re.M)
