"""A valid plan in milliseconds, for any cell: parts routed one at a time, cheapest first.

Why: a search, even a greedy one, costs a planner process and a translation per call (0.3 s
and up per goal unit on seven agents, seconds on fifty), and a floor that has just seen a
failure should not wait that long for *some* valid plan. This builds one directly from the
task's statics and costs, in the process, with no search over the state space:

- goal units are taken in order, each with the part bound to it (`bind_units`);
- the host goes to its assembly place, each part still to be mounted is brought and mounted
  (by an agent that knows what it needs there, or guided by a worker who walks there empty-
  handed, which teaches it), and the product is taken to the unit's place;
- each of those moves of one part is the cheapest route for it (`_route`, Dijkstra over
  "where the part is, and who holds it"): an agent fetches it from where it stands (its own
  cheapest walk there, empty-handed), carries it along the paths it may take with it, and may
  put it down for another agent to take on (a relay); the world is then advanced by those
  steps and the next move is routed from there.

It is greedy (each move the cheapest given the agents' positions now, never a detour for the
next one), so its plan is only a first one: the relaxation's plan or A* improve on it, and the
flow bound says how far it may be from the optimum. It returns None where its greedy choices
get stuck (a part no agent can reach from where they stand); the caller then searches.
"""

from __future__ import annotations

import bisect
import heapq
import itertools
import math
from collections import defaultdict

from runtime.cell.actions import NO_INFO, NOTHING
from runtime.planning.plan import Step
from runtime.planning.task import State, Task, Unit

_Node = tuple[str, str | None]  # (where the part is, the agent holding it; None: it lies there)


class _World:
    """The state as the construction advances it: who is where with what, what lies where,
    what each robot knows, and which parts are spoken for."""

    def __init__(self, task: Task, state: State) -> None:
        self.costs, self.static = task.costs, task.static
        self.needs = {a[:3]: a[3] for a in task.static if a[0] in ("needs-pick", "needs-place")}
        self.stages = [a[1:] for a in task.static if a[0] == "stage"]
        self.paths: dict[str, list[tuple[str, str, str]]] = defaultdict(list)  # from -> (w, to)
        for a in sorted(task.static):
            if a[0] == "connects":
                self.paths[a[2]].append((a[1], a[2], a[3]))
        self.agents = list(task.objects["agent"])
        self.at = {a[1]: a[2] for a in state if a[0] == "agent-at"}
        self.holding = {a[1]: a[2] for a in state if a[0] == "holding"}
        self.held_by = {p: a for a, p in self.holding.items()}
        self.kind = {a[1]: a[2] for a in state if a[0] == "kind"}
        self.lies = {a[1]: a[2] for a in state if a[0] == "at"}
        self.knows = {(a[1], a[2]) for a in state if a[0] == "knows"}
        # the parts lying at each (kind, place), in name order: which one is taken is a choice
        # among equals, and the same choice run after run
        self.pile: dict[tuple[str, str], list[str]] = defaultdict(list)
        for part, loc in sorted(self.lies.items()):
            if part in self.kind:
                self.pile[(self.kind[part], loc)].append(part)
        self._walks: dict[tuple[str, str, str, str], tuple[float, list[Step]] | None] = {}
        self.steps: list[Step] = []

    def holder(self, part: str) -> str | None:
        return self.held_by.get(part)

    def _lay(self, part: str, loc: str) -> None:
        self.lies[part] = loc
        bisect.insort(self.pile[(self.kind[part], loc)], part)

    def _lift(self, part: str) -> None:
        loc = self.lies.pop(part)
        self.pile[(self.kind[part], loc)].remove(part)

    def info(self, pred: str, agent: str, loc: str) -> str | None:
        """The item `agent` needs for `pred` at `loc` if it knows it (NO_INFO when none is
        needed), else None."""
        item = self.needs.get((pred, agent, loc), NO_INFO)
        return item if item == NO_INFO or (agent, item) in self.knows else None

    def walk(self, agent: str, kind: str, goal: str) -> tuple[float, list[Step]] | None:
        """The cheapest way for `agent`, carrying `kind` (or nothing), from where it stands to
        `goal`: its cost and move steps, or None."""
        key = (agent, self.at[agent], kind, goal)
        if key not in self._walks:
            self._walks[key] = self._walk(agent, kind, goal)
        return self._walks[key]

    def _walk(self, agent: str, kind: str, goal: str) -> tuple[float, list[Step]] | None:
        start = self.at[agent]
        best: dict[str, float] = {start: 0.0}
        back: dict[str, tuple[str, str]] = {}
        heap = [(0.0, start)]
        while heap:
            cost, loc = heapq.heappop(heap)
            if loc == goal:
                out, here = [], goal
                while here != start:
                    w, prev = back[here]
                    out.append(Step("move", (agent, kind, w, prev, here)))
                    here = prev
                return cost, out[::-1]
            if cost > best[loc]:
                continue
            for w, _, to in self.paths[loc]:
                step = self.costs.get(("move-cost", agent, w, kind))
                if step is not None and cost + step < best.get(to, math.inf):
                    best[to], back[to] = cost + step, (w, loc)
                    heapq.heappush(heap, (cost + step, to))
        return None

    def do(self, step: Step) -> None:
        """Advance the world by `step` (already known to be applicable)."""
        a, args = step.action, step.args
        if a == "move":
            self.at[args[0]] = args[4]
        elif a == "pick":
            self.holding[args[0]], self.held_by[args[1]] = args[1], args[0]
            self._lift(args[1])
        elif a == "place":
            del self.holding[args[0]], self.held_by[args[1]]
            self._lay(args[1], args[3])
        else:  # assemble or cooperate: the part mounted, the host one stage on
            lead, part, host, result = (args[0], args[1], args[3], args[5]) if a == "assemble" \
                else (args[1], args[2], args[4], args[6])
            del self.holding[lead], self.held_by[part]
            self.kind.pop(part, None)
            loc = self.lies[host]
            self._lift(host)
            self.kind[host] = result
            self._lay(host, loc)
            if a == "cooperate" and args[8] != NO_INFO:
                self.knows.add((lead, args[8]))
        self.steps.append(step)


