"""A factory of simulated cells on three meshed routers on loopback, at several sizes.

    .venv/bin/python -m benchmarks.factory [--cells 1 5 10 20] [--units 10] [--json]

Per size N, a fresh `shopfloor factory run` (tests/support/factory.py) with N lines of the
paper cell spread over three routers (each cell a daemon and a sim-agents process, zero-
duration actions: --time-scale 0), the coordinator, and no view. Once every daemon is up,
each cell is given an order of `--units` finished parts at once (an `order_add` control
straight to the cell, so every cell is loaded at the same time), and while they work
`--orders` orders go to the factory. The table, per size:

- dispatch round trip p50/p99 over every action of every cell: from the daemon's journal
  record of the dispatch to its record of the result (the command out through the router
  mesh, the agent's statuses back, the daemon's handling, the fsync of the dispatch record);
  the ratio to the 1-cell figure of the same run (target: p99 within 3x at 20 cells);
- actions/s of the whole factory while loaded (every action's result over the span from the
  first dispatch to the last result);
- CPU (% of one core, over that span) and RSS (MiB, at its end) per cell: daemon and
  agents processes summed, the mean over cells;
- order -> assignment: the coordinator's own figure (the order's arrival to the cell's
  answer, quotes included) p50/max, and the client's round trip max, while loaded (orders
  no cell quoted in time are counted, not hidden), and the max of as many orders sent once
  the floor is quiet again ("idle max"; target: < 1 s).

- the factory view's event latency: the view (`--http`, `shopfloor dashboard --factory`)
  runs too, and a client follows the first cell's stream; per event, from the daemon's
  stamp on it to its arrival in the client as a delta, p50/p99.

The machine matters: with 2 cores, 20 cells are 40 Python processes sharing them, so the
figures at 10 and 20 cells say as much about the cores as about the mesh.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx

from lab.factory import DOMAINS, FactoryRun, write_factory
from runtime.bus.messages import Control, ControlCommand
from runtime.cell.loader import load_cell
from runtime.exec.journal import DISPATCH, DONE, replay

TICK = 100  # clock ticks per second in /proc/<pid>/stat (Linux's USER_HZ)


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def _cpu_seconds(pid: int) -> float:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / TICK  # utime + stime


def _rss_mib(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


class ViewLatency:
    """Follows one cell's stream on the factory view: each event's delay to the client."""

    def __init__(self, url: str, cell: str) -> None:
        self.delays_ms: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._follow, args=(url, cell), daemon=True)
        self._thread.start()

    def _follow(self, url: str, cell: str) -> None:
        with httpx.Client(timeout=httpx.Timeout(10, read=None)) as client, \
                client.stream("GET", f"{url}/api/cell/{cell}/stream") as response:
            kind = ""
            for line in response.iter_lines():
                if self._stop.is_set():
                    return
                if line.startswith("event:"):
                    kind = line.partition(":")[2].strip()
                elif line.startswith("data:") and kind == "delta":
                    now = time.time()
                    for row in json.loads(line.partition(":")[2]).get("events") or []:
                        self.delays_ms.append((now - row["stamp"]) * 1000)

    def close(self) -> None:
        self._stop.set()  # the thread ends with its next line, or with the server


def one_size(n: int, units: int, orders: int, tmp: Path, time_scale: float) -> dict[str, Any]:
    cells = {f"c{i:02d}": "paper_cell" for i in range(1, n + 1)}
    path = write_factory(tmp / f"f{n}", cells, name=f"bench{n}")
    cell = load_cell(DOMAINS / "paper_cell")
    with FactoryRun(path, tmp / f"run{n}", time_scale=time_scale, restart_delay=600,
                    extra=["--http", "127.0.0.1:0"]) as run:
        run.wait_ready(timeout=60 + 15 * n)
        view = ViewLatency(run.info["view"], next(iter(cells)))
        time.sleep(1.0)  # the stream opens
        pids = {c: [run.pid(f"daemon:{c}"), run.pid(f"agents:{c}")] for c in cells}
        cpu0 = {c: sum(_cpu_seconds(p) for p in ps) for c, ps in pids.items()}
        t0 = time.monotonic()
        for c in cells:  # every cell loaded at once
            answer = run.control(c, Control(cell=c, command=ControlCommand.ORDER_ADD, by="bench",
                                            goal=[{"kind": "finished_part", "at": "storage_3",
                                                   "count": units}]))
            assert answer and answer["applied"], answer
        assigned, trips, refused = [], [], []
        for _ in range(orders):
            began = time.monotonic()
            order = run.order("finished_part")
            trips.append(time.monotonic() - began)
            if order["state"] == "assigned":
                assigned.append(order["assigned_s"])
            else:  # measured, not hidden: under load a quote may come too late
                refused.append(order["reason"])
        expected = n * units + len(assigned)

        def finished() -> int:
            return sum(1 for c in cells for r in _records(run, c) if r["kind"] == DONE
                       and r["data"]["action"] in ("assemble", "cooperate"))

        deadline = time.monotonic() + 120 + 10 * n
        while finished() < expected and time.monotonic() < deadline:
            time.sleep(0.5)
        span_wall = time.monotonic() - t0
        cpu = {c: sum(_cpu_seconds(p) for p in ps) - cpu0[c] for c, ps in pids.items()}
        rss = {c: sum(_rss_mib(p) for p in ps) for c, ps in pids.items()}
        trips_ms, first, last, actions = [], float("inf"), 0.0, 0
        for c in cells:
            sent: dict[str, float] = {}
            for r in _records(run, c):
                if r["kind"] == DISPATCH:
                    sent[r["data"]["action_id"]] = r["stamp"]
                    first = min(first, r["stamp"])
                elif r["kind"] == DONE and r["data"]["action_id"] in sent:
                    # the action's own (scaled) duration is not the bus's: left out
                    took = cell.duration(r["data"]["action"]) * time_scale
                    trips_ms.append((r["stamp"] - sent[r["data"]["action_id"]] - took) * 1000)
                    last, actions = max(last, r["stamp"]), actions + 1
        made = run.made()
        span = max(1e-6, last - first)
        view.close()
        seen = view.delays_ms or [float("nan")]
        idle = []  # the same orders once the floor is quiet again
        for _ in range(orders):
            order = run.order("finished_part")
            idle.append(order["assigned_s"] if order["state"] == "assigned" else None)
    return {"cells": n, "routers": 3, "actions": actions, "products": made.total("finished_part"),
            "expected": expected, "problems": made.problems,
            "rt_p50_ms": round(statistics.median(trips_ms), 2),
            "rt_p99_ms": round(percentile(trips_ms, 0.99), 2),
            "actions_per_s": round(actions / span, 1),
            "cpu_pct_per_cell": round(100 * statistics.mean(cpu.values()) / span_wall, 1),
            "rss_mib_per_cell": round(statistics.mean(rss.values()), 1),
            "assign_p50_s": round(statistics.median(assigned), 3) if assigned else None,
            "assign_max_s": round(max(assigned), 3) if assigned else None,
            "order_rt_max_s": round(max(trips), 3) if trips else None,
            "orders_assigned": f"{len(assigned)}/{orders}", "refusals": refused[:1],
            "view_p50_ms": round(statistics.median(seen), 1),
            "view_p99_ms": round(percentile(seen, 0.99), 1), "view_events": len(view.delays_ms),
            "assign_idle_max_s": None if None in idle or not idle else round(max(idle), 3),
            "time_scale": time_scale}


def _records(run: FactoryRun, cell: str) -> list[dict[str, Any]]:
    path = run.run_dir / "cells" / f"{cell}.journal"
    return replay(path) if path.exists() else []


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cells", type=int, nargs="+", default=[1, 5, 10, 20])
    ap.add_argument("--units", type=int, default=10, help="finished parts per cell (default 10)")
    ap.add_argument("--orders", type=int, default=3,
                    help="orders to the factory while loaded (default 3)")
    ap.add_argument("--time-scale", type=float, default=0.0,
                    help="the cells' pace (default 0: zero-duration actions, every cell as "
                    "fast as the cores let it; a round trip leaves the scaled duration out)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-factory-") as tmp:
        for n in args.cells:
            print(f"factory of {n} cell(s) ...", file=sys.stderr, flush=True)
            rows.append(one_size(n, args.units, args.orders, Path(tmp), args.time_scale))
            print(f"  {rows[-1]}", file=sys.stderr, flush=True)
    base = next((r for r in rows if r["cells"] == 1), rows[0])
    for r in rows:
        r["p99_vs_1"] = round(r["rt_p99_ms"] / base["rt_p99_ms"], 2)
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    head = (f"{'cells':>5} {'actions':>7} {'made':>9} {'rt p50':>8} {'rt p99':>8} {'p99/1':>6} "
            f"{'act/s':>7} {'cpu%/cell':>9} {'rss/cell':>8} {'assign p50':>10} "
            f"{'assign max':>10} {'order rt max':>12} {'assigned':>8} {'idle max':>8} "
            f"{'view p50':>8} {'view p99':>8}")
    print(head)
    def s(v: float | None) -> str:
        return "-" if v is None else f"{v:.3f}s"

    for r in rows:
        print(f"{r['cells']:>5} {r['actions']:>7} {r['products']:>4}/{r['expected']:<4} "
              f"{r['rt_p50_ms']:>6.1f}ms {r['rt_p99_ms']:>6.1f}ms {r['p99_vs_1']:>5.2f}x "
              f"{r['actions_per_s']:>7.1f} {r['cpu_pct_per_cell']:>8.1f}% "
              f"{r['rss_mib_per_cell']:>5.0f}MiB {s(r['assign_p50_s']):>10} "
              f"{s(r['assign_max_s']):>10} {s(r['order_rt_max_s']):>12} "
              f"{r['orders_assigned']:>8} {s(r['assign_idle_max_s']):>8} "
              f"{r['view_p50_ms']:>6.1f}ms {r['view_p99_ms']:>6.1f}ms")
    print(f"time scale {args.time_scale:g}; {args.units} finished parts per cell; "
          f"{args.orders} orders to the factory while loaded")
    for r in rows:
        for p in r["problems"] + [f"refused: {x}" for x in r["refusals"]]:
            print(f"{r['cells']} cells: {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
