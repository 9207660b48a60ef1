"""A Gantt chart of a schedule: one row per agent, one bar per step (PNG or SVG by suffix)."""

from __future__ import annotations

from pathlib import Path

from runtime.planning.schedule import Schedule

_COLOURS = {"pick": "#4C72B0", "place": "#55A868", "assemble": "#8172B2", "move": "#DD8452",
            "cooperate": "#C44E52"}


def draw(sched: Schedule, path: str | Path, title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    agents = sched.agents()
    fig, ax = plt.subplots(figsize=(max(8.0, sched.makespan / 6), 1.0 + 0.7 * len(agents)))
    for slot in sched.slots:
        for agent in slot.step.agents:
            row = agents.index(agent)
            ax.barh(row, slot.end - slot.start, left=slot.start, height=0.6,
                    color=_COLOURS.get(slot.step.action, "grey"), edgecolor="black", linewidth=0.5)
            ax.text((slot.start + slot.end) / 2, row, str(slot.step.index), ha="center",
                    va="center", fontsize=7, color="white")
    ax.set_yticks(range(len(agents)), agents)
    ax.invert_yaxis()
    ax.set_xlabel("time (s)")
    ax.set_title(title or f"makespan {sched.makespan:g} s")
    ax.legend(handles=[Patch(color=c, label=a) for a, c in _COLOURS.items()], loc="upper center",
              bbox_to_anchor=(0.5, -0.25 if len(agents) < 3 else -0.18), ncol=5, fontsize=8,
              frameon=False)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
