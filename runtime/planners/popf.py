"""POPF (or OPTIC), used when a `popf` binary is on PATH, as in ROS installs.

It reads the temporal form of the same PDDL. Its plans are parsed and validated like any other;
POPF cannot prove optimality, so its results are never marked optimal here.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import ClassVar

from runtime.pddl import domain, problem
from runtime.planners.base import BackendResult, parse_plan
from runtime.task import Task


def binary() -> str | None:
    return shutil.which(os.environ.get("SHOPFLOOR_POPF", "popf"))


class Popf:
    name: ClassVar[str] = "popf"
    features: ClassVar[frozenset[str]] = frozenset({"temporal", "anytime"})

    def __init__(self, durations: dict[str, float]) -> None:
        self.durations = durations

    @classmethod
    def available(cls) -> str | None:
        return None if binary() else "no popf binary on PATH (set SHOPFLOOR_POPF to its path)"

    def solve(self, task: Task, time_limit: float, *, optimal: bool = True) -> BackendResult:
        exe = binary()
        if exe is None:
            return BackendResult("error", detail=self.available() or "")
        start = time.monotonic()
        with tempfile.TemporaryDirectory(prefix="shopfloor-popf-") as tmp:
            work = Path(tmp)
            (work / "domain.pddl").write_text(domain(temporal=True, durations=self.durations))
            (work / "problem.pddl").write_text(problem(task, "task", temporal=True))
            try:
                # -n: keep searching for better plans (anytime); the last plan printed is best.
                run = subprocess.run([exe, "-n", "domain.pddl", "problem.pddl"], cwd=work,
                                     capture_output=True, text=True, timeout=time_limit)
                out, timed_out = run.stdout, False
            except subprocess.TimeoutExpired as err:
                out = (err.stdout or b"").decode() if isinstance(err.stdout, bytes) else (err.stdout or "")
                timed_out = True
        seconds = time.monotonic() - start
        plans = out.split("; Plan found")[1:] or out.split("; Solution Found")[1:]
        if plans:
            steps = sorted(_timed(plans[-1]), key=lambda ts: ts[0])
            return BackendResult("solved", [s for _, s in steps], seconds=seconds,
                                 detail="anytime search stopped at the time limit" if timed_out else "")
        if timed_out:
            return BackendResult("timeout", detail=f"no plan within {time_limit:g} s", seconds=seconds)
        if "unsolvable" in out.lower() or "problem unsolvable" in out.lower():
            return BackendResult("unsolvable", detail="POPF found the goal unreachable", seconds=seconds)
        tail = (out or "").strip().splitlines()[-3:]
        return BackendResult("error", detail=f"popf failed: {' | '.join(tail)}", seconds=seconds)


def _timed(text: str):
    for line in text.splitlines():
        head = line.split(":", 1)
        if len(head) == 2 and head[0].strip().replace(".", "", 1).isdigit():
            for step in parse_plan(head[1]):
                yield float(head[0]), step
