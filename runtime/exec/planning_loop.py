"""Planning while the floor runs: the quick plan adopted at once, the background search
that proves it or finds a better one, and adoption of a plan as a new version.

The loop never waits for a planner (`runtime.exec.anytime`): a plan being made is polled
between events, and replans asked for while one is made are answered together by the next.
Knowledge alone replans at most every KNOWLEDGE_REPLAN_EVERY seconds: the current plan stays
valid meanwhile and goes on being dispatched.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

from runtime.bus.messages import (
    ActionState,
    EventKind,
    PlanUpdate,
)
from runtime.cell.actions import ground
from runtime.errors import PlanningError
from runtime.exec import journal as J
from runtime.exec.anytime import Background, Problem, QuickJob
from runtime.exec.replan import ReplanOutcome, improvement, valid_from
from runtime.exec.screening import short
from runtime.planning.plan import PlanStep
from runtime.planning.schedule import precedence
from runtime.planning.solve import gap_closed
from runtime.planning.task import State

KNOWLEDGE_REPLAN_EVERY = 2.0  # s: at most one replan for knowledge alone this often


def _num(value: float | None) -> str:
    return "none" if value is None else f"{value:.3f}"


class PlanningLoop:
    """The dispatcher's planning: when to replan, what a plan decided, and adoption."""

    def first_plan(self) -> None:
        """Plan a new run, hearing agents and operators until the quick plan is adopted (or
        there is none). Unlike `replan`, nothing is journaled as a replan: there is no plan
        to replace."""
        self._wanted = []
        self._start_planning("start", "", keep_if_no_worse=False, events=0)
        self.await_plan()

    def replan(self, trigger: str, detail: str, *, keep_if_no_worse: bool = False,
               events: int = 1) -> None:
        """Plan the rest from the state the actions in flight will leave, and adopt the new
        plan, or keep the current one when `keep_if_no_worse` and it is no dearer. `events`
        counts the triggers it answers (they arrived together). Returns once decided."""
        self._wanted = []  # this plan accounts for every event so far
        self._start_planning(trigger, detail, keep_if_no_worse=keep_if_no_worse, events=events)
        self.await_plan()

    def await_plan(self) -> None:
        """Go on hearing agents and operators until the plan being made is decided."""
        while self._job is not None and not self._stop.is_set():
            self._cycle()

    def _start_planning(self, trigger: str, detail: str, *, keep_if_no_worse: bool,
                        events: int) -> None:
        """Start the quick plan for a trigger; a better plan being sought for the current
        version is moot now. Once the run is stopping, no planner starts."""
        self._cancel_background()
        if self._stop.is_set():
            return
        remaining = [self._run.steps[i] for i in self._run.pending] if trigger != "start" else None
        problem = Problem.of(self._kb, self._projected(), self._unavailable())
        # The quick budget is fixed: the planner is anytime and hands back the best valid
        # plan it has when the budget ends, so the floor never idles for a proof (the proof,
        # or a better plan, is the background's).
        quick = self._quick_limit
        # A replan on a running floor tries the relaxation's own plan first: proven in a
        # fraction of a second where it applies (the run's first plan keeps the makespan
        # tie-break of the unit-by-unit search).
        self._job = QuickJob(problem, remaining, planner=self._planner, quick=quick,
                             full=self._time_limit, keep_if_no_worse=keep_if_no_worse,
                             relaxation_first=trigger != "start")
        self._job_for = {"trigger": trigger, "detail": short(detail), "events": events,
                         "cost_before": round(sum(s.cost for s in remaining), 6)
                         if remaining and self._run.steps else None}

    def _want(self, trigger: str, detail: str, keep_if_no_worse: bool = False) -> None:
        """Ask for a replan once the events that arrived together are all applied."""
        self._wanted.append((trigger, detail, keep_if_no_worse))

    def _replan_if_wanted(self) -> None:
        if not self._wanted or self._job is not None:  # a plan being made: its turn first
            return
        if all(t == "knowledge" for t, _, _ in self._wanted) and \
                time.monotonic() < self._knowledge_replan + KNOWLEDGE_REPLAN_EVERY:
            return  # the current plan stays valid: dispatch it meanwhile, replan once later
        if any(t == "knowledge" for t, _, _ in self._wanted):
            self._knowledge_replan = time.monotonic()
        wanted = self._wanted
        self._wanted = []
        trigger, detail, _ = wanted[0]
        if len(wanted) > 1:
            others = sorted({t for t, _, _ in wanted[1:]})
            detail = f"{detail} (and {len(wanted) - 1} more: {', '.join(others)})"
        self._start_planning(trigger, detail, keep_if_no_worse=all(k for *_, k in wanted),
                             events=len(wanted))

    def _poll_planning(self) -> None:
        """Take up what the planners have found: the quick plan, or the background's for
        the current version."""
        job = self._job
        if job is not None and job.done:
            self._job = None
            self._decided(job)
        background = self._background
        if background is not None and background.done and not self._wanted:
            self._background = None
            self._judge(background)

    def _decided(self, job: QuickJob) -> None:
        """Journal and apply the quick plan's decision. A plan that no longer holds (the
        world changed while it was made) is superseded: the replan that follows accounts for
        the change."""
        d, meta = job.decision, self._job_for
        self._planning_seconds += d.seconds
        trigger, detail, outcome, reason = meta["trigger"], meta["detail"], d.outcome, d.reason
        steps: list[PlanStep] = []
        if outcome == ReplanOutcome.ADOPTED:
            try:
                steps = valid_from(self._kb, self._projected(), d.plan.steps,
                                   self._unavailable(), d.banned)
            except PlanningError as err:
                outcome, reason = ReplanOutcome.SUPERSEDED, f"the world changed meanwhile: {err}"
                if not self._wanted:
                    self._want("failure", "the plan made no longer holds")
        cost = round(sum(s.cost for s in steps), 6) if outcome == ReplanOutcome.ADOPTED else None
        proven = bool(d.plan and d.plan.optimal and outcome == ReplanOutcome.ADOPTED)
        bound = d.plan.lower_bound if d.plan and outcome == ReplanOutcome.ADOPTED else None
        if trigger != "start":
            status = {"cost_before": meta["cost_before"],
                      "cost_after": meta["cost_before"] if outcome == ReplanOutcome.KEPT else cost,
                      "proven": proven, "lower_bound": bound}
            self.record(J.REPLAN, {"trigger": trigger, "detail": detail,
                                    "events": meta["events"], "outcome": outcome,
                                    "reason": reason, "seconds": round(d.seconds, 4), **status})
            self._emit(EventKind.REPLAN, trigger=trigger, detail=detail, events=meta["events"],
                       outcome=outcome, reason=reason, seconds=round(d.seconds, 4), **status)
        if outcome == ReplanOutcome.KEPT:
            self._say(f"replan ({trigger}: {detail}): kept plan v{self._run.version}, {reason}")
            return
        if outcome == ReplanOutcome.SUPERSEDED:
            self._say(f"replan ({trigger}: {detail}): plan dropped, {reason}", "warning")
            return
        if outcome == ReplanOutcome.NO_PLAN:
            self._no_plan = reason  # the replan record cleared the plan (a first one had none)
            self._say(f"{'' if trigger == 'start' else f'replan ({trigger}: {detail}): '}"
                      f"NO PLAN: {reason}; holding", "warning")
            return
        self._no_plan = None
        self._adopt(steps, trigger, detail, cost, proven=proven, lower_bound=bound,
                    cost_before=meta["cost_before"])
        if not proven and job.budget < self._time_limit:
            self._start_background(dataclasses.replace(job.problem, banned=d.banned))
            self._say(f"plan v{self._run.version} not proven optimal (bound {_num(bound)}): "
                      f"searching on in the background for up to {self._time_limit:g} s")

    def _start_background(self, problem: Problem, restart: bool = False) -> None:
        """Search from `problem.state` with the full budget for the current version.
        `restart`: from the state now projected, after a better plan from the version's own
        start could not be used."""
        self._cancel_background()
        if self._stop.is_set():
            return
        self._background = Background(problem, planner=self._planner,
                                      time_limit=self._time_limit, plan_version=self._run.version)
        self._bg_for = {"banned": problem.banned, "restart": restart,
                        "before": self._dispatched_ids()}

    def _dispatched_ids(self) -> set[str]:
        """The action ids dispatched so far (a background search's start state has them)."""
        return set(self._run.flights) | {e.action_id for e in self._run.executed}

    def _judge(self, background: Background) -> None:
        """The background search from S0 is back: record what it proves about the current
        plan version, or adopt its better plan's remainder as a new version ("improved")."""
        out, version = background.outcome, background.plan_version
        if version != self._run.version or not self._run.versions:
            return  # a later plan replaced the one it worked for
        entry, restart, before = self._run.versions[-1], self._bg_for["restart"], self._bg_for["before"]
        if out.plan is None:
            self._record_proof(entry, "failed", out.seconds, reason=short(out.error),
                               restart=restart)
            return
        better = out.plan
        pending = [self._run.steps[i] for i in self._run.pending]
        bound = entry["lower_bound"]
        if not restart:  # a plan from the version's own start: its bound bounds the version
            bounds = [b for b in (entry["lower_bound"], better.lower_bound) if b is not None]
            bound = round(min(max(bounds), entry["cost"]), 6) if bounds else None
            if better.total_cost >= entry["cost"] - 1e-6:
                proven = gap_closed(entry["cost"], bound)
                self._record_proof(entry, "proven" if proven else "bound", out.seconds,
                                   better_cost=round(better.total_cost, 6), proven=proven,
                                   lower_bound=bound)
                return
        dispatched = [f.step for a, f in self._run.flights.items()
                      if f.plan_version == version and a not in before] + [
            e.step for e in self._run.executed if e.plan_version == version
            and e.status == ActionState.SUCCEEDED and e.action_id not in before]
        found = improvement(self._kb, self._projected(), better, dispatched, pending,
                            self._unavailable(), self._bg_for["banned"])
        if isinstance(found, str):
            self._record_proof(entry, "discarded", out.seconds, reason=found,
                               better_cost=round(better.total_cost, 6), restart=restart,
                               lower_bound=bound)
            if not restart and pending:  # once: search on from where the run stands now
                now = Problem.of(self._kb, self._projected(), self._unavailable())
                self._start_background(dataclasses.replace(now, banned=self._bg_for["banned"]),
                                       restart=True)
                self._say(f"plan v{version}: searching on from the state the run is in now")
            return
        self._record_proof(entry, "improved", out.seconds, better_cost=round(better.total_cost, 6),
                           restart=restart, lower_bound=bound)
        left = round(sum(s.cost for s in pending), 6)
        detail = (f"the background search found a plan of {better.total_cost:.3f} from the "
                  f"{'state of its restart' if restart else 'same start'} (this one "
                  f"{entry['cost']:.3f})")
        status = {"cost_before": left, "cost_after": round(found.cost, 6),
                  "proven": better.optimal, "lower_bound": found.lower_bound}
        self.record(J.REPLAN, {"trigger": "improved", "detail": detail, "events": 0,
                                "outcome": ReplanOutcome.ADOPTED, "reason": "",
                                "seconds": round(out.seconds, 4), **status})
        self._emit(EventKind.REPLAN, trigger="improved", detail=detail, events=0,
                   outcome=ReplanOutcome.ADOPTED, reason="", seconds=round(out.seconds, 4),
                   **status)
        self._adopt(found.steps, "improved", detail, round(found.cost, 6), proven=better.optimal,
                    lower_bound=found.lower_bound, cost_before=left)

    def _record_proof(self, entry: dict[str, Any], outcome: str, seconds: float, *,
                      reason: str = "", better_cost: float | None = None,
                      restart: bool = False, proven: bool | None = None,
                      lower_bound: float | None | object = ...) -> None:
        """Journal and announce what a background search found about a plan version
        (`restart`: a search from a later state, which proves nothing of the version);
        `proven` and `lower_bound` are the version's now (default: as they were)."""
        data = {"plan_version": entry["version"], "outcome": outcome,
                "proven": entry["proven"] if proven is None else proven,
                "lower_bound": entry["lower_bound"] if lower_bound is ... else lower_bound,
                "cost": entry["cost"], "better_cost": better_cost, "reason": reason,
                "seconds": round(seconds, 4), "restart": restart}
        self.record(J.PROOF, data)
        self._emit(EventKind.PROOF, **data)
        what = {"proven": "proven optimal", "bound": f"not proven, lower bound "
                f"{_num(entry['lower_bound'])}", "improved": f"a cheaper plan ({better_cost})",
                "discarded": f"a cheaper plan ({better_cost}) not adoptable: {reason}",
                "failed": f"no answer: {reason}"}[outcome]
        self._say(f"plan v{entry['version']} (cost {entry['cost']:.3f}): background search "
                  f"after {seconds:.1f} s: {what}")

    def _cancel_background(self) -> None:
        if self._background is not None:
            self._background.cancel()
            self._background = None
        self._bg_for = {}

    def _unavailable(self) -> frozenset[str]:
        """Agents planning must do without besides the lost: held out or out of service."""
        return self._health.held_out() | frozenset(self._run.controls.out_of_service)

    def _projected(self) -> State:
        """The state once every action in flight has succeeded."""
        state = self._kb.state
        for f in self._run.flights.values():
            state = ground(f.step.action, f.step.args).apply(state)
        return state

    def _adopt(self, steps: list[PlanStep], trigger: str, detail: str, cost: float, *,
               proven: bool = False, lower_bound: float | None = None,
               cost_before: float | None = None) -> None:
        after = {i: set(p) for i, p in precedence(steps).items()}
        # New steps wait for the in-flight steps they interfere with (same agent or atoms).
        flying = list(self._run.flights.values())
        waits: dict[int, list[str]] = {}
        if flying:
            carried = [PlanStep(-k - 1, f.step.action, f.step.args, f.step.agents, f.step.cost)
                       for k, f in enumerate(flying)]
            order = precedence(carried + steps)
            for s in steps:
                waits[s.index] = [flying[-i - 1].action_id for i in order[s.index] if i < 0]
                after[s.index] = {i for i in order[s.index] if i > 0}
        version = self._run.version + 1
        status = {"cost_before": cost_before, "cost": cost, "proven": proven,
                  "lower_bound": None if lower_bound is None else round(lower_bound, 6)}
        doc = [{"index": s.index, "action": s.action, "agents": list(s.agents),
                "args": list(s.args), "cost": s.cost, "after": sorted(after[s.index])}
               for s in steps]
        self.record(J.PLAN, {"plan_version": version, "trigger": trigger, "detail": detail,
                              **status, "steps": doc,
                              "waits": {str(i): w for i, w in waits.items() if w}})
        self._bus.publish(self._bus.keys.plan(), PlanUpdate(
            cell=self._bus.cell, plan_version=version, steps=doc, cost=cost))
        self._emit(EventKind.PLAN, plan_version=self._run.version, trigger=trigger, steps=len(steps),
                   **status)
        proof = "proven optimal" if proven else f"not proven (bound {_num(lower_bound)})"
        self._say(f"plan v{self._run.version} ({trigger}{': ' + detail if detail else ''}): "
                  f"{len(steps)} steps, cost {cost:.3f}, {proof}")
