"""Agent health as the dispatcher sees it: who is heard, who is silent, who keeps failing.

An agent whose heartbeats stop is first *unreachable*: its actions stay in flight and it
gets no new work, for `recovery_grace` seconds, because a router restart or a short network
cut looks exactly like this. Only past the grace is it *lost* and planned around. An agent
whose heartbeat sequence jumps (beats went missing) or that comes with a new boot id (its
process restarted) may have lost statuses: the dispatcher asks it about its actions. A
restart is told by the boot id, not by the counter: a new process may not have counted past
the old one yet, and a counter anyone with the key can reset. A heartbeat from a boot that
was already replaced, or going back in its own sequence, is stale and changes nothing.

An agent that fails gets new work only after a backoff (`retry.backoff`, doubling); failing
the same way more than `retry.attempts` times in a row makes it *failing*, and the
dispatcher takes it out of service until an operator puts it back (the cell's retry
policy, `runtime.cell.model.RetryPolicy`, per agent). A timed-out agent is *stuck* on that
action until it reports a final status for it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

from runtime.cell.model import Cell


class Change(StrEnum):
    """What a heartbeat, or its absence, revealed about an agent."""

    BACK = "back"  # it was lost
    REACHABLE = "reachable"  # it was unreachable, within the grace
    RESTARTED = "restarted"  # a new process: a new boot id
    STALE = "stale"  # from a replaced boot, or back in the sequence: not believed
    MISSED = "missed"  # its sequence skipped: beats (and maybe statuses) were lost
    UNREACHABLE = "unreachable"  # silent for heartbeat_timeout: in its grace
    LOST = "lost"  # silent past the grace


@dataclass
class _Agent:
    seen: float | None = None  # monotonic time of the last heartbeat
    seq: int = 0
    boot: str | None = None
    retired: set[str] = field(default_factory=set)  # boots a restart replaced
    silent_since: float | None = None  # set while unreachable
    lost: bool = False
    failures: int = 0  # in a row, with the same cause
    cause: str | None = None
    retry_at: float = 0.0
    failing: bool = False
    stuck_on: str | None = None  # the action id it timed out on


class Health:
    """Per-agent health for one cell; `lost` is the knowledge base's set, kept up to date."""

    def __init__(self, cell: Cell, lost: set[str]) -> None:
        e = cell.execution
        self.heartbeat_timeout, self.grace = e.heartbeat_timeout, e.recovery_grace
        self.retry = cell.retry
        self.lost = lost
        self._agents = {name: _Agent() for name in cell.agents}

    # -- heartbeats -----------------------------------------------------------------

    def heard(self, agent: str) -> bool:
        return self._agents[agent].seen is not None

    def beat(self, agent: str, seq: int, boot: str, now: float) -> Change | None:
        a = self._agents[agent]
        first, last = a.seen is None, a.seq
        restarted = not first and boot != a.boot
        if boot in a.retired or not restarted and not first and seq <= last:
            return Change.STALE
        if restarted:
            a.retired.add(a.boot or "")
        a.seen, a.seq, a.boot = now, seq, boot
        if a.lost:
            a.lost, a.silent_since = False, None
            self.lost.discard(agent)
            return Change.BACK
        if a.silent_since is not None:
            a.silent_since = None
            return Change.REACHABLE
        if first:
            return None
        if restarted:
            a.failing, a.failures, a.cause = False, 0, None  # a new process: a fresh start
            return Change.RESTARTED
        return Change.MISSED if seq > last + 1 else None

    def check(self, now: float) -> list[tuple[str, Change, float]]:
        """Agents that just became unreachable or lost, with the seconds they were silent."""
        found: list[tuple[str, Change, float]] = []
        for name, a in self._agents.items():
            if a.lost or a.seen is None:
                continue
            silent = now - a.seen
            if a.silent_since is None and silent > self.heartbeat_timeout:
                a.silent_since = now
                found.append((name, Change.UNREACHABLE, silent))
            elif a.silent_since is not None and now - a.silent_since > self.grace:
                a.lost, a.silent_since = True, None
                self.lost.add(name)
                found.append((name, Change.LOST, silent))
        return found

    def mark_lost(self, agent: str) -> None:
        self._agents[agent].lost = True
        self.lost.add(agent)

    def unreachable(self) -> list[str]:
        return [n for n, a in self._agents.items() if a.silent_since is not None]

    def heartbeat_age(self, agent: str, now: float) -> float | None:
        """Seconds since the agent's last heartbeat (None before the first)."""
        seen = self._agents[agent].seen
        return None if seen is None else now - seen

    def outage(self, agent: str, now: float) -> float:
        """How long an agent has been unreachable (0 when it is not)."""
        since = self._agents[agent].silent_since
        return 0.0 if since is None else now - since

    # -- failures -------------------------------------------------------------------

    def failed(self, agent: str, cause: str, now: float) -> float | None:
        """Count a failure; the seconds until the agent gets work again, or None when it
        has failed the same way too often and is now failing."""
        a, rule = self._agents[agent], self.retry.of(agent)
        a.failures = a.failures + 1 if cause == a.cause else 1
        a.cause = cause
        if a.failures > rule.attempts:
            a.failing = True
            return None
        delay = rule.backoff * 2 ** (a.failures - 1)
        a.retry_at = now + delay
        return delay

    def succeeded(self, agent: str) -> bool:
        """A success clears the count; True when the agent was failing until now."""
        a = self._agents[agent]
        was = a.failing
        a.failing, a.failures, a.cause, a.retry_at = False, 0, None, 0.0
        return was

    def failing(self) -> dict[str, str]:
        return {n: f"{a.cause} ({a.failures} times)" for n, a in self._agents.items()
                if a.failing}

    # -- timeouts -------------------------------------------------------------------

    def stick(self, agent: str, action_id: str) -> None:
        self._agents[agent].stuck_on = action_id

    def unstick(self, agent: str, action_id: str) -> None:
        """The agent gave its final answer for `action_id`: if it was stuck on it, it is free."""
        a = self._agents[agent]
        if a.stuck_on == action_id:
            a.stuck_on = None

    def stuck(self) -> dict[str, str]:
        return {n: a.stuck_on for n, a in self._agents.items() if a.stuck_on is not None}

    # -- what planning and dispatch may use -----------------------------------------

    def held_out(self) -> frozenset[str]:
        """Agents planning must do without besides the lost: stuck or failing ones."""
        return frozenset(n for n, a in self._agents.items() if a.stuck_on or a.failing)

    def ready(self, agent: str, now: float) -> bool:
        """May get a new command now."""
        a = self._agents[agent]
        return not (a.lost or a.failing or a.stuck_on or a.silent_since is not None
                    or now < a.retry_at)

    def missing(self, now: float) -> dict[str, str]:
        """Every agent the cell is waiting for, and why, for the holding line and status."""
        out: dict[str, str] = {}
        for name, a in self._agents.items():
            if a.lost:
                out[name] = "lost" if a.seen is None else f"lost: silent for {now - a.seen:.0f} s"
            elif a.silent_since is not None:
                out[name] = f"unreachable for {now - a.silent_since:.0f} s"
            elif a.failing:
                out[name] = f"failing: {a.cause} ({a.failures} times)"
            elif a.stuck_on:
                out[name] = f"stuck on {a.stuck_on} (timed out)"
        return out
