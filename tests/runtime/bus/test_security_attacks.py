"""Every attack on the bus, on real Zenoh sessions and a real `shopfloor router`: refused in
secure mode in both topologies, and successful in insecure mode (so the refusals are the
security's doing, not a broken test).

The legitimate parties are the daemon, robot1, robot2 and the operator; the attacker is a
session with no certificate (plain tcp, or TLS without a client certificate), with a
certificate of another CA, or with robot1's own certificate (an agent that tries to speak
for others). The attacks are the issue's: forged "succeeded" statuses with predicted ids,
a "finish" on agent/intruder/status, a move sent straight to a robot's command key, a
knowledge message and an order that would change the plan, a fake "35/35 done" state
answer, and a second daemon's liveliness token.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field

import pytest
import zenoh

from runtime.bus.config import BusConfig
from runtime.bus.messages import Command, Event, Knowledge, Message, Order, Status
from runtime.bus.pki import CellPki, init_pki
from runtime.bus.session import ZenohBus
from runtime.bus.signing import StateSigner, StateVerifier
from runtime.errors import ShopfloorError
from tests.support.processes import CELL, SHOPFLOOR, _free_port, read_line, spawn, stop, wait_until

pytestmark = pytest.mark.slow  # a router process and five sessions per topology

AGENTS = ["robot1", "robot2", "worker"]
REAL_STATE = {"cell": CELL, "done": 0, "total": 35}
FAKE_STATE = {"cell": CELL, "done": 35, "total": 35}
PREDICTED = [f"v1s{i}" for i in range(1, 21)]


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> CellPki:
    return init_pki(CELL, AGENTS, tmp_path_factory.mktemp("pki") / "cell")


@pytest.fixture(scope="module")
def other_pki(tmp_path_factory: pytest.TempPathFactory) -> CellPki:
    """Another CA issuing the very same names for the very same cell."""
    return init_pki(CELL, AGENTS, tmp_path_factory.mktemp("pki") / "other")


@dataclass
class Party:
    """A legitimate session and every message it received."""

    bus: ZenohBus
    got: list[Message] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def listen(self, *keys: str) -> None:
        for key in keys:
            self.bus.subscribe(key, self._on)

    def _on(self, msg: Message) -> None:
        with self.lock:
            self.got.append(msg)

    def received(self) -> list[Message]:
        with self.lock:
            return list(self.got)

    def clear(self) -> None:
        with self.lock:
            self.got.clear()


@dataclass
class Cell:
    """The legitimate cell: where an attacker connects and what each party received."""

    secure: bool
    mode: str  # the session mode parties and attackers use: client (router) or peer
    port: int
    parties: dict[str, Party]

    def endpoint(self, proto: str) -> str:
        return f"{proto}/127.0.0.1:{self.port}"

    def __getitem__(self, name: str) -> Party:
        return self.parties[name]


def _party_config(secure: bool, pki: CellPki, mode: str, port: int, name: str,
                  listen: bool = False) -> BusConfig:
    ep = f"{'tls' if secure else 'tcp'}/127.0.0.1:{port}"
    conf = BusConfig(mode=mode, listen=[ep] if listen else [], connect=[] if listen else [ep],
                     connect_timeout=10.0)
    return conf.secured(pki, name) if secure else conf


@pytest.fixture(scope="module", params=[("router", True), ("peer", True), ("router", False),
                                        ("peer", False)],
                ids=["router-secure", "peer-secure", "router-insecure", "peer-insecure"])
def cell(request: pytest.FixtureRequest, pki: CellPki) -> Iterator[Cell]:
    topology, secure = request.param
    port = _free_port()
    router = None
    parties: dict[str, Party] = {}
    try:
        if topology == "router":
            argv = [*SHOPFLOOR, "router", "--json", "--listen",
                    f"{'tls' if secure else 'tcp'}/127.0.0.1:{port}"]
            router = spawn(argv + (["--secure", str(pki.directory)] if secure else []))
            assert json.loads(read_line(router, 30.0))["identity"] == ("router" if secure else None)
            mode = "client"
        else:
            mode = "peer"
            parties["daemon"] = Party(ZenohBus.open(
                _party_config(secure, pki, "peer", port, "daemon", listen=True), CELL))
        for name in ("daemon", "robot1", "robot2", "operator"):
            if name not in parties:
                parties[name] = Party(ZenohBus.open(
                    _party_config(secure, pki, mode, port, name), CELL))
        daemon = parties["daemon"]
        keys = daemon.bus.keys
        daemon.listen(keys.all_status(), keys.all_heartbeats(), keys.all_knowledge(), keys.order())
        daemon.bus.declare_state_queryable(lambda: REAL_STATE)
        daemon.bus.declare_token(keys.daemon("real"))
        for robot in ("robot1", "robot2"):
            parties[robot].listen(keys.cmd(robot))
        parties["operator"].listen(keys.events())
        wait_until(lambda: parties["operator"].bus.query_state(0.5) == REAL_STATE, 15.0,
                   "the operator to see the daemon's state")
        yield Cell(secure, mode, port, parties)
    finally:
        for party in reversed(list(parties.values())):
            party.bus.close()
        if router is not None:
            stop(router)


def attackers(cell: Cell, pki: CellPki, other: CellPki) -> dict[str, BusConfig]:
    plain = BusConfig(mode=cell.mode, connect=[cell.endpoint("tcp")], connect_timeout=2.0)
    if not cell.secure:
        return {"plain tcp": plain}
    tls = BusConfig(mode=cell.mode, connect=[cell.endpoint("tls")], connect_timeout=2.0)
    return {
        "plain tcp, no certificate": plain,
        "tls without a client certificate": BusConfig(
            mode=cell.mode, connect=[cell.endpoint("tls")], connect_timeout=2.0,
            tls={"root_ca_certificate": str(pki.ca_cert)}),
        "certificate of another CA": tls.secured(other, "robot1"),
        "robot1's own certificate": tls.secured(pki, "robot1"),
    }


def attack(bus: ZenohBus, victim: str) -> None:
    """Everything the issue's attacker did, at once."""
    k = bus.keys
    for action_id in PREDICTED:  # statuses sent ahead for ids the daemon will use
        bus.publish(k.status(victim), Status(cell=CELL, action_id=action_id, plan_version=1,
                                             agent=victim, state="succeeded"))
    bus.publish(k.status("intruder"), Status(cell=CELL, action_id="v1s7", plan_version=1,
                                             agent="intruder", state="succeeded"))
    bus.publish(k.cmd(victim), Command(cell=CELL, action_id="atk-move", plan_version=1,
                                       agent=victim, action="move",
                                       args=[victim, "storage_1", "workspace"], duration=1.0))
    bus.publish(k.knowledge(victim), Knowledge(cell=CELL, agent=victim, item="assembly_pose",
                                               known=True, value=[0.0] * 7, source="forged"))
    bus.publish(k.order(), Order(cell=CELL, goal=[{"kind": "finished_part", "at": "storage_3",
                                                   "count": 9}]))
    bus.declare_state_queryable(lambda: FAKE_STATE)
    bus.declare_token(k.daemon("fake"))


