"""A whole secure run of the paper cell while an insider attacks it: `shopfloor router`,
`shopfloor sim-agents` and `shopfloor run`, each with its own identity, reach the goal with
every step executed once. Without security the same attacker changes the run."""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from runtime.bus.config import BusConfig
from runtime.bus.messages import Command, Knowledge, Order, Status
from runtime.bus.pki import CellPki, init_pki
from runtime.bus.session import ZenohBus
from runtime.cell.loader import load_cell
from tests.support.processes import (
    REPO,
    SHOPFLOOR,
    _free_port,
    read_line,
    spawn,
    stop,
    wait_until,
)

pytestmark = pytest.mark.slow

PAPER = REPO / "domains" / "paper_cell"
CELL = "paper_cell"


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> CellPki:
    return init_pki(CELL, list(load_cell(PAPER).agents), tmp_path_factory.mktemp("pki") / "p")


@contextmanager
def insider(config: BusConfig) -> Iterator[dict]:
    """robot1's certificate (or, insecure, anyone) forging for robot2 and the worker, ordering
    and answering the state query, over and over until the run is done (bounded). Yields
    {"connected": bool}: whether the attacker ever had a link (else it proved nothing)."""
    done = threading.Event()
    bus = ZenohBus.open(config, CELL)
    bus.declare_state_queryable(lambda: {"cell": CELL, "done": 35, "total": 35})
    bus.declare_token(bus.keys.daemon("fake"))
    seen = {"connected": False}

    def forge() -> None:
        k = bus.keys
        for n in range(600):  # at most a minute
            info = bus.session.info
            seen["connected"] |= bool(list(info.routers_zid()) or list(info.peers_zid()))
            for i in range(1, 12):  # the paper cell's step ids, predicted
                for agent in ("robot2", "worker"):
                    bus.publish(k.status(agent), Status(
                        cell=CELL, action_id=f"v1s{i}", plan_version=1, agent=agent,
                        state="succeeded"))
            bus.publish(k.status("intruder"), Status(cell=CELL, action_id="v1s11",
                                                     plan_version=1, agent="intruder",
                                                     state="succeeded"))
            bus.publish(k.knowledge("robot2"), Knowledge(
                cell=CELL, agent="robot2", item="assembly_pose", known=False, source="forged"))
            if n % 10 == 0:  # about once a second: one extra part each time
                bus.publish(k.order(), Order(cell=CELL, goal=[
                    {"kind": "finished_part", "at": "storage_3", "count": 1}]))
            if done.wait(0.1):
                return

    thread = threading.Thread(target=forge, daemon=True)
    thread.start()
    try:
        yield seen
    finally:
        done.set()
        thread.join(10.0)
        bus.close()


def run_report(argv: list[str]) -> dict:
    proc = spawn([*SHOPFLOOR, "run", str(PAPER), "--time-scale", "0.02", "--json",
                  "--max-seconds", "60", *argv])
    try:
        out, err = proc.communicate(timeout=120)
    finally:
        stop(proc)
    assert out.strip(), err
    return json.loads(out)


def attacked_peer_run(attacker: BusConfig, port: int, argv: list[str]) -> tuple[dict, dict]:
    """A peer daemon that stays up a few seconds (--keep-running), attacked as soon as it
    listens: a peer that started first would wait out Zenoh's retry back-off."""
    proc = spawn([*SHOPFLOOR, "run", str(PAPER), "--time-scale", "0.02", "--json",
                  "--keep-running", "--max-seconds", "6", "--listen", attacker.connect[0],
                  *argv])
    try:
        wait_until(lambda: _listening(port), 30.0, "the daemon to listen")
        with insider(attacker) as seen:
            out, err = proc.communicate(timeout=120)
    finally:
        stop(proc)
    assert out.strip(), err
    return json.loads(out), seen


def _listening(port: int) -> bool:
    with socket.socket() as sock:
        return sock.connect_ex(("127.0.0.1", port)) == 0


def assert_untouched(report: dict) -> None:
    """Goal reached by the first plan, every step executed exactly once and succeeded."""
    assert report["goal_reached"], report["reason"]
    ids = [e["action_id"] for e in report["executed"]]
    assert len(ids) == len(set(ids)) == 11, ids
    assert {e["status"] for e in report["executed"]} == {"succeeded"}
    assert report["replans"] == [] and report["plan_versions"] == 1


