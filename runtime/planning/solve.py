"""Planning strategies: from a state and goal units to a validated plan.

First, for every planner, a relaxed reachability check (`diagnose.blocked`) proves in
milliseconds the impossibilities it can see and names their cause.

`fd-opt` (the default) removes the blow-up that identical parts cause:

1. Parts of one kind are interchangeable, so each task holds only the parts in play plus one
   fresh supply part per kind still needed (`task.Frontier`).
2. Goal units are planned one at a time, each optimally (A*) from the state the
   previous one left, earlier units staying achieved.
3. The flow bound (`runtime.planning.bound`) of the whole goal is computed; when it equals the plan's
   cost, the plan is proven optimal. Otherwise, on a small task (a few goal units), the
   monolithic optimal search gets the rest of the time budget; a plan not proven is reported
   with its bound.

Optimality is never taken on a planner's word: a plan is `optimal` when its exact cost (the sum
of the cost model's figures, not the integers a planner searched with) meets a sound lower
bound within `PROOF_TOLERANCE`. The bounds are A*'s, converted to real costs soundly
(`pddl.Scale`), and the flow bound, computed on the exact costs.

Among the candidate plans for a unit (other allocations, see `_by_unit`) the objective
chooses: the cheapest and, among equally cheap ones, the shortest schedule (`cost`), or a
shorter schedule at a higher cost (`makespan`, `balanced`). One deadline covers every sub-call.

`fd-mono` is the straightforward encoding (every part, all units at once, A*), `lama`
is Fast Downward's anytime LAMA on it, `popf` is POPF on its temporal form.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import replace

from runtime.cell.actions import BY_NAME, PREDICATES, Atom, ground
from runtime.cell.model import Cell
from runtime.errors import NoPlanError, PlanningError
from runtime.planning.backends.base import BackendResult, BackendStatus
from runtime.planning.backends.fast_downward import FastDownward
from runtime.planning.backends.popf import Popf
from runtime.planning.costs import CostModel
from runtime.planning.diagnose import blocked, explain_unreachable
from runtime.planning.plan import Plan, PlanStep, Step, validate
from runtime.planning.schedule import Timeline
from runtime.planning.task import (
    Frontier,
    State,
    Task,
    Unit,
    achieved,
    bind_units,
    build_task,
    knowledge_of,
    part_index,
)

PLANNERS = ("fd-opt", "fd-mono", "lama", "popf")
OBJECTIVES = ("cost", "makespan", "balanced")
_CACHE_SIZE = 512
_SOLVED: OrderedDict[tuple, BackendResult] = OrderedDict()  # unit task -> A*'s result
# A gap this small is float noise (sums of costs, the MILP solver's own 1e-6 gap), not a cost
# difference; relative to the cost for long plans, whose sums carry more of it.
PROOF_TOLERANCE = 1e-6
# Monolithic A* is tried where it has a chance: it gives up at 3 to 5 cycles of the paper cell.
_MONO_UNITS = 6
Progress = Callable[[str], None]


def solve(cell: Cell, state: State, units: list[Unit], *, planner: str = "fd-opt",
          time_limit: float = 60.0, computed: bool = False,
          unavailable: frozenset[str] = frozenset(),
          banned: frozenset[tuple[str, str, str]] = frozenset(),
          progress: Progress | None = None, objective: str = "cost") -> Plan:
    """Plan from `state` to every unit of `units` within `time_limit` seconds of wall-clock
    time, every sub-call included. Raises NoPlanError when no plan exists, PlanningError when
    none was found in time or the planner cannot run.

    `objective` (fd-opt only): `cost` finds a cost-optimal plan and breaks ties by makespan;
    `makespan` and `balanced` trade cost for a shorter schedule (see `_choose`)."""
    start = time.monotonic()
    deadline = start + time_limit
    if planner not in PLANNERS:
        raise PlanningError(f"unknown planner '{planner}'", f"choose one of {', '.join(PLANNERS)}")
    if objective not in OBJECTIVES or (objective != "cost" and planner != "fd-opt"):
        raise PlanningError(f"objective '{objective}' is not available with {planner}",
                            f"choose one of {', '.join(OBJECTIVES)}; only fd-opt weighs makespan")
    say = progress or (lambda _msg: None)
    model = CostModel(cell, knowledge=knowledge_of(state), computed=computed,
                      unavailable=unavailable, banned=banned)
    bindings = bind_units(cell, state, units)
    if len(bindings) < len(units):
        raise NoPlanError("no plan", explain_unreachable(cell, model, state, units))
    cause = blocked(cell, model, state, units)  # a proof, and cheaper than any search
    if cause:
        raise NoPlanError("no plan", cause)
    full = build_task(cell, model, state, [(u, bindings[i]) for i, u in enumerate(units)])
    if planner == "fd-opt":
        plan = _by_unit(cell, model, state, units, bindings, deadline, time_limit, say, objective)
    else:
        backend = Popf(cell.execution.durations) if planner == "popf" else FastDownward()
        reason = backend.available()
        if reason:
            raise PlanningError(f"planner {planner} is not available", reason)
        say(f"{planner}: searching the whole task ({len(units)} units)")
        result = backend.solve(full, deadline - time.monotonic(), optimal=planner == "fd-mono")
        plan = _result_plan(full, result, planner, cell, model, state, units, time_limit)
    plan.bindings, plan.objective = bindings, objective
    if time.monotonic() < deadline:
        say("bound: solving the flow relaxation")
        _settle(plan, _lower_bound(full, state, units, plan.total_cost, deadline, say),
                "the flow lower bound")
    left = deadline - time.monotonic()
    if not plan.optimal and planner == "fd-opt" and left > 1 and len(units) <= _MONO_UNITS:
        say(f"fd-opt: gap {plan.total_cost - (plan.lower_bound or 0.0):.6f}; "
            f"monolithic A* for the remaining {left:.0f} s")
        mono = FastDownward().solve(full, left, optimal=True)
        if mono.status is BackendStatus.SOLVED:
            other = _result_plan(full, mono, planner, cell, model, state, units, time_limit)
            if other.total_cost < plan.total_cost:  # exact costs decide, not A*'s integers
                other.bindings = bindings
                _settle(other, plan.lower_bound, "the flow lower bound")
                plan = other
        _settle(plan, mono.lower_bound, "the monolithic A* bound")
    if not plan.optimal:
        bound = "none" if plan.lower_bound is None else f"{plan.lower_bound:.6f}"
        plan.detail = f"not proven optimal: cost {plan.total_cost:.6f}, lower bound {bound}"
    plan.seconds = time.monotonic() - start
    return plan


def gap_closed(cost: float, bound: float | None) -> bool:
    """Whether a sound lower bound proves a plan of exact cost `cost` optimal."""
    return bound is not None and cost - bound <= PROOF_TOLERANCE + 1e-9 * abs(cost)


def _settle(plan: Plan, bound: float | None, source: str) -> None:
    """Raise the plan's lower bound to `bound` (sound, from `source`); mark the plan optimal
    when its exact cost meets it. An infinite bound beside a valid plan could only be a bug: it
    proves nothing."""
    if bound is None or math.isinf(bound):
        return
    if plan.lower_bound is None or bound > plan.lower_bound:
        plan.lower_bound = min(bound, plan.total_cost)  # above the cost only by float noise
    if not plan.optimal and gap_closed(plan.total_cost, bound):
        plan.optimal, plan.detail = True, f"proven optimal: cost equals {source}"


def _lower_bound(full: Task, state: State, units: list[Unit], upper: float, deadline: float,
                 say: Progress) -> float | None:
    from runtime.planning.bound import lower_bound  # scipy's MILP loads only when a bound is asked for

    try:
        return lower_bound(full, state, units, upper, deadline)
    except PlanningError as err:  # no bound is no reason to withhold the plan
        say(f"bound: {err}")
        return None


def _by_unit(cell: Cell, model: CostModel, state: State, units: list[Unit],
             bindings: dict[int, str], deadline: float, time_limit: float, say: Progress,
             objective: str) -> Plan:
    """Plan goal units one at a time, each optimally, carrying the state forward.

    Parts of units already done stay out of later tasks, so from the third cycle on the tasks
    repeat up to part names; a repeated task reuses its plan instead of searching again (also
    across calls: replanning at run time meets the same tasks again).

    Each unit has candidate plans: A*'s, and A*'s with each agent it used left out of this
    unit (other allocations, each optimal for its task). The objective picks among them by
    their exact cost and by when they would finish on the schedule so far (`_choose`).
    """
    start, steps = time.monotonic(), []
    frontier, timeline = Frontier(cell, state), Timeline(cell)
    without: dict[str, CostModel] = {}  # agent -> the model with that agent left out
    bound: float | None = None

    def unit_plan(m: CostModel, j: int, parts: set[str],
                  cap: float = math.inf) -> tuple[Task, dict, BackendResult]:
        sub, names = _canonical(build_task(cell, m, frontier.substate(parts),
                                           [(units[j], bindings[j])]))
        key = _key(sub)
        result = _SOLVED.get(key)
        if result is not None:
            _SOLVED.move_to_end(key)
            return sub, names, result
        left = min(deadline - time.monotonic(), cap)
        result = FastDownward().solve(sub, left, optimal=True) if left > 0 else \
            BackendResult(BackendStatus.TIMEOUT)
        say(f"fd-opt: unit {j + 1}/{len(units)} ({units[j].kind} at {units[j].at}"
            f"{'' if m is model else ', another allocation'}) {result.status} in "
            f"{result.seconds:.2f} s")
        if result.status is BackendStatus.SOLVED:
            _SOLVED[key] = result
            if len(_SOLVED) > _CACHE_SIZE:
                _SOLVED.popitem(last=False)
        return sub, names, result

    for j, unit in enumerate(units):
        if j:  # every earlier unit is achieved now, and its part stays out of later tasks
            frontier.retire(bindings[j - 1])
        if frontier.achieved(unit, bindings[j]):
            continue
        if deadline - time.monotonic() <= 0:
            raise PlanningError(f"no plan found within {time_limit:g} s", f"the time ran out "
                                f"at unit {j + 1} of {len(units)} (not proven impossible)")
        parts = frontier.task_parts([bindings[j]])
        sub, names, result = unit_plan(model, j, parts)
        if result.status is BackendStatus.UNSOLVABLE:
            raise NoPlanError("no plan", explain_unreachable(cell, model, frontier.state, units[j:]))
        if result.status is BackendStatus.TIMEOUT:
            raise PlanningError(f"no plan found within {time_limit:g} s", f"the time ran out "
                                f"at unit {j + 1} of {len(units)} (not proven impossible)")
        if result.status is not BackendStatus.SOLVED:
            raise PlanningError(f"no plan found for unit {j + 1} of {len(units)}", result.detail)
        bound = result.lower_bound
        # every candidate is a plan for this very task (the same parts, the same names)
        candidates = [_real(sub, result.steps, names, len(steps))]
        for agent in sorted({a for st in candidates[0] for a in st.agents}):
            if objective == "cost" and not _replaceable(agent, candidates[0], sub):
                continue  # no equally cheap allocation without it: no tie to break
            if agent not in without:
                without[agent] = replace(model, unavailable=model.unavailable | {agent}, memo={})
            # optional: a search may not take the time the remaining units need
            _, _, alt = unit_plan(without[agent], j, parts, max(0.5, 3 * result.seconds))
            if alt.status is BackendStatus.SOLVED:
                candidates.append(_real(sub, alt.steps, names, len(steps)))
        chosen = _choose(candidates, timeline, objective, cell)
        timeline.add(chosen)
        for step in chosen:  # carry the whole state forward
            frontier.apply(step.action, step.args)
        steps += chosen
    plan = Plan(steps, "fd-opt", False, None, time.monotonic() - start, frontier.state)
    # One unit planned over interchangeable parts: A*'s bound for it bounds the whole task.
    if len(units) - sum(achieved(state, u, bindings[i]) for i, u in enumerate(units)) <= 1:
        _settle(plan, 0.0 if not steps else bound, "the A* bound")
    return plan


def _replaceable(agent: str, steps: list[PlanStep], task: Task) -> bool:
    """Whether another agent could do each of `agent`'s steps at exactly its cost: the sign
    of an allocation as cheap as this one without `agent` (interchangeable agents)."""
    costs = task.costs
    for st in steps:
        if agent not in st.agents:
            continue
        key = ground(st.action, st.args).cost_key
        if not any(b != agent and costs.get(tuple(b if x == agent else x for x in key)) == st.cost
                   for b in task.objects["agent"]):
            return False
    return True


def _real(sub: Task, found: list[Step], names: dict[str, str], done: int) -> list[PlanStep]:
    """A unit's plan, validated on its task, in real part names, numbered after `done`."""
    checked, _ = validate(sub, found)
    return [replace(st, index=done + i, args=_renamed(st.action, st.args, names))
            for i, st in enumerate(checked, 1)]


