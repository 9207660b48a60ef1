"""The chaos harness: the README's multi-process topology on loopback, faults at seeded
moments, and a verdict counted from the agents' own execution journals.

`Cluster` runs `shopfloor router`, `shopfloor sim-agents` and `shopfloor run` (the daemon)
as separate processes with bus config files on a free loopback port: in the router topology
every process is a client of the router, in the peer topology the daemon listens and the
agents connect. Each child writes to files (no pipe can fill up) and is killed by pid when
the cluster closes. The scenarios in `SCENARIOS` inject one fault class each into a run,
with every moment drawn from `random.Random(seed)`; `tests/chaos` asserts on their
`Result`s and `benchmarks/chaos.py` tabulates them.

The verdict never trusts the daemon: what was physically done is read from the agents'
journals (`agents.journal.read_executions`) and compared with what the daemon's journal
counts as done.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import time
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agents.journal import journal_file, read_executions
from lab import REPO, SHOPFLOOR
from lab.loopback import claim_port, endpoint
from lab.raw_publisher import Forge, RawPublisher, bad_messages, wire
from runtime.bus.config import BusConfig
from runtime.cell.loader import load_cell
from runtime.exec.journal import (
    DISPATCH,
    DONE,
    LATE,
    PLAN,
    START,
    STATUS,
    JournalError,
    encode,
    replay,
)
from runtime.exec.knowledge import KnowledgeBase
from runtime.exec.run_state import RunState
from runtime.planning.task import goal_units, initial_state

PAPER_CELL = "domains/paper_cell"
TOPOLOGIES = ("router", "peer")


class ChaosError(Exception):
    """The harness itself could not do what a scenario asked (a child did not start)."""


@dataclass
class Child:
    """One child process, its output in files."""

    name: str
    popen: subprocess.Popen
    out: Path
    err: Path
    began: float = field(default_factory=time.time)

    @property
    def alive(self) -> bool:
        return self.popen.poll() is None

    def stdout(self) -> str:
        return self.out.read_text(errors="replace")

    def stderr(self) -> str:
        return self.err.read_text(errors="replace")

    def wait_for(self, text: str, timeout: float) -> None:
        """Until `text` is in the child's stdout; ChaosError if it exits or times out."""
        deadline = time.monotonic() + timeout
        while text not in self.stdout():
            if not self.alive:
                raise ChaosError(f"{self.name} exited {self.popen.returncode}: "
                                 f"{self.stderr()[-2000:]}")
            if time.monotonic() > deadline:
                raise ChaosError(f"{self.name}: no {text!r} within {timeout} s: "
                                 f"{self.stderr()[-2000:]}")
            time.sleep(0.02)

    def exits_within(self, seconds: float) -> bool:
        """Wait up to `seconds`; True if the child has exited by then."""
        try:
            self.popen.wait(seconds)
        except subprocess.TimeoutExpired:
            return False
        return True

    def kill(self, sig: int = signal.SIGKILL, timeout: float = 10.0) -> int:
        """Send `sig` to this child's pid and reap it (SIGKILL after `timeout`)."""
        if self.alive:
            os.kill(self.popen.pid, sig)
        if not self.exits_within(timeout):
            os.kill(self.popen.pid, signal.SIGKILL)
            self.popen.wait(timeout)
        return self.popen.returncode


@dataclass
class RunEnd:
    """How a daemon process ended: exit code, its JSON report (None if it printed none) and
    its log."""

    code: int
    report: dict[str, Any] | None
    log: str


@dataclass
class Verdict:
    """A run judged from the agents' journals. `twice`: action ids physically done more
    than once, or done while the daemon counts them failed (its redo moves a part again);
    `lost`: ids the daemon counts done that no agent did. `problems` lists every breach in
    words, the goal not reached included."""

    goal_reached: bool
    reason: str
    executed: int
    twice: list[str]
    lost: list[str]
    problems: list[str]

    @property
    def exactly_once(self) -> bool:
        return not self.twice and not self.lost


