"""`shopfloor run | status | watch | order | sim-agents`: the factory-floor daemon and its tools."""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from runtime.bus.messages import Event, Order
from runtime.bus.session import ZenohBus
from runtime.cell.model import Cell
from runtime.cli._common import bus_config as _bus_config
from runtime.cli._common import bus_options as _bus_options
from runtime.cli._common import open_bus, open_cell
from runtime.cli._common import team_bus as _team_bus
from runtime.errors import ShopfloorError
from runtime.planning.solve import PLANNERS
from runtime.signals import Shutdown

if TYPE_CHECKING:
    from agents.human import Responder

def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run", help="run a cell's plan live on the bus (the daemon)",
        description="Plan the goal, dispatch the plan over Zenoh, follow every agent's status "
        "and heartbeat, and replan on failures, timeouts, lost agents, knowledge updates and "
        "new orders. Every event goes to a checksummed, fsync'd journal; --resume continues "
        "after a crash without redoing or forgetting an action. One daemon per journal and "
        "per cell on a bus: a second one exits 1 naming the first.")
    p.add_argument("cell")
    p.add_argument("--cycles", type=int, default=1, help="production cycles (default 1)")
    p.add_argument("--sim-agents", action="store_true",
                   help="start simulated arms and a scripted worker in this process")
    p.add_argument("--time-scale", type=float, default=0.02,
                   help="multiply the cell's action durations (default 0.02: a fast rehearsal)")
    p.add_argument("--inject", action="append", default=[], metavar="AGENT:KIND:K",
                   help="fault for a simulated agent's K-th command: fail, hang, crash, silent "
                   "(e.g. robot1:fail:2); repeatable")
    p.add_argument("--franka", action="append", default=[], metavar="ROBOT=CONFIG[@HOST]",
                   help="with --sim-agents: drive ROBOT through libfranka with this adapter "
                   "config (e.g. robot1=deploy/franka_robot1.yaml@127.0.0.2); repeatable. "
                   "Use --time-scale 1: real arms take real time")
    p.add_argument("--human", choices=("scripted", "console", "speech"), default="scripted",
                   help="with --sim-agents: how the worker gets orders and answers: a script "
                   "(default), the text console, or speech (falls back to the console when "
                   "no audio device is found)")
    p.add_argument("--audio-in", metavar="DIR",
                   help="with --human speech: the worker's answers, one WAV per order")
    p.add_argument("--audio-out", metavar="DIR",
                   help="with --human speech: write each spoken order as a WAV here")
    p.add_argument("--journal", help="journal file (default .shopfloor/<cell>.journal)")
    p.add_argument("--resume", nargs="?", const=True, default=False, choices=("auto",),
                   help="continue the run recorded in the journal; '--resume auto': only if "
                   "it is unfinished (no end record), else start a new run (for services)")
    _bus_options(p, listen=True)
    p.add_argument("--planner", default="fd-opt", choices=PLANNERS)
    p.add_argument("--time-limit", type=float, default=60.0, help="planning budget per plan, s")
    p.add_argument("--computed", action="store_true", help="costs without pinned terms")
    p.add_argument("--keep-running", action="store_true",
                   help="stay up after the goal is reached, waiting for orders (until SIGTERM)")
    p.add_argument("--max-seconds", type=float, help="give up after this long (default: generous)")
    p.add_argument("--json", action="store_true", help="end with one JSON report on stdout")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(handler=cmd_run)

    p = sub.add_parser("status", help="ask a running daemon for its state",
                       description="Query the daemon's state over the bus.")
    p.add_argument("cell")
    _bus_options(p)
    p.add_argument("--timeout", type=float, default=3.0)
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=cmd_status)

    p = sub.add_parser("watch", help="follow a running daemon's events",
                       description="Print the daemon's events with a progress line: actions "
                       "done/total, plan version, cost so far. Ends when the run finishes.")
    p.add_argument("cell")
    _bus_options(p)
    p.add_argument("--seconds", type=float, default=3600.0, help="stop after this long")
    p.set_defaults(handler=cmd_watch)

    p = sub.add_parser("order", help="add goals to a running daemon",
                       description="Send new goals to the daemon, which replans for them.")
    osub = p.add_subparsers(dest="verb", required=True)
    add = osub.add_parser("add", help="add COUNT parts of KIND at location AT")
    add.add_argument("cell")
    add.add_argument("kind")
    add.add_argument("at")
    add.add_argument("--count", type=int, default=1)
    _bus_options(add)
    add.set_defaults(handler=cmd_order)

    p = sub.add_parser("sim-agents", help="run simulated arms and scripted workers for a cell",
                       description="The --sim-agents team of `shopfloor run` as its own "
                       "process, so it survives a daemon restart. Runs until SIGTERM. Each "
                       "agent keeps its own execution journal, so after its restart it "
                       "answers for what it did and never runs an action twice.")
    p.add_argument("cell")
    p.add_argument("--time-scale", type=float,
                   help="accepted for old scripts and ignored: agents no longer rescale; each "
                   "command carries its duration, already scaled by the daemon's --time-scale")
    p.add_argument("--inject", action="append", default=[], metavar="AGENT:KIND:K")
    p.add_argument("--journal-dir", metavar="DIR", default=".shopfloor/agents",
                   help="where each agent keeps its journal, <cell>.<agent>.journal "
                   "(default .shopfloor/agents)")
    _bus_options(p, identity="each agent's own identity")
    p.set_defaults(handler=cmd_sim_agents)


