"""`shopfloor run | status | watch | sim-agents`: the factory-floor daemon and its tools."""

from __future__ import annotations

import argparse
import contextlib
import faulthandler
import json
import logging
import os
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from runtime import logs
from runtime.bus.messages import ACTION_ID
from runtime.bus.session import ZenohBus
from runtime.cell.model import AdapterChoice, Cell
from runtime.cli._common import bus_config as _bus_config
from runtime.cli._common import bus_options as _bus_options
from runtime.cli._common import (
    cell_of,
    factory_option,
    http_address,
    http_options,
    non_negative_float,
    positive_float,
    positive_int,
)
from runtime.cli._common import team_bus as _team_bus
from runtime.cli._monitor import (
    STALE_S,
    LineView,
    PanelView,
    follow,
    progress_text,
    status_lines,
    terminal_width,
)
from runtime.errors import NoDaemonError, ShopfloorError
from runtime.planning.solve import PLANNERS
from runtime.signals import Shutdown
from runtime.systemd import Notifier

if TYPE_CHECKING:
    from agents.human import Responder
    from hmi.console import WorkerTerminal
    from runtime.exec.daemon import Daemon, RunOptions

STATUS_EVERY_S = 5.0  # between the progress lines systemd shows in `systemctl status`


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run", help="run a cell's plan live on the bus (the daemon)",
        description="Plan the goal, dispatch the plan over Zenoh, follow every agent's status "
        "and heartbeat, and replan on failures, timeouts, lost agents, knowledge updates and "
        "new orders. Every event goes to a checksummed, fsync'd journal; --resume continues "
        "after a crash without redoing or forgetting an action. One daemon per journal and "
        "per cell on a bus: a second one exits 1 naming the first.")
    p.add_argument("cell")
    p.add_argument("--cycles", type=positive_int, default=1,
                   help="production cycles: the cell's goal N times over (default 1)")
    p.add_argument("--sim-agents", action="store_true",
                   help="start the cell's agents in this process, each as the adapter kind "
                   "its `adapter:` in the cell file names (default: simulated arms and a "
                   "scripted worker; kinds: `shopfloor agent --help`)")
    p.add_argument("--time-scale", type=non_negative_float, default=0.02,
                   help="multiply the cell's action durations (default 0.02: a fast rehearsal)")
    p.add_argument("--inject", action="append", default=[], metavar="AGENT:KIND:K",
                   help="fault for a simulated agent's K-th command: fail, hang, crash, silent "
                   "(e.g. robot1:fail:2); repeatable")
    p.add_argument("--franka", action="append", default=[], metavar="ROBOT=CONFIG[@HOST]",
                   help="with --sim-agents: drive ROBOT through libfranka with this arm "
                   "file (e.g. robot1=deploy/franka_robot1.yaml@127.0.0.2), as `adapter: "
                   "{kind: franka, config: FILE, host: HOST}` in the cell file would; "
                   "repeatable. "
                   "Use --time-scale 1: real arms take real time")
    p.add_argument("--human", choices=("scripted", "console", "speech", "screen"),
                   default="scripted",
                   help="with --sim-agents: how the worker gets orders and answers: a script "
                   "(default), the text console, speech (falls back to the console when "
                   "no audio device is found), or the worker screen in a browser (--screen)")
    p.add_argument("--screen", metavar="HOST:PORT", type=http_address, default=("127.0.0.1", 8090),
                   help="with --human screen: where the worker screen is served (default "
                   "127.0.0.1:8090; port 0 picks a free one, logged at start)")
    p.add_argument("--audio-in", metavar="DIR",
                   help="with --human speech: the worker's answers, one WAV per order")
    p.add_argument("--audio-out", metavar="DIR",
                   help="with --human speech: write each spoken order as a WAV here")
    p.add_argument("--journal", help="journal file (default .shopfloor/<cell>.journal)")
    p.add_argument("--resume", nargs="?", const=True, default=False, choices=("auto",),
                   help="continue the run recorded in the journal; '--resume auto': only if "
                   "it is unfinished (no end record), else start a new run (for services)")
    _bus_options(p, listen=True)
    p.add_argument("--planner", default="fd-opt", choices=PLANNERS,
                   help="the planner of every plan and replan (default fd-opt: optimal, "
                   "proven with a lower bound; see `shopfloor plan --help`)")
    p.add_argument("--time-limit", type=positive_float, default=60.0,
                   help="planning budget per plan, s (wall clock; default 60)")
    p.add_argument("--quick-limit", type=positive_float, default=None,
                   help="the budget of the plan adopted at once, s (default 1): a plan "
                   "not proven optimal by then is adopted and its proof, or a better plan, is "
                   "sought in the background")
    p.add_argument("--computed", action="store_true", help="costs without pinned terms")
    p.add_argument("--keep-running", action="store_true",
                   help="stay up after the goal is reached, waiting for orders (until SIGTERM)")
    p.add_argument("--max-seconds", type=positive_float, help="give up after this long (default: generous)")
    p.add_argument("--json", action="store_true", help="end with one JSON report on stdout")
    p.add_argument("--quiet", action="store_true",
                   help="log only warnings and errors (no progress lines)")
    p.add_argument("--log-file", metavar="FILE",
                   help="append the log to FILE instead of stderr; with --human console on the "
                   "terminal that is also stderr, the log goes to <journal>.log by default, so "
                   "that the worker's dialogue stays alone on the terminal")
    p.add_argument("--http", metavar="HOST:PORT", type=http_address,
                   help="serve the dashboard (and /metrics) on HOST:PORT from this daemon; "
                   "a bare :PORT or PORT binds 127.0.0.1 (port 0: any free one)")
    p.add_argument("--read-only", action="store_true",
                   help="with --http: show the controls greyed out and refuse them")
    http_options(p)
    factory_option(p)
    p.set_defaults(handler=cmd_run)

    p = sub.add_parser("status", help="ask a running daemon for its state",
                       description="Query the daemon's state over the bus: the run, the plan "
                       "version (proven optimal, or its lower bound), paused or not, one row "
                       "per agent (state, current action, progress, heartbeat age, in or out "
                       "of service), open orders, and what it waits for or refused.")
    p.add_argument("cell")
    _bus_options(p)
    p.add_argument("--timeout", type=positive_float, default=3.0, help="wait this long for an answer, s")
    p.add_argument("--json", action="store_true", help="the daemon's state snapshot as JSON")
    factory_option(p)
    p.set_defaults(handler=cmd_status)

    p = sub.add_parser(
        "watch", help="follow a running daemon until it ends",
        description="Follow the daemon's events. On a terminal: a panel redrawn in place "
        "(progress, agents, the last events); otherwise (or --lines) one line per event on "
        "stdout and a progress line on stderr when progress changes. Ends with the run "
        "(exit 0); a daemon that stops answering (killed, hung, cut off the bus) ends it "
        "with exit 7, saying so; no daemon within --timeout: exit 7 too.")
    p.add_argument("cell")
    _bus_options(p)
    p.add_argument("--seconds", type=positive_float, default=3600.0, help="stop after this long")
    p.add_argument("--timeout", type=positive_float, default=10.0,
                   help="how long to look for the daemon at the start, s (default 10)")
    p.add_argument("--stale", type=positive_float, default=STALE_S, metavar="S",
                   help="a daemon whose state query goes unanswered this long stopped "
                   f"answering (default {STALE_S:g} s)")
    p.add_argument("--lines", action="store_true", help="one line per event even on a terminal")
    p.add_argument("--json", action="store_true", help="one JSON object per event on stdout")
    factory_option(p)
    p.set_defaults(handler=cmd_watch)

    p = sub.add_parser("sim-agents", help="run simulated arms and scripted workers for a cell",
                       description="The --sim-agents team of `shopfloor run` as its own "
                       "process, so it survives a daemon restart. Runs until SIGTERM. Each "
                       "agent is the adapter kind its `adapter:` in the cell file names "
                       "(default: a simulated arm per robot, a scripted worker). Each "
                       "agent keeps its own execution journal, so after its restart it "
                       "answers for what it did and never runs an action twice.")
    p.add_argument("cell")
    p.add_argument("--time-scale", type=float,
                   help="accepted for old scripts and ignored: agents no longer rescale; each "
                   "command carries its duration, already scaled by the daemon's --time-scale")
    p.add_argument("--inject", action="append", default=[], metavar="AGENT:KIND:K",
                   help="fault for an agent's K-th command: fail, hang, crash, silent (e.g. "
                   "robot1:fail:2); repeatable")
    p.add_argument("--journal-dir", metavar="DIR", default=".shopfloor/agents",
                   help="where each agent keeps its journal, <cell>.<agent>.journal "
                   "(default .shopfloor/agents)")
    _bus_options(p, identity="each agent's own identity")
    factory_option(p)
    p.set_defaults(handler=cmd_sim_agents)


