"""The secure bus, the quick parts: identities, configs, the generated access control,
signed state answers, the per-agent bus, and the command line's errors."""

from __future__ import annotations

import json
import stat
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import NameOID

from runtime.bus.access import cell_access_control, check_access_control
from runtime.bus.config import BusConfig, BusConfigError, Security
from runtime.bus.messages import Status
from runtime.bus.per_agent import PerAgentBus
from runtime.bus.pki import CellPki, PkiError, Role, init_pki, verify_certificate
from runtime.bus.session import ZenohBus
from runtime.bus.signing import SignatureError, StateSigner, StateVerifier, new_nonce
from runtime.errors import ShopfloorError
from tests.support.processes import CELL, REPO, SHOPFLOOR, spawn, stop, wait_until

AGENTS = ["robot1", "robot2", "worker"]


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> CellPki:
    return init_pki(CELL, AGENTS, tmp_path_factory.mktemp("pki") / "cell")


def run_cli(*argv: str) -> tuple[int, str, str]:
    proc = spawn([*SHOPFLOOR, *argv])
    try:
        out, err = proc.communicate(timeout=60)
    finally:
        stop(proc)
    return proc.returncode, out, err


# ---------------------------------------------------------------------- identities


def test_init_writes_a_ca_and_one_identity_per_process_with_private_keys(pki: CellPki) -> None:
    assert dict(pki.identities) == {"daemon": Role.DAEMON, "operator": Role.OPERATOR,
                                    "router": Role.ROUTER, "robot1": Role.AGENT,
                                    "robot2": Role.AGENT, "worker": Role.AGENT}
    assert stat.S_IMODE(pki.directory.stat().st_mode) == 0o700
    ca = pki.ca()
    for name in pki.identities:
        ident = pki.identity(name)
        assert stat.S_IMODE(ident.key.stat().st_mode) == 0o600
        cert = verify_certificate(ident.cert.read_bytes(), ca, name)
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert "127.0.0.1" in [str(ip) for ip in sans.get_values_for_type(x509.IPAddress)]
        # the key really belongs to the certificate
        public = ident.private_key().public_key().public_bytes(
            serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)
        assert public == cert.public_key().public_bytes(
            serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)
    assert stat.S_IMODE((pki.directory / "ca.key").stat().st_mode) == 0o600


def test_a_certificate_is_refused_for_another_name_or_from_another_ca(
        pki: CellPki, tmp_path: Path) -> None:
    other = init_pki(CELL, AGENTS, tmp_path / "other")
    with pytest.raises(ShopfloorError, match="not 'daemon'"):
        verify_certificate(pki.identity("robot1").cert.read_bytes(), pki.ca(), "daemon")
    with pytest.raises(ShopfloorError, match="not issued by the cell CA"):
        verify_certificate(other.identity("daemon").cert.read_bytes(), pki.ca(), "daemon")


def test_issue_adds_renews_and_refuses_clashes(tmp_path: Path) -> None:
    pki = init_pki(CELL, ["robot1"], tmp_path / "p")
    old = pki.identity("robot1").cert.read_bytes()
    pki.issue("robot3")
    assert CellPki.load(pki.directory).identities["robot3"] is Role.AGENT
    with pytest.raises(PkiError, match="--renew"):
        pki.issue("robot1")
    pki.issue("robot1", renew=True)
    assert pki.identity("robot1").cert.read_bytes() != old
    with pytest.raises(PkiError, match="has role daemon, not agent"):
        pki.issue("daemon", Role.AGENT, renew=True)
    with pytest.raises(PkiError, match="clash"):
        init_pki(CELL, ["operator"], tmp_path / "q")
    with pytest.raises(PkiError, match="not an empty folder"):
        init_pki(CELL, ["robot1"], pki.directory)


def test_a_key_others_can_read_is_refused(tmp_path: Path) -> None:
    pki = init_pki(CELL, ["robot1"], tmp_path / "p")
    pki.identity("robot1").key.chmod(0o644)
    with pytest.raises(PkiError, match="readable by others"):
        pki.identity("robot1")


# ---------------------------------------------------------------------- configs