def construct(task: Task, state: State, units: list[Unit], bindings: dict[int, str],
              chains: dict[str, list[str]]) -> list[Step] | None:
    """Steps that reach every unit from `state` (each unit by the part `bindings` gives it;
    `chains[kind]` the kinds a part passes through to become `kind`), or None where the
    greedy construction gets stuck. The caller validates them like any plan."""
    world = _World(task, state)
    bound = set(bindings.values())
    for i, unit in enumerate(units):
        part = bindings.get(i)
        if part is None or world.kind.get(part) not in chains[unit.kind]:
            return None
        chain = chains[unit.kind]
        for before, after in itertools.pairwise(chain[chain.index(world.kind[part]):]):
            stage = next((s for s in world.stages if s[0] == before and s[2] == after), None)
            if stage is None or not _mount(world, part, stage, bound):
                return None
        if not (world.lies.get(part) == unit.at or _route(world, part, unit.at, "place")):
            return None
    return world.steps


def _mount(world: _World, host: str, stage: tuple[str, ...], bound: set[str]) -> bool:
    """Bring `host` to the stage's place, then the cheapest part of the added kind, and mount
    it there."""
    before, added, _, place = stage
    if world.lies.get(host) != place and not _route(world, host, place, "place"):
        return False
    # parts lying together are interchangeable: the first free one of each pile is routed
    candidates = [next((p for p in pile if p not in bound), None)
                  for (k, _), pile in sorted(world.pile.items()) if k == added]
    candidates += sorted(p for p, a in world.held_by.items() if world.kind.get(p) == added
                         and p not in bound)
    tried: list[tuple[float, str]] = []
    for p in filter(None, candidates):
        cost = _route(world, p, place, "mount", host=host, dry=True)
        if cost is not None:
            tried.append((cost, p))
    if not tried:
        return False
    _, part = min(tried)
    return _route(world, part, place, "mount", host=host) is not None