def _faults(specs: list[str]) -> dict:
    from agents.sim import parse_fault

    faults: dict[str, list] = {}
    for spec in specs:
        agent, fault = parse_fault(spec)
        faults.setdefault(agent, []).append(fault)
    return faults


def _responder(args: argparse.Namespace, cell: Cell,
               terminal: WorkerTerminal | None) -> Callable[[], Responder] | None:
    """How the in-process worker is addressed: None for the script, else the console (on
    the worker's terminal) or speech."""
    if args.human == "scripted":
        return None
    from hmi.phrasing import Phrasebook

    phrasebook = Phrasebook(cell.hmi_templates)
    if args.human == "console":
        from hmi.console import ConsoleResponder

        return lambda: ConsoleResponder(phrasebook, stdin=terminal.stdin, stdout=terminal.stdout)
    if args.human == "screen":
        from hmi.screen import ScreenResponder
        from runtime.dashboard.auth import http_security

        worker = next(n for n, a in cell.agents.items() if not a.is_robot)
        guard, tls = http_security(args.screen[0], "--screen", args.secure, worker,
                                   insecure_http=args.insecure_http)

        def screen() -> Responder:
            responder = ScreenResponder(phrasebook, host=args.screen[0], port=args.screen[1],
                                        agent=worker, guard=guard, tls=tls)
            log = logging.getLogger("run")
            log.info("the worker screen: %s", responder.url)
            guard.announce(log, responder.url, "the worker screen ")
            logging.getLogger("run").info("the worker screen: %s", responder.url)
            return responder

        return screen
    from hmi.responders import build_responder  # the speech stack loads only when asked for

    return lambda: build_responder(phrasebook, audio_in=args.audio_in, audio_out=args.audio_out,
                                   console_out=terminal.stdout if terminal else sys.stderr)


