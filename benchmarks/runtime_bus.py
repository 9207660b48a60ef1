"""Command -> final status round trip over loopback Zenoh, with a SimArm at time_scale 0.

    .venv/bin/python -m benchmarks.runtime_bus [--n 1000] [--json]

Three topologies: two peer sessions in one process, two clients through a `shopfloor
router` process, and the arm in its own `shopfloor agent sim` process; the first two also
secure (mutual TLS with the cell's certificates and its access control, as --secure DIR
sets up), side by side with plain TCP in the same run. Targets: p50 < 1 ms peer to peer,
and secure p50 within 2x of plain. The round trip covers encode, Zenoh, decode, the
adapter's accepted/running/succeeded publications and the worker thread hand-off.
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
from runtime.bus.pki import CellPki, init_pki  # noqa: E402
from runtime.bus.session import ZenohBus  # noqa: E402

CELL = "bench"
AGENT = "robot1"
CLI = [sys.executable, "-c", "import sys; from runtime.cli import main; sys.exit(main())"]


def ep(port: int, proto: str = "tcp") -> str:
    return f"{proto}/127.0.0.1:{port}"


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
def certificates() -> Iterator[CellPki]:
    """A throw-away cell CA with the daemon's and the arm's identities."""
    with tempfile.TemporaryDirectory() as tmp:
        yield init_pki(CELL, [AGENT], Path(tmp) / "pki")


def _secured(config: BusConfig, pki: CellPki | None, name: str) -> BusConfig:
    return config.secured(pki, name) if pki is not None else config


@contextmanager
def peer_in_process(pki: CellPki | None = None) -> Iterator[Bus]:
    proto = "tls" if pki else "tcp"
    port = free_port()
    daemon_conf = _secured(BusConfig(mode="peer", listen=[ep(port, proto)]), pki, "daemon")
    agent_conf = _secured(BusConfig(mode="peer", connect=[ep(port, proto)]), pki, AGENT)
    with ZenohBus.open(daemon_conf, CELL) as daemon, ZenohBus.open(agent_conf, CELL) as agent_bus, \
            SimArm(agent_bus, AGENT, time_scale=0.0):
        yield daemon


@contextmanager
def through_router(pki: CellPki | None = None) -> Iterator[Bus]:
    proto = "tls" if pki else "tcp"
    router = ep(free_port(), proto)
    client = BusConfig(mode="client", connect=[router])
    secure = ["--secure", str(pki.directory)] if pki else []
    with child([*CLI, "router", "--listen", router, *secure], "listening"), \
            ZenohBus.open(_secured(client, pki, "daemon"), CELL) as daemon, \
            ZenohBus.open(_secured(client, pki, AGENT), CELL) as agent_bus, \
            SimArm(agent_bus, AGENT, time_scale=0.0):
        yield daemon


@contextmanager
def secure_peer() -> Iterator[Bus]:
    with certificates() as pki, peer_in_process(pki) as daemon:
        yield daemon


@contextmanager
def secure_router() -> Iterator[Bus]:
    with certificates() as pki, through_router(pki) as daemon:
        yield daemon


@contextmanager
def agent_process() -> Iterator[Bus]:
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        conf = Path(tmp) / "robot1.yaml"
        # its own execution journal in the temp dir: ids repeat from run to run here
        conf.write_text(yaml.safe_dump({"cell": CELL, "agent": AGENT, "time_scale": 0.0,
                                        "journal": "robot1.journal",
                                        "bus": {"mode": "peer", "connect": [ep(port)]}}))
        with ZenohBus.open(BusConfig(mode="peer", listen=[ep(port)]), CELL) as daemon, \
                child([*CLI, "agent", "sim", "--config", str(conf)], "ready"):
            yield daemon


SCENARIOS: dict[str, Callable[[], contextmanager]] = {
    "peer, one process": peer_in_process,
    "peer, one process, mTLS+ACL": secure_peer,
    "clients via router process": through_router,
    "router, mTLS+ACL": secure_router,
    "peer, agent process": agent_process,
}
# secure scenario -> its plain counterpart, for the 2x target
SECURE_PAIRS = {"peer, one process, mTLS+ACL": "peer, one process",
                "router, mTLS+ACL": "clients via router process"}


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
    p50 = {r["scenario"]: r["p50_ms"] for r in rows}
    for secure, plain in SECURE_PAIRS.items():
        ratio = p50[secure] / p50[plain]
        print(f"target {secure} p50 within 2x of plain: {ratio:.2f}x, "
              f"{'met' if ratio <= 2.0 else 'MISSED'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
