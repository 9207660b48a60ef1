"""Agent-aware action costs: paper Section IV, as resolved in docs/cost-model.md.

Each term is a number or `math.inf` and carries its origin ("computed" or "pinned") so that
`shopfloor costs` can explain every figure. The per-equation functions are public so that tests
can check each equation on its own, edge cases included.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

from runtime.cell.model import TERMS, Agent, Cell
from runtime.errors import CellError

INF = math.inf


# --- the equations --------------------------------------------------------------------------

def strength_criterion(weight: float, limit: float) -> float:
    """S_a = 1 - W_P / S_L."""
    return 1.0 - weight / limit


def strength_term(weight: float, limit: float) -> float:
    """F_S: 0 when the agent can carry the part (W_P <= S_L, i.e. S_a >= 0), else inf."""
    return 0.0 if weight <= limit else INF


def information_term(required: str | None, known: Iterable[str]) -> float:
    """F_I: 0 when the required information is known (or nothing is required), else inf."""
    return 0.0 if required is None or required in set(known) else INF


def range_term(inside: Iterable[bool]) -> float:
    """F_R: 0 when every point of the action is inside the robot's range, else inf."""
    return 0.0 if all(inside) else INF


def reachability_term(d: float) -> float:
    """R_R from the reachability index D (0..100)."""
    if d > 60:
        return 0.0
    if d > 20:
        return 1.0 - d / 100.0
    if d > 0:
        return 100.0 / d
    return INF


def robot_safety(risk: float, d: float) -> float:
    """C_S for a robot: (1 + C_K) * D / 100."""
    return (1.0 + risk) * d / 100.0


def human_safety(intersection: float, risk: float, d_max: float) -> float:
    """C_S for a human: (C_I + C_K) * D_max / 100, D_max the best robot reachability at pos."""
    return (intersection + risk) * d_max / 100.0


def intersection_term(crosses_robot_range: bool, k_c: float) -> float:
    """C_I: K_C when the worker's trajectory crosses a robot's range, else 0."""
    return k_c if crosses_robot_range else 0.0


def cooperation_level(kinds: Iterable[str], c_h: float, c_r: float) -> float:
    """C_P for a team given its members' kinds ("human" / "robot")."""
    kinds = list(kinds)
    n = len(kinds)
    if n == 0:
        raise ValueError("a team has at least one agent")
    humans = sum(k == "human" for k in kinds)
    if humans == n:
        base = c_h
    elif humans == 0:
        base = c_r
    else:
        base = (c_h + c_r) / 2.0
    return (1.0 + base) ** (n - 1)


def agent_total(terms: Mapping[str, float]) -> float:
    """C_agent = 1 + F_S + F_I + F_R + R_R + C_S (C_I counts inside C_S only, as Table I)."""
    values = [terms[t] for t in ("F_S", "F_I", "F_R", "R_R", "C_S")]
    return INF if any(math.isinf(v) for v in values) else 1.0 + sum(values)


def team_total(c_p: float, agent_totals: Iterable[float]) -> float:
    """C_total = C_P * mean(C_agent)."""
    totals = list(agent_totals)
    return INF if any(math.isinf(t) for t in totals) else c_p * sum(totals) / len(totals)


# --- the cost of one action for one agent ----------------------------------------------------

@dataclass(frozen=True)
class Cost:
    """All terms of one (agent, action, kind, place) with their origins."""

    agent: str
    action: str
    kind: str
    place: str
    terms: dict[str, float]
    origin: dict[str, str]
    required: str | None = None  # information item, if any
    d: tuple[float, ...] = ()  # reachability index at each point (robots only)
    d_source: str | None = None  # "capability map" or "cell file"

    @property
    def total(self) -> float:
        return agent_total(self.terms)

    @property
    def informed_total(self) -> float:
        """The total once the required information is known: what the planner pays."""
        return agent_total({**self.terms, "F_I": 0.0})


@dataclass(frozen=True)
class TeamCost:
    """A cooperative action: `guide` helps `lead` do `action` with a part of `kind` at `place`."""

    agents: tuple[str, ...]
    action: str
    kind: str
    place: str
    C_P: float
    members: tuple[Cost, ...]
    total: float


