"""A proven lower bound on the optimal plan cost: an integer program over flows.

Why: identical parts make the state space symmetric and optimal search blows up beyond a few
cycles. This bound needs no search. It relaxes the task to counts:

- each agent's actions form a walk in its own graph of (location, kind in hand) nodes: every
  node is left as often as it is entered, except where the walk starts and ends;
- per (kind, location), the parts taken away never exceed what was there plus what was brought;
- a robot's solo action that needs information it lacks is allowed only if some guided action
  teaches it that information (split into cases, see `lower_bound`).

Every valid plan satisfies these constraints (orderings, the guide's presence and the agents'
schedules are dropped), so the integer optimum is a lower bound. When it equals the cost of a
plan we have, that plan is proven optimal.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from itertools import combinations
from typing import Any

import numpy as np
from scipy.optimize import Bounds, LinearConstraint, milp
from scipy.sparse import lil_matrix, vstack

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
                                         {(hk, loc): -1, (result, loc): 1}, info))
            case ("can-guide", g, a, k, loc):
                item = needs.get(("needs-place", a, loc), NO_INFO)
                for hk, added, result, at in stages:
                    if added == k and at == loc:
                        out.append(_Edge(a, (loc, k), (loc, NOTHING),
                                         costs[("guide-cost", g, a, k, loc)],
                                         {(hk, loc): -1, (result, loc): 1},
                                         teaches=None if item == NO_INFO else (a, item)))
            case ("can-move", a, w, k):
                for c in static:
                    if c[0] == "connects" and c[1] == w:
                        out.append(_Edge(a, (c[2], k), (c[3], k), costs[("move-cost", a, w, k)]))
    return out


def lower_bound(task: Task, state: State, units: list[Unit],
                upper: float | None = None) -> float | None:
    """The bound for reaching `units` from `state`; None when even the relaxation is infeasible
    (then no plan exists).

    Learning is handled by cases rather than a big-M constraint, which would make the linear
    relaxation weak: for each set S of learnable items, the items in S are taught at least once
    and may then be used freely, the others are never used. The bound is the least case. Each
    case is first solved as a linear program (milliseconds); only when that does not reach
    `upper` (a known plan cost) is it solved with integrality.
    """
    problem = _flow_problem(task, state, units)
    cases = [set(c) for r in range(len(problem.learn) + 1)
             for c in combinations(problem.learn, r)]
    if len(cases) > _MAX_CASES:
        raise PlanningError("no lower bound", f"{len(problem.learn)} learnable items are too many "
                            f"for the case split (at most {_MAX_CASES} cases)")
    best: float | None = None
    for case in cases:
        value = problem.solve(case, integral=False)
        if value is not None and upper is not None and value < upper - _TOL:
            value = problem.solve(case, integral=True)
        if value is not None and (best is None or value < best):
            best = value
    return best


_MAX_CASES = 64
_TOL = 1e-7


@dataclass
class _FlowProblem:
    edges: list[_Edge]
    A: Any  # constraint matrix without the learning rows
    lo: np.ndarray
    hi: np.ndarray
    n_vars: int
    learn: list[tuple[str, str]]

    def solve(self, taught: set[tuple[str, str]], integral: bool) -> float | None:
        ub = np.array([np.inf] * len(self.edges) + [1.0] * (self.n_vars - len(self.edges)))
        for j, e in enumerate(self.edges):
            if e.needs is not None and e.needs not in taught:
                ub[j] = 0.0  # never learned: the action that needs it is never done
        rows = [self.A]
        lo, hi = [self.lo], [self.hi]
        for item in sorted(taught):
            row = np.zeros((1, self.n_vars))
            row[0, [j for j, e in enumerate(self.edges) if e.teaches == item]] = 1.0
            rows.append(row)
            lo.append(np.array([1.0]))
            hi.append(np.array([np.inf]))
        c = np.array([e.cost for e in self.edges] + [0.0] * (self.n_vars - len(self.edges)))
        res = milp(c, integrality=np.ones(self.n_vars) if integral else np.zeros(self.n_vars),
                   bounds=Bounds(np.zeros(self.n_vars), ub),
                   constraints=LinearConstraint(vstack(rows).tocsr(), np.concatenate(lo),
                                                np.concatenate(hi)),
                   options={"mip_rel_gap": 0.0, "time_limit": 30.0})
        if res.status == 2:  # infeasible
            return None
        bound = getattr(res, "mip_dual_bound", None) if integral else None
        if bound is not None and np.isfinite(bound):
            return float(bound)
        return float(res.fun) if res.fun is not None else 0.0


def _flow_problem(task: Task, state: State, units: list[Unit]) -> _FlowProblem:
    """Walk conservation per agent and part counts per (kind, location), as a sparse matrix."""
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
    n_vars = n_edges + n_nodes  # edge counts, then "walk ends here" indicators
    counts: dict[tuple[str, str], int] = defaultdict(int)
    kinds = parts_in(state)
    for atom in state:
        if atom[0] == "at" and atom[1] in kinds:
            counts[(kinds[atom[1]], atom[2])] += 1
    wanted: dict[tuple[str, str], int] = defaultdict(int)
    for u in units:
        wanted[(u.kind, u.at)] += 1
    places = sorted(set(counts) | set(wanted) | {k for e in edges for k in e.delta})
    rows = n_nodes + len(agents) + len(places)
    A = lil_matrix((rows, n_vars))
    lo, hi = np.zeros(rows), np.zeros(rows)
    for j, e in enumerate(edges):
        A[node_ix[(e.agent, e.tail)], j] += 1
        A[node_ix[(e.agent, e.head)], j] -= 1
    for (a, n), i in node_ix.items():
        A[i, n_edges + i] = 1
        lo[i] = hi[i] = 1 if start[a] == n else 0
    for r, a in enumerate(agents, n_nodes):
        for (b, _), i in node_ix.items():
            if b == a:
                A[r, n_edges + i] = 1
        lo[r] = hi[r] = 1
    for r, key in enumerate(places, n_nodes + len(agents)):
        for j, e in enumerate(edges):
            if key in e.delta:
                A[r, j] = e.delta[key]
        lo[r], hi[r] = wanted[key] - counts[key], np.inf
    learn = sorted({e.needs for e in edges if e.needs})
    return _FlowProblem(edges, A.tocsr(), lo, hi, n_vars, learn)
