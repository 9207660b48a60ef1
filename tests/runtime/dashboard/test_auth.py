"""Authenticated HTTP: a secure daemon's dashboard (HTTPS from the cell's CA, logins from
`shopfloor pki login`) and a worker screen, attacked over httpx without a credential, with
a viewer's, with a forged Origin or Host, without the CSRF token, with another worker's
login, and by guessing tokens; nothing they send is applied (the daemon's journal counts
its controls, the screen its answers). With --insecure-http on loopback the same attacks
work, so these tests can fail."""

from __future__ import annotations

import ssl
import statistics
import subprocess
import threading
import time
from pathlib import Path

import httpx
import pytest

from agents.human import FinishGate
from agents.protocol import Outcome
from hmi.screen import ScreenResponder
from runtime.bus.messages import Command
from runtime.bus.pki import CellPki, Role, init_pki, issue_login
from runtime.cell.loader import load_cell
from runtime.dashboard.auth import LOGIN_TRIES, HttpGuard, http_security
from runtime.errors import ShopfloorError
from runtime.exec import journal as J
from tests.support.processes import REPO, SHOPFLOOR, stop, wait_until

PAPER = REPO / "domains" / "paper_cell"


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> tuple[CellPki, dict[str, str]]:
    """The paper cell's certificates, a second worker, and a login per role."""
    cell = load_cell(PAPER)
    pki = init_pki(cell.name, list(cell.agents), tmp_path_factory.mktemp("pki") / "pki")
    pki.issue("worker2", Role.AGENT)
    tokens = {name: issue_login(pki, name, role) for name, role in (
        ("alice", "operator"), ("victor", "viewer"), ("worker", "worker"),
        ("worker2", "worker"))}
    return pki, tokens


def log_in(http: httpx.Client, name: str, token: str) -> dict[str, str]:
    """Log `http` in; the headers a page would send with a POST (its CSRF token)."""
    reply = http.post("/api/login", json={"name": name, "token": token})
    assert reply.status_code == 200, reply.text
    return {"X-CSRF-Token": http.cookies["shopfloor_csrf"]}


def start_daemon(tmp_path: Path, free_port, extra: list[str]) -> tuple[subprocess.Popen, str]:
    log = tmp_path / "run.log"
    proc = subprocess.Popen(
        [*SHOPFLOOR, "run", str(PAPER), "--sim-agents", "--keep-running", "--time-scale", "1",
         "--http", "127.0.0.1:0", "--journal", str(tmp_path / "run.journal"),
         "--log-file", str(log), *extra], cwd=REPO, stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL)
    url: list[str] = []

    def served() -> bool:
        for line in log.read_text().splitlines() if log.exists() else []:
            if "dashboard on " in line:
                url.append(line.split("dashboard on ")[1].split("/ ")[0])
        return bool(url) or proc.poll() is not None

    wait_until(served, 60, "the dashboard's address in the log")
    assert url, log.read_text()
    return proc, url[0]


def controls(journal: Path) -> list[dict]:
    return [r["data"] for r in J.replay(journal) if r["kind"] == J.CONTROL]


def pause(http: httpx.Client, headers: dict | None = None) -> httpx.Response:
    return http.post("/api/cell/paper_cell/control", json={"command": "pause"},
                     headers=headers or {})


def round_trip_ms(http: httpx.Client, headers: dict, n: int = 30) -> float:
    """Median ms of a control's HTTP round trip (an order of 0 units, refused by the
    daemon but carried end to end to the bus)."""
    times = []
    for _ in range(n):
        start = time.perf_counter()
        reply = http.post("/api/cell/paper_cell/control", headers=headers,
                          json={"command": "order_remove", "target": "o-none"})
        times.append((time.perf_counter() - start) * 1000)
        assert reply.status_code == 202
    return statistics.median(times)