class DaemonLog:
    """The daemon's `say`: its lines as records of the `run` logger at the given level,
    with the run's action ids as a structured field (`action_id`) for the JSON log."""

    def __init__(self) -> None:
        self.log = logging.getLogger("run")
        self._run_id: str | None = None

    def bind(self, cell: str, run_id: str) -> None:
        """From now on every JSON line names the cell and the run."""
        logs.bind(cell=cell, run_id=run_id)
        self._run_id = run_id

    def __call__(self, message: str, level: str = "info") -> None:
        found = ACTION_ID.search(message)
        if found and found["run"] != self._run_id:
            found = None
        self.log.log(logging.getLevelNamesMapping().get(level.upper(), logging.INFO), "%s",
                     message, extra={"action_id": found.group()} if found else None)


class Liveness:
    """The daemon's `on_tick`, called by its dispatcher loop: systemd hears READY=1 on the
    first tick (the loop runs: the daemon plans and dispatches), WATCHDOG=1 at half the
    watchdog period while ticks come, and now and then a STATUS line, `status()`. Ticks
    that stop (a hung loop) stop the pings, and systemd restarts the daemon."""

    def __init__(self, notifier: Notifier, status: Callable[[], str]) -> None:
        self.notifier, self.status = notifier, status
        self.ready = False
        self._next_status = 0.0

    def __call__(self) -> None:
        if not self.notifier.active:
            return
        if not self.ready:
            self.ready = True
            self.notifier.ready()
        self.notifier.watchdog()
        now = time.monotonic()
        if now >= self._next_status:
            self._next_status = now + STATUS_EVERY_S
            self.notifier.status(self.status())


def _progress(daemon: Daemon) -> str:
    """The daemon's progress in one line, for `systemctl status`."""
    state = daemon.dispatcher.snapshot()
    return f"run {state['run_id']}: {progress_text(state)}"


