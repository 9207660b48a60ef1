"""Anytime planning for the dispatcher: a quick plan first, then proof or a better plan in the
background, neither of them holding up the dispatcher's loop.

`QuickJob` runs `replan` on a thread with a short budget (`quick`, about a second): the
valid plan it finds is adopted at once. When none is found in that budget (which proves
nothing), it tries again with four times the budget, up to the full one; the planner's
cache of solved goal units makes each attempt take up where the last stopped. Cancelling it
kills the planner process its attempt waits for, and it starts no other.

`Background` continues from the same start state with the full budget when the adopted plan
is not proven optimal. It runs `solve` in a child process (`python -m runtime.exec.anytime`)
so that it can be cancelled at any moment, the planner processes it started included: a new
trigger makes its answer moot, and a planner left running would take a core from the cell
for up to the full budget. The child runs niced, and ends (with its planners) when its
parent closes its input, whether by `cancel()` or by dying.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from runtime.cell.model import Cell
from runtime.errors import NoPlanError, PlanningError
from runtime.exec.knowledge import KnowledgeBase
from runtime.exec.replan import Decision, ReplanOutcome, replan
from runtime.planning.backends.base import end_planners
from runtime.planning.plan import Plan, PlanStep
from runtime.planning.task import State, Unit

NICE = 5  # the background search gives way to the daemon and the agents
# Each quick attempt that finds nothing is followed by one with this many times its budget:
# an attempt cut short loses the unit search it was in (the units it finished are cached),
# so few, growing attempts waste less than many small ones.
ESCALATION = 4


@dataclass(frozen=True)
class Problem:
    """What one plan is made from, copied out of the knowledge base so that the dispatcher's
    thread may go on changing it: the cell, the start state S0, the goal, the cost mode, the
    agents left out and the failed places to avoid."""

    cell: Cell
    state: State
    goal: tuple[Unit, ...]
    computed: bool
    unavailable: frozenset[str]
    banned: frozenset[tuple[str, str, str]]
    values: dict[tuple[str, str], Any] = field(default_factory=dict)

    @classmethod
    def of(cls, kb: KnowledgeBase, state: State, unavailable: frozenset[str]) -> Problem:
        return cls(kb.cell, state, tuple(kb.goal), kb.computed,
                   frozenset(kb.lost) | unavailable, frozenset(kb.banned), dict(kb.values))

    def knowledge(self) -> KnowledgeBase:
        """A knowledge base of its own with these beliefs (replan reads one)."""
        return KnowledgeBase(self.cell, self.state, list(self.goal), computed=self.computed,
                             lost=set(self.unavailable), values=dict(self.values),
                             banned=set(self.banned))


class QuickJob:
    """`replan` on a thread: budgets `quick`, 4 `quick`, 16 `quick`, ... up to `full` until a
    plan is found or proven impossible. `decision` is None until it is done."""

    def __init__(self, problem: Problem, remaining: list[PlanStep] | None, *, planner: str,
                 quick: float, full: float, keep_if_no_worse: bool,
                 relaxation_first: bool = False) -> None:
        self.problem, self.remaining, self.keep = problem, remaining, keep_if_no_worse
        self.relaxation_first = relaxation_first  # for the first attempt (see `solve`)
        self.decision: Decision | None = None
        self.budget = min(quick, full)  # the budget of the last attempt
        self.started = time.monotonic()
        self._args = (planner, quick, full)
        self._cancelled = threading.Event()
        self._thread = threading.Thread(target=self._run, name="quick-plan", daemon=True)
        self._thread.start()

    @property
    def done(self) -> bool:
        return self.decision is not None

    def cancel(self) -> None:
        """Make no further attempt, and end the running one's planner processes at once (a
        cancelled plan is moot, and a planner must not outlive the daemon); from any thread."""
        self._cancelled.set()
        end_planners(self._thread)

    def wait(self, timeout: float) -> bool:
        self._thread.join(timeout)
        return self.done

    def _run(self) -> None:
        planner, quick, full = self._args
        budget, relaxation_first = min(quick, full), self.relaxation_first
        try:
            while True:
                decision = replan(self.problem.knowledge(), self.problem.state, self.remaining,
                                  planner=planner, time_limit=budget,
                                  keep_if_no_worse=self.keep, relaxation_first=relaxation_first)
                relaxation_first = False
                if not decision.timed_out or budget >= full or self._cancelled.is_set():
                    break
                budget = self.budget = min(ESCALATION * budget, full)
            decision.seconds = time.monotonic() - self.started
        except Exception as err:  # a planner bug must not leave the dispatcher waiting
            decision = Decision(ReplanOutcome.NO_PLAN, None,
                                f"planning failed: {type(err).__name__}: {err}",
                                time.monotonic() - self.started, timed_out=True)
        self.decision = decision


@dataclass(frozen=True)
class Outcome:
    """What the background search returned: a plan from S0, or why there is none."""

    plan: Plan | None
    error: str = ""
    seconds: float = 0.0


class Background:
    """`solve` from `problem.state` with the full budget, in a child process. `outcome` is
    None until it is done; `cancel()` ends it and its planners at once."""

    def __init__(self, problem: Problem, *, planner: str, time_limit: float,
                 plan_version: int) -> None:
        self.plan_version = plan_version
        self.started = time.monotonic()
        self.outcome: Outcome | None = None
        request = {"cell": problem.cell, "state": problem.state, "goal": list(problem.goal),
                   "planner": planner, "time_limit": time_limit, "computed": problem.computed,
                   "unavailable": problem.unavailable, "banned": problem.banned}
        self._proc = subprocess.Popen([sys.executable, "-m", "runtime.exec.anytime"],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                      stderr=subprocess.DEVNULL, start_new_session=True,
                                      cwd=Path(__file__).resolve().parents[2])
        self._reader = threading.Thread(target=self._read, args=(pickle.dumps(request),),
                                        name="background-plan", daemon=True)
        self._reader.start()

    @property
    def done(self) -> bool:
        return self.outcome is not None

    @property
    def pid(self) -> int:
        return self._proc.pid

    def wait(self, timeout: float) -> bool:
        self._reader.join(timeout)
        return self.done

    def cancel(self, wait: float = 0.0) -> None:
        """End the search and every planner process it started, without waiting more than
        `wait` s for it; safe to call again."""
        with contextlib.suppress(OSError, ValueError):
            self._proc.stdin.close()  # the child ends its planners and exits on end of input
        if not self._reader.is_alive():
            return
        if wait > 0:
            self._reader.join(wait)
        if self._reader.is_alive():  # a child that does not end by itself is killed
            timer = threading.Timer(2.0, self._kill)
            timer.daemon = True
            timer.start()

    def _kill(self) -> None:
        if self._proc.poll() is None:
            with contextlib.suppress(OSError):
                self._proc.kill()
        with contextlib.suppress(subprocess.TimeoutExpired):
            self._proc.wait(2.0)

    def _read(self, request: bytes) -> None:
        try:
            self._proc.stdin.write(len(request).to_bytes(8, "big") + request)
            self._proc.stdin.flush()
            answer = self._proc.stdout.read()
            result = pickle.loads(answer) if answer else {
                "error": "the search ended without an answer (cancelled, or it failed)"}
        except (OSError, ValueError, pickle.UnpicklingError, EOFError) as err:
            result = {"error": f"the search ended without an answer ({err})"}
        finally:
            with contextlib.suppress(OSError, ValueError):
                self._proc.stdout.close()
            with contextlib.suppress(OSError, ValueError):
                self._proc.stdin.close()
            self._kill()  # reaped: it has answered, or its output is closed
        self.outcome = Outcome(result.get("plan"), result.get("error", ""),
                               time.monotonic() - self.started)


# -- the child process -----------------------------------------------------------------------


def _children() -> set[int]:
    """This process's child processes (planners: each the leader of its own group)."""
    pids: set[int] = set()
    for path in Path(f"/proc/{os.getpid()}/task").glob("*/children"):
        with contextlib.suppress(OSError, ValueError):
            pids |= {int(p) for p in path.read_text().split()}
    return pids


