"""What several commands share.

Opening a cell: the file checked, then capability maps applied where the cell asks for
computed reachability (the only step that needs robot kinematics)."""

from __future__ import annotations

from pathlib import Path

from runtime.cell.loader import load_cell
from runtime.cell.model import Cell


def open_cell(path: str | Path) -> Cell:
    """The cell at `path` (a directory or its cell.yaml), ready for the cost model."""
    cell = load_cell(path)
    if not any(a.computed_reachability for a in cell.agents.values()):
        return cell
    from runtime.robots.capability import with_mapped_reachability  # loads pinocchio

    return with_mapped_reachability(cell)