@contextlib.contextmanager
def _stderr_to(path: Path | None) -> Iterator[None]:
    """Standard error (the descriptor, so that every writer follows: the log, stray
    prints, native libraries) appended to `path` until the block ends; as is for None."""
    if path is None:
        yield
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    except OSError as err:
        raise ShopfloorError(f"--log-file {path}: cannot open: {err.strerror}") from err
    sys.stderr.flush()
    saved = os.dup(2)
    os.dup2(fd, 2)
    os.close(fd)
    try:
        yield
    finally:
        sys.stderr.flush()
        os.dup2(saved, 2)
        os.close(saved)


def _worker_terminal(args: argparse.Namespace, journal: Path) -> tuple[WorkerTerminal | None,
                                                                       Path | None]:
    """With --human console (or speech that will fall back to the console: no --audio-in,
    no input device): the worker's terminal (standard input's), and where the log goes:
    --log-file, else `<journal>.log` when standard error is that same terminal, so that no
    log line lands in the worker's dialogue. The console is refused without a terminal:
    nobody could answer."""
    log_file = Path(args.log_file) if args.log_file else None
    if args.human not in ("console", "speech"):
        return None, log_file
    from hmi.console import WorkerTerminal

    terminal = WorkerTerminal.of_stdin()
    if args.human == "speech":
        from hmi.audio import find_input_device

        if args.audio_in or find_input_device() is not None or terminal is None:
            return terminal, log_file  # speech, or a console without a terminal to keep clean
    elif terminal is None:
        raise ShopfloorError("--human console: standard input is not a terminal, so no worker "
                             "can answer here; run `shopfloor console --config WORKER.yaml` on "
                             "the worker's terminal instead (it joins this bus as the worker), "
                             "or use --human scripted")
    if log_file is None and terminal.shared_with(2):
        log_file = journal.with_name(journal.stem + ".log")
        print(f"shopfloor run: this terminal is the worker's console; the daemon logs to "
              f"{log_file}", file=terminal.stdout)
    return terminal, log_file


def cmd_run(args: argparse.Namespace) -> int:
    from runtime.exec.daemon import RunOptions, default_journal

    cell = cell_of(args)
    if args.factory:  # a factory's cell starts with its own cycles, then takes orders
        from runtime.factory.model import load_factory

        args.cycles = load_factory(args.factory).cell_of(args.cell).cycles
        args.keep_running = True
    faults = _faults(args.inject)
    unknown = sorted(set(faults) - set(cell.agents))
    if unknown:
        raise ShopfloorError(f"--inject: unknown agent(s) {', '.join(unknown)}")
    if (faults or args.franka or args.human != "scripted") and not args.sim_agents:
        raise ShopfloorError("--inject, --franka and --human need --sim-agents (the in-process team)")
    if args.audio_in and args.human != "speech":
        raise ShopfloorError("--audio-in goes with --human speech")
    adapters = _franka(args.franka, cell)
    if args.quiet:
        logging.getLogger("run").setLevel(logging.WARNING)
    options = RunOptions(cycles=args.cycles, computed=args.computed, planner=args.planner,
                         time_limit=args.time_limit, time_scale=args.time_scale,
                         keep_running=args.keep_running, max_seconds=args.max_seconds,
                         journal=Path(args.journal) if args.journal else None,
                         resume=args.resume,
                         **({} if args.quick_limit is None else {"quick_limit": args.quick_limit}))
    terminal, log_file = _worker_terminal(args, options.journal or default_journal(cell))
    try:
        with _stderr_to(log_file):
            report = _run_daemon(args, cell, options, terminal, adapters, faults)
    finally:
        if terminal is not None:
            terminal.close()
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        same = f"shopfloor plan {args.cell} --cycles {args.cycles} --planner {args.planner}" \
            + (" --computed" if args.computed else "")
        print("\n".join(report_lines(report, same)))
    return 0 if report["goal_reached"] else 4


def _franka(specs: list[str], cell: Cell) -> dict[str, AdapterChoice]:
    """`--franka ROBOT=CONFIG[@HOST]`: the cell file's `adapter: {kind: franka, config:
    CONFIG, host: HOST}` for ROBOT, given on the command line."""
    adapters = {}
    for spec in specs:
        robot, sep, rest = spec.partition("=")
        config, _, host = rest.partition("@")
        if not sep or not config or robot not in cell.agents or not cell.agents[robot].is_robot:
            raise ShopfloorError(f"--franka {spec!r}: expected ROBOT=CONFIG[@HOST] for a robot "
                                 "of the cell")
        adapters[robot] = AdapterChoice("franka", config, host or None)
    return adapters