@dataclass
class CostModel:
    """Costs of a cell for a given knowledge state.

    `knowledge` maps each robot to its known information items (I_k); it defaults to the cell's
    initial `knows`. `computed=True` ignores the cell's pinned terms. `unavailable` agents (lost
    at run time) get infinite costs, and so do `banned` (agent, action, place) combinations
    (an action that failed there at run time).
    """

    cell: Cell
    knowledge: Mapping[str, frozenset[str]] | None = None
    computed: bool = False
    unavailable: frozenset[str] = frozenset()
    banned: frozenset[tuple[str, str, str]] = frozenset()
    _d_cache: dict[tuple[str, str], tuple[float, ...]] = field(default_factory=dict, repr=False)
    # tables derived from the model alone (e.g. a task's statics), kept by their users
    memo: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    def known(self, agent: str) -> frozenset[str]:
        if self.knowledge is not None and agent in self.knowledge:
            return frozenset(self.knowledge[agent])
        return self.cell.agents[agent].knows

    @cached_property
    def robots(self) -> list[Agent]:
        return [a for a in self.cell.agents.values() if a.is_robot]

    def reachability(self, robot: Agent, place: str) -> tuple[float, ...]:
        """D at every point of `place` for `robot`: given in the cell or from a capability map."""
        key = (robot.name, place)
        if key not in self._d_cache:
            self._d_cache[key] = self._reachability(robot, place)
        return self._d_cache[key]

    def _reachability(self, robot: Agent, place: str) -> tuple[float, ...]:
        if robot.computed_reachability:
            if place not in robot.mapped_reachability:
                raise CellError(self.cell.source, f"agents.{robot.name}.reachability",
                                "is 'computed', but no capability map was applied to this cell "
                                "(open it with runtime.cli._common.open_cell)")
            return robot.mapped_reachability[place]
        if place in robot.reachability:
            return (robot.reachability[place],)
        if place in self.cell.paths:
            ends = self.cell.paths[place].ends
            return tuple(robot.reachability.get(e, 0.0) for e in ends)
        return (robot.reachability.get(place, 0.0),)

    def inside_range(self, robot: Agent, place: str) -> list[bool]:
        points = self.cell.place_points(place)
        inside = [robot.in_reach(p) for p in points]
        if robot.computed_reachability:
            inside = [i and d > 0 for i, d in zip(inside, self.reachability(robot, place))]
        return inside

    def cost(self, agent_name: str, action: str, kind: str | None, place: str,
             *, waive_information: bool = False) -> Cost:
        """Every term for one agent doing `action` with a part of `kind` (None: empty) at `place`.

        `place` is a location for pick/place and a path for move.
        """
        cell, agent = self.cell, self.cell.agents[agent_name]
        weight = 0.0 if kind is None else cell.weight(kind)
        terms: dict[str, float] = {}
        required = agent.requires.get((action, place)) if agent.is_robot else None
        ds: tuple[float, ...] = ()
        terms["F_S"] = strength_term(weight, agent.limit)
        if agent.is_robot:
            terms["F_I"] = 0.0 if waive_information else information_term(
                required, self.known(agent_name))
            terms["F_R"] = range_term(self.inside_range(agent, place))
            ds = self.reachability(agent, place)
            terms["R_R"] = max(reachability_term(d) for d in ds)
            terms["C_I"] = 0.0
            risk = agent.risk.get(action, cell.risk["robot"][action])
            terms["C_S"] = max(robot_safety(risk, d) for d in ds)
        else:
            terms["F_I"] = terms["F_R"] = terms["R_R"] = 0.0
            points = cell.place_points(place)
            crosses = any(r.in_reach(p) for r in self.robots for p in points)
            terms["C_I"] = intersection_term(crosses, cell.K_C)
            d_max = max((d for r in self.robots for d in self.reachability(r, place)), default=0.0)
            risk = agent.risk.get(action, cell.risk["human"][action])
            terms["C_S"] = human_safety(terms["C_I"], risk, d_max)
        origin = dict.fromkeys(TERMS, "computed")
        if not self.computed:
            for pin in cell.pins:
                if agent_name in pin.agents and action in pin.actions and place in pin.places:
                    for term, value in pin.terms.items():
                        terms[term], origin[term] = value, "pinned"
        # What the run has learnt overrides what the cell file pins: a pinned F_R = 0 must
        # not send a lost agent out, or an agent back to where it just failed.
        if agent_name in self.unavailable:
            terms["F_R"], origin["F_R"] = INF, "agent unavailable"
        if (agent_name, action, place) in self.banned:
            terms["F_R"], origin["F_R"] = INF, "failed here at run time"
        source = None
        if ds:
            source = "capability map" if agent.computed_reachability else "cell file"
            if place in agent.lowered_by:  # obstacles or other robots take directions away
                source += f", lowered by {', '.join(agent.lowered_by[place])}"
        return Cost(agent_name, action, kind or "nothing", place, terms, origin, required, ds,
                    source)

    def team(self, guide: str, lead: str, kind: str, place: str, action: str = "place") -> TeamCost:
        """A guided action: a human guide supplies the lead's missing information."""
        guide_agent = self.cell.agents[guide]
        members = (
            self.cost(guide, action, kind, place),
            self.cost(lead, action, kind, place, waive_information=not guide_agent.is_robot),
        )
        kinds = [self.cell.agents[m.agent].kind for m in members]
        c_p = cooperation_level(kinds, self.cell.C_H, self.cell.C_R)
        return TeamCost((guide, lead), action, kind, place, c_p, members,
                        team_total(c_p, (m.total for m in members)))