def _faults(specs: list[str]) -> dict:
    from agents.sim import parse_fault

    faults: dict[str, list] = {}
    for spec in specs:
        agent, fault = parse_fault(spec)
        faults.setdefault(agent, []).append(fault)
    return faults


def _responder(args: argparse.Namespace, cell: Cell) -> Callable[[], Responder] | None:
    """How the in-process worker is addressed: None for the script, else console or speech."""
    if args.human == "scripted":
        return None
    from hmi.phrasing import Phrasebook
    from hmi.responders import build_responder  # the speech stack loads only when asked for

    return lambda: build_responder(Phrasebook(cell.hmi_templates), console=args.human == "console",
                                   audio_in=args.audio_in, audio_out=args.audio_out,
                                   console_out=sys.stderr)


def cmd_run(args: argparse.Namespace) -> int:
    from agents.team import start_team, stop_team
    from runtime.exec.daemon import Daemon, RunOptions

    cell = open_cell(args.cell)
    if args.cycles < 1:
        raise ShopfloorError(f"--cycles must be at least 1, got {args.cycles}")
    if not args.time_scale >= 0:
        raise ShopfloorError(f"--time-scale must be >= 0, got {args.time_scale}")
    faults = _faults(args.inject)
    unknown = sorted(set(faults) - set(cell.agents))
    if unknown:
        raise ShopfloorError(f"--inject: unknown agent(s) {', '.join(unknown)}")
    if (faults or args.franka or args.human != "scripted") and not args.sim_agents:
        raise ShopfloorError("--inject, --franka and --human need --sim-agents (the in-process team)")
    if args.audio_in and args.human != "speech":
        raise ShopfloorError("--audio-in goes with --human speech")
    franka = {}
    for spec in args.franka:
        robot, sep, rest = spec.partition("=")
        config, _, host = rest.partition("@")
        if not sep or robot not in cell.agents or not cell.agents[robot].is_robot:
            raise ShopfloorError(f"--franka {spec!r}: expected ROBOT=CONFIG[@HOST] for a robot "
                                 "of the cell")
        franka[robot] = (config, host or None)

    def say(msg: str) -> None:
        if not args.quiet:
            print(f"[run] {msg}", file=sys.stderr, flush=True)

    options = RunOptions(cycles=args.cycles, computed=args.computed, planner=args.planner,
                         time_limit=args.time_limit, time_scale=args.time_scale,
                         keep_running=args.keep_running, max_seconds=args.max_seconds,
                         journal=Path(args.journal) if args.journal else None,
                         resume=args.resume)
    config = _bus_config(args, daemon=True)
    daemon = Daemon(cell, options, say=say)  # the lock first: a second daemon stops here
    team, team_bus = [], None
    try:
        with Shutdown() as stop, ZenohBus.open(config, cell.name) as bus:
            try:
                daemon.attach(bus)
                if args.sim_agents:
                    team_bus = _team_bus(args, config, cell)
                    # No time scale here: each command carries its duration, scaled once
                    # by the daemon, and the agents run it as given. Their own execution
                    # journals sit beside the daemon's, so a resumed run asks agents that
                    # remember what they did.
                    team = start_team(cell, team_bus, faults=faults, franka=franka,
                                      responder=_responder(args, cell),
                                      journal_dir=daemon.journal_path.parent / "agents")
                say(f"bus: {config.describe()}; waiting for {len(cell.agents)} agents")
                report = daemon.run_until(stop).to_json()
            finally:
                stop_team(team)
                if team_bus is not None:
                    team_bus.close()
                daemon.close()
    finally:
        daemon.close()
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        _print_report(report)
    return 0 if report["goal_reached"] else 4