def _run_daemon(args: argparse.Namespace, cell: Cell, options: RunOptions,
                terminal: WorkerTerminal | None, adapters: dict, faults: dict) -> dict:
    """The daemon's life: lock, bus, dashboard, team, run; its report as JSON."""
    from agents.team import start_team, stop_team
    from runtime.exec.daemon import Daemon

    http: tuple = (None, None)  # the dashboard's guard and TLS files
    if args.http:
        from runtime.dashboard.auth import http_security

        http = http_security(args.http[0], "--http", args.secure, "daemon",
                             insecure_http=args.insecure_http)

    # A watchdog abort (SIGABRT) or a crash writes every thread's Python stack to the log
    # first: what a hung daemon was stuck in.
    if sys.__stderr__ is not None:
        faulthandler.enable(file=sys.__stderr__, all_threads=True)
    notifier = Notifier.from_env()
    say = DaemonLog()
    config = _bus_config(args, daemon=True)
    daemon = Daemon(cell, options, say=say,  # the lock first: a second daemon stops here
                    on_tick=Liveness(notifier, lambda: _progress(daemon)))
    say.bind(cell.name, daemon.run_id)
    team, team_bus, server, report, member = [], None, None, None, None
    try:
        with Shutdown() as stop, ZenohBus.open(config, cell.name) as bus:
            try:
                if args.http:  # bound before the journal is touched: a busy port changes nothing
                    from runtime.dashboard import serve

                    server = serve(bus, cell, *args.http, controls=not args.read_only,
                                   guard=http[0], tls=http[1])
                daemon.attach(bus)
                if args.factory:
                    member = _join_factory(args, cell, bus, daemon, options)
                if server is not None:
                    say(f"dashboard on {server.url}/ (metrics on {server.url}/metrics)")
                    server.guard.announce(logging.getLogger("run"), server.url, "dashboard ")
                if args.sim_agents:
                    team_bus = _team_bus(args, config, cell)
                    # No time scale here: each command carries its duration, scaled once
                    # by the daemon, and the agents run it as given. Their own execution
                    # journals sit beside the daemon's, so a resumed run asks agents that
                    # remember what they did.
                    team = start_team(cell, team_bus, faults=faults, adapters=adapters,
                                      responder=_responder(args, cell, terminal),
                                      journal_dir=daemon.journal_path.parent / "agents")
                say(f"bus: {config.describe()}; waiting for {len(cell.agents)} agents")
                report = daemon.run_until(stop).to_json()
            finally:
                notifier.stopping(f"run {daemon.run_id} ended: {report['reason']}" if report
                                  else None)
                stop_team(team)
                if team_bus is not None:
                    team_bus.close()
                if server is not None:
                    server.close()
                if member is not None:
                    member.close()
                daemon.close()
    finally:
        daemon.close()
        notifier.close()
    return report


def _join_factory(args: argparse.Namespace, cell: Cell, bus: ZenohBus, daemon: Daemon,
                  options: RunOptions):
    """Answer the factory's calls for quotes; a resumed run first gives back the orders the
    factory moved away while it was down."""
    from runtime.factory.member import FactoryMember
    from runtime.factory.model import load_factory

    member = FactoryMember(load_factory(args.factory), cell, bus, daemon.dispatcher,
                           planner=options.planner, time_scale=options.time_scale)
    if daemon.resuming:
        moved = member.give_back(bus)
        if moved:
            logging.getLogger("run").warning("giving back %s: the factory moved them while "
                                             "this cell was down", ", ".join(moved))
    return member


