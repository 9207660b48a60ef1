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
from collections.abc import Set as AbstractSet
from dataclasses import dataclass

from runtime.cell.actions import BY_NAME, NO_INFO, NOTHING, Atom, ground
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
    """Parts (`count` per cycle at each supply location, named `<kind>_<i>`, numbered location
    by location), agents at their start, initial I_k."""
    atoms: set[Atom] = set()
    for kind, part in cell.parts.items():
        n = part.count * cycles
        for j, place in enumerate(part.supply):
            for i in range(j * n + 1, (j + 1) * n + 1):
                atoms |= {("at", f"{kind}_{i}", place), ("kind", f"{kind}_{i}", kind)}
    for name, agent in cell.agents.items():
        atoms |= {("agent-at", name, agent.at), ("carries", name, NOTHING), ("knows", name, NO_INFO)}
        atoms |= {("knows", name, item) for item in agent.knows}
    return frozenset(atoms)


def with_supply(cell: Cell, state: State, units: Iterable[Unit]) -> State:
    """The state plus fresh parts for `units` at their supply locations (an order at run time
    comes with its material; one part at each supply location of its kind, so that the
    planner can still take the cheapest), numbered after the parts already there."""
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
            for place in cell.parts[kind].supply:
                top[kind] = top.get(kind, 0) + 1
                name = f"{kind}_{top[kind]}"
                atoms |= {("at", name, place), ("kind", name, kind)}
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


def locations(state: State) -> dict[str, str]:
    """part -> location, for the parts that lie somewhere (not held, not mounted)."""
    return {a[1]: a[2] for a in state if a[0] == "at"}


def achieved(state: AbstractSet[Atom], unit: Unit, part: str) -> bool:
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
    kinds, where = parts_in(state), locations(state)
    # Units alike rank the parts alike: sort once per (kind, place), then take the first unused.
    ranked: dict[Unit, tuple[list[str], int]] = {}
    for i, unit in enumerate(units):
        if i in binding:
            continue
        if unit not in ranked:
            chain = kind_chain(cell, unit.kind)
            home = cell.parts[chain[0]].supply

            def progress(p: str, unit: Unit = unit, chain: list[str] = chain,
                         home: tuple[str, ...] = home) -> tuple:
                return (-int(kinds[p] == unit.kind and where.get(p) == unit.at),
                        -chain.index(kinds[p]), -int(where.get(p) not in home), part_index(p)[1])

            ranked[unit] = (sorted((p for p, k in kinds.items() if k in chain), key=progress), 0)
        order, next_ = ranked[unit]
        while next_ < len(order) and order[next_] in used:
            next_ += 1
        ranked[unit] = (order, next_)
        if next_ < len(order):
            binding[i] = order[next_]
            used.add(order[next_])
    return binding


def stages_left(cell: Cell, kind: str) -> list[str]:
    """The kinds still to be mounted on a part of `kind`, product by product."""
    out = []
    for product in cell.products.values():
        after = [s[2] for s in product.stages()]
        if kind == product.host:
            out += product.add
        elif kind in after:
            out += product.add[after.index(kind) + 1:]
    return out


