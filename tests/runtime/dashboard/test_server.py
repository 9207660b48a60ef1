"""The dashboard server on a real Zenoh session on loopback: the stream carries bus events
to the page, controls reach the daemon's control key, /metrics answers, a vanished daemon
is said, and several cells make a factory view. The other end plays the daemon with the
bus messages the daemon sends."""

from __future__ import annotations

import json
import queue
import subprocess
import threading
import time

import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families

from runtime.bus.messages import Control, ControlCommand, Event, Heartbeat, PlanUpdate
from runtime.bus.session import ZenohBus
from runtime.cell.loader import load_cell
from runtime.dashboard import serve
from runtime.dashboard.server import DashboardServer
from tests.support.processes import REPO, SHOPFLOOR, wait_until

PAPER = load_cell("domains/paper_cell")


@pytest.fixture
def daemon_and_dashboard(peer_pair) -> tuple[ZenohBus, ZenohBus]:
    """A bus for the daemon's side (listening) and one for the dashboard (connected)."""
    return peer_pair(PAPER.name)


class Stream:
    """A page's server-sent event stream, read on a thread: (event, data) in a queue."""

    def __init__(self, url: str) -> None:
        self.events: queue.Queue[tuple[str, dict]] = queue.Queue()
        self._client = httpx.Client(timeout=httpx.Timeout(10.0, read=30.0))
        self._response = self._client.send(self._client.build_request("GET", url), stream=True)
        assert self._response.headers["content-type"].startswith("text/event-stream")
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        kind = None
        try:
            for line in self._response.iter_lines():
                if line.startswith("event:"):
                    kind = line.partition(":")[2].strip()
                elif line.startswith("data:") and kind:
                    self.events.put((kind, json.loads(line.partition(":")[2])))
        except httpx.HTTPError:
            pass  # closed by the test

    def next(self, kind: str, until=lambda data: True, timeout: float = 10.0) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                pytest.fail(f"no {kind} event within {timeout} s")
            try:
                got, data = self.events.get(timeout=left)
            except queue.Empty:
                continue
            if got == kind and until(data):
                return data

    def close(self) -> None:
        self._response.close()
        self._client.close()


def test_bus_events_reach_the_page_stream_and_controls_reach_the_daemon(daemon_and_dashboard):
    daemon, bus = daemon_and_dashboard
    server = serve(bus, PAPER, "127.0.0.1", 0)
    stream = Stream(f"{server.url}/api/cell/{PAPER.name}/stream")
    try:
        snapshot = stream.next("snapshot")
        assert snapshot["cell"] == PAPER.name and set(snapshot["agents"]) == set(PAPER.agents)
        assert snapshot["layout"]["robots"]["robot1"]["reach"] == PAPER.agents["robot1"].reach

        # the daemon appears: its token, its state answers, its plan, an event
        daemon.declare_state_queryable(lambda: {"cell": PAPER.name, "run_id": "r1", "done": 0,
                                                "total": 1, "plan_version": 1})
        token = daemon.declare_token(daemon.keys.daemon("host-1"))
        wait_until(lambda: server.view(PAPER.name).snapshot()["daemon"]["status"] == "running",
                   10, "the daemon seen")
        daemon.publish(daemon.keys.plan(), PlanUpdate(cell=PAPER.name, plan_version=1, cost=2.0,
                                                      steps=[{"index": 0, "action": "pick",
                                                              "agents": ["robot1"], "after": [],
                                                              "args": [], "cost": 2.0}]))
        assert stream.next("delta", lambda d: "plans" in d)["plans"]["1"]["cost"] == 2.0
        sent = time.time()
        daemon.publish(daemon.keys.events(), Event(cell=PAPER.name, kind="replan", plan_version=1,
                                                   data={"trigger": "failure", "detail": "x",
                                                         "outcome": "adopted", "seconds": 0.1}))
        delta = stream.next("delta", lambda d: "replans" in d)
        print(f"bus event to page stream: {(time.time() - sent) * 1000:.1f} ms")
        assert delta["replans"]["0"]["trigger"] == "failure"
        daemon.publish(daemon.keys.heartbeat("robot1"), Heartbeat(cell=PAPER.name, agent="robot1",
                                                                 seq=1))
        assert stream.next("delta", lambda d: "robot1" in d.get("agents", {}))

        control_url = f"{server.url}/api/cell/{PAPER.name}/control"
        with httpx.Client(timeout=10.0) as http:
            # nobody listens for controls yet: said, not swallowed
            refused = http.post(control_url, json={"command": "pause"})
            assert refused.status_code == 409 and "listening" in refused.json()["error"]
            received: queue.Queue[Control] = queue.Queue()
            daemon.subscribe(daemon.keys.control(), received.put)
            assert http.post(control_url, json={"command": "pause"}).status_code == 202
            assert received.get(timeout=10).command == ControlCommand.PAUSE
            out = http.post(control_url, json={"command": "agent_out", "target": "robot2",
                                               "reason": "maintenance"})
            assert out.status_code == 202
            msg = received.get(timeout=10)
            assert (msg.command, msg.target, msg.reason) == ("agent_out", "robot2", "maintenance")
            # what a message would refuse is refused here, and a form post is not taken
            assert http.post(control_url, json={"command": "agent_out"}).status_code == 400
            assert http.post(control_url, json={"command": "explode"}).status_code == 400
            assert http.post(control_url, data={"command": "pause"}).status_code == 415
            assert received.empty()

            metrics = http.get(f"{server.url}/metrics")
            assert metrics.status_code == 200
            names = {f.name for f in text_string_to_metric_families(metrics.text)}
            assert {"shopfloor_parts_done", "shopfloor_replans", "shopfloor_agents_up",
                    "shopfloor_heartbeat_age_seconds", "shopfloor_daemon_up"} <= names

        # the daemon's session ends (as with kill -9): the page is told
        daemon.undeclare(token)
        gone = stream.next("delta", lambda d: d.get("daemon", {}).get("status") == "gone")
        assert "nothing is being dispatched" in gone["daemon"]["detail"]
    finally:
        stream.close()
        server.close()


