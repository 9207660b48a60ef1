"""Shared fixtures: free loopback ports, loopback bus configs, connected buses, a router.

The helpers behind them live in `tests/support/` (processes, the in-memory bus, franky-sim,
synthesized speech).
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
def bus_pair(free_port, loopback_config) -> Iterator[tuple[Bus, Bus]]:
    """Two peer buses of cell `testcell`, the first listening, the second connected to it."""
    port = free_port()
    first = ZenohBus.open(loopback_config("peer", listen=[port]), CELL)
    second = ZenohBus.open(loopback_config("peer", connect=[port]), CELL)
    try:
        wait_until(lambda: second.session.info.peers_zid(), 5.0, "peers connected")
        yield first, second
    finally:
        second.close()
        first.close()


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

