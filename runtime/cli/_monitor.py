"""What `shopfloor status` and `shopfloor watch` show of a running daemon.

`status` prints one snapshot of the daemon's state (the answer to its state query): the
run, the plan version and whether it is proven optimal, then one row per agent. `watch`
follows the daemon's event stream until the daemon ends: on a terminal it redraws a compact
panel in place (ANSI escapes, no curses), elsewhere it prints one line per event. It ends
on the daemon's `finished` event, or when the daemon's liveliness token disappears (Zenoh
withdraws it when the daemon's session dies, a `kill -9` included) or its state stops
answering, which it reports with its own exit code, `NoDaemonError.exit_code`.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any, TextIO

from runtime.bus.interface import Bus
from runtime.bus.messages import Event
from runtime.cell.model import ban_until
from runtime.errors import NoDaemonError
from runtime.logs import timestamp

POLL_S = 1.0  # between looks at the daemon's token and state
STALE_S = 10.0  # a daemon whose state query goes unanswered this long stopped answering
GONE_GRACE_S = 0.5  # after the token went: how long a `finished` event may still come
LAST_EVENTS = 8  # events the panel keeps on screen


# -- status ------------------------------------------------------------------------


def status_lines(state: dict[str, Any]) -> list[str]:
    """`shopfloor status` as text: the run, the plan, one row per agent, then what the
    daemon waits for, holds or refused."""
    who = state.get("daemon") or {}
    lines = [f"{state['cell']}: run {state.get('run_id')}, plan v{state['plan_version']}, "
             f"{state['done']}/{state['total']} actions done, cost so far "
             f"{state['cost_so_far']:.3f} (daemon on {who.get('host')}, pid {who.get('pid')}, "
             f"since {who.get('started')})"]
    plan = _plan_line(state)
    if plan:
        lines.append(plan)
    if state.get("paused"):
        lines.append("PAUSED: nothing new is dispatched until it is resumed")
    if state.get("cancelling"):
        lines.append("CANCELLING: the run ends once the actions in flight finish")
    table = agent_table(state)
    lines += table
    for order in state.get("orders") or []:
        lines.append(f"  order {_order_text(order)}")
    if not table:  # the agents' rows name their actions
        lines += [f"  running {r['action_id']}: {r['what']}" for r in state.get("running") or []]
    for agent, why in sorted((state.get("missing") or {}).items()):
        lines.append(f"  waiting for {agent}: {why}")
    for ban in state.get("bans") or []:
        lines.append(f"  banned {ban['agent']} {ban['action']} {ban['place']} ({ban['reason']}) "
                     f"{ban_until(ban)}: `shopfloor unban {state['cell']} {ban['agent']}` "
                     "lifts it")
    if state.get("no_plan"):
        lines.append(f"  NO PLAN: {state['no_plan']}")
    if state.get("held"):
        lines.append(f"  HOLD: journal cannot be written: {state['held']}")
    rejected = state.get("rejected") or {}
    if rejected.get("count"):
        lines.append(f"  refused {rejected['count']} message(s), {rejected['security']} of "
                     "them security events; the last:")
        for r in rejected["last"]:
            tag = "SECURITY " if r["security"] else ""
            lines.append(f"    {tag}{r['type'] or 'message'} {r['key'] or r['agent'] or ''}: "
                         f"{r['reason']}")
    return lines


def _plan_line(state: dict[str, Any]) -> str | None:
    """The current plan version: why it was made, its cost, proven optimal or its bound."""
    versions = state.get("plan_versions") or []
    if not versions:
        return None
    v = versions[-1]
    why = v.get("trigger") or "start"
    if v.get("detail"):
        why += f": {v['detail']}"
    text = f"plan v{v.get('version')} ({why})"
    if isinstance(v.get("cost"), int | float):
        text += f", cost {v['cost']:.3f}"
        if isinstance(v.get("cost_before"), int | float) and v.get("trigger") != "start":
            text += f" (was {v['cost_before']:.3f})"
    if v.get("proven"):
        text += ", proven optimal"
    elif isinstance(v.get("lower_bound"), int | float):
        text += f", not proven: lower bound {v['lower_bound']:.3f}"
    else:
        text += ", not proven"
    return text


def _order_text(order: Any) -> str:
    """`o1 open: 1/2 units achieved (2 finished_part at storage_3), by operator`."""
    if not isinstance(order, dict):
        return str(order)
    goal = order.get("goal")
    if isinstance(goal, list):
        goal = ", ".join(f"{g.get('count', 1)} {g.get('kind')} at {g.get('at')}"
                         if isinstance(g, dict) else str(g) for g in goal)
    text = f"{order.get('id')} {order.get('state')}: {order.get('achieved', 0)}/" \
           f"{order.get('units', 0)} units achieved ({goal})"
    if order.get("removed"):
        text += f", {order['removed']} removed"
    return text + (f", by {order['by']}" if order.get("by") else "")


AGENT_COLUMNS = ("agent", "state", "progress", "heartbeat", "service", "action")


def agent_table(state: dict[str, Any]) -> list[str]:
    """One row per agent: its state, progress, heartbeat age, whether it is in service, and
    its current action; empty when the daemon does not report agents."""
    agents = state.get("agents")
    if not isinstance(agents, dict) or not agents:
        return []
    rows = [AGENT_COLUMNS]
    for name, a in sorted(agents.items()):
        a = a if isinstance(a, dict) else {}
        action = a.get("action") or "-"
        if a.get("step"):
            action = f"{action}: {a['step']}"
        service = "in"
        if a.get("out_of_service"):
            why = a.get("out_of_service_reason")
            service = f"OUT ({why})" if why else "OUT"
        rows.append((name, str(a.get("state") or "-"), _progress(a.get("progress")),
                     _age(a.get("heartbeat_age")), service, action))
    widths = [max(len(r[i]) for r in rows) for i in range(len(AGENT_COLUMNS) - 1)]
    return ["  " + "  ".join(c.ljust(w) for c, w in zip(r, widths, strict=False)) + "  " + r[-1]
            for r in rows]


def _progress(value: Any) -> str:
    """A fraction (0..1) as a percentage; anything else as given."""
    if isinstance(value, int | float) and not isinstance(value, bool):
        return f"{100 * value:.0f}%" if value <= 1 else f"{value:.0f}%"
    return str(value) if value not in (None, "") else "-"


def _age(value: Any) -> str:
    if isinstance(value, int | float) and not isinstance(value, bool):
        return f"{value:.1f} s ago"
    return "never" if value is None else str(value)


# -- events ------------------------------------------------------------------------


def event_line(msg: Event) -> str:
    """One line for a daemon event; an event of an unknown kind (or shape) as its JSON."""
    try:
        return _event_text(msg.kind, msg.data)
    except (KeyError, TypeError, AttributeError, ValueError):
        return f"{msg.kind}: {json.dumps(msg.data)}"


def _event_text(kind: str, data: dict[str, Any]) -> str:
    match kind:
        case "dispatch":
            return f"-> {data['action_id']} {data['what']}"
        case "done":
            return f"<- {data['action_id']} {data['result']} {data['what']}"
        case "late":
            applied = "applied" if data["applied"] else f"NOT applied: {data['reason']}"
            return f"<- {data['action_id']} succeeded after its timeout ({applied}) {data['what']}"
        case "replan":
            text = f"replan ({data['trigger']}): {data['outcome']} {data['reason']}".rstrip()
            if isinstance(data.get("cost_after"), int | float):
                before = data.get("cost_before")
                text += (f"; cost {before:.3f} -> {data['cost_after']:.3f}"
                         if isinstance(before, int | float) else f"; cost {data['cost_after']:.3f}")
            if "proven" in data:
                bound = data.get("lower_bound")
                text += ", proven optimal" if data["proven"] else (
                    f", not proven (bound {bound:.3f})" if isinstance(bound, int | float)
                    else ", not proven")
            return text
        case "plan":
            proof = "proven optimal" if data.get("proven") else "not proven"
            return f"plan v{data['plan_version']} ({data['trigger']}): {data['steps']} steps, {proof}"
        case "proof":
            what = {"proven": "proven optimal",
                    "bound": f"not proven, lower bound {_num(data.get('lower_bound'))}",
                    "improved": f"a cheaper plan found ({_num(data.get('better_cost'))})",
                    "discarded": f"a cheaper plan ({_num(data.get('better_cost'))}) not "
                                 f"adoptable: {data.get('reason')}",
                    }.get(data["outcome"], f"{data['outcome']}: {data.get('reason')}")
            return f"plan v{data['plan_version']} (cost {_num(data.get('cost'))}): {what}"
        case "rejected" | "order_rejected":
            tag = "SECURITY " if data.get("security") else ""
            what = data.get("type") or "message"
            where = data.get("key") or data.get("agent") or ""
            return f"{tag}refused {what} {where}: {data['reason']}".replace("  ", " ")
        case "unreachable" | "lost":
            return f"{data['agent']} {kind}: no heartbeat for {data['silent_s']} s"
        case "back" | "reachable" | "restarted":
            return f"{data['agent']} {kind}"
        case "agent_out" | "agent_in":
            why = f": {data['reason']}" if data.get("reason") else ""
            return f"{data['agent']} {'out of' if kind == 'agent_out' else 'back in'} service{why}"
        case "paused" | "resumed":
            by = f" by {data['by']}" if data.get("by") else ""
            return f"{kind}{by}" + (f": {data['reason']}" if data.get("reason") else "")
        case "control":
            target = f" {data['target']}" if data.get("target") else ""
            verdict = "applied" if data["applied"] else f"refused: {data.get('reason')}"
            by = f" from {data['by']}" if data.get("by") else ""
            return f"control {data['command']}{target}{by}: {verdict}"
        case "failing":
            return f"{data['agent']} keeps failing: {data['cause']}"
        case "ban":
            return (f"banned {data['agent']} {data['action']} {data['place']} "
                    f"({data['reason']}) {ban_until(data)}")
        case "unban":
            by = f" by {data['by']}" if data.get("by") else ""
            return (f"ban lifted ({data['why']}){by}: "
                    + ", ".join(" ".join(p) for p in data["places"]))
        case "holding":
            who = ", ".join(f"{a} ({why})" for a, why in sorted(data["missing"].items()))
            return f"holding: no plan without {who}"
        case "journal_held":
            return f"HOLD: journal cannot be written: {data['error']}"
        case "journal_ok":
            return f"journal writable again after {data['held_s']} s"
        case "finished":
            return f"finished: {data['reason']}"
    return f"{kind}: {json.dumps(data)}"


def _num(value: Any) -> str:
    return f"{value:.3f}" if isinstance(value, int | float) else str(value)


def _clock(stamp: float) -> str:
    return time.strftime("%H:%M:%S", time.localtime(stamp))


def progress_text(state: dict[str, Any]) -> str:
    """`5/12 actions, plan v2, cost 8.100` (and PAUSED)."""
    text = (f"{state.get('done', 0)}/{state.get('total', 0)} actions, plan "
            f"v{state.get('plan_version', 0)}, cost {state.get('cost_so_far', 0.0):.3f}")
    return text + (", PAUSED" if state.get("paused") else "")


# -- the views of `watch` ----------------------------------------------------------


class LineView:
    """One line per event on `out` (`--json`: the event as a JSON object); a progress
    line on `err` whenever progress changed (never the same line twice)."""

    def __init__(self, out: TextIO, err: TextIO, as_json: bool = False) -> None:
        self.out, self.err, self.as_json = out, err, as_json
        self._progress: str | None = None

    def event(self, msg: Event) -> None:
        if self.as_json:
            line = json.dumps({"ts": timestamp(msg.stamp), "kind": msg.kind,
                               "plan_version": msg.plan_version, "data": msg.data})
        else:
            line = f"{_clock(msg.stamp)} [v{msg.plan_version}] {event_line(msg)}"
        print(line, file=self.out, flush=True)

    def state(self, state: dict[str, Any]) -> None:
        text = progress_text(state)
        if text != self._progress and not self.as_json:
            self._progress = text
            print(f"[progress] {text}", file=self.err, flush=True)

    def unanswered(self, seconds: float) -> None:
        """The state query went unanswered (the bus logs it)."""

    def close(self) -> None:
        pass


class PanelView:
    """A panel redrawn in place on a terminal: progress, one row per agent, the last
    events. Lines are cut to the terminal's width so that each takes one screen row and
    the cursor can go back over exactly the rows drawn."""

    def __init__(self, out: TextIO, cell: str, width: Callable[[], int]) -> None:
        self.out, self.cell, self._width = out, cell, width
        self._events: deque[str] = deque(maxlen=LAST_EVENTS)
        self._state: dict[str, Any] = {}
        self._silent_s = 0.0
        self._drawn = 0
        self._lock = threading.RLock()
        self.out.write("\x1b[?25l")  # no cursor blinking over the panel

    def event(self, msg: Event) -> None:
        self.note(f"{_clock(msg.stamp)} [v{msg.plan_version}] {event_line(msg)}")

    def state(self, state: dict[str, Any]) -> None:
        self._state, self._silent_s = state, 0.0
        self._draw()

    def unanswered(self, seconds: float) -> None:
        self._silent_s = seconds
        self._draw()

    def note(self, text: str) -> None:
        """A line among the last events that is not an event (a warning of this process)."""
        with self._lock:
            self._events.append(text)
            self._draw()

    def log_handler(self) -> logging.Handler:
        """Where this process's warnings go while the panel is up: among its last events
        (a line written on the terminal would tear the panel)."""
        panel = self

        class IntoPanel(logging.Handler):
            def emit(self, record: logging.LogRecord) -> None:
                panel.note(f"{_clock(record.created)} {record.levelname} {record.getMessage()}")

        return IntoPanel(logging.WARNING)

    def lines(self) -> list[str]:
        """The panel's rows, before cutting to the width."""
        s, width = self._state, self._width()
        if not s:
            return [f"{self.cell}: waiting for the daemon's state ...", "", *self._events]
        done, total = s.get("done", 0), s.get("total", 0)
        bar_w = max(10, min(40, width - 60))
        filled = round(bar_w * done / total) if total else 0
        who = s.get("daemon") or {}
        head = [f"{s['cell']}  run {s.get('run_id')}  daemon {who.get('host')} pid "
                f"{who.get('pid')}  {time.strftime('%H:%M:%S')}",
                f"[{'#' * filled}{'.' * (bar_w - filled)}] {progress_text(s)}"]
        plan = _plan_line(s)
        extra = [plan] if plan else []
        extra += [f"NO ANSWER from the daemon for {self._silent_s:.0f} s"] if self._silent_s else []
        extra += ["CANCELLING: the run ends once the actions in flight finish"] \
            if s.get("cancelling") else []
        extra += [f"NO PLAN: {s['no_plan']}"] if s.get("no_plan") else []
        extra += [f"HOLD: {s['held']}"] if s.get("held") else []
        extra += [f"waiting for {a}: {why}" for a, why in sorted((s.get("missing") or {}).items())]
        running = [f"  running {r['action_id']}: {r['what']}" for r in s.get("running") or []]
        agents = agent_table(s) or running
        return [*head, *extra, *agents, "last events:", *(f"  {e}" for e in self._events)]

    def _draw(self) -> None:
        with self._lock:  # warnings may come from the bus's threads
            width = max(20, self._width())
            rows = [line[:width - 1] for line in self.lines()]
            up = f"\x1b[{self._drawn}F" if self._drawn else ""
            self.out.write(up + "\x1b[J" + "".join(r + "\n" for r in rows))
            self.out.flush()
            self._drawn = len(rows)

    def close(self) -> None:
        self.out.write("\x1b[?25h")
        self.out.flush()