@dataclass
class Result:
    """One scenario run: its faults, their recovery times, how long the killed part was
    down each time (where something was restarted) and the verdict."""

    scenario: str
    seed: int
    faults: int
    verdict: Verdict
    recover_s: list[float]
    end: RunEnd
    notes: list[str] = field(default_factory=list)
    downtime_s: list[float] = field(default_factory=list)


class Cluster:
    """Router (router topology), agents and daemon processes for one cell on loopback."""

    def __init__(self, tmp: Path, *, topology: str = "router", cell: str = PAPER_CELL,
                 cycles: int = 1, time_scale: float = 0.02, max_seconds: float = 60.0) -> None:
        if topology not in TOPOLOGIES:
            raise ValueError(f"topology must be one of {TOPOLOGIES}")
        self.tmp, self.topology, self.cell_path = tmp, topology, cell
        self.cell = load_cell(REPO / cell)
        self.cycles, self.time_scale, self.max_seconds = cycles, time_scale, max_seconds
        self.agent_dir = tmp / "agents"
        self.journal = tmp / "daemon.journal"
        self.endpoint = endpoint(claim_port())
        self.children: list[Child] = []
        self.router: Child | None = None
        self.agents: Child | None = None
        tmp.mkdir(parents=True, exist_ok=True)
        if topology == "router":
            client = {"mode": "client", "connect": [self.endpoint], "connect_timeout": 30}
            confs = {"daemon": client, "agents": client, "raw": client}
        else:
            confs = {"daemon": {"mode": "peer", "listen": [self.endpoint], "connect": []},
                     "agents": {"mode": "peer", "connect": [self.endpoint]},
                     "raw": {"mode": "peer", "connect": [self.endpoint]}}
        self.conf = {}
        for role, conf in confs.items():
            path = tmp / f"{role}.json"
            path.write_text(json.dumps(conf))
            self.conf[role] = path

    # -- processes -----------------------------------------------------------------

    def _spawn(self, name: str, args: list[str]) -> Child:
        n = sum(c.name.startswith(f"{name}#") for c in self.children)
        out, err = self.tmp / f"{name}-{n}.out", self.tmp / f"{name}-{n}.log"
        with open(out, "w") as fo, open(err, "w") as fe:
            popen = subprocess.Popen([*SHOPFLOOR, *args], cwd=REPO, stdin=subprocess.DEVNULL,
                                     stdout=fo, stderr=fe,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})
        child = Child(f"{name}#{n}", popen, out, err)
        self.children.append(child)
        return child

    def start_router(self) -> Child:
        """`shopfloor router` on the cluster's port (a new one after a kill, same port)."""
        self.router = self._spawn("router", ["router", "--listen", self.endpoint, "--json"])
        self.router.wait_for('"listen"', 30)
        return self.router

    def start_agents(self) -> Child:
        """`shopfloor sim-agents`, each agent journaling in `agent_dir`."""
        self.agents = self._spawn("agents", [
            "sim-agents", self.cell_path, "--bus", str(self.conf["agents"]),
            "--journal-dir", str(self.agent_dir)])
        self.agents.wait_for("ready", 30)
        return self.agents

    def start(self) -> None:
        """Router (if any), then the agents: what the daemon finds when it starts."""
        if self.topology == "router":
            self.start_router()
        self.start_agents()

    def daemon(self, *extra: str, journal: Path | None = None) -> Child:
        """`shopfloor run` with the cluster's bus, journal, pace and budget (not waited for);
        `extra` adds options such as `--resume auto`."""
        return self._spawn("daemon", [
            "run", self.cell_path, "--bus", str(self.conf["daemon"]), "--journal",
            str(journal or self.journal), "--json", "--time-scale", str(self.time_scale),
            "--cycles", str(self.cycles), "--max-seconds", str(self.max_seconds), *extra])

    def finish(self, child: Child, timeout: float | None = None) -> RunEnd:
        """Wait for a daemon to end (killed after `timeout`, default its budget + 60 s)."""
        if not child.exits_within(timeout or self.max_seconds + 60):
            child.kill()
        try:
            report = json.loads(child.stdout())
        except json.JSONDecodeError:
            report = None
        return RunEnd(child.popen.returncode, report, child.stderr())

    def records(self, journal: Path | None = None) -> list[dict[str, Any]]:
        journal = journal or self.journal
        return replay(journal) if journal.exists() else []

    def wait_records(self, predicate: Callable[[list[dict[str, Any]]], bool], timeout: float,
                     what: str, child: Child | None = None) -> None:
        """Until the daemon's journal satisfies `predicate` (ChaosError after `timeout`, or
        at once if `child` exits first)."""
        deadline = time.monotonic() + timeout
        while not predicate(self.records()):
            if child is not None and not child.alive:
                raise ChaosError(f"{child.name} exited {child.popen.returncode} before "
                                 f"{what}: {child.stderr()[-2000:]}")
            if time.monotonic() > deadline:
                raise ChaosError(f"no {what} within {timeout} s")
            time.sleep(0.02)

    @contextmanager
    def raw(self) -> Iterator[RawPublisher]:
        publisher = RawPublisher(BusConfig.load(self.conf["raw"]), self.cell.name)
        try:
            yield publisher
        finally:
            publisher.close()

    def close(self) -> None:
        """Kill every child still running, by pid, and reap it."""
        for child in self.children:
            if child.alive:
                child.kill()

    def __enter__(self) -> Cluster:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # -- the verdict ---------------------------------------------------------------

    def executions(self) -> list[dict[str, Any]]:
        """Every action any agent started, from the agents' own journals."""
        return [e for name in self.cell.agents
                for e in read_executions(journal_file(self.agent_dir, self.cell.name, name))]

    def verdict(self, end: RunEnd, journals: list[Path] | None = None) -> Verdict:
        """Judge a run: exactly once, counted from the agents' journals, against every
        daemon journal in `journals` (default the cluster's), and the last journal must
        rebuild the reported final state."""
        journals = journals or [self.journal]
        problems: list[str] = []
        counted: Counter[str] = Counter()
        steps: dict[str, tuple[str, tuple[str, ...]]] = {}
        for path in journals:
            for rec in self.records(path):
                d = rec["data"]
                if (rec["kind"] == DONE and d.get("result") == "succeeded") or (
                        rec["kind"] == LATE and d.get("applied")):
                    counted[d["action_id"]] += 1
                    steps[d["action_id"]] = (d["action"], tuple(d["args"]))
        starts: Counter[tuple[str, str]] = Counter()
        results: dict[str, dict[str, str | None]] = {}
        what: dict[str, tuple[str, tuple[str, ...]]] = {}
        for e in self.executions():
            starts[(e["agent"], e["action_id"])] += 1
            results.setdefault(e["action_id"], dict.fromkeys(e["agents"]))[e["agent"]] = e["result"]
            what[e["action_id"]] = (e["action"], tuple(e["args"]))
        done = {i for i, by in results.items() if all(r == "succeeded" for r in by.values())}
        twice = sorted({i for (_, i), n in starts.items() if n > 1} | {
            i for i, n in counted.items() if n > 1} | (done - set(counted)))
        lost = sorted(i for i in counted if i not in done or what.get(i) != steps[i])
        for i in twice:
            problems.append(f"{i} executed twice or behind the daemon's back: {what.get(i)}")
        for i in lost:
            problems.append(f"{i} counted done by the daemon, never executed: {steps[i]}")
        report = end.report
        if report is None:
            problems.append(f"no report (exit {end.code}): {end.log[-1500:]}")
        else:
            if not report["goal_reached"]:
                problems.append(f"goal not reached: {report['reason']}")
            rebuilt = self._rebuilt_state(journals[-1])
            if rebuilt != report["final_state"]:
                problems.append("the journal does not rebuild the reported final state")
        return Verdict(bool(report and report["goal_reached"]),
                       report["reason"] if report else f"exit {end.code}", len(done), twice,
                       lost, problems)

    def _rebuilt_state(self, journal: Path) -> list[list[str]] | None:
        records = self.records(journal)
        start = next((r["data"] for r in records if r["kind"] == START), None)
        if start is None:
            return None
        kb = KnowledgeBase(self.cell, initial_state(self.cell, start["cycles"]),
                           goal_units(self.cell, start["cycles"]), computed=start["computed"])
        RunState.replay(kb, records)
        return kb.atoms()

    def recovery_times(self, faults: list[float], journal: Path | None = None) -> list[float]:
        """Per fault (a `time.time()` stamp), the seconds until the daemon's journal next
        records a success; faults after the last success are left out (nothing was left)."""
        done = sorted(r["stamp"] for r in self.records(journal) if r["kind"] in (DONE, LATE)
                      and (r["data"].get("result") == "succeeded" or r["data"].get("applied")))
        return [round(next(s for s in done if s > t) - t, 3) for t in faults
                if any(s > t for s in done)]