@pytest.mark.slow
def test_the_secure_dashboard_refuses_every_control_without_the_operators_login(
        pki, tmp_path, free_port, capsys):
    pki_, tokens = pki
    proc, url = start_daemon(tmp_path, free_port, [
        "--secure", str(pki_.directory), "--listen", f"tls/127.0.0.1:{free_port()}"])
    journal = tmp_path / "run.journal"
    try:
        assert url.startswith("https://127.0.0.1:")
        ca = ssl.create_default_context(cafile=pki_.ca_cert)
        with httpx.Client(base_url=url, verify=ca, timeout=10) as anon:
            assert pause(anon).status_code == 401
            assert anon.get("/api/cell/paper_cell/state").status_code == 401
            page = anon.get("/cell/paper_cell", headers={"Accept": "text/html"})
            assert (page.status_code, page.headers["location"]) == (303, "/login?next=/cell/paper_cell")
            assert anon.post("/api/login", json={"name": "alice", "token": "guess"}
                             ).status_code == 401
        with httpx.Client(base_url=url, verify=ca, timeout=10) as viewer:
            csrf = log_in(viewer, "victor", tokens["victor"])
            assert viewer.get("/api/cell/paper_cell/state").status_code == 200
            assert pause(viewer, csrf).status_code == 403
        with httpx.Client(base_url=url, verify=ca, timeout=10) as worker:
            csrf = log_in(worker, "worker", tokens["worker"])
            assert pause(worker, csrf).status_code == 403
        with httpx.Client(base_url=url, verify=ca, timeout=10) as alice:
            csrf = log_in(alice, "alice", tokens["alice"])
            assert pause(alice).status_code == 403  # no CSRF token: a forged request
            assert pause(alice, {**csrf, "X-CSRF-Token": "x" + csrf["X-CSRF-Token"]}
                         ).status_code == 403
            assert pause(alice, {**csrf, "Origin": "https://evil.example"}).status_code == 403
            assert pause(alice, {**csrf, "Host": "evil.example"}).status_code == 421
            assert controls(journal) == []  # nothing of the above was applied
            own = {**csrf, "Origin": url}
            wait_until(lambda: pause(alice, own).status_code == 202, 30, "the daemon's answer")
            wait_until(lambda: controls(journal), 10, "the pause journaled")
            secure_ms = round_trip_ms(alice, own)
        (applied,) = controls(journal)
        assert (applied["command"], applied["by"]) == ("pause", "alice (operator)")
        with httpx.Client(base_url=url, verify=ca, timeout=10) as guesser:
            for _ in range(LOGIN_TRIES):
                guesser.post("/api/login", json={"name": "alice", "token": "guess"})
            right = guesser.post("/api/login", json={"name": "alice", "token": tokens["alice"]})
            assert right.status_code == 429  # rate-limited, even with the right token now
    finally:
        stop(proc)
    with capsys.disabled():
        print(f"\ncontrol round trip, TLS + login + CSRF: median {secure_ms:.1f} ms")


@pytest.mark.slow
def test_with_insecure_http_the_same_attacks_are_applied(tmp_path, free_port, capsys):
    """The control: on --insecure-http nothing is checked, so a request without any
    credential and with a forged Origin pauses the run."""
    proc, url = start_daemon(tmp_path, free_port, ["--insecure-http", "--listen",
                                                   f"tcp/127.0.0.1:{free_port()}"])
    journal = tmp_path / "run.journal"
    try:
        with httpx.Client(base_url=url, timeout=10) as anon:
            forged = {"Origin": "https://evil.example", "Host": "evil.example"}
            wait_until(lambda: pause(anon, forged).status_code == 202, 30, "the daemon's answer")
            wait_until(lambda: controls(journal), 10, "the pause journaled")
            plain_ms = round_trip_ms(anon, {})
        (applied,) = controls(journal)
        assert applied["command"] == "pause"
    finally:
        stop(proc)
    with capsys.disabled():
        print(f"\ncontrol round trip, plain HTTP, no checks: median {plain_ms:.1f} ms")


def test_off_loopback_http_is_refused_without_tls_and_logins(pki):
    with pytest.raises(ShopfloorError, match="off loopback needs --secure DIR"):
        http_security("0.0.0.0", "--http", None, "daemon")
    guard, tls = http_security("0.0.0.0", "--http", None, "daemon", insecure_http=True)
    assert guard.mode == "insecure" and tls is None
    guard, tls = http_security("0.0.0.0", "--http", pki[0].directory, "daemon")
    assert guard.mode == "login" and tls == (pki[0].directory / "daemon.pem",
                                              pki[0].directory / "daemon.key")
    for argv in (["run", str(PAPER), "--sim-agents", "--http", "0.0.0.0:0"],
                 ["dashboard", str(PAPER), "--http", "0.0.0.0:0"]):
        done = subprocess.run([*SHOPFLOOR, *argv], cwd=REPO, capture_output=True, text=True,
                              timeout=60)
        assert done.returncode == 1 and "off loopback needs --secure DIR" in done.stderr
        assert "Traceback" not in done.stderr


