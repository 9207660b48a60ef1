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
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import replace
from typing import TYPE_CHECKING

from runtime.cell.actions import BY_NAME, PREDICATES, Atom, ground
from runtime.cell.model import Cell
from runtime.errors import NoPlanError, PlanningError
from runtime.planning.backends.base import BackendResult, BackendStatus, end_planners
from runtime.planning.backends.fast_downward import FastDownward
from runtime.planning.backends.popf import Popf
from runtime.planning.costs import CostModel
from runtime.planning.diagnose import blocked, explain_unreachable
from runtime.planning.plan import Plan, PlanStep, Step, validate
from runtime.planning.schedule import Timeline, schedule
from runtime.planning.task import (
    Frontier,
    State,
    Task,
    Unit,
    achieved,
    bind_units,
    build_task,
    kind_chain,
    knowledge_of,
    locations,
    part_index,
    parts_in,
)

if TYPE_CHECKING:
    from runtime.planning.bound import FlowBound

PLANNERS = ("fd-opt", "fd-mono", "lama", "popf")
OBJECTIVES = ("cost", "makespan", "balanced")
_CACHE_SIZE = 512
_SOLVED: OrderedDict[tuple, BackendResult] = OrderedDict()  # unit task -> A*'s plan or proof
# A daemon plans on two threads at once (its replans, and a factory's quotes): the cache's
# look-up and eviction must not interleave.
_SOLVED_LOCK = threading.Lock()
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
          progress: Progress | None = None, objective: str = "cost",
          relaxation_first: bool = False) -> Plan:
    """Plan from `state` to every unit of `units` within `time_limit` seconds of wall-clock
    time, every sub-call included: the best valid plan found by then, with its sound lower
    bound (`Plan.lower_bound`, `Plan.gap`) and `optimal` only where the bound proves it.
    Raises NoPlanError when a proof says no plan exists, PlanningError when no valid plan was
    found in time or the planner cannot run.

    `objective` (fd-opt only): `cost` finds a cost-optimal plan and breaks ties by makespan;
    `makespan` and `balanced` trade cost for a shorter schedule (see `_choose`).

    `relaxation_first` (fd-opt, `cost`): return the flow relaxation's own solution as soon as
    it is proven optimal, without the makespan tie-break (what a replan on a running floor
    wants: a proven plan in a fraction of a second)."""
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
        plan = _anytime(cell, model, full, state, units, dict(bindings), start, deadline,
                        time_limit, say, objective, relaxation_first)
        if plan.optimal and relaxation_first:
            plan.seconds = time.monotonic() - start
            return plan
    else:
        backend = Popf(cell.execution.durations) if planner == "popf" else FastDownward()
        reason = backend.available()
        if reason:
            raise PlanningError(f"planner {planner} is not available", reason)
        say(f"{planner}: searching the whole task ({len(units)} units)")
        result = backend.solve(full, deadline - time.monotonic(), optimal=planner == "fd-mono")
        plan = _result_plan(full, result, planner, cell, model, state, units, time_limit)
        plan.bindings = bindings
        plan.first_seconds = time.monotonic() - start
    plan.objective = objective
    # The plain relaxation first: where its own solution can be carried out, that plan meets
    # it and the case split of the openings (more programs) is not needed. A plan chosen for
    # time is dearer by design: the stronger bound would not make it optimal.
    for openings in (False, True) if objective == "cost" else (False,):
        if plan.optimal or time.monotonic() >= deadline:
            break
        say(f"bound: solving the flow relaxation{' by openings' if openings else ''}")
        flow = _flow_bound(full, state, units, plan.total_cost, deadline, say, openings)
        _settle(plan, flow.value, "the flow lower bound")
        if not plan.optimal and planner == "fd-opt" and flow.walks:
            walked = _walked(cell, model, full, state, units, flow)
            if walked is not None and _better(walked, plan, objective, cell):
                say(f"bound: the relaxation's own solution is a plan, cost "
                    f"{walked.total_cost:.6f} (was {plan.total_cost:.6f})")
                walked.lower_bound, walked.first_seconds = plan.lower_bound, plan.first_seconds
                _settle(walked, flow.value, "the flow lower bound")
                plan = walked
    left = deadline - time.monotonic()
    # A cost-optimal whole-task search can settle a cost plan; a plan chosen for time is
    # dearer by design, and the search would only spend the rest of the time (and memory).
    if not plan.optimal and planner == "fd-opt" and objective == "cost" and left > 1 and \
            len(units) <= _MONO_UNITS:
        say(f"fd-opt: gap {plan.total_cost - (plan.lower_bound or 0.0):.6f}; "
            f"monolithic A* for the remaining {left:.0f} s")
        mono = FastDownward().solve(full, left, optimal=True)
        if mono.status is BackendStatus.SOLVED:
            other = _result_plan(full, mono, planner, cell, model, state, units, time_limit,
                                 bound_holds=_interchangeable(cell, state, units))
            if other.total_cost < plan.total_cost:  # exact costs decide, not A*'s integers
                other.bindings, other.source = bindings, "monolithic A*"
                other.first_seconds = plan.first_seconds
                _settle(other, plan.lower_bound, "the flow lower bound")
                plan = other
        if _interchangeable(cell, state, units):  # else it bounds only plans of `bindings`
            _settle(plan, mono.lower_bound, "the monolithic A* bound")
    if not plan.optimal:
        bound = "none" if plan.lower_bound is None else f"{plan.lower_bound:.6f}"
        plan.detail = f"not proven optimal: cost {plan.total_cost:.6f}, lower bound {bound}"
    plan.seconds = time.monotonic() - start
    return plan


