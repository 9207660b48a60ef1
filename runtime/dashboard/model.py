"""The live state model of one cell: the one source of the dashboard page and of /metrics.

A `CellView` is fed from the bus (the daemon's events and plans, the agents' statuses and
heartbeats, the daemon's state answers and its liveliness token; see
`runtime.dashboard.follower`) and holds what a supervisor looks at: the agents, every plan
version with its planned schedule, every action as executed, the replans, the orders, the
last journal events and whether the daemon is there at all.

Every change is handed to the listeners as a *delta* of the same shape as `snapshot()`,
encoded as JSON under the view's lock (so no later change can slip into it), holding only
what changed: dicts (`agents`, `plans`, `actions`, `replans`) merge by key, the list
`events` appends, everything else replaces. The page applies a snapshot and
then deltas with one merge function, so a delta reaches the browser as soon as the bus
message that caused it (no polling on the page).

The daemon's messages are read tolerantly: fields that an older daemon does not send are
absent from the view, never an error.
"""

from __future__ import annotations

import copy
import json
import math
import statistics
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from typing import Any

from runtime.bus.messages import (
    ACTION_ID,
    ActionState,
    Event,
    Heartbeat,
    Message,
    PlanUpdate,
    Status,
)
from runtime.cell.model import Cell, ban_until
from runtime.planning.task import Unit, achieved, bind_units

EVENTS_KEPT = 200  # journal events the page lists
# A daemon that keeps running for days must not grow the view without end: the oldest
# actions, replans and plan steps go first (the counters for /metrics stay whole).
ACTIONS_KEPT = 5000
REPLANS_KEPT = 500
PLANS_WITH_STEPS = 20
PACES_KEPT = 50  # recent actions the run's pace is taken from
RUNS_KEPT = 10  # earlier runs kept whole as read-only history (one daemon may run many)
# action durations (wall-clock s) for the /metrics histogram
DURATION_BUCKETS = (0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0)
Listener = Callable[[int, str], None]  # (revision, the delta as JSON)


class DaemonStatus:
    """What the page says about the daemon (plain words, shown as they are)."""

    WAITING = "waiting"  # never seen yet
    RUNNING = "running"
    NOT_ANSWERING = "not answering"  # its token is there but it answers no state query
    GONE = "gone"  # its token vanished: stopped, crashed or killed
    FINISHED = "finished"  # it said the run is over
    EXITED = "exited"  # it said the run is over, then left the bus: a calm end, not a loss


