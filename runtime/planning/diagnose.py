"""Why is there no plan? Name the cause a cell integrator can act on."""

from __future__ import annotations

import math

from runtime.cell.model import Cell
from runtime.planning.costs import CostModel
from runtime.planning.task import State, Unit, kind_chain, parts_in


def explain_unreachable(cell: Cell, model: CostModel, state: State, units: list[Unit]) -> str:
    """The first blocking reason found, from the most specific to the most general."""
    present = set(parts_in(state).values())
    for unit in units:
        chain = kind_chain(cell, unit.kind)
        raw = [chain[0]] + [s[1] for p in cell.products.values() if unit.kind in
                            [x[2] for x in p.stages()] for s in p.stages()]
        for kind in dict.fromkeys(raw):
            if kind not in cell.parts:
                continue
            weight = cell.parts[kind].weight
            able = [a for a in cell.agents.values() if a.name not in model.unavailable]
            if not able:
                return "no agent is available"
            if all(weight > a.limit for a in able):
                limits = ", ".join(f"{a.limit:g} kg ({a.name})" for a in able)
                return f"no agent can lift part {kind}: it weighs {weight:g} kg, limits {limits}"
            at = cell.parts[kind].at
            if kind in present and not any(
                    not math.isinf(model.cost(a.name, "pick", kind, at).informed_total)
                    for a in able):
                why = "; ".join(f"{a.name}: {_blocking(model, a.name, 'pick', kind, at)}"
                                for a in able)
                return f"no agent can pick {kind} at {at} ({why})"
        if not any(k in present for k in chain):
            return f"no {chain[0]} is left to make {unit.kind}"
    return "the goal is unreachable from this state with the agents and paths of the cell"


def _blocking(model: CostModel, agent: str, action: str, kind: str, place: str) -> str:
    cost = model.cost(agent, action, kind, place)
    names = {"F_S": "too heavy", "F_R": "out of range", "R_R": "unreachable (D = 0)",
             "F_I": "lacks information"}
    bad = [names.get(t, t) for t, v in cost.terms.items() if math.isinf(v) and t != "F_I"]
    return ", ".join(bad) or "feasible"
