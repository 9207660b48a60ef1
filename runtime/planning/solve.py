"""Planning strategies: from a state and goal units to a validated plan.

`fd-opt` (the default) removes the blow-up that identical parts cause:

1. Parts of one kind are interchangeable, so each task holds only the parts in play plus one
   fresh supply part per kind still needed (`task.needed_parts`).
2. Goal units are planned one at a time, each optimally (A* + LM-cut) from the state the
   previous one left, earlier units staying achieved.
3. The flow bound (`runtime.planning.bound`) of the whole goal is computed; when it equals the plan's
   cost, the plan is proven optimal. Otherwise the monolithic optimal search gets the rest of
   the time budget, and if it cannot finish the plan is reported with its bound.

`fd-mono` is the straightforward encoding (every part, all units at once, A* + LM-cut), `lama`
is Fast Downward's anytime LAMA on it, `popf` is POPF on its temporal form.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import replace

from runtime.cell.actions import Atom, ground
from runtime.cell.model import Cell
from runtime.errors import PlanningError
from runtime.planning.backends.base import BackendResult, BackendStatus
from runtime.planning.backends.fast_downward import FastDownward
from runtime.planning.backends.popf import Popf
from runtime.planning.costs import CostModel
from runtime.planning.diagnose import explain_unreachable
from runtime.planning.pddl import problem
from runtime.planning.plan import Plan, Step, validate
from runtime.planning.task import (
    State,
    Task,
    Unit,
    achieved,
    bind_units,
    build_task,
    knowledge_of,
    needed_parts,
    part_index,
)

PLANNERS = ("fd-opt", "fd-mono", "lama", "popf")
_CACHE_SIZE = 512
_SOLVED: OrderedDict[str, BackendResult] = OrderedDict()  # unit task text -> optimal result
_TOLERANCE = 1e-6
Progress = Callable[[str], None]


def solve(cell: Cell, state: State, units: list[Unit], *, planner: str = "fd-opt",
          time_limit: float = 60.0, computed: bool = False,
          unavailable: frozenset[str] = frozenset(),
          banned: frozenset[tuple[str, str, str]] = frozenset(),
          progress: Progress | None = None) -> Plan:
    """Plan from `state` to every unit of `units`. Raises PlanningError when there is none."""
    if planner not in PLANNERS:
        raise PlanningError(f"unknown planner '{planner}'", f"choose one of {', '.join(PLANNERS)}")
    say = progress or (lambda _msg: None)
    model = CostModel(cell, knowledge=knowledge_of(state), computed=computed,
                      unavailable=unavailable, banned=banned)
    start = time.monotonic()
    bindings = bind_units(cell, state, units)
    if len(bindings) < len(units):
        raise PlanningError("no plan", explain_unreachable(cell, model, state, units))
    full = build_task(cell, model, state, [(u, bindings[i]) for i, u in enumerate(units)])
    if planner == "fd-opt":
        plan = _by_unit(cell, model, state, units, bindings, time_limit, say)
    else:
        backend = Popf(cell.execution.durations) if planner == "popf" else FastDownward()
        reason = backend.available()
        if reason:
            raise PlanningError(f"planner {planner} is not available", reason)
        say(f"{planner}: searching the whole task ({len(units)} units)")
        result = backend.solve(full, time_limit, optimal=planner == "fd-mono")
        plan = _result_plan(full, result, planner, cell, model, state, units)
    plan.bindings = bindings
    say("bound: solving the flow relaxation")
    bound = _lower_bound(full, state, units, plan.total_cost)
    if bound is None:
        raise PlanningError("no plan", explain_unreachable(cell, model, state, units))
    plan.lower_bound = max(bound, plan.lower_bound or 0.0)
    if not plan.optimal and plan.total_cost - plan.lower_bound <= _TOLERANCE * max(1, len(plan.steps)):
        plan.optimal, plan.detail = True, "proven optimal: cost equals the flow lower bound"
    if not plan.optimal and planner == "fd-opt":
        left = time_limit - (time.monotonic() - start)
        if left > 1:
            say(f"fd-opt: gap {plan.total_cost - plan.lower_bound:.3f}; "
                f"monolithic A* for the remaining {left:.0f} s")
            mono = FastDownward().solve(full, left, optimal=True)
            if mono.status is BackendStatus.SOLVED:
                better = _result_plan(full, mono, planner, cell, model, state, units)
                better.bindings = bindings
                better.lower_bound = better.total_cost
                better.detail = "proven optimal by monolithic A* + LM-cut"
                plan = better
            elif mono.lower_bound is not None:
                plan.lower_bound = max(plan.lower_bound, mono.lower_bound)
        if not plan.optimal:
            plan.detail = (f"not proven optimal: cost {plan.total_cost:.3f}, "
                           f"lower bound {plan.lower_bound:.3f}")
    plan.seconds = time.monotonic() - start
    return plan


def _lower_bound(full, state: State, units: list[Unit], upper: float) -> float | None:
    from runtime.planning.bound import lower_bound  # scipy's MILP loads only when a bound is asked for

    return lower_bound(full, state, units, upper)


def _by_unit(cell: Cell, model: CostModel, state: State, units: list[Unit],
             bindings: dict[int, str], time_limit: float, say: Progress) -> Plan:
    """Plan goal units one at a time, each optimally, carrying the state forward.

    Parts of units already done stay out of later tasks, so from the third cycle on the tasks
    repeat up to part names; a repeated task reuses its plan instead of searching again (also
    across calls: replanning at run time meets the same tasks again).
    """
    start, steps, current = time.monotonic(), [], state
    all_optimal = True
    for j in range(len(units)):
        if achieved(current, units[j], bindings[j]):
            continue
        left = time_limit - (time.monotonic() - start)
        if left <= 0:
            raise PlanningError("no plan", f"time limit of {time_limit:g} s reached at unit {j + 1}")
        done = {bindings[i] for i in range(j) if achieved(current, units[i], bindings[i])}
        goal = [(units[i], bindings[i]) for i in range(j + 1) if bindings[i] not in done]
        parts = needed_parts(cell, current, [p for _, p in goal]) - done
        sub, names = _canonical(build_task(cell, model, current, goal, parts))
        key = problem(sub, "unit")
        result = _SOLVED.get(key)
        if result is not None:
            _SOLVED.move_to_end(key)
            say(f"fd-opt: unit {j + 1}/{len(units)} repeats an earlier task: plan reused")
        else:
            result = FastDownward().solve(sub, left, optimal=True)
            say(f"fd-opt: unit {j + 1}/{len(units)} ({units[j].kind} at {units[j].at}) "
                f"{result.status} in {result.seconds:.2f} s")
            if result.status is BackendStatus.SOLVED and result.optimal:
                _SOLVED[key] = result
                if len(_SOLVED) > _CACHE_SIZE:
                    _SOLVED.popitem(last=False)
        if result.status is not BackendStatus.SOLVED:
            raise PlanningError("no plan", result.detail if result.status is not BackendStatus.UNSOLVABLE
                                else explain_unreachable(cell, model, current, units[j:]))
        all_optimal &= result.optimal
        sub_steps, _ = validate(sub, result.steps)
        for step in sub_steps:  # back to real part names; carry the whole state forward
            real = replace(step, args=tuple(names.get(a, a) for a in step.args))
            current = ground(real.action, real.args).apply(current)
            steps.append(real)
    numbered = [replace(s, index=i) for i, s in enumerate(steps, 1)]
    # One unit planned optimally over interchangeable parts is optimal for the whole task.
    single = len(units) - sum(achieved(state, u, bindings[i]) for i, u in enumerate(units)) <= 1
    return Plan(numbered, "fd-opt", single and all_optimal, None, time.monotonic() - start,
                current, "proven optimal by A* + LM-cut" if single and all_optimal else "")


def _canonical(task: Task) -> tuple[Task, dict[str, str]]:
    """Rename parts to `<kind>_<rank>` within the task; return it and the way back."""
    ranks: dict[str, int] = {}
    to_canon: dict[str, str] = {}
    for p in task.objects["part"]:  # already sorted by index
        kind = part_index(p)[0]
        ranks[kind] = ranks.get(kind, 0) + 1
        to_canon[p] = f"{kind}_{ranks[kind]}"

    def rename(atoms: frozenset[Atom]) -> frozenset[Atom]:
        return frozenset(tuple(to_canon.get(t, t) for t in a) for a in atoms)

    objects = {**task.objects, "part": tuple(to_canon[p] for p in task.objects["part"])}
    canon = Task(objects, task.static, rename(task.init), rename(task.goal), task.costs)
    return canon, {v: k for k, v in to_canon.items()}


def _result_plan(full, result: BackendResult, planner: str, cell: Cell, model: CostModel,
                 state: State, units: list[Unit]) -> Plan:
    if result.status is BackendStatus.UNSOLVABLE:
        raise PlanningError("no plan", explain_unreachable(cell, model, state, units))
    if result.status is not BackendStatus.SOLVED:
        raise PlanningError(f"{planner} found no plan", result.detail)
    steps, final = validate(full, [Step(s.action, s.args) for s in result.steps])
    detail = "proven optimal by A* + LM-cut" if result.optimal else result.detail
    return Plan(steps, planner, result.optimal, result.lower_bound, result.seconds, final, detail)
