"""The schedule: a sequential plan lifted to a partial order, so different agents work at once.

Two steps stay ordered when they share an agent or interfere: one changes an atom the other
reads, or both change the same atom. Every linearization of that order reaches the same states,
so the dispatcher may start a step as soon as its predecessors have finished.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from runtime.cell.actions import ground
from runtime.cell.model import Cell
from runtime.planning.plan import PlanStep


@dataclass(frozen=True)
class Slot:
    step: PlanStep
    start: float
    end: float
    after: frozenset[int]  # indices of the steps this one waits for (transitively reduced)


@dataclass(frozen=True)
class Schedule:
    slots: tuple[Slot, ...]

    @property
    def makespan(self) -> float:
        return max((s.end for s in self.slots), default=0.0)

    def agents(self) -> list[str]:
        return list(dict.fromkeys(a for s in self.slots for a in s.step.agents))


def precedence(steps: list[PlanStep]) -> dict[int, set[int]]:
    """index -> indices of the earlier steps it must follow (transitively reduced)."""
    grounds = {s.index: ground(s.action, s.args) for s in steps}
    before: dict[int, set[int]] = {}
    for j, sj in enumerate(steps):
        gj = grounds[sj.index]
        writes_j = gj.add | gj.delete
        direct = set()
        for si in steps[:j]:
            gi = grounds[si.index]
            writes_i = gi.add | gi.delete
            if (set(si.agents) & set(sj.agents) or writes_i & gj.pre or gi.pre & gj.delete
                    or writes_i & writes_j):
                direct.add(si.index)
        before[sj.index] = direct
    closure: dict[int, set[int]] = {}
    for s in steps:
        closure[s.index] = set(before[s.index])
        for i in before[s.index]:
            closure[s.index] |= closure[i]
    return {j: {i for i in preds if not any(i in closure[k] for k in preds if k != i)}
            for j, preds in before.items()}


def schedule(cell: Cell, steps: Iterable[PlanStep]) -> Schedule:
    """Earliest start times with the cell's durations per action."""
    steps = list(steps)
    order = precedence(steps)
    end: dict[int, float] = {}
    slots = []
    for s in steps:
        start = max((end[i] for i in order[s.index]), default=0.0)
        end[s.index] = start + cell.duration(s.action)
        slots.append(Slot(s, start, end[s.index], frozenset(order[s.index])))
    return Schedule(tuple(slots))