def _plan_steps(records: list[dict[str, Any]]) -> int:
    return next((len(r["data"]["steps"]) for r in records if r["kind"] == PLAN), 0)


def _done(records: list[dict[str, Any]]) -> int:
    return sum(r["kind"] == DONE for r in records)


# ----------------------------------------------------------------------------- scenarios


def daemon_kills(c: Cluster, rng: random.Random, kills: int = 10) -> Result:
    """kill -9 the daemon at `kills` seeded moments, restarting it with `--resume auto` each
    time: a quarter of them while it starts up (planning, resuming, asking the agents), the
    rest within 0.8 s of its next journal record (dispatching) or of the next action it
    counts done (running). Waiting for progress, not for a time, keeps the mix the same on
    a slow machine, where a restart may take longer than 0.8 s to get an action done."""
    c.start()
    d, stamps, notes = c.daemon(), [], []
    for _ in range(kills):
        records = c.records()
        moment = rng.random()
        if moment >= 0.25:
            what, measure = ("a journal record", len) if moment < 0.55 else \
                ("one more action done", _done)
            was = measure(records)
            try:
                c.wait_records(lambda r, m=measure, n=was: m(r) > n, 60, what, d)
            except ChaosError:
                if d.alive:
                    raise
        if not d.alive or d.exits_within(rng.uniform(0.05, 0.8)):
            notes.append("the run ended before the next kill")
            break
        d.kill()
        stamps.append(time.time())
        records = c.records()
        notes.append(f"killed with {_done(records)} done, {len(records)} records")
        d = c.daemon("--resume", "auto")  # a kill before the run was recorded: a new run
    end = c.finish(d)
    return Result("daemon kill -9", 0, len(stamps), c.verdict(end), c.recovery_times(stamps),
                  end, notes)


