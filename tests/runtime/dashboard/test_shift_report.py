"""The printable shift report, from the journal of a real 20-cycle run with a failure:
`shopfloor run --sim-agents --inject ...`, then `shopfloor report JOURNAL --html --pdf`.
What the report says is checked against the run's own JSON report, and the PDF is read
back (pypdf)."""

from __future__ import annotations

import json
import re
import subprocess

import pypdf
import pytest

from lab.loopback import claim_port, endpoint
from tests.support.processes import REPO, SHOPFLOOR

pytestmark = pytest.mark.slow
CYCLES = 20


def shopfloor(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([*SHOPFLOOR, *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A 20-cycle run of the paper cell in which robot1's third command fails."""
    folder = tmp_path_factory.mktemp("shift")
    journal = folder / "cell.journal"
    ran = shopfloor("run", "domains/paper_cell", "--sim-agents", "--cycles", str(CYCLES),
                    "--time-scale", "0.005", "--inject", "robot1:fail:3", "--json",
                    "--journal", str(journal), "--listen", endpoint(claim_port()))
    assert ran.returncode == 0, ran.stderr[-2000:]
    return folder, journal, json.loads(ran.stdout)


def test_the_shift_report_says_what_the_run_did_in_html_and_pdf(run):
    folder, journal, report = run
    page, pdf = folder / "shift.html", folder / "shift.pdf"
    made = shopfloor("report", str(journal), "--html", str(page), "--pdf", str(pdf), "--json")
    assert made.returncode == 0, made.stderr[-2000:]
    figures = json.loads(made.stdout)
    assert figures["run_id"] == report["run_id"]
    assert figures["parts_made"] == figures["units"] == CYCLES
    assert sum(n for _, n in figures["hours"]) == CYCLES
    assert figures["parts_per_hour"] > 0
    assert figures["replans"] == len(report["replans"]) >= 1
    failed = [e for e in report["executed"] if e["status"] == "failed"]
    assert [f["action_id"] for f in figures["failures"]] == [e["action_id"] for e in failed]
    for f, e in zip(figures["failures"], failed, strict=True):
        assert f["reason"] == e["reason"] == "injected failure"
    # each failure banned its place, for as long as the retry policy says, and it was lifted
    assert [(b["agent"], b["reason"]) for b in figures["bans"]] == [
        (e["agents"][0], "injected failure") for e in failed]
    assert all(b["lifted"] and "expired" in b["lifted"]["why"] for b in figures["bans"])
    worker_done = [e for e in report["executed"]
                   if "worker" in e["agents"] and e["status"] == "succeeded"]
    assert figures["confirmations"] == len(worker_done)

    text = page.read_text()
    assert "<script" not in text  # it prints as it shows
    for replan in report["replans"]:
        assert replan["detail"] in text  # each replan with its cause
    assert text.count("<svg") >= 2  # the Gantt, wrapped into lines
    executed_bars = len(re.findall(r"fill='#86efac'", text))
    assert executed_bars >= sum(len(e["agents"]) for e in report["executed"]
                                if e["status"] == "succeeded")
    assert "fill='#e0e7ff'" in text  # and the plan's own bars beside them
    assert "scripted, as worker" in text  # who confirmed, and how

    assert pdf.read_bytes().startswith(b"%PDF-")
    reader = pypdf.PdfReader(pdf)
    assert len(reader.pages) >= 2
    printed = " ".join(p.extract_text() for p in reader.pages)
    # "shopfloor" is on every report: printed as the fl ligature, it copies out as another word
    assert not re.search("[\ufb00-\ufb06]", printed), "ligatures in the PDF's text"
    assert f"Shift report: paper_cell, run {report['run_id']}" in printed
    ban = figures["bans"][0]
    assert "injected failure" in printed and f"{ban['agent']} {ban['action']} at" in printed
    assert f"{CYCLES} of {CYCLES}" in printed


def test_a_journal_without_a_run_or_a_file_that_is_none_is_said_plainly(tmp_path, run):
    _, journal, _ = run
    missing = shopfloor("report", str(tmp_path / "none.journal"), "--html", "x.html")
    assert missing.returncode == 1 and "no such journal" in missing.stderr
    nothing = shopfloor("report", str(journal))
    assert nothing.returncode == 1 and "--html FILE, --pdf FILE or --json" in nothing.stderr
    other = shopfloor("report", str(journal), "--cell", "domains/three_stage", "--json")
    assert other.returncode == 1 and "a run of cell paper_cell" in other.stderr
    assert "Traceback" not in missing.stderr + nothing.stderr + other.stderr
