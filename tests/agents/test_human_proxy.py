"""The human proxy: commands become orders through a responder, answers become statuses."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import yaml

from agents.human import PROBLEM_REASON, HumanProxy, ScriptedResponder
from agents.protocol import Outcome
from runtime.bus.messages import Command
from runtime.bus.session import ZenohBus
from tests.support.processes import CELL, SHOPFLOOR, Monitor, endpoint, read_line, spawn, stop, wait_until


def order(action_id: str, duration: float = 3.0) -> Command:
    return Command(cell=CELL, action_id=action_id, plan_version=1, agent="human1",
                   action="place", args=["human1", "base", "workspace"], duration=duration)


def test_scripted_responder_finishes_after_its_delay_and_problems_on_cue() -> None:
    responder = ScriptedResponder(delay=0.1, problem_at=[2])
    start = time.monotonic()
    first = responder.order(order("o1"))
    assert time.monotonic() - start >= 0.1
    assert first.succeeded and first.evidence["channel"] == "scripted"
    assert first.evidence["identity"] == "human1" and first.evidence["delay_s"] >= 0.1
    assert responder.order(order("o2")) == Outcome(False, PROBLEM_REASON)
    assert responder.order(order("o3")).succeeded
    assert responder.answers == ["finish", "problem", "finish"]


def test_cancel_ends_a_pending_order_at_once() -> None:
    responder = ScriptedResponder(delay=30.0)
    responder.cancel()
    start = time.monotonic()
    assert responder.order(order("o1")) == Outcome(False, "order cancelled")
    assert time.monotonic() - start < 1.0


def test_proxy_turns_orders_into_statuses(bus_pair) -> None:
    daemon, agent_bus = bus_pair
    monitor = Monitor(daemon, "human1")
    responder = ScriptedResponder(delay=0.05, problem_at=[2])
    with HumanProxy(agent_bus, "human1", responder, heartbeat_period=0.05):
        monitor.send(order("h1"))
        monitor.send(order("h2"))
        assert monitor.wait_final("h1").state == "succeeded"
        failed = monitor.wait_final("h2")
        assert (failed.state, failed.reason) == ("failed", PROBLEM_REASON)
        assert monitor.states("h1")[:3] == ["accepted", "running", "progress"]
        assert monitor.beats and all(b.agent == "human1" for b in monitor.beats)


def test_stopping_the_proxy_cancels_a_pending_order(bus_pair) -> None:
    daemon, agent_bus = bus_pair
    monitor = Monitor(daemon, "human1")
    proxy = HumanProxy(agent_bus, "human1", ScriptedResponder(delay=60.0), 0.05)
    proxy.start()
    monitor.send(order("h1"))
    wait_until(lambda: "progress" in monitor.states("h1"), 5.0, "the order being given")
    start = time.monotonic()
    proxy.stop()
    assert time.monotonic() - start < 2.0
    assert monitor.wait_final("h1").state == "failed"


@pytest.mark.slow
def test_human_agent_process(tmp_path: Path, free_port, loopback_config) -> None:
    port = free_port()
    path = tmp_path / "human1.yaml"
    path.write_text(yaml.safe_dump({
        "cell": CELL, "agent": "human1", "heartbeat_period": 0.05, "journal": "human1.journal",
        "bus": {"mode": "peer", "connect": [endpoint(port)]},
        "responder": {"kind": "scripted", "delay": 0.0, "problem_at": [1]},
    }))
    with ZenohBus.open(loopback_config("peer", listen=[port]), CELL) as daemon:
        monitor = Monitor(daemon, "human1")
        proc = spawn([*SHOPFLOOR, "agent", "human", "--config", str(path)])
        try:
            assert "ready" in read_line(proc, 30.0)
            monitor.send(order("p1"))
            monitor.send(order("p2"))
            assert monitor.wait_final("p1", 10.0).reason == PROBLEM_REASON
            assert monitor.wait_final("p2", 10.0).state == "succeeded"
        finally:
            assert stop(proc) == 0
