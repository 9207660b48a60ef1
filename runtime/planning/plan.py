"""A plan: validated ground steps with their agents and costs.

Every plan from any backend goes through `validate`, which executes it on the model with the
same action semantics the runtime uses, so nothing reaches the dispatcher unchecked.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

from runtime.cell.actions import BY_NAME, NOTHING, bindings, ground
from runtime.errors import PlanningError
from runtime.planning.task import State, Task


@dataclass(frozen=True)
class Step:
    """One ground action of a plan: schema name and arguments, as in the PDDL."""

    action: str
    args: tuple[str, ...]


@dataclass(frozen=True)
class PlanStep:
    index: int
    action: str  # schema name: pick, place, assemble, cooperate, move
    args: tuple[str, ...]
    agents: tuple[str, ...]
    cost: float

    @property
    def paper_action(self) -> str:
        """The paper's action type (assemble is a PLACE that mounts a part)."""
        return BY_NAME[self.action].kind


@dataclass
class Plan:
    steps: list[PlanStep]
    planner: str
    optimal: bool
    lower_bound: float | None
    seconds: float
    final_state: State
    detail: str = ""
    bindings: dict[int, str] = field(default_factory=dict)  # goal unit index -> part
    objective: str = "cost"  # what chose among equally valid plans (see solve.OBJECTIVES)
    source: str = ""  # the search that found these steps (see solve.py)
    first_seconds: float | None = None  # when the first valid plan of the call was found

    @property
    def total_cost(self) -> float:
        return sum(s.cost for s in self.steps)

    @property
    def gap(self) -> float | None:
        """How far the cost may be above the optimum: cost less the sound lower bound."""
        return None if self.lower_bound is None else max(0.0, self.total_cost - self.lower_bound)


def cost_place(step: Step | PlanStep) -> tuple[str, str, str]:
    """The (agent, action, place) cost entry a step used: what to ban if it fails. A guided
    or mounting step is the acting agent's PLACE there."""
    b = bindings(step.action, step.args)
    kind = BY_NAME[step.action].kind
    if kind == "move":
        return (b["?a"], "move", b["?w"])
    return (b["?a"], "pick" if kind == "pick" else "place", b["?l"])


def validate(task: Task, steps: Iterable[Step]) -> tuple[list[PlanStep], State]:
    """Execute `steps` on `task`; return the costed steps and the final state.

    Raises PlanningError naming the first step that is unknown, inapplicable or not offered,
    or the goal atoms left unsatisfied.
    """
    state, out = set(task.init), []  # changed in place: linear in the plan's length
    for i, step in enumerate(steps, 1):
        try:
            g = ground(step.action, step.args)
        except (KeyError, ValueError) as err:
            raise PlanningError(f"invalid plan: step {i} ({step.action})", str(err)) from None
        missing = g.applicable(state, task.static)
        if missing:
            shown = ", ".join("(" + " ".join(a) + ")" for a in missing[:3])
            raise PlanningError(f"invalid plan: step {i} ({step.action} {' '.join(step.args)})",
                                f"precondition not met: {shown}")
        if g.cost_key not in task.costs:
            raise PlanningError(f"invalid plan: step {i}", f"no cost for {g.cost_key}")
        out.append(PlanStep(i, step.action, step.args, g.agents, task.costs[g.cost_key]))
        state -= g.delete
        state |= g.add
    unmet = sorted(task.goal - state)
    if unmet:
        shown = ", ".join("(" + " ".join(a) + ")" for a in unmet[:3])
        raise PlanningError("invalid plan", f"goal not reached: {shown}")
    return out, frozenset(state)


def describe(step: PlanStep) -> str:
    """A one-line reading of a step for people (logs, the console, the plan listing)."""
    b = bindings(step.action, step.args)
    match step.action:
        case "pick":
            return f"{b['?a']} picks {b['?p']} ({b['?k']}) at {b['?l']}"
        case "place":
            return f"{b['?a']} places {b['?p']} ({b['?k']}) at {b['?l']}"
        case "assemble":
            return f"{b['?a']} mounts {b['?p']} on {b['?h']} at {b['?l']} -> {b['?r']}"
        case "cooperate":
            return (f"{b['?g']} guides {b['?a']} to mount {b['?p']} on {b['?h']} at {b['?l']}"
                    f" -> {b['?r']}")
        case "move":
            held = "" if b["?k"] == NOTHING else f" carrying {b['?k']}"
            return f"{b['?a']} moves {b['?from']} -> {b['?to']} along {b['?w']}{held}"
    return f"{step.action} {' '.join(step.args)}"