def agents_restarts(c: Cluster, rng: random.Random, sig: int = signal.SIGKILL,
                    restarts: int = 3) -> Result:
    """Kill the agents' process with `sig` at seeded moments during the run and start it
    again at once; `downtime_s` holds how long each new process took to be ready."""
    c.start()
    d = c.daemon()
    c.wait_records(lambda r: _done(r) >= 1, 60, "a first action done", d)
    stamps, downtime = [], []
    for _ in range(restarts):
        if d.exits_within(rng.uniform(0.1, 0.8)):
            break
        assert c.agents is not None
        c.agents.kill(sig)
        down = time.time()
        stamps.append(down)
        c.start_agents()
        downtime.append(round(time.time() - down, 3))
    end = c.finish(d)
    name = "agents kill -9" if sig == signal.SIGKILL else "agents SIGTERM"
    return Result(name, 0, len(stamps), c.verdict(end), c.recovery_times(stamps), end,
                  downtime_s=downtime)


def router_down(c: Cluster, rng: random.Random, seconds: float = 1.0) -> Result:
    """Kill the router during the run; a new one comes up on the same port `seconds`
    later."""
    if c.topology != "router":
        raise ValueError("router_down needs the router topology")
    c.start()
    d = c.daemon()
    c.wait_records(lambda r: _done(r) >= 1, 60, "a first action done", d)
    d.exits_within(rng.uniform(0.0, 0.5))
    assert c.router is not None
    c.router.kill()
    down = time.time()
    time.sleep(seconds)
    c.start_router()  # on the same port; its own start-up adds to the time it was away
    back = round(time.time() - down, 3)
    end = c.finish(d)
    return Result(f"router down {seconds:g} s", 0, 1, c.verdict(end),
                  c.recovery_times([down]), end, downtime_s=[back])


