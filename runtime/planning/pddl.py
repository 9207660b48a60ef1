"""PDDL text for a task: a classical form (action costs) and a temporal form (durative actions).

Backends differ in the dialect they accept: Fast Downward takes `:action-costs` with integer
costs and rejects numeric fluents; POPF takes durative actions and numeric fluents but rejects
`:action-costs` and typed functions. Both forms come from the same schemas in `actions`.

Objects are written under identifiers from `Names`, never the cell's own names: a cell may
name things with spaces, in mixed case (planners lower-case their plans), like a PDDL keyword,
or like an object of another type (an agent named like a product, a location named
`nothing`). Backends map the plans they read back with `Names.back`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass

from runtime.cell.actions import (
    BY_NAME,
    FUNCTIONS,
    NO_INFO,
    NOTHING,
    PREDICATES,
    SCHEMAS,
    TYPES,
    Atom,
    Schema,
)
from runtime.planning.plan import Step
from runtime.planning.task import Task

DOMAIN_NAME = "shopfloor"
CONSTANTS = {NOTHING: "parttype", NO_INFO: "info"}  # named in the schemas themselves
# Words an object must not be called: PDDL's own and the domain's names.
_RESERVED = frozenset({
    "and", "or", "not", "imply", "either", "object", "define", "domain", "problem", "forall",
    "exists", "when", "number", "at", "over", "start", "end", "all", "increase", "decrease",
    "assign", "minimize", "maximize", "total-cost", "total-time", "idle", DOMAIN_NAME,
    *TYPES, *PREDICATES, *FUNCTIONS, *BY_NAME,
})
_ARG_TYPES = {**{p: types for p, (types, _) in PREDICATES.items()}, **FUNCTIONS,
              "idle": ("agent",)}


@dataclass(frozen=True)
class Names:
    """PDDL identifiers for a task's objects, keyed by (type, name): lower-case, unique across
    types, never a constant or a keyword, and the cell's name itself wherever that is safe."""

    ids: dict[tuple[str, str], str]
    names: dict[str, str]  # identifier -> the task's name

    def atom(self, atom: Atom) -> str:
        args = (self.ids[(t, a)] for t, a in zip(_ARG_TYPES[atom[0]], atom[1:]))
        return _atom((atom[0], *args))

    def back(self, steps: Iterable[Step]) -> list[Step]:
        """A plan read from a planner, in the task's names (unknown identifiers stay as they
        are, for the validator to report)."""
        return [Step(s.action, tuple(self.names.get(a, a) for a in s.args)) for s in steps]


def identifier(name: str, prefix: str = "x") -> str:
    """`name` as a PDDL identifier: lower case, letters, digits and `_`, starting with a letter."""
    ident = re.sub(r"[^a-z0-9_]", "_", name.lower())
    return ident if ident[:1].isalpha() else f"{prefix}_{ident}"


def names_for(task: Task) -> Names:
    """Identifiers for every object of `task`, deterministic in the task's object order."""
    ids = {(t, c): c for c, t in CONSTANTS.items()}
    used = set(_RESERVED) | set(CONSTANTS)
    for t, objs in task.objects.items():
        for name in objs:
            if (t, name) in ids:
                continue
            base = ident = identifier(name, t[0])
            n = 1
            while ident in used:
                n += 1
                ident = f"{base}_{n}"
            ids[(t, name)] = ident
            used.add(ident)
    return Names(ids, {v: k[1] for k, v in ids.items()})


# Fast Downward adds costs in C++ ints: a plan's scaled cost must stay well below 2**31.
_INT_BUDGET = 2**30
MAX_DECIMALS = 6  # the finest scale tried: 10**6 units per cost unit
_NOISE = 1e-6  # in scaled units: float noise, never a real cost difference


@dataclass(frozen=True)
class Scale:
    """How costs become the integers Fast Downward needs: `factor` units per cost unit.

    `exact` when every cost is a whole number of units (costs with at most log10(factor)
    decimals): integer optima are then exact optima. Otherwise costs are rounded *down*, so an
    integer cost never exceeds the real one and every integer lower bound divided by `factor`
    is a sound lower bound on the real optimum; it is the exact cost of a plan, never the
    planner's integer one, that is compared with it.
    """

    factor: int
    exact: bool

    def units(self, cost: float) -> int:
        return math.floor(cost * self.factor + _NOISE)

    def lower_bound(self, units: int) -> float:
        """A bound on real costs from a bound on integer ones."""
        return units / self.factor


def cost_scale(costs: Iterable[float], horizon: int) -> Scale:
    """The coarsest scale of 10**d that represents every cost exactly, else the finest one a
    plan of `horizon` steps at the highest cost keeps inside Fast Downward's int range."""
    values = list(costs)
    top = max(values, default=1.0)
    finest = 0
    while finest < MAX_DECIMALS and 10 ** (finest + 1) * top * max(horizon, 1) <= _INT_BUDGET:
        finest += 1
    for d in range(finest + 1):
        factor = 10**d
        if all(abs(v * factor - round(v * factor)) <= _NOISE for v in values):
            return Scale(factor, True)
    return Scale(10**finest, False)


