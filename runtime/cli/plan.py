"""`shopfloor validate | costs | pddl | plan`: the planning core from the command line."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
from pathlib import Path

from agents.kinds import choices as adapter_choices
from runtime.cell.model import Cell
from runtime.cli._common import open_cell, positive_float, positive_int
from runtime.errors import ShopfloorError
from runtime.planning.costs import CostModel, cost_table
from runtime.planning.plan import describe
from runtime.planning.schedule import schedule
from runtime.planning.solve import OBJECTIVES, PLANNERS, solve
from runtime.planning.task import bind_units, build_task, goal_units, initial_state


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("validate", help="check a cell file and summarize it",
                       description="Load a cell, check every field, and summarize it. "
                       "Bad input exits with code 2 and names the file, field and problem.")
    p.add_argument("cell")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(handler=cmd_validate)

    p = sub.add_parser("costs", help="agent-aware cost of every action (paper Tables I-III)",
                       description="Compute every cost term of the paper's Section IV for each "
                       "agent, action and place, with its origin (computed or pinned in the cell).")
    p.add_argument("cell")
    p.add_argument("--computed", action="store_true",
                   help="ignore pinned terms; marks where the result departs from the pinned one")
    p.add_argument("--kind", metavar="KIND",
                   help="the part kind carried or placed (default: the heaviest, the "
                   "conservative figure); the COOPERATE rows list every kind")
    p.add_argument("--json", action="store_true", help="print the cost document as JSON")
    p.set_defaults(handler=cmd_costs)

    p = sub.add_parser("pddl", help="write the PDDL domain and problem",
                       description="Write the classical form (Fast Downward: integer action "
                       "costs, on the scale its first line states) and the temporal form (POPF: "
                       "durative actions, fluents).")
    p.add_argument("cell")
    p.add_argument("--out", required=True, help="directory to write into")
    p.add_argument("--cycles", type=positive_int, default=1,
                   help="production cycles: the cell's goal N times over (default 1)")
    p.add_argument("--computed", action="store_true", help="costs without pinned terms")
    p.set_defaults(handler=cmd_pddl)

    p = sub.add_parser("plan", help="find a cost-optimal plan and its schedule",
                       description="Plan the cell's goal for N cycles and lift the plan to a "
                       "parallel schedule. fd-opt (default) is anytime: its first valid plan "
                       "comes from the flow relaxation's own solution or a greedy search, then "
                       "unit-by-unit A* improves it within the time limit; the best plan found "
                       "is printed with its sound lower bound and the gap, 'optimal' only where "
                       "the bound proves it. fd-mono is plain A* on the whole task; lama is "
                       "anytime LAMA; popf needs a popf binary on PATH. Exit 3: proven that no "
                       "plan exists; exit 6: no valid plan found within the time limit.")
    p.add_argument("cell")
    p.add_argument("--cycles", type=positive_int, default=1,
                   help="production cycles: the cell's goal N times over (default 1)")
    p.add_argument("--planner", choices=PLANNERS, default="fd-opt",
                   help="fd-opt (default): optimal, proven with a lower bound; fd-mono: plain "
                   "optimal A*; lama: anytime, not optimal; popf: temporal, needs popf on PATH")
    p.add_argument("--objective", choices=OBJECTIVES, default="cost",
                   help="cost (default): cost-optimal, the shortest schedule among equally "
                   "cheap allocations; makespan: the shortest schedule unit by unit, at any "
                   "cost; balanced: cost + makespan weighed by the cell's cost per second "
                   "(fd-opt only)")
    p.add_argument("--time-limit", type=positive_float, default=60.0,
                   help="seconds of wall-clock time for all of planning (default 60)")
    p.add_argument("--computed", action="store_true", help="costs without pinned terms")
    p.add_argument("--json", action="store_true", help="print the plan as JSON")
    p.add_argument("--gantt", metavar="FILE", help="draw the schedule (.png or .svg)")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(handler=cmd_plan)


def cmd_validate(args: argparse.Namespace) -> int:
    cell = open_cell(args.cell)
    adapters = {name: kind.name for name, (kind, _) in adapter_choices(cell).items()}
    summary = {
        "cell": cell.name, "file": cell.source, "valid": True,
        "agents": {a.name: a.kind for a in cell.agents.values()},
        "adapters": adapters,
        "locations": list(cell.locations), "paths": list(cell.paths),
        "parts": {k: p.weight for k, p in cell.parts.items()},
        "supply": {k: list(p.supply) for k, p in cell.parts.items()},
        "products": list(cell.products),
        "goal_per_cycle": [{"kind": g.kind, "at": g.at, "count": g.count} for g in cell.goal],
        "pinned": len(cell.pins),
        "retry": {"default": dataclasses.asdict(cell.retry.default),
                  "agents": {a: dataclasses.asdict(r) for a, r in cell.retry.agents.items()}},
    }
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    robots = sum(a.is_robot for a in cell.agents.values())
    goal = ", ".join(f"{g.count} {g.kind} at {g.at}" for g in cell.goal)
    print(f"{cell.name}: valid ({cell.source})")
    print(f"  agents     {len(cell.agents)} ({_count(robots, 'robot')}, "
          f"{_count(len(cell.agents) - robots, 'human')}): "
          f"{', '.join(cell.agents)}")
    print(f"  adapters   {', '.join(f'{name} {kind}' for name, kind in adapters.items())}")
    print(f"  places     {len(cell.locations)} locations, {len(cell.paths)} paths")
    parts = [f"{k} {p.weight:g} kg at {' or '.join(p.supply)}" for k, p in cell.parts.items()]
    print(f"  parts      {', '.join(parts)}")
    print(f"  products   {', '.join(cell.products) or 'none'}")
    print(f"  goal       {goal} per cycle")
    print(f"  pinned     {len(cell.pins)} term overrides")
    print(f"  retry      {cell.retry.default.describe()}")
    for agent, rule in cell.retry.agents.items():
        print(f"    {agent}: {rule.describe()}")
    return 0


def _count(n: int, thing: str) -> str:
    """'1 robot', '2 robots'."""
    return f"{n} {thing}{'' if n == 1 else 's'}"


def _fmt(v: float | str, decimals: int = 6) -> str:
    if v == "inf" or (isinstance(v, float) and math.isinf(v)):
        return "inf"
    return f"{float(v):.{decimals}f}".rstrip("0").rstrip(".")


def cmd_costs(args: argparse.Namespace) -> int:
    cell = open_cell(args.cell)
    if args.kind is not None and args.kind not in cell.kinds():
        raise ShopfloorError(f"--kind: unknown part kind '{args.kind}' in {cell.source} "
                             f"(kinds: {', '.join(cell.kinds())})")
    doc = cost_table(CostModel(cell, computed=args.computed), args.kind)
    if args.json:
        print(json.dumps(doc, indent=2))
        return 0
    pinned = {(e["agent"], e["action"], e["place"]): e["total"]
              for e in cost_table(CostModel(cell), args.kind)["entries"]} if args.computed else {}
    by = {(e["agent"], e["action"], e["place"]): e for e in doc["entries"]}

    def cell_text(agent: str, action: str, place: str) -> str:
        e = by[(agent, action, place)]
        text = _fmt(e["total"])
        if e["terms"]["F_I"] == "inf" and e["informed_total"] != "inf":
            text = f"{_fmt(e['informed_total'])}/inf"  # the paper's notation: known/unknown
        if args.computed and pinned[(agent, action, place)] != e["total"]:
            text += f" ({_fmt(pinned[(agent, action, place)])})"
        return text

    mode = "computed from the equations (pinned value in brackets)" if args.computed else \
        "with the cell's pinned terms"
    print(f"{cell.name}: costs {mode}")
    others = [k for k in doc["kinds"] if k != doc["kind"]]
    origin = f"from {' or '.join(doc['from'])}"
    if doc["kind_chosen_as"] == "heaviest":
        print(f"for part kind {doc['kind']} ({origin}), the heaviest"
              + (f" (--kind for another: {', '.join(others)})" if others else ""))
    else:
        print(f"for part kind {doc['kind']} ({origin})")
    for title, action, places in (("PICK/PLACE (Table II)", "pick", list(cell.locations)),
                                  ("MOVE (Table III)", "move", list(cell.paths))):
        print(f"\n{title}")
        print("  " + f"{'':<10}" + "".join(f"  {p:>22}" for p in places))
        for agent in cell.agents:
            row = []
            for place in places:
                text = cell_text(agent, action, place)
                if action == "pick":
                    other = cell_text(agent, "place", place)
                    text = text if other == text else f"{text}|{other}"
                row.append(f"  {text:>22}")
            print(f"  {agent:<10}" + "".join(row))
    print("\nCOOPERATE")
    for t in doc["cooperative"]:
        members = " + ".join(f"{m['agent']} {_fmt(m['total'])}" for m in t["members"])
        print(f"  {' guides '.join(t['agents'])} placing {t['kind']} at {t['place']}: "
              f"C_P {_fmt(t['C_P'])} x mean({members}) = {_fmt(t['total'])}")
    print("\nTERMS (* pinned; pick/place rows are merged where they agree)")
    wide = max(len(w) for w in ("agent", *cell.agents))  # columns as wide as their names
    room = max(len(w) for w in ("place", *cell.locations, *cell.paths))
    print(f"  {'agent':<{wide}} {'action':<10} {'place':<{room}} " +
          " ".join(f"{t:>7}" for t in ("F_S", "F_I", "F_R", "R_R", "C_I", "C_S")) +
          "    total  D (g: cell file, m: capability map)")
    for e in doc["entries"]:
        twin = by.get((e["agent"], "place", e["place"])) if e["action"] == "pick" else None
        if e["action"] == "place" and by[(e["agent"], "pick", e["place"])]["terms"] == e["terms"]:
            continue
        action = "pick/place" if twin and twin["terms"] == e["terms"] else e["action"]
        terms = " ".join(f"{_fmt(v) + ('*' if e['origin'][t] == 'pinned' else ''):>7}"
                         for t, v in e["terms"].items())
        d = ""
        if e["D"]:
            tag = "m" if e["D"]["source"] == "capability map" else "g"
            d = "  " + ",".join(_fmt(v) for v in e["D"]["values"]) + f" {tag}"
        print(f"  {e['agent']:<{wide}} {action:<10} {e['place']:<{room}} {terms} "
              f"{_fmt(e['total']):>8}{d}")
    return 0


def cmd_pddl(args: argparse.Namespace) -> int:
    from runtime.planning.pddl import domain, problem, task_scale

    cell = open_cell(args.cell)
    cycles = args.cycles
    state, units = initial_state(cell, cycles), goal_units(cell, cycles)
    model = CostModel(cell, computed=args.computed)
    bindings = bind_units(cell, state, units)
    task = build_task(cell, model, state, [(u, bindings[i]) for i, u in enumerate(units)])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    name = f"{cell.name}-{cycles}"
    files = {
        "domain.pddl": domain(),
        "problem.pddl": problem(task, name, scale=task_scale(task)),
        "domain-temporal.pddl": domain(temporal=True, durations=cell.execution.durations),
        "problem-temporal.pddl": problem(task, name, temporal=True),
    }
    for fname, text in files.items():
        (out / fname).write_text(text)
        print(out / fname)
    return 0


def plan_document(cell: Cell, plan, sched) -> dict:
    """The `shopfloor plan --json` document (a stable contract)."""
    slots = {s.step.index: s for s in sched.slots}
    return {
        "cell": cell.name, "planner": plan.planner, "objective": plan.objective,
        "optimal": plan.optimal,
        "total_cost": round(plan.total_cost, 6),
        "lower_bound": None if plan.lower_bound is None else round(plan.lower_bound, 6),
        "gap": None if plan.gap is None else round(plan.gap, 6),
        "makespan": sched.makespan, "seconds": round(plan.seconds, 3),
        "first_plan_seconds": None if plan.first_seconds is None else round(plan.first_seconds, 3),
        "source": plan.source, "detail": plan.detail,
        "steps": [{"index": s.index, "action": s.action, "paper_action": s.paper_action,
                   "agents": list(s.agents), "args": list(s.args), "cost": round(s.cost, 6),
                   "start": slots[s.index].start, "end": slots[s.index].end,
                   "after": sorted(slots[s.index].after)} for s in plan.steps],
    }


def cmd_plan(args: argparse.Namespace) -> int:
    cell = open_cell(args.cell)
    cycles = args.cycles

    log = logging.getLogger("plan")

    def progress(msg: str) -> None:
        if not args.quiet:
            log.info("%s", msg)

    plan = solve(cell, initial_state(cell, cycles), goal_units(cell, cycles), planner=args.planner,
                 time_limit=args.time_limit, computed=args.computed, progress=progress,
                 objective=args.objective)
    sched = schedule(cell, plan.steps)
    if args.gantt:
        from runtime.planning.gantt import draw

        progress(f"Gantt chart written to {draw(sched, args.gantt, f'{cell.name}, {cycles} cycle(s)')}")
    if args.json:
        print(json.dumps(plan_document(cell, plan, sched), indent=2))
        return 0
    slots = {s.step.index: s for s in sched.slots}
    print(f"{cell.name}: {cycles} cycle(s), planner {plan.planner}")
    print(f"  {'#':>3}  {'agents':<16} {'action':<10} {'cost':>9} {'start':>7} {'end':>7}  what")
    for s in plan.steps:
        sl = slots[s.index]
        print(f"  {s.index:>3}  {','.join(s.agents):<16} {s.action:<10} {_fmt(s.cost):>9} "
              f"{sl.start:>7.1f} {sl.end:>7.1f}  {describe(s)}")
    bound = "none" if plan.lower_bound is None else _fmt(plan.lower_bound)
    status = "optimal (proven)" if plan.optimal else \
        f"not proven optimal (bound {bound}, gap {'-' if plan.gap is None else _fmt(plan.gap)})"
    first = "" if plan.first_seconds is None else f", first valid plan at {plan.first_seconds:.2f} s"
    print(f"total cost {_fmt(plan.total_cost)}, {status}; makespan {sched.makespan:g} s "
          f"(sequential {sum(cell.duration(s.action) for s in plan.steps):g} s); "
          f"planned in {plan.seconds:.2f} s{first}, by {plan.source or plan.planner}")
    print(f"  {plan.detail}")
    return 0