def test_off_loopback_plain_links_need_insecure_and_tls_listeners_need_mtls() -> None:
    with pytest.raises(BusConfigError, match="without TLS"):
        BusConfig(mode="client", connect=["tcp/192.0.2.10:7447"], allow_remote=True)
    BusConfig(mode="client", connect=["tcp/192.0.2.10:7447"], allow_remote=True, insecure=True)
    BusConfig(mode="client", connect=["tls/192.0.2.10:7447"], allow_remote=True)
    with pytest.raises(BusConfigError, match="not on loopback"):
        BusConfig(mode="client", connect=["tls/192.0.2.10:7447"])  # TLS is no licence to leave
    with pytest.raises(BusConfigError, match="root_ca_certificate"):
        BusConfig(mode="client", connect=["tls/127.0.0.1:7447"]).to_zenoh()
    server_only = {"listen_certificate": "/x.pem", "listen_private_key": "/x.key"}
    with pytest.raises(BusConfigError, match="enable_mtls"):
        BusConfig(mode="router", listen=["tls/192.0.2.10:7447"], allow_remote=True,
                  tls=server_only).to_zenoh()


def test_secured_configs_carry_mtls_the_acl_and_only_tls_endpoints(pki: CellPki) -> None:
    conf = BusConfig(mode="peer", listen=["tls/127.0.0.1:7448"]).secured(pki, "daemon")
    zconf = conf.to_zenoh()
    tls = json.loads(zconf.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
    assert tls["listen_certificate"].endswith("daemon.pem")
    acl = json.loads(zconf.get_json("access_control"))
    assert (acl["enabled"], acl["default_permission"]) == (True, "deny")
    with pytest.raises(BusConfigError, match="only tls/ endpoints"):
        BusConfig(mode="peer", listen=["tcp/127.0.0.1:7448"]).secured(pki, "daemon")
    with pytest.raises(PkiError, match="no identity 'robot9'"):
        BusConfig(mode="client", connect=["tls/127.0.0.1:7447"]).secured(pki, "robot9")
    with pytest.raises(BusConfigError, match="not 'other'"):
        Security(pki.directory).pki("other")
    with pytest.raises(BusConfigError, match="exclude"):
        Security(pki.directory, insecure=True)


def test_config_files_take_a_tls_block_and_access_control(pki: CellPki, tmp_path: Path) -> None:
    acl = cell_access_control(pki.cell, pki.identities)
    path = tmp_path / "router.json5"
    path.write_text(json.dumps({
        "mode": "router", "listen": {"endpoints": ["tls/127.0.0.1:7447"]},
        "transport": {"link": {"tls": {"root_ca_certificate": str(pki.ca_cert),
                                       "listen_certificate": "../router.pem",
                                       "listen_private_key": "../router.key",
                                       "enable_mtls": True}}},
        "access_control": acl}))
    (tmp_path / "router.pem").write_bytes(pki.identity("router").cert.read_bytes())
    (tmp_path / "router.key").write_bytes(b"key")
    sub = tmp_path / "sub"
    sub.mkdir()
    moved = sub / "router.json5"
    path.rename(moved)
    conf = BusConfig.load(moved)
    assert conf.tls["listen_certificate"] == str((tmp_path / "router.pem").resolve())
    assert conf.access_control == acl
    conf.to_zenoh()


@pytest.mark.parametrize(("block", "needle"), [
    ({"transport": {"link": {"tcp": {}}}}, "only transport: {link: {tls"),
    ({"transport": {"link": {"tls": {"enable_mtls": "yes"}}}}, "enable_mtls: must be true"),
    ({"transport": {"link": {"tls": {"root_ca_certificate": "nope.pem"}}}}, "no such file"),
    ({"transport": {"link": {"tls": {"root_ca": "a.pem"}}}}, "unknown option"),
    ({"access_control": {"enabled": True, "default_permission": "maybe"}}, "default_permission"),
    ({"access_control": {"rules": [{"id": "r", "permission": "allow", "messages": ["shout"],
                                    "key_exprs": ["a"]}]}}, r"rules\[0\].messages"),
    ({"access_control": {"rules": [], "subjects": [],
                         "policies": [{"rules": ["r"], "subjects": ["s"]}]}}, "unknown id"),
    ({"insecure": "yes"}, "insecure: must be true"),
])
def test_bad_tls_and_acl_blocks_name_the_file_and_field(tmp_path: Path, block: dict,
                                                       needle: str) -> None:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"mode": "client", "connect": ["tls/127.0.0.1:7447"], **block}))
    with pytest.raises(BusConfigError, match=needle) as err:
        BusConfig.load(path)
    assert str(path) in str(err.value)


