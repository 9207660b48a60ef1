"""Replay is the live code path: after every record a run writes, the state the live
dispatcher holds equals the state replayed from the journal up to that record, on every
journaled field (bans and learned values included), over seeded runs with faults, orders,
knowledge and operators' controls. And bans survive a restart, expire by the retry policy,
and are lifted by an operator."""

from __future__ import annotations

import json
import os
import random
import threading
from pathlib import Path
from typing import Any

import pytest

from runtime.bus.messages import Control, ControlCommand, Knowledge, Order
from runtime.cell.model import Cell
from runtime.exec import journal as J
from runtime.exec.dispatcher import Dispatcher, new_run_id
from runtime.exec.journal import Journal, replay
from runtime.exec.knowledge import KnowledgeBase
from runtime.exec.run_state import RunState
from runtime.planning.task import goal_units, initial_state
from tests.runtime.exec.scripted import ScriptedTeam, paper_cell, run
from tests.support.memory_bus import MemoryNetwork

# SHOPFLOOR_RUN_STATE_RUNS=200 for the figure; the suite runs a seeded sample.
RUNS = int(os.environ.get("SHOPFLOOR_RUN_STATE_RUNS", "24"))
FAULTS = ("fail", "fail", "fail", "hang")


class Checked(Dispatcher):
    """A dispatcher whose every record is replayed at once into a shadow state, read back as
    the journal holds it (JSON), and compared with the live state, field by field."""

    def __init__(self, *args: Any, shadow: RunState, **kwargs: Any) -> None:
        self.shadow, self.checked, self.mismatch = shadow, 0, ""
        super().__init__(*args, **kwargs)

    def record(self, kind: str, data: dict[str, Any], *, sync: bool = True) -> dict[str, Any]:
        rec = super().record(kind, data, sync=sync)
        self.shadow.apply(json.loads(json.dumps(rec)))
        self.checked += 1
        if not self.mismatch:
            live, replayed = self.state.view(), self.shadow.view()
            diff = sorted(k for k in live if live[k] != replayed[k])
            if diff:
                self.mismatch = f"after record {rec['seq']} ({kind}): {', '.join(diff)} differ"
        return rec


def fresh_kb(cell: Cell, cycles: int) -> KnowledgeBase:
    return KnowledgeBase(cell, initial_state(cell, cycles), goal_units(cell, cycles))


def operator(network: MemoryNetwork, cell: Cell, rng: random.Random) -> list[threading.Timer]:
    """Seeded messages at seeded moments: knowledge, an order, pause/resume, an agent out
    and in, and an unban of everything robot1 has banned."""
    bus = network.bus(cell.name)
    k = bus.keys

    def control(command: ControlCommand, target: str | None = None) -> None:
        bus.publish(k.control(), Control(cell=cell.name, command=command, target=target,
                                         by="test"))

    agent = rng.choice(sorted(cell.agents))
    # (first act, its undoing or None): a pause is always resumed, an agent taken out of
    # service comes back, so every run can end
    acts = [
        (lambda: bus.publish(k.knowledge("robot2"), Knowledge(
            cell=cell.name, agent="robot2", item="base_pose_at_workspace",
            known=rng.random() < 0.5, source="test")), None),
        (lambda: bus.publish(k.order(), Order(cell=cell.name, goal=[
            {"kind": "finished_part", "at": "storage_3", "count": 1}])), None),
        (lambda: control(ControlCommand.PAUSE), lambda: control(ControlCommand.RESUME)),
        (lambda: control(ControlCommand.AGENT_OUT, agent),
         lambda: control(ControlCommand.AGENT_IN, agent)),
        (lambda: control(ControlCommand.UNBAN, "robot1"), None),
    ]
    timers = []
    for act, undo in rng.sample(acts, rng.randint(1, len(acts))):
        at = rng.uniform(0.0, 1.0)
        timers.append(threading.Timer(at, act))
        if undo is not None:
            timers.append(threading.Timer(at + rng.uniform(0.05, 0.5), undo))
    for t in timers:
        t.start()
    return timers


