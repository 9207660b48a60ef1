"""Restarts are told by the agent process's boot id, not by its heartbeat counter."""

from __future__ import annotations

from runtime.cell.loader import load_cell
from runtime.exec.health import Change, Health

CELL = load_cell("domains/paper_cell")


def test_a_restart_is_a_new_boot_even_before_the_counter_passed_the_old_one() -> None:
    health = Health(CELL, set())
    assert health.beat("robot1", 1, "boot-a", 0.0) is None
    # The new process's first beat has the same number as the old one's last.
    assert health.beat("robot1", 1, "boot-b", 0.5) == Change.RESTARTED
    assert health.beat("robot1", 2, "boot-b", 1.0) is None


def test_a_reset_counter_or_a_replaced_boot_is_stale_and_changes_nothing() -> None:
    health = Health(CELL, set())
    for seq in (1, 2, 3):
        health.beat("robot1", seq, "boot-a", seq * 0.5)
    assert health.beat("robot1", 1, "boot-a", 2.0) == Change.STALE  # a forged reset
    assert health.beat("robot1", 4, "boot-a", 2.5) is None  # the true sequence goes on
    assert health.beat("robot1", 1, "boot-b", 3.0) == Change.RESTARTED
    assert health.beat("robot1", 9, "boot-a", 3.5) == Change.STALE  # the old process is gone
    assert health.beat("robot1", 2, "boot-b", 4.0) is None
    assert health.beat("robot1", 5, "boot-b", 4.5) == Change.MISSED
