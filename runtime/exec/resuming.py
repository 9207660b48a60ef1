"""After a restart: the run replayed from the journal is taken up, the agents' own records
fill what the journal lost (its tail), and the actions in flight are asked about."""

from __future__ import annotations

import time

from runtime.bus.messages import (
    ActionState,
    Query,
    Status,
    parse_action_id,
)
from runtime.exec import journal as J
from runtime.exec.screening import short
from runtime.planning.plan import PlanStep, describe


class Resuming:
    """The dispatcher's start after a restart."""

    def resume(self) -> None:
        """Take up a run replayed from its journal (the state given at construction): its
        refusal counts and the workers' evidence it holds; journal the `resume`, which sets
        aside what agents said of the actions in flight before the restart: they are to be
        asked again (`query_in_flight`)."""
        self._noise.restore(self._run.refused, self._run.security)
        self._finishes.restore(self._run.evidence)
        self.record(J.RESUME, {"run_id": self._run_id,
                               **{k: self._identity[k] for k in ("host", "pid")
                                  if k in self._identity}})

    def reconcile(self, timeout: float) -> None:
        """After a restart, before anything is dispatched: ask every agent what it has
        recorded of this run, and take up what the journal does not hold (a tail the disk
        lost, fsync'd dispatches included): a success is applied, a failure recorded, a
        step still running goes back into flight, and plan versions go on past any an agent
        has seen, so no action id is given twice. Each is journaled as its dispatch and its
        end, in the order the agents finished them."""
        self._recovering, self._answered = {}, set()
        asked = set(self._kb.cell.agents) - self._kb.lost
        for agent in sorted(asked):
            self._bus.publish(self._bus.keys.cmd(agent), Query(
                cell=self._bus.cell, agent=agent, run=self._run_id))
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not self._stop.is_set() and \
                not asked <= self._answered:
            self._on_tick()
            self._drain(timeout=0.05)
        if asked - self._answered:
            self._say(f"no full account of this run from {', '.join(sorted(asked - self._answered))}"
                      f" within {timeout:g} s: going on with what the journal and the others "
                      "say", "warning")
        found, self._recovering = self._recovering, None
        if found:
            self._take_up(found)

    def _on_execution(self, st: Status) -> None:
        """An agent's record of an action of this run, answering `reconcile`'s question;
        only one the journal does not know is of use."""
        aid = st.action_id or ""
        if self._recovering is not None and not aid and st.execution.get("run") == self._run_id:
            self._answered.add(st.agent)  # its account is complete
            return
        try:
            ours = parse_action_id(aid)[0] == self._run_id
        except ValueError:
            ours = False
        known = aid in self._run.dispatched and aid not in self._run.flights
        if self._recovering is None or known or not ours:
            return self._noise.ignored(J.STATUS, {"action_id": aid, "agent": st.agent,
                                                  "state": st.state, "ignored": True,
                                                  "recovered": False})
        if st.agent not in (st.execution or {}).get("agents", []):
            return self._impostor(st, f"{st.agent} answers for {aid} it took no part in")
        self._recovering.setdefault(aid, {})[st.agent] = st

    def _take_up(self, found: dict[str, dict[str, Status]]) -> None:
        def finished(statuses: dict[str, Status]) -> float:
            stamps = [s.execution.get("finished") for s in statuses.values() if s.execution]
            return max((t for t in stamps if isinstance(t, int | float)), default=float("inf"))

        ids = sorted(found, key=lambda a: finished(found[a]))
        versions = [parse_action_id(a)[1] for a in ids]
        if max(versions) > self._run.version:  # ids of those versions are spoken for
            self.record(J.PLAN, {"plan_version": max(versions), "trigger": "reconciled",
                                  "detail": f"{len(ids)} action(s) the journal had lost, as "
                                  "the agents recorded them", "cost": 0.0, "steps": []})
        for aid in ids:
            self._take_up_one(aid, found[aid])

    def _take_up_one(self, aid: str, statuses: dict[str, Status]) -> None:
        lead = next(iter(statuses.values()))
        e = lead.execution or {}
        _, version, index = parse_action_id(aid)
        step = PlanStep(index, str(e.get("action")), tuple(e.get("args", [])),
                        tuple(e.get("agents", [])), 0.0)
        states = {a: statuses[a].state if a in statuses else None for a in step.agents}
        flight = self._run.flights.get(aid)  # in flight when the journal ends: it knows it
        if flight is not None:
            step = flight.step
        succeeded = all(s == ActionState.SUCCEEDED for s in states.values())
        problem = None
        if succeeded and self._kb.unmet(step):
            problem = "it does not fit the journal's state"
        for st in statuses.values():
            if problem is None and succeeded and self._finishes.is_worker(st.agent):
                problem = self._finishes.recovered(st)
        if problem is not None:
            self._say(f"{aid} ({describe(step)}): its agents say it succeeded, but {problem}: "
                      "not taken up", "warning")
            return self._noise.refuse(f"recovered {aid}: {problem}", security=False,
                                      msg_type="status", action_id=aid)
        if flight is None:  # the agents record no cost: priced as the plan would have
            cost = self._kb.cost_of(step)
            self.record(J.DISPATCH, {"action_id": aid, "plan_version": version, "index": index,
                                      "action": step.action, "args": list(step.args),
                                      "agents": list(step.agents),
                                      "cost": 0.0 if cost is None else cost,
                                      "timeout": self._timeout(step), "recovered": True})
            flight = self._run.flights[aid]
        for st in statuses.values():  # what each said, as a live status would be journaled
            self.record(J.STATUS, {
                "action_id": aid, "agent": st.agent, "state": st.state,
                "reason": st.reason and short(st.reason), "plan_version": flight.plan_version,
                "ignored": False, "learned": st.learned, "progress": None, "recovered": True,
                **({"evidence": st.evidence} if self._finishes.is_worker(st.agent) and
                   st.evidence else {}),
                **({"interrupted": True} if st.interrupted else {})}, sync=False)
        if succeeded:
            self._finish(flight, ActionState.SUCCEEDED, "recovered from its agents' records")
        elif any(s == ActionState.FAILED for s in states.values()):
            self._finish(flight, ActionState.FAILED, "recovered from its agents' records: "
                         + "; ".join(s.reason or "failed" for s in statuses.values()))
        else:
            self._say(f"{aid} ({describe(step)}): still running, as its agents say: in flight")

    def query_in_flight(self, timeout: float) -> None:
        """After a restart: ask each agent about the actions the journal shows in flight
        (and those that timed out, whose success may have come meanwhile)."""
        for flight in self._run.flights.values():
            flight.requery = "after restart"  # what they said before was set aside on resume
            self._query(flight, flight.step.agents)
        for flight in self._run.timed_out.values():
            self._query(flight, [a for a in flight.step.agents
                                 if flight.states.get(a) != ActionState.SUCCEEDED])
        deadline = time.monotonic() + timeout
        while self._run.flights and time.monotonic() < deadline and not self._stop.is_set() and any(
                s is None for f in self._run.flights.values() for s in f.states.values()):
            self._on_tick()
            self._drain(timeout=0.05)
        for flight in list(self._run.flights.values()):
            if None in flight.states.values():
                self._finish(flight, ActionState.FAILED, "not known to its agent after restart")
