"""Fast Downward, the binary shipped in the `up-fast-downward` wheel, run as a subprocess.

Optimal search is A* with landmark cost partitioning over the landmarks of RHW and h^m (m=1)
and their natural orderings (on these tasks it expands more states than LM-cut but each far
faster: 14x on a unit of the three-stage cell). Not Fast Downward's `seq-opt-bjolp` alias as it
is: that adds reasonable orderings, which are not sound for optimal search; on a random cell
it logged f = 36.345 and then returned a plan of 35.189, so neither its plan nor its f-layers
could be trusted as optimal or as a bound (the differential tests found it). `lmcut=True` is
A* on LM-cut, a heuristic of another family: the reference those tests compare with. The
anytime alternative is LAMA (seq-sat-lama-2011), whose last plan is its best; the fastest is
one greedy search that stops at its first plan (`first_plan=True`: lazy greedy best-first on
the FF and landmark heuristics with the real costs, LAMA's first iteration without its
unit-cost transform), what a planner wants when it has no valid plan yet.

Costs become integers (Fast Downward needs them) on a scale chosen per task
(`pddl.cost_scale`): exact where the costs allow it, else rounded down, so that A*'s integer
bounds, scaled back, are sound bounds on the real costs.
"""

from __future__ import annotations

import importlib.util
import re
import sys
import tempfile
import time
from pathlib import Path
from typing import ClassVar

from runtime.planning.backends.base import Backend, BackendResult, BackendStatus, Run, parse_plan, run_until
from runtime.planning.pddl import Scale, domain, names_for, problem, task_scale
from runtime.planning.task import Task

# Fast Downward driver exit codes (driver/returncodes.py).
_UNSOLVABLE = {10, 11}
_TIMEOUT = {21, 23}
_MEMORY = {20, 22}
_MARGIN = 0.3  # s before the deadline at which A* is asked to stop by itself
# seq-opt-bjolp (driver/aliases.py) without its reasonable orderings, with a time limit
_OPTIMAL = ("let(lmc, landmark_cost_partitioning(lm_merged([lm_rhw(), lm_hm(m=1)])), "
            "astar(lmc, lazy_evaluator=lmc, max_time={budget:.3f}))")
_LMCUT = "astar(lmcut(), max_time={budget:.3f})"
_FIRST = ("let(hlm, landmark_sum(lm_factory=lm_reasonable_orders_hps(lm_rhw()), pref=false), "
          "let(hff, ff(), lazy_greedy([hff, hlm], preferred=[hff, hlm], reopen_closed=false, "
          "max_time={budget:.3f})))")


def driver() -> Path | None:
    spec = importlib.util.find_spec("up_fast_downward")
    if spec is None or spec.origin is None:
        return None
    path = Path(spec.origin).parent / "downward" / "fast-downward.py"
    return path if path.exists() else None