def _route(world: _World, part: str, goal: str, end: str, host: str | None = None,
           dry: bool = False) -> float | None:
    """Move `part` to `goal` the cheapest way and end by placing it there (`end` "place") or
    mounting it on `host` ("mount", guided where the carrier lacks what it needs to know):
    its cost, the steps applied to the world unless `dry`; None when there is no way."""
    kind = world.kind[part]
    holder = world.holder(part)
    start: _Node = (world.at[holder], holder) if holder else (world.lies[part], None)
    free = [a for a in world.agents if a not in world.holding]
    best: dict[_Node, float] = {start: 0.0}
    back: dict[_Node, tuple[_Node, list[Step]]] = {}
    used: dict[_Node, frozenset[str]] = {start: frozenset({holder} if holder else ())}
    heap: list[tuple[float, int, _Node]] = [(0.0, 0, start)]
    tie = itertools.count(1)
    finish: tuple[float, _Node, list[Step]] | None = None
    while heap:
        cost, _, node = heapq.heappop(heap)
        if cost > best[node] or (finish and cost >= finish[0]):
            continue
        loc, agent = node

        def push(nxt: _Node, extra: float, steps: list[Step], who: str | None,
                 cost: float = cost, node: _Node = node) -> None:
            if cost + extra < best.get(nxt, math.inf):
                best[nxt], back[nxt] = cost + extra, (node, steps)
                used[nxt] = used[node] | ({who} if who else set())
                heapq.heappush(heap, (cost + extra, next(tie), nxt))

        if agent is None:  # lying at loc: an agent free now, not yet used, fetches it
            for a in free:
                info = world.info("needs-pick", a, loc)
                pick = world.costs.get(("pick-cost", a, kind, loc))
                if a in used[node] or info is None or pick is None:
                    continue
                walk = world.walk(a, NOTHING, loc)
                if walk is not None:
                    push((loc, a), walk[0] + pick, walk[1] + [Step("pick", (a, part, kind, loc,
                                                                               info))], a)
            continue
        for w, _, to in world.paths[loc]:  # carried on
            step = world.costs.get(("move-cost", agent, w, kind))
            if step is not None:
                push((to, agent), step, [Step("move", (agent, kind, w, loc, to))], None)
        info = world.info("needs-place", agent, loc)
        place = world.costs.get(("place-cost", agent, kind, loc))
        if loc != goal:
            if info is not None and place is not None:  # put down for another to take on
                push((loc, None), place, [Step("place", (agent, part, kind, loc, info))], None)
            continue
        done = _ending(world, agent, part, kind, loc, end, host, info, place, used[node])
        if done is not None and (finish is None or cost + done[0] < finish[0]):
            finish = (cost + done[0], node, done[1])
    if finish is None:
        return None
    if not dry:
        steps, node = list(finish[2]), finish[1]
        while node != start:
            node, more = back[node]
            steps[:0] = more
        for step in steps:  # in route order: no agent acts twice in one route
            world.do(step)
    return finish[0]


def _ending(world: _World, agent: str, part: str, kind: str, loc: str, end: str,
            host: str | None, info: str | None, place: float | None,
            used: frozenset[str]) -> tuple[float, list[Step]] | None:
    """The last action at the goal: place, assemble, or a worker's guidance (a worker who
    has not moved in this route walking there empty-handed first)."""
    if end == "place":
        return None if info is None or place is None else \
            (place, [Step("place", (agent, part, kind, loc, info))])
    host_kind = world.kind[host]
    stage = next(s for s in world.stages if s[0] == host_kind and s[1] == kind and s[3] == loc)
    options = []
    if info is not None and place is not None:
        options.append((place, [Step("assemble", (agent, part, kind, host, host_kind, stage[2],
                                                  loc, info))]))
    item = world.needs.get(("needs-place", agent, loc), NO_INFO)
    for g in world.agents:
        guide = world.costs.get(("guide-cost", g, agent, kind, loc))
        if guide is None or g == agent or g in world.holding or g in used:
            continue
        walk = world.walk(g, NOTHING, loc)
        if walk is not None:
            options.append((walk[0] + guide, walk[1] + [Step(
                "cooperate", (g, agent, part, kind, host, host_kind, stage[2], loc, item))]))
    return min(options, key=lambda o: o[0]) if options else None

