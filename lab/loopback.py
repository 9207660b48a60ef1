"""Loopback ports for buses started by tests, benchmarks and the chaos harness."""

from __future__ import annotations

from lab.franka_sim import claim
from runtime.bus.config import free_port


def claim_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now and that no other test got, in
    this process or in another test run beside it: a port is claimed machine-wide while this
    process lives (a router restarted by a chaos test leaves its port free for a moment, and
    a run beside it must not take it)."""
    for _ in range(100):
        port = free_port()
        if claim(f"port-{port}"):
            return port
    raise RuntimeError("no free loopback port found")


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"