def _atom(atom: Atom) -> str:
    return f"({' '.join(atom)})"


def _typed_vars(types: tuple[str, ...]) -> str:
    return " ".join(f"?x{i} - {t}" for i, t in enumerate(types))


def _params(schema: Schema) -> str:
    return " ".join(f"{v} - {t}" for v, t in schema.params)


def _and(atoms: list[str]) -> str:
    return "(and " + " ".join(atoms) + ")" if len(atoms) != 1 else atoms[0]


def domain(temporal: bool = False, durations: dict[str, float] | None = None) -> str:
    """The domain file. `durations` (action name -> seconds) is required for the temporal form."""
    reqs = ":strips :typing " + (":durative-actions :fluents" if temporal else ":action-costs")
    preds = list(PREDICATES.items())
    if temporal:  # one action at a time per agent
        preds.append(("idle", (("agent",), False)))
    fun_suffix = "" if temporal else " - number"
    lines = [
        f"(define (domain {DOMAIN_NAME})",
        f"  (:requirements {reqs})",
        f"  (:types {' '.join(TYPES)})",
        f"  (:constants {' '.join(f'{c} - {t}' for c, t in CONSTANTS.items())})",
        "  (:predicates",
        *[f"    ({name} {_typed_vars(types)})" for name, (types, _) in preds],
        "  )",
        "  (:functions",
        *[f"    ({name} {_typed_vars(types)}){fun_suffix}" for name, types in FUNCTIONS.items()],
        f"    (total-cost){fun_suffix}",
        "  )",
    ]
    for s in SCHEMAS:
        cost = f"(increase (total-cost) {_atom(s.cost)})"
        if not temporal:
            effects = [_atom(a) for a in s.add] + [f"(not {_atom(a)})" for a in s.delete] + [cost]
            lines += [
                f"  (:action {s.name}",
                f"    :parameters ({_params(s)})",
                f"    :precondition {_and([_atom(a) for a in s.pre])}",
                f"    :effect {_and(effects)})",
            ]
            continue
        assert durations is not None, "the temporal form needs durations"
        idle = [("idle", a) for a in s.agents]
        cond = [f"(at start {_atom(a)})" for a in (*s.pre, *idle)]
        effects = ([f"(at start (not {_atom(a)}))" for a in (*s.delete, *idle)]
                   + [f"(at end {_atom(a)})" for a in (*s.add, *idle)] + [f"(at end {cost})"])
        lines += [
            f"  (:durative-action {s.name}",
            f"    :parameters ({_params(s)})",
            f"    :duration (= ?duration {durations[s.name]:g})",
            f"    :condition {_and(cond)}",
            f"    :effect {_and(effects)})",
        ]
    lines.append(")")
    return "\n".join(lines) + "\n"


def task_scale(task: Task) -> Scale:
    """The integer scale for a task's costs; the horizon is a generous bound on plan length
    (each part picked, carried and placed a few times, each agent moving between)."""
    horizon = 16 * (len(task.objects["part"]) + len(task.objects["agent"]) + len(task.goal))
    return cost_scale(task.costs.values(), horizon)


def problem(task: Task, name: str, temporal: bool = False, scale: Scale | None = None,
            names: Names | None = None) -> str:
    """The problem file, objects under `names` (default: `names_for(task)`). `scale` turns
    costs into integers (Fast Downward needs them); the temporal form keeps them as decimals."""
    names = names or names_for(task)

    def value(v: float) -> str:
        return str(scale.units(v)) if scale else f"{v:.9f}"

    init = sorted(task.init | task.static)
    if temporal:
        init += [("idle", a) for a in task.objects["agent"]]
    lines = []
    if scale:
        exact = "exactly" if scale.exact else "rounded down"
        lines.append(f"; action costs in units of 1/{scale.factor}, {exact}")
    lines += [f"; {ident} = {key[1]!r}" for key, ident in names.ids.items() if ident != key[1]]
    lines += [f"(define (problem {identifier(name, 'p')})", f"  (:domain {DOMAIN_NAME})",
              "  (:objects"]
    for t, objs in task.objects.items():
        idents = [names.ids[(t, n)] for n in objs if CONSTANTS.get(n) != t]
        if idents:
            lines.append(f"    {' '.join(idents)} - {t}")
    lines += ["  )", "  (:init"]
    lines += [f"    {names.atom(a)}" for a in init]
    lines += [f"    (= {names.atom(k)} {value(v)})" for k, v in sorted(task.costs.items())]
    lines += ["    (= (total-cost) 0)", "  )"]
    lines += [f"  (:goal {_and([names.atom(a) for a in sorted(task.goal)])})",
              "  (:metric minimize (total-cost))", ")"]
    return "\n".join(lines) + "\n"