def order(action_id: str) -> Command:
    return Command(cell="paper_cell", action_id=action_id, plan_version=1, agent="worker",
                   action="move", args=["worker"],
                   details={"kind": "ring", "from": "storage_2", "to": "workspace"})


def test_the_worker_screen_answers_only_to_its_own_workers_login(pki):
    pki_, tokens = pki
    guard, tls = http_security("127.0.0.1", "--http", pki_.directory, "worker")
    screen = ScreenResponder(agent="worker", guard=guard, tls=tls)
    outcome: list[Outcome] = []
    shown = threading.Event()
    cmd = order("w1")
    thread = threading.Thread(target=lambda: outcome.append(
        screen.order(cmd, FinishGate(cmd, lambda _d: shown.set()))), daemon=True)
    thread.start()
    ca = ssl.create_default_context(cafile=pki_.ca_cert)
    try:
        assert shown.wait(10) and screen.url.startswith("https://")
        nonce = screen.view()["order"]["nonce"]
        press = {"answer": "finish", "order": nonce}
        with httpx.Client(base_url=screen.url, verify=ca, timeout=10) as anon:
            assert anon.get("/api/screen").status_code == 401
            assert anon.post("/api/answer", json=press).status_code == 401
        for name in ("worker2", "alice"):  # another worker's login (stolen), an operator's
            with httpx.Client(base_url=screen.url, verify=ca, timeout=10) as other:
                csrf = log_in(other, name, tokens[name])
                assert other.post("/api/answer", json=press, headers=csrf).status_code == 403
        with httpx.Client(base_url=screen.url, verify=ca, timeout=10) as own:
            csrf = log_in(own, "worker", tokens["worker"])
            assert own.post("/api/answer", json=press).status_code == 403  # no CSRF token
            assert own.post("/api/answer", json=press,
                            headers={**csrf, "Origin": "https://evil.example"}).status_code == 403
            time.sleep(0.3)
            assert thread.is_alive() and not outcome  # nothing answered the order
            assert own.post("/api/answer", json=press, headers=csrf).status_code == 200
        thread.join(5)
        (done,) = outcome
        assert done.succeeded and done.evidence["identity"] == "worker"
    finally:
        screen.close()


def test_on_insecure_http_anyone_answers_the_worker_screen():
    """The control for the test above: no guard, and a request from nowhere finishes."""
    screen = ScreenResponder(agent="worker", guard=HttpGuard("insecure", ()))
    outcome: list[Outcome] = []
    thread = threading.Thread(target=lambda: outcome.append(screen.order(order("w1"))),
                              daemon=True)
    thread.start()
    try:
        wait_until(lambda: screen.view()["order"], 10, "the order shown")
        nonce = screen.view()["order"]["nonce"]
        with httpx.Client(base_url=screen.url, timeout=10) as anon:
            assert anon.post("/api/answer", json={"answer": "finish", "order": nonce},
                             headers={"Origin": "https://evil.example"}).status_code == 200
        thread.join(5)
        assert outcome[0].succeeded
    finally:
        screen.close()


