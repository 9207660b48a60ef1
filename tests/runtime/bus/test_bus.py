"""The bus contract: keys, message schemas and their decode errors, configs, real sessions."""

from __future__ import annotations

import json
import subprocess
import threading
from pathlib import Path

import pytest

from runtime.bus.config import BusConfig, BusConfigError
from runtime.bus.interface import Bus
from runtime.bus.keys import Keys
from runtime.bus.messages import (
    MESSAGE_TYPES,
    BusMessageError,
    Command,
    Control,
    Event,
    Heartbeat,
    Knowledge,
    Message,
    Order,
    PlanUpdate,
    Query,
    Status,
    decode,
)
from runtime.bus.session import ZenohBus, open_session
from runtime.errors import ShopfloorError
from tests.support.processes import CELL, REPO, SHOPFLOOR, endpoint, read_line, spawn, stop, wait_until

SAMPLES: list[Message] = [
    Command(cell=CELL, action_id="a1", plan_version=3, agent="robot1", action="cooperate",
            args=["robot1", "human1", "base", "workspace"], agents=["robot1", "human1"],
            role="lead", duration=4.5, timeout=30,
            details={"location": "workspace", "info": "assembly_pose", "waypoints": [[1, 2]]}),
    Query(cell=CELL, action_id="a1", plan_version=3, agent="robot1"),
    Status(cell=CELL, action_id="a1", plan_version=3, agent="robot1", state="succeeded",
           learned=[{"item": "assembly_pose", "value": [0.5, 0.1, 0.2, 1, 0, 0, 0]}]),
    Status(cell=CELL, action_id="a1", agent="robot1", state="progress", reason="half",
           progress=0.5),
    Heartbeat(cell=CELL, agent="robot1", seq=7, busy="a1"),
    Knowledge(cell=CELL, agent="robot2", item="assembly_pose", known=True, value=[1.0],
              source="robot2 guided by human1"),
    Order(cell=CELL, goal=[{"kind": "finished_part", "at": "storage_3", "count": 2}]),
    Control(cell=CELL, command="agent_out", target="robot1", reason="gripper service",
            by="operator"),
    PlanUpdate(cell=CELL, plan_version=2, steps=[{"action": "pick", "args": ["robot1"]}], cost=12.5),
    Event(cell=CELL, kind="dispatch", data={"action_id": "a1"}),
]


def test_keys_live_under_the_cell_and_wildcards_cover_every_agent() -> None:
    keys = Keys("paper_cell")
    assert keys.cmd("robot1") == "shopfloor/paper_cell/agent/robot1/cmd"
    assert keys.status("robot1") == "shopfloor/paper_cell/agent/robot1/status"
    assert keys.heartbeat("human1") == "shopfloor/paper_cell/agent/human1/heartbeat"
    assert keys.knowledge("robot2") == "shopfloor/paper_cell/knowledge/robot2"
    assert keys.all_status() == "shopfloor/paper_cell/agent/*/status"
    assert keys.all_heartbeats() == "shopfloor/paper_cell/agent/*/heartbeat"
    assert keys.all_knowledge() == "shopfloor/paper_cell/knowledge/*"
    assert {keys.plan(), keys.events(), keys.state(), keys.order()} == {
        f"shopfloor/paper_cell/{k}" for k in ("plan", "events", "state", "order")
    }


@pytest.mark.parametrize("bad", ["", "a/b", "r*", "x y", "$a", "q?"])
def test_ids_that_would_change_the_key_are_refused(bad: str) -> None:
    with pytest.raises(ShopfloorError):
        Keys(bad)
    with pytest.raises(ShopfloorError):
        Keys("cell").cmd(bad)


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: m.type)
def test_every_message_type_round_trips(msg: Message) -> None:
    data = msg.to_json()
    back = decode(data)
    assert type(back) is type(msg)
    assert back == msg
    obj = json.loads(data)
    assert obj["type"] == msg.type and obj["schema"] == 1
    assert {"cell", "action_id", "plan_version", "stamp"} <= set(obj)
    assert type(msg).from_json(data) == msg


def test_all_declared_types_are_sampled() -> None:
    assert set(MESSAGE_TYPES) == {m.type for m in SAMPLES}


def good() -> dict:
    return json.loads(SAMPLES[2].to_json())


