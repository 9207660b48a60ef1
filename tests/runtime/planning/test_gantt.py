"""The static Gantt chart: a 20-cycle plan wraps into lines where every step is labelled,
instead of one strip thousands of pixels wide."""

from __future__ import annotations

import matplotlib.image

from runtime.cell.loader import load_cell
from runtime.planning.gantt import DPI, WIDTH_IN, _label, draw, line_span
from runtime.planning.schedule import schedule
from runtime.planning.solve import solve
from runtime.planning.task import goal_units, initial_state


def test_a_20_cycle_chart_wraps_and_labels_every_step(tmp_path):
    cell = load_cell("domains/paper_cell")
    plan = solve(cell, initial_state(cell, 20), goal_units(cell, 20), planner="fd-opt",
                 time_limit=60)
    sched = schedule(cell, plan.steps)
    span = line_span(sched.makespan)
    assert span < sched.makespan  # wrapped: more than one line
    px_per_s = WIDTH_IN * DPI * 0.86 / span
    shortest = min(s.end - s.start for s in sched.slots)
    assert _label(len(sched.slots), "pick", shortest * px_per_s)  # even the last index fits
    png = draw(sched, tmp_path / "plan.png", "paper_cell, 20 cycles")
    height, width = matplotlib.image.imread(png).shape[:2]
    assert width == WIDTH_IN * DPI and height < width  # a page, not a strip
    short = schedule(cell, solve(cell, initial_state(cell, 2), goal_units(cell, 2),
                                 planner="fd-opt", time_limit=60).steps)
    assert line_span(short.makespan) == short.makespan  # two cycles: one line, as before


def test_labels_shrink_to_what_fits():
    assert _label(12, "pick", 200) == "12 pick"
    assert _label(12, "pick", 25) == "12"
    assert _label(12, "pick", 5) == ""