class FastDownward(Backend):
    """`optimal`: A* (on LM-cut with `lmcut`); else anytime LAMA, or with `first_plan` the
    greedy search that stops at its first plan."""

    name: ClassVar[str] = "fast-downward"

    def __init__(self, first_plan: bool = False, lmcut: bool = False) -> None:
        self.first_plan, self.lmcut = first_plan, lmcut

    @classmethod
    def available(cls) -> str | None:
        if driver() is None:
            return "the up-fast-downward package (which ships Fast Downward) is not installed"
        return None

    def _solve(self, task: Task, time_limit: float, *, optimal: bool) -> BackendResult:
        start = time.monotonic()
        deadline = start + time_limit
        with tempfile.TemporaryDirectory(prefix="shopfloor-fd-") as tmp:
            work = Path(tmp)
            (work / "domain.pddl").write_text(domain())
            scale, names = task_scale(task), names_for(task)
            (work / "problem.pddl").write_text(problem(task, "task", scale=scale, names=names))
            if optimal or self.first_plan:
                run = _search(work, deadline, (_LMCUT if self.lmcut else _OPTIMAL)
                              if optimal else _FIRST)
            else:
                run = _lama(work, deadline)
            text = _last_plan(work)
        seconds = time.monotonic() - start
        # Only A* with an admissible heuristic logs f-values that bound the optimum.
        bound = _bound(run.stdout, scale) if optimal else None
        if text and (run.returncode == 0 or not optimal):
            # Anytime LAMA is stopped at the deadline with its plans written so far; the last
            # one is its best. A* finishing (exit 0) logs the integer cost of its plan, an
            # optimum for the integer costs: scaled back, a bound on the real ones.
            detail = "" if run.returncode == 0 else "anytime search stopped at the time limit"
            return BackendResult(BackendStatus.SOLVED, names.back(parse_plan(text)),
                                 seconds=seconds, lower_bound=bound, detail=detail)
        if run.returncode in _UNSOLVABLE:
            return BackendResult(BackendStatus.UNSOLVABLE, detail="Fast Downward proved the goal unreachable",
                                 seconds=seconds)
        if run.killed or run.returncode in _TIMEOUT or "time limit reached" in run.stdout.lower():
            return BackendResult(BackendStatus.TIMEOUT, detail=f"no plan within {time_limit:.3g} s",
                                 seconds=seconds, lower_bound=bound)
        if run.returncode in _MEMORY:
            return BackendResult(BackendStatus.ERROR,
                                 detail="Fast Downward ran out of memory", seconds=seconds)
        tail = (run.stderr or run.stdout).strip().splitlines()[-3:]
        return BackendResult(BackendStatus.ERROR, seconds=seconds,
                             detail=f"Fast Downward exited with {run.returncode}: {' | '.join(tail)}")


def _search(work: Path, deadline: float, search: str) -> Run:
    """One search (`search`, with a `{budget}` to fill in): Fast Downward's translator, then
    its search binary, both killed at the deadline (the driver would add an interpreter and
    count CPU time, not wall time)."""
    translate = run_until([sys.executable, "-m", "fast_downward.translate", "domain.pddl",
                           "problem.pddl", "--sas-file", "output.sas"], deadline, work)
    if translate.returncode != 0 or translate.killed:
        return translate
    binary = Path(driver()).parent / "builds" / "release" / "bin" / "downward"
    # The search stops itself a little before the kill, so that its log ends with its best bound.
    budget = max(deadline - time.monotonic() - _MARGIN, 0.01)
    with open(work / "output.sas") as sas:
        return run_until([str(binary), "--search", search.format(budget=budget),
                          "--internal-plan-file", "plan"], deadline, work, stdin=sas)


def _lama(work: Path, deadline: float) -> Run:
    """Anytime LAMA through the driver, which runs its iterated configurations; the kill at
    the deadline ends the driver and its translator and search processes alike. The driver's
    own limit (CPU time, rounded down: near the deadline it would abort the translator at
    once) is set well past the deadline, only so that LAMA, which never stops by itself, ends
    even when this process is killed before it can kill LAMA."""
    backstop = int(deadline - time.monotonic()) + 30
    return run_until([sys.executable, str(driver()), "--overall-time-limit", f"{backstop}s",
                      "--plan-file", "plan", "--alias", "seq-sat-lama-2011", "domain.pddl",
                      "problem.pddl"], deadline, work)


def _last_plan(work: Path) -> str:
    """The last complete plan file: Fast Downward ends each with its `; cost = ` line, which a
    kill in mid-write leaves out."""
    for path in sorted(work.glob("plan*"), key=_plan_number, reverse=True):
        text = path.read_text()
        if "; cost = " in text:
            return text
    return ""


def _plan_number(p: Path) -> int:
    suffix = p.name.rpartition(".")[2]
    return int(suffix) if suffix.isdigit() else 0


def _bound(log: str, scale: Scale) -> float | None:
    """A* logs `f = N` each time its f-layer grows, and `Plan cost: N` for the plan it proved
    optimal: integer bounds, turned into sound bounds on the real costs."""
    values = re.findall(r"\bf = (\d+)", log) + re.findall(r"Plan cost: (\d+)", log)
    return scale.lower_bound(max(map(int, values))) if values else None
