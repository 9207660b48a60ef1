"""The planner against an independent reference, on cells and states nobody tuned it for.

A *case* is a random valid cell (`runtime.cell.synthetic`) and a state reachable in it: the
start, or the state after a random prefix of a plan, with the faults a run meets (an action
that failed and is banned where it failed, an agent lost). Its *reference* is the exact
optimum by monolithic A* on LM-cut (Fast Downward, the whole task at once) over every way of
binding the goal units to parts: the flow bound and the unit-by-unit search (A* on another
heuristic) share no code with it.

`check` compares the planner with a reference: every flow bound (with and without the
openings split, with and without an upper cost) at or below the optimum, and every plan
the planner calls optimal costing the optimum. The cases and their references are kept as a
regression corpus (`tests/corpora/planning_bounds.json`, written by
`tools/bound_corpus.py`); the tests read it and also check fresh seeds live.
"""

from __future__ import annotations

import math
import random
import time
from dataclasses import dataclass, field
from itertools import combinations
from typing import Any

from runtime.cell.actions import ground
from runtime.cell.loader import parse_cell
from runtime.cell.model import Cell
from runtime.cell.synthetic import random_cell
from runtime.errors import NoPlanError, PlanningError
from runtime.planning.backends.base import BackendStatus
from runtime.planning.backends.fast_downward import FastDownward
from runtime.planning.bound import flow_bound
from runtime.planning.costs import CostModel
from runtime.planning.plan import Step, cost_place, validate
from runtime.planning.task import (
    State,
    Unit,
    bind_units,
    build_task,
    goal_units,
    initial_state,
    kind_chain,
    knowledge_of,
    locations,
    parts_in,
)

TOL = 1e-6


@dataclass
class Case:
    """A cell document, a state in it, its goal units and the faults met so far."""

    seed: int
    doc: dict[str, Any]
    state: list[list[str]]
    units: list[list[str]]
    banned: list[list[str]] = field(default_factory=list)
    unavailable: list[str] = field(default_factory=list)

    @property
    def cell(self) -> Cell:
        return parse_cell(self.doc, f"random_{self.seed}")

    def problem(self) -> tuple[Cell, State, list[Unit], CostModel]:
        cell = self.cell
        state = frozenset(tuple(a) for a in self.state)
        units = [Unit(k, at) for k, at in self.units]
        model = CostModel(cell, knowledge=knowledge_of(state),
                          unavailable=frozenset(self.unavailable),
                          banned=frozenset(tuple(b) for b in self.banned))
        return cell, state, units, model


@dataclass(frozen=True)
class Reference:
    """The optimum's bracket from monolithic A* over every binding: `upper` a plan's exact
    cost, `lower` a sound bound (equal where the integer costs are exact); both inf when A*
    proved every binding unreachable; None when A* did not finish in time."""

    upper: float | None
    lower: float | None

    @property
    def known(self) -> bool:
        return self.upper is not None and self.lower is not None


def make_case(seed: int, *, agents: tuple[int, int] = (2, 4), kinds: tuple[int, int] = (1, 4),
              stages: tuple[int, int] = (1, 3), cycles: int = 1,
              plan_limit: float = 1.0) -> Case:
    """A random cell and a reachable state in it: with probability 1/4 the start, else after a
    random prefix of a plan for it (our own, within `plan_limit` s: any valid one will do),
    with a ban on the step that follows (a failure there) at probability 0.3 and a lost agent
    at 0.15."""
    from runtime.planning.solve import solve

    rng = random.Random(seed * 7919 + 1)
    doc = random_cell(seed, agents=agents, kinds=kinds, stages=stages)
    cell = parse_cell(doc, f"random_{seed}")
    state, units = initial_state(cell, cycles), goal_units(cell, cycles)
    case = Case(seed, doc, _atoms(state), [[u.kind, u.at] for u in units])
    if rng.random() < 0.25:
        return case
    try:
        plan = solve(cell, state, units, time_limit=plan_limit, relaxation_first=True)
    except PlanningError:
        return case
    cut = rng.randint(0, len(plan.steps))
    now = set(state)
    for step in plan.steps[:cut]:
        g = ground(step.action, step.args)
        now = (now - g.delete) | g.add
    case.state = _atoms(frozenset(now))
    if cut < len(plan.steps) and rng.random() < 0.3:
        case.banned = [list(cost_place(plan.steps[cut]))]
    if rng.random() < 0.15:
        case.unavailable = [rng.choice(sorted(cell.agents))]
    return case


def _atoms(state: State) -> list[list[str]]:
    return sorted(list(a) for a in state)


def reference(case: Case, time_limit: float = 30.0) -> Reference:
    """Monolithic A* for every binding of the units to distinct parts that could serve them
    (untouched supply parts of one kind at one place count once: they are interchangeable);
    the least over the bindings. Unknown (None) when any A* run does not finish."""
    cell, state, units, model = case.problem()
    deadline = time.monotonic() + time_limit
    upper, lower = math.inf, math.inf
    for binding in _bindings(cell, state, units):
        task = build_task(cell, model, state, list(zip(units, binding)))
        left = deadline - time.monotonic()
        if left <= 0:
            return Reference(None, None)
        result = FastDownward(lmcut=True).solve(task, left, optimal=True)
        if result.status is BackendStatus.UNSOLVABLE:
            continue
        if result.status is not BackendStatus.SOLVED or result.lower_bound is None:
            return Reference(None, None)
        steps, _ = validate(task, [Step(s.action, s.args) for s in result.steps])
        upper = min(upper, sum(s.cost for s in steps))
        lower = min(lower, result.lower_bound)
    return Reference(upper, lower)