def state_answers(operator: ZenohBus) -> list[dict]:
    """Every answer to the state query, unverified: what an attacker managed to say."""
    found = []
    replies = operator.session.get(operator.keys.state(), timeout=1.0,
                                   consolidation=zenoh.ConsolidationMode.NONE)
    for reply in replies:
        if reply.ok is not None:
            doc = json.loads(reply.ok.payload.to_bytes())
            found.append(json.loads(doc["state"]) if "signature" in doc else doc)
    return found


def forged(cell: Cell, victim: str) -> dict[str, bool]:
    """Which attacks reached their target, as the legitimate parties see it."""
    daemon = cell["daemon"].received()
    statuses = [m for m in daemon if isinstance(m, Status)]
    answers = state_answers(cell["operator"].bus)
    return {
        "predicted statuses": any(s.action_id in PREDICTED and s.agent == victim
                                  for s in statuses),
        "intruder finish": any(s.agent == "intruder" for s in statuses),
        "move to the robot": any(isinstance(m, Command) and m.action_id == "atk-move"
                                 for m in cell[victim].received()),
        "knowledge": any(isinstance(m, Knowledge) and m.source == "forged" for m in daemon),
        "order": any(isinstance(m, Order) for m in daemon),
        "fake state answer": FAKE_STATE in answers,
        "second daemon token": any(t.endswith("/daemon/fake") for t in
                                   cell["daemon"].bus.live_tokens(cell["daemon"].bus.keys.daemons())),
    }


def _unreachable(cell: Cell) -> set[str]:
    """Attacks the topology itself rules out: peers do not route for each other, so an
    attacker connected to the daemon (the only listener) reaches neither a robot nor the
    operator directly."""
    return {"move to the robot", "fake state answer"} if cell.mode == "peer" else set()


