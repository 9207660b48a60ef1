"""The in-memory bus the execution tests run on behaves like the Zenoh one where they rely
on it: wildcards, encoding, cells, the state query, undeclaring."""

from __future__ import annotations

import pytest

from runtime.bus.keys import Keys
from runtime.bus.messages import BusMessageError, Event, Heartbeat, Message
from tests.support.memory_bus import MemoryNetwork, intersects

CELL = "testcell"


@pytest.mark.parametrize("a, b, meet", [
    ("shopfloor/c/agent/*/status", "shopfloor/c/agent/robot1/status", True),
    ("shopfloor/c/agent/*/status", "shopfloor/c/agent/robot1/heartbeat", False),
    ("shopfloor/c/*", "shopfloor/c/agent/robot1", False),  # one chunk only
    ("shopfloor/c/**", "shopfloor/c/agent/robot1/status", True),
    ("shopfloor/c/**", "shopfloor/c", True),  # zero chunks
    ("shopfloor/**/status", "shopfloor/c/agent/*/status", True),
    ("shopfloor/d/**", "shopfloor/c/agent/robot1", False),
])
def test_key_expressions_match_like_zenohs(a, b, meet):
    assert intersects(a, b) is meet and intersects(b, a) is meet


def test_messages_cross_between_buses_as_decoded_copies():
    network = MemoryNetwork()
    sender, receiver = network.bus(CELL), network.bus(CELL)
    got: list[Message] = []
    receiver.subscribe(receiver.keys.all_heartbeats(), got.append)
    events = receiver.queue_subscribe([receiver.keys.everything()])
    beat = Heartbeat(cell=CELL, agent="robot1", seq=1)
    sender.publish(sender.keys.heartbeat("robot1"), beat)
    sender.publish(sender.keys.events(), Event(cell=CELL, kind="dispatch"))
    assert got == [beat] and got[0] is not beat
    assert [events.get_nowait().type for _ in range(2)] == ["heartbeat", "event"]
    assert receiver.wait_for_subscriber(receiver.keys.heartbeat("robot2"), 0.0)
    assert not receiver.wait_for_subscriber(Keys("othercell").cmd("robot1"), 0.0)


def test_what_cannot_cross_the_wire_fails_and_other_cells_are_dropped():
    network = MemoryNetwork()
    bus, other = network.bus(CELL), network.bus("othercell")
    got: list[Message] = []
    bus.subscribe("shopfloor/**", got.append)
    with pytest.raises(BusMessageError):
        bus.publish(bus.keys.events(), Event(cell=CELL, kind="plan", data={"bad": object()}))
    with pytest.raises(BusMessageError):
        bus.publish(bus.keys.events(), Event(cell="othercell", kind="plan"))
    other.publish(other.keys.events(), Event(cell="othercell", kind="plan"))
    assert got == []


def test_the_state_query_goes_through_json_and_undeclared_entities_are_gone():
    network = MemoryNetwork()
    daemon, client = network.bus(CELL), network.bus(CELL)
    qbl = daemon.declare_state_queryable(lambda: {"plan_version": 1, "lost": ("robot2",)})
    assert client.query_state() == {"plan_version": 1, "lost": ["robot2"]}
    daemon.undeclare(qbl)
    assert client.query_state() is None
    got: list[Message] = []
    client.subscribe(client.keys.events(), got.append)
    client.close()
    assert client.closed and not daemon.wait_for_subscriber(daemon.keys.events(), 0.0)
    daemon.publish(daemon.keys.events(), Event(cell=CELL, kind="plan"))
    assert got == []