def test_every_shipped_config_is_secure_or_on_loopback_and_the_acl_is_valid(pki: CellPki) -> None:
    for path in sorted((REPO / "deploy" / "zenoh").glob("*.json5")):
        conf = BusConfig.load(path)
        eps = conf.listen + (conf.connect or [])
        if "secure" in path.name or "multihost" in path.name:
            conf.secured(pki, "router")  # refuses anything but tls/
        else:
            assert all(ep.startswith("tcp/127.0.0.1:") for ep in eps), path.name
    check_access_control(cell_access_control(pki.cell, pki.identities), "generated")


# ---------------------------------------------------------------------- access control


def grants(acl: dict, subject: str, flow: str, message: str) -> set[str]:
    """The key expressions `subject` is allowed for (flow, message) by the block."""
    rules = {r["id"]: r for r in acl["rules"]}
    ids = [rid for p in acl["policies"] if subject in p["subjects"] for rid in p["rules"]]
    return {k for rid in ids for k in rules[rid]["key_exprs"]
            if flow in rules[rid]["flows"] and message in rules[rid]["messages"]}


def test_the_acl_gives_each_role_exactly_its_keys(pki: CellPki) -> None:
    acl = cell_access_control(pki.cell, pki.identities)
    p = f"shopfloor/{CELL}"
    assert acl["default_permission"] == "deny"
    assert {s["id"]: s["cert_common_names"] for s in acl["subjects"]}["robot1"] == ["robot1"]
    assert grants(acl, "robot1", "ingress", "put") == {
        f"{p}/agent/robot1/status", f"{p}/agent/robot1/heartbeat", f"{p}/knowledge/robot1"}
    assert grants(acl, "robot1", "ingress", "declare_subscriber") == {f"{p}/agent/robot1/cmd"}
    for message in ("declare_queryable", "reply", "liveliness_token", "query"):
        assert grants(acl, "robot1", "ingress", message) == set()
    assert grants(acl, "daemon", "ingress", "put") == {
        f"{p}/agent/*/cmd", f"{p}/plan", f"{p}/events"}
    assert grants(acl, "daemon", "ingress", "reply") == {f"{p}/state"}
    assert grants(acl, "daemon", "ingress", "liveliness_token") == {f"{p}/daemon/*"}
    assert grants(acl, "operator", "ingress", "put") == {f"{p}/order", f"{p}/control"}
    assert grants(acl, "operator", "ingress", "declare_subscriber") == {
        f"{p}/events", f"{p}/plan", f"{p}/agent/*/status", f"{p}/agent/*/heartbeat"}
    assert grants(acl, "operator", "ingress", "query") == {f"{p}/state"}
    assert grants(acl, "router", "ingress", "put") == {f"{p}/**"}


# ---------------------------------------------------------------------- signed state


def test_state_answers_verify_only_from_the_daemon_for_this_query(pki: CellPki,
                                                                  tmp_path: Path) -> None:
    verifier = StateVerifier(pki.ca())
    state = json.dumps({"done": 3, "total": 35}).encode()
    nonce = new_nonce()
    good = StateSigner(pki.identity("daemon")).sign(nonce, state)
    assert verifier.verify(nonce, good) == state
    with pytest.raises(SignatureError, match="another query"):
        verifier.verify(new_nonce(), good)  # a replayed answer
    with pytest.raises(SignatureError, match="not 'daemon'"):
        verifier.verify(nonce, StateSigner(pki.identity("robot1")).sign(nonce, state))
    other = init_pki(CELL, [], tmp_path / "other")
    with pytest.raises(SignatureError, match="not issued by the cell CA"):
        verifier.verify(nonce, StateSigner(other.identity("daemon")).sign(nonce, state))
    forged = json.loads(good)
    forged["state"] = json.dumps({"done": 35, "total": 35})
    with pytest.raises(SignatureError, match="does not match"):
        verifier.verify(nonce, json.dumps(forged).encode())
    with pytest.raises(SignatureError, match="not signed"):
        verifier.verify(nonce, state)


# ---------------------------------------------------------------------- command line