def bad_message_run(c: Cluster, rng: random.Random, classes: list[str] | None = None) -> Result:
    """Every class of bad message (or those in `classes`), published through a raw session
    while the plan runs: each must be dropped, none may move anything."""
    c.start()
    d = c.daemon()
    c.wait_records(lambda r: _plan_steps(r) > 0, 60, "the first plan", d)
    catalogue = bad_messages(c.cell.name, list(c.cell.agents), _plan_steps(c.records()), rng)
    chosen = classes or list(catalogue)
    stamps = []
    with c.raw() as raw:
        for name in chosen:
            raw.put_all(catalogue[name])
            stamps.append(time.time())
        sent = raw.sent
    end = c.finish(d)
    alive = c.agents is not None and c.agents.alive
    return Result("bad messages", 0, sent, c.verdict(end), c.recovery_times(stamps), end,
                  [f"{len(chosen)} classes, {sent} messages", f"agents alive: {alive}"])


def knowledge_run(c: Cluster, rng: random.Random, kind: str) -> Result:
    """Hostile knowledge and orders that pass the bus's screen and reach the daemon: it
    must refuse or absorb them and still finish: `kind` is one of KNOWLEDGE_FAULTS."""
    c.start()
    d = c.daemon()
    c.wait_records(lambda r: _done(r) >= 1, 60, "a first action done", d)
    f, robot = Forge(c.cell.name), list(c.cell.agents)[1]
    item = "base_pose_at_workspace"
    notes: list[str] = []
    with c.raw() as raw:
        k = raw.keys
        if kind == "knowledge for unknown agents and items":
            raw.put(k.knowledge("ghost"), wire(f.knowledge("ghost", item)))
            raw.put(k.knowledge(robot), wire(f.knowledge(robot, "no_such_item")))
            raw.put(k.knowledge(robot), wire(f.knowledge(robot, "no_such_item", known=False)))
        elif kind == "injection in item names":
            for bad in (")(", "x)(:goal(and))", "x)\n(", "(knows", ";;", "?x"):
                raw.put(k.knowledge(robot), wire(f.knowledge(robot, bad)))
        elif kind == "knowledge toggle flood":
            flood = [wire(f.knowledge(robot, item, known=i % 2 == 0)) for i in range(4000)]
            began = time.monotonic()  # ends where it began: unknown
            for payload in flood:
                raw.put(k.knowledge(robot), payload)
            notes.append(f"4000 toggles in {1000 * (time.monotonic() - began):.0f} ms")
        elif kind == "order with count 100000":
            raw.put(k.order(), wire(f.order([{"kind": "finished_part", "at": "storage_3",
                                              "count": 100000}])))
        else:
            raise ValueError(f"unknown knowledge fault {kind!r}")
        stamp = time.time()
    end = c.finish(d)
    return Result(kind, 0, 1, c.verdict(end), c.recovery_times([stamp]), end, notes)


KNOWLEDGE_FAULTS = ("knowledge for unknown agents and items", "injection in item names",
                    "knowledge toggle flood", "order with count 100000")


def fresh_run(c: Cluster, rng: random.Random) -> Result:
    """Two runs, one after the other, against agents that stayed up: the second must
    execute every one of its steps, not be answered from the first run's records."""
    c.start()
    first = c.tmp / "first.journal"
    one = c.finish(c.daemon(journal=first))
    d = c.daemon(journal=c.journal)
    end = c.finish(d)
    verdict = c.verdict(end, [first, c.journal])
    if one.report is None or not one.report["goal_reached"]:
        verdict.problems.append(f"the first run failed: {one.log[-1500:]}")
    return Result("fresh run, agents up", 0, 1, verdict, [], end)


