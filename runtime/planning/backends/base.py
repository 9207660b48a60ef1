"""The backend interface and the plan-file format every PDDL planner shares."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import subprocess
import threading
import time
import weakref
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from enum import StrEnum
from typing import ClassVar

from runtime.planning.plan import Step
from runtime.planning.task import Task


class BackendStatus(StrEnum):
    SOLVED = "solved"
    UNSOLVABLE = "unsolvable"  # proven: no plan exists for the task
    TIMEOUT = "timeout"
    ERROR = "error"


@dataclass
class BackendResult:
    """What a backend found."""

    status: BackendStatus
    steps: list[Step] = field(default_factory=list)
    detail: str = ""
    seconds: float = 0.0
    # A sound bound on the task's optimal cost (real costs, not the planner's integers), if the
    # search proved one; whether a plan is optimal is decided against it (solve.gap_closed).
    lower_bound: float | None = None


class Backend(ABC):
    """A planner behind one interface: `solve()` checks, `_solve()` (the backend's own) works."""

    name: ClassVar[str]

    @classmethod
    @abstractmethod
    def available(cls) -> str | None:
        """None when usable here, else the reason it is not."""

    def solve(self, task: Task, time_limit: float, *, optimal: bool = True) -> BackendResult:
        """Plan for `task` within `time_limit` seconds. A backend that cannot run here, or a
        limit that leaves no time, is an `error` result, never an exception."""
        reason = self.available()
        if reason:
            return BackendResult(BackendStatus.ERROR, detail=reason)
        if not time_limit > 0:
            return BackendResult(BackendStatus.ERROR, detail=f"time limit must be > 0 s, got {time_limit}")
        return self._solve(task, time_limit, optimal=optimal)

    @abstractmethod
    def _solve(self, task: Task, time_limit: float, *, optimal: bool) -> BackendResult:
        """The backend's search, on a task and limit `solve()` has checked."""


@dataclass
class Run:
    """A finished (or killed) planner process: its exit code and all it printed."""

    returncode: int
    stdout: str
    stderr: str
    killed: bool  # stopped at the deadline


# The planner processes `run_until` runs now, each with the thread waiting for it, and the
# threads whose planning was ended: a thread that is not the planner's (the daemon ending, a
# quick plan cancelled) ends them at once instead of waiting for their deadline.
_lock = threading.Lock()
_running: dict[subprocess.Popen, threading.Thread] = {}
_ended: weakref.WeakSet[threading.Thread] = weakref.WeakSet()
_REAP_S = 2.0  # a killed planner is reaped within this (SIGKILL cannot be caught)
# A caller killed with SIGKILL cannot kill its planner: the kernel does, at once, instead of
# leaving it to search to its own budget (util-linux's setpriv, where there is one).
_ORPHAN_GUARD = ["setpriv", "--pdeathsig", "KILL", "--"] if shutil.which("setpriv") else []


def run_until(cmd: list[str], deadline: float, cwd: str | os.PathLike, stdin=subprocess.DEVNULL) -> Run:
    """Run `cmd` and kill it, with every process it started, at `deadline` (time.monotonic()).

    Planners' own limits count CPU time or apply per sub-process; this one is wall-clock and
    covers the whole process group, so a caller's time limit holds to a fraction of a second.
    On a thread whose planning `end_planners` ended, it runs nothing and returns killed.
    """
    me = threading.current_thread()
    with _lock:  # so that `end_planners` sees every process started before it
        if me in _ended:
            return Run(-signal.SIGKILL, "", "", True)
        proc = subprocess.Popen([*_ORPHAN_GUARD, *cmd], cwd=cwd, stdin=stdin, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, errors="replace",
                                start_new_session=True)
        _running[proc] = me
    try:
        out, err = proc.communicate(timeout=max(deadline - time.monotonic(), 0.0))
        return Run(proc.returncode, out, err, proc.returncode == -signal.SIGKILL and me in _ended)
    except subprocess.TimeoutExpired:
        _kill(proc)
        out, err = proc.communicate()  # what it printed before the kill
        return Run(proc.returncode, out, err, True)
    finally:
        if proc.poll() is None:  # interrupted (e.g. KeyboardInterrupt): leave nothing behind
            _kill(proc)
            proc.wait()
        with _lock:
            _running.pop(proc, None)


def end_planners(thread: threading.Thread) -> None:
    """End `thread`'s planning from another thread: kill the planner it waits for (with every
    process that one started) and refuse it any other. The planner is reaped when this
    returns (unless reaping takes over two seconds)."""
    with _lock:
        _ended.add(thread)
        procs = [proc for proc, owner in _running.items() if owner is thread]
    for proc in procs:
        if proc.returncode is None:  # not reaped yet: its group is still its own
            _kill(proc)
    for proc in procs:
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(_REAP_S)


def _kill(proc: subprocess.Popen) -> None:
    """SIGKILL the process group `proc` leads (run_until starts each in a session of its own)."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)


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
