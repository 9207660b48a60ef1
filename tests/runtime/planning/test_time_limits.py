"""Time limits are wall-clock and hold for the whole `solve()`: every backend, every sub-call."""

import time

import pytest

from runtime.cell.loader import load_cell
from runtime.errors import NoPlanError, PlanningError
from runtime.planning.backends.base import run_until
from runtime.planning.solve import solve
from runtime.planning.task import goal_units, initial_state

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
