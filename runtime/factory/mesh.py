"""`shopfloor factory run`: a whole factory on this host, one process per part.

The routers of the factory file (router-mode sessions, each on its own endpoint, meshed by
their connect lists), per cell a daemon (`shopfloor run --factory`, its own journal) and,
with simulated agents, the cell's team as its own process (so that it outlives a daemon's
crash and answers for what it did), the coordinator, and the factory view when asked. Each
child writes its output to a file of the run folder, and a child that dies is started again
after `restart_delay` seconds, as systemd would on a real floor: a daemon with
`--resume auto`, the coordinator with `--resume`. Closing stops every child by its pid.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import runtime
from runtime.bus.config import BusConfig, Security
from runtime.bus.keys import FactoryKeys, Keys
from runtime.bus.pki import COORDINATOR, ROUTERS
from runtime.bus.session import open_session
from runtime.errors import ShopfloorError
from runtime.factory.model import Factory

CLI = [sys.executable, "-c", "import sys; from runtime.cli import main; sys.exit(main())"]
READY_TIMEOUT = 60.0  # s a router has to say where it listens
STOP_TIMEOUT = 10.0  # s a child has to end after SIGTERM before SIGKILL


@dataclass
class Child:
    """One process of the factory: what it is, how to start it again, its pid and log."""

    name: str  # router:hall_a, agents:paper_cell, daemon:paper_cell, coordinator, dashboard
    argv: list[str]
    log: Path
    again: list[str] = field(default_factory=list)  # extra arguments when restarted
    popen: subprocess.Popen | None = None
    starts: int = 0
    died_at: float | None = None

    @property
    def alive(self) -> bool:
        return self.popen is not None and self.popen.poll() is None

    @property
    def pid(self) -> int | None:
        return self.popen.pid if self.popen is not None else None


class Mesh:
    """The factory's processes on this host."""

    def __init__(self, factory: Factory, factory_path: str, run_dir: Path, *,
                 sim_agents: bool, time_scale: float, resume: bool = False,
                 http: tuple[str, int] | None = None, restart_delay: float = 2.0,
                 extra_run: list[str] | None = None, secure: Path | None = None,
                 say: Callable[[str], None] = lambda _m: None) -> None:
        """`secure`: the factory's certificate folder (`init_factory_pki`): every endpoint
        becomes tls/, each process speaks as its own identity from its own subfolder."""
        self.factory, self.run_dir, self.say, self.secure = factory, run_dir, say, secure
        self.restart_delay = restart_delay
        if run_dir.exists() and any(run_dir.iterdir()) and not resume:
            kept = run_dir.with_name(f"{run_dir.name}.{time.strftime('%Y%m%d-%H%M%S')}")
            run_dir.rename(kept)
            say(f"the earlier run's folder is kept as {kept}")
        for sub in ("bus", "logs", "cells", "agents"):
            (run_dir / sub).mkdir(parents=True, exist_ok=True)
        where = str(Path(factory_path).resolve())
        self.children: list[Child] = []
        for name in factory.routers:
            conf = self._write(f"router-{name}", factory.router_config(name, bool(secure)))
            self._add(f"router:{name}", ["router", "--config", conf, "--json",
                                         *self._as(ROUTERS, name)])
        for name, entry in factory.cells.items():
            conf = self._write(f"cell-{name}", factory.client_config(entry.routers, name,
                                                                     bool(secure)))
            if sim_agents:
                self._add(f"agents:{name}", ["sim-agents", name, "--factory", where, "--bus",
                                             conf, "--journal-dir", str(run_dir / "agents"),
                                             *self._as(name)])
            resume_flag = ["--resume", "auto"]
            self._add(f"daemon:{name}", [
                "run", name, "--factory", where, "--bus", conf,
                "--journal", str(run_dir / "cells" / f"{name}.journal"),
                "--time-scale", str(time_scale), *(extra_run or []), *self._as(name),
                *(resume_flag if resume else [])], again=[] if resume else resume_flag)
        conf = self._write("coordinator", factory.client_config(
            factory.coordinator_routers, "coordinator", bool(secure)))
        self.coordinator_bus = conf
        self._add("coordinator", ["factory", "coordinator", where, "--bus", conf, "--journal",
                                  str(run_dir / "coordinator.journal"),
                                  *self._as(COORDINATOR), *(["--resume"] if resume else [])],
                  again=[] if resume else ["--resume"])
        if http is not None:
            self._add("dashboard", ["dashboard", "--factory", where, "--bus", conf, "--http",
                                    f"{http[0]}:{http[1]}", "--json"])

    def _as(self, folder: str, name: str | None = None) -> list[str]:
        """The options that secure a child: its folder of the factory's certificates."""
        if self.secure is None:
            return []
        return ["--secure", str(self.secure / folder), *(["--as", name] if name else [])]

    def _write(self, name: str, config: BusConfig) -> str:
        path = self.run_dir / "bus" / f"{name}.json"
        data = {"mode": config.mode, "listen": config.listen, "connect": config.connect,
                "connect_timeout": 30}
        path.write_text(json.dumps(data, indent=2))
        return str(path)

    def _add(self, name: str, argv: list[str], again: list[str] | None = None) -> None:
        log = self.run_dir / "logs" / f"{name.replace(':', '-')}.log"
        self.children.append(Child(name, argv, log, again or []))

    # -- processes -----------------------------------------------------------------

    def start(self) -> None:
        """Routers first (each ready before the next, so the mesh forms in order), then the
        teams, the daemons, the coordinator and the view."""
        for child in self.children:
            self._spawn(child)
            if child.name.startswith("router:"):
                self._wait_listening(child)

    def _spawn(self, child: Child) -> None:
        argv = [*CLI, *child.argv, *(child.again if child.starts else [])]
        root = str(Path(runtime.__file__).resolve().parents[1])
        env = {**os.environ, "PYTHONUNBUFFERED": "1",
               "PYTHONPATH": os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH"))
                                             if p)}
        with open(child.log, "a") as out:
            child.popen = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=out,
                                           stderr=subprocess.STDOUT, env=env,
                                           start_new_session=True)
        child.starts += 1
        child.died_at = None
        self.say(f"{child.name}: pid {child.pid}" + (" (restarted)" if child.starts > 1 else ""))

    def _wait_listening(self, child: Child) -> None:
        deadline = time.monotonic() + READY_TIMEOUT
        while '"listen"' not in child.log.read_text(errors="replace"):
            if not child.alive:
                raise ShopfloorError(f"{child.name} exited {child.popen.returncode}: "
                                     f"{child.log.read_text(errors='replace')[-800:]}")
            if time.monotonic() > deadline:
                raise ShopfloorError(f"{child.name} did not start within {READY_TIMEOUT:g} s")
            time.sleep(0.05)

    def wait_ready(self, timeout: float) -> None:
        """Until every cell's daemon and the coordinator hold their tokens on the bus (seen
        from the coordinator's routers), or a ShopfloorError naming who is missing."""
        cfg = Security(self.secure / COORDINATOR if self.secure else None).apply(
            BusConfig.load(self.coordinator_bus), COORDINATOR)
        session = open_session(cfg)
        want = {*(f"cell {c}" for c in self.factory.cells), "the coordinator"}
        deadline = time.monotonic() + timeout
        try:
            while True:
                live = session.liveliness()
                # cell by cell: the factory's access control grants no `shopfloor/*`
                up = {f"cell {c}" for c in self.factory.cells if any(
                    r.ok is not None for r in live.get(Keys(c).daemons(), timeout=1.0))}
                if any(r.ok is not None for r in live.get(
                        FactoryKeys(self.factory.name).coordinators(), timeout=1.0)):
                    up.add("the coordinator")
                if up >= want:
                    return
                dead = [c.name for c in self.children if c.popen and not c.alive]
                if dead or time.monotonic() > deadline:
                    why = f"{', '.join(dead)} exited" if dead else f"not up within {timeout:g} s"
                    raise ShopfloorError(f"factory {self.factory.name}: {why}; waiting for "
                                         f"{', '.join(sorted(want - up))} (logs in "
                                         f"{self.run_dir / 'logs'})")
                time.sleep(0.2)
        finally:
            session.close()

    def view_url(self, timeout: float = READY_TIMEOUT) -> str | None:
        """The factory view's address, once the dashboard has said it (None without one)."""
        child = next((c for c in self.children if c.name == "dashboard"), None)
        deadline = time.monotonic() + timeout
        while child is not None and time.monotonic() < deadline:
            for line in child.log.read_text(errors="replace").splitlines():
                if line.startswith("{") and '"url"' in line:
                    return json.loads(line)["url"]
            if not child.alive:
                raise ShopfloorError(f"the factory view exited: "
                                     f"{child.log.read_text(errors='replace')[-800:]}")
            time.sleep(0.1)
        return None

    def tend(self) -> None:
        """Start again every child that died, `restart_delay` seconds after it did."""
        now = time.monotonic()
        for child in self.children:
            if child.alive:
                continue
            if child.died_at is None:
                child.died_at = now
                self.say(f"{child.name} exited {child.popen.returncode}; restarting in "
                         f"{self.restart_delay:g} s")
            elif now - child.died_at >= self.restart_delay:
                self._spawn(child)

    def describe(self) -> dict[str, Any]:
        """Every child: its pid and log; the routers' endpoints; the coordinator's bus."""
        return {"factory": self.factory.name, "dir": str(self.run_dir),
                "coordinator_bus": self.coordinator_bus,
                "routers": {n: list(r.listen) for n, r in self.factory.routers.items()},
                "children": {c.name: {"pid": c.pid, "log": str(c.log), "starts": c.starts}
                             for c in self.children}}

    def child(self, name: str) -> Child:
        return next(c for c in self.children if c.name == name)

    def close(self) -> None:
        """SIGTERM every child, the last started first; SIGKILL what outlives STOP_TIMEOUT."""
        for child in reversed(self.children):
            if child.alive:
                child.popen.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + STOP_TIMEOUT
        for child in reversed(self.children):
            if child.popen is None:
                continue
            try:
                child.popen.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                child.popen.kill()
                child.popen.wait(STOP_TIMEOUT)