def report_lines(report: dict, plan_command: str) -> list[str]:
    """The run's report as text: every action executed, every replan, each plan version's
    proof as it stood when the run ended, the outcome. `plan_command` is what proves the
    first plan on its own (the run does not wait for a background proof)."""
    lines = [f"{'#':>3}  {'agents':<16} {'action':<10} {'status':<10} {'v':>2}  args"]
    for i, e in enumerate(report["executed"], 1):
        lines.append(f"{i:>3}  {','.join(e['agents']):<16} {e['action']:<10} {e['status']:<10} "
                     f"{e['plan_version']:>2}  {' '.join(e['args'])}"
                     + (f"  ({e['reason']})" if e["reason"] else ""))
    for r in report["replans"]:
        lines.append(f"replan -> v{r['plan_version']}: {r['trigger']}: {r['detail']}")
    for v in report["plan_history"]:
        lines.append(f"plan v{v['version']} ({v['trigger']}): cost {v['cost']:.3f}, "
                     + _proof(v, plan_command))
    stored = [a for a in report["final_state"] if a[0] == "at"]
    reason, reached = report["reason"], report["goal_reached"]
    outcome = ("goal reached" if reason == "goal reached" else f"goal reached ({reason})") \
        if reached else f"goal NOT reached: {reason}"
    lines.append(f"{outcome}; cost {report['cost']:.3f}; {report['plan_versions']} plan "
                 "version(s)")
    lines.append("final: " + ", ".join(f"{p} at {loc}" for _, p, loc in stored))
    lines.append(f"run {report['run_id']}; journal: {report['journal']}")
    return lines


def _proof(version: dict, plan_command: str) -> str:
    """A plan version's proof in words. A plan adopted before its proof (the quick budget)
    is proven in the background; a run that ends first stops that search, which says
    nothing against the plan."""
    if version.get("proven"):
        return "proven optimal"
    if version.get("lower_bound") is not None:
        return f"not proven optimal: lower bound {version['lower_bound']:.3f}"
    said = "proof not finished when the run ended (the background search stops with the run)"
    if version.get("trigger") == "start":
        said += f"; `{plan_command}` plans the same start to the end"
    return said


def cmd_status(args: argparse.Namespace) -> int:
    cell = cell_of(args)
    with ZenohBus.open(_bus_config(args, daemon=False), cell.name) as bus:
        state = bus.query_state(timeout=args.timeout)
    if state is None:
        raise NoDaemonError(f"no daemon answered for cell {cell.name} within {args.timeout:g} s")
    if args.json:
        print(json.dumps(state, indent=2))
    else:
        print("\n".join(status_lines(state)))
    return 0


def cmd_watch(args: argparse.Namespace) -> int:
    cell = cell_of(args)
    if not args.stale > 0:
        raise ShopfloorError(f"--stale must be > 0, got {args.stale:g}")
    panel = sys.stdout.isatty() and not (args.lines or args.json)
    view = PanelView(sys.stdout, cell.name, terminal_width) if panel else \
        LineView(sys.stdout, sys.stderr, as_json=args.json)
    try:
        with ZenohBus.open(_bus_config(args, daemon=False), cell.name) as bus, \
                logs.diverted(view.log_handler()) if panel else contextlib.nullcontext():
            events = bus.queue_subscribe([bus.keys.events()])
            ended = follow(bus, events, view, seconds=args.seconds, timeout=args.timeout,
                           stale=args.stale)
    finally:
        view.close()
    if not args.json:
        print(f"watch: {ended}", file=sys.stderr, flush=True)
    return 0


def cmd_sim_agents(args: argparse.Namespace) -> int:
    from agents.team import start_team, stop_team

    cell = cell_of(args)
    if args.time_scale is not None:
        logging.getLogger("sim-agents").warning(
            "--time-scale is ignored: the daemon's --time-scale already scales every "
            "command's duration")
    if args.identity:
        raise ShopfloorError("sim-agents: each agent speaks as itself; --as does not apply")
    config = _bus_config(args, daemon=False)
    notifier = Notifier.from_env()
    logs.bind(cell=cell.name)
    with Shutdown() as stop, _team_bus(args, config, cell) as bus:
        team = start_team(cell, bus, faults=_faults(args.inject), journal_dir=args.journal_dir)
        print(f"shopfloor sim-agents {cell.name}: {', '.join(cell.agents)} ready", flush=True)
        notifier.ready(f"{', '.join(cell.agents)} on cell {cell.name}")
        try:
            if not stop.wait(until=notifier.pinging(lambda: all(a.dead for a in team))):
                return 1
        finally:
            notifier.stopping()
            stop_team(team)
            notifier.close()
    return 0