def _print_report(report: dict) -> None:
    print(f"{'#':>3}  {'agents':<16} {'action':<10} {'status':<10} {'v':>2}  args")
    for i, e in enumerate(report["executed"], 1):
        print(f"{i:>3}  {','.join(e['agents']):<16} {e['action']:<10} {e['status']:<10} "
              f"{e['plan_version']:>2}  {' '.join(e['args'])}"
              + (f"  ({e['reason']})" if e["reason"] else ""))
    for r in report["replans"]:
        print(f"replan -> v{r['plan_version']}: {r['trigger']}: {r['detail']}")
    stored = [a for a in report["final_state"] if a[0] == "at"]
    print(f"{'goal reached' if report['goal_reached'] else 'goal NOT reached'}: "
          f"{report['reason']}; cost {report['cost']:.3f}; {report['plan_versions']} plan version(s)")
    print("final: " + ", ".join(f"{p} at {loc}" for _, p, loc in stored))
    print(f"run {report['run_id']}; journal: {report['journal']}")


def cmd_status(args: argparse.Namespace) -> int:
    cell = open_cell(args.cell)
    with ZenohBus.open(_bus_config(args, daemon=False), cell.name) as bus:
        state = bus.query_state(timeout=args.timeout)
    if state is None:
        raise ShopfloorError(f"no daemon answered for cell {cell.name} within {args.timeout:g} s")
    if args.json:
        print(json.dumps(state, indent=2))
        return 0
    who = state.get("daemon") or {}
    print(f"{state['cell']}: run {state.get('run_id')}, plan v{state['plan_version']}, "
          f"{state['done']}/{state['total']} actions done, cost so far "
          f"{state['cost_so_far']:.3f} (daemon on {who.get('host')}, pid {who.get('pid')}, "
          f"since {who.get('started')})")
    for r in state["running"]:
        print(f"  running {r['action_id']}: {r['what']}")
    for agent, why in sorted((state.get("missing") or {}).items()):
        print(f"  waiting for {agent}: {why}")
    if state["no_plan"]:
        print(f"  NO PLAN: {state['no_plan']}")
    if state.get("held"):
        print(f"  HOLD: journal cannot be written: {state['held']}")
    rejected = state.get("rejected") or {}
    if rejected.get("count"):
        print(f"  refused {rejected['count']} message(s), {rejected['security']} of them "
              "security events; the last:")
        for r in rejected["last"]:
            tag = "SECURITY " if r["security"] else ""
            print(f"    {tag}{r['type'] or 'message'} {r['key'] or r['agent'] or ''}: "
                  f"{r['reason']}")
    return 0


