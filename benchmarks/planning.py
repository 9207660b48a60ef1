"""Planning benchmark: cost, makespan, proven optimality, time and peak memory per cell, cycle
count, planner and objective.

    .venv/bin/python -m benchmarks.planning [--cycles 1,2,5,10,20,1000] [--limit 60]

Rows: the paper cell at each cycle count with fd-opt (objectives cost, balanced and
makespan), plain monolithic A* (fd-mono), LAMA, and POPF 1 (a `popf` binary on PATH) and
POPF2 (`popf2`) where installed, each with its cost and its makespan; then the cells of other
shapes: a three-stage four-kind product (three_stage, and three_stage_taught where a robot
must be taught first) at 10 cycles, and three robots with two workers (five_agents; heavy_line,
where no arm lifts the casting and one worker cannot carry the pump) at 100 and 1000 cycles.
`plan s` is solve(); `sched s` lifts the plan to the schedule the dispatcher starts from, so
plan s + sched s is the time to the first dispatch. Each run is its own process, so peak memory
(Python and the planner processes it starts) is per run. Plain A*, LAMA and POPF are not run
again for larger cycle counts once they found nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
NEW_CELLS = [("three_stage", 10), ("three_stage_taught", 10), ("five_agents", 100),
             ("five_agents", 1000), ("heavy_line", 100), ("heavy_line", 1000)]
# label -> the binary the popf backend runs (SHOPFLOOR_POPF), if on PATH
POPF_BINARIES = {"popf": "popf", "popf2": "popf2"}


def one(cell_name: str, planner: str, objective: str, cycles: int, limit: float) -> None:
    """Child mode: plan and schedule once, print a JSON record."""
    from runtime.cell.loader import load_cell
    from runtime.errors import PlanningError
    from runtime.planning.schedule import schedule
    from runtime.planning.solve import solve
    from runtime.planning.task import goal_units, initial_state

    cell = load_cell(REPO / "domains" / cell_name)
    start = time.monotonic()
    rec: dict = {"cost": None, "makespan": None, "optimal": False, "bound": None, "sched_s": None}
    try:
        plan = solve(cell, initial_state(cell, cycles), goal_units(cell, cycles), planner=planner,
                     time_limit=limit, objective=objective)
        rec["plan_s"] = time.monotonic() - start
        rec.update(cost=plan.total_cost, optimal=plan.optimal, bound=plan.lower_bound,
                   status="ok")
        before = time.monotonic()
        rec["makespan"] = schedule(cell, plan.steps).makespan
        rec["sched_s"] = time.monotonic() - before
    except PlanningError as err:
        rec["plan_s"] = time.monotonic() - start
        rec["status"] = f"exit {err.exit_code}: {str(err)[:70]}"
    peak = max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
               resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
    rec["peak_mb"] = peak / 1024
    print(json.dumps(rec))


def run(cell: str, planner: str, objective: str, cycles: int, limit: float,
        binary: str | None = None) -> dict:
    start = time.monotonic()
    env = {**os.environ, "SHOPFLOOR_POPF": binary} if binary else None
    out = subprocess.run([sys.executable, "-m", "benchmarks.planning", "--one", cell, planner,
                          objective, str(cycles), str(limit)], cwd=REPO, capture_output=True,
                         text=True, timeout=limit + 300, env=env)
    lines = out.stdout.strip().splitlines()
    if not lines:
        return {"status": f"crashed: {out.stderr.strip().splitlines()[-1:]}", "cost": None,
                "makespan": None, "optimal": False, "bound": None, "plan_s": None,
                "sched_s": None, "peak_mb": None, "wall_s": time.monotonic() - start}
    rec = json.loads(lines[-1])
    rec["wall_s"] = time.monotonic() - start
    return rec


def _f(value: float | None, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


HEADER = (f"{'cell':<19} {'cycles':>6} {'planner':<16} {'cost':>11} {'makespan':>9} "
          f"{'optimal':>7} {'bound':>11} {'plan s':>7} {'sched s':>7} {'wall s':>7} "
          f"{'peak MB':>7}  status")


def row(cell: str, cycles: int, label: str, r: dict) -> str:
    return (f"{cell:<19} {cycles:>6} {label:<16} {_f(r['cost'], '.4f'):>11} "
            f"{_f(r['makespan'], 'g'):>9} {str(r['optimal']):>7} {_f(r['bound'], '.4f'):>11} "
            f"{_f(r['plan_s'], '.2f'):>7} {_f(r['sched_s'], '.2f'):>7} {r['wall_s']:>7.2f} "
            f"{_f(r['peak_mb'], '.0f'):>7}  {r['status']}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--cycles", default="1,2,5,10,20,1000", help="paper cell cycle counts")
    ap.add_argument("--limit", type=float, default=60.0, help="time limit for fd-opt, s")
    ap.add_argument("--mono-limit", type=float, default=60.0, help="time limit for fd-mono, s")
    ap.add_argument("--lama-limit", type=float, default=10.0, help="time limit for lama, s")
    ap.add_argument("--popf-limit", type=float, default=60.0, help="time limit for POPF, s")
    ap.add_argument("--no-new-cells", action="store_true", help="the paper cell only")
    ap.add_argument("--one", nargs=5, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        cell, planner, objective, cycles, limit = args.one
        one(cell, planner, objective, int(cycles), float(limit))
        return 0
    # (label, planner, objective, limit, popf binary)
    configs = [(f"fd-opt/{o}", "fd-opt", o, args.limit, None)
               for o in ("cost", "balanced", "makespan")]
    configs += [("fd-mono", "fd-mono", "cost", args.mono_limit, None),
                ("lama", "lama", "cost", args.lama_limit, None)]
    missing = [label for label, exe in POPF_BINARIES.items() if not shutil.which(exe)]
    configs += [(label, "popf", "cost", args.popf_limit, shutil.which(exe))
                for label, exe in POPF_BINARIES.items() if label not in missing]
    print(HEADER, flush=True)
    gave_up: dict[str, int] = {}
    for n in (int(c) for c in args.cycles.split(",")):
        for label, planner, objective, limit, binary in configs:
            if label in gave_up:
                print(f"{'paper_cell':<19} {n:>6} {label:<16} {'':>81}skipped: found nothing "
                      f"at {gave_up[label]} cycles", flush=True)
                continue
            print(f"[bench] paper_cell {label} {n} cycles ...", file=sys.stderr, flush=True)
            r = run("paper_cell", planner, objective, n, limit, binary)
            print(row("paper_cell", n, label, r), flush=True)
            if r["cost"] is None and planner != "fd-opt":
                gave_up[label] = n
        for label in missing:
            print(f"{'paper_cell':<19} {n:>6} {label:<16} {'':>81}not installed (no "
                  f"{POPF_BINARIES[label]} binary on PATH)", flush=True)
    if not args.no_new_cells:
        for cell, n in NEW_CELLS:
            for objective in ("cost", "makespan"):
                print(f"[bench] {cell} fd-opt/{objective} {n} cycles ...", file=sys.stderr,
                      flush=True)
                print(row(cell, n, f"fd-opt/{objective}",
                          run(cell, "fd-opt", objective, n, args.limit)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
