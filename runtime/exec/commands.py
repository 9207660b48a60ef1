"""What a step of the plan leaves as: one command per participant (the lead acts, a guide
partners), with the details an adapter needs beyond the PDDL arguments, its duration as
scaled for the run and its timeout; and the queries that ask agents about them."""

from __future__ import annotations

from typing import Any

from runtime.bus.messages import (
    Command,
    Query,
    Role,
    action_id,
)
from runtime.cell.actions import NO_INFO, bindings
from runtime.exec import journal as J
from runtime.exec.knowledge import KnowledgeBase
from runtime.exec.run_state import Flight
from runtime.planning.plan import PlanStep

_DETAILS = {"?p": "part", "?k": "kind", "?h": "host", "?r": "result", "?l": "location",
            "?i": "info", "?g": "guide", "?w": "path", "?from": "from", "?to": "to"}


def command_details(kb: KnowledgeBase, step: PlanStep) -> dict[str, Any]:
    """What an adapter needs beyond the PDDL arguments: places, parts, waypoints, info."""
    b = bindings(step.action, step.args)
    details: dict[str, Any] = {key: b[var] for var, key in _DETAILS.items() if var in b}
    if details.get("info") == NO_INFO:
        details["info"] = None
    if "guide" in details:
        details["lead"] = b["?a"]
    if step.action == "move":
        path = kb.cell.paths[b["?w"]]
        # Only the points between the two locations: the adapter knows each location's own
        # approach pose, and the location points themselves lie on the table surface.
        inner = list(path.points[1:-1])
        points = inner if (b["?from"], b["?to"]) == path.ends else inner[::-1]
        details["waypoints"] = [list(p) for p in points]
    return details


class Commands:
    """The commands a step leaves as, and the queries about them."""

    def _busy(self) -> set[str]:
        return {a for f in self._run.flights.values() for a in f.step.agents}

    def _prepare(self, step: PlanStep) -> list[tuple[str, Command]]:
        """Record a step as in flight and build its commands (one per participant)."""
        aid = action_id(self._run_id, self._run.version, step.index)
        duration, timeout = self._duration(step), self._timeout(step)
        details = command_details(self._kb, step)
        roles = {step.agents[0]: Role.PARTNER, step.agents[1]: Role.LEAD} if \
            step.action == "cooperate" else {step.agents[0]: Role.LEAD}
        self.record(J.DISPATCH, {"action_id": aid, "plan_version": self._run.version,
                                  "index": step.index, "action": step.action,
                                  "args": list(step.args), "agents": list(step.agents),
                                  "cost": step.cost, "timeout": timeout}, sync=False)
        return [(self._bus.keys.cmd(agent), Command(
            cell=self._bus.cell, action_id=aid, plan_version=self._run.version, agent=agent,
            action=step.action, args=list(step.args), agents=list(step.agents), role=role,
            duration=duration, timeout=timeout, details=details)) for agent, role in roles.items()]

    def _duration(self, step: PlanStep) -> float:
        # The one place durations are scaled: an adapter runs a command's duration as given.
        return self._kb.cell.duration(step.action) * self._time_scale

    def _timeout(self, step: PlanStep) -> float:
        e = self._kb.cell.execution
        if any(self._finishes.is_worker(agent) for agent in step.agents):
            return e.human_timeout + self._hb_timeout  # a person's seconds
        return self._duration(step) * e.timeout_factor + self._hb_timeout

    def _query(self, flight: Flight, agents: list[str] | tuple[str, ...]) -> None:
        for agent in agents:
            self._bus.publish(self._bus.keys.cmd(agent), Query(
                cell=self._bus.cell, action_id=flight.action_id,
                plan_version=flight.plan_version, agent=agent))

    def _requery(self, agent: str, why: str) -> None:
        """Ask an agent about its actions in flight (and one it timed out on): statuses may
        have been lost while it could not be heard."""
        for flight in self._run.flights.values():
            if agent in flight.step.agents:
                flight.requery = why
                self._query(flight, [agent])
        stuck = self._health.stuck().get(agent)
        if stuck in self._run.timed_out:
            self._query(self._run.timed_out[stuck], [agent])