@pytest.mark.parametrize(
    ("payload", "needle"),
    [
        (b"{not json", "not JSON"),
        (b"\xff\xfe", "not JSON"),
        (b"[1, 2]", "JSON object"),
        (json.dumps({**good(), "type": "teleport"}).encode(), "unknown message type"),
        (json.dumps({k: v for k, v in good().items() if k != "state"}).encode(), "missing"),
        (json.dumps({k: v for k, v in good().items() if k != "stamp"}).encode(), "missing"),
        (json.dumps({**good(), "colour": "red"}).encode(), "unknown field"),
        (json.dumps({**good(), "schema": 2}).encode(), "schema version 2"),
        (json.dumps({**good(), "state": "exploded"}).encode(), "state must be"),
        (json.dumps({**good(), "seq": 1}).encode(), "unknown field"),
        (json.dumps({**good(), "plan_version": "3"}).encode(), "plan_version"),
        (json.dumps({**good(), "progress": 1.5}).encode(), "progress"),
        (json.dumps({**good(), "learned": [{"value": 1}]}).encode(), "learned"),
    ],
)
def test_decode_errors_are_bus_message_errors(payload: bytes, needle: str) -> None:
    with pytest.raises(BusMessageError, match=needle):
        decode(payload)


def test_typed_decode_refuses_another_type_and_bad_commands() -> None:
    with pytest.raises(BusMessageError, match="expected a 'command'"):
        Command.from_json(SAMPLES[2].to_json())
    with pytest.raises(BusMessageError, match="action must be"):
        Command(cell=CELL, agent="r", action="fly")
    with pytest.raises(BusMessageError, match="role"):
        Command(cell=CELL, agent="r", action="pick", role="boss")
    with pytest.raises(BusMessageError, match="not among"):
        Command(cell=CELL, agent="r", action="pick", agents=["h"])
    with pytest.raises(BusMessageError, match="goal entries"):
        Order(cell=CELL, goal=[{"kind": "x", "at": "y"}])
    with pytest.raises(BusMessageError, match="cannot encode"):
        Event(cell=CELL, kind="plan", data={"bad": float("nan")}).to_json()


# ---------------------------------------------------------------------- configs


@pytest.mark.parametrize(
    "ep", ["tcp/127.0.0.1:7447", "tcp/127.3.2.1:1", "tcp/[::1]:7447", "tcp/localhost:9",
           "udp/127.0.0.1:7447", "unixsock-stream//tmp/x.sock"]
)
def test_loopback_endpoints_are_accepted(ep: str) -> None:
    BusConfig(mode="peer", listen=[ep])


@pytest.mark.parametrize(
    "ep", ["tcp/0.0.0.0:7447", "tcp/[::]:7447", "tcp/192.168.1.10:7447", "tcp/10.0.0.1:1",
           "tcp/example.com:7447", "tcp/127.0.0.1", "nonsense"]
)
def test_other_endpoints_are_refused_unless_remote_is_allowed(ep: str) -> None:
    with pytest.raises(BusConfigError):
        BusConfig(mode="peer", connect=[ep])
    if ":" in ep.rpartition("/")[2] and ep.rpartition(":")[2].isdigit():
        # off loopback a plain link needs `insecure` too (tests/runtime/bus/test_security.py)
        BusConfig(mode="peer", connect=[ep], allow_remote=True, insecure=True)


