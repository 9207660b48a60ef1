"""Fast Downward, the binary shipped in the `up-fast-downward` wheel, run as a subprocess.

Optimal search is A* with LM-cut; the anytime alternative is LAMA (seq-sat-lama-2011), whose
last plan is its best. Costs are scaled to integers because Fast Downward needs them.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import ClassVar

from runtime.planning.backends.base import Backend, BackendResult, BackendStatus, parse_plan
from runtime.planning.pddl import domain, problem
from runtime.planning.task import Task

COST_SCALE = 1000
# Fast Downward driver exit codes (driver/returncodes.py).
_UNSOLVABLE = {10, 11}
_TIMEOUT = {21, 23}
_MEMORY = {20, 22}


def driver() -> Path | None:
    spec = importlib.util.find_spec("up_fast_downward")
    if spec is None or spec.origin is None:
        return None
    path = Path(spec.origin).parent / "downward" / "fast-downward.py"
    return path if path.exists() else None


class FastDownward(Backend):
    name: ClassVar[str] = "fast-downward"

    @classmethod
    def available(cls) -> str | None:
        if driver() is None:
            return "the up-fast-downward package (which ships Fast Downward) is not installed"
        return None

    def _solve(self, task: Task, time_limit: float, *, optimal: bool) -> BackendResult:
        start = time.monotonic()
        with tempfile.TemporaryDirectory(prefix="shopfloor-fd-") as tmp:
            work = Path(tmp)
            (work / "domain.pddl").write_text(domain())
            (work / "problem.pddl").write_text(problem(task, "task", cost_scale=COST_SCALE))
            limit = max(1, int(time_limit + 0.999))
            try:
                run = _optimal(work, limit) if optimal else _lama(work, limit)
            except subprocess.TimeoutExpired:
                return BackendResult(BackendStatus.TIMEOUT,
                                     detail=f"Fast Downward did not stop after {limit} s",
                                     seconds=time.monotonic() - start)
            plans = sorted(work.glob("plan*"), key=_plan_number)
            text = plans[-1].read_text() if plans else ""
        seconds = time.monotonic() - start
        bound = _last_f_bound(run.stdout)
        if text and (run.returncode == 0 or not optimal):
            # Anytime LAMA is stopped by the time limit (exit 23) with its plans written so far;
            # the last one is its best. Only A* finishing (exit 0) proves optimality.
            detail = "" if run.returncode == 0 else "anytime search stopped at the time limit"
            return BackendResult(BackendStatus.SOLVED, parse_plan(text), optimal=optimal, seconds=seconds,
                                 lower_bound=bound, detail=detail)
        if run.returncode in _UNSOLVABLE:
            return BackendResult(BackendStatus.UNSOLVABLE, detail="Fast Downward proved the goal unreachable",
                                 seconds=seconds)
        if run.returncode in _TIMEOUT or "time limit reached" in run.stdout.lower():
            return BackendResult(BackendStatus.TIMEOUT, detail=f"no plan within {limit} s", seconds=seconds,
                                 lower_bound=bound)
        if run.returncode in _MEMORY:
            return BackendResult(BackendStatus.ERROR,
                                 detail="Fast Downward ran out of memory", seconds=seconds)
        tail = (run.stderr or run.stdout).strip().splitlines()[-3:]
        return BackendResult(BackendStatus.ERROR, seconds=seconds,
                             detail=f"Fast Downward exited with {run.returncode}: {' | '.join(tail)}")


def _optimal(work: Path, limit: int) -> subprocess.CompletedProcess:
    """A* + LM-cut: Fast Downward's translator (Python) in this process, then its search
    binary. The driver would start two more interpreters, which costs a replan ~0.1 s."""
    translate = _translate(work)
    if translate.returncode != 0:
        return translate
    search = Path(driver()).parent / "builds" / "release" / "bin" / "downward"
    with open(work / "output.sas") as sas:
        return subprocess.run(
            [str(search), "--search", f"astar(lmcut(), max_time={limit})",
             "--internal-plan-file", "plan"], cwd=work, stdin=sas, capture_output=True, text=True,
            timeout=limit + 30)


def _translate(work: Path) -> subprocess.CompletedProcess:
    """PDDL -> output.sas with the translator's own entry point; its log is captured."""
    from fast_downward.translate import options as translate_options
    from fast_downward.translate.main import main as translate_main

    translate_options.set_options([str(work / "domain.pddl"), str(work / "problem.pddl"),
                                   "--sas-file", str(work / "output.sas")])
    log, code = io.StringIO(), 0
    try:
        with contextlib.redirect_stdout(log):
            translate_main()
    except SystemExit as err:  # the translator exits on input errors
        code = err.code if isinstance(err.code, int) else 31
    return subprocess.CompletedProcess(["translate"], code, log.getvalue(), "")


def _lama(work: Path, limit: int) -> subprocess.CompletedProcess:
    """Anytime LAMA through the driver, which runs its iterated configurations."""
    return subprocess.run(
        [sys.executable, str(driver()), "--overall-time-limit", f"{limit}s", "--plan-file", "plan",
         "--alias", "seq-sat-lama-2011", "domain.pddl", "problem.pddl"],
        cwd=work, capture_output=True, text=True, timeout=limit + 30)


def _plan_number(p: Path) -> int:
    suffix = p.name.rpartition(".")[2]
    return int(suffix) if suffix.isdigit() else 0


def _last_f_bound(log: str) -> float | None:
    """A* logs `f = N` each time its f-layer grows: a proven lower bound (scaled back)."""
    values = re.findall(r"\bf = (\d+)", log)
    return int(values[-1]) / COST_SCALE if values else None