def seeded_run(seed: int, tmp: Path) -> tuple[Checked, Path, int]:
    rng = random.Random(seed)
    retry = rng.choice([{}, {"ban_actions": 2}, {"ban_seconds": 0.3},
                        {"ban_actions": None, "ban_seconds": None}, {"attempts": 1}])
    cell = paper_cell(heartbeat_timeout=0.15, retry=retry)
    cycles = rng.randint(1, 2)
    script = {a: {n: rng.choice(FAULTS) for n in range(1, 12) if rng.random() < 0.15}
              for a in cell.agents}
    journal = tmp / f"run{seed}.journal"
    network = MemoryNetwork()
    kb = fresh_kb(cell, cycles)
    with ScriptedTeam(network, cell, script):
        d = Checked(kb, network.bus(cell.name), Journal(journal), run_id=new_run_id(),
                    time_scale=0.0, shadow=RunState(fresh_kb(cell, cycles)))
        timers = operator(network, cell, rng)
        try:
            run(d, seconds=8.0)
        finally:
            for t in timers:
                t.cancel()
            d.close()
    return d, journal, cycles


@pytest.mark.slow
def test_after_every_record_the_live_state_equals_the_replayed_one(tmp_path) -> None:
    records = bans = 0
    for seed in range(RUNS):
        d, journal, cycles = seeded_run(seed, tmp_path)
        assert not d.mismatch, f"seed {seed}: {d.mismatch}"
        written = replay(journal)
        assert d.checked == len(written), f"seed {seed}: a record was not applied"
        # and from the file itself, as a restarted daemon reads it
        on_disk = RunState.replay(fresh_kb(d.kb.cell, cycles), written)
        assert on_disk.view() == d.state.view(), f"seed {seed}: the file replays otherwise"
        records += d.checked
        bans += sum(r["kind"] == J.BAN for r in written)
    assert records > 50 * RUNS and bans > 0, (records, bans)


def banned_run(tmp: Path, retry: dict[str, Any], unban_after: str | None = None
               ) -> tuple[Dispatcher, list[dict[str, Any]]]:
    """robot1 fails its first action; `unban_after` an event kind, on which an operator lifts
    robot1's bans."""
    network, cell = MemoryNetwork(), paper_cell(retry=retry)
    journal = tmp / "cell.journal"
    kb = fresh_kb(cell, 2)
    monitor = network.bus(cell.name)
    if unban_after is not None:
        def on_event(ev: Any) -> None:
            if ev.kind == unban_after:
                monitor.publish(monitor.keys.control(), Control(
                    cell=cell.name, command=ControlCommand.UNBAN, target="robot1", by="op"))
        monitor.subscribe(monitor.keys.events(), on_event)
    with ScriptedTeam(network, cell, {"robot1": {1: "fail"}}):
        d = Dispatcher(kb, network.bus(cell.name), Journal(journal), run_id=new_run_id(),
                       time_scale=0.0)
        assert run(d) == "goal reached"
        d.close()
    return d, replay(journal)


def test_a_ban_survives_a_restart_and_expires_by_the_policy(tmp_path) -> None:
    d, records = banned_run(tmp_path, {"ban_actions": 3, "ban_seconds": None})
    (ban,) = [r for r in records if r["kind"] == J.BAN]
    (lifted,) = [r for r in records if r["kind"] == J.UNBAN]
    place = [ban["data"][k] for k in ("agent", "action", "place")]
    assert lifted["data"]["places"] == [place] and "expired" in lifted["data"]["why"]
    # expired once 3 more actions had succeeded, and not before
    done_between = [r for r in records if ban["seq"] < r["seq"] < lifted["seq"]
                    and r["kind"] == J.DONE and r["data"]["result"] == "succeeded"]
    assert len(done_between) == 3, done_between
    # a daemon killed while it held: its replayed state holds the ban, as the live one did
    upto = [r for r in records if r["seq"] <= ban["seq"]]
    held = RunState.replay(fresh_kb(d.kb.cell, 2), upto)
    assert tuple(place) in held.kb.banned and held.bans[tuple(place)].until_done is not None
    assert tuple(place) not in d.kb.banned and not d.state.bans
    # and the plan may use it again: replanned for the lifted ban
    assert any(r["trigger"] == "unban" for r in d.replans)


def test_a_ban_without_expiry_holds_until_an_operator_lifts_it(tmp_path) -> None:
    never = {"ban_actions": None, "ban_seconds": None}
    d, records = banned_run(tmp_path, never)
    assert [r["kind"] for r in records].count(J.UNBAN) == 0 and d.state.bans
    (tmp_path / "op").mkdir()
    d, records = banned_run(tmp_path / "op", never, unban_after="ban")
    (lifted,) = [r for r in records if r["kind"] == J.UNBAN]
    assert lifted["data"]["by"] == "op" and "operator" in lifted["data"]["why"]
    assert not d.state.bans and not d.kb.banned
