"""Shared fixtures: free loopback ports, loopback bus configs, connected buses, a router.

The helpers behind them live in `tests/support/` (processes, the in-memory bus) and in `lab/`
(claimed loopback ports, franky-sim, synthesized speech, the chaos harness), which the
benchmarks and tools share.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator, Sequence

import pytest

from runtime.bus.config import BusConfig
from runtime.bus.interface import Bus
from runtime.bus.session import ZenohBus
from tests.support.processes import (
    CELL,
    SHOPFLOOR,
    _free_port,
    endpoint,
    read_line,
    spawn,
    stop,
    wait_until,
)


@pytest.fixture(name="free_port")
def free_port_fixture() -> Callable[[], int]:
    """Call it for each port you need."""
    return _free_port


@pytest.fixture
def loopback_config() -> Callable[..., BusConfig]:
    """`loopback_config(mode, listen=[ports], connect=[ports])` -> a BusConfig on 127.0.0.1."""

    def make(mode: str = "peer", listen: Sequence[int] = (), connect: Sequence[int] = (),
             connect_timeout: float = 5.0) -> BusConfig:
        return BusConfig(mode=mode, listen=[endpoint(p) for p in listen],
                         connect=[endpoint(p) for p in connect], connect_timeout=connect_timeout)

    return make


@pytest.fixture
def peer_pair(free_port, loopback_config) -> Iterator[Callable[[str], tuple[Bus, Bus]]]:
    """Opens two peer buses of a cell, the first listening, the second connected to it
    (once they see each other); all are closed at teardown, the connected one first."""
    opened: list[Bus] = []

    def make(cell: str) -> tuple[Bus, Bus]:
        port = free_port()
        opened.append(ZenohBus.open(loopback_config("peer", listen=[port]), cell))
        opened.append(ZenohBus.open(loopback_config("peer", connect=[port]), cell))
        second = opened[-1]
        wait_until(lambda: second.session.info.peers_zid(), 5.0, "peers connected")
        return opened[-2], second

    try:
        yield make
    finally:
        for bus in reversed(opened):
            bus.close()


@pytest.fixture
def bus_pair(peer_pair) -> tuple[Bus, Bus]:
    """Two peer buses of cell `testcell`, the first listening, the second connected to it."""
    return peer_pair(CELL)


@pytest.fixture
def router(free_port) -> Iterator[str]:
    """A `shopfloor router` process on a free loopback port; yields its endpoint."""
    ep = endpoint(free_port())
    proc = spawn([*SHOPFLOOR, "router", "--listen", ep, "--json"])
    try:
        info = json.loads(read_line(proc, 20.0))
        assert info["listen"] == [ep]
        yield ep
    finally:
        stop(proc)

