"""What `status` and `watch` print for the states and events a daemon sends: a paused run
with an order and an agent out of service, a plan not proven optimal, operator controls."""

from __future__ import annotations

import io
import re

from runtime.bus.messages import Event
from runtime.cli._monitor import LineView, PanelView, event_line, status_lines


def snapshot() -> dict:
    """A state answer in the shape the daemon's dispatcher sends (runtime/exec)."""
    agent = {"state": "idle", "action": None, "step": None, "progress": None,
             "heartbeat_age": 0.2, "out_of_service": False, "out_of_service_reason": None}
    return {
        "cell": "paper_cell", "run_id": "r0123456789", "plan_version": 2, "done": 3, "total": 9,
        "cost_so_far": 4.5, "daemon": {"host": "vm", "pid": 42, "started": "T"},
        "paused": True, "cancelling": False, "running": [], "missing": {}, "no_plan": None,
        "held": None, "rejected": {"count": 0},
        "plan_versions": [
            {"version": 1, "trigger": "start", "detail": "", "cost_before": None, "cost": 18.3,
             "proven": True, "lower_bound": 18.3},
            {"version": 2, "trigger": "order", "detail": "order o1", "cost_before": 18.3,
             "cost": 30.25, "proven": False, "lower_bound": 29.5}],
        "orders": [{"id": "o1", "goal": [{"kind": "finished_part", "at": "storage_3",
                                          "count": 2}], "state": "open", "units": 2,
                    "achieved": 1, "removed": 0, "by": "operator"}],
        "agents": {
            "robot1": {**agent, "state": "busy", "action": "r0123456789-v2s4",
                       "step": "robot1 picks base_2 at storage_1", "progress": 0.5},
            "robot2": {**agent, "out_of_service": True, "out_of_service_reason": "gripper"},
            "worker": {**agent, "heartbeat_age": None}},
    }


def test_status_shows_plan_pause_orders_and_one_row_per_agent():
    lines = status_lines(snapshot())
    assert lines[1] == ("plan v2 (order: order o1), cost 30.250 (was 18.300), not proven: "
                        "lower bound 29.500")
    assert lines[2].startswith("PAUSED")
    assert lines[3].split() == ["agent", "state", "progress", "heartbeat", "service", "action"]
    assert re.fullmatch(r" +robot1 +busy +50% +0\.2 s ago +in +r0123456789-v2s4: robot1 picks "
                        r"base_2 at storage_1", lines[4])
    assert re.fullmatch(r" +robot2 +idle +- +0\.2 s ago +OUT \(gripper\) +-", lines[5])
    assert re.fullmatch(r" +worker +idle +- +never +in +-", lines[6])
    assert len({line.index(cell) for line, cell in zip(lines[3:7], [
        "heartbeat", "0.2 s ago", "0.2 s ago", "never"])}) == 1  # aligned in one column
    assert lines[7] == ("  order o1 open: 1/2 units achieved (2 finished_part at storage_3), "
                        "by operator")


def test_event_lines_for_controls_proofs_and_replans():
    def line(kind: str, **data) -> str:
        return event_line(Event(cell="paper_cell", kind=kind, plan_version=2, data=data))

    assert line("paused", reason="jam", by="operator", in_flight=1) == \
        "paused by operator: jam"
    assert line("agent_out", agent="robot2", reason="gripper", by="operator") == \
        "robot2 out of service: gripper"
    assert line("control", command="pause", target=None, applied=False, reason="already paused",
                by="operator", stamp=1.0, detail="") == \
        "control pause from operator: refused: already paused"
    assert line("proof", plan_version=2, outcome="bound", proven=False, lower_bound=29.5,
                cost=30.25, better_cost=None, reason="", seconds=1.0) == \
        "plan v2 (cost 30.250): not proven, lower bound 29.500"
    assert line("replan", trigger="failure", detail="", events=1, outcome="adopted", reason="",
                seconds=0.1, cost_before=18.3, cost_after=20.0, proven=True,
                lower_bound=20.0) == \
        "replan (failure): adopted; cost 18.300 -> 20.000, proven optimal"
    assert line("dispatch", nonsense=1) == 'dispatch: {"nonsense": 1}'  # not as sent: as JSON


def test_line_view_never_repeats_a_progress_line_and_panel_redraws_in_place():
    out, err = io.StringIO(), io.StringIO()
    view = LineView(out, err)
    for _ in range(3):
        view.state(snapshot())
    assert err.getvalue().splitlines() == ["[progress] 3/9 actions, plan v2, cost 4.500, PAUSED"]
    screen = io.StringIO()
    panel = PanelView(screen, "paper_cell", lambda: 60)
    panel.state(snapshot())
    first = len(panel.lines())
    panel.event(Event(cell="paper_cell", kind="resumed", plan_version=2, data={"by": "op"}))
    drawn = screen.getvalue()
    assert f"\x1b[{first}F\x1b[J" in drawn  # back over exactly the rows drawn, then redrawn
    assert all(len(re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", row)) < 60 for row in drawn.split("\n"))
    assert "resumed by op" in drawn