class CellView:
    """What the dashboard knows of one cell, updated from bus messages; thread-safe."""

    def __init__(self, cell: Cell, clock: Callable[[], float] = time.time) -> None:
        self.cell = cell
        self._clock = clock
        self._lock = threading.Lock()
        self._listeners: list[Listener] = []
        self._rev = 0
        self._daemon: dict[str, Any] = {"status": DaemonStatus.WAITING, "since": clock(),
                                        "detail": "no daemon seen yet"}
        self._history: deque[dict[str, Any]] = deque(maxlen=RUNS_KEPT)
        self._given_scale: float | None = None
        self._daemon_planning_s: float | None = None
        self._new_run()

    def _new_run(self) -> None:
        """Forget the run followed so far (kept in the history): a new run starts empty."""
        self._agents: dict[str, dict[str, Any]] = {
            name: {"name": name, "kind": str(a.kind), "state": "unknown", "action": None,
                   "what": None, "progress": None, "beat_at": None, "heartbeat_age": None,
                   "out_of_service": False, "location": a.at, "holding": None, "bans": []}
            for name, a in self.cell.agents.items()}
        self._plans: dict[int, dict[str, Any]] = {}
        self._actions: dict[str, dict[str, Any]] = {}
        self._replans: list[dict[str, Any]] = []
        self._events: deque[dict[str, Any]] = deque(maxlen=EVENTS_KEPT)
        self._run: dict[str, Any] = {"run_id": None, "plan_version": 0, "done": 0, "total": 0,
                                     "cost_so_far": 0.0, "parts_done": 0, "parts_total": 0,
                                     "cycle_time": None, "paused": False, "no_plan": None,
                                     "held": None, "finished": None, "goal": []}
        self._orders: list[dict[str, Any]] = []
        self._part_times: list[float] = []  # when each part was seen done
        self._first_dispatch: float | None = None
        self._shown_scale = 1.0  # the scale the last snapshot or delta said
        self._paces: deque[float] = deque(maxlen=PACES_KEPT)  # took / nominal, recent actions
        self._v1_heard: set[str] = set()  # how plan v1 of this run was heard (see _first_plan)
        # for /metrics: the run's own (a new run starts the counters again, as a restarted
        # exporter would; Prometheus reads a counter that went down as a reset)
        self.actions_by: Counter[tuple[str, str]] = Counter()  # (agent, result)
        self.replans_by: Counter[str] = Counter()  # trigger
        self._replan_seconds = 0.0
        self._daemon_planning_s = None
        self.durations: dict[str, list[int]] = {}  # action -> counts per bucket (+Inf last)
        self.duration_sums: Counter[str] = Counter()

    # -- listeners -------------------------------------------------------------------

    def listen(self, listener: Listener) -> Callable[[], None]:
        """Call `listener(revision, delta JSON)` on every change (under the view's lock, in
        order: it must only hand the delta on); returns the function that stops it."""
        with self._lock:
            self._listeners.append(listener)

        def stop() -> None:
            with self._lock:
                if listener in self._listeners:
                    self._listeners.remove(listener)

        return stop

    def _emit(self, delta: dict[str, Any]) -> None:
        """Hand a delta to the listeners (the lock is held)."""
        if not delta:
            return
        self._rev += 1
        delta.update(rev=self._rev, now=self._clock())
        text = json.dumps(delta)
        for listener in list(self._listeners):
            listener(self._rev, text)

    # -- bus input -------------------------------------------------------------------

    def apply(self, msg: Message) -> None:
        """One message from the bus: an event, a plan, a status or a heartbeat."""
        with self._lock:
            if isinstance(msg, Event):
                delta = self._on_event(msg)
            elif isinstance(msg, PlanUpdate):
                delta = self._on_plan(msg)
            elif isinstance(msg, Status):
                delta = self._on_status(msg)
            elif isinstance(msg, Heartbeat):
                delta = self._on_heartbeat(msg)
            else:
                return
            self._emit(delta)

    def apply_daemon(self, tokens: list[str]) -> None:
        """The daemon's liveliness tokens as just seen: there (running) or gone."""
        with self._lock:
            status, seen = self._daemon["status"], self._daemon.get("token")
            if tokens:
                self._daemon["token"] = tokens[0]
            # a finished run's daemon stays finished until it exits; another daemon (a
            # restart, a new run) has another token
            if tokens and (status in (DaemonStatus.WAITING, DaemonStatus.GONE,
                                      DaemonStatus.EXITED) or (
                    status == DaemonStatus.FINISHED and tokens[0] != seen)):
                self._set_daemon(DaemonStatus.RUNNING, f"daemon {tokens[0].rpartition('/')[2]}")
            elif not tokens and status in (DaemonStatus.RUNNING, DaemonStatus.NOT_ANSWERING):
                self._set_daemon(DaemonStatus.GONE, "the daemon's bus session ended: stopped, "
                                 "crashed or killed; nothing is being dispatched")
            elif not tokens and status == DaemonStatus.FINISHED:
                self._set_daemon(DaemonStatus.EXITED,
                                 self._daemon["detail"] + "; the daemon has exited")

    def apply_state(self, state: dict[str, Any] | None) -> None:
        """The daemon's answer to a state query (None: no answer in time)."""
        with self._lock:
            if state is None:
                if self._daemon["status"] == DaemonStatus.RUNNING:
                    self._set_daemon(DaemonStatus.NOT_ANSWERING,
                                     "the daemon is on the bus but answers no state query")
                return
            delta: dict[str, Any] = {}
            run_id = state.get("run_id")
            if isinstance(run_id, str):
                if run_id in self._past_ids():
                    return  # a late answer from a run already over
                if self._run["run_id"] not in (None, run_id):
                    self._start_run(run_id)
            if self._daemon["status"] in (DaemonStatus.NOT_ANSWERING, DaemonStatus.WAITING):
                self._set_daemon(DaemonStatus.RUNNING, "answering")
            who = state.get("daemon") if isinstance(state.get("daemon"), dict) else {}
            if who and self._daemon.get("host") != who.get("host"):
                self._daemon.update({k: who.get(k) for k in ("host", "pid", "started")})
                delta["daemon"] = dict(self._daemon)
            delta.update(self._run_from_state(state))
            delta.update(self._agents_from_state(state))
            if isinstance(state.get("orders"), list) and state["orders"] != self._orders:
                self._orders = state["orders"]
                delta["orders"] = self._orders
            plans = self._plans_from_state(state)
            if plans:
                delta["plans"] = plans
            if isinstance(state.get("planning_seconds"), int | float):
                self._daemon_planning_s = float(state["planning_seconds"])
            if isinstance(state.get("time_scale"), int | float):
                self._given_scale = float(state["time_scale"])
            self._emit(delta)

    # -- the view --------------------------------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        """Everything the page shows, as JSON data (the cell's layout included)."""
        with self._lock:
            return self._whole()

    def past_run(self, run_id: str) -> dict[str, Any] | None:
        """An earlier run as it was when the next one began (the snapshot's shape, with
        `past: true`), or None when it is not kept."""
        with self._lock:
            for run in self._history:
                if run["run"]["run_id"] == run_id:
                    return copy.deepcopy({**run, "layout": self._layout(), "now": self._clock(),
                                          "history": self._runs_list()})
        return None

    def _whole(self) -> dict[str, Any]:
        """The view as one JSON document (the lock is held)."""
        self._refresh_ages()
        return copy.deepcopy({
            "cell": self.cell.name, "description": self.cell.description, "rev": self._rev,
            "now": self._clock(), "layout": self._layout(), "past": False,
            "daemon": dict(self._daemon), "run": dict(self._run),
            "agents": {n: dict(a) for n, a in self._agents.items()},
            "plans": {str(v): p for v, p in self._plans.items()},
            "actions": {i: dict(a) for i, a in self._actions.items()},
            "replans": {str(i): r for i, r in enumerate(self._replans) if not r.get("dropped")},
            "events": list(self._events), "orders": list(self._orders),
            "scale": self._snapshot_scale(), "history": self._runs_list()})

    # -- runs ------------------------------------------------------------------------

    def _start_run(self, run_id: str | None) -> None:
        """Another run begins (a new run id, or a first plan once more): the run followed
        so far goes to the history, read-only, and every page gets the new, empty view
        whole (a `snapshot` delta), so nothing of one run is shown as another's."""
        if self._plans or self._actions or self._run["run_id"]:
            past = self._whole()
            del past["layout"], past["history"]
            over = self._run["finished"]
            past.update(past=True, ended=over["at"] if over else self._clock(), daemon={
                "status": DaemonStatus.EXITED if over else DaemonStatus.GONE,
                "since": over["at"] if over else self._clock(),
                "detail": over["said"] if over else "no end heard: the next run began"})
            self._history.append(past)
        self._new_run()
        self._run["run_id"] = run_id
        if self._daemon["status"] in (DaemonStatus.FINISHED, DaemonStatus.EXITED,
                                      DaemonStatus.GONE):
            self._daemon.update(status=DaemonStatus.RUNNING, detail="a new run",
                                since=self._clock())
        self._emit({"snapshot": self._whole()})

    def _past_ids(self) -> set[str]:
        return {r["run"]["run_id"] for r in self._history if r["run"]["run_id"]}

    def _runs_list(self) -> list[dict[str, Any]]:
        """The earlier runs kept, newest first: id, when it ended, how, parts done."""
        return [{"run_id": r["run"]["run_id"], "ended": r["ended"],
                 "outcome": r["daemon"]["detail"],
                 "goal_reached": (r["run"].get("finished") or {}).get("goal_reached"),
                 "parts": f"{r['run']['parts_done']}/{r['run']['parts_total']}"}
                for r in reversed(self._history)]

    def _same_run(self, aid: str, delta: dict[str, Any]) -> None:
        """An action id names its run: another run than the one followed starts anew."""
        m = ACTION_ID.fullmatch(aid)
        if m is None or m["run"] == self._run["run_id"] or m["run"] in self._past_ids():
            return
        if self._run["run_id"] is not None:
            self._start_run(m["run"])
        self._run["run_id"] = m["run"]
        delta["run"] = dict(self._run)

    def metrics(self) -> dict[str, Any]:
        """The counters /metrics exposes, read in one go."""
        with self._lock:
            self._refresh_ages()
            proven = Counter(_proven_label(p.get("proven")) for p in self._plans.values())
            beat = self.cell.execution.heartbeat_timeout
            return {
                "parts_done": self._run["parts_done"],
                "actions": dict(self.actions_by), "replans": dict(self.replans_by),
                "plan_versions": dict(proven),
                "planning_seconds": self._daemon_planning_s if self._daemon_planning_s
                is not None else self._replan_seconds,
                "durations": {a: (list(c), self.duration_sums[a])
                              for a, c in self.durations.items()},
                "heartbeat_age": {n: a["heartbeat_age"] for n, a in self._agents.items()
                                  if a["heartbeat_age"] is not None},
                "agents_up": sum(1 for a in self._agents.values() if self._up(a, beat)),
                "daemon_up": self._daemon["status"] in (DaemonStatus.RUNNING,
                                                        DaemonStatus.NOT_ANSWERING),
            }

    # -- events ----------------------------------------------------------------------

    def _on_event(self, ev: Event) -> dict[str, Any]:
        data = ev.data if isinstance(ev.data, dict) else {}
        delta: dict[str, Any] = {}
        # another run's event starts that run before anything of it is kept
        if ev.kind == "plan" and isinstance(data.get("plan_version", ev.plan_version), int):
            self._first_plan(data.get("plan_version", ev.plan_version), "event")
        elif ev.kind in ("dispatch", "done") and isinstance(data.get("action_id"), str):
            self._same_run(data["action_id"], delta)
        row = {"stamp": ev.stamp, "kind": ev.kind, "version": ev.plan_version, "data": data}
        self._events.append(row)
        delta["events"] = [row]
        handler = getattr(self, f"_event_{ev.kind}", None)
        if handler is not None:
            handler(ev, data, delta)
        if ev.kind not in ("finished",) and self._daemon["status"] in (
                DaemonStatus.WAITING, DaemonStatus.GONE, DaemonStatus.EXITED):
            self._set_daemon(DaemonStatus.RUNNING, "sending events", delta)
        return delta

    def _event_dispatch(self, ev: Event, data: dict, delta: dict) -> None:
        aid = data.get("action_id")
        if not isinstance(aid, str):
            return
        version, index = _version_step(aid, ev.plan_version, data.get("step"))
        step = self._step(version, index)
        action = {"id": aid, "version": version, "index": index, "what": data.get("what"),
                  "action": step.get("action"), "agents": step.get("agents", []),
                  "args": step.get("args", []),
                  "start": ev.stamp, "end": None, "result": "running", "reason": None,
                  "progress": None, "cost": step.get("cost")}
        self._actions[aid] = action
        _trim(self._actions, ACTIONS_KEPT)
        self._first_dispatch = self._first_dispatch or ev.stamp
        delta["actions"] = {aid: dict(action)}
        for agent in action["agents"]:
            if agent in self._agents:
                self._agents[agent].update(action=aid, what=action["what"], progress=0.0)
                self._agents[agent]["state"] = self._agent_state(agent)
                delta.setdefault("agents", {})[agent] = dict(self._agents[agent])

    def _event_done(self, ev: Event, data: dict, delta: dict) -> None:
        aid = data.get("action_id")
        if not isinstance(aid, str):
            return
        action = self._actions.get(aid)
        if action is None:  # dispatched before the dashboard started following
            version, index = _version_step(aid, data.get("action_version"), None)
            step = self._step(version, index)
            action = {"id": aid, "version": version, "index": index, "action": step.get("action"),
                      "args": step.get("args", []), "start": None, "progress": None, "cost": step.get("cost")}
            self._actions[aid] = action
        result = str(data.get("result") or "unknown")
        agents = data.get("agents") or action.get("agents") or []
        action.update(end=ev.stamp, result=result, reason=data.get("reason"),
                      what=data.get("what") or action.get("what"), agents=agents,
                      progress=1.0 if result == ActionState.SUCCEEDED else action.get("progress"))
        delta["actions"] = {aid: dict(action)}
        for agent in agents:
            self.actions_by[(agent, result)] += 1
        if action.get("start") is not None and action.get("action"):
            took = ev.stamp - action["start"]
            self._observe_duration(action["action"], took)
            nominal = self.cell.execution.durations.get(action["action"])
            if result == ActionState.SUCCEEDED and nominal:
                self._paces.append(took / nominal)
            scale = self._scale()
            if scale != self._shown_scale:  # the planned bars are redrawn at the new pace
                self._shown_scale = delta["scale"] = scale
        for agent in agents:
            a = self._agents.get(agent)
            if a is not None and a["action"] == aid:
                a.update(action=None, what=None, progress=None)
                a["state"] = self._agent_state(agent)
                delta.setdefault("agents", {})[agent] = dict(a)

    def _event_replan(self, ev: Event, data: dict, delta: dict) -> None:
        trigger = str(data.get("trigger") or "unknown")
        self.replans_by[trigger] += 1
        if isinstance(data.get("seconds"), int | float):
            self._replan_seconds += data["seconds"]
        marker = {"stamp": ev.stamp, "from_version": ev.plan_version, "trigger": trigger,
                  **{k: data.get(k) for k in ("detail", "outcome", "reason", "seconds", "events",
                                              "cost_before", "cost_after", "proven",
                                              "lower_bound")}}
        self._replans.append(marker)
        delta["replans"] = {str(len(self._replans) - 1): marker}
        if len(self._replans) > REPLANS_KEPT:  # marked as dropped, so indices stay
            self._replans[-REPLANS_KEPT - 1] = {"dropped": True}

    def _event_plan(self, ev: Event, data: dict, delta: dict) -> None:
        """A plan version's status: its trigger, cost before and after, proven or bound
        (sent when it is adopted, and again when a background search proves or betters it)."""
        version = data.get("plan_version", ev.plan_version)
        if not isinstance(version, int):
            return
        plan = self._plans.setdefault(version, {"version": version})
        plan.update({k: data[k] for k in ("trigger", "cost_before", "cost", "proven", "lower_bound")
                     if k in data})
        delta["plans"] = {str(version): plan}

    def _event_finished(self, ev: Event, data: dict, delta: dict) -> None:
        reached = data.get("goal_reached")
        reason = str(data.get("reason") or "the run is over")
        said = "" if reached is None or reason == ("goal reached" if reached else "") else (
            "; goal reached" if reached else "; goal NOT reached")
        self._run["finished"] = {"reason": reason, "goal_reached": reached, "at": ev.stamp,
                                 "said": f"finished: {reason}{said}"}
        delta["run"] = dict(self._run)
        self._set_daemon(DaemonStatus.FINISHED, self._run["finished"]["said"], delta)

    def _event_paused(self, ev: Event, data: dict, delta: dict) -> None:
        self._run["paused"] = True
        delta["run"] = dict(self._run)

    def _event_resumed(self, ev: Event, data: dict, delta: dict) -> None:
        self._run["paused"] = False
        delta["run"] = dict(self._run)

    def _event_agent_out(self, ev: Event, data: dict, delta: dict) -> None:
        self._service(data.get("agent") or data.get("target"), True, delta)

    def _event_agent_in(self, ev: Event, data: dict, delta: dict) -> None:
        self._service(data.get("agent") or data.get("target"), False, delta)

    def _event_lost(self, ev: Event, data: dict, delta: dict) -> None:
        self._health(data.get("agent"), "lost", delta)

    def _event_unreachable(self, ev: Event, data: dict, delta: dict) -> None:
        self._health(data.get("agent"), "unreachable", delta)

    def _event_failing(self, ev: Event, data: dict, delta: dict) -> None:
        self._health(data.get("agent"), "failing", delta)

    def _event_back(self, ev: Event, data: dict, delta: dict) -> None:
        self._health(data.get("agent"), None, delta)

    def _event_ban(self, ev: Event, data: dict, delta: dict) -> None:
        a = self._agents.get(data.get("agent")) if isinstance(data.get("agent"), str) else None
        if a is not None:
            a["bans"] = [b for b in a["bans"] if (b.get("action"), b.get("place")) != (
                data.get("action"), data.get("place"))] + [_with_until(data)]
            delta.setdefault("agents", {})[data["agent"]] = dict(a)

    def _event_unban(self, ev: Event, data: dict, delta: dict) -> None:
        for place in data.get("places") or []:
            a = self._agents.get(place[0]) if isinstance(place, list) and place else None
            if a is not None:
                a["bans"] = [b for b in a["bans"]
                             if [b.get("agent"), b.get("action"), b.get("place")] != place]
                delta.setdefault("agents", {})[place[0]] = dict(a)

    _event_reachable = _event_back
    _event_restarted = _event_back

    def _service(self, agent: Any, out: bool, delta: dict) -> None:
        a = self._agents.get(agent) if isinstance(agent, str) else None
        if a is not None:
            a["out_of_service"] = out
            a["state"] = self._agent_state(agent)
            delta.setdefault("agents", {})[agent] = dict(a)

    def _health(self, agent: Any, health: str | None, delta: dict) -> None:
        a = self._agents.get(agent) if isinstance(agent, str) else None
        if a is not None:
            a["health"] = health
            a["state"] = self._agent_state(agent)
            delta.setdefault("agents", {})[agent] = dict(a)

    def _first_plan(self, version: int, via: str) -> None:
        """A run makes plan v1 once, said on two keys (the plan, and its `plan` event): a v1
        heard again on the same key is another run's first plan (a resumed run goes on
        from its last version)."""
        if version != 1:
            return
        if via in self._v1_heard:
            self._start_run(None)
        self._v1_heard.add(via)

    # -- plans, statuses, heartbeats ---------------------------------------------------

    def _on_plan(self, msg: PlanUpdate) -> dict[str, Any]:
        version = msg.plan_version or 0
        self._first_plan(version, "plan")
        plan = self._plans.setdefault(version, {"version": version})
        plan.update(stamp=msg.stamp, cost=msg.cost, steps=planned_steps(self.cell, msg.steps))
        for old in sorted(self._plans)[:-PLANS_WITH_STEPS]:
            self._plans[old].pop("steps", None)
        delta: dict[str, Any] = {"plans": {str(version): plan}}
        last = len(self._replans) - 1
        if last >= 0 and self._replans[last].get("to_version") is None and version > 1:
            self._replans[last]["to_version"] = version  # the plan that replan made
            plan.setdefault("trigger", self._replans[last]["trigger"])
            plan.setdefault("detail", self._replans[last].get("detail"))
            delta["replans"] = {str(last): self._replans[last]}
        plan.setdefault("trigger", "start" if version == 1 else None)
        self._run["plan_version"] = max(self._run["plan_version"], version)
        delta["run"] = dict(self._run)
        self._fill_in(version, delta)
        return delta

    def _fill_in(self, version: int, delta: dict[str, Any]) -> None:
        """Actions of `version` seen before its plan (messages on two keys may arrive in
        either order) get their step's action, agents and arguments now."""
        for aid, action in self._actions.items():
            if action["version"] != version or action.get("action"):
                continue
            step = self._step(version, action["index"])
            if not step:
                continue
            action.update(action=step["action"], agents=action.get("agents") or step["agents"],
                          args=step["args"], cost=step["cost"])
            delta.setdefault("actions", {})[aid] = dict(action)
            if action["result"] != "running":
                continue
            for agent in action["agents"]:
                a = self._agents.get(agent)
                if a is not None and a["action"] is None:
                    a.update(action=aid, what=action.get("what"), progress=0.0)
                    a["state"] = self._agent_state(agent)
                    delta.setdefault("agents", {})[agent] = dict(a)

    def _on_status(self, st: Status) -> dict[str, Any]:
        a = self._agents.get(st.agent)
        if a is None:
            return {}
        delta: dict[str, Any] = {}
        if st.progress is not None and st.action_id and a["action"] in (None, st.action_id):
            a["progress"] = st.progress
            action = self._actions.get(st.action_id)
            if action is not None and action["result"] == "running":
                action["progress"] = st.progress
                delta["actions"] = {st.action_id: dict(action)}
        a["last_status"] = str(st.state)
        delta["agents"] = {st.agent: dict(a)}
        return delta

    def _on_heartbeat(self, hb: Heartbeat) -> dict[str, Any]:
        a = self._agents.get(hb.agent)
        if a is None:
            return {}
        first = a["beat_at"] is None
        a["beat_at"] = self._clock()
        a["heartbeat_age"] = 0.0
        if first or a["state"] == "unknown":
            a["state"] = self._agent_state(hb.agent)
            return {"agents": {hb.agent: dict(a)}}
        # Heartbeats come twice a second per agent: the page ages them itself from
        # `beat_at`, so only a beat that changes what is shown is sent on.
        return {}

    # -- state answers ---------------------------------------------------------------

    def _run_from_state(self, state: dict[str, Any]) -> dict[str, Any]:
        run = self._run
        before = dict(run)
        for key in ("run_id", "done", "total", "cost_so_far", "no_plan", "held", "goal"):
            if key in state:
                run[key] = state[key]
        if isinstance(state.get("paused"), bool):
            run["paused"] = state["paused"]
        planning = state.get("planning")
        if isinstance(planning, dict):
            run["planning"] = bool(planning.get("planning"))
        if isinstance(state.get("plan_version"), int):
            run["plan_version"] = max(run["plan_version"], state["plan_version"])
        self._count_parts(state)
        return {"run": dict(run)} if run != before else {}

    def _count_parts(self, state: dict[str, Any]) -> None:
        """Parts done: goal units reached in the daemon's state; the cycle time is the mean
        time between parts, from the first dispatch."""
        goal, atoms = state.get("goal"), state.get("state")
        if not isinstance(goal, list) or not isinstance(atoms, list):
            return
        try:
            units = [Unit(str(kind), str(at)) for kind, at in goal]
            facts = frozenset(tuple(a) for a in atoms)
            binding = bind_units(self.cell, facts, units)
        except (ValueError, TypeError, KeyError):
            return  # a state this cell file does not describe
        done = sum(1 for i, u in enumerate(units) if i in binding and achieved(facts, u, binding[i]))
        now = self._clock()
        while len(self._part_times) < done:
            self._part_times.append(now)
        del self._part_times[done:]
        self._run.update(parts_done=done, parts_total=len(units))
        if done and self._first_dispatch is not None:
            self._run["cycle_time"] = round((self._part_times[-1] - self._first_dispatch) / done, 3)
        for name, a in self._agents.items():
            where = next((f[2] for f in facts if f[0] == "agent-at" and f[1] == name), None)
            held = next((f[2] for f in facts if f[0] == "holding" and f[1] == name), None)
            a.update(location=where or a["location"], holding=held)

    def _agents_from_state(self, state: dict[str, Any]) -> dict[str, Any]:
        """Agent details from the state answer: lost and unreachable lists, and the
        per-agent entries where the daemon sends them."""
        changed: dict[str, Any] = {}
        given = state.get("agents") if isinstance(state.get("agents"), dict) else {}
        lost = set(state.get("lost") or ())
        unreachable = set(state.get("unreachable") or ())
        failing = set(state.get("failing") or ())
        bans = [b for b in state.get("bans") or [] if isinstance(b, dict)]
        for name, a in self._agents.items():
            before = dict(a)
            if "bans" in state:
                a["bans"] = [_with_until(b) for b in bans if b.get("agent") == name]
            entry = given.get(name) if isinstance(given.get(name), dict) else {}
            a["health"] = ("lost" if name in lost else "unreachable" if name in unreachable
                           else "failing" if name in failing else None)
            if isinstance(entry.get("out_of_service"), bool):
                a["out_of_service"] = entry["out_of_service"]
            if isinstance(entry.get("heartbeat_age"), int | float):
                a["daemon_heartbeat_age"] = entry["heartbeat_age"]
                if a["beat_at"] is None:  # no beats reach this session: take the daemon's
                    a["heartbeat_age"] = entry["heartbeat_age"]
            if isinstance(entry.get("progress"), int | float) and a["action"]:
                a["progress"] = entry["progress"]
            if isinstance(entry.get("state"), str):
                a["daemon_state"] = entry["state"].replace("_", " ")
            a["state"] = self._agent_state(name)
            if a != before:
                changed[name] = dict(a)
        return {"agents": changed} if changed else {}

    def _plans_from_state(self, state: dict[str, Any]) -> dict[str, Any]:
        """Plan versions as the daemon lists them ({version, trigger, detail, cost_before,
        cost, proven, lower_bound}), merged into the plans from the plan messages."""
        listed = state.get("plans") or state.get("plan_versions")
        if not isinstance(listed, list):
            return {}
        changed = {}
        for entry in listed:
            if not isinstance(entry, dict) or not isinstance(entry.get("version"), int):
                continue
            plan = self._plans.setdefault(entry["version"], {"version": entry["version"]})
            extra = {k: entry[k] for k in ("trigger", "detail", "cost_before", "cost", "proven",
                                           "lower_bound") if k in entry}
            if any(plan.get(k) != v for k, v in extra.items()):
                plan.update(extra)
                changed[str(entry["version"])] = plan
        return changed

    # -- helpers ---------------------------------------------------------------------

    def _set_daemon(self, status: str, detail: str, delta: dict | None = None) -> None:
        if self._daemon["status"] == status and self._daemon["detail"] == detail:
            return
        self._daemon.update(status=status, detail=detail, since=self._clock())
        if delta is not None:
            delta["daemon"] = dict(self._daemon)
        else:
            self._emit({"daemon": dict(self._daemon)})

    def _agent_state(self, name: str) -> str:
        a = self._agents[name]
        if a["out_of_service"]:
            return "out of service"
        if a.get("health"):
            return a["health"]
        if a["action"]:
            return "busy"
        if a.get("daemon_state") and a["daemon_state"] != "busy":  # "busy" is ours to say
            return a["daemon_state"]
        return "idle" if a["beat_at"] is not None or self._run["run_id"] else "unknown"

    def _up(self, agent: dict[str, Any], timeout: float) -> bool:
        """Beating now (heard here, else as the daemon says while it is there): an agent
        that stopped with the daemon is not up, though its age stays as it was then."""
        if agent["beat_at"] is not None:
            return self._clock() - agent["beat_at"] < timeout
        age = agent["heartbeat_age"]
        return age is not None and age < timeout and self._daemon["status"] in (
            DaemonStatus.RUNNING, DaemonStatus.NOT_ANSWERING)

    def _refresh_ages(self) -> None:
        """Ages now; once the daemon has left, an agent that beat no more since is aged
        at the daemon's leaving (its beats stopped with the run, they did not go stale)."""
        now = self._clock()
        left = self._daemon["since"] if self._daemon["status"] in (
            DaemonStatus.GONE, DaemonStatus.EXITED) else None
        for a in self._agents.values():
            if a["beat_at"] is not None:
                until = left if left is not None and a["beat_at"] <= left else now
                a["heartbeat_age"] = round(max(0.0, until - a["beat_at"]), 2)

    def _step(self, version: int | None, index: int | None) -> dict[str, Any]:
        plan = self._plans.get(version) if version is not None else None
        for step in (plan or {}).get("steps", []):
            if step["index"] == index:
                return step
        return {}

    def _observe_duration(self, action: str, seconds: float) -> None:
        counts = self.durations.setdefault(action, [0] * (len(DURATION_BUCKETS) + 1))
        for i, bound in enumerate((*DURATION_BUCKETS, math.inf)):
            if seconds <= bound:
                counts[i] += 1
        self.duration_sums[action] += seconds

    def _snapshot_scale(self) -> float:
        self._shown_scale = self._scale()
        return self._shown_scale

    def _scale(self) -> float:
        """Wall-clock seconds per nominal second of the cell's durations: the daemon's time
        scale where it says it, else the median of what finished actions took."""
        if self._given_scale is not None:
            return self._given_scale
        return round(statistics.median(self._paces), 4) if self._paces else 1.0

    def _layout(self) -> dict[str, Any]:
        """The cell map: locations, paths with their waypoints, each robot's range."""
        cell = self.cell
        return {
            "locations": {n: list(loc.position) for n, loc in cell.locations.items()},
            "paths": {n: {"ends": list(p.ends), "points": [list(q) for q in p.points]}
                      for n, p in cell.paths.items()},
            "robots": {n: {"base": list(a.base_position), "reach": a.reach}
                       for n, a in cell.agents.items() if a.is_robot},
            "durations": dict(cell.execution.durations),
            "kinds": cell.kinds(),  # what an order may ask for
            "heartbeat_timeout": cell.execution.heartbeat_timeout,
        }