def _anytime(cell: Cell, model: CostModel, full: Task, state: State, units: list[Unit],
             bindings: dict[int, str], start: float, deadline: float, time_limit: float,
             say: Progress, objective: str, relaxation_first: bool) -> Plan:
    """fd-opt's plan: the first valid plan from the fastest source, then improved within the
    time left. A plan found is never withheld for want of time to improve it.

    1. A plan constructed directly (`construct`, milliseconds on any cell): parts routed one
       at a time the cheapest way from where the agents stand.
    2. For `cost`, the flow relaxation's own solution carried out as a plan
       (`_relaxation_plan`, a second or two; where it meets its bound it is optimal at once).
       Only where the construction got stuck, one greedy search per goal unit
       (`_by_unit(greedy=True)`) runs beside it (`_Beside`), and is waited for only where
       the relaxation has no plan either.
    3. Then the unit-by-unit A* (`_by_unit`), which breaks ties by makespan and serves the
       time objectives; its plan replaces the one in hand when the objective prefers it. Once
       a proven plan is in hand it gets only a tie-break budget; if it runs out of time, the
       plan in hand stands.
    """
    plan = _constructed(cell, model, full, state, units, bindings)
    if plan is not None:
        _first(plan, start)
        say(f"fd-opt: a first plan constructed, cost {plan.total_cost:.6f}")
    # without one, a greedy search beside the relaxation
    greedy = None if plan is not None else _Beside(
        lambda: _by_unit(cell, model, state, units, dict(bindings), deadline, time_limit, say,
                         objective, greedy=True))
    lp = None
    if objective == "cost":
        relaxed, lp = _relaxation_plan(cell, model, full, state, units, deadline, say)
        if relaxed is not None and (plan is None or _preferred(relaxed, plan, cell)):
            relaxed.first_seconds = None if plan is None else plan.first_seconds
            plan = _first(relaxed, start)
    if greedy is not None and plan is not None:  # the relaxation's plan is as good
        greedy.stop()
    elif greedy is not None:
        found = greedy.result(deadline)
        if isinstance(found, PlanningError):  # a unit's task holds only some parts: no proof
            say(f"fd-opt: greedy: {found}")
        elif found is not None:
            plan = found
            plan.first_seconds = greedy.finished - start
    if plan is not None and plan.optimal and relaxation_first:
        return plan
    if plan is not None:
        _first(plan, start)
        if lp is not None:
            _settle(plan, lp, "the flow lower bound")
    left = deadline - time.monotonic()
    # a proven plan gets only a tie-break budget: a shorter schedule at equal cost
    until = min(deadline, time.monotonic() + max(1.0, (time.monotonic() - start) / 2)) \
        if plan is not None and plan.optimal else deadline
    if left <= 0:
        if plan is None:
            raise PlanningError(f"no plan found within {time_limit:g} s",
                                "the time ran out before any search finished (not proven "
                                "impossible)")
        return plan
    try:
        searched = _by_unit(cell, model, state, units, dict(bindings), until, time_limit, say,
                            objective)
    except NoPlanError as err:
        # A unit's task holds only some of the parts, so a unit it cannot reach proves
        # nothing against a plan in hand (a case of the differential corpus had one).
        if plan is None:
            raise
        say(f"fd-opt: unit-by-unit A* found no plan for a unit's task ({err}); keeping the "
            "plan in hand")
        return plan
    except PlanningError as err:
        if plan is None:
            raise
        say(f"fd-opt: unit-by-unit A* stopped ({err}); keeping the plan in hand")
        return plan
    if plan is None:
        return _first(searched, start)
    if plan.lower_bound is not None:
        _settle(searched, plan.lower_bound, "the flow lower bound")
    if objective != "cost" or _preferred(searched, plan, cell):
        searched.first_seconds = plan.first_seconds
        return searched
    return plan


