"""A plan from the flow bound's solution: when the relaxation's optimum can be carried out,
it is a plan whose cost *is* the bound, so it is optimal by construction.

The flow bound (`runtime.planning.bound`) relaxes a plan to counts: how often each agent does
each kind of action, as a walk of (location, kind in hand) nodes, with parts balanced per kind
and place. It drops the order between agents: a robot may mount a motor "before" the frame is
on the press, a worker may guide "without" waiting for the robot. The unit-by-unit search
(`solve._by_unit`) keeps the order but plans each unit greedily, leaving agents where the next
unit finds them badly placed: on cells with many agents that costs a few percent per cycle,
and the bound cannot prove such a plan optimal, because it is not.

`plan_from_walks` tries to carry out the relaxation's solution as it is: every agent walks its
own edges (an Euler trail of its multigraph), one action at a time in turn, and an agent whose
next action cannot be done yet (no part there yet, no guide there yet) waits. Concrete parts
are chosen as the walk goes. When every walk completes, the steps form a valid plan whose cost
is the solution's value; when the agents deadlock, there is no such plan and None says so (the
caller keeps the plan it has). The caller validates the result like any other plan.

Which of an agent's possible next edges it walks is a choice (an arm free at the jig may fetch
the cap or the wheel first), and a bad one can deadlock walks that another order completes:
`ORDERS` walks are tried, the first cheapest edge first, then seeded shuffles of the ties.
"""

from __future__ import annotations

import random
from collections import defaultdict, deque
from collections.abc import Mapping

from runtime.cell.actions import NO_INFO, NOTHING
from runtime.planning.bound import Edge, FlowBound
from runtime.planning.plan import Step
from runtime.planning.task import State, Task, locations, part_index, parts_in

Node = tuple[str, str]  # (location, kind in hand)
ORDERS = 16  # edge orders tried before the walks are given up as deadlocked


class _Walker:
    """One agent's remaining walk: its edges with counts, where it stands, what it holds."""

    def __init__(self, agent: str, at: Node, edges: list[tuple[Edge, int]]) -> None:
        self.agent, self.at, self.held = agent, at, None
        self.left = {id(e): n for e, n in edges}
        self.edges = {id(e): e for e, _ in edges}
        self.out: dict[Node, list[int]] = defaultdict(list)
        for e, _ in edges:
            self.out[e.tail].append(id(e))

    @property
    def done(self) -> bool:
        return not any(self.left.values())

    def options(self) -> list[Edge]:
        return [self.edges[k] for k in self.out[self.at] if self.left[k]]

    def keeps_a_trail(self, e: Edge) -> bool:
        """Whether, after `e`, every remaining edge can still be reached from where it leads
        (Fleury's rule: never cut off edges still to walk). Only an edge taken for the last
        time can change the graph the rest of the walk runs on."""
        if self.left[id(e)] > 1:
            return True
        rest = {k for k, n in self.left.items() if n and k != id(e)}
        seen, todo = {e.head}, [e.head]
        while todo:
            node = todo.pop()
            for k in self.out[node]:
                if k in rest:
                    rest.discard(k)
                    head = self.edges[k].head
                    if head not in seen:
                        seen.add(head)
                        todo.append(head)
        return not rest


def plan_from_walks(task: Task, state: State, flow: FlowBound,
                    durations: Mapping[str, float]) -> list[Step] | None:
    """The steps that carry out `flow`'s walks on `state`, or None when they deadlock in
    every one of `ORDERS` edge orders (or its solution is missing). `task` gives the statics
    (what each agent needs to know where).

    The walks are simulated in time with the actions' `durations`: the next step is the one
    that can start soonest, each part is taken in the order it became ready, so the plan's
    order is one a schedule can follow without agents waiting on each other needlessly."""
    if not flow.walks:
        return None
    for seed in range(ORDERS):
        steps = _walk(task, state, flow, durations, seed)
        if steps is not None:
            return steps
    return None