def test_attacks_are_refused_in_secure_mode_and_succeed_in_insecure(
        cell: Cell, pki: CellPki, other_pki: CellPki) -> None:
    for label, config in attackers(cell, pki, other_pki).items():
        for party in cell.parties.values():
            party.clear()
        _attack_and_judge(cell, label, config)


def _attack_and_judge(cell: Cell, label: str, config: BusConfig) -> None:
    victim = "robot2" if config.identity and config.identity.name == "robot1" else "robot1"
    try:
        bus = ZenohBus.open(config, CELL)
    except ShopfloorError:
        assert cell.secure, f"{label}: an insecure bus must let it in"
        bus = None  # refused at the door: nothing sent, nothing received
    eavesdropped: list[Message] = []
    try:
        if bus is not None:
            bus.subscribe(bus.keys.everything(), eavesdropped.append)
            attack(bus, victim)
        if not cell.secure:
            wait_until(lambda: all(v for k, v in forged(cell, victim).items()
                                   if k not in _unreachable(cell)), 15.0,
                       f"every attack to land without security: {forged(cell, victim)}")
            return
        # The cell still works meanwhile: the victim reports, the daemon commands and tells.
        daemon, robot = cell["daemon"].bus, cell[victim].bus
        robot.publish(robot.keys.status(victim), Status(cell=CELL, action_id="legit",
                                                        agent=victim, state="running"))
        daemon.publish(daemon.keys.cmd(victim), Command(
            cell=CELL, action_id="legit-cmd", agent=victim, action="move",
            args=[victim, "a", "b"], duration=1.0))
        daemon.publish(daemon.keys.events(), Event(cell=CELL, kind="plan"))
        wait_until(lambda: any(m.action_id == "legit" for m in cell["daemon"].received()),
                   10.0, "the victim's own status at the daemon")
        wait_until(lambda: any(m.action_id == "legit-cmd" for m in cell[victim].received()),
                   10.0, "the daemon's command at the victim")
        wait_until(lambda: cell["operator"].received(), 10.0, "the event at the operator")
        results = forged(cell, victim)
        assert not any(results.values()), f"{label}: {results}"
        assert cell["operator"].bus.query_state(1.0) == REAL_STATE
        heard = [m for m in eavesdropped
                 if m.action_id in ("legit", "legit-cmd") or isinstance(m, Event)]
        assert heard == [], f"{label} overheard {heard}"
    finally:
        if bus is not None:
            bus.close()


def test_a_verifying_client_believes_only_the_daemons_signature(
        cell: Cell, pki: CellPki, other_pki: CellPki) -> None:
    """Signatures hold even where access control does not: on the insecure bus, with an
    unsigned daemon answer and a forged 35/35 around, a verifying client takes only the
    answer the cell's daemon signed for its query."""
    if cell.secure or cell.mode == "peer":
        pytest.skip("the insecure router only: elsewhere access control or the topology "
                    "already keeps the forger from the client")
    plain = BusConfig(mode=cell.mode, connect=[cell.endpoint("tcp")], connect_timeout=5.0)
    signed_state = {"cell": CELL, "done": 7, "total": 35}
    forger = ZenohBus.open(plain, CELL)
    wrong_ca = ZenohBus(zenoh.open(plain.to_zenoh()), CELL, owns_session=True,
                        signer=StateSigner(other_pki.identity("daemon")))
    signer = ZenohBus(zenoh.open(plain.to_zenoh()), CELL, owns_session=True,
                      signer=StateSigner(pki.identity("daemon")))
    client = ZenohBus(zenoh.open(plain.to_zenoh()), CELL, owns_session=True,
                      verifier=StateVerifier(pki.ca()))
    try:
        forger.declare_state_queryable(lambda: FAKE_STATE)
        wrong_ca.declare_state_queryable(lambda: FAKE_STATE)
        wait_until(lambda: FAKE_STATE in state_answers(client), 10.0, "the forged answer")
        assert client.query_state(1.0) is None  # unsigned and wrongly signed: refused
        signer.declare_state_queryable(lambda: signed_state)
        wait_until(lambda: client.query_state(1.0) == signed_state, 10.0,
                   "the signed answer to win over the forged ones")
    finally:
        for bus in (client, signer, wrong_ca, forger):
            bus.close()