def _with_until(ban: dict[str, Any]) -> dict[str, Any]:
    """A ban's record, and until when it holds, in the console's words."""
    return {**ban, "until_text": ban_until(ban)}


def _trim(table: dict, keep: int) -> None:
    """Drop the oldest entries of an insertion-ordered dict beyond `keep`."""
    while len(table) > keep:
        del table[next(iter(table))]


def _version_step(aid: str, version: Any, step: Any) -> tuple[int | None, int | None]:
    """Plan version and step index of an action id (the event's fields where given)."""
    m = ACTION_ID.fullmatch(aid)
    v = int(m["version"]) if m else (version if isinstance(version, int) else None)
    s = step if isinstance(step, int) else (int(m["index"]) if m else None)
    return v, s  # the id is authoritative for the action's own version


def planned_steps(cell: Cell, steps: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """A plan's steps with their planned start and end in nominal seconds from the plan's
    adoption: each starts when the steps it waits for (`after`) have ended."""
    ends: dict[int, float] = {}
    out = []
    for raw in steps:
        if not isinstance(raw, dict) or not isinstance(raw.get("index"), int):
            continue
        index = raw["index"]
        after = [i for i in raw.get("after") or [] if isinstance(i, int)]
        start = max((ends.get(i, 0.0) for i in after), default=0.0)
        duration = cell.execution.durations.get(str(raw.get("action")), 0.0)
        ends[index] = start + duration
        out.append({"index": index, "action": raw.get("action"), "agents": raw.get("agents", []),
                    "args": raw.get("args", []), "cost": raw.get("cost"), "after": after,
                    "start": start, "end": start + duration})
    return out


def _proven_label(proven: Any) -> str:
    return "unknown" if proven is None else ("yes" if proven else "no")
