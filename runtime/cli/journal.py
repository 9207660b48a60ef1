"""`shopfloor journal check`: is a daemon's journal sound, and if not, what is wrong where."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from runtime.cell.loader import load_cell
from runtime.errors import ConfigError, ShopfloorError
from runtime.exec import journal as J


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("journal", help="check a daemon's journal",
                       description="Inspect the journal a `shopfloor run` writes.")
    jsub = p.add_subparsers(dest="verb", required=True)
    check = jsub.add_parser(
        "check", help="say whether a journal is sound; exit 0 if it is, 5 if not",
        description="Check every record (JSON, fields, checksum, sequence without gaps) and "
        "replay the run against its cell: each result needs its dispatch, each success "
        "preconditions that hold, no part in two places, and each success of a worker a "
        "finish with its evidence (for the order delivered, after it, from that worker, "
        "once). Prints what is wrong, by line.")
    check.add_argument("file")
    check.add_argument("--cell", help="the cell (directory or file) to replay against "
                       "(default: the one the run recorded)")
    check.add_argument("--json", action="store_true", help="one JSON verdict on stdout")
    check.set_defaults(handler=cmd_check)


def verdict(path: Path, cell_path: str | None = None) -> dict[str, Any]:
    """What `journal check` finds, as JSON data."""
    # here, not at the top: every `shopfloor` call imports this module to build its parser
    from runtime.exec.finish import journal_problems
    from runtime.exec.knowledge import KnowledgeBase
    from runtime.exec.run_state import RunState

    result = J.scan(path)
    problems = [p.describe(path) for p in result.problems]
    records = result.records
    start = next((r["data"] for r in records if r["kind"] == J.START), None)
    ended = next((r["data"] for r in reversed(records) if r["kind"] == J.END), None)
    replayed: bool | str = False
    if records and start is None:
        problems.append(f"{path}: no start record: not the journal of a run")
    elif start is not None and not problems:
        try:
            cell = load_cell(cell_path or start["source"])
        except ConfigError as err:
            replayed = f"skipped: cannot load the run's cell: {err}"
        else:
            kb = KnowledgeBase.at_start(cell, start["cycles"], start["computed"])
            try:
                RunState.replay(kb, records, str(path))
                replayed = True
            except J.JournalError as err:
                problems.append(str(err))
            problems += journal_problems(cell, records, str(path))
    run = None if start is None else {
        "run_id": start["run_id"], "cell": start["cell"], "source": start["source"],
        "finished": not J.unfinished(records),
        "end": ended and {"reason": ended["reason"], "goal_reached": ended["goal_reached"]}}
    return {"file": str(path), "sound": not problems, "records": len(records),
            "last_seq": records[-1]["seq"] if records else 0,
            "torn_tail_bytes": result.torn_bytes, "run": run, "replayed": replayed,
            "problems": problems}


def cmd_check(args: argparse.Namespace) -> int:
    path = Path(args.file)
    if not path.is_file():
        raise ShopfloorError(f"{path}: no such journal file")
    found = verdict(path, args.cell)
    if args.json:
        print(json.dumps(found, indent=2))
    else:
        _print(found)
    return 0 if found["sound"] else J.JournalError.exit_code


def _print(found: dict[str, Any]) -> None:
    run = found["run"]
    what = "no run" if run is None else f"run {run['run_id']} of {run['cell']}, " + (
        f"ended: {run['end']['reason']}" if run["finished"] else "unfinished (a restart "
        "with --resume auto continues it)")
    if found["sound"]:
        print(f"{found['file']}: sound: {found['records']} records, {what}")
        if found["replayed"] is not True and run is not None:
            print(f"  replay {found['replayed']}")
    else:
        print(f"{found['file']}: NOT sound: {len(found['problems'])} problem(s)")
        for problem in found["problems"]:
            print(f"  {problem}")
    if found["torn_tail_bytes"]:
        print(f"  a torn last record ({found['torn_tail_bytes']} bytes, a write cut short) is "
              "ignored and cut by the next append")