class Frontier:
    """A state advanced step by step and indexed by part, so that building the next unit's
    task costs what that task holds, not what the whole state holds.

    A part is *in play* once it has left its supply location (or has become a product stage);
    untouched supply parts of one kind at one place are interchangeable and are handed out
    lowest index first. Parts of finished units are retired: later tasks leave them alone.
    """

    def __init__(self, cell: Cell, state: State) -> None:
        self.cell = cell
        self.atoms = set(state)
        self._by_part: dict[str | None, set[Atom]] = {}
        for atom in state:
            self._by_part.setdefault(_part_of(atom), set()).add(atom)
        self.kinds, self.where = parts_in(state), locations(state)
        self.retired: set[str] = set()
        self.active: set[str] = set()  # in play, not retired
        self._untouched: set[str] = set()
        # per (raw kind, supply location): the parts lying there at the start, by index, and
        # where the lowest untouched one may be
        self._supply: dict[tuple[str, str], list[str]] = {}
        self._home: dict[str, tuple[str, str]] = {}
        for p in sorted(self.kinds, key=lambda p: part_index(p)[1]):
            kind, place = self.kinds[p], self.where.get(p)
            if kind in cell.parts and place in cell.parts[kind].supply:
                self._supply.setdefault((kind, place), []).append(p)
                self._home[p] = (kind, place)
        self._rank = {p: i for parts in self._supply.values() for i, p in enumerate(parts)}
        self._first = dict.fromkeys(self._supply, 0)
        for p in self.kinds:
            self._classify(p)

    def _classify(self, part: str) -> None:
        kind = self.kinds.get(part)
        home = self._home.get(part)
        untouched = home is not None and home == (kind, self.where.get(part))
        if untouched and part not in self._untouched:
            self._untouched.add(part)
            self._first[home] = min(self._first[home], self._rank[part])
        elif not untouched:
            self._untouched.discard(part)
        if kind is not None and not untouched and part not in self.retired:
            self.active.add(part)
        else:
            self.active.discard(part)

    def apply(self, action: str, args: tuple[str, ...]) -> None:
        g = ground(action, args)
        for atom in g.delete:
            self.atoms.discard(atom)
            self._by_part.get(_part_of(atom), set()).discard(atom)
            if atom[0] == "kind":
                self.kinds.pop(atom[1], None)
            elif atom[0] == "at":
                self.where.pop(atom[1], None)
        for atom in g.add:
            self.atoms.add(atom)
            self._by_part.setdefault(_part_of(atom), set()).add(atom)
            if atom[0] == "kind":
                self.kinds[atom[1]] = atom[2]
            elif atom[0] == "at":
                self.where[atom[1]] = atom[2]
        for (_, typ), arg in zip(BY_NAME[action].params, args):
            if typ == "part":
                self._classify(arg)

    def achieved(self, unit: Unit, part: str) -> bool:
        return achieved(self.atoms, unit, part)

    def retire(self, part: str) -> None:
        self.retired.add(part)
        self.active.discard(part)

    def lowest_free(self, kind: str, chosen: AbstractSet[str]) -> list[str]:
        """The lowest untouched part of raw `kind` not in `chosen` at each of its supply
        locations that still has one."""
        out = []
        for place in self.cell.parts[kind].supply:
            key = (kind, place)
            parts, i = self._supply.get(key, []), self._first.get(key, 0)
            while i < len(parts) and parts[i] not in self._untouched:
                i += 1
            if key in self._first:
                self._first[key] = i
            free = next((p for p in parts[i:] if p in self._untouched and p not in chosen), None)
            if free is not None:
                out.append(free)
        return out

    def untouched(self, part: str) -> bool:
        """Whether `part` still lies where it was supplied."""
        return part in self._untouched

    def task_parts(self, hosts: Iterable[str]) -> set[str]:
        """The parts a task for `hosts` needs: every active part, the hosts, and one untouched
        supply part of each kind still to be mounted on a host, at each of its supply
        locations (so that the search picks the cheaper source)."""
        hosts = list(hosts)
        chosen = self.active | set(hosts)
        for host in hosts:
            for added in stages_left(self.cell, self.kinds[host]):
                chosen.update(self.lowest_free(added, chosen))
        return chosen - self.retired

    def substate(self, parts: Iterable[str]) -> State:
        """The atoms of `parts` and those that name no part (agents and their knowledge)."""
        out = set(self._by_part.get(None, ()))
        for p in parts:
            out |= self._by_part.get(p, set())
        return frozenset(out)

    @property
    def state(self) -> State:
        return frozenset(self.atoms)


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
    info = {NO_INFO} | {i for a in cell.agents.values() for i in (*a.requires.values(), *a.knows)}
    info |= {a[2] for a in state if a[0] == "knows"}
    static, costs = _statics(cell, model)
    goal_atoms = frozenset(atom for unit, part in goal
                           for atom in (("at", part, unit.at), ("kind", part, unit.kind)))
    objects = {
        "agent": tuple(cell.agents),
        "part": tuple(sorted(keep, key=part_index)),
        "parttype": (*cell.kinds(), NOTHING),
        "location": tuple(cell.locations),
        "path": tuple(cell.paths),
        "info": tuple(sorted(info)),
    }
    return Task(objects, static, init, goal_atoms, costs)


def _statics(cell: Cell, model: CostModel) -> tuple[frozenset[Atom], dict[Atom, float]]:
    """The facts and costs that depend on the cost model alone, not on the state: computed
    once per model (a model does not change), since every unit's task needs them."""
    if "statics" not in model.memo:
        model.memo["statics"] = _compute_statics(cell, model)
    return model.memo["statics"]


def _compute_statics(cell: Cell, model: CostModel) -> tuple[frozenset[Atom], dict[Atom, float]]:
    kinds = cell.kinds()
    static: set[Atom] = set()
    costs: dict[Atom, float] = {}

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
    return frozenset(static), costs
