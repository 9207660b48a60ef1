"""What agents say, and what their silence means: statuses (late ones too), heartbeats,
knowledge, timeouts and losses, and what a failure costs by the cell's retry policy (a ban,
a back-off; an interruption costs nothing).

Knowledge of one item is taken up at once, but at most every KNOWLEDGE_EVERY seconds: what
comes meanwhile is taken up together, its last word counting, as one record.
"""

from __future__ import annotations

import time

from runtime.bus.messages import (
    ActionState,
    ControlCommand,
    EventKind,
    Heartbeat,
    Knowledge,
    Status,
)
from runtime.cell.actions import ground
from runtime.exec import journal as J
from runtime.exec.finish import LATE_FINISH
from runtime.exec.health import Change
from runtime.exec.run_state import Flight, Place
from runtime.exec.screening import short
from runtime.planning.plan import PlanStep, cost_place, describe

KNOWLEDGE_EVERY = 0.25  # s: knowledge of one item is taken up at most this often


class AgentEvents:
    """The dispatcher's handling of agents' messages and of the clock."""

    def _impostor(self, msg: Status | Heartbeat | Knowledge, reason: str) -> None:
        self._noise.refuse(reason, security=True, msg_type=msg.type, agent=msg.agent,
                           action_id=msg.action_id)

    def _on_status(self, st: Status) -> None:
        aid = st.action_id or ""
        if st.agent not in self._kb.cell.agents:
            return self._impostor(st, f"status from {st.agent!r}, not an agent of the cell")
        if st.execution is not None:
            return self._on_execution(st)
        owners = self._run.dispatched.get(aid)
        if owners is not None and st.agent not in owners:
            return self._impostor(st, f"status for {aid} from {st.agent}, but it was "
                                      f"dispatched to {', '.join(owners)}")
        record = {"action_id": st.action_id, "agent": st.agent, "state": st.state,
                  "reason": st.reason and short(st.reason), "plan_version": st.plan_version,
                  **({"interrupted": True} if st.interrupted else {})}
        flight = self._run.flights.get(aid)
        if flight is None:
            late = self._run.timed_out.get(aid)
            if late is not None and st.plan_version == late.plan_version:
                self.record(J.STATUS, {**record, "ignored": False, "late": True,
                                        "learned": st.learned}, sync=False)
                return self._on_late(late, st)
        if flight is None or st.plan_version != flight.plan_version:
            return self._noise.ignored(J.STATUS, {**record, "ignored": True})
        refused = self._finishes.refusal(st)
        if refused is not None:
            self._say(f"{st.agent}'s finish of {aid} NOT taken: {refused}", "warning")
            return self._impostor(st, f"finish refused: {refused}")
        if self._finishes.delivered(st) is not None or st.state == ActionState.SUCCEEDED \
                and self._finishes.is_worker(st.agent):
            record["evidence"] = st.evidence  # checked: the order's delivery, or its finish
        self.record(J.STATUS, {**record, "ignored": False, "learned": st.learned,
                                "progress": st.progress}, sync=False)
        if st.state == ActionState.FAILED and st.interrupted:  # stopped, not failing: retry
            self._finish(flight, ActionState.FAILED, st.reason or "interrupted")
            self._want("interrupted", f"{describe(flight.step)} interrupted: {st.reason}")
        elif st.state == ActionState.FAILED:
            self._failed(flight, st.agent, st.reason or "failed")
        elif st.state == ActionState.UNKNOWN:  # the command never reached it: not its failure
            reason = " ".join(["not known to its agent", flight.requery]).strip()
            self._finish(flight, ActionState.FAILED, reason)
            self._want("failure", f"{describe(flight.step)}: {reason}")
        elif all(s == ActionState.SUCCEEDED for s in flight.states.values()):
            self._finish(flight, ActionState.SUCCEEDED)
            for agent in flight.step.agents:
                if self._health.succeeded(agent):
                    self._say(f"{agent} succeeded again: no longer held out")
                    self._want("agent_back", f"{agent} succeeded again", True)

    def _failed(self, flight: Flight, agent: str, reason: str) -> None:
        """An action failed: record it, avoid what failed, slow down a failing agent."""
        self._finish(flight, ActionState.FAILED, reason)
        self._ban(flight.step, agent, reason)
        self._backoff(agent, reason)
        self._want("failure", f"{describe(flight.step)} failed: {reason}")

    def _ban(self, step: PlanStep, agent: str, reason: str) -> None:
        """Keep plans off what failed, for as long as the agent's retry rule says."""
        rule, place = self._kb.cell.retry.of(agent), cost_place(step)
        until_done = None if rule.ban_actions is None else self._run.succeeded + rule.ban_actions
        until = None if rule.ban_seconds is None else round(time.time() + rule.ban_seconds, 3)
        self.record(J.BAN, {"agent": place[0], "action": place[1], "place": place[2],
                             "reason": short(reason), "until_done": until_done, "until": until},
                     sync=False)
        self._emit(EventKind.BAN, **self._run.bans[place].to_json())

    def _lift_bans(self, places: list[Place], why: str, by: str = "") -> None:
        """Lift bans (expired, or an operator's); the plan may use those places again."""
        if not places:
            return
        self.record(J.UNBAN, {"places": [list(p) for p in places], "why": short(why),
                               "by": short(by, 60)}, sync=False)
        what = ", ".join(" ".join(p) for p in places)
        self._emit(EventKind.UNBAN, places=[list(p) for p in places], why=short(why), by=short(by, 60))
        self._say(f"ban lifted ({why}): {what}")
        self._want("unban", f"ban lifted ({why}): {what}", True)

    def _expire_bans(self) -> None:
        done, now = self._run.succeeded, time.time()
        self._lift_bans([p for p, b in self._run.bans.items() if b.expired(done, now)],
                        "expired by the retry policy")

    def _backoff(self, agent: str, reason: str) -> None:
        """Slow down an agent that failed; one that keeps failing the same way goes out of
        service by the retry policy (journaled: a restart keeps it out), until an operator
        puts it back."""
        if self._health.failed(agent, reason, time.monotonic()) is not None:
            return
        cause = short(self._health.failing()[agent])
        self._emit(EventKind.FAILING, agent=agent, cause=cause)
        if agent in self._run.controls.out_of_service:
            return
        why = f"the retry policy: it keeps failing: {cause}"
        self.record(J.CONTROL, {"command": str(ControlCommand.AGENT_OUT), "target": agent,
                                 "reason": why, "by": "retry policy"})
        self._emit(EventKind.AGENT_OUT, agent=agent, reason=why, by="retry policy")
        self._say(f"{agent} keeps failing: {cause}; out of service until an operator puts "
                  f"it back (shopfloor service in {self._kb.cell.name} {agent})", "warning")
        self._want("agent_out", f"{agent} out of service by the retry policy")

    def _on_late(self, flight: Flight, st: Status) -> None:
        """A status for an action that timed out: its agent is free once it is final, and a
        success is applied (the work was done) when the state still allows it."""
        aid = flight.action_id
        if not st.final:
            self._health.stick(st.agent, aid)  # still at it (as its agent says after a restart)
            return
        self._health.unstick(st.agent, aid)
        if st.state == ActionState.FAILED:  # its status record ended its wait
            if not st.interrupted:
                self._backoff(st.agent, st.reason or "failed")
            self._say(f"{st.agent} answered {aid} after its timeout: failed", "warning")
            self._want("late_status", f"{st.agent} failed {aid} after its timeout")
            return
        if not all(s == ActionState.SUCCEEDED for s in flight.states.values()):
            return
        for agent in flight.step.agents:
            self._health.unstick(agent, aid)
            self._health.succeeded(agent)
        step = flight.step
        problem = self._late_conflict(step)
        self.record(J.LATE, {"action_id": aid, "applied": problem is None,
                              "reason": problem, "plan_version": flight.plan_version,
                              "action": step.action, "args": list(step.args),
                              "agents": list(step.agents), "cost": step.cost,
                              "learned": flight.learned}, sync=False)
        self._emit(EventKind.LATE, action_id=aid, what=describe(step), applied=problem is None,
                   reason=problem)
        if problem is not None:
            self._say(f"<- {aid} succeeded after its timeout, NOT applied: {problem}", "warning")
            self._want("late_status", f"{describe(step)} succeeded after its timeout")
            return
        self._say(f"<- {aid} succeeded after its timeout: applied")
        self._want("late_success", f"{describe(step)} succeeded after its timeout")

    def _late_conflict(self, step: PlanStep) -> str | None:
        """Why a late success cannot be applied now, or None: its preconditions must still
        hold, applying it must not take anything from an action in flight, and no worker
        took part (the plan went on without them, maybe with a robot in their place)."""
        if any(self._finishes.is_worker(agent) for agent in step.agents):
            return LATE_FINISH
        unmet = self._kb.unmet(step)
        if unmet:
            return "its preconditions no longer hold: " + ", ".join(" ".join(a) for a in unmet)
        after = ground(step.action, step.args).apply(self._kb.state)
        for f in self._run.flights.values():
            if self._kb.unmet(f.step, after):
                return f"it conflicts with {f.action_id} ({describe(f.step)}), in flight"
        return None

    def _finish(self, flight: Flight, result: ActionState, reason: str | None = None) -> None:
        reason = reason and short(reason)
        self.record(J.DONE, {"action_id": flight.action_id, "result": result,
                              "reason": reason, "plan_version": flight.plan_version,
                              "action": flight.step.action, "args": list(flight.step.args),
                              "agents": list(flight.step.agents), "cost": flight.step.cost,
                              "learned": flight.learned}, sync=False)
        if result == ActionState.SUCCEEDED:  # a ban may count successes down
            self._expire_bans()
        self._emit(EventKind.DONE, action_id=flight.action_id, result=result, reason=reason,
                   what=describe(flight.step), agents=list(flight.step.agents),
                   action_version=flight.plan_version)
        self._say(f"<- {flight.action_id} {result}{': ' + reason if reason else ''}",
                  "warning" if result == ActionState.FAILED else "info")

    def _on_heartbeat(self, hb: Heartbeat) -> None:
        agent = hb.agent
        if agent not in self._kb.cell.agents:
            return self._impostor(hb, f"heartbeat from {agent!r}, not an agent of the cell")
        now = time.monotonic()
        outage = self._health.outage(agent, now)
        change = self._health.beat(agent, hb.seq, hb.boot, now)
        if change == Change.STALE:
            return self._noise.refuse(f"stale heartbeat {hb.seq} (boot {short(hb.boot, 20)!r}): "
                                      "from a replaced process or back in its sequence",
                                      security=False, msg_type=hb.type, agent=agent)
        if change == Change.BACK:
            self._say(f"{agent} is back")
            self._emit(EventKind.BACK, agent=agent)
            self._want("agent_back", f"{agent} sends heartbeats again", self._no_plan is None)
        elif change == Change.REACHABLE:
            for flight in self._run.flights.values():
                if agent in flight.step.agents:
                    flight.deadline += outage  # the time it could not be heard is not its fault
            self._say(f"{agent} answers again after {outage:.1f} s: asking about its actions")
            self._emit(EventKind.REACHABLE, agent=agent, silent_s=round(outage, 1))
            self._requery(agent, "after it came back")
        elif change == Change.RESTARTED:
            self._say(f"{agent} restarted (heartbeat {hb.seq}): asking about its actions",
                      "warning")
            self._emit(EventKind.RESTARTED, agent=agent)
            self._requery(agent, "after its restart")
            self._want("agent_back", f"{agent} restarted", self._no_plan is None)
        elif change == Change.MISSED:
            self._requery(agent, "after missed heartbeats")

    def _on_knowledge(self, k: Knowledge) -> None:
        if k.agent not in self._kb.cell.agents:
            return self._impostor(k, f"knowledge for {k.agent!r}, not an agent of the cell")
        if k.item not in self._items:
            return self._noise.refuse(f"knowledge of {short(k.item, 60)!r}, an item no agent of "
                                      "the cell knows or requires", security=False,
                                      msg_type=k.type, agent=k.agent)
        key = (k.agent, k.item)
        if not self._knowledge:  # at once, unless taken up less than KNOWLEDGE_EVERY ago:
            self._knowledge_due = self._knowledge_taken + KNOWLEDGE_EVERY  # then together
        _, count = self._knowledge.pop(key, (k, 0))
        self._knowledge[key] = (k, count + 1)  # the last word counts

    def _take_knowledge(self) -> None:
        """What agents said they know within the last KNOWLEDGE_EVERY: one record per item
        that changed (its last word, and how many updates it sums), so a flood of updates
        is a few records a second; a change of what any cost depends on asks for a replan."""
        pending, self._knowledge = self._knowledge, {}
        self._knowledge_taken = time.monotonic()
        for (agent, item), (k, count) in pending.items():
            old = self._kb.values.get((agent, item))
            changed = k.known != (("knows", agent, item) in self._kb.state)
            data = {"agent": agent, "item": item, "known": k.known, "value": k.value,
                    "source": short(k.source, 120), **({"updates": count} if count > 1 else {})}
            if changed or (k.value is not None and k.value != old):
                self.record(J.KNOWLEDGE, data, sync=False)
            else:  # nothing new: a repeat, journaled within the budget for such
                self._noise.ignored(J.KNOWLEDGE, data)
            self._emit(EventKind.KNOWLEDGE, agent=agent, item=item, known=k.known, changed=changed,
                       updates=count)
            if changed and item in self._costed.get(agent, ()):
                verb = "learned" if k.known else "lost"
                self._want("knowledge", f"{agent} {verb} {item} ({data['source']})", True)

    def _check_time(self, now: float) -> None:
        unreachable = set(self._health.unreachable())
        for flight in list(self._run.flights.values()):
            if now <= flight.deadline or set(flight.step.agents) & unreachable:
                continue  # an unreachable agent's actions wait for it, through its grace
            if not flight.asked:  # its final status may have been lost: ask before giving up
                flight.asked, flight.deadline = True, now + self._hb_timeout
                self._query(flight, [a for a in flight.step.agents
                                     if flight.states.get(a) != ActionState.SUCCEEDED])
                continue
            self._time_out(flight)
        for agent, change, silent in self._health.check(now):
            mine = [f for f in self._run.flights.values() if agent in f.step.agents]
            if change == Change.UNREACHABLE:
                self._say(f"{agent} unreachable: no heartbeat for {silent:.1f} s; its "
                          f"{len(mine)} action(s) stay in flight for up to "
                          f"{self._health.grace:g} s", "warning")
                self._emit(EventKind.UNREACHABLE, agent=agent, silent_s=round(silent, 1))
                continue
            self._say(f"{agent} lost: no heartbeat for {silent:.1f} s", "warning")
            self._emit(EventKind.LOST, agent=agent, silent_s=round(silent, 1))
            for flight in mine:
                self._finish(flight, ActionState.FAILED, f"{agent} lost")
            self._want("agent_lost", f"no heartbeat from {agent} for {silent:.1f} s")
        self._expire_bans()
        self._noise.tick(now)

    def _time_out(self, flight: Flight) -> None:
        for agent in flight.step.agents:
            if flight.states.get(agent) != ActionState.SUCCEEDED:
                self._health.stick(agent, flight.action_id)
        self._finish(flight, ActionState.FAILED, "timeout")  # now waiting for a late status
        self._ban(flight.step, flight.step.agents[-1], "timeout")
        self._want("timeout", f"{describe(flight.step)} timed out")
