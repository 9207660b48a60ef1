"""A Gantt chart of a schedule (PNG or SVG by suffix), readable at any length.

One row per agent, one bar per step, coloured by action. A long schedule is wrapped: the
time axis is cut into lines of equal span, stacked like lines of text, so a 20-cycle plan
reads like two cycles do instead of becoming one strip thousands of pixels wide. A bar is
labelled with its step index and action where the label fits, with the index alone where
only that fits, and not at all where nothing does.
"""

from __future__ import annotations

import math
from pathlib import Path

from runtime.planning.schedule import Schedule

_COLOURS = {"pick": "#4C72B0", "place": "#55A868", "assemble": "#8172B2", "move": "#DD8452",
            "cooperate": "#C44E52"}
WIDTH_IN, DPI = 14.0, 120  # every chart is this wide; long ones grow in height
MIN_PX_PER_S = 10.0  # a 3 s step is at least 30 px wide: room for its index
MAX_LINES = 24  # beyond this many lines the span grows instead (the bars get thinner)
_CHAR_PX = 6.5  # width of one label character at the label font size


def line_span(makespan: float) -> float:
    """Seconds of schedule per line: all of it if it fits at MIN_PX_PER_S, else a round
    span that does, so that at most MAX_LINES lines are needed."""
    usable_px = WIDTH_IN * DPI * 0.86
    span = usable_px / MIN_PX_PER_S
    if makespan <= span:
        return max(makespan, 1.0)
    span = max(span, makespan / MAX_LINES)
    step = 10 ** math.floor(math.log10(span))
    return math.floor(span / step) * step or span


def draw(sched: Schedule, path: str | Path, title: str = "") -> Path:
    """Write the chart of `sched` to `path`; returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    agents = sched.agents()
    span = line_span(sched.makespan)
    lines = max(1, math.ceil(sched.makespan / span - 1e-9))
    row_in = 0.32 * len(agents) + 0.45
    fig, axes = plt.subplots(lines, 1, figsize=(WIDTH_IN, 0.9 + row_in * lines), squeeze=False,
                             sharex=False)
    px_per_s = WIDTH_IN * DPI * 0.86 / span
    for n, ax in enumerate(axes[:, 0]):
        lo, hi = n * span, (n + 1) * span
        for slot in sched.slots:
            if slot.end <= lo or slot.start >= hi:
                continue
            start, end = max(slot.start, lo), min(slot.end, hi)
            label = _label(slot.step.index, slot.step.action, (end - start) * px_per_s)
            for agent in slot.step.agents:
                row = agents.index(agent)
                ax.barh(row, end - start, left=start, height=0.7,
                        color=_COLOURS.get(slot.step.action, "grey"), edgecolor="black",
                        linewidth=0.4)
                if label:
                    ax.text((start + end) / 2, row, label, ha="center", va="center",
                            fontsize=7, color="white", clip_on=True)
        ax.set_xlim(lo, hi)
        ax.set_ylim(len(agents) - 0.5, -0.5)
        ax.set_yticks(range(len(agents)), agents, fontsize=8)
        ax.tick_params(axis="x", labelsize=8)
        ax.grid(axis="x", linewidth=0.3, alpha=0.5)
        ax.set_axisbelow(True)
    axes[-1, 0].set_xlabel("time (s)")
    lines_note = f", {lines} lines of {span:g} s" if lines > 1 else ""
    fig.suptitle(f"{title + ': ' if title else ''}makespan {sched.makespan:g} s, "
                 f"{len(sched.slots)} steps{lines_note}", fontsize=10)
    fig.legend(handles=[Patch(color=c, label=a) for a, c in _COLOURS.items()],
               loc="lower center", ncol=len(_COLOURS), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.04 if lines > 2 else 0.08, 1, 1), h_pad=0.6)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=DPI)
    plt.close(fig)
    return out


def _label(index: int, action: str, width_px: float) -> str:
    """What fits in a bar `width_px` wide: "12 pick", "12" or nothing."""
    for text in (f"{index} {action}", str(index)):
        if len(text) * _CHAR_PX + 4 <= width_px:
            return text
    return ""
