"""Why is there no plan? Name the cause a cell integrator can act on.

`blocked` runs a relaxed reachability analysis: which (kind, place) pairs and which (agent,
place, kind in hand) situations can ever occur, ignoring that actions use parts up and undo
what held before. What it cannot reach, no plan reaches, so its answer is a proof; it is cheap
enough to run before any search. The first goal unit it cannot reach is then explained, from
the most specific cause to the most general.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from runtime.cell.actions import NO_INFO, NOTHING
from runtime.cell.model import Cell
from runtime.planning.costs import CostModel
from runtime.planning.task import State, Unit, build_task, kind_chain, locations, parts_in

_TERM_NAMES = {"F_S": "too heavy", "F_R": "out of range", "R_R": "unreachable (D = 0)",
               "F_I": "lacks information"}


def explain_unreachable(cell: Cell, model: CostModel, state: State, units: list[Unit]) -> str:
    """The cause of there being no plan, as specific as it can be named."""
    cause = blocked(cell, model, state, units)
    if cause:
        return cause
    present = set(parts_in(state).values())
    for unit in units:
        chain = kind_chain(cell, unit.kind)
        if not any(k in present for k in chain):
            return f"no {chain[0]} is left to make {unit.kind}"
    return "the goal is unreachable from this state with the agents and paths of the cell"


def blocked(cell: Cell, model: CostModel, state: State, units: list[Unit]) -> str | None:
    """Why the relaxation already fails for some unit, or None when it reaches them all."""
    able = [a for a in cell.agents.values() if a.name not in model.unavailable]
    if not able:
        return "no agent is available"
    reach = _Reach.of(cell, model, state)
    for unit in dict.fromkeys(units):
        if (unit.kind, unit.at) not in reach.have:
            return _Explain(cell, model, reach).bring(unit.kind, unit.at)
    return None


@dataclass
class _Reach:
    """The fixpoint of the relaxed task: kinds at places, agents' situations, what they know."""

    static: frozenset
    have: set[tuple[str, str]] = field(default_factory=set)  # (kind, location)
    holds: set[tuple[str, str, str]] = field(default_factory=set)  # (agent, location, in hand)
    known: set[tuple[str, str]] = field(default_factory=set)  # (agent, information item)
    needs: dict[tuple[str, str, str], str] = field(default_factory=dict)  # (pred, agent, place)

    @classmethod
    def of(cls, cell: Cell, model: CostModel, state: State) -> _Reach:
        task = build_task(cell, model, state, [], parts=set())
        kinds, where = parts_in(state), locations(state)
        reach = cls(task.static, {(k, where[p]) for p, k in kinds.items() if p in where})
        reach.needs = {a[:3]: a[3] for a in task.static if a[0] in ("needs-pick", "needs-place")}
        at = {a[1]: a[2] for a in state if a[0] == "agent-at"}
        hand = {a[1]: a[2] for a in state if a[0] == "carries"}
        reach.holds = {(a, at[a], hand.get(a, NOTHING)) for a in at if a not in model.unavailable}
        reach.known = {(a[1], a[2]) for a in state if a[0] == "knows"}
        reach._close()
        return reach

    def informed(self, agent: str, pred: str, loc: str) -> bool:
        item = self.needs.get((pred, agent, loc), NO_INFO)
        return item == NO_INFO or (agent, item) in self.known

    def _close(self) -> None:
        s = self.static
        moves = [(a[1], a[2], a[3]) for a in s if a[0] == "connects"]
        stages = [a[1:] for a in s if a[0] == "stage"]
        while True:
            before = (len(self.have), len(self.holds), len(self.known))
            for agent, loc, held in list(self.holds):
                for w, x, y in moves:
                    if x == loc and ("can-move", agent, w, held) in s:
                        self.holds.add((agent, y, held))
                if held == NOTHING:
                    for kind, place in list(self.have):
                        if place == loc and ("can-pick", agent, kind, loc) in s and \
                                self.informed(agent, "needs-pick", loc):
                            self.holds.add((agent, loc, kind))
                    continue
                solo = ("can-place", agent, held, loc) in s and \
                    self.informed(agent, "needs-place", loc)
                if solo:
                    self.have.add((held, loc))
                    self.holds.add((agent, loc, NOTHING))
                for host, added, result, place in stages:
                    if added != held or place != loc or (host, loc) not in self.have:
                        continue
                    guides = [g for g, gl, gh in self.holds if gl == loc and gh == NOTHING
                              and ("can-guide", g, agent, held, loc) in s]
                    if solo or guides:
                        self.have.add((result, loc))
                        self.holds.add((agent, loc, NOTHING))
                    if guides:
                        self.known.add((agent, self.needs.get(("needs-place", agent, loc), NO_INFO)))
            if (len(self.have), len(self.holds), len(self.known)) == before:
                return