def _choose(candidates: list[list[PlanStep]], timeline: Timeline, objective: str,
            cell: Cell) -> list[PlanStep]:
    """The candidate the objective prefers. `cost`: the cheapest, and among the equally cheap
    (exact costs, within float noise) the one that ends the schedule soonest; `makespan`: the
    one that ends it soonest, then the cheapest; `balanced`: the least cost + w * end time,
    w the cell's cost per second of work (`time_weight`)."""
    scored = []
    for steps in candidates:
        cost, end = sum(st.cost for st in steps), timeline.finish(steps)
        scored.append((cost, end, steps))
    cheapest = min(c for c, _, _ in scored)
    if objective == "cost":
        return min((x for x in scored if gap_closed(x[0], cheapest)), key=lambda x: x[1])[2]
    if objective == "makespan":
        return min(scored, key=lambda x: (x[1], x[0]))[2]
    w = time_weight(cell)
    return min(scored, key=lambda x: x[0] + w * x[1])[2]


def time_weight(cell: Cell) -> float:
    """Cost units per second for `balanced`: the mean action cost per second of the mean
    action duration, so a second of makespan weighs what a second of work costs."""
    costs = list(build_task(cell, CostModel(cell), frozenset(), [], parts=set()).costs.values())
    durations = [d for d in cell.execution.durations.values() if d > 0]
    if not costs or not durations:
        return 0.0
    return (sum(costs) / len(costs)) / (sum(durations) / len(durations))


