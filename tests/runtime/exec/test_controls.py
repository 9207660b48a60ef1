"""Operator controls in-process: pause, resume, cancel, orders added and removed, agents out
of service and back, each answered, journaled and replayed after a restart."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from runtime.bus.messages import Control, ControlCommand
from runtime.cli.journal import verdict
from runtime.exec.controls import Controls
from runtime.exec.daemon import Daemon, RunOptions, RunReport
from runtime.exec.journal import CONTROL, END, GOAL, replay
from runtime.exec.knowledge import KnowledgeBase
from runtime.exec.run_state import RunState
from runtime.planning.task import Unit, goal_units, initial_state, with_supply
from runtime.signals import Shutdown
from tests.runtime.exec.scripted import EventLog, ScriptedTeam, dispatcher, finish, paper_cell, start
from tests.support.memory_bus import MemoryBus, MemoryNetwork

GOAL_AT = "storage_3"


def send(bus: MemoryBus, command: ControlCommand, target: str | None = None, *,
         count: int = 0, reason: str = "") -> Control:
    control = Control(cell=bus.cell, command=command, target=target, reason=reason,
                      by="tester", goal=[{"kind": "finished_part", "at": GOAL_AT,
                                          "count": count}] if count else [])
    bus.publish(bus.keys.control(), control)
    return control


def later(seconds: float, fn, *args, **kwargs) -> threading.Timer:
    timer = threading.Timer(seconds, fn, args, kwargs)
    timer.start()
    return timer


def daemon_run(network: MemoryNetwork, cell, journal: Path, when_planned,
               **options) -> RunReport:
    """A daemon's run on `network` (the team is started here); `when_planned()` runs once,
    when the first plan is published."""
    daemon = Daemon(cell, RunOptions(time_scale=0.0, journal=journal, **options))
    fired: list[bool] = []

    def on_plan(_msg) -> None:
        if not fired:
            fired.append(True)
            when_planned(daemon)

    watcher = network.bus(cell.name)
    watcher.subscribe(watcher.keys.plan(), on_plan)
    try:
        daemon.attach(network.bus(cell.name))
        with ScriptedTeam(network, cell):
            return daemon.run_until(Shutdown())
    finally:
        daemon.close()


def kinds_between(log: EventLog, first: str, last: str) -> list[str]:
    """The event kinds after the first `first` event and before the first `last` after it."""
    kinds = [e.kind for e in log.events]
    begin = kinds.index(first)
    return kinds[begin + 1: kinds.index(last, begin)]


def answers(log: EventLog) -> list[tuple[str, str | None, bool]]:
    return [(a["command"], a["target"], a["applied"]) for a in log.of("control")]


def test_a_paused_run_dispatches_nothing_new_until_resumed(tmp_path):
    network, cell = MemoryNetwork(), paper_cell()
    operator = network.bus(cell.name)
    log = EventLog(network.bus(cell.name))
    with ScriptedTeam(network, cell):
        d = dispatcher(network, cell, tmp_path / "cell.journal")
        start(d)
        send(operator, ControlCommand.PAUSE, reason="lunch")
        send(operator, ControlCommand.PAUSE)  # twice: refused
        seen: dict = {}
        later(0.4, lambda: seen.update(d.snapshot()) or send(operator, ControlCommand.RESUME))
        began = time.monotonic()
        assert finish(d, seconds=0.3) == "goal reached", "time paused is not counted"
        d.close()
    assert time.monotonic() - began >= 0.4
    paused = kinds_between(log, "paused", "resumed")
    # the batch dispatched before the pause was heard finishes; nothing new leaves
    assert "done" in paused and "dispatch" not in paused
    assert answers(log)[:3] == [("pause", None, True), ("pause", None, False),
                                ("resume", None, True)]
    assert log.of("control")[1]["reason"] == "already paused"
    assert seen["paused"] is True and set(seen["agents"]) == set(cell.agents)
    assert {a["state"] for a in seen["agents"].values()} == {"idle"}
    assert all(a["heartbeat_age"] is not None for a in seen["agents"].values())
    assert [c["stamp"] for c in seen["controls"]] == [c["stamp"] for c in log.of("control")[:2]]
    journaled = [r["data"] for r in replay(tmp_path / "cell.journal") if r["kind"] == CONTROL]
    assert [(c["command"], c["reason"], c["by"]) for c in journaled] == [
        ("pause", "lunch", "tester"), ("resume", "", "tester")]


def test_a_cancelled_run_ends_once_its_actions_in_flight_finish(tmp_path):
    network, cell = MemoryNetwork(), paper_cell()
    operator = network.bus(cell.name)
    log = EventLog(network.bus(cell.name))
    journal = tmp_path / "cell.journal"
    daemon = Daemon(cell, RunOptions(time_scale=0.0, journal=journal))
    try:
        daemon.attach(network.bus(cell.name))
        with ScriptedTeam(network, cell):
            # sent as soon as the first plan exists: the first batch is already leaving
            network.bus(cell.name).subscribe(operator.keys.plan(), lambda _m: send(
                operator, ControlCommand.CANCEL, reason="shift over") if not log.of(
                "control") else None)
            report = daemon.run_until(Shutdown())
    finally:
        daemon.close()
    assert report.reason == "cancelled" and not report.goal_reached
    dispatched = [e["action_id"] for e in log.of("dispatch")]
    assert dispatched and sorted(e.action_id for e in report.executed) == sorted(dispatched)
    assert "dispatch" not in [e.kind for e in log.events][
        [e.kind for e in log.events].index("control"):]
    records = replay(journal)
    assert records[-1]["kind"] == END and records[-1]["data"]["reason"] == "cancelled"
    assert [r["data"]["command"] for r in records if r["kind"] == CONTROL] == ["cancel"]
    # the run is over: a service's `--resume auto` starts a new one
    again = Daemon(cell, RunOptions(journal=journal, resume="auto"))
    try:
        assert not again.resuming
    finally:
        again.close()


def test_orders_get_ids_and_one_is_removed_before_any_work_for_it(tmp_path):
    network, cell = MemoryNetwork(), paper_cell()
    operator = network.bus(cell.name)
    log = EventLog(network.bus(cell.name))
    journal = tmp_path / "cell.journal"

    def orders(_daemon) -> None:
        send(operator, ControlCommand.ORDER_ADD, count=1)
        send(operator, ControlCommand.ORDER_ADD, count=2)
        send(operator, ControlCommand.ORDER_REMOVE, "o2", reason="customer cancelled")
        send(operator, ControlCommand.ORDER_REMOVE, "o2")
        send(operator, ControlCommand.ORDER_REMOVE, "o9")

    report = daemon_run(network, cell, journal, orders)
    assert report.reason == "goal reached"
    assert answers(log) == [("order_add", "o1", True), ("order_add", "o2", True),
                            ("order_remove", "o2", True), ("order_remove", "o2", False),
                            ("order_remove", "o9", False)]
    refusals = [a["reason"] for a in log.of("control") if not a["applied"]]
    assert refusals == ["order o2 was already removed", "unknown order 'o9' (orders: o1, o2)"]
    assert [r["trigger"] for r in report.replans] == ["order"]  # the five came together
    # a restarted daemon rebuilds the same goal and orders, and `journal check` agrees
    kb = KnowledgeBase.at_start(cell, 1)
    history = RunState.replay(kb, replay(journal))
    assert len(kb.goal) == 2 and kb.goal_reached()
    assert {o.id: len(o.removed) for o in history.controls.orders.values()} == {"o1": 0, "o2": 2}
    assert [o["state"] for o in history.controls.order_states(kb)] == ["done", "removed"]
    assert [r["order"] for r in (r["data"] for r in replay(journal) if r["kind"] == GOAL)] == [
        "o1", "o2"]
    assert verdict(journal)["sound"], verdict(journal)["problems"]


def test_an_agent_out_of_service_gets_nothing_new_until_it_is_back(tmp_path):
    network, cell = MemoryNetwork(), paper_cell()
    operator = network.bus(cell.name)
    log = EventLog(network.bus(cell.name))
    journal = tmp_path / "cell.journal"
    with ScriptedTeam(network, cell) as team:
        d = dispatcher(network, cell, journal)
        start(d)
        send(operator, ControlCommand.AGENT_OUT, "worker", reason="break")
        send(operator, ControlCommand.AGENT_OUT, "nobody")
        seen: dict = {}
        later(0.5, lambda: seen.update(d.snapshot()) or send(operator, ControlCommand.AGENT_IN,
                                                            "worker"))
        assert finish(d) == "goal reached"
        d.close()
    assert answers(log) == [("agent_out", "worker", True), ("agent_out", "nobody", False),
                            ("agent_in", "worker", True)]
    assert log.of("control")[1]["reason"].startswith("unknown agent 'nobody' (agents: ")
    assert log.of("agent_out") == [{"agent": "worker", "reason": "break", "by": "tester"}]
    # nothing for the worker between out and in; without it there was no plan: held
    out_at = [e.kind for e in log.events].index("agent_out")
    back_at = [e.kind for e in log.events].index("agent_in")
    sent = [e.data["what"] for e in log.events[out_at:back_at] if e.kind == "dispatch"]
    assert not any("worker" in what for what in sent)
    assert any(c.action_id for c in team["worker"].commands)
    assert seen["agents"]["worker"]["out_of_service"] and seen["no_plan"]
    assert seen["agents"]["worker"]["state"] in ("out_of_service", "busy")
    assert seen["missing"]["worker"] == "out of service: break"
    assert [r["trigger"] for r in d.replans][-1] == "agent_in"
    replans = [r for r in log.of("replan") if r["trigger"] == "agent_out"]
    assert replans and replans[0]["outcome"] == "no_plan"
    kb = KnowledgeBase.at_start(cell, 1)
    assert RunState.replay(kb, replay(journal)).controls.out_of_service == {}


def test_a_restarted_daemon_is_still_paused_and_short_of_the_agent_out(tmp_path):
    network, cell = MemoryNetwork(), paper_cell()
    operator = network.bus(cell.name)
    journal = tmp_path / "cell.journal"

    def controls(daemon) -> None:
        send(operator, ControlCommand.AGENT_OUT, "robot1", reason="gripper")
        send(operator, ControlCommand.PAUSE)
        later(0.3, daemon.dispatcher.stop)

    assert daemon_run(network, cell, journal, controls).reason == "stopped"
    kb = KnowledgeBase.at_start(cell, 1)
    controls = RunState.replay(kb, replay(journal)).controls
    assert controls.paused and controls.out_of_service == {"robot1": "gripper"}
    assert verdict(journal)["sound"]
    # and it is: the resumed daemon dispatches nothing, and says why in its state
    again = Daemon(cell, RunOptions(time_scale=0.0, journal=journal, resume=True))
    try:
        again.attach(network.bus(cell.name))
        snapshot = again.dispatcher.snapshot()
    finally:
        again.close()
    assert snapshot["paused"] and snapshot["agents"]["robot1"]["out_of_service"]


def test_only_units_nothing_was_done_for_may_be_removed():
    cell = paper_cell()
    kb = KnowledgeBase(cell, initial_state(cell), goal_units(cell))
    controls = Controls()
    unit = Unit("finished_part", GOAL_AT)
    kb.add_goal([unit, unit])
    kb.state = with_supply(cell, kb.state, [unit, unit])
    controls.add_order("o1", [{"kind": unit.kind, "at": unit.at, "count": 2}], [unit, unit])
    units, left = controls.removable(kb, kb.state, "o1")
    assert units == [unit, unit] and left == ""
    # two bases have left their shelf: two of the three units are in progress, so one of the
    # order's units stays (the run's own unit is credited with progress first)
    bases = sorted(a[1] for a in kb.state if a[0] == "kind" and a[2] == "base")[:2]
    homes = {a for a in kb.state if a[0] == "at" and a[1] in bases}
    moved = (kb.state - homes) | {("at", b, "workspace") for b in bases}
    units, left = controls.removable(kb, moved, "o1")
    assert units == [unit] and left == "1 unit(s) kept: achieved or in progress"
    controls.remove("o1", units)
    kb.goal.remove(unit)
    units, left = controls.removable(kb, moved, "o1")
    assert units == [] and left == "every unit of order o1 is achieved or in progress"


def test_journal_check_accepts_the_control_records(tmp_path: Path):
    """Every kind the dispatcher writes is one `journal check` knows."""
    network, cell = MemoryNetwork(), paper_cell()
    operator = network.bus(cell.name)
    journal = tmp_path / "cell.journal"

    def controls(_daemon) -> None:
        for command in (ControlCommand.PAUSE, ControlCommand.RESUME):
            send(operator, command)
        send(operator, ControlCommand.AGENT_OUT, "robot2")
        send(operator, ControlCommand.AGENT_IN, "robot2")
        send(operator, ControlCommand.CANCEL)

    assert daemon_run(network, cell, journal, controls).reason == "cancelled"
    found = verdict(journal)
    assert found["sound"] and found["replayed"] is True, found["problems"]
    assert found["run"]["end"]["reason"] == "cancelled"
    commands = [r["data"]["command"] for r in replay(journal) if r["kind"] == CONTROL]
    assert commands == ["pause", "resume", "agent_out", "agent_in", "cancel"]