@dataclass
class _Explain:
    cell: Cell
    model: CostModel
    reach: _Reach

    def bring(self, kind: str, loc: str) -> str:
        """Why no part of `kind` can ever be at `loc`."""
        stage = self._stage_making(kind)
        if stage and not any(k == kind for k, _ in self.reach.have):
            return self.make(*stage)
        able = [a for a in self.cell.agents if a not in self.model.unavailable]
        placers = [a for a in able if ("can-place", a, kind, loc) in self.reach.static]
        weight = self.cell.weight(kind)
        if all(weight > self.cell.agents[a].limit for a in able):
            limits = ", ".join(f"{self.cell.agents[a].limit:g} kg ({a})" for a in able)
            if stage:
                parts = " + ".join(f"{k} {self.cell.weight(k):g} kg" for k in self._contents(kind))
                return (f"no agent can carry {kind} from {stage[3]} to {loc}: it weighs "
                        f"{weight:g} kg ({parts}), limits {limits}")
            return f"no agent can lift part {kind}: it weighs {weight:g} kg, limits {limits}"
        if not placers:
            why = "; ".join(f"{a}: {self._blocking(a, 'place', kind, loc)}" for a in self._all())
            return f"{loc} is out of every agent's range: no agent can place {kind} there ({why})"
        for agent in placers:  # it gets there with the part, but may not put it down
            if (agent, loc, kind) in self.reach.holds and \
                    not self.reach.informed(agent, "needs-place", loc):
                item = self.reach.needs[("needs-place", agent, loc)]
                return (f"{agent} needs {item} to place {kind} at {loc}, and no agent can "
                        f"teach it ({self._teachers(agent, kind, loc)})")
        sources = sorted({place for k, place in self.reach.have if k == kind})
        where = ", ".join(sources) or "anywhere"
        return (f"no agent that can place {kind} at {loc} ({', '.join(placers)}) can bring it "
                f"there from {where}: no path it may take, or it cannot pick {kind} there")

    def make(self, host: str, added: str, result: str, loc: str) -> str:
        """Why `result` can never be made at `loc` from `host` and `added`."""
        if (host, loc) not in self.reach.have:
            return self.bring(host, loc)
        carriers = [a for a in self.cell.agents if (a, loc, added) in self.reach.holds]
        if not carriers:
            return self.bring(added, loc).replace(f"place {added} there", f"bring {added} there")
        for robot in carriers:
            cost = self.model.cost(robot, "place", added, loc)
            if math.isinf(cost.terms["F_I"]) and not math.isinf(cost.informed_total):
                return (f"{robot} needs {cost.required} to mount {added} at {loc}, and no agent "
                        f"can teach it ({self._teachers(robot, added, loc)})")
        why = "; ".join(f"{a}: {self._blocking(a, 'place', added, loc)}" for a in carriers)
        return f"no agent that can bring {added} to {loc} can mount it there ({why})"

    def _teachers(self, robot: str, added: str, loc: str) -> str:
        humans = [a.name for a in self.cell.agents.values() if not a.is_robot]
        if not humans:
            return "only a human can guide a robot, and the cell has none"
        if all(h in self.model.unavailable for h in humans):
            return f"only a human can guide {robot}: {', '.join(humans)} unavailable"
        able = [h for h in humans if h not in self.model.unavailable]
        if not any(("can-guide", h, robot, added, loc) in self.reach.static for h in able):
            return f"no available human can guide {robot} placing {added} at {loc}"
        return f"no available human ({', '.join(able)}) can get to {loc} empty-handed"

    def _stage_making(self, kind: str) -> tuple[str, str, str, str] | None:
        return next((a[1:] for a in self.reach.static if a[0] == "stage" and a[3] == kind), None)

    def _contents(self, kind: str) -> list[str]:
        for product in self.cell.products.values():
            for i, (_, _, after) in enumerate(product.stages()):
                if after == kind:
                    return [product.host, *product.add[: i + 1]]
        return [kind]

    def _all(self) -> list[str]:
        return list(self.cell.agents)

    def _blocking(self, agent: str, action: str, kind: str, place: str) -> str:
        if agent in self.model.unavailable:
            return "unavailable"
        cost = self.model.cost(agent, action, kind, place)
        bad = [_TERM_NAMES.get(t, t) for t, v in cost.terms.items() if math.isinf(v) and t != "F_I"]
        return ", ".join(bad) or "feasible"
