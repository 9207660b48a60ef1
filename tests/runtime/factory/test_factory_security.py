"""The factory's access control: generated for every cell from the factory file, and applied
by a real Zenoh router over mutual TLS: robot1 of one cell cannot speak for another cell's
robot1, and the coordinator reaches only order, quote, control, state and event keys."""

from __future__ import annotations

import dataclasses
import json
import threading
import time

import pytest

from lab.factory import FactoryRun, write_factory
from runtime.bus.access import factory_access_control, factory_identity
from runtime.bus.config import BusConfig
from runtime.bus.pki import Role, init_pki
from runtime.bus.session import open_session
from runtime.cli import main
from tests.support.processes import _free_port

CELLS = {cell: {"daemon": Role.DAEMON, "operator": Role.OPERATOR, "robot1": Role.AGENT}
         for cell in ("line_a", "line_b")}


def _rules_of(block: dict, subject: str) -> list[dict]:
    policy = next(p for p in block["policies"] if p["id"] == subject)
    return [r for r in block["rules"] if r["id"] in policy["rules"]]


def test_each_cells_identities_get_only_their_own_cells_keys():
    block = factory_access_control("f", CELLS, routers=["hall_1"])
    assert block["default_permission"] == "deny"
    for cell in CELLS:
        for name in CELLS[cell]:
            keys = [k for r in _rules_of(block, factory_identity(cell, name))
                    for k in r["key_exprs"]]
            other = "line_b" if cell == "line_a" else "line_a"
            assert keys and not any(k.startswith(f"shopfloor/{other}/") for k in keys)
            assert all(k.startswith((f"shopfloor/{cell}/", "shopfloor-factory/f/")) for k in keys)
    robot = _rules_of(block, "line_a.robot1")
    assert {k for r in robot if r["flows"] == ["ingress"] and "put" in r["messages"]
            for k in r["key_exprs"]} == {"shopfloor/line_a/agent/robot1/status",
                                         "shopfloor/line_a/agent/robot1/heartbeat",
                                         "shopfloor/line_a/knowledge/robot1"}
    coordinator = {k for r in _rules_of(block, "coordinator") for k in r["key_exprs"]}
    assert {k.rpartition("/")[2] for k in coordinator} <= {
        "order", "state", "events", "quote", "control", "*"}
    assert not any("/agent/" in k or k.endswith("/plan") for k in coordinator)


def test_factory_acl_prints_the_block(capsys):
    assert main(["factory", "acl", "domains/factory"]) == 0
    block = json.loads(capsys.readouterr().out)
    names = {s["id"] for s in block["subjects"]}
    assert {"paper_cell.robot1", "line_b.robot1", "heavy_line.worker_b", "coordinator",
            "hall_a"} <= names


@pytest.fixture
def mesh(tmp_path):
    """A router with the factory's access control and sessions as named identities."""
    names = [factory_identity(c, n) for c in CELLS for n in CELLS[c]] + ["coordinator", "hall_1"]
    pki = init_pki("test_factory", names, tmp_path / "pki")
    acl = factory_access_control("f", CELLS, routers=["hall_1"])
    port = _free_port()
    where = f"tls/127.0.0.1:{port}"
    opened = []

    def config(name: str, mode: str) -> BusConfig:
        ident = pki.identity(name)
        tls = {"root_ca_certificate": str(ident.ca), "enable_mtls": True,
               "verify_name_on_connect": True,
               "listen_private_key": str(ident.key), "listen_certificate": str(ident.cert),
               "connect_private_key": str(ident.key), "connect_certificate": str(ident.cert)}
        base = BusConfig(mode="router", listen=[where], source=name) if mode == "router" \
            else BusConfig(mode="client", connect=[where], source=name)
        return dataclasses.replace(base, tls=tls, access_control=acl)

    def session(name: str, mode: str = "client"):
        s = open_session(config(name, mode))
        opened.append(s)
        return s

    session("hall_1", "router")
    yield session
    for s in reversed(opened):
        s.close()


def _heard(session, key: str) -> list[str]:
    got: list[str] = []
    lock = threading.Lock()

    def on(sample) -> None:
        with lock:
            got.append(str(sample.key_expr))

    session.declare_subscriber(key, on)
    return got


