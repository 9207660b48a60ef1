"""Command -> final status round trip over loopback Zenoh, with a SimArm at time_scale 0.

    .venv/bin/python -m benchmarks.runtime_bus [--n 1000] [--json]

Three topologies: two peer sessions in one process, two clients through a `shopfloor
router` process, and the arm in its own `shopfloor agent sim` process. Target: p50 < 1 ms
peer to peer. The round trip covers encode, Zenoh, decode, the adapter's accepted/running/
succeeded publications and the worker thread hand-off.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

import yaml  # noqa: E402

from agents.sim import SimArm  # noqa: E402
from runtime.bus.config import BusConfig, free_port  # noqa: E402
from runtime.bus.interface import Bus  # noqa: E402
from runtime.bus.messages import Command, Message, Status  # noqa: E402
from runtime.bus.session import ZenohBus  # noqa: E402

CELL = "bench"
AGENT = "robot1"
CLI = [sys.executable, "-c", "import sys; from runtime.cli import main; sys.exit(main())"]


def ep(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


@contextmanager
def child(argv: list[str], ready: str) -> Iterator[subprocess.Popen]:
    """A child process that prints a line containing `ready` once it serves."""
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        if ready not in line:
            raise SystemExit(f"{argv[3:]} did not start: {line!r}")
        yield proc
    finally:
        proc.terminate()
        proc.wait(10)
        proc.stdout.close()


@contextmanager
def peer_in_process() -> Iterator[Bus]:
    port = free_port()
    with ZenohBus.open(BusConfig(mode="peer", listen=[ep(port)]), CELL) as daemon, \
            ZenohBus.open(BusConfig(mode="peer", connect=[ep(port)]), CELL) as agent_bus, \
            SimArm(agent_bus, AGENT, time_scale=0.0):
        yield daemon


@contextmanager
def through_router() -> Iterator[Bus]:
    router = ep(free_port())
    client = BusConfig(mode="client", connect=[router])
    with child([*CLI, "router", "--listen", router], "listening"), \
            ZenohBus.open(client, CELL) as daemon, ZenohBus.open(client, CELL) as agent_bus, \
            SimArm(agent_bus, AGENT, time_scale=0.0):
        yield daemon


@contextmanager
def agent_process() -> Iterator[Bus]:
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        conf = Path(tmp) / "robot1.yaml"
        conf.write_text(yaml.safe_dump({"cell": CELL, "agent": AGENT, "time_scale": 0.0,
                                        "bus": {"mode": "peer", "connect": [ep(port)]}}))
        with ZenohBus.open(BusConfig(mode="peer", listen=[ep(port)]), CELL) as daemon, \
                child([*CLI, "agent", "sim", "--config", str(conf)], "ready"):
            yield daemon


SCENARIOS: dict[str, Callable[[], contextmanager]] = {
    "peer, one process": peer_in_process,
    "clients via router process": through_router,
    "peer, agent process": agent_process,
}


def round_trips(daemon: Bus, n: int, warmup: int) -> list[float]:
    """Sequential command -> succeeded round trips, in seconds (warm-up excluded)."""
    done = threading.Event()
    waiting: list[str] = [""]

    def on_status(msg: Message) -> None:
        if isinstance(msg, Status) and msg.final and msg.action_id == waiting[0]:
            done.set()

    daemon.subscribe(daemon.keys.status(AGENT), on_status)
    if not daemon.wait_for_subscriber(daemon.keys.cmd(AGENT), 10.0):
        raise SystemExit("the agent never subscribed")
    times = []
    for i in range(n + warmup):
        waiting[0] = f"b{i}"
        done.clear()
        cmd = Command(cell=CELL, action_id=waiting[0], plan_version=1, agent=AGENT,
                      action="pick", args=[AGENT, "base", "storage_1"], duration=1.0)
        start = time.perf_counter()
        daemon.publish(daemon.keys.cmd(AGENT), cmd)
        if not done.wait(5.0):
            raise SystemExit(f"no final status for {waiting[0]}")
        if i >= warmup:
            times.append(time.perf_counter() - start)
    return times


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=1000, help="round trips per scenario")
    parser.add_argument("--warmup", type=int, default=50)
    parser.add_argument("--json", action="store_true", help="print results as JSON")
    args = parser.parse_args()
    rows = []
    for name, scenario in SCENARIOS.items():
        print(f"... {name}: {args.n} round trips", file=sys.stderr, flush=True)
        with scenario() as daemon:
            t = round_trips(daemon, args.n, args.warmup)
        rows.append({"scenario": name, "n": len(t),
                     "p50_ms": 1e3 * statistics.median(t), "p99_ms": 1e3 * percentile(t, 0.99),
                     "max_ms": 1e3 * max(t)})
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{'scenario':<28} {'n':>6} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8}")
    for r in rows:
        print(f"{r['scenario']:<28} {r['n']:>6} {r['p50_ms']:>8.3f} {r['p99_ms']:>8.3f} "
              f"{r['max_ms']:>8.3f}")
    ok = rows[0]["p50_ms"] < 1.0
    print(f"target p50 < 1 ms peer to peer: {'met' if ok else 'MISSED'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