@pytest.mark.slow
def test_operator_and_viewer_log_in_in_a_real_browser(pki, tmp_path, free_port, capsys):
    """Chromium on the secure dashboard: the page sends it to the login; alice
    (operator) logs in and pauses the run (journaled as hers); victor (viewer) logs in by
    a pairing link and sees every control, the agents' Take out included, greyed out."""
    from tests.runtime.dashboard.browser import chromium_page

    pki_, tokens = pki
    proc, url = start_daemon(tmp_path, free_port, [
        "--secure", str(pki_.directory), "--listen", f"tls/127.0.0.1:{free_port()}"])
    journal = tmp_path / "run.journal"
    buttons = "#controls button, #agents button"
    try:
        with chromium_page(1400, 900, ignore_https_errors=True) as page:
            start = time.monotonic()
            page.goto(f"{url}/cell/paper_cell")
            page.wait_for_selector("#login", timeout=10_000)
            assert "/login?next=/cell/paper_cell" in page.url
            page.fill("#name", "alice")
            page.fill("#token", "wrong")
            page.click("button[type=submit]")
            page.wait_for_function("document.getElementById('error').textContent.length > 0",
                                   timeout=10_000)
            page.fill("#token", tokens["alice"])
            page.click("button[type=submit]")
            page.wait_for_url(f"{url}/cell/paper_cell", timeout=10_000)
            page.wait_for_selector("#pause:not([disabled])", timeout=30_000)
            operator_s = time.monotonic() - start
            page.click("#pause")
            wait_until(lambda: controls(journal), 15, "the pause journaled")
        with chromium_page(1400, 900, ignore_https_errors=True) as page:
            start = time.monotonic()
            page.goto(f"{url}/login?next=/cell/paper_cell#victor:{tokens['victor']}")
            page.wait_for_url(f"{url}/cell/paper_cell", timeout=10_000)
            assert tokens["victor"] not in page.url  # the pairing fragment is gone
            page.wait_for_selector("#agents tbody tr", timeout=30_000)
            viewer_s = time.monotonic() - start
            states = page.eval_on_selector_all(buttons, "bs => bs.map(b => b.disabled)")
            assert len(states) > 3 and all(states), states
            page.wait_for_timeout(1500)  # deltas re-render the agents: still greyed out
            assert all(page.eval_on_selector_all(buttons, "bs => bs.map(b => b.disabled)"))
    finally:
        stop(proc)
    (applied,) = controls(journal)
    assert (applied["command"], applied["by"]) == ("pause", "alice (operator)")
    with capsys.disabled():
        print(f"\nbrowser: operator logged in with controls live in {operator_s:.2f} s; "
              f"viewer paired and shown greyed controls in {viewer_s:.2f} s")


@pytest.mark.slow
def test_run_http_read_only_refuses_controls_and_greys_every_button(tmp_path, free_port):
    from tests.runtime.dashboard.browser import chromium_page

    proc, url = start_daemon(tmp_path, free_port, ["--read-only", "--listen",
                                                   f"tcp/127.0.0.1:{free_port()}"])
    try:
        with httpx.Client(base_url=url, timeout=10) as http:
            refused = pause(http)
            assert refused.status_code == 403 and "read-only" in refused.json()["error"]
        with chromium_page(1400, 900) as page:
            page.goto(f"{url}/cell/paper_cell")
            page.wait_for_selector("#agents tbody tr", timeout=30_000)
            page.wait_for_timeout(1500)
            states = page.eval_on_selector_all("#controls button, #agents button",
                                               "bs => bs.map(b => b.disabled)")
            assert len(states) > 3 and all(states), states
    finally:
        stop(proc)
    assert controls(tmp_path / "run.journal") == []


def test_a_login_issued_again_ends_the_old_tokens_sessions(tmp_path):
    """Taking a tablet's access away: a new token for the worker, the screen restarted;
    the old token no longer logs in and the session opened with it is refused."""
    cell = load_cell(PAPER)
    pki = init_pki(cell.name, list(cell.agents), tmp_path / "pki")
    old = issue_login(pki, "worker", "worker")
    ca = ssl.create_default_context(cafile=pki.ca_cert)
    guard, tls = http_security("127.0.0.1", "--http", pki.directory, "worker")
    screen = ScreenResponder(agent="worker", guard=guard, tls=tls)
    try:
        with httpx.Client(base_url=screen.url, verify=ca, timeout=10) as tablet:
            log_in(tablet, "worker", old)
            assert tablet.get("/api/screen").status_code == 200
            cookies = tablet.cookies
    finally:
        screen.close()
    new = issue_login(pki, "worker", "worker")
    guard, tls = http_security("127.0.0.1", "--http", pki.directory, "worker")
    screen = ScreenResponder(agent="worker", guard=guard, tls=tls)
    try:
        with httpx.Client(base_url=screen.url, verify=ca, timeout=10, cookies=cookies) as tablet:
            assert tablet.get("/api/screen").status_code == 401
            assert tablet.post("/api/login", json={"name": "worker", "token": old}
                               ).status_code == 401
            log_in(tablet, "worker", new)
            assert tablet.get("/api/screen").status_code == 200
    finally:
        screen.close()


