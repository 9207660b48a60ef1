"""The action library, declared once as data.

The PDDL writer prints these schemas and the plan validator and the run-time knowledge base
execute them, so the planner and the runtime can never disagree about what an action does.

Atoms are tuples: `("at", "base_1", "storage_1")`. Static atoms (feasibility, recipes, paths)
never change; dynamic atoms form the state.
"""

from __future__ import annotations

from collections.abc import Set as AbstractSet
from dataclasses import dataclass

Atom = tuple[str, ...]

# Predicates and their parameter types; `static` ones are fixed by the cell.
PREDICATES: dict[str, tuple[tuple[str, ...], bool]] = {
    "agent-at": (("agent", "location"), False),
    "at": (("part", "location"), False),
    "kind": (("part", "parttype"), False),
    "holding": (("agent", "part"), False),
    "carries": (("agent", "parttype"), False),  # the kind in hand, `nothing` when free
    "knows": (("agent", "info"), False),  # the information level I_k
    "mounted": (("part", "part"), False),  # an added part, now part of its host
    "connects": (("path", "location", "location"), True),
    "can-pick": (("agent", "parttype", "location"), True),
    "can-place": (("agent", "parttype", "location"), True),
    "can-move": (("agent", "path", "parttype"), True),
    "can-guide": (("agent", "agent", "parttype", "location"), True),
    "needs-pick": (("agent", "location", "info"), True),  # I_r; `none` when nothing is needed
    "needs-place": (("agent", "location", "info"), True),
    # host kind + added kind -> resulting kind, at the assembly location
    "stage": (("parttype", "parttype", "parttype", "location"), True),
}

# Cost functions: (parameter types); their values come from the cost model.
FUNCTIONS: dict[str, tuple[str, ...]] = {
    "pick-cost": ("agent", "parttype", "location"),
    "place-cost": ("agent", "parttype", "location"),
    "move-cost": ("agent", "path", "parttype"),
    "guide-cost": ("agent", "agent", "parttype", "location"),
}

TYPES = ("agent", "part", "parttype", "location", "path", "info")
NOTHING = "nothing"  # the kind an empty hand carries
NO_INFO = "none"  # the information item every agent knows


@dataclass(frozen=True)
class Schema:
    """A lifted action: typed parameters, preconditions, effects and a cost function term."""

    name: str
    params: tuple[tuple[str, str], ...]  # (variable, type)
    pre: tuple[Atom, ...]
    add: tuple[Atom, ...]
    delete: tuple[Atom, ...]
    cost: Atom  # (function, *variables)
    agents: tuple[str, ...]  # variables that name the agents taking part
    kind: str  # the action type of the paper: pick, place, move or cooperate

    @property
    def variables(self) -> tuple[str, ...]:
        return tuple(v for v, _ in self.params)


def _s(name: str, params: str, pre: str, add: str, delete: str, cost: str, agents: str,
       kind: str) -> Schema:
    """Build a schema from compact text: atoms separated by ';', words by spaces."""

    def atoms(text: str) -> tuple[Atom, ...]:
        return tuple(tuple(a.split()) for a in text.split(";") if a.strip())

    typed = tuple(tuple(p.split(":")) for p in params.split())
    return Schema(name, typed, atoms(pre), atoms(add), atoms(delete), tuple(cost.split()),
                  tuple(agents.split()), kind)  # type: ignore[arg-type]


