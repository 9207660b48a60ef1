"""A proven lower bound on the optimal plan cost: an integer program over flows.

Why: identical parts make the state space symmetric and optimal search blows up beyond a few
cycles. This bound needs no search. It relaxes the task to counts:

- each agent's actions form a walk in its own graph of (location, kind in hand) nodes: every
  node is left as often as it is entered, except where the walk starts and ends;
- per (kind, location), the parts taken away never exceed what was there plus what was brought;
- a robot's solo action that needs information it lacks is allowed only if some guided action
  teaches it that information (split into cases, see `lower_bound`), and then some guide able to
  teach it comes to that place empty-handed (or starts there).

Every valid plan satisfies these constraints (orderings, the guide's presence and the agents'
schedules are dropped), so the integer optimum is a lower bound. When it equals the cost of a
plan we have, that plan is proven optimal.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from dataclasses import dataclass, field
from itertools import combinations, product
from typing import Any

import numpy as np
from scipy.optimize import Bounds, LinearConstraint, milp
from scipy.sparse import coo_matrix, vstack

from runtime.cell.actions import NO_INFO, NOTHING
from runtime.errors import PlanningError
from runtime.planning.task import State, Task, Unit, parts_in


@dataclass
class _Edge:
    agent: str
    tail: tuple[str, str]
    head: tuple[str, str]
    cost: float
    delta: dict[tuple[str, str], int] = field(default_factory=dict)
    needs: tuple[str, str] | None = None  # (agent, info) this action needs
    teaches: tuple[str, str] | None = None
    guide: tuple[str, tuple[str, str]] | None = None  # (guide, the node it must reach)
    stage: tuple[str, str, str, str] | None = None  # (host kind, added, result, place) mounted


def _edges(task: Task) -> list[_Edge]:
    static, costs = task.static, task.costs
    needs = {(a[0], a[1], a[2]): a[3] for a in static if a[0] in ("needs-pick", "needs-place")}
    stages = [a[1:] for a in static if a[0] == "stage"]
    known = {(a[1], a[2]) for a in task.init if a[0] == "knows"}

    def need(pred: str, agent: str, loc: str) -> tuple[str, str] | None:
        item = needs.get((pred, agent, loc), NO_INFO)
        return None if item == NO_INFO or (agent, item) in known else (agent, item)

    out: list[_Edge] = []
    for fact in static:
        match fact:
            case ("can-pick", a, k, loc):
                out.append(_Edge(a, (loc, NOTHING), (loc, k), costs[("pick-cost", a, k, loc)],
                                 {(k, loc): -1}, need("needs-pick", a, loc)))
            case ("can-place", a, k, loc):
                cost = costs[("place-cost", a, k, loc)]
                info = need("needs-place", a, loc)
                out.append(_Edge(a, (loc, k), (loc, NOTHING), cost, {(k, loc): 1}, info))
                for hk, added, result, at in stages:
                    if added == k and at == loc:
                        out.append(_Edge(a, (loc, k), (loc, NOTHING), cost,
                                         {(hk, loc): -1, (result, loc): 1}, info,
                                         stage=(hk, added, result, at)))
            case ("can-guide", g, a, k, loc):
                item = needs.get(("needs-place", a, loc), NO_INFO)
                for hk, added, result, at in stages:
                    if added == k and at == loc:
                        out.append(_Edge(a, (loc, k), (loc, NOTHING),
                                         costs[("guide-cost", g, a, k, loc)],
                                         {(hk, loc): -1, (result, loc): 1},
                                         teaches=None if item == NO_INFO else (a, item),
                                         guide=(g, (loc, NOTHING)),
                                         stage=(hk, added, result, at)))
            case ("can-move", a, w, k):
                for c in static:
                    if c[0] == "connects" and c[1] == w:
                        out.append(_Edge(a, (c[2], k), (c[3], k), costs[("move-cost", a, w, k)]))
    return out


def lower_bound(task: Task, state: State, units: list[Unit], upper: float | None = None,
                deadline: float | None = None) -> float | None:
    """The bound for reaching `units` from `state`: `math.inf` when even the relaxation is
    infeasible (then no plan exists), None when none could be proven by `deadline`
    (time.monotonic()).

    Learning is handled by cases rather than a big-M constraint, which would make the linear
    relaxation weak: for each set S of learnable items, the items in S are taught at least once
    and may then be used freely, the others are never used; and for each item in S, the
    product stage at which it is taught first (see `_FlowProblem.solve`). The bound is the
    least case. Each case is first solved as a linear program (milliseconds); only when that
    does not reach `upper` (a known plan cost) is it solved with integrality.
    """
    problem = _flow_problem(task, state, units, upper)
    cases = []
    for r in range(len(problem.learn) + 1):
        for taught in combinations(problem.learn, r):
            options = [sorted({e.stage for e in problem.edges if e.teaches == t}) for t in taught]
            cases += [(set(taught), dict(zip(taught, first))) for first in product(*options)]
            if len(cases) > _MAX_CASES:
                raise PlanningError("no lower bound", f"{len(problem.learn)} learnable items "
                                    f"are too many for the case split (at most {_MAX_CASES} cases)")
    best = math.inf
    for taught, first in cases:
        value = problem.solve(taught, first, False, deadline)
        if value is not None and upper is not None and value < upper - _TOL:
            value = problem.solve(taught, first, True, deadline)
        if value is None:  # this case is unbounded by what we know: so is the least case
            return None
        best = min(best, value)
    return best


_MAX_CASES = 64
_TOL = 1e-7


@dataclass
class _FlowProblem:
    edges: list[_Edge]
    A: Any  # constraint matrix without the learning rows
    lo: np.ndarray
    hi: np.ndarray
    ub: np.ndarray  # variable upper bounds
    learn: list[tuple[str, str]]
    starts: set[tuple[str, tuple[str, str]]]  # (agent, its start node)

    def solve(self, taught: set[tuple[str, str]], first: dict[tuple[str, str], tuple],
              integral: bool, deadline: float | None = None) -> float | None:
        """This case's bound: inf when infeasible, None when not proven by `deadline`.

        `first[t]` is the stage at which item t is taught first. That teaching mounts a part
        on a host whose earlier stages were mounted before anyone knew t: so each earlier
        stage is mounted at least once by an action that neither needs t nor teaches it."""
        left = 3600.0 if deadline is None else deadline - time.monotonic()
        if left <= 0:
            return None
        n_vars = len(self.ub)
        ub = self.ub.copy()
        for j, e in enumerate(self.edges):
            if e.needs is not None and e.needs not in taught:
                ub[j] = 0.0  # never learned: the action that needs it is never done
            if e.teaches is not None and e.teaches not in taught:
                ub[j] = 0.0  # and nothing teaches it: this case's plans do no such guidance
        rows = [self.A]
        lo, hi = [self.lo], [self.hi]
        def at_least_one(columns: list[int]) -> None:
            row = np.zeros((1, n_vars))
            row[0, columns] = 1.0
            rows.append(row)
            lo.append(np.array([1.0]))
            hi.append(np.array([np.inf]))

        for item in sorted(taught):
            teachers = [e for e in self.edges if e.teaches == item and e.stage == first[item]]
            at_least_one([j for j, e in enumerate(self.edges)
                          if e.teaches == item and e.stage == first[item]])
            for stage in self._before(first[item]):
                at_least_one([j for j, e in enumerate(self.edges) if e.stage == stage
                              and item not in (e.needs, e.teaches)])
            # Someone teaches it: a guide enters the place with empty hands, or starts there.
            spots = {e.guide for e in teachers}
            if not spots & self.starts:
                at_least_one([j for j, e in enumerate(self.edges) if (e.agent, e.head) in spots])
        c = np.zeros(n_vars)
        c[: len(self.edges)] = [e.cost for e in self.edges]
        res = milp(c, integrality=np.ones(n_vars) if integral else np.zeros(n_vars),
                   bounds=Bounds(np.zeros(n_vars), ub),
                   constraints=LinearConstraint(vstack(rows).tocsr(), np.concatenate(lo),
                                                np.concatenate(hi)),
                   options={"mip_rel_gap": 0.0, "time_limit": left})
        if res.status == 2:  # infeasible
            return math.inf
        if integral:  # the dual bound holds even when the search was stopped early
            bound = getattr(res, "mip_dual_bound", None)
            if bound is not None and np.isfinite(bound):
                return float(bound)
        # An LP stopped early has no bound: its objective is that of a non-optimal basis.
        return float(res.fun) if res.status == 0 and res.fun is not None else None


    def _before(self, stage: tuple[str, str, str, str]) -> list[tuple[str, str, str, str]]:
        """The stages that made `stage`'s host kind, back to the raw host."""
        made = {e.stage[2]: e.stage for e in self.edges if e.stage}
        out, host = [], stage[0]
        while host in made and made[host] not in out:
            out.append(made[host])
            host = made[host][0]
        return out


