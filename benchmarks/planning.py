"""Planning benchmark: cost, proven optimality, time and peak memory per planner and cycle count.

    .venv/bin/python -m benchmarks.planning [--cycles 1,2,5,10,20] [--mono-limit 60]

Each configuration runs in its own process so that peak memory (of Python and of the planner
subprocesses it starts) is measured per run. Plain monolithic A* stops being run for larger
cycle counts once it has timed out.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
CELL = str(REPO / "domains" / "paper_cell")


def one(planner: str, cycles: int, limit: float) -> None:
    """Child mode: plan once and print a JSON record."""
    from runtime.cell.loader import load_cell
    from runtime.errors import PlanningError
    from runtime.planning.solve import solve
    from runtime.planning.task import goal_units, initial_state

    cell = load_cell(CELL)
    start = time.monotonic()
    try:
        plan = solve(cell, initial_state(cell, cycles), goal_units(cell, cycles), planner=planner,
                     time_limit=limit)
        rec = {"cost": plan.total_cost, "optimal": plan.optimal, "bound": plan.lower_bound,
               "status": "ok"}
    except PlanningError as err:
        rec = {"cost": None, "optimal": False, "bound": None, "status": str(err)[:60]}
    rec["plan_s"] = time.monotonic() - start
    peak = max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
               resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
    rec["peak_mb"] = peak / 1024
    print(json.dumps(rec))


def run(planner: str, cycles: int, limit: float) -> dict:
    start = time.monotonic()
    out = subprocess.run([sys.executable, "-m", "benchmarks.planning", "--one", planner,
                          str(cycles), str(limit)], cwd=REPO, capture_output=True, text=True,
                         timeout=limit + 120)
    rec = json.loads(out.stdout.strip().splitlines()[-1])
    rec["wall_s"] = time.monotonic() - start
    return rec


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--cycles", default="1,2,5,10,20")
    ap.add_argument("--limit", type=float, default=60.0, help="time limit for fd-opt, s")
    ap.add_argument("--mono-limit", type=float, default=60.0, help="time limit for fd-mono, s")
    ap.add_argument("--lama-limit", type=float, default=10.0, help="time limit for lama, s")
    ap.add_argument("--one", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        one(args.one[0], int(args.one[1]), float(args.one[2]))
        return 0
    planners = [("fd-opt", args.limit), ("fd-mono", args.mono_limit), ("lama", args.lama_limit)]
    if shutil.which("popf"):
        planners.append(("popf", args.lama_limit))
    print(f"{'cycles':>6} {'planner':<8} {'cost':>10} {'optimal':>8} {'bound':>10} "
          f"{'plan s':>8} {'wall s':>8} {'peak MB':>8}  status")
    gave_up: dict[str, int] = {}
    for n in (int(c) for c in args.cycles.split(",")):
        for planner, limit in planners:
            if planner in gave_up:
                print(f"{n:>6} {planner:<8} {'-':>10} {'-':>8} {'-':>10} {'-':>8} {'-':>8} "
                      f"{'-':>8}  skipped: timed out at {gave_up[planner]} cycles")
                continue
            print(f"[bench] {planner} {n} cycles ...", file=sys.stderr, flush=True)
            r = run(planner, n, limit)
            cost = f"{r['cost']:.3f}" if r["cost"] is not None else "-"
            bound = f"{r['bound']:.3f}" if r["bound"] is not None else "-"
            print(f"{n:>6} {planner:<8} {cost:>10} {str(r['optimal']):>8} {bound:>10} "
                  f"{r['plan_s']:>8.2f} {r['wall_s']:>8.2f} {r['peak_mb']:>8.0f}  {r['status']}",
                  flush=True)
            if r["cost"] is None and planner != "fd-opt":
                gave_up[planner] = n
    return 0


if __name__ == "__main__":
    sys.exit(main())