def test_pki_cli_init_issue_and_acl(tmp_path: Path) -> None:
    out = tmp_path / "pki"
    code, stdout, err = run_cli("pki", "init", str(REPO / "domains" / "paper_cell"),
                                "--out", str(out), "--json")
    assert code == 0, err
    doc = json.loads(stdout)
    assert doc["cell"] == "paper_cell"
    assert {i["name"] for i in doc["identities"]} == {
        "daemon", "operator", "router", "robot1", "robot2", "worker"}
    code, stdout, err = run_cli("pki", "issue", "robot3", "--dir", str(out), "--json")
    assert code == 0, err
    assert json.loads(stdout)["identities"][0]["name"] == "robot3"
    code, stdout, _ = run_cli("pki", "acl", str(out))
    assert code == 0
    assert {s["id"] for s in json.loads(stdout)["subjects"]} >= {"robot3", "daemon"}


def test_cli_errors_are_one_line_without_traceback(pki: CellPki) -> None:
    paper = str(REPO / "domains" / "paper_cell")
    for argv, needle in [
        (["pki", "issue", "robot1", "--dir", str(pki.directory)], "--renew"),
        (["pki", "issue", "x", "--dir", "/nonexistent/pki"], "no cell.json"),
        (["status", paper, "--secure", str(pki.directory)], "not 'paper_cell'"),
        (["status", paper, "--as", "robot1"], "--as NAME goes with --secure"),
    ]:
        code, _, err = run_cli(*argv)
        assert code == 1, argv
        assert needle in err and "Traceback" not in err, err


def test_cli_refuses_plain_tcp_off_loopback_unless_insecure(tmp_path: Path) -> None:
    conf = tmp_path / "remote.json5"
    conf.write_text('{ mode: "router", listen: ["tcp/192.0.2.10:7447"], allow_remote: true }')
    code, _, err = run_cli("router", "--config", str(conf))
    assert code == 1 and "without TLS" in err and "Traceback" not in err
    code, _, err = run_cli("router", "--config", str(conf), "--secure", "/x", "--insecure")
    assert code == 1 and "exclude each other" in err


def test_a_per_agent_bus_speaks_for_each_agent_through_its_own_session(
        free_port, loopback_config) -> None:
    port = free_port()
    with ZenohBus.open(loopback_config("peer", listen=[port]), CELL) as daemon:
        got: list = []
        daemon.subscribe(daemon.keys.all_status(), got.append)
        buses = {a: ZenohBus.open(loopback_config("peer", connect=[port]), CELL)
                 for a in ("robot1", "robot2")}
        # Peers do not route for each other, so a session's own subscriber hears only
        # what that very session published.
        own = {a: [] for a in buses}
        for agent, bus in buses.items():
            bus.subscribe(bus.keys.all_status(), own[agent].append)
        with PerAgentBus(CELL, buses) as team:
            for agent in buses:
                team.publish(team.keys.status(agent), Status(cell=CELL, agent=agent,
                                                             state="running"))
            wait_until(lambda: len(got) == 2 and all(own.values()), 10.0, "both statuses")
            assert {a: [m.agent for m in msgs] for a, msgs in own.items()} == {
                "robot1": ["robot1"], "robot2": ["robot2"]}
            with pytest.raises(ShopfloorError, match="not a key of one of the agents"):
                team.publish(team.keys.order(), Status(cell=CELL, agent="robot1", state="running"))
            with pytest.raises(ShopfloorError, match="state query"):
                team.declare_state_queryable(dict)
        assert all(bus.closed for bus in buses.values())


def test_a_client_checks_the_address_it_dialled_against_the_listeners_certificate(
        tmp_path: Path, free_port) -> None:
    pki = init_pki(CELL, ["robot1"], tmp_path / "p")
    pki.issue("router2", Role.ROUTER, ips=["127.0.0.2"])
    ep = f"tls/127.0.0.2:{free_port()}"
    client = BusConfig(mode="client", connect=[ep], connect_timeout=1.0).secured(pki, "robot1")
    for name, admitted in (("router", False), ("router2", True)):  # only router2 names .2
        listener = BusConfig(mode="router", listen=[ep]).secured(pki, name)
        with ZenohBus.open(listener, CELL):
            if admitted:
                ZenohBus.open(client, CELL).close()
            else:
                with pytest.raises(ShopfloorError, match="cannot open bus session"):
                    ZenohBus.open(client, CELL)
