"""Fault classes against the multi-process topology on loopback, with N seeds each.

    .venv/bin/python -m benchmarks.chaos [--seeds N] [--only NAME ...] [--json]

Every scenario of lab/chaos.py (the chaos suite's harness) runs once per seed
in a fresh cluster (`shopfloor router`, `shopfloor run`, `shopfloor sim-agents` as separate
processes, the paper cell at --time-scale 0.02, the daemon-kill class at 0.05 over three
cycles), and the table counts, per fault class:

- faults injected (kills, restarts, outages, bad messages published, damaged journals);
- runs that ended as they must: the goal reached, or for a second daemon and a damaged
  journal a clean refusal naming it;
- actions executed twice: ids the agents' own journals show done more than once, or done
  while the daemon counts them failed (its redo moves a part again);
- actions lost: ids the daemon counts done that no agent's journal shows done;
- the worst time to recover: from a fault to the daemon's next recorded success (s).

Progress goes to stderr, one line per run; the table (or JSON with --json) to stdout.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from lab.chaos import SCENARIOS, ChaosError, Result, run_scenario

# Runs long enough for its ten kills (and for a second daemon to meet the first).
CLUSTERS: dict[str, dict[str, Any]] = {
    "daemon kill -9": {"cycles": 3, "time_scale": 0.05},
    "two daemons": {"cycles": 3, "time_scale": 0.05},
}
REFUSALS = ("two daemons", "journal: ")  # classes that end in a refusal, not a run


def ended_well(name: str, result: Result) -> bool:
    """The goal reached with nothing wrong, or for a refusal class the refusal checked."""
    if name.startswith(REFUSALS):
        return not result.verdict.problems
    return result.verdict.goal_reached and not result.verdict.problems


def run(seeds: int, only: list[str]) -> list[dict[str, Any]]:
    rows = []
    names = [n for n in SCENARIOS if not only or any(o in n for o in only)]
    for name in names:
        row = {"fault class": name, "faults": 0, "runs": 0, "ok": 0, "twice": 0, "lost": 0,
               "worst_recover_s": None, "errors": []}
        for seed in range(1, seeds + 1):
            began = time.monotonic()
            with tempfile.TemporaryDirectory(prefix="chaos-") as tmp:
                try:
                    result = run_scenario(name, seed, Path(tmp), **CLUSTERS.get(name, {}))
                except ChaosError as err:
                    row["errors"].append(f"seed {seed}: {' '.join(str(err).split())[:200]}")
                    print(f"[chaos] {name} seed {seed}: harness error: {err}", file=sys.stderr,
                          flush=True)
                    continue
            v = result.verdict
            row["runs"] += 1
            row["faults"] += result.faults
            row["ok"] += ended_well(name, result)
            row["twice"] += len(v.twice)
            row["lost"] += len(v.lost)
            if result.recover_s:
                row["worst_recover_s"] = max(row["worst_recover_s"] or 0.0, *result.recover_s)
            said = "; ".join(" ".join(p.split())[:160] for p in v.problems[:3] or result.notes[:2])
            print(f"[chaos] {name} seed {seed}: {'ok' if ended_well(name, result) else 'FAILED'}"
                  f" in {time.monotonic() - began:.1f} s ({result.faults} faults; {said})",
                  file=sys.stderr, flush=True)
        rows.append(row)
    return rows


def print_table(rows: list[dict[str, Any]], seeds: int) -> None:
    print(f"{'fault class':<44} {'faults':>7} {'ok runs':>9} {'twice':>6} {'lost':>5} "
          f"{'worst recover':>14}")
    for r in rows:
        worst = f"{r['worst_recover_s']:.2f} s" if r["worst_recover_s"] is not None else "-"
        print(f"{r['fault class']:<44} {r['faults']:>7} {r['ok']:>4}/{r['runs']:<4} "
              f"{r['twice']:>6} {r['lost']:>5} {worst:>14}")
        for err in r["errors"]:
            print(f"    harness error: {err}")
    print(f"({seeds} seed(s) per class; ok: goal reached, or the refusal a refusal class "
          "must give)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.chaos", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=1, help="runs per fault class")
    parser.add_argument("--only", action="append", default=[], metavar="NAME",
                        help="only the fault classes whose name contains NAME (repeatable)")
    parser.add_argument("--json", action="store_true", help="print the rows as JSON")
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error("--seeds must be at least 1")
    rows = run(args.seeds, args.only)
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        print_table(rows, args.seeds)
    bad = sum(r["runs"] - r["ok"] + len(r["errors"]) for r in rows)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