def _end(*_args: object) -> None:
    """End every planner this process started, then the process."""
    for pid in _children():
        with contextlib.suppress(OSError):
            os.killpg(pid, signal.SIGKILL)
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)
    os._exit(1)


def _watch_input() -> None:
    """The parent closes our input to cancel us, or dies: either way, end."""
    with contextlib.suppress(OSError):
        while sys.stdin.buffer.read(1 << 16):
            pass
    _end()


def _serve() -> None:
    """Read one pickled request from the parent (the daemon, a trusted process of ours),
    solve it and write the pickled answer."""
    from runtime.planning.solve import solve

    signal.signal(signal.SIGTERM, _end)
    os.nice(NICE)
    size = int.from_bytes(sys.stdin.buffer.read(8), "big")
    request = pickle.loads(sys.stdin.buffer.read(size))
    threading.Thread(target=_watch_input, daemon=True).start()
    try:
        plan = solve(request["cell"], request["state"], request["goal"],
                     planner=request["planner"], time_limit=request["time_limit"],
                     computed=request["computed"], unavailable=request["unavailable"],
                     banned=request["banned"])
        answer: dict[str, Any] = {"plan": plan}
    except NoPlanError as err:
        answer = {"error": f"no plan: {err}"}
    except PlanningError as err:
        answer = {"error": str(err)}
    sys.stdout.buffer.write(pickle.dumps(answer))
    sys.stdout.buffer.flush()


if __name__ == "__main__":
    _serve()
