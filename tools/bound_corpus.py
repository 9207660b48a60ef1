"""Write the planner's differential corpus: random valid cells and reachable states, each with
its reference optimum (monolithic A* on LM-cut over every binding), checked against the
planner's flow bounds and plans.

    .venv/bin/python -m tools.bound_corpus [--seeds 0:560] [--jobs 2] [--out FILE]

The corpus goes to tests/corpora/planning_bounds.json by default. Seeds below 400 are small
cells (2-4 agents, 1-4 kinds, 1-3 stages; every fifth one for two cycles), 400-499 medium
(2-6 agents, up to 5 kinds and 4 stages), 500 and up large (5-12 agents), whose reference A*
rarely finishes: those are checked for consistency alone (every bound at or below the plan
found). Prints one line per case and a summary; exits 1 when any case is wrong (a bound above
the optimum, a false proof), and writes the corpus either way, so that the tests keep every
case, wrong ones included.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import sys
import time
from dataclasses import asdict
from functools import partial
from pathlib import Path

from runtime.planning.differential import check, make_case, reference

REPO = Path(__file__).resolve().parent.parent


def sizes(seed: int) -> dict:
    """The generator's ranges and cycle count for `seed` (see the module's docstring)."""
    if seed < 400:
        return {"agents": (2, 4), "kinds": (1, 4), "stages": (1, 3),
                "cycles": 2 if seed % 5 == 0 else 1}
    if seed < 500:
        return {"agents": (2, 6), "kinds": (1, 5), "stages": (1, 4), "cycles": 1}
    return {"agents": (5, 12), "kinds": (1, 5), "stages": (1, 4), "cycles": 1}


def _num(x: float | None) -> float | str | None:
    return "inf" if x is not None and math.isinf(x) else x


def one(seed: int, reference_limit: float, plan_limit: float) -> tuple[dict, str]:
    """One case: its corpus entry and its line of the report."""
    t = time.monotonic()
    case = make_case(seed, **sizes(seed))
    ref = reference(case, reference_limit)
    verdict = check(case, ref, time_limit=plan_limit)
    entry = {"case": asdict(case), "reference": {"upper": _num(ref.upper), "lower": _num(ref.lower)},
             "bounds": {k: _num(v) for k, v in verdict.bounds.items()},
             "plans": {k: {f: _num(x) if isinstance(x, float) else x for f, x in p.items()}
                       for k, p in verdict.plans.items()},
             "wrong": verdict.wrong}
    line = (f"seed {seed:>4}  {time.monotonic() - t:5.1f} s  agents {len(case.doc['agents']):>2}  "
            f"units {len(case.units)}  reference {'-' if ref.upper is None else f'{ref.upper:.4f}'}"
            f"  {'WRONG: ' + '; '.join(verdict.wrong) if verdict.wrong else 'ok'}")
    return entry, line


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seeds", default="0:560", help="first:last (exclusive), default 0:560")
    ap.add_argument("--out", default=str(REPO / "tests" / "corpora" / "planning_bounds.json"))
    ap.add_argument("--reference-limit", type=float, default=10.0,
                    help="seconds for the reference A* of one case (default 10)")
    ap.add_argument("--plan-limit", type=float, default=2.0,
                    help="seconds for each of the planner's solves (default 2)")
    ap.add_argument("--jobs", type=int, default=2, help="cases solved side by side (default 2)")
    args = ap.parse_args()
    first, last = (int(x) for x in args.seeds.split(":"))
    cases, wrong, known, started = [], 0, 0, time.monotonic()
    work = partial(one, reference_limit=args.reference_limit, plan_limit=args.plan_limit)
    with multiprocessing.get_context("spawn").Pool(args.jobs) as pool:
        for entry, line in pool.imap(work, range(first, last)):
            print(line, flush=True)
            cases.append(entry)
            known += entry["reference"]["upper"] is not None
            wrong += bool(entry["wrong"])
    Path(args.out).write_text(json.dumps({"generator": "runtime.cell.synthetic.random_cell",
                                          "cases": cases}, indent=None, separators=(",", ":"))
                              + "\n")
    print(f"{len(cases)} cases ({known} with a reference optimum), {wrong} wrong, "
          f"{time.monotonic() - started:.0f} s; written to {args.out}")
    return 1 if wrong else 0


if __name__ == "__main__":
    sys.exit(main())
