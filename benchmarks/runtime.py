"""Runtime benchmark: bus round trip, replanning latency after a knowledge update, throughput.

    .venv/bin/python -m benchmarks.runtime [--n 500] [--cycles 100] [--replans 3]

- round trip: command -> succeeded status, daemon and a time_scale-0 SimArm as two peer
  sessions in one process (target p50 < 1 ms); benchmarks/runtime_bus.py has more topologies.
- replanning: a `shopfloor run` daemon on the paper cell gets `knowledge/robot2` right after
  its first plan; measured from publishing the update to receiving plan v2 (target < 300 ms).
- throughput: a 100-cycle run with zero-duration simulated actions, actions per second of
  execution, planning time excluded (target > 200/s).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from benchmarks import runtime_bus
from runtime.bus.config import BusConfig, free_port
from runtime.bus.messages import Knowledge
from runtime.bus.session import ZenohBus

REPO = Path(__file__).resolve().parent.parent

CLI = [sys.executable, "-c", "import sys; from runtime.cli import main; sys.exit(main())"]


def round_trip(n: int) -> dict:
    with runtime_bus.peer_in_process() as daemon:
        t = runtime_bus.round_trips(daemon, n, 50)
    return {"p50_ms": 1e3 * statistics.median(t), "p99_ms": 1e3 * runtime_bus.percentile(t, 0.99)}


def replan_latency(tmp: Path) -> dict:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    proc = subprocess.Popen([*CLI, "run", "domains/paper_cell", "--cycles", "2", "--sim-agents",
                             "--time-scale", "0.5", "--quiet", "--json", "--listen", ep,
                             "--journal", str(tmp / f"replan-{port}.journal")],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        with ZenohBus.open(BusConfig(mode="peer", connect=[ep]), "paper_cell") as bus:
            plans = bus.queue_subscribe([bus.keys.plan()])
            deadline = time.monotonic() + 60  # plan v1 may go out before we subscribe
            while (bus.query_state(timeout=0.5) or {}).get("plan_version", 0) < 1:
                if time.monotonic() > deadline:
                    raise SystemExit("the daemon never planned")
            bus.wait_for_subscriber(bus.keys.knowledge("robot2"), 10)
            while not plans.empty():
                plans.get()
            start = time.perf_counter()
            bus.publish(bus.keys.knowledge("robot2"), Knowledge(
                cell="paper_cell", agent="robot2", item="base_pose_at_workspace", known=True,
                source="benchmark"))
            plans.get(timeout=60)
            latency = time.perf_counter() - start
        out, _ = proc.communicate(timeout=120)
        report = json.loads(out)
        inside = [r for r in report["replans"] if r["trigger"] == "knowledge"]
        return {"latency_ms": 1e3 * latency, "replans": len(inside)}
    finally:
        if proc.poll() is None:
            proc.kill()


def throughput(tmp: Path, cycles: int) -> dict:
    ep = f"tcp/127.0.0.1:{free_port()}"
    out = subprocess.run([*CLI, "run", "domains/paper_cell", "--cycles", str(cycles),
                          "--sim-agents", "--time-scale", "0", "--quiet", "--json", "--listen", ep,
                          "--journal", str(tmp / "throughput.journal")],
                         cwd=REPO, capture_output=True, text=True, timeout=600)
    report = json.loads(out.stdout)
    n = len(report["executed"])
    return {"actions": n, "goal_reached": report["goal_reached"],
            "execution_s": report["timing"]["execution_s"],
            "planning_s": report["timing"]["planning_s"],
            "per_s": n / report["timing"]["execution_s"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--n", type=int, default=500, help="round trips")
    ap.add_argument("--cycles", type=int, default=100, help="cycles for the throughput run")
    ap.add_argument("--replans", type=int, default=3, help="replanning measurements")
    args = ap.parse_args()
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        print("[bench] round trips ...", file=sys.stderr, flush=True)
        rt = round_trip(args.n)
        print("[bench] replanning ...", file=sys.stderr, flush=True)
        rp = [replan_latency(tmp) for _ in range(args.replans)]
        print(f"[bench] {args.cycles}-cycle run ...", file=sys.stderr, flush=True)
        tp = throughput(tmp, args.cycles)
    lat = [r["latency_ms"] for r in rp]
    rows = [
        ("dispatch->status round trip p50", f"{rt['p50_ms']:.3f} ms", "< 1 ms", rt["p50_ms"] < 1),
        ("dispatch->status round trip p99", f"{rt['p99_ms']:.3f} ms", "", None),
        ("replanning after knowledge (median)", f"{statistics.median(lat):.0f} ms", "< 300 ms",
         statistics.median(lat) < 300),
        ("replanning after knowledge (max)", f"{max(lat):.0f} ms", "", None),
        (f"throughput, {args.cycles} cycles, {tp['actions']} actions",
         f"{tp['per_s']:.0f} actions/s", "> 200/s", tp["per_s"] > 200),
        ("  planning time of that run (excluded)", f"{tp['planning_s']:.2f} s", "", None),
    ]
    print(f"{'measure':<44} {'value':>16} {'target':>10}  met")
    for name, value, target, ok in rows:
        print(f"{name:<44} {value:>16} {target:>10}  {'' if ok is None else ('yes' if ok else 'NO')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