# -- following a daemon --------------------------------------------------------------


def follow(bus: Bus, events: queue.Queue, view: LineView | PanelView, *, seconds: float,
           timeout: float, stale: float = STALE_S) -> str:
    """Show the daemon's events and state on `view` until it ends; returns why `watch`
    ended (the daemon's reason, or the time being up). Raises ShopfloorError if no daemon
    is found within `timeout`, NoDaemonError if the daemon stops answering: its token gone, or
    its state query unanswered for `stale` seconds."""
    token, state = _find_daemon(bus, timeout)
    if state:
        view.state(state)
    answered = time.monotonic()
    end = answered + seconds
    next_look = answered + POLL_S
    while time.monotonic() < end:
        finished = _show_events(events, view, wait=min(0.25, max(0.0, end - time.monotonic())))
        if finished is not None:
            return finished
        now = time.monotonic()
        if now < next_look:
            continue
        next_look = now + POLL_S
        if token not in bus.live_tokens(bus.keys.daemons(), timeout=0.5):
            finished = _show_events(events, view, wait=GONE_GRACE_S)
            if finished is not None:
                return finished
            raise NoDaemonError(f"the daemon stopped answering: its liveliness token {token} is "
                             "gone (the process ended without finishing the run, or lost the bus)")
        state = bus.query_state(timeout=min(1.0, stale))
        silent = time.monotonic() - answered
        if state:
            answered = time.monotonic()
            view.state(state)
        elif silent >= stale:
            raise NoDaemonError(f"the daemon stopped answering: no answer to its state query for "
                             f"{silent:.0f} s (hung, or cut off the bus)")
        else:
            view.unanswered(silent)
    return f"--seconds {seconds:g} reached"