def two_daemons(c: Cluster, rng: random.Random) -> Result:
    """Second daemons for the same cell while the first runs, one on its journal and one on
    a journal of its own: each must exit 1 at once, naming the first (its pid); the first
    must finish unharmed."""
    c.start()
    d = c.daemon()
    c.wait_records(lambda r: _done(r) >= 1, 60, "a first action done", d)
    notes, problems = [], []
    seconds = {j: c.daemon(journal=j) for j in (c.journal, c.tmp / "second.journal")}
    for journal, child in seconds.items():
        other = c.finish(child, timeout=30)
        if not d.alive:
            raise ChaosError("the first daemon ended before the second was judged: "
                             "give the run more cycles")
        said = (other.log.strip().splitlines() or [""])[-1]
        notes.append(f"second daemon on {journal.name}: exit {other.code}: {said}")
        if other.code != 1 or "Traceback" in other.log or str(d.popen.pid) not in said:
            problems.append(f"a second daemon on {journal.name} was not refused naming pid "
                            f"{d.popen.pid}: exit {other.code}, {said!r}")
    if any(r["kind"] == DONE for r in c.records(c.tmp / "second.journal")):
        problems.append("a second daemon executed actions")
    end = c.finish(d)
    verdict = c.verdict(end)
    verdict.problems += problems
    return Result("two daemons", 0, 2, verdict, [], end, notes)


