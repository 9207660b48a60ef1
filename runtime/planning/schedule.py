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


_MISSING, _APPENDED = object(), object()  # undo log marks: no value before; a list grew


class _Order:
    """The ordering index of a plan being scanned step by step: the last writer of each atom,
    its readers since it was last deleted, and the last step of each agent.

    Step j follows an earlier step i when they share an agent, j reads or deletes what i
    wrote, j deletes what i read, or both write one atom. The pairs found through this index
    have the transitive closure of all such pairs (earlier writers and readers are ordered
    before the ones kept), so a plan of thousands of steps is ordered in linear time.

    With `undo` set, every change is logged there so that a trial can be taken back.
    """

    def __init__(self) -> None:
        self.last_writer: dict[tuple, int] = {}
        self.readers: dict[tuple, list[int]] = {}
        self.last_of: dict[str, int] = {}
        self.undo: list[tuple] | None = None

    def _set(self, table: dict, key: object, value: object) -> None:
        if self.undo is not None:
            self.undo.append((table, key, table.get(key, _MISSING)))
        table[key] = value

    def add(self, step: PlanStep) -> set[int]:
        """The earlier steps `step` follows directly (some of them transitively)."""
        g = ground(step.action, step.args)
        direct = {self.last_of[a] for a in step.agents if a in self.last_of}
        direct |= {self.last_writer[a] for a in g.pre | g.add | g.delete if a in self.last_writer}
        for atom in g.delete:
            if atom in self.readers:
                direct.update(self.readers[atom])
                self._set(self.readers, atom, [])
        for atom in g.pre:
            if atom in self.readers:
                self.readers[atom].append(step.index)
                if self.undo is not None:
                    self.undo.append((self.readers[atom], None, _APPENDED))
            else:
                self._set(self.readers, atom, [step.index])
        for atom in g.add | g.delete:
            self._set(self.last_writer, atom, step.index)
        for a in step.agents:
            self._set(self.last_of, a, step.index)
        direct.discard(step.index)
        return direct

    def rollback(self) -> None:
        for table, key, old in reversed(self.undo or []):
            if old is _APPENDED:
                table.pop()
            elif old is _MISSING:
                del table[key]
            else:
                table[key] = old
        self.undo = None


def precedence(steps: list[PlanStep]) -> dict[int, set[int]]:
    """index -> indices of the earlier steps it must follow (transitively reduced; the
    closure is a bitset per step)."""
    order = _Order()
    before = {s.index: order.add(s) for s in steps}
    bit = {s.index: 1 << k for k, s in enumerate(steps)}
    closure: dict[int, int] = {}  # the steps each one follows, directly or not
    for s in steps:
        mask = 0
        for i in before[s.index]:
            mask |= closure[i] | bit[i]
        closure[s.index] = mask
    return {j: {i for i in preds if not any(closure[k] & bit[i] for k in preds if k != i)}
            for j, preds in before.items()}


class Timeline:
    """Earliest start times of a plan growing at its end, so that a planner can ask when a
    candidate continuation would finish without scheduling the whole plan again."""

    def __init__(self, cell: Cell) -> None:
        self.cell = cell
        self._order = _Order()
        self._end: dict[int, float] = {}
        self._free: dict[str, float] = {}  # agent -> when its last step ends
        self.makespan = 0.0

    def add(self, steps: list[PlanStep]) -> float:
        """Append `steps`; the plan's makespan with them."""
        for s in steps:
            start = max((self._end[i] for i in self._order.add(s)), default=0.0)
            self._end[s.index] = start + self.cell.duration(s.action)
            self.makespan = max(self.makespan, self._end[s.index])
            for a in s.agents:
                self._free[a] = self._end[s.index]
        return self.makespan

    def finish(self, steps: list[PlanStep]) -> float:
        """The makespan the plan would have with `steps` appended; nothing is kept."""
        return self.trial(steps)[0]

    def trial(self, steps: list[PlanStep]) -> tuple[float, float]:
        """The makespan the plan would have with `steps` appended, and the sum over agents of
        when each would be done with its work (how soon the next work could start); nothing
        is kept."""
        makespan, free, self._order.undo = self.makespan, dict(self._free), []
        try:
            return self.add(steps), sum(self._free.values())
        finally:
            self._order.rollback()
            for s in steps:
                self._end.pop(s.index, None)
            self.makespan, self._free = makespan, free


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