def test_defaults_are_a_loopback_client_of_the_local_router() -> None:
    conf = BusConfig()
    assert (conf.mode, conf.connect, conf.listen, conf.allow_remote) == (
        "client", ["tcp/127.0.0.1:7447"], [], False)
    zconf = conf.to_zenoh()
    assert json.loads(zconf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(zconf.get_json("scouting/gossip/enabled")) is False
    assert json.loads(zconf.get_json("listen/endpoints")) == []
    assert BusConfig(mode="peer").connect == []


def test_config_files_load_in_every_format(tmp_path: Path) -> None:
    (tmp_path / "a.json5").write_text(
        "// comment\n{ mode: 'peer', listen: { endpoints: ['tcp/127.0.0.1:7448'], },\n"
        "  scouting: { multicast: { enabled: false }, gossip: { enabled: false } } }\n")
    (tmp_path / "b.json").write_text(json.dumps({"mode": "client",
                                                 "connect": ["tcp/127.0.0.1:7000"]}))
    (tmp_path / "c.yaml").write_text("mode: router\nlisten: [tcp/127.0.0.1:7001]\n")
    a, b, c = (BusConfig.load(tmp_path / n) for n in ("a.json5", "b.json", "c.yaml"))
    assert (a.mode, a.listen, a.connect) == ("peer", ["tcp/127.0.0.1:7448"], [])
    assert (b.mode, b.connect) == ("client", ["tcp/127.0.0.1:7000"])
    assert (c.mode, c.listen) == ("router", ["tcp/127.0.0.1:7001"])


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("{ mode: 'peer', scouting: { multicast: { enabled: true } } }", "scouting/multicast"),
        ("{ mode: 'peer', scouting: { gossip: { enabled: true } } }", "scouting/gossip"),
        ("{ mode: 'peer', listen: ['tcp/0.0.0.0:7447'] }", "not on loopback"),
        ("{ mode: 'peer', lisen: [] }", "unknown key"),
        ("{ mode: 'mesh' }", "mode must be"),
        ("{ mode: 'router' }", "router needs"),
        ("{ mode: 'peer', allow_remote: 'yes' }", "allow_remote"),
        ("{ mode: 'peer', listen: ", "cannot parse"),
    ],
)
def test_bad_config_files_name_the_file_and_problem(tmp_path: Path, text: str,
                                                    needle: str) -> None:
    path = tmp_path / "bad.json5"
    path.write_text(text)
    with pytest.raises(BusConfigError, match=needle) as err:
        BusConfig.load(path)
    assert str(path) in str(err.value)


def test_shipped_zenoh_configs_load_and_only_the_multihost_one_leaves_loopback() -> None:
    files = sorted((REPO / "deploy" / "zenoh").glob("*.json5"))
    assert {f.name for f in files} >= {"router.json5", "peer-local.json5", "client.json5"}
    for path in files:
        conf = BusConfig.load(path)
        assert conf.allow_remote == ("multihost" in path.name), path.name


# ---------------------------------------------------------------------- sessions


def collect(bus: Bus, key: str) -> tuple[list[Message], threading.Event]:
    got: list[Message] = []
    ev = threading.Event()

    def on(msg: Message) -> None:
        got.append(msg)
        ev.set()

    bus.subscribe(key, on)
    return got, ev


def test_peer_to_peer_delivers_statuses_as_sent_duplicates_and_disorder_included(
    bus_pair: tuple[Bus, Bus],
) -> None:
    daemon, agent = bus_pair
    got, _ = collect(daemon, daemon.keys.all_status())
    assert agent.wait_for_subscriber(agent.keys.status("robot1"), 5.0)
    states = ["running", "accepted", "running", "succeeded", "succeeded"]
    for i, state in enumerate(states):
        agent.publish(agent.keys.status("robot1"),
                      Status(cell=CELL, action_id="a1", plan_version=1, agent="robot1",
                             state=state, stamp=1000.0 + i))
    wait_until(lambda: len(got) == len(states), 5.0, "all statuses")
    assert [m.state for m in got] == states
    assert [m.stamp for m in got] == [1000.0 + i for i in range(len(states))]


def test_undecodable_and_foreign_cell_messages_are_dropped_not_fatal(
    bus_pair: tuple[Bus, Bus], caplog: pytest.LogCaptureFixture,
) -> None:
    daemon, agent = bus_pair
    got, _ = collect(daemon, daemon.keys.all_heartbeats())
    key = agent.keys.heartbeat("robot1")
    assert agent.wait_for_subscriber(key, 5.0)
    agent.session.put(key, b"garbage")
    agent.session.put(key, Heartbeat(cell="othercell", agent="robot1", seq=1).to_json())
    agent.publish(key, Heartbeat(cell=CELL, agent="robot1", seq=2))
    wait_until(lambda: got, 5.0, "the valid heartbeat")
    assert [m.seq for m in got] == [2]
    assert "not JSON" in caplog.text and "othercell" in caplog.text


def test_publish_refuses_a_message_of_another_cell(bus_pair: tuple[Bus, Bus]) -> None:
    with pytest.raises(BusMessageError):
        bus_pair[0].publish(bus_pair[0].keys.events(), Event(cell="elsewhere", kind="plan"))


