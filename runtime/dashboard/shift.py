"""The shift report: one run's journal as a page a supervisor prints and hands on.

Built from the journal's records as plain data (`shopfloor report` reads the file; this
module never touches the execution layer), it says what the shift made and how:

- parts made, when each was made and per hour: a part counts when the state the
  journal's successes build (from the start record's cycles, as the daemon builds it)
  holds a goal unit achieved;
- the plan against what was executed, as a Gantt per agent (SVG, wrapped into lines);
- every replan with its trigger and cause, cost before and after, and its proof;
- every failure, and the cost entry it banned (the daemon avoids an (agent, action,
  place) that failed until no plan avoids it);
- who confirmed what: each worker's answers with their evidence (channel, identity, how
  long after the order), and each operator's control.

`html()` is a self-contained page (inline CSS and SVG, no script), so it prints as it
shows; `print_pdf` prints it to PDF with the system's chromium (headless).
"""

from __future__ import annotations

import html as _html
import math
import shutil
import statistics
import subprocess
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from runtime.cell.actions import ground
from runtime.cell.model import Cell, ban_until
from runtime.dashboard.model import planned_steps
from runtime.errors import ShopfloorError
from runtime.planning.plan import PlanStep, describe
from runtime.planning.task import Unit, achieved, bind_units, initial_state

LINE_S = 60.0  # nominal seconds of the cell's time on one line of the Gantt: labels fit
MAX_LINES = 40  # a long shift gets wider lines (its bars' labels then in their tooltips)
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update",
                  "--disable-sync", "--disable-default-apps", "--disable-extensions",
                  "--no-pdf-header-footer"]
PDF_TIMEOUT_S = 120.0


@dataclass
class Bar:
    """One bar of the Gantt: an agent's action, executed or planned (wall-clock s)."""

    agent: str
    start: float
    end: float
    label: str
    kind: str  # succeeded, failed, running (never ended), planned
    title: str