def _event_line(msg: Event) -> str:
    """One line of `shopfloor watch` for a daemon event."""
    data = msg.data
    match msg.kind:
        case "dispatch":
            return f"-> {data['action_id']} {data['what']}"
        case "done":
            return f"<- {data['action_id']} {data['result']} {data['what']}"
        case "late":
            applied = "applied" if data["applied"] else f"NOT applied: {data['reason']}"
            return f"<- {data['action_id']} succeeded after its timeout ({applied}) {data['what']}"
        case "replan":
            return f"replan ({data['trigger']}): {data['outcome']} {data['reason']}"
        case "rejected" | "order_rejected":
            tag = "SECURITY " if data.get("security") else ""
            what = data.get("type") or "message"
            where = data.get("key") or data.get("agent") or ""
            return f"{tag}refused {what} {where}: {data['reason']}".replace("  ", " ")
        case "unreachable" | "lost":
            return f"{data['agent']} {msg.kind}: no heartbeat for {data['silent_s']} s"
        case "back" | "reachable" | "restarted":
            return f"{data['agent']} {msg.kind}"
        case "failing":
            return f"{data['agent']} keeps failing: {data['cause']}"
        case "holding":
            who = ", ".join(f"{a} ({why})" for a, why in sorted(data["missing"].items()))
            return f"holding: no plan without {who}"
        case "journal_held":
            return f"HOLD: journal cannot be written: {data['error']}"
        case "journal_ok":
            return f"journal writable again after {data['held_s']} s"
        case "finished":
            return f"finished: {data['reason']}"
    return f"{msg.kind}: {json.dumps(data)}"


def cmd_watch(args: argparse.Namespace) -> int:
    cell = open_cell(args.cell)
    finished = threading.Event()
    progress = {"done": 0, "total": 0, "version": 0, "cost": 0.0}

    def on_event(msg) -> None:
        if not isinstance(msg, Event):
            return
        if msg.kind == "finished":
            finished.set()
        try:
            line = _event_line(msg)
        except (KeyError, TypeError, AttributeError):  # an event not as the daemon sends them
            line = f"{msg.kind}: {json.dumps(msg.data)}"
        print(f"[v{msg.plan_version}] {line}", flush=True)

    with ZenohBus.open(_bus_config(args, daemon=False), cell.name) as bus:
        bus.subscribe(bus.keys.events(), on_event)
        end = time.monotonic() + args.seconds
        while not finished.is_set() and time.monotonic() < end:
            state = bus.query_state(timeout=1.0)
            if state:
                progress.update(done=state["done"], total=state["total"],
                                version=state["plan_version"], cost=state["cost_so_far"])
                print(f"[progress] {progress['done']}/{progress['total']} actions, plan "
                      f"v{progress['version']}, cost {progress['cost']:.3f}", file=sys.stderr,
                      flush=True)
            finished.wait(1.0)
    return 0


def cmd_order(args: argparse.Namespace) -> int:
    cell = open_cell(args.cell)
    if args.kind not in cell.kinds():
        raise ShopfloorError(f"unknown kind '{args.kind}' (known: {', '.join(cell.kinds())})")
    if args.at not in cell.locations:
        raise ShopfloorError(f"unknown location '{args.at}' (known: {', '.join(cell.locations)})")
    if args.count < 1:
        raise ShopfloorError(f"--count must be at least 1, got {args.count}")
    with open_bus(args, cell) as bus:
        if not bus.wait_for_subscriber(bus.keys.order(), timeout=5.0):
            raise ShopfloorError(f"no daemon for cell {cell.name} is listening for orders")
        bus.publish(bus.keys.order(), Order(cell=cell.name, goal=[
            {"kind": args.kind, "at": args.at, "count": args.count}]))
        time.sleep(0.2)  # let the put leave before the session closes
    print(f"ordered {args.count} {args.kind} at {args.at}")
    return 0


def cmd_sim_agents(args: argparse.Namespace) -> int:
    from agents.team import start_team, stop_team

    cell = open_cell(args.cell)
    if args.time_scale is not None:
        print("shopfloor sim-agents: --time-scale is ignored: the daemon's --time-scale already "
              "scales every command's duration", file=sys.stderr, flush=True)
    if args.identity:
        raise ShopfloorError("sim-agents: each agent speaks as itself; --as does not apply")
    config = _bus_config(args, daemon=False)
    with Shutdown() as stop, _team_bus(args, config, cell) as bus:
        team = start_team(cell, bus, faults=_faults(args.inject), journal_dir=args.journal_dir)
        print(f"shopfloor sim-agents {cell.name}: {', '.join(cell.agents)} ready", flush=True)
        try:
            if not stop.wait(until=lambda: all(a.dead for a in team)):
                return 1
        finally:
            stop_team(team)
    return 0


