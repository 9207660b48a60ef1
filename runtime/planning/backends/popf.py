"""POPF (or OPTIC), used when a `popf` binary is on PATH, as in ROS installs.

It reads the temporal form of the same PDDL. Its plans are parsed and validated like any other;
POPF cannot prove optimality, so its results are never marked optimal here.

Two dialects of output are read: POPF 1 (the PlanSys2 build) prints one plan after
`;;;; Solution Found`; POPF2 and OPTIC with `-n` print `; Plan found with metric ...` before each
of a series of improving plans. Plan lines are `<start>: (<action> <args>)  [<duration>]`.
"""

from __future__ import annotations

import functools
import os
import shutil
import subprocess
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import ClassVar

from runtime.errors import PlanningError
from runtime.planning.backends.base import Backend, BackendResult, BackendStatus, parse_plan, run_until
from runtime.planning.pddl import domain, names_for, problem
from runtime.planning.plan import Step, validate
from runtime.planning.task import Task

_PLAN_MARKS = (";;;; Solution Found", "; Plan found")


def binary() -> str | None:
    return shutil.which(os.environ.get("SHOPFLOOR_POPF", "popf"))


@functools.cache
def _anytime(exe: str) -> bool:
    """Whether `exe` takes `-n` (POPF2, OPTIC). POPF 1 rejects it and exits without planning."""
    try:
        run = subprocess.run([exe, "-n"], stdin=subprocess.DEVNULL, capture_output=True, text=True,
                             timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return "Unrecognised command-line switch" not in run.stdout + run.stderr


class Popf(Backend):
    name: ClassVar[str] = "popf"

    def __init__(self, durations: dict[str, float]) -> None:
        self.durations = durations

    @classmethod
    def available(cls) -> str | None:
        return None if binary() else "no popf binary on PATH (set SHOPFLOOR_POPF to its path)"

    def _solve(self, task: Task, time_limit: float, *, optimal: bool) -> BackendResult:
        exe = binary()
        assert exe is not None  # solve() checked available()
        start = time.monotonic()
        # -n: keep searching for better plans (anytime), where the binary has it.
        cmd = [exe, *(["-n"] if _anytime(exe) else []), "domain.pddl", "problem.pddl"]
        stdbuf = shutil.which("stdbuf")
        if stdbuf:  # line-buffered, so plans printed before a kill at the time limit survive it
            cmd = [stdbuf, "-oL", *cmd]
        with tempfile.TemporaryDirectory(prefix="shopfloor-popf-") as tmp:
            work = Path(tmp)
            (work / "domain.pddl").write_text(domain(temporal=True, durations=self.durations))
            names = names_for(task)
            (work / "problem.pddl").write_text(problem(task, "task", temporal=True, names=names))
            run = run_until(cmd, start + time_limit, work)
            out, errs, timed_out = run.stdout, run.stderr, run.killed
        seconds = time.monotonic() - start
        plans = [names.back(steps) for steps in map(_steps, _plan_texts(out)) if steps]
        if plans:
            return BackendResult(BackendStatus.SOLVED, _best(task, plans), seconds=seconds,
                                 detail="anytime search stopped at the time limit" if timed_out else "")
        if timed_out:
            return BackendResult(BackendStatus.TIMEOUT,
                                 detail=f"no plan within {time_limit:g} s", seconds=seconds)
        if "unsolvable" in out.lower():
            return BackendResult(BackendStatus.UNSOLVABLE,
                                 detail="POPF found the goal unreachable", seconds=seconds)
        tail = (out + errs).strip().splitlines()[-3:]
        return BackendResult(BackendStatus.ERROR, detail=f"popf failed: {' | '.join(tail)}", seconds=seconds)


def _best(task: Task, plans: list[list[Step]]) -> list[Step]:
    """The last plan that validates: each printed plan improves on the one before, but a kill at
    the time limit can cut the last one short. With none valid, the last, so its error is shown."""

    for steps in reversed(plans):
        try:
            validate(task, steps)
        except PlanningError:
            continue
        return steps
    return plans[-1]


def _plan_texts(out: str) -> list[str]:
    """The text after each plan header; the last one may be cut short by a kill."""
    for mark in _PLAN_MARKS:
        if mark in out:
            return out.split(mark)[1:]
    return []


def _steps(text: str) -> list[Step]:
    """The plan's steps in order of start time. POPF separates dependent starts by an epsilon,
    so steps that start together are independent and keep the order printed."""
    timed = sorted(_timed(text), key=lambda ts: ts[0])
    return [s for _, s in timed]


def _timed(text: str) -> Iterator[tuple[float, Step]]:
    for line in text.splitlines():
        head = line.split(":", 1)
        if len(head) == 2 and head[0].strip().replace(".", "", 1).isdigit():
            for step in parse_plan(head[1]):
                yield float(head[0]), step