def _preferred(plan: Plan, than: Plan, cell: Cell) -> bool:
    """For `cost`: whether `plan` is cheaper than `than`, or as cheap and no longer."""
    if gap_closed(plan.total_cost, than.total_cost) and gap_closed(than.total_cost,
                                                                    plan.total_cost):
        return schedule(cell, plan.steps).makespan <= schedule(cell, than.steps).makespan
    return plan.total_cost < than.total_cost


class _Beside:
    """A search on a thread of its own, beside the relaxation (each waits mostly on a solver
    or a planner process, so on two cores they run side by side): `result` waits for it until
    a deadline; `stop` ends it and its planner process at once."""

    def __init__(self, search: Callable[[], Plan]) -> None:
        self._search, self._out = search, None
        self.finished = math.inf  # when it returned (time.monotonic())
        self._thread = threading.Thread(target=self._run, name="greedy-plan", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            self._out = self._search()
        except PlanningError as err:  # NoPlanError included: a proof is a result too
            self._out = err
        self.finished = time.monotonic()

    def stop(self) -> None:
        end_planners(self._thread)
        self._thread.join(1.0)

    def result(self, deadline: float) -> Plan | PlanningError | None:
        """Its plan or error, or None when it has not finished by `deadline` (then stopped)."""
        self._thread.join(max(0.0, deadline - time.monotonic()))
        if self._thread.is_alive():
            self.stop()
            return None
        return self._out


def _first(plan: Plan, start: float) -> Plan:
    """Note when the call's first valid plan was found (kept by the plans that replace it)."""
    if plan.first_seconds is None:
        plan.first_seconds = time.monotonic() - start
    return plan


def _better(plan: Plan, than: Plan, objective: str, cell: Cell) -> bool:
    """Whether `plan` is preferable to `than` as a whole: cheaper for `cost`; for the time
    objectives no longer and cheaper (a cost-optimal plan that is also as short)."""
    cheaper = plan.total_cost < than.total_cost and not gap_closed(than.total_cost,
                                                                    plan.total_cost)
    if objective == "cost" or not cheaper:
        return cheaper
    return schedule(cell, plan.steps).makespan <= schedule(cell, than.steps).makespan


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


def _flow_bound(full: Task, state: State, units: list[Unit], upper: float | None, deadline: float,
                say: Progress, openings: bool) -> FlowBound:
    # scipy's MILP loads only when a bound is asked for
    from runtime.planning.bound import FlowBound, flow_bound

    try:
        return flow_bound(full, state, units, upper, deadline, openings)
    except PlanningError as err:  # no bound is no reason to withhold the plan
        say(f"bound: {err}")
        return FlowBound(None)


def _relaxation_plan(cell: Cell, model: CostModel, full: Task, state: State, units: list[Unit],
                     deadline: float, say: Progress) -> tuple[Plan | None, float | None]:
    """The flow relaxation's integral solution carried out as a plan, and the linear
    relaxation's value (a sound lower bound; None when there is none).

    The integral program caps the number of actions by a cost `cap` (taken generously from
    the linear relaxation, which takes milliseconds). Its value bounds every plan that costs
    at most `cap`; a real plan within `cap` that meets it is therefore optimal: any cheaper
    plan would also be within `cap`, and not below the bound. A plan that does not meet it is
    still a valid plan, the first one in hand."""
    say("bound: the flow relaxation first")
    linear = _flow_bound(full, state, units, None, deadline, say, False)
    # An infinite bound (the relaxation finds no plan) gives no cap: the search decides.
    if linear.value is None or math.isinf(linear.value) or time.monotonic() >= deadline:
        return None, None
    cap = 2 * linear.value + 1
    flow = _flow_bound(full, state, units, cap, deadline, say, False)
    plan = _walked(cell, model, full, state, units, flow) if flow.walks else None
    if plan is None:
        return None, linear.value
    if plan.total_cost <= cap and flow.value is not None:
        _settle(plan, flow.value, "the flow lower bound")
    _settle(plan, linear.value, "the flow lower bound")
    say(f"bound: the relaxation's own solution is a plan, cost {plan.total_cost:.6f}"
        f"{' (optimal)' if plan.optimal else ''}")
    return plan, max(linear.value, plan.lower_bound or 0.0)


def _walked(cell: Cell, model: CostModel, full: Task, state: State, units: list[Unit],
            flow: FlowBound) -> Plan | None:
    """The flow relaxation's solution carried out as a plan (`walks.plan_from_walks`),
    validated; None when it cannot be."""
    from runtime.planning.walks import plan_from_walks

    found = plan_from_walks(full, state, flow, cell.execution.durations)
    return None if found is None else _checked(cell, model, state, units, found,
                                               "flow relaxation")


def _constructed(cell: Cell, model: CostModel, full: Task, state: State, units: list[Unit],
                 bindings: dict[int, str]) -> Plan | None:
    """The plan `construct` builds in milliseconds, validated; None where it gets stuck."""
    from runtime.planning.construct import construct

    chains = {u.kind: kind_chain(cell, u.kind) for u in units}
    found = construct(full, state, units, bindings, chains)
    return None if found is None else _checked(cell, model, state, units, found,
                                               "constructed")


def _checked(cell: Cell, model: CostModel, state: State, units: list[Unit], found: list[Step],
             source: str) -> Plan | None:
    """`found` as a validated plan, with each unit bound to a part that reaches it; None
    when it is not valid or does not reach the goal."""
    try:
        steps, final = validate(build_task(cell, model, state, []), found)
    except PlanningError:
        return None
    bindings = bind_units(cell, final, units)
    if len(bindings) < len(units) or not all(achieved(final, u, bindings[i])
                                            for i, u in enumerate(units)):
        return None
    return Plan(steps, "fd-opt", False, None, 0.0, final, bindings=bindings, source=source)


def _by_unit(cell: Cell, model: CostModel, state: State, units: list[Unit],
             bindings: dict[int, str], deadline: float, time_limit: float, say: Progress,
             objective: str, greedy: bool = False) -> Plan:
    """Plan goal units one at a time, each optimally (A*; with `greedy`, by one greedy search
    that stops at its first plan, and no other allocations), carrying the state forward.

    Parts of units already done stay out of later tasks, so from the third cycle on the tasks
    repeat up to part names; a repeated task reuses its plan instead of searching again (also
    across calls: replanning at run time meets the same tasks again).

    Each unit has candidate plans: A*'s for its bound part and, where that part's kind is
    supplied at several places, for an untouched part at each other place (the sources); then,
    for the cheapest source, A*'s with each agent it used left out of this unit (other
    allocations, each optimal for its task). The objective picks among them by their exact
    cost and by when they would finish on the schedule so far (`_choose`); the unit is bound
    to the chosen part (`bindings` is updated).

    For the time objectives a unit whose product is made away from its goal is planned in two
    legs, made and delivered, and each delivery comes after the next unit is made (`_legs`):
    an agent can then fetch the next cycle's parts before it carries this cycle's product
    away, and a delivery may go to whichever agent is free.
    """
    start, steps = time.monotonic(), []
    frontier, timeline = Frontier(cell, state), Timeline(cell)
    without: dict[str, CostModel] = {}  # agent -> the model with that agent left out
    bound: float | None = None

    def unit_plan(m: CostModel, j: int, leg: Unit, host: str, parts: set[str],
                  cap: float = math.inf) -> tuple[Task, dict, BackendResult]:
        sub, names = _canonical(build_task(cell, m, frontier.substate(parts), [(leg, host)]))
        key = (greedy, _key(sub))
        with _SOLVED_LOCK:
            result = _SOLVED.get(key)
            if result is not None:
                _SOLVED.move_to_end(key)
        if result is not None:
            return sub, names, result
        left = min(deadline - time.monotonic(), cap)
        result = FastDownward(first_plan=greedy).solve(sub, left, optimal=not greedy) \
            if left > 0 else BackendResult(BackendStatus.TIMEOUT)
        say(f"fd-opt{' greedy' if greedy else ''}: unit {j + 1}/{len(units)} ({leg.kind} at {leg.at}"
            f"{'' if m is model else ', another allocation'}) {result.status} in "
            f"{result.seconds:.2f} s")
        if result.status in (BackendStatus.SOLVED, BackendStatus.UNSOLVABLE):  # both final
            with _SOLVED_LOCK:
                _SOLVED[key] = result
                if len(_SOLVED) > _CACHE_SIZE:
                    _SOLVED.popitem(last=False)
        return sub, names, result

    legs = _legs(cell, units, objective)
    for j, leg, last in legs:
        if frontier.achieved(leg, bindings[j]):
            if last:  # achieved: its part stays out of later tasks
                frontier.retire(bindings[j])
            continue
        if deadline - time.monotonic() <= 0:
            raise PlanningError(f"no plan found within {time_limit:g} s", f"the time ran out "
                                f"at unit {j + 1} of {len(units)} (not proven impossible)")
        hosts = [bindings[j]]
        if frontier.untouched(bindings[j]):  # the other sources of its kind
            here = frontier.where[bindings[j]]
            hosts += [p for p in frontier.lowest_free(frontier.kinds[bindings[j]],
                                                      set(bindings.values()))
                      if frontier.where[p] != here]
        sources = []  # (host, its parts, its task, the way back to real names, A*'s result)
        for host in hosts:
            parts = frontier.task_parts([host])
            sources.append((host, parts, *unit_plan(model, j, leg, host, parts)))
        solved = [s for s in sources if s[4].status is BackendStatus.SOLVED]
        if not solved:
            statuses = {s[4].status for s in sources}
            if statuses == {BackendStatus.UNSOLVABLE}:
                raise NoPlanError("no plan", explain_unreachable(cell, model, frontier.state,
                                                                 units[j:]))
            if BackendStatus.TIMEOUT in statuses:
                raise PlanningError(f"no plan found within {time_limit:g} s", f"the time ran "
                                    f"out at unit {j + 1} of {len(units)} (not proven impossible)")
            raise PlanningError(f"no plan found for unit {j + 1} of {len(units)}",
                                sources[0][4].detail)
        # A*'s bound for the unit: the least over its sources, when every source has one
        bound = min((s[4].lower_bound for s in sources), default=None) if all(
            s[4].lower_bound is not None for s in sources) else None
        # each candidate: (its part, a plan for its task in real names)
        candidates = [(host, _real(sub, result.steps, names, len(steps)))
                      for host, _, sub, names, result in solved]
        host, parts, sub, names, result = min(
            solved, key=lambda s: sum(st.cost for st in _real(s[2], s[4].steps, s[3], 0)))
        first = next(c for h, c in candidates if h == host)
        for agent in sorted({a for st in first for a in st.agents} if not greedy else ()):
            if objective == "cost" and not _replaceable(agent, first, sub):
                continue  # no equally cheap allocation without it: no tie to break
            if agent not in without:
                without[agent] = replace(model, unavailable=model.unavailable | {agent}, memo={})
            # optional: a search may not take the time the remaining units need
            _, _, alt = unit_plan(without[agent], j, leg, host, parts,
                                 max(0.5, 3 * result.seconds))
            if alt.status is BackendStatus.SOLVED:
                candidates.append((host, _real(sub, alt.steps, names, len(steps))))
        bindings[j], chosen = _choose(candidates, timeline, objective, cell,
                                      final=(j, leg, last) == legs[-1])
        timeline.add(chosen)
        for step in chosen:  # carry the whole state forward
            frontier.apply(step.action, step.args)
        steps += chosen
        if last:
            frontier.retire(bindings[j])
    plan = Plan(steps, "fd-opt", False, None, time.monotonic() - start, frontier.state,
                bindings=bindings, source="greedy search" if greedy else "unit-by-unit A*")
    # One unit planned over interchangeable parts, every source searched: A*'s bound for it
    # bounds the whole task.
    if not steps:
        _settle(plan, 0.0, "the A* bound")
    elif not greedy and len(legs) == 1 and _interchangeable(cell, state, units, every_source=True):
        _settle(plan, bound, "the A* bound")
    return plan


def _legs(cell: Cell, units: list[Unit], objective: str) -> list[tuple[int, Unit, bool]]:
    """The order in which `_by_unit` plans: (unit index, the goal of this leg, whether it is
    the unit's last leg). For `cost`, each unit whole, in order. For the time objectives, a
    product unit whose goal is not its assembly place is split into made there and delivered,
    and each delivery follows the making of the next unit."""
    if objective == "cost":
        return [(j, u, True) for j, u in enumerate(units)]
    made_at = {after: p.at for p in cell.products.values() for _, _, after in p.stages()}
    out, waiting = [], None
    for j, unit in enumerate(units):
        place = made_at.get(unit.kind)
        if place is None or place == unit.at:
            out.append((j, unit, True))
            continue
        out.append((j, Unit(unit.kind, place), False))
        if waiting is not None:
            out.append(waiting)
        waiting = (j, unit, True)
    if waiting is not None:
        out.append(waiting)
    return out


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


def _choose(candidates: list[tuple[str, list[PlanStep]]], timeline: Timeline, objective: str,
            cell: Cell, final: bool = False) -> tuple[str, list[PlanStep]]:
    """The candidate the objective prefers. `cost`: the cheapest, and among the equally cheap
    (exact costs, within float noise) the one that ends the schedule soonest; `makespan`: the
    one that ends it soonest, then the cheapest; `balanced`: the least cost + w * end time,
    w the cell's cost per second of work (`time_weight`). Among candidates that end at the
    same time, the one that leaves the agents free soonest (the sum of the times each agent
    is done) comes first: the next unit starts from there; for the `final` leg, nothing
    starts from there and the cheaper comes first."""
    scored = []
    for candidate in candidates:
        steps = candidate[1]
        end, free = timeline.trial(steps)
        cost = sum(st.cost for st in steps)
        scored.append((cost, end, cost if final else free, candidate))
    cheapest = min(x[0] for x in scored)
    if objective == "cost":
        return min((x for x in scored if gap_closed(x[0], cheapest)),
                   key=lambda x: x[1:3])[3]
    if objective == "makespan":
        return min(scored, key=lambda x: (x[1], x[2], x[0]))[3]
    w = time_weight(cell)
    return min(scored, key=lambda x: (x[0] + w * x[1], x[2]))[3]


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
                 state: State, units: list[Unit], time_limit: float,
                 bound_holds: bool = True) -> Plan:
    """The plan a whole-task search found; its A* bound counts only where `bound_holds`
    (`_interchangeable`)."""
    if result.status is BackendStatus.UNSOLVABLE:
        raise NoPlanError("no plan", explain_unreachable(cell, model, state, units))
    if result.status is BackendStatus.TIMEOUT:
        raise PlanningError(f"no plan found within {time_limit:g} s",
                            f"{planner} ran out of time (not proven impossible)")
    if result.status is not BackendStatus.SOLVED:
        raise PlanningError(f"{planner} found no plan", f"{result.detail} (not proven impossible)")
    steps, final = validate(full, [Step(s.action, s.args) for s in result.steps])
    plan = Plan(steps, planner, False, None, result.seconds, final, result.detail)
    if bound_holds:
        _settle(plan, result.lower_bound, "the A* bound")
    return plan


def _interchangeable(cell: Cell, state: State, units: list[Unit], *,
                     every_source: bool = False) -> bool:
    """Whether the parts bound to the units are as good as any others, so that a search's
    bound for the bound task bounds the real problem: every part that could serve a unit is
    an untouched supply part of the unit's host kind, all at one place (or at several, when
    `every_source` was searched). A part already in play, or a second source, could make
    another binding cheaper."""
    kinds, where = parts_in(state), locations(state)
    for unit in set(units):
        chain = kind_chain(cell, unit.kind)
        places = set()
        for part, kind in kinds.items():
            if kind in chain:
                if kind != chain[0] or where.get(part) not in cell.parts[kind].supply:
                    return False
                places.add(where[part])
        if len(places) > 1 and not every_source:
            return False
    return True