SCHEMAS: tuple[Schema, ...] = (
    _s("pick", "?a:agent ?p:part ?k:parttype ?l:location ?i:info",
       "agent-at ?a ?l; at ?p ?l; kind ?p ?k; carries ?a nothing; can-pick ?a ?k ?l;"
       " needs-pick ?a ?l ?i; knows ?a ?i",
       "holding ?a ?p; carries ?a ?k", "at ?p ?l; carries ?a nothing",
       "pick-cost ?a ?k ?l", "?a", "pick"),
    _s("place", "?a:agent ?p:part ?k:parttype ?l:location ?i:info",
       "agent-at ?a ?l; holding ?a ?p; kind ?p ?k; can-place ?a ?k ?l;"
       " needs-place ?a ?l ?i; knows ?a ?i",
       "at ?p ?l; carries ?a nothing", "holding ?a ?p; carries ?a ?k",
       "place-cost ?a ?k ?l", "?a", "place"),
    # Placing an added part onto its host at the assembly location mounts it.
    _s("assemble", "?a:agent ?p:part ?k:parttype ?h:part ?hk:parttype ?r:parttype ?l:location ?i:info",
       "agent-at ?a ?l; holding ?a ?p; kind ?p ?k; at ?h ?l; kind ?h ?hk; stage ?hk ?k ?r ?l;"
       " can-place ?a ?k ?l; needs-place ?a ?l ?i; knows ?a ?i",
       "kind ?h ?r; carries ?a nothing; mounted ?p ?h",
       "holding ?a ?p; carries ?a ?k; kind ?h ?hk; kind ?p ?k",
       "place-cost ?a ?k ?l", "?a", "place"),
    # A human guide supplies the information the lead lacks, and the lead learns it.
    _s("cooperate",
       "?g:agent ?a:agent ?p:part ?k:parttype ?h:part ?hk:parttype ?r:parttype ?l:location ?i:info",
       "agent-at ?g ?l; carries ?g nothing; agent-at ?a ?l; holding ?a ?p; kind ?p ?k;"
       " at ?h ?l; kind ?h ?hk; stage ?hk ?k ?r ?l; can-guide ?g ?a ?k ?l; needs-place ?a ?l ?i",
       "kind ?h ?r; carries ?a nothing; mounted ?p ?h; knows ?a ?i",
       "holding ?a ?p; carries ?a ?k; kind ?h ?hk; kind ?p ?k",
       "guide-cost ?g ?a ?k ?l", "?g ?a", "cooperate"),
    _s("move", "?a:agent ?k:parttype ?w:path ?from:location ?to:location",
       "agent-at ?a ?from; carries ?a ?k; connects ?w ?from ?to; can-move ?a ?w ?k",
       "agent-at ?a ?to", "agent-at ?a ?from",
       "move-cost ?a ?w ?k", "?a", "move"),
)
BY_NAME: dict[str, Schema] = {s.name: s for s in SCHEMAS}
# Every name an agent can be commanded to execute, in schema order.
ACTION_NAMES: tuple[str, ...] = tuple(BY_NAME)
# The paper's action types that one agent does alone: the ones a cell gives risks and pins for.
SOLO_ACTION_TYPES: tuple[str, ...] = tuple(dict.fromkeys(s.kind for s in SCHEMAS
                                                          if len(s.agents) == 1))


@dataclass(frozen=True)
class Ground:
    """A ground action: one plan step's semantics."""

    name: str
    args: tuple[str, ...]
    pre: frozenset[Atom]
    add: frozenset[Atom]
    delete: frozenset[Atom]
    cost_key: Atom
    agents: tuple[str, ...]

    def applicable(self, state: AbstractSet[Atom], static: AbstractSet[Atom]) -> list[Atom]:
        """The preconditions that do not hold (empty when applicable)."""
        return sorted(a for a in self.pre if a not in state and a not in static)

    def apply(self, state: frozenset[Atom]) -> frozenset[Atom]:
        return (state - self.delete) | self.add


def bindings(name: str, args: tuple[str, ...] | list[str]) -> dict[str, str]:
    """Variable -> value for a step, e.g. {"?a": "robot1", "?l": "storage_1", ...}. The schemas
    name alike roles alike (?a acting agent, ?p part, ?k its kind, ?l location, ?w path), so
    callers read a step by role, not by argument position. Raises KeyError/ValueError."""
    schema = BY_NAME[name]
    if len(args) != len(schema.params):
        raise ValueError(f"{name} takes {len(schema.params)} arguments, got {len(args)}")
    return dict(zip(schema.variables, args))


def ground(name: str, args: tuple[str, ...] | list[str]) -> Ground:
    """Bind a schema's parameters. Raises KeyError/ValueError on a wrong name or arity."""
    schema = BY_NAME[name]
    args = tuple(args)
    binding = bindings(name, args)

    def bind(atoms: tuple[Atom, ...]) -> frozenset[Atom]:
        return frozenset(tuple(binding.get(t, t) for t in atom) for atom in atoms)

    cost_key = tuple(binding.get(t, t) for t in schema.cost)
    return Ground(name, args, bind(schema.pre), bind(schema.add), bind(schema.delete), cost_key,
                  tuple(binding[v] for v in schema.agents))
