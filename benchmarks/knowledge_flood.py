"""A knowledge flood must not starve dispatch: throughput and memory under 0, 20 and 200
knowledge updates a second.

    .venv/bin/python -m benchmarks.knowledge_flood [--cycles N] [--rates 0 20 200] [--json]

Each row is one run of the paper cell in a fresh cluster of processes on loopback
(`shopfloor router`, `shopfloor sim-agents`, `shopfloor run` at --time-scale 0.02, as the
chaos suite runs it), while a raw publisher sends robot2 `base_pose_at_workspace` toggles
(known, unknown, ...) at the given rate for the whole run, as a flapping sensor would on
the agent's own key. It reports the run's wall time and its throughput (actions a second)
against the run without a flood, how many replans and journal records the flood cost, the
journal's size, and the daemon's RSS from its first action done to the end. Target: at 200 updates a
second, throughput within 1.5x of no flood, RSS flat.

Progress goes to stderr, the table (or JSON) to stdout.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from lab.chaos import Cluster
from lab.raw_publisher import Forge, wire
from runtime.exec.journal import DONE, KNOWLEDGE, REPLAN

ITEM, AGENT = "base_pose_at_workspace", "robot2"


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def one_run(rate: float, cycles: int, tmp: Path) -> dict[str, Any]:
    with Cluster(tmp, cycles=cycles, max_seconds=600.0) as c:
        c.start()
        stop, sent, samples = threading.Event(), [0], []
        d = c.daemon()
        began = time.monotonic()

        def flood() -> None:
            with c.raw() as raw:
                key, forge = raw.keys.knowledge(AGENT), Forge(c.cell.name)
                payloads = [wire(forge.knowledge(AGENT, ITEM, known=k)) for k in (True, False)]
                next_at = time.monotonic()
                while not stop.is_set():
                    raw.put(key, payloads[sent[0] % 2])
                    sent[0] += 1
                    next_at += 1.0 / rate
                    stop.wait(max(0.0, next_at - time.monotonic()))

        def sample() -> None:  # from the first action done: the start-up is not the flood's
            while not stop.wait(0.5):
                if not samples and not any(r["kind"] == DONE for r in c.records()):
                    continue
                value = rss_mb(d.popen.pid)
                if value is not None:
                    samples.append(value)

        threads = [threading.Thread(target=sample, daemon=True)]
        if rate > 0:
            threads.append(threading.Thread(target=flood, daemon=True))
        for t in threads:
            t.start()
        end = c.finish(d)
        seconds = time.monotonic() - began
        stop.set()
        for t in threads:
            t.join(5)
        records = c.records()
        size = c.journal.stat().st_size if c.journal.exists() else 0
        if end.report is None:
            print(f"[flood]   the daemon ended without a report (exit {end.code}): "
                  f"{end.log[-800:]}", file=sys.stderr)
    done = sum(r["kind"] == DONE and r["data"]["result"] == "succeeded" for r in records)
    return {"rate": rate, "goal_reached": bool(end.report and end.report["goal_reached"]),
            "seconds": round(seconds, 2), "actions": done,
            "actions_per_s": round(done / seconds, 2) if seconds else None,
            "updates_sent": sent[0], "replans": sum(r["kind"] == REPLAN for r in records),
            "knowledge_records": sum(r["kind"] == KNOWLEDGE for r in records),
            "journal_kb": round(size / 1024, 1),
            "rss_first_mb": round(samples[0], 1) if samples else None,
            "rss_last_mb": round(samples[-1], 1) if samples else None}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cycles", type=int, default=5, help="paper-cell cycles (default 5)")
    parser.add_argument("--rates", type=float, nargs="+", default=[0.0, 20.0, 200.0],
                        help="updates a second, one run each (default 0 20 200)")
    parser.add_argument("--json", action="store_true", help="print the rows as JSON")
    args = parser.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory(prefix="flood-") as tmp:
        for i, rate in enumerate(args.rates):
            print(f"[flood] {rate:g} updates/s, {args.cycles} cycles ...", file=sys.stderr)
            rows.append(one_run(rate, args.cycles, Path(tmp) / f"run{i}"))
            print(f"[flood]   {rows[-1]}", file=sys.stderr)
    calm = next((r for r in rows if r["rate"] == 0), None)
    for r in rows:
        r["slowdown"] = round(calm["actions_per_s"] / r["actions_per_s"], 2) if (
            calm and r["actions_per_s"]) else None
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    head = ("updates/s", "goal", "s", "actions/s", "slowdown", "sent", "replans",
            "knowledge recs", "journal KB", "RSS first→last MB")
    print(" | ".join(head))
    print(" | ".join("---" for _ in head))
    for r in rows:
        print(" | ".join(str(v) for v in (
            f"{r['rate']:g}", "yes" if r["goal_reached"] else "NO", r["seconds"],
            r["actions_per_s"], f"{r['slowdown']}x", r["updates_sent"], r["replans"],
            r["knowledge_records"], r["journal_kb"],
            f"{r['rss_first_mb']}→{r['rss_last_mb']}")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
