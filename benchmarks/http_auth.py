"""What authentication costs a dashboard control: HTTP round trip, before and after.

    .venv/bin/python -m benchmarks.http_auth [--n 200] [--json]

One `shopfloor run` of the paper cell (simulated agents, plain loopback bus) listens for
controls; this process follows it with two dashboards on one bus session, side by side in
the same run, requests interleaved: `plain` is the dashboard as it was (plain HTTP, no
checks: --insecure-http), `secure` the one --secure DIR serves (HTTPS with the cell CA's
certificate, a signed session cookie, the CSRF token, Host and Origin checks). Each request
is a control the daemon refuses without changing anything (removing an order that does not
exist), carried end to end to the bus: POST until the 202. `secure, new connection` opens a
TLS connection per request (a page keeps one open); `login` is one argon2 check of a token.
"""

from __future__ import annotations

import argparse
import json
import socket
import ssl
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

from runtime.bus.config import BusConfig, free_port
from runtime.bus.pki import init_pki, issue_login
from runtime.bus.session import ZenohBus
from runtime.cell.loader import load_cell
from runtime.dashboard.auth import HttpGuard, http_security
from runtime.dashboard.server import DashboardServer

REPO = Path(__file__).resolve().parent.parent
PAPER = REPO / "domains" / "paper_cell"
CLI = [sys.executable, "-c", "import sys; from runtime.cli import main; sys.exit(main())"]
CONTROL = {"command": "order_remove", "target": "o-none"}
# As a browser does: without it, the client's request body waits for the ACK of its
# headers (Nagle against delayed ACK), 40 ms on either server, whichever it hits.
NODELAY = [(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)]


def _client(url: str, **options) -> httpx.Client:
    verify = options.pop("verify", True)
    return httpx.Client(base_url=url, timeout=10, transport=httpx.HTTPTransport(
        verify=verify, socket_options=NODELAY), **options)


def _ms(samples: list[float]) -> dict[str, float]:
    ordered = sorted(samples)
    return {"n": len(samples), "median_ms": round(statistics.median(samples), 2),
            "p95_ms": round(ordered[int(0.95 * (len(ordered) - 1))], 2)}


def _timed(send) -> float:
    start = time.perf_counter()
    reply = send()
    elapsed = (time.perf_counter() - start) * 1000
    if reply.status_code not in (200, 202):
        raise SystemExit(f"unexpected answer {reply.status_code}: {reply.text}")
    return elapsed


def measure(n: int) -> dict[str, dict[str, float]]:
    cell = load_cell(PAPER)
    with tempfile.TemporaryDirectory() as tmp:
        pki = init_pki(cell.name, list(cell.agents), Path(tmp) / "pki")
        token = issue_login(pki, "alice", "operator")
        port = free_port()
        daemon = subprocess.Popen(
            [*CLI, "run", str(PAPER), "--sim-agents", "--keep-running", "--time-scale", "1",
             "--listen", f"tcp/127.0.0.1:{port}", "--journal", str(Path(tmp) / "j"),
             "--quiet"], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            bus = ZenohBus.open(BusConfig(mode="peer", connect=[f"tcp/127.0.0.1:{port}"]),
                                cell.name)
            guard, tls = http_security("127.0.0.1", "--http", pki.directory, "daemon")
            plain = DashboardServer([(bus, cell)], "127.0.0.1", 0,
                                    guard=HttpGuard("insecure", ()))
            secure = DashboardServer([(bus, cell)], "127.0.0.1", 0, guard=guard, tls=tls)
            try:
                return _rounds(n, plain.url, secure.url, pki.ca_cert, token)
            finally:
                plain.close()
                secure.close()
                bus.close()
        finally:
            daemon.terminate()
            daemon.wait(20)


def _rounds(n: int, plain_url: str, secure_url: str, ca: Path, token: str) -> dict:
    path = "/api/cell/paper_cell/control"
    context = ssl.create_default_context(cafile=ca)
    times: dict[str, list[float]] = {"plain": [], "secure": [], "secure, new connection": [],
                                     "login": []}
    with _client(plain_url) as p, _client(secure_url, verify=context) as s, \
            _client(secure_url, verify=context) as logins:
        login = {"name": "alice", "token": token}
        s.post("/api/login", json=login).raise_for_status()
        headers = {"X-CSRF-Token": s.cookies["shopfloor_csrf"], "Origin": secure_url}
        deadline = time.monotonic() + 60  # the daemon subscribes once it has planned
        while p.post(path, json=CONTROL).status_code != 202:
            if time.monotonic() > deadline:
                raise SystemExit("the daemon never listened for controls")
            time.sleep(0.2)
        for _ in range(n):
            times["plain"].append(_timed(lambda: p.post(path, json=CONTROL)))
            times["secure"].append(_timed(lambda: s.post(path, json=CONTROL, headers=headers)))
        for _ in range(max(10, n // 10)):
            with _client(secure_url, verify=context, cookies=s.cookies) as fresh:
                times["secure, new connection"].append(
                    _timed(lambda: fresh.post(path, json=CONTROL, headers=headers)))
            times["login"].append(_timed(lambda: logins.post("/api/login", json=login)))
    return {name: _ms(samples) for name, samples in times.items()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=200, help="controls per dashboard")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    rows = measure(args.n)
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{'round trip':<24} {'n':>5} {'median ms':>10} {'p95 ms':>8}")
    for name, row in rows.items():
        print(f"{name:<24} {row['n']:>5} {row['median_ms']:>10.2f} {row['p95_ms']:>8.2f}")
    extra = rows["secure"]["median_ms"] - rows["plain"]["median_ms"]
    print(f"authentication adds {extra:+.2f} ms to a control's median round trip")
    return 0


if __name__ == "__main__":
    sys.exit(main())
