"""Runtime benchmark: bus round trip, replanning latency after a knowledge update, throughput.

    .venv/bin/python -m benchmarks.runtime [--n 500] [--cycles 100] [--replans 3]

- round trip: command -> succeeded status, daemon and a time_scale-0 SimArm as two peer
  sessions in one process (target p50 < 1 ms); benchmarks/runtime_bus.py has more topologies.
- replanning: a `shopfloor run` daemon on the paper cell gets `knowledge/robot2` right after
  its first plan; measured from publishing the update to receiving plan v2 (target < 300 ms).
- throughput: a 100-cycle run with zero-duration simulated actions, actions per second of
  execution, planning time excluded (target > 200/s).
- anytime replanning: the three-robot, two-worker cell (domains/five_agents), a failure
  injected into arm_mid's first command; the daemon and the simulated team as two peer
  sessions on loopback. Measured from the failure's `done` event to the `plan` event of the
  next version (time to adopt, target < 1 s of planning) and to the moment that version is
  proven or bounded (its `plan` event if proven at once, else its `proof` event). Then the
  planning alone, from one failure state (the optimal first plan's first batch dispatched,
  arm_mid's pick in it failed and banned): the quick phase (1 s budget, x4 until a plan)
  and the background's proof, against one call with the full budget (the single-phase
  replanning of before).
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
from runtime.bus.messages import Event, Knowledge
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


def anytime_replan(tmp: Path, quick: float, full: float) -> dict:
    """Time to adopt and to prove the plan after an injected failure (see the docstring)."""
    import threading

    from agents.sim import Fault
    from agents.team import start_team, stop_team
    from runtime.cell.loader import load_cell
    from runtime.exec.daemon import Daemon, RunOptions
    from runtime.signals import Shutdown

    cell = load_cell(REPO / "domains" / "five_agents")
    ep = f"tcp/127.0.0.1:{free_port()}"
    seen: dict[str, float] = {}
    proven: dict[int, dict] = {}
    done = threading.Event()

    def on_event(msg) -> None:
        if not isinstance(msg, Event):
            return
        now = time.perf_counter()
        data = msg.data
        if msg.kind == "done" and data["result"] == "failed" and "failed" not in seen:
            seen["failed"] = now
        elif msg.kind == "plan" and "failed" in seen and "adopted" not in seen:
            seen["adopted"], seen["version"] = now, data["plan_version"]
            proven.update({0: data})
            if data["proven"]:
                seen["settled"] = now
                done.set()
        elif msg.kind == "proof" and data["plan_version"] == seen.get("version"):
            seen["settled"] = now
            proven.update({0: {**proven[0], **data}})
            done.set()

    options = RunOptions(time_scale=0.1, journal=tmp / f"anytime-{quick:g}.journal",
                         quick_limit=quick, time_limit=full, keep_running=True)
    daemon = Daemon(cell, options)
    team: list = []
    with ZenohBus.open(BusConfig(mode="peer", listen=[ep]), cell.name) as bus, \
            ZenohBus.open(BusConfig(mode="peer", connect=[ep]), cell.name) as team_bus:
        try:
            bus.subscribe(bus.keys.events(), on_event)
            daemon.attach(bus)
            team = start_team(cell, team_bus, faults={"arm_mid": [Fault("fail", 1)]},
                              journal_dir=tmp / f"agents-{quick:g}")
            worker = threading.Thread(target=daemon.run_until, args=(Shutdown(),), daemon=True)
            worker.start()
            done.wait(full + 120)
            daemon.dispatcher.stop()
            worker.join(30)
        finally:
            stop_team(team)
            daemon.close()
    if "adopted" not in seen:
        raise SystemExit("anytime benchmark: no plan after the failure")
    status = proven[0]
    return {"adopt_s": seen["adopted"] - seen["failed"],
            "settled_s": seen.get("settled", float("nan")) - seen["failed"],
            "proven": status["proven"], "lower_bound": status["lower_bound"],
            "cost": status["cost"]}


def anytime_isolated(full: float) -> dict:
    """Quick phase and background against single-phase replanning, from one failure state."""
    from runtime.cell.loader import load_cell
    from runtime.exec.anytime import Background, Problem, QuickJob
    from runtime.exec.knowledge import KnowledgeBase
    from runtime.exec.replan import replan
    from runtime.planning import solve as solving
    from runtime.planning.plan import cost_place
    from runtime.planning.schedule import precedence

    cell = load_cell(REPO / "domains" / "five_agents")
    kb = KnowledgeBase.at_start(cell, 1)
    first = solving.solve(cell, kb.state, kb.goal, time_limit=full)
    after = precedence(first.steps)
    batch = [s for s in first.steps if not after[s.index]]
    failed = next(s for s in batch if "arm_mid" in s.agents)
    for step in batch:
        if step is not failed:
            kb.apply(step)
    kb.banned.add(cost_place(failed))
    problem = Problem.of(kb, kb.state, frozenset())

    def cold() -> None:
        solving._SOLVED.clear()  # each measurement as a freshly restarted daemon's would be

    cold()
    start = time.perf_counter()
    job = QuickJob(problem, None, planner="fd-opt", quick=1.0, full=full, keep_if_no_worse=False,
                   relaxation_first=True)  # as the dispatcher does for a replan
    job.wait(2 * full)
    adopt = time.perf_counter() - start
    quick = job.decision.plan
    proof, status = adopt, quick
    if not quick.optimal:
        background = Background(problem, planner="fd-opt", time_limit=full, plan_version=1)
        background.wait(full + 30)
        proof, status = time.perf_counter() - start, background.outcome.plan or quick
    cold()
    start = time.perf_counter()
    single = replan(kb, kb.state, None, planner="fd-opt", time_limit=full).plan
    single_s = time.perf_counter() - start
    return {"adopt_s": adopt, "proof_s": proof, "quick": quick, "status": status,
            "single_s": single_s, "single": single}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--n", type=int, default=500, help="round trips")
    ap.add_argument("--cycles", type=int, default=100, help="cycles for the throughput run")
    ap.add_argument("--replans", type=int, default=3, help="replanning measurements")
    ap.add_argument("--time-limit", type=float, default=60.0,
                    help="full planning budget of the anytime rows (the daemon's default)")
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
        print("[bench] anytime replanning after a failure on five_agents ...", file=sys.stderr,
              flush=True)
        at = anytime_replan(tmp, 1.0, args.time_limit)
        iso = anytime_isolated(args.time_limit)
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
        ("five_agents failure, live: time to adopt a plan", f"{at['adopt_s']:.2f} s", "< 1 s",
         at["adopt_s"] < 1.0),
        ("  time until that plan is proven or bounded", f"{at['settled_s']:.2f} s", "", None),
        ("  its status", _status(at), "", None),
        ("five_agents failure state: quick plan", f"{iso['adopt_s']:.2f} s", "< 1 s",
         iso["adopt_s"] < 1.0),
        ("  its status", _plan_status(iso["quick"]), "", None),
        ("  proven or bounded by the background", f"{iso['proof_s']:.2f} s", "", None),
        ("  then", _plan_status(iso["status"]), "", None),
        ("  single phase, full budget (before)", f"{iso['single_s']:.2f} s", "", None),
        ("  its status", _plan_status(iso["single"]), "", None),
    ]
    print(f"{'measure':<44} {'value':>16} {'target':>10}  met")
    for name, value, target, ok in rows:
        print(f"{name:<44} {value:>16} {target:>10}  {'' if ok is None else ('yes' if ok else 'NO')}")
    return 0


def _plan_status(plan) -> str:
    if plan is None:
        return "no plan"
    bound = "none" if plan.lower_bound is None else f"{plan.lower_bound:.2f}"
    return f"{'proven' if plan.optimal else 'bound ' + bound} @ {plan.total_cost:.2f}"


def _status(row: dict) -> str:
    bound = "none" if row["lower_bound"] is None else f"{row['lower_bound']:.2f}"
    return f"{'proven' if row['proven'] else 'bound ' + bound} @ {row['cost']:.2f}"


if __name__ == "__main__":
    sys.exit(main())