def _walk(task: Task, state: State, flow: FlowBound, durations: Mapping[str, float],
          seed: int) -> list[Step] | None:
    """One simulation of the walks; `seed` 0 takes each agent's cheapest edge first, other
    seeds break the order at random (reproducibly)."""
    rng = random.Random(seed)
    tie: dict[int, float] = {}

    def order(e: Edge) -> tuple:
        if seed:
            tie.setdefault(id(e), rng.random())
        return (e.path is not None, tie.get(id(e), e.cost))
    needs = {a[:3]: a[3] for a in task.static if a[0] in ("needs-pick", "needs-place")}
    knows = {(a[1], a[2]) for a in state if a[0] == "knows"}
    kinds, where = parts_in(state), locations(state)
    lying: dict[tuple[str, str], deque[str]] = defaultdict(deque)  # (kind, place) -> parts
    for part in sorted(kinds, key=part_index):  # lowest index first
        if part in where:
            lying[(kinds[part], where[part])].append(part)
    ready: dict[str, float] = dict.fromkeys(kinds, 0.0)  # part -> when it lies there
    at = {a[1]: a[2] for a in state if a[0] == "agent-at"}
    hand = {a[1]: a[2] for a in state if a[0] == "carries"}
    holding = {a[1]: a[2] for a in state if a[0] == "holding"}
    by_agent: dict[str, list[tuple[Edge, int]]] = defaultdict(list)
    for e, n in flow.walks:
        by_agent[e.agent].append((e, n))
    walkers = {a: _Walker(a, (at[a], hand.get(a, NOTHING)), by_agent[a]) for a in sorted(at)}
    for a, w in walkers.items():
        w.held = holding.get(a)
    clock = dict.fromkeys(walkers, 0.0)  # agent -> when it is done with its last step
    steps: list[Step] = []
    limit = sum(n for _, n in flow.walks)  # each step walks one edge

    def informed(agent: str, pred: str, loc: str) -> str | None:
        item = needs.get((pred, agent, loc), NO_INFO)
        return item if item == NO_INFO or (agent, item) in knows else None

    def step_for(w: _Walker, e: Edge) -> tuple[Step, float] | None:
        """The concrete step for edge `e` now and when it could start, or None when it cannot
        be done yet."""
        loc, k = e.tail
        if e.path is not None:
            return Step("move", (w.agent, k, e.path, loc, e.head[0])), clock[w.agent]
        if e.guide is not None:
            g, spot = e.guide
            host_kind, added, result, _ = e.stage
            if walkers[g].at != spot or not lying[(host_kind, loc)]:
                return None
            host = lying[(host_kind, loc)][0]
            item = needs.get(("needs-place", w.agent, loc), NO_INFO)
            return (Step("cooperate", (g, w.agent, w.held, added, host, host_kind, result, loc,
                                       item)), max(clock[w.agent], clock[g], ready[host]))
        if k == NOTHING:  # a pick
            kind = e.head[1]
            item = informed(w.agent, "needs-pick", loc)
            if item is None or not lying[(kind, loc)]:
                return None
            part = lying[(kind, loc)][0]
            return (Step("pick", (w.agent, part, kind, loc, item)),
                    max(clock[w.agent], ready[part]))
        item = informed(w.agent, "needs-place", loc)
        if item is None:
            return None
        if e.stage is None:
            return Step("place", (w.agent, w.held, k, loc, item)), clock[w.agent]
        host_kind, added, result, _ = e.stage
        if not lying[(host_kind, loc)]:
            return None
        host = lying[(host_kind, loc)][0]
        return (Step("assemble", (w.agent, w.held, added, host, host_kind, result, loc, item)),
                max(clock[w.agent], ready[host]))

    def take(w: _Walker, e: Edge, step: Step, begin: float) -> None:
        w.left[id(e)] -= 1
        w.at = e.head
        loc = e.tail[0]
        end = begin + durations[step.action]
        clock[w.agent] = end
        if step.action == "pick":
            w.held = lying[(e.head[1], loc)].popleft()
        elif step.action == "place":
            lying[(e.tail[1], loc)].append(w.held)
            ready[w.held] = end
            w.held = None
        elif step.action in ("assemble", "cooperate"):
            host_kind, _, result, _ = e.stage
            host = lying[(host_kind, loc)].popleft()
            lying[(result, loc)].append(host)
            ready[host] = end
            w.held = None
            if step.action == "cooperate":
                clock[e.guide[0]] = end
                if e.teaches:
                    knows.add(e.teaches)
        steps.append(step)

    def guiding(w: _Walker) -> bool:
        """Whether a walk still needs `w` where it stands, to guide it there."""
        return any(other.left[k] and other.edges[k].guide == (w.agent, w.at)
                   for other in walkers.values() for k in other.left)

    def spare(w: _Walker, stage: tuple[str, str, str, str]) -> bool:
        """Whether a host for `stage` lies at its place that no other agent already holding
        the part to mount on it will take first."""
        host_kind, added, _, place = stage
        claimed = sum(1 for o in walkers.values() if o is not w and o.at[1] == added and
                      any(n and o.edges[k].stage == stage for k, n in o.left.items()))
        return len(lying[(host_kind, place)]) > claimed

    def usable(w: _Walker, kind: str) -> bool:
        """Whether `w`, holding `kind`, has something left to do with it that it could do
        now: put it down, or mount it on a host that lies at the assembly place."""
        for k, n in w.left.items():
            e = w.edges[k]
            if n and e.tail[1] == kind and e.head[1] == NOTHING and e.path is None:
                if e.stage is None or spare(w, e.stage):
                    return True
        return False

    def worth_it(w: _Walker, e: Edge) -> bool:
        """Whether `e` leads to work that can be done now: an action where it stands, a pick
        of a part it can use at once, or a move to such work. Picking up a part that only
        waits in hand (a cover before the shaft is on) can block the walk."""
        if e.path is None:
            return e.head[1] == NOTHING or usable(w, e.head[1])
        _, kind = e.head
        after = [w.edges[k] for k in w.out[e.head] if w.left[k] and w.edges[k].path is None]
        if kind != NOTHING:
            return any(x.stage is None or spare(w, x.stage) for x in after)
        return any(x.head[1] == NOTHING or (lying[(x.head[1], x.tail[0])] and
                                            usable(w, x.head[1])) for x in after)

    # The step that can start soonest: first only work that can be done now, guides staying
    # where they are needed; then guides may leave; then any step the walk allows (a part
    # picked up early, if it must).
    while not all(w.done for w in walkers.values()):
        if len(steps) >= limit:
            return None
        for patient, picky in ((True, True), (False, True), (False, False)):
            best = None
            for w in walkers.values():
                if w.done or (patient and guiding(w)):
                    continue
                # work where it stands before leaving
                for e in sorted(w.options(), key=order):
                    found = step_for(w, e)
                    if found is not None and (not picky or worth_it(w, e)) and \
                            w.keeps_a_trail(e):
                        if best is None or found[1] < best[3]:
                            best = (w, e, found[0], found[1])
                        break
            if best is not None:
                take(*best)
                break
        else:
            return None
    return steps