def _key(task: Task) -> tuple:
    """A task as a dictionary key: equal keys, equal tasks, exact costs included."""
    return (tuple(task.objects.items()), task.static, task.init, task.goal,
            frozenset(task.costs.items()))


def _canonical(task: Task) -> tuple[Task, dict[str, str]]:
    """Rename parts to `<kind>_<rank>` within the task; return it and the way back. Only
    arguments that are parts are renamed: a kind or a place may have a part's name."""
    ranks: dict[str, int] = {}
    to_canon: dict[str, str] = {}
    for p in task.objects["part"]:  # already sorted by index
        kind = part_index(p)[0]
        ranks[kind] = ranks.get(kind, 0) + 1
        to_canon[p] = f"{kind}_{ranks[kind]}"

    def rename(atoms: frozenset[Atom]) -> frozenset[Atom]:
        return frozenset((a[0], *(to_canon.get(x, x) if t == "part" else x
                                  for t, x in zip(PREDICATES[a[0]][0], a[1:]))) for a in atoms)

    objects = {**task.objects, "part": tuple(to_canon[p] for p in task.objects["part"])}
    canon = Task(objects, task.static, rename(task.init), rename(task.goal), task.costs)
    return canon, {v: k for k, v in to_canon.items()}


def _renamed(action: str, args: tuple[str, ...], parts: dict[str, str]) -> tuple[str, ...]:
    """A step's arguments with its parts renamed through `parts`."""
    return tuple(parts.get(a, a) if t == "part" else a for (_, t), a in zip(BY_NAME[action].params, args))


def _result_plan(full: Task, result: BackendResult, planner: str, cell: Cell, model: CostModel,
                 state: State, units: list[Unit], time_limit: float) -> Plan:
    if result.status is BackendStatus.UNSOLVABLE:
        raise NoPlanError("no plan", explain_unreachable(cell, model, state, units))
    if result.status is BackendStatus.TIMEOUT:
        raise PlanningError(f"no plan found within {time_limit:g} s",
                            f"{planner} ran out of time (not proven impossible)")
    if result.status is not BackendStatus.SOLVED:
        raise PlanningError(f"{planner} found no plan", f"{result.detail} (not proven impossible)")
    steps, final = validate(full, [Step(s.action, s.args) for s in result.steps])
    plan = Plan(steps, planner, False, None, result.seconds, final, result.detail)
    _settle(plan, result.lower_bound, "the A* bound")
    return plan
