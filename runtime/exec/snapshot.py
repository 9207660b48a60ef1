"""The daemon's state as `shopfloor status`, the dashboard and monitors read it."""

from __future__ import annotations

import threading
import time
from typing import Any

from runtime.bus.messages import ActionState
from runtime.exec.run_state import Flight
from runtime.planning.plan import describe

ASK_TIMEOUT = 0.5  # s a state query waits for the loop to answer it
LOOP_GONE = 0.2  # s without a drain, and the loop is taken to have stopped


class Asked:
    """A state query from another thread, queued for the loop that owns the state."""

    def __init__(self) -> None:
        self.done = threading.Event()
        self.answer: dict[str, Any] | None = None


class Snapshots:
    """The state answer, built from the dispatcher's fields on the thread that owns them."""

    _loop_thread: int | None = None  # the thread that last drained the events
    _drained_at = float("-inf")  # monotonic: when it last did

    def snapshot(self) -> dict[str, Any]:
        """The daemon's state as `shopfloor status` shows it. From another thread (a bus
        query) while the loop runs, the loop builds it between two events, so it is never
        read while it changes; when no loop runs (before its start, after its end) nothing
        changes it and it is read here at once."""
        if threading.get_ident() != self._loop_thread and \
                time.monotonic() - self._drained_at < LOOP_GONE:
            asked = Asked()
            self._events.put(asked)
            if asked.done.wait(ASK_TIMEOUT) and asked.answer is not None:
                return asked.answer
        return self._snapshot()

    def _snapshot(self) -> dict[str, Any]:
        done = [e for e in list(self._run.executed) if e.status == ActionState.SUCCEEDED]
        flights = list(self._run.flights.values())
        now = time.monotonic()
        return {"cell": self._kb.cell.name, "run_id": self._run_id, "daemon": self._identity,
                "plan_version": self._run.version,
                "done": len(done), "total": len(done) + len(flights) + len(self._run.pending),
                "cost_so_far": round(sum(e.step.cost for e in done), 6),
                "running": [{"action_id": f.action_id, "what": describe(f.step)}
                            for f in flights],
                "lost": sorted(self._kb.lost), "unreachable": sorted(self._health.unreachable()),
                "stuck": self._health.stuck(), "failing": self._health.failing(),
                "missing": self._missing(now), "no_plan": self._no_plan,
                "held": self._held, "rejected": self._noise.snapshot(),
                "goal": [[u.kind, u.at] for u in list(self._kb.goal)], "state": self._kb.atoms(),
                "agents": self._agents_snapshot(flights, now),
                "paused": self._run.controls.paused, "cancelling": self._run.controls.cancelled,
                "planning": self._planning_snapshot(now),
                "planning_seconds": round(self._planning_seconds, 4),
                "plan_versions": [dict(v) for v in list(self._run.versions)],
                "orders": self._run.controls.order_states(self._kb),
                "bans": [b.to_json() for b in list(self._run.bans.values())],
                "retry": self._kb.cell.retry.default.describe(),
                "controls": list(self._answers)}

    def _agents_snapshot(self, flights: list[Flight], now: float) -> dict[str, Any]:
        """Each agent: state (idle, busy, lost, unreachable, held_out, out_of_service), its
        action in flight, what it is, how far along (as its lead reported), how old its
        last heartbeat is, and whether it is out of service."""
        lost, unreachable = self._kb.lost, set(self._health.unreachable())
        held, out = self._health.held_out(), self._run.controls.out_of_service
        doing = {a: f for f in flights for a in f.step.agents}
        agents = {}
        for name in self._kb.cell.agents:
            flight = doing.get(name)
            state = "lost" if name in lost else "unreachable" if name in unreachable else \
                "busy" if flight else "out_of_service" if name in out else \
                "held_out" if name in held else "idle"
            age = self._health.heartbeat_age(name, now)
            agents[name] = {"state": state, "action": flight and flight.action_id,
                            "step": flight and describe(flight.step),
                            "progress": flight and flight.progress,
                            "heartbeat_age": None if age is None else round(age, 3),
                            "out_of_service": name in out,
                            "out_of_service_reason": out.get(name)}
        return agents

    def _planning_snapshot(self, now: float) -> dict[str, Any]:
        """What the planners are doing: a plan being made (nothing new leaves meanwhile),
        and a background search for the current version."""
        job, background = self._job, self._background
        return {"planning": job is not None, "trigger": self._job_for.get("trigger") if job
                else None,
                "background": None if background is None else {
                    "plan_version": background.plan_version,
                    "seconds": round(now - background.started, 1)}}

    def _missing(self, now: float) -> dict[str, str]:
        """Every agent the cell waits for, and why: the health's, and those out of service."""
        missing = self._health.missing(now)
        for agent, reason in self._run.controls.out_of_service.items():
            missing.setdefault(agent, "out of service" + (f": {reason}" if reason else ""))
        return missing
