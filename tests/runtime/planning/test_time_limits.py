"""Time limits are wall-clock and hold for the whole `solve()`: every backend, every sub-call."""

import os
import signal
import subprocess
import sys
import time

import pytest

from runtime.cell.loader import load_cell
from runtime.errors import NoPlanError, PlanningError
from runtime.planning.backends.base import run_until
from runtime.planning.solve import solve
from runtime.planning.task import goal_units, initial_state
from tests.support.processes import REPO

OVERRUN = 1.0  # s: what the issue allows beyond the limit


@pytest.fixture(scope="module")
def cell():
    return load_cell("domains/paper_cell")


def test_run_until_kills_the_whole_process_group(tmp_path):
    start = time.monotonic()
    run = run_until(["sh", "-c", "sleep 30 & echo $!; sleep 30"], start + 0.5, tmp_path)
    assert run.killed and time.monotonic() - start < 0.5 + OVERRUN
    grandchild = int(run.stdout.split()[0])
    for _ in range(50):  # killed with its group: gone, or a zombie where init does not reap
        if not alive(grandchild):
            break
        time.sleep(0.02)
    else:
        pytest.fail("the planner's own child survived the deadline")


def test_a_planner_ends_with_a_caller_killed_by_sigkill(tmp_path):
    """kill -9 leaves no planner searching to its own budget (the daemon's replans, a test's)."""
    marker = tmp_path / "planner.pid"
    caller = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from runtime.planning.backends.base import "
         "run_until; run_until(['sh', '-c', 'echo $$ > planner.pid; exec sleep 60'], "
         "time.monotonic() + 60, sys.argv[1])", str(tmp_path)], cwd=REPO)
    try:
        for _ in range(1000):
            if marker.exists() and marker.read_text().strip():
                break
            time.sleep(0.01)
        else:
            pytest.fail("the planner did not start")
        planner = int(marker.read_text())
        caller.kill()
        caller.wait(10)
        for _ in range(200):
            if not alive(planner):
                break
            time.sleep(0.01)
        else:
            os.kill(planner, signal.SIGKILL)
            pytest.fail("the planner outlived its caller")
    finally:
        caller.kill()
        caller.wait(10)


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rpartition(")")[2].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.parametrize("planner, cycles, limit", [
    ("fd-mono", 8, 0.5),  # A* cannot finish: killed in search
    ("lama", 60, 0.5),  # anytime: killed in the translator or search, a plan or none
    ("fd-opt", 1000, 0.3),  # one deadline across the units (it needs about 1 s)
])
def test_a_tiny_limit_on_a_hard_task_holds(cell, planner, cycles, limit):
    state, units = initial_state(cell, cycles), goal_units(cell, cycles)
    start = time.monotonic()
    try:
        plan = solve(cell, state, units, planner=planner, time_limit=limit)
    except NoPlanError:
        pytest.fail("running out of time proves nothing")
    except PlanningError as err:
        assert err.exit_code == 6 and "not proven impossible" in str(err)
    else:
        assert not plan.optimal or plan.lower_bound is not None
    assert time.monotonic() - start <= limit + OVERRUN
