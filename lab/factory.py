"""A factory on loopback for tests and the benchmark: `shopfloor factory run` as one child
process, a factory file written with claimed free ports, and what was made counted from the
agents' own journals.

The count never trusts a daemon or the coordinator: a product is made when an agent's
journal shows the action that completes it (an assemble or cooperate whose result is the
product kind) succeeded for every participant; an action id any agent started twice, or
one whose participants disagree, is reported as such (as the chaos verdict does,
tests/support/chaos.py).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from agents.journal import journal_file, read_executions
from lab import REPO, SHOPFLOOR
from lab.loopback import claim_port, endpoint
from runtime.bus.config import BusConfig, Security
from runtime.bus.exchange import exchange
from runtime.bus.keys import FactoryKeys
from runtime.bus.messages import Control
from runtime.bus.session import ZenohBus
from runtime.cell.actions import bindings
from runtime.cell.loader import load_cell

DOMAINS = REPO / "domains"


def write_factory(folder: Path, cells: dict[str, str], *, routers: int = 3,
                  products: dict[str, dict] | None = None, name: str = "test_factory",
                  choose: str = "cost") -> Path:
    """A factory file in `folder`: `cells` maps a cell's name to its folder (a name of
    domains/ or a path), routers hall_1..hall_N on claimed free ports, fully meshed, cell i
    on router i mod N first and the next one second; every product any cell makes, unless
    `products` says."""
    names = [f"hall_{i + 1}" for i in range(routers)]
    mesh = {n: {"listen": endpoint(claim_port()), "connect": names[:i]}
            for i, n in enumerate(names)}
    entries, made = {}, {}
    for i, (cell, where) in enumerate(cells.items()):
        path = Path(where) if Path(where).is_absolute() else DOMAINS / where
        entries[cell] = {"dir": str(path), "routers": [names[i % routers],
                                                       names[(i + 1) % routers]]}
        for kind in load_cell(path).products:
            made[kind] = {}
    data = {"factory": name, "routers": mesh, "cells": entries,
            "coordinator": {"routers": names}, "products": products or made,
            "routing": {"choose": choose, "quote_timeout": 3.0}}
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "factory.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@dataclass
class Made:
    """Per cell: products made (by kind), and problems (twice, disagreeing)."""

    products: dict[str, Counter[str]]
    problems: list[str]

    def total(self, kind: str) -> int:
        return sum(c[kind] for c in self.products.values())


class FactoryRun:
    """`shopfloor factory run FILE --sim-agents --json` as a child, stopped on close."""

    def __init__(self, path: Path, run_dir: Path, *, time_scale: float = 0.0,
                 restart_delay: float = 2.0, extra: list[str] | None = None,
                 secure: Path | None = None) -> None:
        """`secure`: the factory's certificate folder; the test then speaks as the first
        cell's operator (orders and state only)."""
        self.path, self.run_dir = path, run_dir
        self.factory = yaml.safe_load(path.read_text())
        self.name = self.factory["factory"]
        self.log = run_dir.with_name(run_dir.name + ".launcher.log")
        out = run_dir.with_name(run_dir.name + ".launcher.out")
        with open(self.log, "w") as fe, open(out, "w") as fo:
            self.popen = subprocess.Popen(
                [*SHOPFLOOR, "factory", "run", str(path), "--sim-agents", "--json", "--dir",
                 str(run_dir), "--time-scale", str(time_scale), "--restart-delay",
                 str(restart_delay), *(extra or []),
                 *(["--secure", str(secure)] if secure else [])], cwd=REPO,
                stdin=subprocess.DEVNULL,
                stdout=fo, stderr=fe, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        deadline = time.monotonic() + 90
        while not out.read_text().strip():
            if self.popen.poll() is not None or time.monotonic() > deadline:
                self.close()
                raise RuntimeError(f"factory run did not start: {self.log.read_text()[-2000:]}")
            time.sleep(0.1)
        self.info = json.loads(out.read_text().splitlines()[0])
        config = BusConfig.load(self.info["coordinator_bus"])
        if secure is None:
            self.bus = ZenohBus.open(config, "observer")
        else:
            first = next(iter(self.factory["cells"]))
            self.bus = ZenohBus.open(Security(secure / first).apply(config, "operator"), first)

    # -- asking ----------------------------------------------------------------------

    def ask(self, key: str, payload: dict | None = None, timeout: float = 10.0
            ) -> dict[str, Any] | None:
        body = json.dumps(payload).encode() if payload is not None else None
        for reply in self.bus.session.get(key, payload=body, timeout=timeout):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
            raise RuntimeError(reply.err.payload.to_string())
        return None

    def order(self, kind: str, count: int = 1) -> dict[str, Any]:
        answer = self.ask(FactoryKeys(self.name).order(), {"kind": kind, "count": count,
                                                           "by": "test"}, timeout=40.0)
        assert answer is not None, "no coordinator answered the order"
        return answer

    def status(self) -> dict[str, Any] | None:
        return self.ask(FactoryKeys(self.name).state(), timeout=2.0)

    def wait(self, predicate: Any, timeout: float, what: str) -> dict[str, Any]:
        """Until the coordinator's state satisfies `predicate`; the state."""
        deadline = time.monotonic() + timeout
        while True:
            state = self.status()
            if state is not None and predicate(state):
                return state
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout} s waiting for {what}: "
                                     f"{json.dumps(state)[-3000:]}")
            time.sleep(0.2)

    def wait_ready(self, timeout: float = 90.0) -> dict[str, Any]:
        return self.wait(lambda s: all(c["alive"] for c in s["cells"].values()), timeout,
                         "every cell's daemon")

    def control(self, cell: str, control: Control, timeout: float = 10.0) -> dict | None:
        with ZenohBus(self.bus.session, cell) as bus:
            return exchange(bus, control, timeout)

    def cell_state(self, cell: str) -> dict[str, Any] | None:
        with ZenohBus(self.bus.session, cell) as bus:
            return bus.query_state(timeout=2.0)

    # -- processes -------------------------------------------------------------------

    def pid(self, child: str) -> int:
        return self.info["children"][child]["pid"]

    def kill(self, child: str) -> None:
        """SIGKILL one of the factory's processes by its pid (the launcher restarts it)."""
        os.kill(self.pid(child), signal.SIGKILL)

    def refresh(self, child: str, timeout: float = 30.0) -> int:
        """The pid of `child` once the launcher has started it again (from its log)."""
        old, deadline = self.pid(child), time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in self.log.read_text().splitlines():
                if f"{child}: pid " in line and "(restarted)" in line:
                    pid = int(line.split(f"{child}: pid ")[1].split()[0])
                    if pid != old:
                        self.info["children"][child]["pid"] = pid
                        return pid
            time.sleep(0.1)
        raise AssertionError(f"{child} was not restarted within {timeout} s")

    def made(self) -> Made:
        """What each cell made, from its agents' journals."""
        products: dict[str, Counter[str]] = {}
        problems: list[str] = []
        for cell, entry in self.factory["cells"].items():
            spec = load_cell(entry["dir"])
            starts: Counter[tuple[str, str]] = Counter()
            results: dict[str, dict[str, str | None]] = {}
            what: dict[str, tuple[str, list[str]]] = {}
            for agent in spec.agents:
                path = journal_file(self.run_dir / "agents", cell, agent)
                for e in read_executions(path):
                    starts[(agent, e["action_id"])] += 1
                    results.setdefault(e["action_id"], {})[agent] = e["result"]
                    what[e["action_id"]] = (e["action"], e["args"])
            problems += [f"{cell}: {aid} started twice by {agent}"
                         for (agent, aid), n in starts.items() if n > 1]
            made: Counter[str] = Counter()
            for aid, by in results.items():
                action, args = what[aid]
                if action not in ("assemble", "cooperate"):
                    continue
                result = bindings(action, tuple(args))["?r"]
                if result in spec.products and all(r == "succeeded" for r in by.values()):
                    made[result] += 1
            products[cell] = made
        return Made(products, problems)

    def close(self) -> None:
        if getattr(self, "bus", None) is not None:
            self.bus.close()
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(30)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(10)
        # Whatever the launcher could not stop (it was killed itself): by pid.
        for child in self.info["children"].values() if hasattr(self, "info") else []:
            try:
                os.kill(child["pid"], signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass

    def __enter__(self) -> FactoryRun:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
