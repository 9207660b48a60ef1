"""`shopfloor report`: a printable shift report from a run's journal."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from runtime.cli._common import open_cell
from runtime.errors import ShopfloorError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "report", help="a printable shift report from a run's journal (HTML or PDF)",
        description="Read a run's journal and write the shift report a supervisor hands "
        "on: parts made and parts per hour, the plan against what was executed as a Gantt "
        "per agent, every replan with its cause, cost and proof, every failure and the "
        "cost entry it banned, who confirmed what (each worker's answers with their "
        "evidence, each operator's control). --html writes a self-contained page; --pdf "
        "prints it with the system's chromium. The journal is only read.")
    p.add_argument("journal", metavar="JOURNAL",
                   help="the run's journal (default place: .shopfloor/<cell>.journal)")
    p.add_argument("--cell", metavar="CELL",
                   help="the cell (folder or cell.yaml); default: the file the journal's "
                   "start record names")
    p.add_argument("--html", metavar="FILE", help="write the report as an HTML page")
    p.add_argument("--pdf", metavar="FILE", help="write the report as a PDF (needs chromium)")
    p.add_argument("--json", action="store_true",
                   help="print the report's figures as JSON on stdout")
    p.set_defaults(handler=cmd_report)


def cmd_report(args: argparse.Namespace) -> int:
    from runtime.dashboard.shift import html, print_pdf, shift_from
    from runtime.exec.journal import replay

    if not (args.html or args.pdf or args.json):
        raise ShopfloorError("say what to write: --html FILE, --pdf FILE or --json")
    journal = Path(args.journal)
    if not journal.is_file():
        raise ShopfloorError(f"{journal}: no such journal")
    records = replay(journal)
    start = next((r for r in records if r["kind"] == "start"), None)
    if start is None:
        raise ShopfloorError(f"{journal}: no start record: the journal holds no run")
    cell = open_cell(args.cell or start["data"].get("source") or "")
    if cell.name != start["data"].get("cell"):
        raise ShopfloorError(f"{journal}: a run of cell {start['data'].get('cell')}, not "
                             f"{cell.name} ({cell.source})")
    shift = shift_from(records, cell)
    page = html(shift)
    written = []
    if args.html:
        Path(args.html).write_text(page)
        written.append(args.html)
    if args.pdf:
        pdf = Path(args.pdf)
        source = Path(args.html) if args.html else pdf.with_suffix(".html")
        if not args.html:
            source.write_text(page)
        try:
            print_pdf(source, pdf)
        finally:
            if not args.html:
                source.unlink(missing_ok=True)
        written.append(args.pdf)
    if args.json:
        print(json.dumps({"cell": shift.cell, "run_id": shift.run_id,
                          "parts_made": len(shift.parts), "units": shift.units,
                          "parts_per_hour": shift.per_hour, "hours": shift.hours(),
                          "replans": len(shift.replans), "failures": shift.failures,
                          "bans": shift.bans,
                          "confirmations": len(shift.confirmations),
                          "controls": len(shift.controls), "written": written}, indent=2))
    else:
        counts = ", ".join(f"{n} {word}{'' if n == 1 else 's'}" for n, word in (
            (len(shift.parts), "part"), (len(shift.replans), "replan"),
            (len(shift.failures), "failure"), (len(shift.bans), "ban")))
        print(f"shift report of run {shift.run_id} ({shift.cell}): {counts}; written to "
              f"{', '.join(written)}")
    return 0