def _flow_problem(task: Task, state: State, units: list[Unit],
                  upper: float | None = None) -> _FlowProblem:
    """Walk conservation per agent and part counts per (kind, location), as a sparse matrix;
    with `upper` (a known plan cost), each agent's walk is also connected (`_connected`)."""
    edges = _edges(task)
    agents = task.objects["agent"]
    start = {}
    for a in agents:
        loc = next(x[2] for x in state if x[0] == "agent-at" and x[1] == a)
        held = next(x[2] for x in state if x[0] == "carries" and x[1] == a)
        start[a] = (loc, held)
    nodes = sorted({(e.agent, n) for e in edges for n in (e.tail, e.head)}
                   | {(a, start[a]) for a in agents})
    node_ix = {n: i for i, n in enumerate(nodes)}
    n_edges, n_nodes = len(edges), len(nodes)
    counts: dict[tuple[str, str], int] = defaultdict(int)
    kinds = parts_in(state)
    for atom in state:
        if atom[0] == "at" and atom[1] in kinds:
            counts[(kinds[atom[1]], atom[2])] += 1
    wanted: dict[tuple[str, str], int] = defaultdict(int)
    for u in units:
        wanted[(u.kind, u.at)] += 1
    places = sorted(set(counts) | set(wanted) | {k for e in edges for k in e.delta})
    m = _Rows()
    # variables: edge counts, then "walk ends here" indicators (at most 1 each)
    ub = [np.inf] * n_edges + [1.0] * n_nodes
    for (a, n), i in node_ix.items():  # enter + start == leave + end, at every node
        entries = [(j, 1.0) for j, e in enumerate(edges) if (e.agent, e.tail) == (a, n)]
        entries += [(j, -1.0) for j, e in enumerate(edges) if (e.agent, e.head) == (a, n)]
        m.add(entries + [(n_edges + i, 1.0)], *(2 * (1.0 if start[a] == n else 0.0,)))
    for a in agents:
        m.add([(n_edges + i, 1.0) for (b, _), i in node_ix.items() if b == a], 1.0, 1.0)
    for key in places:
        m.add([(j, float(e.delta[key])) for j, e in enumerate(edges) if key in e.delta],
              wanted[key] - counts[key], np.inf)
    costs = [e.cost for e in edges if e.cost > 0]
    if upper is not None and costs:
        # a plan costing at most `upper` does at most this many actions
        _connected(m, ub, edges, {a: start[a][0] for a in agents},
                   int(upper / min(costs)) + 1)
    learn = sorted({e.needs for e in edges if e.needs})
    A, lo, hi = m.matrix(len(ub))
    return _FlowProblem(edges, A, lo, hi, np.array(ub), learn, set(start.items()))