def test_several_cells_make_a_factory_view_and_a_wall_screen_is_read_only(free_port,
                                                                           loopback_config):
    three = load_cell("domains/three_stage")
    port = free_port()
    buses = [ZenohBus.open(loopback_config("peer", listen=[port]), PAPER.name),
             ZenohBus.open(loopback_config("peer", connect=[port]), three.name)]
    server = DashboardServer(list(zip(buses, [PAPER, three])), "127.0.0.1", 0, controls=False)
    try:
        with httpx.Client(timeout=10.0) as http:
            index = http.get(f"{server.url}/")
            assert index.status_code == 200 and "shopfloor factory" in index.text
            cells = http.get(f"{server.url}/api/cells").json()["cells"]
            assert [c["name"] for c in cells] == [PAPER.name, three.name]
            page = http.get(f"{server.url}/cell/{three.name}")
            assert page.status_code == 200 and "/static/cell.js" in page.text
            assert http.get(f"{server.url}/cell/nowhere").status_code == 404
            state = http.get(f"{server.url}/api/cell/{three.name}/state").json()
            assert state["cell"] == three.name
            # a read-only dashboard (a wall screen) refuses controls
            refused = http.post(f"{server.url}/api/cell/{PAPER.name}/control",
                                json={"command": "pause"})
            assert refused.status_code == 403 and "read-only" in refused.json()["error"]
            for lib in ("vis-timeline/vis-timeline-graph2d.min.js", "vis-network/vis-network.min.js"):
                assert http.get(f"{server.url}/static/vendor/{lib}").status_code == 200
    finally:
        server.close()
        for bus in buses:
            bus.close()


@pytest.mark.parametrize("argv", [["dashboard", "domains/paper_cell", "--http", "nonsense"],
                                  ["screen", "--config", "x.yaml", "--http", "host:port"],
                                  ["run", "domains/paper_cell", "--http", "127.0.0.1:99999"]])
def test_a_bad_http_address_is_one_clear_line(argv):
    done = subprocess.run([*SHOPFLOOR, *argv], cwd=REPO, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 2  # a usage error, as argparse gives it
    assert "argument --http:" in done.stderr
    assert "Traceback" not in done.stderr
