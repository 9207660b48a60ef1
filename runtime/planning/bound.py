"""A proven lower bound on the optimal plan cost: an integer program over flows.

Why: identical parts make the state space symmetric and optimal search blows up beyond a few
cycles. This bound needs no search. It relaxes the task to counts:

- each agent's actions form a walk in its own graph of (location, kind in hand) nodes: every
  node is left as often as it is entered, except where the walk starts and ends;
- per (kind, location), the parts taken away never exceed what was there plus what was brought;
- a robot's solo action that needs information it lacks is allowed only if some guided action
  teaches it that information (split into cases, see `flow_bound`), and then some guide able to
  teach it comes to that place empty-handed (or starts there); with too many learnable items for
  the case split, the information is taken as free (a weaker bound, but a bound).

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
from runtime.planning.task import State, Task, Unit, locations, parts_in


@dataclass
class Edge:
    """One kind of action of one agent, as an arc of its walk: from node `tail` to `head`
    ((location, kind in hand)), what it does to part counts and what it needs, teaches or
    mounts."""

    agent: str
    tail: tuple[str, str]
    head: tuple[str, str]
    cost: float
    delta: dict[tuple[str, str], int] = field(default_factory=dict)
    needs: tuple[str, str] | None = None  # (agent, info) this action needs
    teaches: tuple[str, str] | None = None
    guide: tuple[str, tuple[str, str]] | None = None  # (guide, the node it must reach)
    stage: tuple[str, str, str, str] | None = None  # (host kind, added, result, place) mounted
    path: str | None = None  # the path a move takes


@dataclass(frozen=True)
class FlowBound:
    """The flow bound and, where the least case was solved with integrality, its solution:
    how often each agent does each kind of action (`walks`: edge, count) and where its walk
    ends. `runtime.planning.walks` turns such a solution into a plan when it can."""

    value: float | None
    walks: tuple[tuple[Edge, int], ...] = ()
    ends: dict[str, tuple[str, str]] = field(default_factory=dict)  # agent -> its last node


def _edges(task: Task) -> list[Edge]:
    static, costs = task.static, task.costs
    needs = {(a[0], a[1], a[2]): a[3] for a in static if a[0] in ("needs-pick", "needs-place")}
    stages = [a[1:] for a in static if a[0] == "stage"]
    known = {(a[1], a[2]) for a in task.init if a[0] == "knows"}
    ends: dict[str, list[tuple[str, str]]] = defaultdict(list)  # path -> (from, to), both ways
    for c in sorted(static):
        if c[0] == "connects":
            ends[c[1]].append((c[2], c[3]))

    def need(pred: str, agent: str, loc: str) -> tuple[str, str] | None:
        item = needs.get((pred, agent, loc), NO_INFO)
        return None if item == NO_INFO or (agent, item) in known else (agent, item)

    out: list[Edge] = []
    for fact in sorted(static):  # one order of columns, so one solution, run after run
        match fact:
            case ("can-pick", a, k, loc):
                out.append(Edge(a, (loc, NOTHING), (loc, k), costs[("pick-cost", a, k, loc)],
                                 {(k, loc): -1}, need("needs-pick", a, loc)))
            case ("can-place", a, k, loc):
                cost = costs[("place-cost", a, k, loc)]
                info = need("needs-place", a, loc)
                out.append(Edge(a, (loc, k), (loc, NOTHING), cost, {(k, loc): 1}, info))
                for hk, added, result, at in stages:
                    if added == k and at == loc:
                        out.append(Edge(a, (loc, k), (loc, NOTHING), cost,
                                         {(hk, loc): -1, (result, loc): 1}, info,
                                         stage=(hk, added, result, at)))
            case ("can-guide", g, a, k, loc):
                item = needs.get(("needs-place", a, loc), NO_INFO)
                for hk, added, result, at in stages:
                    if added == k and at == loc:
                        out.append(Edge(a, (loc, k), (loc, NOTHING),
                                         costs[("guide-cost", g, a, k, loc)],
                                         {(hk, loc): -1, (result, loc): 1},
                                         teaches=None if item == NO_INFO else (a, item),
                                         guide=(g, (loc, NOTHING)),
                                         stage=(hk, added, result, at)))
            case ("can-move", a, w, k):
                for x, y in ends[w]:
                    out.append(Edge(a, (x, k), (y, k), costs[("move-cost", a, w, k)], path=w))
    return out


def lower_bound(task: Task, state: State, units: list[Unit], upper: float | None = None,
                deadline: float | None = None) -> float | None:
    """The bound for reaching `units` from `state`: `math.inf` when even the relaxation is
    infeasible (then no plan exists), None when none could be proven by `deadline`
    (time.monotonic()). See `flow_bound`."""
    return flow_bound(task, state, units, upper, deadline).value


def flow_bound(task: Task, state: State, units: list[Unit], upper: float | None = None,
               deadline: float | None = None, openings: bool = True) -> FlowBound:
    """The flow bound (`lower_bound`) with the least case's integral solution, if any.

    Learning is handled by cases rather than a big-M constraint, which would make the linear
    relaxation weak: for each set S of learnable items, the items in S are taught at least once
    and may then be used freely, the others are never used; and for each item in S, the
    product stage at which it is taught first (see `_FlowProblem.solve`). The bound is the
    least case. Each case is first solved as a linear program (milliseconds); only when that
    does not reach `upper` (a known plan cost) is it solved with integrality.

    Each learning case is split once more by how agents open their walks (`_openings`): an
    agent that starts beside parts it could pick up either picks one first, and then holds it
    until it puts it down or mounts it on a host someone else provided, or does something else
    first, or nothing at all. The counts alone would let it mount a part on a host that only
    its own later work provides. `openings=False` leaves that split out: a weaker bound, in
    fewer programs.
    """
    problem = _flow_problem(task, state, units, upper)
    cases = _learning_cases(problem)
    ways = list(product(*_openings(problem, state))) if openings else [()]
    if len(cases) * len(ways) > _MAX_CASES:  # a stronger bound is not worth that many
        ways = [()]
    best, walks = math.inf, None
    for (taught, first), opening in product(cases, ways):
        value, x = problem.solve(taught, first, False, deadline, opening)
        if value is not None and upper is not None and value < upper - _TOL:
            value, x = problem.solve(taught, first, True, deadline, opening)
        if value is None:  # this case is unbounded by what we know: so is the least case
            return FlowBound(None)
        if value < best:
            best, walks = value, x
    if walks is None:
        return FlowBound(best)
    counts = np.rint(walks[: len(problem.edges)]).astype(int)
    ends = {a: n for (a, n), i in problem.node_ix.items() if walks[len(problem.edges) + i] > 0.5}
    return FlowBound(best, tuple((e, int(c)) for e, c in zip(problem.edges, counts) if c > 0),
                     ends)


_MAX_CASES = 64
_TOL = 1e-7


def _learning_cases(problem: _FlowProblem) -> list[tuple[set[tuple[str, str]], dict | None]]:
    """The learning cases: (items taught, the stage each is first taught at). Where they
    would be more than `_MAX_CASES`, one case instead, in which every item may be used
    without a teacher: a weaker bound (it drops constraints every plan meets), never none."""
    cases: list[tuple[set[tuple[str, str]], dict | None]] = []
    for r in range(len(problem.learn) + 1):
        for taught in combinations(problem.learn, r):
            options = [sorted({e.stage for e in problem.edges if e.teaches == t}) for t in taught]
            cases += [(set(taught), dict(zip(taught, first))) for first in product(*options)]
            if len(cases) > _MAX_CASES:
                return [(set(problem.learn), None)]
    return cases


@dataclass(frozen=True)
class _Opening:
    """One way an agent's walk may open, as constraints: each of `at_least_one` is a set of
    edge columns whose sum is at least 1; the `never` columns are 0."""

    at_least_one: tuple[tuple[int, ...], ...] = ()
    never: tuple[int, ...] = ()


def _openings(problem: _FlowProblem, state: State) -> list[list[_Opening]]:
    """Per agent that starts empty-handed where parts to be mounted lie: the ways its walk may
    open, exhaustively. For each kind k there, "picks k first": then it holds k until its
    first place of k, so either it places k plainly somewhere, or it mounts k on a host that
    lay at the assembly place at the start or that another agent provided there; and that
    first place of k needs nothing it does not know at the start (it can learn nothing with
    its hands full). Else "does something else first" (another action from its start), or
    "does nothing" at all."""
    edges = problem.edges
    kinds, where = parts_in(state), locations(state)
    lying: dict[tuple[str, str], int] = defaultdict(int)
    for part, place in where.items():
        lying[(kinds[part], place)] += 1
    mounts: dict[str, set[tuple[str, str]]] = defaultdict(set)  # added kind -> (host, place)
    for e in edges:
        if e.stage:
            mounts[e.stage[1]].add((e.stage[0], e.stage[3]))
    out = []
    for agent, node in sorted(problem.starts):
        loc, held = node
        if held != NOTHING:
            continue
        mine = [j for j, e in enumerate(edges) if e.agent == agent]
        leaving = [j for j in mine if edges[j].tail == node]
        picks: dict[str, list[int]] = defaultdict(list)
        for j in leaving:
            k = edges[j].head[1]
            if edges[j].path is None and k in mounts and lying[(k, loc)]:
                picks[k].append(j)
        if not picks:
            continue
        ways = [_Opening(never=tuple(mine))]  # does nothing
        others = tuple(j for j in leaving if not any(j in c for c in picks.values()))
        ways.append(_Opening(at_least_one=(others,)))  # something else first
        for k, first in sorted(picks.items()):
            if any(lying[host] for host in mounts[k]):
                continue  # a host is there already: no constraint to add, no case to split
            plain = [j for j in mine if edges[j].tail[1] == k and edges[j].head[1] == NOTHING
                     and edges[j].stage is None]
            provided = [j for j, e in enumerate(edges) if e.agent != agent
                        and any(e.delta.get(host, 0) > 0 for host in mounts[k])]
            # nor can it learn anything before it lets go: a mount that needs what it does
            # not know yet cannot be its first
            informed = [j for j in mine if edges[j].tail[1] == k and edges[j].stage is not None
                        and edges[j].needs is None]
            ways.append(_Opening(at_least_one=(tuple(first), tuple(plain + provided),
                                               tuple(plain + informed))))
        if len(ways) == 2 + len(picks):  # every pick of the kinds there is constrained
            out.append(ways)
        else:  # "picks k first" is unconstrained for some k: fold it into "something else"
            unconstrained = tuple(j for k, c in picks.items() if any(lying[h] for h in mounts[k])
                                  for j in c)
            ways[1] = _Opening(at_least_one=(others + unconstrained,))
            out.append(ways)
    return out


@dataclass
class _FlowProblem:
    edges: list[Edge]
    A: Any  # constraint matrix without the learning rows
    lo: np.ndarray
    hi: np.ndarray
    ub: np.ndarray  # variable upper bounds
    learn: list[tuple[str, str]]
    starts: set[tuple[str, tuple[str, str]]]  # (agent, its start node)
    node_ix: dict[tuple[str, tuple[str, str]], int]  # (agent, node) -> its "ends here" column
    present: frozenset[str] = frozenset()  # the kinds some part has at the start

    def solve(self, taught: set[tuple[str, str]], first: dict[tuple[str, str], tuple] | None,
              integral: bool, deadline: float | None = None,
              opening: tuple[_Opening, ...] = ()) -> tuple[float | None, Any]:
        """This case's bound (inf when infeasible, None when not proven by `deadline`) and,
        solved with integrality, the integral solution found (None without one).

        `first[t]` is the stage at which item t is taught first. That teaching mounts a part
        on a host made before anyone knew t: from a part that was already of the host's kind
        or of an earlier kind of its chain at the start, through the stages after that kind,
        each mounted at least once by an action that neither needs t nor teaches it
        (`_made_before`). `first` None: the items in `taught` are used without a teacher."""
        left = 3600.0 if deadline is None else deadline - time.monotonic()
        if left <= 0:
            return None, None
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

        for way in opening:
            ub[list(way.never)] = 0.0
            for columns in way.at_least_one:
                at_least_one(list(columns))
        for item in sorted(taught) if first is not None else ():
            teachers = [e for e in self.edges if e.teaches == item and e.stage == first[item]]
            at_least_one([j for j, e in enumerate(self.edges)
                          if e.teaches == item and e.stage == first[item]])
            for stage in self._made_before(first[item]):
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
            return math.inf, None
        if integral:  # the dual bound holds even when the search was stopped early
            bound = getattr(res, "mip_dual_bound", None)
            if bound is not None and np.isfinite(bound):
                return float(bound), res.x
        # An LP stopped early has no bound: its objective is that of a non-optimal basis.
        return (float(res.fun) if res.status == 0 and res.fun is not None else None), None


    def _made_before(self, stage: tuple[str, str, str, str]) -> list[tuple[str, str, str, str]]:
        """The stages every plan mounts before `stage`'s host can be had: back from its host
        kind along the chain, up to the first kind some part already has at the start (a
        host already that far along needs none of the stages before it)."""
        made = {e.stage[2]: e.stage for e in self.edges if e.stage}
        out, host = [], stage[0]
        while host in made and made[host] not in out and host not in self.present:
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
    at_node: dict[tuple[str, tuple[str, str]], list[tuple[int, float]]] = defaultdict(list)
    by_place: dict[tuple[str, str], list[tuple[int, float]]] = defaultdict(list)
    for j, e in enumerate(edges):
        at_node[(e.agent, e.tail)].append((j, 1.0))
        at_node[(e.agent, e.head)].append((j, -1.0))
        for key, d in e.delta.items():
            by_place[key].append((j, float(d)))
    for (a, n), i in node_ix.items():  # enter + start == leave + end, at every node
        m.add(at_node[(a, n)] + [(n_edges + i, 1.0)], *(2 * (1.0 if start[a] == n else 0.0,)))
    for a in agents:
        m.add([(n_edges + i, 1.0) for (b, _), i in node_ix.items() if b == a], 1.0, 1.0)
    for key in places:
        m.add(by_place[key], wanted[key] - counts[key], np.inf)
    costs = [e.cost for e in edges if e.cost > 0]
    if upper is not None and costs:
        # a plan costing at most `upper` does at most this many actions
        _connected(m, ub, edges, {a: start[a][0] for a in agents},
                   int(upper / min(costs)) + 1)
    learn = sorted({e.needs for e in edges if e.needs})
    A, lo, hi = m.matrix(len(ub))
    return _FlowProblem(edges, A, lo, hi, np.array(ub), learn, set(start.items()), node_ix,
                        frozenset(kinds.values()))


def _connected(m: _Rows, ub: list[float], edges: list[Edge], home: dict[str, str],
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