def _until(predicate, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return bool(predicate())


def test_robot1_of_one_cell_cannot_speak_for_another_cells_robot1(mesh):
    daemon_a, daemon_b = mesh("line_a.daemon"), mesh("line_b.daemon")
    heard_a = _heard(daemon_a, "shopfloor/line_a/agent/*/status")
    heard_b = _heard(daemon_b, "shopfloor/line_b/agent/*/status")
    robot = mesh("line_a.robot1")
    time.sleep(0.5)  # the subscriptions travel
    for _ in range(5):  # the forgery first, then its own: both sent the same way
        robot.put("shopfloor/line_b/agent/robot1/status", b"{}")
        robot.put("shopfloor/line_a/agent/robot1/status", b"{}")
        time.sleep(0.05)
    assert _until(lambda: heard_a, 5.0), "robot1 of line_a was not heard in its own cell"
    time.sleep(0.5)
    assert heard_b == [], "robot1 of line_a spoke for line_b's robot1"


def test_the_coordinator_reaches_controls_but_never_an_agents_commands(mesh):
    daemon_a = mesh("line_a.daemon")
    robot = mesh("line_a.robot1")
    controls = _heard(daemon_a, "shopfloor/line_a/control")
    commands = _heard(robot, "shopfloor/line_a/agent/robot1/cmd")
    coordinator = mesh("coordinator")
    time.sleep(0.5)
    for _ in range(5):
        coordinator.put("shopfloor/line_a/agent/robot1/cmd", b"{}")
        coordinator.put("shopfloor/line_a/control", b"{}")
        time.sleep(0.05)
    assert _until(lambda: controls, 5.0), "the coordinator's control did not arrive"
    time.sleep(0.5)
    assert commands == [], "the coordinator commanded an agent"


@pytest.mark.parametrize("channel", ["agent/robot1/status", "agent/robot1/heartbeat",
                                     "knowledge/robot1", "control", "order"])
def test_no_identity_of_one_cell_is_heard_in_another(mesh, channel):
    """Every key another cell's daemon listens on, forged by line_a's robot1 and by line_a's
    daemon and operator: none of it reaches line_b."""
    daemon_b = mesh("line_b.daemon")
    heard = _heard(daemon_b, f"shopfloor/line_b/{channel}")
    own = mesh("line_b.operator") if channel in ("control", "order") else mesh("line_b.robot1")
    forgers = [mesh(f"line_a.{name}") for name in ("robot1", "daemon", "operator")]
    time.sleep(0.5)
    for _ in range(3):
        for forger in forgers:
            forger.put(f"shopfloor/line_b/{channel}", b"forged")
        time.sleep(0.05)
    own.put(f"shopfloor/line_b/{channel}", b"own")  # the cell's own identity is heard
    assert _until(lambda: heard, 5.0), f"line_b's own {channel} was not heard"
    time.sleep(0.5)
    assert len(heard) == 1, f"{len(heard) - 1} forged {channel} message(s) reached line_b"


def test_only_a_cells_daemon_answers_its_calls_for_quotes(mesh):
    """A forged quote would win orders: line_a's robot1 (another cell) and line_b's own robot1
    (not the daemon) declare line_b's quote queryable; only line_b's daemon is heard."""
    daemon_b = mesh("line_b.daemon")
    daemon_b.declare_queryable("shopfloor/line_b/quote",
                               lambda q: q.reply(q.key_expr, b"daemon"))
    for name in ("line_a.robot1", "line_b.robot1"):
        forger = mesh(name)
        forger.declare_queryable("shopfloor/line_b/quote",
                                 lambda q, who=name: q.reply(q.key_expr, who.encode()))
    coordinator = mesh("coordinator")
    time.sleep(0.5)
    answers = [r.ok.payload.to_bytes() for r in
               coordinator.get("shopfloor/line_b/quote?kind=finished_part;count=1", timeout=3.0)
               if r.ok is not None]
    assert answers == [b"daemon"], answers


@pytest.mark.slow
def test_a_secure_factory_runs_with_one_ca_and_the_factory_acl(tmp_path):
    """`shopfloor pki init FACTORY` and `factory run --secure`: every link mutual TLS, every
    session under the factory's access control, and orders still go to the best quote and
    are made (counted from the agents' journals)."""
    path = write_factory(tmp_path / "f", {"line_a": "paper_cell", "line_b": "paper_cell"})
    pki = tmp_path / "pki"
    assert main(["pki", "init", str(path), "--out", str(pki)]) == 0
    manifest = json.loads((pki / "line_b" / "cell.json").read_text())
    assert manifest["prefix"] == "line_b." and not (pki / "line_b" / "ca.key").exists()
    with FactoryRun(path, tmp_path / "run", secure=pki) as run:
        run.wait_ready()
        order = run.order("finished_part", 2)
        quoted = {q["cell"] for q in order["quotes"]}
        assert order["state"] == "assigned" and quoted, order
        # a cell that quotes late (a loaded machine) is passed over, and the reason says so
        assert all(f"{c}: no quote in 1 call(s)" in order["reason"]
                   for c in {"line_a", "line_b"} - quoted), order
        run.wait(lambda s: next(o for o in s["orders"] if o["id"] == order["id"])
                 .get("progress", {}).get("state") == "done", 60, "the order made")
        made = run.made()
        assert not made.problems and made.total("finished_part") == 2
    bus = json.loads((tmp_path / "run" / "bus" / "router-hall_1.json").read_text())
    assert all(ep.startswith("tls/") for ep in bus["listen"] + bus["connect"])
