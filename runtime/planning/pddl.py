"""PDDL text for a task: a classical form (action costs) and a temporal form (durative actions).

Backends differ in the dialect they accept: Fast Downward takes `:action-costs` with integer
costs and rejects numeric fluents; POPF takes durative actions and numeric fluents but rejects
`:action-costs` and typed functions. Both forms come from the same schemas in `actions`.
"""

from __future__ import annotations

from runtime.cell.actions import FUNCTIONS, NO_INFO, NOTHING, PREDICATES, SCHEMAS, TYPES, Atom, Schema
from runtime.planning.task import Task

DOMAIN_NAME = "shopfloor"
CONSTANTS = {NOTHING: "parttype", NO_INFO: "info"}  # named in the schemas themselves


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


def problem(task: Task, name: str, temporal: bool = False, cost_scale: int | None = None) -> str:
    """The problem file. `cost_scale` turns costs into integers (Fast Downward needs them)."""

    def value(v: float) -> str:
        return str(round(v * cost_scale)) if cost_scale else f"{v:.6f}"

    init = sorted(task.init | task.static)
    if temporal:
        init += [("idle", a) for a in task.objects["agent"]]
    lines = [f"(define (problem {name})", f"  (:domain {DOMAIN_NAME})", "  (:objects"]
    for t, names in task.objects.items():
        names = [n for n in names if n not in CONSTANTS]
        if names:
            lines.append(f"    {' '.join(names)} - {t}")
    lines += ["  )", "  (:init"]
    lines += [f"    {_atom(a)}" for a in init]
    lines += [f"    (= {_atom(k)} {value(v)})" for k, v in sorted(task.costs.items())]
    lines += ["    (= (total-cost) 0)", "  )"]
    lines += [f"  (:goal {_and([_atom(a) for a in sorted(task.goal)])})",
              "  (:metric minimize (total-cost))", ")"]
    return "\n".join(lines) + "\n"
