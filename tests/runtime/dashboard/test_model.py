"""The live state model: bus messages in, the page's view and the metrics out.

Messages are built as the daemon and the agents send them and fed to the view directly;
the bus path is covered in test_server.py and the browser in test_browser.py.
"""

from __future__ import annotations

import json
import time

from prometheus_client.parser import text_string_to_metric_families

from runtime.bus.messages import ActionState, Event, Heartbeat, PlanUpdate, Status
from runtime.cell.loader import load_cell
from runtime.dashboard.metrics import exposition
from runtime.dashboard.model import CellView, DaemonStatus

CELL = load_cell("domains/paper_cell")
RUN = "r0123456789"


class Clock:
    """The view's clock, moved by the test."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def plan(version: int, stamp: float) -> PlanUpdate:
    steps = [{"index": 0, "action": "pick", "agents": ["robot1"],
              "args": ["robot1", "base_1", "base", "storage_1", "none"], "cost": 0.0, "after": []},
             {"index": 1, "action": "move", "agents": ["robot1"],
              "args": ["robot1", "base", "path_1", "storage_1", "workspace"], "cost": 1.5,
              "after": [0]}]
    return PlanUpdate(cell=CELL.name, plan_version=version, steps=steps, cost=1.5, stamp=stamp)


def event(kind: str, stamp: float, version: int = 1, **data) -> Event:
    return Event(cell=CELL.name, kind=kind, plan_version=version, data=data, stamp=stamp)


def test_a_run_seen_from_plan_to_replan():
    clock = Clock()
    view = CellView(CELL, clock)
    deltas: list[dict] = []
    view.listen(lambda rev, text: deltas.append(json.loads(text)))

    view.apply(plan(1, 1000.0))
    snap = view.snapshot()
    steps = snap["plans"]["1"]["steps"]
    # planned from the precedences and the cell's nominal durations (pick 3 s, move 6 s)
    assert [(s["start"], s["end"]) for s in steps] == [(0.0, 3.0), (3.0, 9.0)]

    aid = f"{RUN}-v1s0"
    view.apply(event("dispatch", 1000.5, action_id=aid, step=0, what="robot1 picks base_1"))
    assert deltas[-1]["actions"][aid]["result"] == "running"
    assert deltas[-1]["agents"]["robot1"]["state"] == "busy"
    assert deltas[-1]["agents"]["robot1"]["action"] == aid

    view.apply(Status(cell=CELL.name, agent="robot1", action_id=aid, state=ActionState.PROGRESS,
                      progress=0.5))
    assert deltas[-1]["actions"][aid]["progress"] == 0.5

    view.apply(event("done", 1000.8, action_id=aid, result="succeeded", reason=None,
                     what="robot1 picks base_1", agents=["robot1"], action_version=1))
    done = view.snapshot()
    assert done["actions"][aid]["end"] == 1000.8 and done["agents"]["robot1"]["state"] != "busy"
    assert done["scale"] == round(0.3 / 3.0, 4)  # the run goes at a tenth of nominal time
    assert deltas[-1]["scale"] == done["scale"]  # and the page is told at once

    failed = f"{RUN}-v1s1"
    view.apply(event("dispatch", 1001.0, action_id=failed, step=1, what="robot1 moves"))
    view.apply(event("done", 1001.2, action_id=failed, result="failed", reason="injected failure",
                     what="robot1 moves", agents=["robot1"], action_version=1))
    view.apply(event("replan", 1001.3, trigger="failure", detail="robot1 moves failed",
                     outcome="adopted", reason="", seconds=0.25, cost_before=1.5, cost_after=2.0,
                     proven=True, lower_bound=2.0))
    view.apply(plan(2, 1001.4))
    snap = view.snapshot()
    (marker,) = snap["replans"].values()
    assert (marker["trigger"], marker["to_version"], marker["cost_before"], marker["cost_after"],
            marker["proven"]) == ("failure", 2, 1.5, 2.0, True)
    assert snap["plans"]["2"]["trigger"] == "failure"
    assert deltas[-1]["replans"]["0"]["to_version"] == 2  # the page learns it with the plan
    assert [e["kind"] for e in snap["events"]] == ["dispatch", "done", "dispatch", "done", "replan"]
    # every delta is newer than the one before
    assert [d["rev"] for d in deltas] == sorted({d["rev"] for d in deltas})

    metrics = {(s.name, tuple(sorted(s.labels.items()))): s.value
               for m in text_string_to_metric_families(exposition([view]).decode())
               for s in m.samples}
    cell = ("cell", CELL.name)
    assert metrics[("shopfloor_actions_total", (("agent", "robot1"), cell, ("status", "succeeded")))] == 1
    assert metrics[("shopfloor_actions_total", (("agent", "robot1"), cell, ("status", "failed")))] == 1
    assert metrics[("shopfloor_replans_total", (cell, ("trigger", "failure")))] == 1
    assert metrics[("shopfloor_planning_seconds_total", (cell,))] == 0.25
    assert metrics[("shopfloor_action_duration_seconds_count", (("action", "pick"), cell))] == 1


def test_parts_done_and_positions_come_from_the_state_answer():
    clock = Clock()
    view = CellView(CELL, clock)
    view.apply(event("dispatch", 1000.0, action_id=f"{RUN}-v1s0", step=0, what="x"))
    goal = [["finished_part", "storage_3"], ["finished_part", "storage_3"]]
    atoms = [["agent-at", "worker", "storage_3"], ["agent-at", "robot1", "workspace"],
             ["holding", "robot1", "base_2"],
             ["at", "base_1", "storage_3"], ["kind", "base_1", "finished_part"],
             ["at", "base_2", "workspace"], ["kind", "base_2", "base"]]
    clock.now = 1010.0
    view.apply_daemon([f"shopfloor/{CELL.name}/daemon/host-1"])
    view.apply_state({"cell": CELL.name, "run_id": RUN, "plan_version": 1, "done": 9,
                      "total": 18, "cost_so_far": 12.0, "goal": goal, "state": atoms,
                      "lost": [], "unreachable": ["robot2"], "failing": {},
                      "agents": {"worker": {"out_of_service": True, "heartbeat_age": 0.4}}})
    snap = view.snapshot()
    assert (snap["run"]["parts_done"], snap["run"]["parts_total"]) == (1, 2)
    assert snap["run"]["cycle_time"] == 10.0  # one part in the 10 s since the first dispatch
    assert snap["agents"]["robot1"]["location"] == "workspace"
    assert snap["agents"]["robot1"]["holding"] == "base_2"
    assert snap["agents"]["robot2"]["state"] == "unreachable"
    assert snap["agents"]["worker"]["state"] == "out of service"
    assert snap["agents"]["worker"]["heartbeat_age"] == 0.4  # the daemon's, none heard here
    assert snap["daemon"]["status"] == DaemonStatus.RUNNING


def test_the_daemon_going_away_is_said_plainly():
    clock = Clock()
    view = CellView(CELL, clock)
    assert view.snapshot()["daemon"]["status"] == DaemonStatus.WAITING
    view.apply_daemon(["shopfloor/paper_cell/daemon/host-1"])
    view.apply_state(None)  # its token is there, its answers are not
    assert view.snapshot()["daemon"]["status"] == DaemonStatus.NOT_ANSWERING
    clock.now = 1005.0
    view.apply_daemon([])
    gone = view.snapshot()["daemon"]
    assert gone["status"] == DaemonStatus.GONE and gone["since"] == 1005.0
    assert "nothing is being dispatched" in gone["detail"]
    view.apply_daemon(["shopfloor/paper_cell/daemon/host-2"])  # a restarted daemon
    assert view.snapshot()["daemon"]["status"] == DaemonStatus.RUNNING
    view.apply(event("finished", 1006.0, reason="goal reached", goal_reached=True))
    assert view.snapshot()["daemon"]["status"] == DaemonStatus.FINISHED
    view.apply_daemon(["shopfloor/paper_cell/daemon/host-2"])  # still closing down
    assert view.snapshot()["daemon"]["status"] == DaemonStatus.FINISHED
    view.apply_daemon([])
    assert view.snapshot()["daemon"]["detail"].endswith("the daemon has exited")


def test_heartbeats_count_agents_up_and_are_not_sent_on_each_beat():
    clock = Clock()
    view = CellView(CELL, clock)
    deltas: list[str] = []
    view.listen(lambda rev, text: deltas.append(text))
    for agent in CELL.agents:
        view.apply(Heartbeat(cell=CELL.name, agent=agent, seq=1))
    sent = len(deltas)
    view.apply(Heartbeat(cell=CELL.name, agent="robot1", seq=2))
    assert len(deltas) == sent  # an ordinary beat changes nothing shown: the page ages it
    clock.now += 5.0  # past the 3 s heartbeat timeout for all ...
    view.apply(Heartbeat(cell=CELL.name, agent="robot1", seq=3))  # ... but robot1
    assert view.metrics()["agents_up"] == 1
    assert view.metrics()["heartbeat_age"]["robot2"] == 5.0


def test_a_long_run_keeps_the_view_bounded():
    from runtime.dashboard.model import ACTIONS_KEPT

    clock = Clock()
    view = CellView(CELL, clock)
    view.apply(plan(1, 1000.0))
    for i in range(ACTIONS_KEPT + 10):
        aid = f"{RUN}-v1s{i}"
        view.apply(event("dispatch", 1000.0 + i, action_id=aid, step=0, what="x"))
        view.apply(event("done", 1000.5 + i, action_id=aid, result="succeeded", reason=None,
                         what="x", agents=["robot1"], action_version=1))
    snap = view.snapshot()
    assert len(snap["actions"]) == ACTIONS_KEPT and f"{RUN}-v1s0" not in snap["actions"]
    assert view.metrics()["actions"][("robot1", "succeeded")] == ACTIONS_KEPT + 10


def test_an_action_seen_before_its_plan_is_filled_in_when_the_plan_comes():
    view = CellView(CELL, Clock())
    aid = f"{RUN}-v1s1"
    view.apply(event("dispatch", 1000.0, action_id=aid, step=1, what="robot1 moves"))
    assert view.snapshot()["actions"][aid]["action"] is None
    view.apply(plan(1, 999.9))
    action = view.snapshot()["actions"][aid]
    assert (action["action"], action["agents"]) == ("move", ["robot1"])
    assert view.snapshot()["agents"]["robot1"]["state"] == "busy"


def state_of(run_id: str, version: int = 1) -> dict:
    return {"cell": CELL.name, "run_id": run_id, "plan_version": version, "done": 1, "total": 2,
            "goal": [["finished_part", "storage_3"]],
            "state": [["at", "base_1", "storage_3"], ["kind", "base_1", "finished_part"]]}


def test_runs_one_after_another_are_kept_apart_and_earlier_ones_kept_as_history():
    clock = Clock()
    view = CellView(CELL, clock)
    deltas: list[dict] = []
    view.listen(lambda rev, text: deltas.append(json.loads(text)))
    first, second = "r00000000a1", "r00000000b2"
    view.apply_daemon([f"shopfloor/{CELL.name}/daemon/host-1"])
    view.apply(plan(1, 1000.0))
    view.apply(event("plan", 1000.0, plan_version=1, trigger="start", cost=1.5, proven=True))
    view.apply_state(state_of(first))
    view.apply(Heartbeat(cell=CELL.name, agent="robot1", seq=1))
    view.apply(event("dispatch", 1001.0, action_id=f"{first}-v1s0", step=0, what="robot1 picks"))
    view.apply(event("done", 1001.5, action_id=f"{first}-v1s0", result="failed", agents=["robot1"],
                     reason="injected failure", what="robot1 picks", action_version=1))
    view.apply(event("replan", 1001.6, trigger="failure", detail="x", outcome="adopted"))
    view.apply(plan(2, 1001.7))
    view.apply(event("plan", 1001.7, 2, plan_version=2, trigger="failure", cost=2.0))
    clock.now = 1010.0
    view.apply(event("finished", 1010.0, 2, reason="goal reached", goal_reached=True))
    assert view.snapshot()["daemon"]["detail"] == "finished: goal reached"  # said once
    clock.now = 1011.0
    view.apply_daemon([])  # it exited: a calm end, and the heartbeat ages stop there
    ended = view.snapshot()
    assert ended["daemon"]["status"] == DaemonStatus.EXITED
    assert not view.metrics()["daemon_up"]
    clock.now = 1500.0
    assert view.snapshot()["agents"]["robot1"]["heartbeat_age"] == 11.0
    assert view.metrics()["heartbeat_age"]["robot1"] == 11.0

    # the next run: its first plan starts an empty view, sent to the pages whole (here
    # its event comes before the plan itself: two keys, either order)
    view.apply_daemon([f"shopfloor/{CELL.name}/daemon/host-2"])
    view.apply(event("plan", 1501.0, plan_version=1, trigger="start", cost=1.5, proven=True))
    assert "snapshot" in deltas[-2] and deltas[-2]["snapshot"]["replans"] == {}
    view.apply(plan(1, 1501.0))
    view.apply_state(state_of(second))
    now = view.snapshot()
    assert now["run"]["run_id"] == second and now["run"]["plan_version"] == 1
    assert list(now["plans"]) == ["1"] and now["plans"]["1"]["steps"]  # planned bars: its own
    assert now["actions"] == {} and now["replans"] == {} and now["run"]["finished"] is None
    assert [e["kind"] for e in now["events"]] == ["plan"]
    assert now["daemon"]["status"] == DaemonStatus.RUNNING
    assert view.metrics()["actions"] == {} and view.metrics()["replans"] == {}
    (past,) = now["history"]
    assert (past["run_id"], past["outcome"], past["goal_reached"]) == (
        first, "finished: goal reached", True)
    kept = view.past_run(first)
    assert kept["past"] and kept["run"]["plan_version"] == 2 and len(kept["replans"]) == 1
    assert list(kept["actions"]) == [f"{first}-v1s0"]
    assert [e["kind"] for e in kept["events"]].count("plan") == 2  # its own two, not the next
    assert view.past_run("r0000000000") is None

    # a late answer from the run that is over changes nothing
    view.apply_state(state_of(first, 2))
    assert view.snapshot()["run"]["run_id"] == second


def test_a_run_met_only_by_its_actions_is_told_apart_too():
    view = CellView(CELL, Clock())
    first, second = "r00000000a1", "r00000000b2"
    view.apply(event("dispatch", 1000.0, action_id=f"{first}-v3s0", step=0, version=3, what="a"))
    assert view.snapshot()["run"]["run_id"] == first
    view.apply(event("dispatch", 1100.0, action_id=f"{second}-v1s0", step=0, what="b"))
    snap = view.snapshot()
    assert snap["run"]["run_id"] == second and list(snap["actions"]) == [f"{second}-v1s0"]
    assert [r["run_id"] for r in snap["history"]] == [first]


def test_a_run_that_did_not_reach_its_goal_says_so():
    view = CellView(CELL, Clock())
    view.apply(event("finished", 1000.0, reason="cancelled", goal_reached=False))
    assert view.snapshot()["daemon"]["detail"] == "finished: cancelled; goal NOT reached"
    view.apply(event("finished", 1000.0, reason="cancelled", goal_reached=True))
    assert view.snapshot()["daemon"]["detail"] == "finished: cancelled; goal reached"


def test_a_ban_shows_on_its_agent_until_it_is_lifted():
    view = CellView(CELL, Clock())
    ban = {"agent": "robot1", "action": "move", "place": "path_1", "reason": "injected failure",
           "stamp": 1000.0, "until_done": 12, "until": 1060.0}
    view.apply(Event(cell=CELL.name, kind="ban", plan_version=1, data=ban, stamp=1000.0))
    clock = time.strftime("%H:%M:%S", time.localtime(1060.0))
    assert view.snapshot()["agents"]["robot1"]["bans"] == [
        {**ban, "until_text": f"until 12 actions succeeded in all or {clock}"}]
    assert view.snapshot()["agents"]["robot2"]["bans"] == []
    view.apply(event("unban", 1001.0, places=[["robot1", "move", "path_1"]],
                     why="lifted by an operator", by="op"))
    assert view.snapshot()["agents"]["robot1"]["bans"] == []
