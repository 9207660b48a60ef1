"""The backend interface and the plan-file format every PDDL planner shares."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import ClassVar, Protocol

from runtime.task import Task


@dataclass(frozen=True)
class Step:
    """One ground action of a plan: schema name and arguments, as in the PDDL."""

    action: str
    args: tuple[str, ...]


@dataclass
class BackendResult:
    """What a backend found. `status` is one of: solved, unsolvable, timeout, error."""

    status: str
    steps: list[Step] = field(default_factory=list)
    optimal: bool = False  # the backend proved this plan optimal for the task it was given
    detail: str = ""
    seconds: float = 0.0
    lower_bound: float | None = None  # a proven bound on the optimal cost, if the search had one


class Backend(Protocol):
    """A planner. `features` says what it supports: optimal, anytime, temporal."""

    name: ClassVar[str]
    features: ClassVar[frozenset[str]]

    @classmethod
    def available(cls) -> str | None:
        """None when usable here, else the reason it is not."""

    def solve(self, task: Task, time_limit: float, *, optimal: bool = True) -> BackendResult:
        """Plan for `task` within `time_limit` seconds."""


_STEP = re.compile(r"^\s*(?:[\d.]+\s*:\s*)?\(([^)]*)\)")


def parse_plan(text: str) -> list[Step]:
    """Steps of a plan file: `(name a b)` lines, optionally `t: (name a b) [d]` (temporal);
    `;` comments are skipped. Names come back lower-case, as planners print them."""
    steps = []
    for line in text.splitlines():
        if line.lstrip().startswith(";"):
            continue
        m = _STEP.match(line)
        if m:
            words = m.group(1).lower().split()
            steps.append(Step(words[0], tuple(words[1:])))
    return steps