def _mutate(journal: Path, how: str, reseal: bool) -> str:
    """Damage a daemon journal as an editor or a bad disk might; `reseal` renumbers and
    re-checksums every record afterwards, so only the meaning of the records can tell.
    Returns what was done."""
    records = [json.loads(line) for line in journal.read_bytes().splitlines()]
    done = [i for i, r in enumerate(records)
            if r["kind"] == DONE and r["data"]["result"] == "succeeded"]
    # A success a later success of the same agent builds on (the journal alone can tell it
    # is gone), and the last success (only the agents' journals can).
    relied = [i for i in done if any(set(records[i]["data"]["agents"]) &
                                     set(records[j]["data"]["agents"]) for j in done if j > i)]
    if not relied:
        raise ChaosError(f"{journal}: no success that a later one builds on")
    if how == "deleted done line":
        target = relied[0]
        what = f"deleted line {target + 1} (done {records[target]['data']['action_id']})"
        del records[target]
    elif how in ("flipped result", "flipped last result"):
        target = relied[0] if how == "flipped result" else done[-1]
        data = records[target]["data"]
        data["result"] = "failed" if data["result"] == "succeeded" else "succeeded"
        what = f"flipped the result on line {target + 1} to {data['result']}"
    elif how in ("empty data", "empty status data"):
        # The record nearest the middle of the kinds named: a run's timing decides which
        # record lies exactly there, the mutation must not depend on it.
        kinds = (STATUS,) if how == "empty status data" else (DISPATCH, DONE)
        target = min((i for i, r in enumerate(records) if r["kind"] in kinds),
                     key=lambda i: abs(i - len(records) // 2))
        records[target]["data"] = {}
        what = f"data {{}} on line {target + 1} ({records[target]['kind']})"
    else:
        raise ValueError(f"unknown mutation {how!r}")
    lines = []
    for seq, rec in enumerate(records, 1):
        if reseal:
            rec["seq"] = seq
            lines.append(encode(rec))
        else:
            lines.append(json.dumps(rec, separators=(",", ":")).encode() + b"\n")
    journal.write_bytes(b"".join(lines))
    return what + (", resealed" if reseal else "")


MUTATIONS = ("deleted done line", "flipped result", "flipped last result", "empty data",
             "empty status data")


def journal_mutation(c: Cluster, rng: random.Random, how: str, reseal: bool = False) -> Result:
    """kill -9 the daemon mid-run, damage its journal, resume: the daemon must refuse in
    one line naming the journal (JournalError's exit code, no traceback), and nothing more
    may be executed."""
    c.start()
    d = c.daemon()
    c.wait_records(lambda r: _done(r) >= rng.randint(4, 6), 60, "some actions done", d)
    d.kill()
    what = _mutate(c.journal, how, reseal)
    restarted = time.time()
    end = c.finish(c.daemon("--resume"), timeout=60)
    after = [e["action_id"] for e in c.executions() if e["started"] > restarted]
    last = end.log.strip().splitlines()[-1:] or [""]
    verdict = Verdict(False, last[0], 0, [], [], [])
    if end.code != JournalError.exit_code or "Traceback" in end.log:
        verdict.problems.append(f"resume did not refuse cleanly (exit {end.code}): "
                                f"{end.log[-1500:]}")
    elif str(c.journal) not in last[0]:
        verdict.problems.append(f"the refusal does not name the journal: {last[0]!r}")
    if after:
        verdict.problems.append(f"executed after the damage: {after}")
    name = f"journal: {how}" + (", resealed" if reseal else "")
    return Result(name, 0, 1, verdict, [], end, [what, f"said: {last[0]}"])


def rolled_back_tail(c: Cluster, rng: random.Random) -> Result:
    """kill -9 the daemon mid-run and lose its journal's tail after a seeded `done` (a
    disk that acknowledged writes it then lost, fsync'd dispatches included), then resume:
    the agents' own records must fill the gap, so that nothing is executed twice or
    behind the daemon's back, and nothing is lost, its cost included."""
    c.start()
    d = c.daemon()
    c.wait_records(lambda r: _done(r) >= rng.randint(5, 8), 60, "some actions done", d)
    d.kill()
    lines = c.journal.read_bytes().splitlines(keepends=True)
    dones = [i for i, line in enumerate(lines) if json.loads(line)["kind"] == DONE]
    keep = rng.choice(dones[1:-1] or dones)
    c.journal.write_bytes(b"".join(lines[:keep + 1]))
    what = f"kept {keep + 1} of {len(lines)} records (up to a done, {len(dones)} in all)"
    gone = [json.loads(line) for line in lines[keep + 1:]]
    priced = {r["data"]["action_id"]: r["data"]["cost"] for r in gone if r["kind"] == DISPATCH}
    end = c.finish(c.daemon("--resume"), timeout=90)
    verdict = c.verdict(end)
    taken_up = [r["data"] for r in c.records() if r["kind"] == DISPATCH and r["data"].get(
        "recovered") and r["data"]["action_id"] in priced]
    verdict.problems += [f"{d['action_id']} taken up at cost {d['cost']}, dispatched at "
                         f"{priced[d['action_id']]}" for d in taken_up
                         if abs(d["cost"] - priced[d["action_id"]]) > 1e-6]
    return Result("rolled-back journal tail", 0, 1, verdict, [], end,
                  [what, f"{len(taken_up)} taken up from the agents' records"])


SCENARIOS: dict[str, Callable[[Cluster, random.Random], Result]] = {
    "rolled-back journal tail": rolled_back_tail,
    "daemon kill -9": daemon_kills,
    "agents kill -9": lambda c, rng: agents_restarts(c, rng, signal.SIGKILL),
    "agents SIGTERM": lambda c, rng: agents_restarts(c, rng, signal.SIGTERM),
    "router down 1 s": lambda c, rng: router_down(c, rng, 1.0),
    "router down 5 s": lambda c, rng: router_down(c, rng, 5.0),
    "bad messages": bad_message_run,
    **{kind: (lambda c, rng, kind=kind: knowledge_run(c, rng, kind)) for kind in KNOWLEDGE_FAULTS},
    "fresh run, agents up": fresh_run,
    "two daemons": two_daemons,
    **{f"journal: {how}" + (", resealed" if reseal else ""):
       (lambda c, rng, how=how, reseal=reseal: journal_mutation(c, rng, how, reseal))
       for how in MUTATIONS for reseal in (False, True)},
}


def run_scenario(name: str, seed: int, tmp: Path, *, topology: str = "router",
                 **cluster: Any) -> Result:
    """One scenario with one seed in a fresh cluster under `tmp`, every child killed after."""
    rng = random.Random(seed)
    with Cluster(tmp, topology=topology, **cluster) as c:
        result = SCENARIOS[name](c, rng)
    result.seed = seed
    return result