@pytest.mark.slow
def test_a_workers_tablet_paired_by_link_answers_on_the_secure_screen(pki, tmp_path,
                                                                       free_port):
    """`shopfloor screen --secure DIR`: the tablet opens the pairing link once (the token
    in its fragment), sees the order and presses Finish; the agent's status is the
    worker's finish, with the screen's nonce and the worker's identity."""
    import yaml

    from runtime.bus.config import BusConfig
    from runtime.bus.session import ZenohBus
    from tests.runtime.dashboard.browser import chromium_page
    from tests.support.processes import Monitor, read_line, spawn

    pki_, tokens = pki
    token = tokens["worker"]
    port = free_port()
    config = tmp_path / "worker.yaml"
    config.write_text(yaml.safe_dump({
        "cell": "paper_cell", "agent": "worker", "heartbeat_period": 0.2,
        "journal": str(tmp_path / "worker.journal"),
        "bus": {"mode": "peer", "listen": [f"tls/127.0.0.1:{port}"]}}))
    proc = spawn([*SHOPFLOOR, "screen", "--config", str(config), "--http", "127.0.0.1:0",
                  "--secure", str(pki_.directory)])
    bus = None
    try:
        url = read_line(proc, 30).rpartition(" ")[2].strip()
        assert url.startswith("https://127.0.0.1:")
        assert "ready on cell" in read_line(proc, 30)
        bus = ZenohBus.open(BusConfig(mode="peer", connect=[f"tls/127.0.0.1:{port}"]).secured(
            pki_, "daemon"), "paper_cell")
        monitor = Monitor(bus, "worker")
        with chromium_page(1024, 768, ignore_https_errors=True) as page:
            page.goto(f"{url}/login#worker:{token}")
            page.wait_for_selector("#order.idle", timeout=15_000)
            monitor.bus.wait_for_subscriber(bus.keys.cmd("worker"), 10)
            monitor.send(order("p1"))
            page.wait_for_selector("#order.current", timeout=10_000)
            page.wait_for_function("document.getElementById('left').textContent"
                                   ".includes('s left')", timeout=10_000)
            page.click("#finish")
            final = monitor.wait_final("p1", 10)
        assert final.state == "succeeded"
        delivered = [s for s in monitor.statuses if s.evidence and
                     s.evidence["kind"] == "delivered"]
        assert final.evidence["nonce"] == delivered[-1].evidence["nonce"]
        assert (final.evidence["channel"], final.evidence["identity"]) == ("screen", "worker")
    finally:
        if bus is not None:
            bus.close()
        stop(proc)


def test_the_names_in_the_servers_certificate_are_its_hosts(tmp_path):
    """Served off loopback, a page is reached by the address its certificate names (pki
    init --ip): that Host and Origin are its own; any other name is refused."""
    cell = load_cell(PAPER)
    pki = init_pki(cell.name, list(cell.agents), tmp_path / "pki")
    pki.issue("worker", Role.AGENT, ips=["10.1.2.3"], dns=["station-4.floor"], renew=True)
    token = issue_login(pki, "worker", "worker")
    guard, tls = http_security("127.0.0.1", "--http", pki.directory, "worker")
    screen = ScreenResponder(agent="worker", guard=guard, tls=tls)
    ca = ssl.create_default_context(cafile=pki.ca_cert)
    try:
        port = screen.url.rpartition(":")[2]
        with httpx.Client(base_url=screen.url, verify=ca, timeout=10) as tablet:
            for name in ("10.1.2.3", "station-4.floor"):
                login = tablet.post("/api/login", json={"name": "worker", "token": token},
                                    headers={"Host": f"{name}:{port}",
                                             "Origin": f"https://{name}:{port}"})
                assert login.status_code == 200, login.text
            assert tablet.get("/api/screen", headers={"Host": f"10.9.9.9:{port}"}
                              ).status_code == 421
    finally:
        screen.close()