def _connected(m: _Rows, ub: list[float], edges: list[_Edge], home: dict[str, str],
               most: int) -> None:
    """Connectivity of each agent's walk (else an agent's work could form a loop away from
    where it stands, as if it could get there for free): a binary per (agent, location) says
    the agent visits it, anything done there needs the visit, and the visits are fed by one
    unit each of a flow from the agent's start that runs only along paths it moves on.

    Every real walk satisfies this: send each visited location its unit along the walk's
    first arrival there; no arc carries more than the number of locations."""
    for agent, origin in home.items():
        mine = [j for j, e in enumerate(edges) if e.agent == agent]
        spots = sorted(({edges[j].tail[0] for j in mine} | {edges[j].head[0] for j in mine})
                       - {origin})
        visit = {loc: len(ub) + i for i, loc in enumerate(spots)}
        ub += [1.0] * len(spots)
        arcs = sorted({(edges[j].tail[0], edges[j].head[0]) for j in mine
                       if edges[j].tail[0] != edges[j].head[0]})
        flow = {arc: len(ub) + i for i, arc in enumerate(arcs)}
        ub += [np.inf] * len(arcs)
        for loc, v in visit.items():
            busy = [(j, 1.0) for j in mine if edges[j].tail[0] == loc]
            m.add(busy + [(v, -float(most))], -np.inf, 0.0)  # done there: visited
            feed = [(f, 1.0) for (x, y), f in flow.items() if y == loc]
            feed += [(f, -1.0) for (x, y), f in flow.items() if x == loc]
            m.add(feed + [(v, -1.0)], 0.0, 0.0)  # each visited place keeps one unit
        for (x, y), f in flow.items():  # flow only where the agent moves
            used = [(j, -float(len(spots))) for j in mine
                    if (edges[j].tail[0], edges[j].head[0]) == (x, y)]
            m.add([(f, 1.0)] + used, -np.inf, 0.0)


class _Rows:
    """A sparse constraint matrix built row by row: lo <= row . x <= hi."""

    def __init__(self) -> None:
        self.entries: list[tuple[int, int, float]] = []
        self.lo: list[float] = []
        self.hi: list[float] = []

    def add(self, row: list[tuple[int, float]], lo: float, hi: float) -> None:
        r = len(self.lo)
        self.entries += [(r, j, v) for j, v in row]
        self.lo.append(lo)
        self.hi.append(hi)

    def matrix(self, n_vars: int) -> tuple[Any, np.ndarray, np.ndarray]:
        r, c, v = zip(*self.entries) if self.entries else ((), (), ())
        A = coo_matrix((v, (r, c)), shape=(len(self.lo), n_vars)).tocsr()
        return A, np.array(self.lo), np.array(self.hi)
