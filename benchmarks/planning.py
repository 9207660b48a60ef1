"""Planning benchmark: cost, makespan, proven optimality, time and peak memory per cell, cycle
count, planner and objective.

    .venv/bin/python -m benchmarks.planning [--cycles 1,2,5,10,20,1000] [--limit 60]
    .venv/bin/python -m benchmarks.planning --general   # the generality rows alone (below)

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

Generality (`--general`, also at the end of a full run): cells of shapes nothing was tuned
for, at 1, 2, 5, 20 and 100 cycles: cart_line (four arms, one with a computed Panda map, three
workers, a three-stage cart, wheels on two shelves, a walkway only workers use, an arm guided
once) and the synthetic lines of `runtime.cell.synthetic.benchmark_cell` with 8 arms + 8
workers and 30 + 20 (50 agents). `first s` is when the first valid plan was in hand, `x paper`
its ratio to the paper cell's planning time at 20 cycles in the same run (targets: 3x, and
10x for 50 agents; `!` where missed), `gap` the cost less the sound lower bound. Then one
replan per cell: from the state after a few steps of a 5-cycle plan, the next step fails (and
is banned there) and `solve(relaxation_first=True)` gets the daemon's quick budget (1 s): the
time to a valid plan (target <= 1 s) and its cost and gap.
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
    from runtime.errors import PlanningError
    from runtime.planning.schedule import schedule
    from runtime.planning.solve import solve
    from runtime.planning.task import goal_units, initial_state

    cell = _cell(cell_name)
    start = time.monotonic()
    rec: dict = {"cost": None, "makespan": None, "optimal": False, "bound": None, "sched_s": None,
                 "first_s": None}
    try:
        plan = solve(cell, initial_state(cell, cycles), goal_units(cell, cycles), planner=planner,
                     time_limit=limit, objective=objective)
        rec["plan_s"] = time.monotonic() - start
        rec.update(cost=plan.total_cost, optimal=plan.optimal, bound=plan.lower_bound,
                   status="ok", first_s=plan.first_seconds, source=plan.source)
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


def _cell(name: str):
    """A cell of domains/ by name (capability maps applied), or `line:R:W`, the synthetic
    line of R arms and W workers."""
    from runtime.cell.loader import parse_cell
    from runtime.cell.synthetic import benchmark_cell
    from runtime.cli._common import open_cell

    if name.startswith("line:"):
        robots, workers = (int(x) for x in name.split(":")[1:])
        return parse_cell(benchmark_cell(robots, workers), name)
    return open_cell(REPO / "domains" / name)


def replan_once(cell_name: str, quick: float, limit: float) -> None:
    """Child mode: a 5-cycle plan, its next step failing after a few steps, and the replan
    the daemon would make, with its quick budget; print a JSON record."""
    from runtime.cell.actions import ground
    from runtime.errors import PlanningError
    from runtime.planning.plan import cost_place
    from runtime.planning.solve import solve
    from runtime.planning.task import goal_units, initial_state

    cell = _cell(cell_name)
    state, units = initial_state(cell, 5), goal_units(cell, 5)
    plan = solve(cell, state, units, time_limit=limit)
    k = min(3, len(plan.steps) - 1)
    now = set(state)
    for step in plan.steps[:k]:
        g = ground(step.action, step.args)
        now = (now - g.delete) | g.add
    banned = frozenset({cost_place(plan.steps[k])})
    start = time.monotonic()
    rec: dict = {"failed": " ".join((plan.steps[k].action, *plan.steps[k].args[:1])),
                 "cost": None, "bound": None, "first_s": None}
    try:
        again = solve(cell, frozenset(now), units, time_limit=quick, banned=banned,
                      relaxation_first=True)
        rec.update(cost=again.total_cost, bound=again.lower_bound, first_s=again.first_seconds,
                   optimal=again.optimal, source=again.source, status="ok")
    except PlanningError as err:
        rec["status"] = f"exit {err.exit_code}: {str(err)[:70]}"
    rec["plan_s"] = time.monotonic() - start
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
    ap.add_argument("--general", action="store_true",
                    help="only the generality rows: cart_line and the 8+8 and 50-agent lines")
    ap.add_argument("--general-cycles", default="1,2,5,20,100",
                    help="cycle counts of the generality rows (default 1,2,5,20,100)")
    ap.add_argument("--one", nargs=5, help=argparse.SUPPRESS)
    ap.add_argument("--replan", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        cell, planner, objective, cycles, limit = args.one
        one(cell, planner, objective, int(cycles), float(limit))
        return 0
    if args.replan:
        cell, quick, limit = args.replan
        replan_once(cell, float(quick), float(limit))
        return 0
    if args.general:
        general(args)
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
        general(args)
    return 0


GENERAL = [("cart_line", 3.0), ("line:8:8", 3.0), ("line:30:20", 10.0)]  # (cell, target x)
GENERAL_HEADER = (f"{'cell':<12} {'agents':>6} {'cycles':>6} {'cost':>11} {'bound':>11} {'gap':>8} "
                  f"{'optimal':>7} {'first s':>7} {'x paper':>7} {'plan s':>7} {'peak MB':>7}  source")


def general(args: argparse.Namespace) -> None:
    """The generality rows (see the module's docstring), then one replan per cell."""
    print("\n[bench] paper_cell 20 cycles: the reference time", file=sys.stderr, flush=True)
    paper = run("paper_cell", "fd-opt", "cost", 20, args.limit)
    ref = paper["plan_s"]
    print(f"\npaper_cell at 20 cycles: planned (proven: {paper['optimal']}) in {ref:.2f} s, cost "
          f"{paper['cost']:.4f}, its first valid plan at {paper['first_s']:.2f} s; 'x paper' is "
          "a first valid plan's time over the paper cell's planning time\n")
    print(GENERAL_HEADER, flush=True)
    for cell, target in GENERAL:
        agents = len(_cell(cell).agents)
        for n in (int(c) for c in args.general_cycles.split(",")):
            print(f"[bench] {cell} {n} cycles ...", file=sys.stderr, flush=True)
            r = run(cell, "fd-opt", "cost", n, args.limit)
            gap = None if r["cost"] is None or r["bound"] is None else r["cost"] - r["bound"]
            first = r.get("first_s")
            ratio = "-" if first is None else f"{first / ref:.1f}{'' if first / ref <= target else '!'}"
            print(f"{cell:<12} {agents:>6} {n:>6} {_f(r['cost'], '.4f'):>11} "
                  f"{_f(r['bound'], '.4f'):>11} {_f(gap, '.4f'):>8} {str(r['optimal']):>7} "
                  f"{_f(first, '.2f'):>7} {ratio:>7} {_f(r['plan_s'], '.2f'):>7} "
                  f"{_f(r['peak_mb'], '.0f'):>7}  {r.get('source') or r['status']}", flush=True)
    print(f"\n{'replan after a failure':<24} {'failed step':<22} {'to a plan s':>11} {'cost':>11} "
          f"{'gap':>8}  source (quick budget 1 s, target <= 1 s)")
    for cell, _ in [("paper_cell", 0), ("five_agents", 0), ("heavy_line", 0), *GENERAL]:
        out = subprocess.run([sys.executable, "-m", "benchmarks.planning", "--replan", cell,
                              "1.0", str(args.limit)], cwd=REPO, capture_output=True, text=True,
                             timeout=args.limit + 300)
        lines = out.stdout.strip().splitlines()
        if not lines:
            print(f"{cell:<24} crashed: {out.stderr.strip().splitlines()[-1:]}")
            continue
        r = json.loads(lines[-1])
        gap = None if r["cost"] is None or r["bound"] is None else r["cost"] - r["bound"]
        print(f"{cell:<24} {r['failed']:<22} {_f(r['first_s'], '.2f'):>11} "
              f"{_f(r['cost'], '.4f'):>11} {_f(gap, '.4f'):>8}  {r.get('source') or r['status']}",
              flush=True)


if __name__ == "__main__":
    sys.exit(main())
