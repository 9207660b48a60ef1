"""The knowledge base: what the runtime believes about the world while a plan runs.

It holds the state (where parts and agents are, what each robot knows: I_k), the goal units,
the agents that are lost, and the actions that failed for an agent. Effects of finished actions
and knowledge messages change it; the cost model and the planner read it, so every change here
is reflected in the next plan.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from runtime.cell.actions import PREDICATES, Atom, ground
from runtime.cell.model import Cell
from runtime.planning.costs import CostModel
from runtime.planning.plan import PlanStep
from runtime.planning.task import (
    State,
    Unit,
    achieved,
    bind_units,
    build_task,
    goal_units,
    initial_state,
    knowledge_of,
)


@dataclass
class KnowledgeBase:
    """The runtime's beliefs about one cell: state, goal, lost agents, values learned, and
    the (agent, action, place) entries that failed and are avoided when replanning."""

    cell: Cell
    state: State
    goal: list[Unit]
    computed: bool = False
    lost: set[str] = field(default_factory=set)
    values: dict[tuple[str, str], Any] = field(default_factory=dict)  # (agent, item) -> value
    banned: set[tuple[str, str, str]] = field(default_factory=set)  # failed (agent, action, place)

    @classmethod
    def at_start(cls, cell: Cell, cycles: int, computed: bool = False) -> KnowledgeBase:
        """The beliefs a run of `cycles` production cycles starts from, before any record."""
        return cls(cell, initial_state(cell, cycles), goal_units(cell, cycles), computed=computed)

    def apply(self, step: PlanStep) -> None:
        """The effects of a step that succeeded."""
        self.state = ground(step.action, step.args).apply(self.state)

    def unmet(self, step: PlanStep, state: State | None = None) -> list[Atom]:
        """The step's physical preconditions that do not hold in `state` (default: now).
        What an agent knows is left out: a knowledge message may change it at any time."""
        state = self.state if state is None else state
        return sorted(a for a in ground(step.action, step.args).pre
                      if a[0] != "knows" and not PREDICATES[a[0]][1] and a not in state)

    def items(self) -> frozenset[str]:
        """The information items the cell declares: what agents know or require."""
        agents = self.cell.agents.values()
        return frozenset(k for a in agents for k in a.knows) | frozenset(
            i for a in agents for i in a.requires.values())

    def learn(self, agent: str, item: str, known: bool, value: Any = None) -> bool:
        """An information-level update; True when I_k actually changed."""
        atom = ("knows", agent, item)
        if value is not None:
            self.values[(agent, item)] = value
        if known == (atom in self.state):
            return False
        self.state = self.state | {atom} if known else self.state - {atom}
        return True

    def add_goal(self, units: Iterable[Unit]) -> None:
        self.goal.extend(units)

    def goal_reached(self) -> bool:
        binding = bind_units(self.cell, self.state, self.goal)
        return len(binding) == len(self.goal) and all(
            achieved(self.state, u, binding[i]) for i, u in enumerate(self.goal))

    def costs(self, unavailable: Iterable[str] = ()) -> CostModel:
        return CostModel(self.cell, knowledge=knowledge_of(self.state), computed=self.computed,
                         unavailable=frozenset(self.lost) | frozenset(unavailable),
                         banned=frozenset(self.banned))

    def cost_of(self, step: PlanStep) -> float | None:
        """What `step` costs with what the agents know now, as a plan prices it (bans and
        lost agents aside: it is done already); None where no plan could offer it."""
        model = CostModel(self.cell, knowledge=knowledge_of(self.state), computed=self.computed)
        return build_task(self.cell, model, self.state, []).costs.get(
            ground(step.action, step.args).cost_key)

    def atoms(self) -> list[list[str]]:
        """The state as JSON data, sorted."""
        return [list(a) for a in sorted(self.state)]