def _find_daemon(bus: Bus, timeout: float) -> tuple[str, dict[str, Any] | None]:
    """The daemon's token (and first state) within `timeout` seconds."""
    end = time.monotonic() + timeout
    while True:
        tokens = bus.live_tokens(bus.keys.daemons(), timeout=min(1.0, max(0.1, timeout)))
        if tokens:
            return sorted(tokens)[0], bus.query_state(timeout=1.0)
        if time.monotonic() >= end:
            raise NoDaemonError(f"no daemon runs cell {bus.cell} on this bus (none found "
                                 f"within {timeout:g} s)")
        time.sleep(0.2)


def _show_events(events: queue.Queue, view: LineView | PanelView, wait: float) -> str | None:
    """Show what arrived (waiting up to `wait` for the first); the run's end reason if the
    daemon announced it."""
    deadline = time.monotonic() + wait
    while True:
        try:
            msg = events.get(timeout=max(0.0, deadline - time.monotonic()))
        except queue.Empty:
            return None
        if isinstance(msg, Event):
            view.event(msg)
            if msg.kind == "finished":
                return str(msg.data.get("reason", "finished"))


def terminal_width(stream: TextIO = sys.stdout) -> int:
    """The terminal's columns (100 when it is not a terminal or does not say)."""
    try:
        return os.get_terminal_size(stream.fileno()).columns or 100
    except (OSError, ValueError):
        return 100
