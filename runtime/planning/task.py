"""A planning task: objects, static facts, state, goal and action costs, built from a cell.

The state is what changes (where parts and agents are, what robots know); the statics encode
feasibility, so infeasible groundings never reach a planner. Goals are "units": one part of a
kind at a location. Parts of one kind are interchangeable, so a unit is bound to a concrete part
only when a task is built, and only the parts a task needs are put into it.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass

from runtime.cell.actions import NO_INFO, NOTHING, Atom
from runtime.cell.model import Cell
from runtime.planning.costs import CostModel, guided_placements

State = frozenset[Atom]


@dataclass(frozen=True)
class Unit:
    """One goal unit: a part of `kind` at `at`."""

    kind: str
    at: str


@dataclass(frozen=True)
class Task:
    objects: dict[str, tuple[str, ...]]  # PDDL type -> names
    static: frozenset[Atom]
    init: State
    goal: frozenset[Atom]
    costs: dict[Atom, float]  # cost function term -> real cost


def part_index(name: str) -> tuple[str, int]:
    m = re.fullmatch(r"(.+)_(\d+)", name)
    return (m.group(1), int(m.group(2))) if m else (name, 0)


def initial_state(cell: Cell, cycles: int = 1) -> State:
    """Parts (`count` per cycle, named `<kind>_<i>`), agents at their start, initial I_k."""
    atoms: set[Atom] = set()
    for kind, part in cell.parts.items():
        for i in range(1, part.count * cycles + 1):
            atoms |= {("at", f"{kind}_{i}", part.at), ("kind", f"{kind}_{i}", kind)}
    for name, agent in cell.agents.items():
        atoms |= {("agent-at", name, agent.at), ("carries", name, NOTHING), ("knows", name, NO_INFO)}
        atoms |= {("knows", name, item) for item in agent.knows}
    return frozenset(atoms)


def with_supply(cell: Cell, state: State, units: Iterable[Unit]) -> State:
    """The state plus fresh parts for `units` at their supply locations (an order at run time
    comes with its material), numbered after the parts already there."""
    atoms = set(state)
    top: dict[str, int] = {}
    for atom in state:
        if atom[0] in ("kind", "mounted"):
            kind, i = part_index(atom[1])
            top[kind] = max(top.get(kind, 0), i)
    for unit in units:
        product = next((p for p in cell.products.values()
                        if unit.kind in [s[2] for s in p.stages()]), None)
        chain = [product.host, *product.add] if product else [unit.kind]
        for kind in chain:
            top[kind] = top.get(kind, 0) + 1
            name = f"{kind}_{top[kind]}"
            atoms |= {("at", name, cell.parts[kind].at), ("kind", name, kind)}
    return frozenset(atoms)


def goal_units(cell: Cell, cycles: int = 1) -> list[Unit]:
    """The goal as units, cycle by cycle."""
    return [Unit(g.kind, g.at) for _ in range(cycles) for g in cell.goal for _ in range(g.count)]


def knowledge_of(state: State) -> dict[str, frozenset[str]]:
    """I_k per agent as recorded in a state."""
    out: dict[str, set[str]] = {}
    for atom in state:
        if atom[0] == "knows":
            out.setdefault(atom[1], set()).add(atom[2])
    return {k: frozenset(v) for k, v in out.items()}


def parts_in(state: State) -> dict[str, str]:
    """part -> current kind."""
    return {a[1]: a[2] for a in state if a[0] == "kind"}


def locate(state: State, part: str) -> str | None:
    """The location of a part, or None when held or mounted."""
    return next((a[2] for a in state if a[0] == "at" and a[1] == part), None)


def achieved(state: State, unit: Unit, part: str) -> bool:
    return ("at", part, unit.at) in state and ("kind", part, unit.kind) in state


def kind_chain(cell: Cell, kind: str) -> list[str]:
    """The kinds a part passes through on its way to `kind` (the host kind first)."""
    for product in cell.products.values():
        chain = [product.host] + [after for _, _, after in product.stages()]
        if kind in chain:
            return chain[: chain.index(kind) + 1]
    return [kind]


def bind_units(cell: Cell, state: State, units: Iterable[Unit],
               taken: dict[int, str] | None = None) -> dict[int, str]:
    """Bind each unit (by index) to a distinct part, preferring parts already furthest along.

    Progress counts first (a part at its goal location with the goal kind, then a later stage),
    then the lowest part index, so fresh supply parts are used in order.
    """
    binding = dict(taken or {})
    used = set(binding.values())
    kinds = parts_in(state)
    for i, unit in enumerate(units):
        if i in binding:
            continue
        chain = kind_chain(cell, unit.kind)
        candidates = [p for p, k in kinds.items() if k in chain and p not in used]
        if not candidates:
            continue

        def progress(p: str, unit: Unit = unit, chain: list[str] = chain) -> tuple:
            return (-int(achieved(state, unit, p)), -chain.index(kinds[p]),
                    -int(locate(state, p) != cell.parts[chain[0]].at), part_index(p)[1])

        best = min(candidates, key=progress)
        binding[i] = best
        used.add(best)
    return binding


def needed_parts(cell: Cell, state: State, hosts: Iterable[str]) -> set[str]:
    """The parts a task needs: every part already in play, the bound hosts, and one untouched
    supply part of each kind still to be mounted on a bound host."""
    kinds = parts_in(state)
    in_play = {p for p, k in kinds.items()
               if k not in cell.parts or locate(state, p) != cell.parts[k].at}
    chosen = set(in_play) | set(hosts)
    for host in hosts:
        kind = kinds[host]
        for product in cell.products.values():
            stages = product.stages()
            after = [s[2] for s in stages]
            if kind != product.host and kind not in after:
                continue
            start = 0 if kind == product.host else after.index(kind) + 1
            for _, added, _ in stages[start:]:
                free = sorted((p for p, k in kinds.items() if k == added and p not in chosen),
                              key=lambda p: part_index(p)[1])
                if free:
                    chosen.add(free[0])
    return chosen


def _part_of(atom: Atom) -> str | None:
    if atom[0] in ("at", "kind", "mounted"):
        return atom[1]
    return atom[2] if atom[0] == "holding" else None


def build_task(cell: Cell, model: CostModel, state: State, goal: Iterable[tuple[Unit, str]],
               parts: set[str] | None = None) -> Task:
    """A task over `state` restricted to `parts` (default: all), with the goal units bound to
    the given parts. Infeasible groundings get no static fact and no cost."""
    all_parts = parts_in(state)
    keep = set(all_parts) if parts is None else set(parts)
    init = frozenset(a for a in state if _part_of(a) in keep or _part_of(a) is None)
    kinds = cell.kinds()
    static: set[Atom] = set()
    costs: dict[Atom, float] = {}
    info = {NO_INFO} | {i for a in cell.agents.values() for i in (*a.requires.values(), *a.knows)}
    info |= {a[2] for a in state if a[0] == "knows"}

    def offer(fact: Atom, key: Atom, value: float) -> None:
        if not math.isinf(value):
            static.add(fact)
            costs[key] = value

    for w, path in cell.paths.items():
        a, b = path.ends
        static |= {("connects", w, a, b), ("connects", w, b, a)}
    for agent in cell.agents.values():
        n = agent.name
        for loc in cell.locations:
            static.add(("needs-pick", n, loc, agent.requires.get(("pick", loc), NO_INFO)))
            static.add(("needs-place", n, loc, agent.requires.get(("place", loc), NO_INFO)))
            for k in kinds:
                offer(("can-pick", n, k, loc), ("pick-cost", n, k, loc),
                      model.cost(n, "pick", k, loc).informed_total)
                offer(("can-place", n, k, loc), ("place-cost", n, k, loc),
                      model.cost(n, "place", k, loc).informed_total)
        for w in cell.paths:
            for k in (*kinds, NOTHING):
                offer(("can-move", n, w, k), ("move-cost", n, w, k),
                      model.cost(n, "move", None if k == NOTHING else k, w).informed_total)
    for product in cell.products.values():
        for before, added, after in product.stages():
            static.add(("stage", before, added, after, product.at))
    for (_, added, _), team in guided_placements(model):
        guide, lead = team.agents
        offer(("can-guide", guide, lead, added, team.place),
              ("guide-cost", guide, lead, added, team.place), team.total)
    goal_atoms = frozenset(atom for unit, part in goal
                           for atom in (("at", part, unit.at), ("kind", part, unit.kind)))
    objects = {
        "agent": tuple(cell.agents),
        "part": tuple(sorted(keep, key=part_index)),
        "parttype": (*kinds, NOTHING),
        "location": tuple(cell.locations),
        "path": tuple(cell.paths),
        "info": tuple(sorted(info)),
    }
    return Task(objects, frozenset(static), init, goal_atoms, costs)