def _bindings(cell: Cell, state: State, units: list[Unit]) -> list[tuple[str, ...]]:
    """Every assignment of distinct candidate parts to the units, up to interchangeable
    supply parts, and up to the order of identical units."""
    kinds, where = parts_in(state), locations(state)
    candidates: dict[Unit, list[str]] = {}
    for unit in set(units):
        chain = kind_chain(cell, unit.kind)
        seen: dict[tuple[str, str], int] = {}
        picked = []
        for part in sorted(kinds, key=lambda p: (len(p), p)):
            if kinds[part] not in chain:
                continue
            place = where.get(part)
            if kinds[part] == chain[0] and place in cell.parts[chain[0]].supply:
                group = (chain[0], place)
                seen[group] = seen.get(group, 0) + 1
                if seen[group] > units.count(unit):
                    continue  # as good as one already taken
            picked.append(part)
        candidates[unit] = picked
    groups = sorted({u: units.count(u) for u in units}.items(), key=lambda x: (x[0].kind, x[0].at))
    out: list[tuple[str, ...]] = []

    def extend(i: int, taken: dict[Unit, tuple[str, ...]]) -> None:
        if i == len(groups):
            by_unit = {u: list(ps) for u, ps in taken.items()}
            out.append(tuple(by_unit[u].pop(0) for u in units))
            return
        unit, n = groups[i]
        busy = {p for ps in taken.values() for p in ps}
        for parts in combinations([p for p in candidates[unit] if p not in busy], n):
            extend(i + 1, {**taken, unit: parts})

    extend(0, {})
    return out


@dataclass
class Verdict:
    """What `check` found for one case: the figures compared, and what is wrong (empty: the
    planner agrees with the reference)."""

    bounds: dict[str, float | None]
    plans: dict[str, dict[str, Any]]
    wrong: list[str]


def check(case: Case, ref: Reference, *, time_limit: float = 20.0,
          solve_too: bool = True) -> Verdict:
    """The flow bounds, and (`solve_too`) the planner's plans, against the reference: no
    bound above the optimum, no plan called optimal that costs more, no plan cheaper than
    the optimum (that would be a wrong reference, or an invalid plan), and "no plan" only
    where the reference has none. A case without a known reference is checked for
    consistency alone: every bound at or below the plan the planner found."""
    from runtime.planning.solve import solve

    cell, state, units, model = case.problem()
    binding = bind_units(cell, state, units)
    task = build_task(cell, model, state, [(u, binding[i]) for i, u in enumerate(units)
                                           if i in binding])
    wrong: list[str] = []
    optimum = ref.upper if ref.known else None
    bounds: dict[str, float | None] = {}
    uppers = [None] + ([optimum] if optimum is not None and math.isfinite(optimum) else [])
    for upper in uppers:
        for openings in (False, True):
            name = f"flow{'+openings' if openings else ''}{'' if upper is None else ' capped'}"
            try:
                bounds[name] = flow_bound(task, state, units, upper, None, openings).value
            except PlanningError as err:
                wrong.append(f"{name}: {err}")
    plans: dict[str, dict[str, Any]] = {}
    if solve_too:
        for name, first in (("solve", False), ("solve relaxation-first", True)):
            try:
                plan = solve(cell, state, units, time_limit=time_limit,
                             unavailable=model.unavailable, banned=model.banned,
                             relaxation_first=first)
                plans[name] = {"cost": plan.total_cost, "optimal": plan.optimal,
                               "bound": plan.lower_bound}
            except NoPlanError:
                plans[name] = {"cost": math.inf, "optimal": True, "bound": math.inf}
            except PlanningError as err:
                plans[name] = {"cost": None, "optimal": False, "bound": None, "error": str(err)}
    for name, value in bounds.items():
        if value is not None and optimum is not None and value > optimum + TOL * max(1, optimum):
            wrong.append(f"{name} {value:.6f} above the optimum {optimum:.6f}")
    for name, p in plans.items():
        cost, bound = p["cost"], p["bound"]
        if optimum is None:
            if cost is not None and math.isfinite(cost):
                wrong += [f"{b} {v:.6f} above {name}'s plan {cost:.6f}" for b, v in
                          bounds.items() if v is not None and v > cost + TOL * max(1, cost)]
            continue
        if math.isinf(optimum):
            if cost is not None and math.isfinite(cost):
                wrong.append(f"{name} found a plan ({cost:.6f}) where A* proved none")
            continue
        if cost is None:
            continue  # no plan in time proves nothing
        if math.isinf(cost):
            wrong.append(f"{name} says no plan, A* found one at {optimum:.6f}")
            continue
        if cost < ref.lower - TOL * max(1, cost):
            wrong.append(f"{name}'s plan {cost:.6f} is below the optimum {ref.lower:.6f}")
        if p["optimal"] and cost > optimum + TOL * max(1, optimum):
            wrong.append(f"{name}: a false proof: {cost:.6f} called optimal, optimum "
                         f"{optimum:.6f}")
        if bound is not None and bound > optimum + TOL * max(1, optimum):
            wrong.append(f"{name}: its bound {bound:.6f} is above the optimum {optimum:.6f}")
    return Verdict(bounds, plans, wrong)