@dataclass
class Shift:
    """What one run's journal says, ready to print."""

    cell: str
    run_id: str
    host: str
    started: float
    ended: float
    end_reason: str | None  # None: the journal holds no end record (the run is unfinished)
    goal_reached: bool | None
    units: int
    parts: list[float] = field(default_factory=list)  # when each part was made
    executed: list[Bar] = field(default_factory=list)
    planned: list[Bar] = field(default_factory=list)
    replans: list[dict[str, Any]] = field(default_factory=list)
    failures: list[dict[str, Any]] = field(default_factory=list)
    bans: list[dict[str, Any]] = field(default_factory=list)  # the ban records, and lifts
    confirmations: list[dict[str, Any]] = field(default_factory=list)
    controls: list[dict[str, Any]] = field(default_factory=list)
    plans: list[dict[str, Any]] = field(default_factory=list)
    pace: float = 1.0  # wall-clock seconds per nominal second, from what actions took

    @property
    def per_hour(self) -> float | None:
        """Parts made per hour over the shift (first dispatch to its end)."""
        first = min((b.start for b in self.executed), default=None)
        if first is None or self.ended <= first:
            return None
        return len(self.parts) * 3600.0 / (self.ended - first)

    def hours(self) -> list[tuple[str, int]]:
        """Parts made in each clock hour of the shift (local time), every hour listed."""
        if not self.executed:
            return []
        hour = int(min(b.start for b in self.executed) // 3600)
        last = int(self.ended // 3600)
        made = Counter(int(t // 3600) for t in self.parts)
        return [(time.strftime("%Y-%m-%d %H:00", time.localtime(h * 3600)), made[h])
                for h in range(hour, last + 1)]


def shift_from(records: list[dict[str, Any]], cell: Cell) -> Shift:
    """The shift one run's records (as `replay` reads them) describe, on `cell`."""
    start = next((r for r in records if r["kind"] == "start"), None)
    if start is None:
        raise ShopfloorError("the journal holds no start record: no run to report")
    end = next((r for r in records if r["kind"] == "end"), None)
    data = start["data"]
    units = [Unit(str(k), str(at)) for k, at in data.get("goal", [])]
    shift = Shift(cell=cell.name, run_id=data.get("run_id", "?"), host=data.get("host", "?"),
                  started=start["stamp"], ended=(end or records[-1])["stamp"],
                  end_reason=end["data"].get("reason") if end else None,
                  goal_reached=end["data"].get("goal_reached") if end else None,
                  units=len(units))
    state = initial_state(cell, int(data.get("cycles", 1)))
    dispatched: dict[str, dict[str, Any]] = {}
    took: list[float] = []
    for r in records:
        d, stamp = r["data"], r["stamp"]
        match r["kind"]:
            case "goal":
                units += [Unit(str(k), str(at)) for k, at in d.get("units", [])]
                shift.units = len(units)
            case "plan":
                shift.plans.append({"stamp": stamp, **{k: v for k, v in d.items()
                                                        if k != "steps"},
                                    "steps": d.get("steps", [])})
            case "replan":
                shift.replans.append({"stamp": stamp, **d})
            case "proof":
                for plan in shift.plans:
                    if plan.get("plan_version") == d.get("plan_version"):
                        plan.update(proven=d.get("proven"), lower_bound=d.get("lower_bound"))
            case "dispatch":
                dispatched[d["action_id"]] = {**d, "stamp": stamp}
            case "ban":
                shift.bans.append({"stamp": stamp, **d, "lifted": None})
            case "unban":
                for ban in shift.bans:
                    if ban["lifted"] is None and [ban["agent"], ban["action"], ban["place"]] \
                            in d.get("places", []):
                        ban["lifted"] = {"stamp": stamp, "why": d.get("why", ""),
                                         "by": d.get("by", "")}
            case "done" | "late" if r["kind"] == "done" or d.get("applied"):
                sent = dispatched.get(d.get("action_id"), {})
                step = _step(d)
                what = describe(step)
                ok = r["kind"] == "late" or d.get("result") == "succeeded"
                began = sent.get("stamp", stamp)
                shift.executed.append(Bar(",".join(step.agents), began, stamp, _label(step),
                                          "succeeded" if ok else "failed",
                                          f"{d.get('action_id')}: {what}"))
                if ok:
                    state = ground(step.action, step.args).apply(state)
                    nominal = cell.execution.durations.get(step.action)
                    if nominal:
                        took.append((stamp - began) / nominal)
                    _count_parts(cell, state, units, shift.parts, stamp)
                else:
                    shift.failures.append({"stamp": stamp, "action_id": d.get("action_id"),
                                           "what": what, "reason": d.get("reason") or ""})
                dispatched.pop(d.get("action_id"), None)
            case "status" if d.get("state") == "succeeded" and not d.get("ignored") \
                    and d.get("agent") in cell.agents and not cell.agents[d["agent"]].is_robot:
                sent = dispatched.get(d.get("action_id"), {})
                shift.confirmations.append({
                    "stamp": stamp, "agent": d["agent"], "action_id": d.get("action_id"),
                    "what": describe(_step(sent)) if sent else d.get("action_id"),
                    "evidence": d.get("evidence") or {}})
            case "control":
                shift.controls.append({"stamp": stamp, **d})
    for sent in dispatched.values():  # in flight when the journal ends
        step = _step(sent)
        shift.executed.append(Bar(",".join(step.agents), sent["stamp"], shift.ended,
                                  _label(step), "running",
                                  f"{sent['action_id']}: {describe(step)} (no result)"))
    shift.pace = round(statistics.median(took), 4) if took else 1.0
    shift.planned = _planned_bars(cell, shift)
    return shift


def _step(d: dict[str, Any]) -> PlanStep:
    return PlanStep(int(d.get("index", -1)), str(d["action"]), tuple(d["args"]),
                    tuple(d["agents"]), float(d.get("cost") or 0.0))


def _count_parts(cell: Cell, state: frozenset, units: list[Unit], parts: list[float],
                 stamp: float) -> None:
    binding = bind_units(cell, state, units)
    done = sum(1 for i, u in enumerate(units) if i in binding and achieved(state, u, binding[i]))
    while len(parts) < done:
        parts.append(stamp)


def _label(step: PlanStep) -> str:
    """A bar's short label, as the live Gantt's: the action and its object."""
    a = step.args
    match step.action:
        case "pick" | "place":
            return f"{step.action} {a[1]}"
        case "assemble":
            return f"mount {a[1]}"
        case "cooperate":
            return f"guide {a[2]}"
        case "move":
            return f"→ {a[4]}"
    return step.action


def _planned_bars(cell: Cell, shift: Shift) -> list[Bar]:
    """Each plan version's steps, from its adoption until the next version's, at the pace
    the run went (the journal does not hold the time scale; what actions took says it)."""
    bars: list[Bar] = []
    for i, plan in enumerate(shift.plans):
        until = shift.plans[i + 1]["stamp"] if i + 1 < len(shift.plans) else math.inf
        for step in planned_steps(cell, plan["steps"]):
            start = plan["stamp"] + step["start"] * shift.pace
            if start >= until:
                continue
            ps = PlanStep(step["index"], str(step["action"]), tuple(step["args"]),
                          tuple(step["agents"]), float(step["cost"] or 0.0))
            for agent in step["agents"]:
                bars.append(Bar(agent, start, plan["stamp"] + step["end"] * shift.pace,
                                _label(ps), "planned",
                                f"plan v{plan.get('plan_version')} step {step['index']}: "
                                f"{describe(ps)}"))
    return bars


# -- the page ------------------------------------------------------------------------------

CSS = """
@page { size: A4 landscape; margin: 12mm; }
/* no ligatures: a run id or an agent name copied from the PDF must be the text itself */
body { font: 11px/1.35 "DejaVu Sans", sans-serif; color: #111827; margin: 0;
       font-variant-ligatures: none; }
h1 { font-size: 18px; margin: 0 0 4px; } h2 { font-size: 14px; margin: 14px 0 4px; }
.meta { color: #374151; margin-bottom: 8px; }
.figures { display: flex; flex-wrap: wrap; gap: 8px; }
.figure { border: 1px solid #d1d5db; border-radius: 4px; padding: 4px 10px; }
.figure b { display: block; font-size: 16px; }
table { border-collapse: collapse; width: 100%; page-break-inside: auto; }
tr { page-break-inside: avoid; }
th, td { text-align: left; border-bottom: 1px solid #e5e7eb; padding: 2px 6px; vertical-align: top; }
th { font-size: 10px; text-transform: uppercase; color: #4b5563; }
.none { color: #6b7280; font-style: italic; }
svg { display: block; margin: 4px 0 2px; page-break-inside: avoid; }
svg text { font: 9px "DejaVu Sans", sans-serif; font-variant-ligatures: none; }
.legend span { display: inline-block; width: 12px; height: 8px; margin: 0 3px 0 10px; }
"""
COLOURS = {"succeeded": ("#86efac", "#16a34a"), "failed": ("#fca5a5", "#dc2626"),
           "running": ("#93c5fd", "#2563eb"), "planned": ("#e0e7ff", "#6366f1")}


def html(shift: Shift) -> str:
    """The report as one self-contained HTML page."""
    e = _html.escape
    rate = shift.per_hour
    made = len(shift.parts)
    ended = ("unfinished: the journal ends without an end record" if shift.end_reason is None
             else f"{shift.end_reason}" + ("" if shift.goal_reached is None else
                                           "; goal reached" if shift.goal_reached and
                                           shift.end_reason != "goal reached" else
                                           "" if shift.goal_reached else "; goal NOT reached"))
    figures = [("parts made", f"{made} of {shift.units}"),
               ("parts per hour", f"{rate:.1f}" if rate is not None else "–"),
               ("per hour at the cell's own durations",
                f"{rate * shift.pace:.1f}" if rate is not None else "–"),
               ("actions", f"{sum(b.kind == 'succeeded' for b in shift.executed)} succeeded, "
                           f"{sum(b.kind == 'failed' for b in shift.executed)} failed"),
               ("plan versions", str(len(shift.plans))), ("replans", str(len(shift.replans))),
               ("run ended", ended)]
    parts = [
        "<!doctype html><html lang='en'><head><meta charset='utf-8'>",
        f"<title>Shift report {e(shift.cell)} {e(shift.run_id)}</title><style>{CSS}</style>",
        "</head><body>",
        f"<h1>Shift report: {e(shift.cell)}, run {e(shift.run_id)}</h1>",
        f"<div class='meta'>from {_when(shift.started)} to {_when(shift.ended)} "
        f"({_span(shift.ended - shift.started)}) on {e(shift.host)}</div>",
        "<div class='figures'>" + "".join(f"<div class='figure'>{e(k)}<b>{e(v)}</b></div>"
                                          for k, v in figures) + "</div>",
        "<h2>Parts made per hour</h2>",
        "<div class='meta'>by the clock; a rehearsal (run --time-scale) goes faster than the "
        f"cell's own durations: its actions took ×{shift.pace:g} of them</div>",
        _table(["hour", "parts"], [[h, str(n)] for h, n in shift.hours()]),
        "<h2>Plan and execution</h2>",
        "<div class='legend'>" + "".join(
            f"<span style='background:{COLOURS[k][0]};border:1px solid {COLOURS[k][1]}'></span>"
            f"{k}" for k in ("planned", "succeeded", "failed", "running")) +
        f" &nbsp; planned bars at the run's pace (×{shift.pace:g} of the cell's durations)</div>",
        *_gantt(shift),
        "<h2>Plan versions</h2>",
        _table(["adopted", "version", "trigger", "cost", "proof"],
               [[_clock(p["stamp"]), f"v{p.get('plan_version')}", p.get("trigger") or "",
                 _num(p.get("cost")), _proof(p)] for p in shift.plans]),
        "<h2>Replans and their causes</h2>",
        _table(["time", "trigger", "cause", "outcome", "cost before → after", "proof",
                "planned in"],
               [[_clock(r["stamp"]), r.get("trigger") or "", r.get("detail") or "",
                 (r.get("outcome") or "") + (f": {r['reason']}" if r.get("reason") else ""),
                 f"{_num(r.get('cost_before'))} → {_num(r.get('cost_after'))}", _proof(r),
                 f"{r['seconds']:.2f} s" if isinstance(r.get("seconds"), int | float) else ""]
                for r in shift.replans]),
        "<h2>Failures</h2>",
        _table(["time", "action", "what failed", "why"],
               [[_clock(f["stamp"]), f["action_id"] or "", f["what"], f["reason"]]
                for f in shift.failures]),
        "<h2>Bans (the retry policy)</h2>",
        _table(["banned", "agent, action, place", "why", "until", "lifted"],
               [[_clock(b["stamp"]), f"{b['agent']} {b['action']} at {b['place']}", b["reason"],
                 ban_until(b), "not lifted" if b["lifted"] is None else
                 f"{_clock(b['lifted']['stamp'])}: {b['lifted']['why']}"
                 + (f" by {b['lifted']['by']}" if b["lifted"]["by"] else "")]
                for b in shift.bans]),
        "<h2>Who confirmed what</h2>",
        _table(["time", "who", "confirmed", "how", "after the order"],
               [[_clock(c["stamp"]), c["agent"], c["what"], _how(c["evidence"]),
                 f"{c['evidence']['delay_s']:.1f} s"
                 if isinstance(c["evidence"].get("delay_s"), int | float) else ""]
                for c in shift.confirmations]),
        "<h2>Operators' controls</h2>",
        _table(["time", "control", "target", "by", "reason"],
               [[_clock(c["stamp"]), c.get("command") or "", c.get("target") or "",
                 c.get("by") or "", c.get("reason") or ""] for c in shift.controls]),
        f"<div class='meta'>Written {_when(time.time())} by shopfloor report from the run's "
        "journal.</div></body></html>",
    ]
    return "\n".join(parts)


def _gantt(shift: Shift) -> list[str]:
    """The Gantt as SVG lines of equal span: per agent an executed and a planned row."""
    bars = shift.executed + shift.planned
    if not bars:
        return ["<p class='none'>nothing was dispatched</p>"]
    agents = sorted({a for b in shift.executed for a in b.agent.split(",")} |
                    {b.agent for b in shift.planned})
    first = min(b.start for b in bars)
    last = max(min(b.end, shift.ended) for b in bars)
    span = max(LINE_S * shift.pace, (last - first) / MAX_LINES)
    width, label_w, row_h = 1000.0, 90.0, 13.0
    scale = (width - label_w) / span
    out = []
    for n in range(max(1, math.ceil((last - first) / span))):
        t0 = first + n * span
        rows = [(a, kind) for a in agents for kind in ("executed", "planned")]
        height = 14 + row_h * len(rows)
        svg = [f"<svg width='{width:.0f}' height='{height:.0f}' "
               f"xmlns='http://www.w3.org/2000/svg'>",
               f"<text x='0' y='10'>{_clock(t0)}</text>"]
        for k in range(0, 7):
            x = label_w + k * (width - label_w) / 6
            svg.append(f"<line x1='{x:.1f}' y1='12' x2='{x:.1f}' y2='{height:.0f}' "
                       "stroke='#e5e7eb'/>")
            digits = 0 if span >= 60 else 1 if span >= 6 else 2
            svg.append(f"<text x='{x + 2:.1f}' y='10'>+{k * span / 6:.{digits}f} s</text>")
        for i, (agent, kind) in enumerate(rows):
            y = 14 + i * row_h
            svg.append(f"<text x='0' y='{y + 9:.1f}'>{_html.escape(agent)}"
                       f"{' planned' if kind == 'planned' else ''}</text>")
            for b in (shift.planned if kind == "planned" else shift.executed):
                if agent not in b.agent.split(",") or b.end < t0 or b.start > t0 + span:
                    continue
                x0 = label_w + max(0.0, b.start - t0) * scale
                x1 = label_w + min(span, min(b.end, shift.ended) - t0) * scale
                fill, stroke = COLOURS[b.kind]
                dash = " stroke-dasharray='3,2'" if b.kind == "planned" else ""
                svg.append(f"<rect x='{x0:.1f}' y='{y + 1:.1f}' width='{max(x1 - x0, 1):.1f}' "
                           f"height='{row_h - 2:.0f}' fill='{fill}' stroke='{stroke}'{dash}>"
                           f"<title>{_html.escape(b.title)}</title></rect>")
                if (x1 - x0) > 5.5 * len(b.label) + 4:
                    svg.append(f"<text x='{x0 + 2:.1f}' y='{y + 9:.1f}'>"
                               f"{_html.escape(b.label)}</text>")
        svg.append("</svg>")
        out.append("".join(svg))
    return out


def _table(head: list[str], rows: list[list[str]]) -> str:
    if not rows:
        return "<p class='none'>none</p>"
    e = _html.escape
    return ("<table><tr>" + "".join(f"<th>{e(h)}</th>" for h in head) + "</tr>" +
            "".join("<tr>" + "".join(f"<td>{e(str(c))}</td>" for c in row) + "</tr>"
                    for row in rows) + "</table>")


def _how(evidence: dict[str, Any]) -> str:
    if not evidence:
        return "its status (no evidence recorded)"
    said = [str(evidence.get("channel") or "?")]
    if evidence.get("identity"):
        said.append(f"as {evidence['identity']}")
    if evidence.get("transcript"):
        said.append(f"heard \"{evidence['transcript']}\"")
    if isinstance(evidence.get("confidence"), int | float):
        said.append(f"confidence {evidence['confidence']:.2f}")
    return ", ".join(said)


def _proof(entry: dict[str, Any]) -> str:
    if entry.get("proven"):
        return "proven optimal"
    if entry.get("lower_bound") is not None:
        return f"lower bound {_num(entry['lower_bound'])}"
    return "no proof recorded" if "proven" in entry else ""


def _num(x: Any) -> str:
    return f"{x:.3f}" if isinstance(x, int | float) else "–"


def _clock(stamp: float) -> str:
    return time.strftime("%H:%M:%S", time.localtime(stamp)) + f".{int(stamp % 1 * 10)}"


def _when(stamp: float) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S %Z", time.localtime(stamp))


def _span(seconds: float) -> str:
    minutes, s = divmod(round(seconds), 60)
    return f"{minutes // 60} h {minutes % 60} min" if minutes >= 60 else \
        f"{minutes} min {s} s" if minutes else f"{seconds:.1f} s"


def print_pdf(page: Path, pdf: Path, chromium: str | None = None) -> None:
    """Print an HTML file to PDF with headless chromium (a fresh profile, no network)."""
    binary = chromium or shutil.which("chromium") or shutil.which("chromium-browser")
    if binary is None:
        raise ShopfloorError("--pdf needs chromium (Debian package chromium; "
                             "deploy/setup.sh installs it); --html works without it")
    with tempfile.TemporaryDirectory(prefix="shopfloor-pdf-") as profile:
        try:
            done = subprocess.run(
                [binary, *CHROMIUM_FLAGS, f"--user-data-dir={profile}",
                 f"--print-to-pdf={pdf.resolve()}", page.resolve().as_uri()],
                capture_output=True, text=True, timeout=PDF_TIMEOUT_S)
        except subprocess.TimeoutExpired as err:
            raise ShopfloorError(f"chromium did not print {page} within "
                                 f"{PDF_TIMEOUT_S:g} s") from err
    if done.returncode != 0 or not pdf.exists() or pdf.stat().st_size == 0:
        raise ShopfloorError(f"chromium could not print {page} to {pdf} (exit "
                             f"{done.returncode}): {done.stderr.strip()[-300:]}")