def test_secure_run_through_a_router_with_an_insider_attacking(pki: CellPki,
                                                              tmp_path: Path) -> None:
    port = _free_port()
    client = tmp_path / "client.json5"
    client.write_text(json.dumps({"mode": "client", "connect": [f"tls/127.0.0.1:{port}"]}))
    secure = ["--secure", str(pki.directory)]
    router = spawn([*SHOPFLOOR, "router", "--listen", f"tls/127.0.0.1:{port}", *secure])
    team = None
    try:
        assert "mTLS as router" in read_line(router, 30.0)
        team = spawn([*SHOPFLOOR, "sim-agents", str(PAPER), "--bus", str(client), *secure,
                      "--journal-dir", str(tmp_path / "agents")])
        assert "ready" in read_line(team, 30.0)
        attacker = BusConfig(mode="client", connect=[f"tls/127.0.0.1:{port}"]).secured(
            pki, "robot1")
        with insider(attacker) as seen:
            report = run_report(["--bus", str(client), *secure,
                                 "--journal", str(tmp_path / "run.journal")])
        assert seen["connected"]
        assert_untouched(report)
    finally:
        if team is not None:
            stop(team)
        stop(router)


def test_secure_peer_run_with_an_insider_attacking(pki: CellPki, tmp_path: Path) -> None:
    """The daemon listens, the in-process team connects with one session per agent."""
    port = _free_port()
    attacker = BusConfig(mode="peer", connect=[f"tls/127.0.0.1:{port}"]).secured(pki, "robot1")
    report, seen = attacked_peer_run(attacker, port, [
        "--sim-agents", "--secure", str(pki.directory), "--journal", str(tmp_path / "j")])
    assert seen["connected"]
    assert_untouched(report)


def test_without_security_the_same_insider_changes_the_run(tmp_path: Path) -> None:
    port = _free_port()
    attacker = BusConfig(mode="peer", connect=[f"tcp/127.0.0.1:{port}"])
    report, seen = attacked_peer_run(attacker, port, [
        "--sim-agents", "--journal", str(tmp_path / "j")])
    assert seen["connected"]
    assert any(r["trigger"] == "order" for r in report["replans"]), report["replans"]


def test_an_agent_process_speaks_as_its_own_identity_and_no_other(pki: CellPki,
                                                                  tmp_path: Path) -> None:
    """`shopfloor agent sim --secure DIR` takes the config's agent as its identity; with
    `--as robot2` the same robot1 adapter is not heard at all (wrong certificate)."""
    port = _free_port()
    ep = f"tls/127.0.0.1:{port}"
    conf = tmp_path / "robot1.yaml"
    conf.write_text(json.dumps({"cell": CELL, "agent": "robot1", "time_scale": 0,
                                "bus": {"mode": "client", "connect": [ep]}}))
    router = spawn([*SHOPFLOOR, "router", "--listen", ep, "--secure", str(pki.directory)])
    daemon = None
    try:
        read_line(router, 30.0)
        daemon = ZenohBus.open(BusConfig(mode="client", connect=[ep]).secured(pki, "daemon"),
                               CELL)
        got: list[Status] = []
        daemon.subscribe(daemon.keys.status("robot1"), got.append)
        for n, extra in enumerate(([], ["--as", "robot2"])):
            agent = spawn([*SHOPFLOOR, "agent", "sim", "--config", str(conf),
                           "--secure", str(pki.directory), *extra])
            try:
                assert "ready" in read_line(agent, 30.0)
                heard = daemon.wait_for_subscriber(daemon.keys.cmd("robot1"), 5.0)
                daemon.publish(daemon.keys.cmd("robot1"), Command(
                    cell=CELL, action_id=f"a{n}", plan_version=1, agent="robot1",
                    action="move", args=["robot1", "a", "b"], duration=0.0))
                if not extra:
                    assert heard
                    wait_until(lambda: any(s.action_id == "a0" and s.final for s in got),
                               10.0, "robot1's final status")
                else:
                    assert not heard  # robot2's certificate may not subscribe robot1's commands
                    time.sleep(1.0)  # what would have come back by now
                    assert not any(s.action_id == "a1" for s in got)
            finally:
                stop(agent)
    finally:
        if daemon is not None:
            daemon.close()
        stop(router)
