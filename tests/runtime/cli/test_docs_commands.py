"""Every shell command in README.md and docs/*.md, run as written, so that none can drift.

Each fenced `sh` block is run as one scenario, its commands in order, in a scratch folder
that sees the repository's `domains/` and a copy of `deploy/` whose Zenoh configs point at
free loopback ports (never 7447/7448). What the test changes, and only that: ports (free
ones for the router's 7447 and the daemon's 7448, port 0 for HTTP), a short time scale and,
for a `run` that serves, a journal folder of its own. A command that serves (a line ending
in `&`, a router, the dashboard, an agent process, a `run` that keeps running or that the
block's later commands talk to) is started, must say it is ready (and its page must answer), and is
stopped by pid when the block ends; every other command must exit 0. What cannot run here
is skipped by a rule naming why, printed with the results.
"""

from __future__ import annotations

import os
import re
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest

from tests.support.processes import REPO

pytestmark = pytest.mark.slow
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(?:sh|bash)\n(.*?)^```", re.M | re.S)
SCALE = "0.01"  # the time scale every run gets: a rehearsal of seconds
FOREGROUND_S = 600.0  # the longest one command may take (a first capability map: minutes)
READY_S = 60.0  # how long a server may take to say it is ready

# (pattern on the command, why it is not run here)
SKIPPED = [
    (r"^\. ", "activates the venv: the test runs in it"),
    (r"^bash deploy/setup\.sh", "installs Debian packages and runs everything: CI's own command"),
    (r"^(install|cp|systemctl|journalctl|echo) |/etc/|^SHOPFLOOR_\w+=",
     "installs into /etc and systemd: a deployed host (docs/deploy.md)"),
    (r"--mic\b", "needs a microphone: there is no sound card here"),
    (r"--franka ", "needs franky-sim for two arms: run by `pytest -m franka`"),
    (r"--human console", "the worker types at a terminal: run by tests/hmi/test_console.py"),
    (r"--audio-in answers/", "needs one recorded answer per order: run by tests/hmi"),
    (r"--samples DIR", "DIR stands for a worker's recordings: run by tests/hmi"),
    (r"\bFILE\b|\[--", "a synopsis with placeholders, not a command"),
]
# files a command reads that the docs leave to the reader, made first
PREPARED = {"answer.wav": ["say", "finish", "--out", "answer.wav"]}
DAEMON_TOOLS = {"status", "watch", "order", "pause", "resume", "cancel", "service"}
SERVERS = {"router", "sim-agents", "dashboard", "screen", "console", "hmi", "agent"}


@dataclass
class Command:
    doc: str
    line: int
    text: str
    background: bool
    argv: list[str] = field(default_factory=list)

    @property
    def name(self) -> str:
        return self.argv[0] if self.argv else ""

    def __str__(self) -> str:
        return f"{self.doc}:{self.line}: {self.text}"


def blocks() -> list[tuple[str, list[Command]]]:
    """Every fenced sh block of the docs as its commands (continuations joined)."""
    found = []
    for doc in DOCS:
        text = doc.read_text()
        for m in FENCE.finditer(text):
            first = text[:m.start(1)].count("\n") + 1
            commands, pending, start = [], "", 0
            for i, raw in enumerate(m.group(1).splitlines()):
                if not pending:
                    start = first + i
                pending += raw.strip()
                if pending.endswith("\\"):
                    pending = pending[:-1] + " "
                    continue
                words = shlex.split(pending, comments=True)
                if words:
                    line = pending.split(" #")[0].strip()
                    background = words[-1] == "&" or line.endswith("&")
                    commands.append(Command(doc.name, start, line, background,
                                            [w for w in words if w != "&"]))
                pending = ""
            if commands:
                found.append((f"{doc.name}:{first}", commands))
    return found


def skipped(cmd: Command) -> str | None:
    for pattern, why in SKIPPED:
        if re.search(pattern, cmd.text):
            return why
    return None


class Scratch:
    """The folder the commands run in: domains/ as in the repository, deploy/ with its Zenoh
    configs on the free ports, and the processes started there."""

    def __init__(self, root: Path, free_port: Callable[[], int]) -> None:
        self.root = root
        self.router, self.daemon = free_port(), free_port()
        self.halls = [free_port() for _ in range(3)]  # the example factory's routers
        (root / "domains").mkdir()
        for item in (REPO / "domains").iterdir():
            if item.name == "factory":  # its file names router ports: free ones here
                (root / "domains" / "factory").mkdir()
                text = self.ports((item / "factory.yaml").read_text())
                (root / "domains" / "factory" / "factory.yaml").write_text(text)
            else:
                (root / "domains" / item.name).symlink_to(item)
        deploy = root / "deploy"
        deploy.mkdir()
        for item in (REPO / "deploy").iterdir():
            if item.name != "zenoh":
                (deploy / item.name).symlink_to(item)
        (deploy / "zenoh").mkdir()
        for conf in (REPO / "deploy" / "zenoh").iterdir():
            (deploy / "zenoh" / conf.name).write_text(self.ports(conf.read_text()))
        self.servers: list[tuple[Command, subprocess.Popen]] = []
        self.count = 0

    def ports(self, text: str) -> str:
        text = text.replace("127.0.0.1:7447", f"127.0.0.1:{self.router}")
        text = text.replace("127.0.0.1:7448", f"127.0.0.1:{self.daemon}")
        for i, port in enumerate(getattr(self, "halls", [])):
            text = text.replace(f"127.0.0.1:{7451 + i}", f"127.0.0.1:{port}")
        return re.sub(r"127\.0\.0\.1:80[89]0\b", "127.0.0.1:0", text)

    def argv(self, cmd: Command, serving: bool) -> list[str]:
        """The command as the test runs it: free ports, a short time scale, a journal."""
        argv = [self.ports(w) for w in cmd.argv[1:]]  # without "shopfloor"
        name = argv[0]
        secure = "--secure" in argv
        if name == "run":
            self.count += 1
            argv = _without(argv, "--time-scale") + ["--time-scale", SCALE]
            if serving and "--journal" not in argv:  # beside the block's other daemons
                argv += ["--journal", f"run{self.count}/cell.journal"]
            if "--bus" not in argv:
                argv += ["--listen", f"tcp/127.0.0.1:{self.daemon}"]
            if serving and "--keep-running" not in argv:
                argv.append("--keep-running")
        elif name in DAEMON_TOOLS and "--bus" not in argv:
            argv += ["--connect", f"tcp/127.0.0.1:{self.daemon}"]
        if name == "watch":
            argv += ["--seconds", "3"]  # the daemon keeps running: watch a while
        if name == "router" and "--listen" not in argv:
            argv += ["--listen", f"{'tls' if secure else 'tcp'}/127.0.0.1:{self.router}"]
        if name == "dashboard" and "--http" not in argv:
            argv += ["--http", "127.0.0.1:0"]
        return [sys.executable, "-c", "import sys; from runtime.cli import main; sys.exit(main())",
                *argv]

    def start(self, cmd: Command, argv: list[str]) -> None:
        """Start a server and wait until it says it is ready (its page answering). Agent
        processes of one config are alternatives (the console, or the screen, for the
        worker): the one before is stopped first."""
        config = _option(argv, "--config")
        for earlier, proc in self.servers:
            if config and _option(earlier.argv, "--config") == config:
                _end(proc)
        n = len(self.servers)
        out, err = self.root / f"server{n}.out", self.root / f"server{n}.err"
        with open(out, "w") as o, open(err, "w") as e:
            proc = subprocess.Popen(argv, cwd=self.root, stdout=o, stderr=e,
                                    stdin=subprocess.DEVNULL, env=_env())
        self.servers.append((cmd, proc))
        deadline = time.monotonic() + READY_S
        while time.monotonic() < deadline:
            said = out.read_text() + err.read_text()
            url = _ready(cmd, argv, said)
            if url is not None:
                if url:
                    page = httpx.get(url, timeout=10, follow_redirects=True)
                    assert page.status_code == 200, f"{cmd}: {url}"
                return
            if proc.poll() is not None:
                pytest.fail(f"{cmd}\nexited {proc.returncode} before it was ready:\n{said[-3000:]}")
            time.sleep(0.1)
        pytest.fail(f"{cmd}\nnot ready within {READY_S:g} s:\n{(out.read_text() + err.read_text())[-3000:]}")

    def run(self, cmd: Command, argv: list[str]) -> None:
        """Run a command to its end: it must exit 0."""
        for name, prepare in PREPARED.items():
            if name in cmd.argv and not (self.root / name).exists():
                self._call(f"{cmd} (making {name})", [*argv[:3], *prepare])
        self._call(str(cmd), argv)

    def _call(self, what: str, argv: list[str]) -> None:
        done = subprocess.run(argv, cwd=self.root, capture_output=True, text=True,
                              stdin=subprocess.DEVNULL, env=_env(), timeout=FOREGROUND_S)
        assert done.returncode == 0, f"{what}\nexit {done.returncode}:\n{done.stderr[-3000:]}"

    def stop_all(self) -> None:
        for _, proc in reversed(self.servers):
            _end(proc)
        self.servers = []


def _end(proc: subprocess.Popen) -> None:
    """SIGTERM a server and reap it (SIGKILL if it does not stop in time)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


def _option(argv: list[str], option: str) -> str | None:
    return argv[argv.index(option) + 1] if option in argv[:-1] else None


def _without(argv: list[str], option: str) -> list[str]:
    out, skip = [], False
    for w in argv:
        if skip:
            skip = False
        elif w == option:
            skip = True
        else:
            out.append(w)
    return out


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": str(REPO)}


def _ready(cmd: Command, argv: list[str], said: str) -> str | None:
    """None while a server has not said it is ready; then the URL its page answers on
    ("" when it serves none)."""
    name = argv[3]
    url = re.search(r"(http://127\.0\.0\.1:\d+)", said)
    if name == "run":
        if "--http" in argv:
            return f"{url.group(1)}/metrics" if url and "dashboard on" in said else None
        if "--human" in argv and "screen" in argv:
            return url.group(1) if url and "the worker screen" in said else None
        return "" if "plan v1" in said else None
    if name == "dashboard":
        return url.group(1) if url else None
    if name == "factory":  # `factory run`: once every cell and the coordinator are up
        if "cells up" not in said:
            return None
        return url.group(1) if "--http" in argv and url else ""
    if name == "screen":  # its page, once the agent is on the bus
        return url.group(1) if url and "ready" in said else None
    if name in ("console", "hmi", "agent", "sim-agents"):
        return "" if "ready" in said else None
    return "" if said.strip() else None  # the router prints where it listens


def serves(cmd: Command, rest: list[Command]) -> bool:
    """Whether a command is started as a server rather than run to its end."""
    if cmd.background or cmd.name != "shopfloor":
        return cmd.background
    sub = cmd.argv[1]
    if sub in SERVERS or cmd.argv[1:3] == ["factory", "run"]:
        return True
    if sub == "run":
        return "--keep-running" in cmd.argv or "--human" in cmd.argv and "screen" in cmd.argv \
            or any(c.argv[1:2] and c.argv[1] in DAEMON_TOOLS for c in rest if not skipped(c))
    return False


BLOCKS = blocks()


def test_the_docs_have_commands_to_run():
    names = {c.argv[1] for _, cmds in BLOCKS for c in cmds if c.name == "shopfloor"}
    assert {"validate", "costs", "plan", "run", "dashboard", "router", "status"} <= names


@pytest.mark.parametrize("where,commands", BLOCKS, ids=[w for w, _ in BLOCKS])
def test_every_documented_command_runs(where, commands, tmp_path, free_port):
    scratch = Scratch(tmp_path, free_port)
    ran, left = [], []
    try:
        if not any(c.argv[1:2] == ["router"] for c in commands):  # agent configs use one
            scratch.start(Command(where, 0, "shopfloor router (for the block)", True,
                                  ["shopfloor", "router"]),
                          scratch.argv(Command(where, 0, "", True, ["shopfloor", "router"]), True))
        for i, cmd in enumerate(commands):
            why = skipped(cmd)
            if why is None and cmd.name != "shopfloor":
                why = "not a shopfloor command"
            if why:
                left.append(f"{cmd}\n    skipped: {why}")
                continue
            serving = serves(cmd, commands[i + 1:])
            argv = scratch.argv(cmd, serving)
            started = time.monotonic()
            if serving:
                scratch.start(cmd, argv)
            else:
                scratch.run(cmd, argv)
            ran.append(f"{cmd}\n    {'served' if serving else 'exit 0'} "
                       f"({time.monotonic() - started:.1f} s): {shlex.join(argv[3:])}")
    finally:
        scratch.stop_all()
        print(f"\n{where}: {len(ran)} run, {len(left)} skipped")
        print("\n".join(ran + left))
    if not ran:
        pytest.skip("; ".join(left))


def test_a_skip_rule_never_hides_a_quick_start_command():
    quick = next(cmds for where, cmds in BLOCKS if where.startswith("README.md"))
    assert [c for c in quick if c.name == "shopfloor" and skipped(c)] == []