def test_queue_subscribe_merges_keys_into_one_queue(bus_pair: tuple[Bus, Bus]) -> None:
    daemon, agent = bus_pair
    events = daemon.queue_subscribe([daemon.keys.all_status(), daemon.keys.all_knowledge(),
                                     daemon.keys.order()])
    assert agent.wait_for_subscriber(agent.keys.order(), 5.0)
    assert agent.wait_for_subscriber(agent.keys.knowledge("robot2"), 5.0)
    sent = [SAMPLES[2], SAMPLES[5], SAMPLES[6]]
    agent.publish(agent.keys.status("robot1"), sent[0])
    agent.publish(agent.keys.knowledge("robot2"), sent[1])
    agent.publish(agent.keys.order(), sent[2])
    received = [events.get(timeout=5.0) for _ in sent]
    assert sorted(m.type for m in received) == sorted(m.type for m in sent)
    assert {m.to_json() for m in received} == {m.to_json() for m in sent}


def test_state_queryable_answers_current_state(bus_pair: tuple[Bus, Bus]) -> None:
    daemon, monitor = bus_pair
    assert monitor.query_state(timeout=0.3) is None
    state = {"plan_version": 1}
    daemon.declare_state_queryable(lambda: dict(state))
    wait_until(lambda: monitor.query_state(timeout=0.5) is not None, 5.0, "queryable")
    state["plan_version"] = 2
    assert monitor.query_state(timeout=2.0) == {"plan_version": 2}


def test_a_failing_state_function_answers_nothing_usable(bus_pair: tuple[Bus, Bus]) -> None:
    daemon, monitor = bus_pair

    def broken() -> dict:
        raise RuntimeError("boom")

    daemon.declare_state_queryable(broken)
    assert monitor.query_state(timeout=0.5) is None


def test_client_without_router_fails_with_a_clear_error(free_port, loopback_config) -> None:
    conf = loopback_config("client", connect=[free_port()], connect_timeout=0.2)
    with pytest.raises(ShopfloorError, match="shopfloor router"):
        open_session(conf)


def test_clients_talk_through_shopfloor_router(router: str) -> None:
    conf = BusConfig(mode="client", connect=[router], connect_timeout=5.0)
    with ZenohBus.open(conf, CELL) as daemon, ZenohBus.open(conf, CELL) as agent:
        got, ev = collect(agent, agent.keys.cmd("robot1"))
        assert daemon.wait_for_subscriber(daemon.keys.cmd("robot1"), 5.0)
        daemon.publish(daemon.keys.cmd("robot1"), SAMPLES[0])
        assert ev.wait(5.0)
        assert got == [SAMPLES[0]]


def test_router_refuses_an_endpoint_off_loopback() -> None:
    proc = subprocess.run([*SHOPFLOOR, "router", "--listen", "tcp/0.0.0.0:7447"], cwd=REPO,
                          capture_output=True, text=True, timeout=30)
    assert proc.returncode != 0
    assert "not on loopback" in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_router_prints_where_it_listens(free_port) -> None:
    ep = endpoint(free_port())
    proc = spawn([*SHOPFLOOR, "router", "--listen", ep])
    try:
        line = read_line(proc, 20.0)
        assert "listening on" in line and ep in line
    finally:
        assert stop(proc) == 0


def test_router_reads_its_config_file_and_refuses_a_non_router_one(
    tmp_path: Path, free_port,
) -> None:
    ep = endpoint(free_port())
    good_file = tmp_path / "router.json5"
    good_file.write_text(f"{{ mode: 'router', listen: {{ endpoints: ['{ep}'] }} }}")
    proc = spawn([*SHOPFLOOR, "router", "--config", str(good_file), "--json"])
    try:
        info = json.loads(read_line(proc, 20.0))
        assert info["mode"] == "router" and info["listen"] == [ep] and info["zid"]
    finally:
        assert stop(proc) == 0
    peer_file = tmp_path / "peer.json5"
    peer_file.write_text(f"{{ mode: 'peer', listen: ['{ep}'] }}")
    done = subprocess.run([*SHOPFLOOR, "router", "--config", str(peer_file)], cwd=REPO,
                          capture_output=True, text=True, timeout=30)
    assert done.returncode != 0 and 'must be "router"' in done.stderr
