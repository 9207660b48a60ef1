"""A proven lower bound on the optimal plan cost: an integer program over flows.

Why: identical parts make the state space symmetric and optimal search blows up beyond a few
cycles. This bound needs no search. It relaxes the task to counts:

- each agent's actions form a walk in its own graph of (location, kind in hand) nodes: every
  node is left as often as it is entered, except where the walk starts and ends;
- per (kind, location), the parts taken away never exceed what was there plus what was brought;
- a robot's solo action that needs information it lacks is allowed only if some guided action
  teaches it that information.

Every valid plan satisfies these constraints (orderings, the guide's presence and the agents'
schedules are dropped), so the integer optimum is a lower bound. When it equals the cost of a
plan we have, that plan is proven optimal.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import LinearConstraint, milp
from scipy.sparse import lil_matrix

from runtime.actions import NO_INFO, NOTHING
from runtime.task import State, Task, Unit, parts_in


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
    (then no plan exists). `upper`, a known plan cost, caps how many actions a plan can need."""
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
    learn = sorted({e.needs for e in edges if e.needs} | {e.teaches for e in edges if e.teaches})
    min_cost = min((e.cost for e in edges if e.cost > 0), default=1.0)
    big = math.floor(upper / min_cost) + 1 if upper is not None else 10_000

    rows = n_nodes + len(agents) + len(places) + len(learn)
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
    base = n_nodes + len(agents)
    for r, key in enumerate(places, base):
        for j, e in enumerate(edges):
            if key in e.delta:
                A[r, j] = e.delta[key]
        lo[r], hi[r] = wanted[key] - counts[key], np.inf
    base += len(places)
    for r, item in enumerate(learn, base):
        for j, e in enumerate(edges):
            if e.needs == item:
                A[r, j] += 1
            if e.teaches == item:
                A[r, j] -= big
        lo[r], hi[r] = -np.inf, 0
    c = np.array([e.cost for e in edges] + [0.0] * n_nodes)
    bounds_hi = np.array([np.inf] * n_edges + [1.0] * n_nodes)
    from scipy.optimize import Bounds

    res = milp(c, integrality=np.ones(n_vars), bounds=Bounds(np.zeros(n_vars), bounds_hi),
               constraints=LinearConstraint(A.tocsr(), lo, hi),
               options={"mip_rel_gap": 0.0, "time_limit": 30.0})
    if res.status == 2:  # infeasible
        return None
    bound = getattr(res, "mip_dual_bound", None)
    return float(bound if bound is not None and np.isfinite(bound) else res.fun)