def table_kind(cell: Cell) -> str:
    """The kind the cost table shows: the heaviest one (the conservative figure)."""
    return max(cell.kinds(), key=cell.weight)


def cost_table(model: CostModel, kind: str | None = None) -> dict:
    """The `shopfloor costs --json` document for a part of `kind` (default: the heaviest)."""
    cell = model.cell
    chosen = kind or table_kind(cell)
    if chosen not in cell.kinds():
        raise ValueError(f"unknown part kind {chosen!r}")
    entries = []
    for agent in cell.agents:
        for action in ("pick", "place", "move"):
            places = cell.paths if action == "move" else cell.locations
            for place in places:
                c = model.cost(agent, action, chosen, place)
                entries.append({
                    "agent": agent, "action": action, "place": place, "kind": c.kind,
                    "total": _num(c.total), "informed_total": _num(c.informed_total),
                    "requires": c.required,
                    "D": {"values": [round(d, 3) for d in c.d], "source": c.d_source}
                    if c.d else None,
                    "terms": {t: _num(v) for t, v in c.terms.items()},
                    "origin": c.origin,
                })
    cooperative = []
    for t in cooperative_options(model):
        cooperative.append({
            "agents": list(t.agents), "action": "cooperate", "guided_action": t.action,
            "kind": t.kind, "place": t.place, "C_P": round(t.C_P, 6), "total": _num(t.total),
            "members": [{"agent": m.agent, "total": _num(m.total)} for m in t.members],
        })
    return {"cell": cell.name, "computed": model.computed, "kind": chosen,
            "kind_chosen_as": "given" if kind else "heaviest", "kinds": cell.kinds(),
            "from": sources(cell, chosen),
            "entries": entries, "cooperative": cooperative}


def sources(cell: Cell, kind: str) -> list[str]:
    """Where parts of `kind` come from: a raw kind's supply locations (the planner takes each
    part from the cheapest), a product stage's assembly location."""
    if kind in cell.parts:
        return list(cell.parts[kind].supply)
    return [p.at for p in cell.products.values() if kind in (s[2] for s in p.stages())]


def guided_placements(model: CostModel) -> Iterator[tuple[tuple[str, str, str], TeamCost]]:
    """Every way a human can guide another agent through a product stage (the paper's
    COOPERATE): (stage as (before, added, after), team cost at the product's assembly
    location), feasible or not."""
    cell = model.cell
    for product in cell.products.values():
        for stage in product.stages():
            for guide in (a.name for a in cell.agents.values() if not a.is_robot):
                for lead in cell.agents:
                    if lead != guide:
                        yield stage, model.team(guide, lead, stage[1], product.at)


def cooperative_options(model: CostModel) -> list[TeamCost]:
    """The feasible guided placements."""
    return [team for _, team in guided_placements(model) if not math.isinf(team.total)]


def _num(value: float) -> float | str:
    return "inf" if math.isinf(value) else round(value, 6)
