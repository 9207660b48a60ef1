"""The worker screen: orders on a web page, answered with its buttons.

In-process, the responder's HTTP answers are checked one by one; as a process
(`shopfloor screen`) on a real Zenoh bus, headless chromium shows the order and presses
the buttons, and the agent's statuses say what the worker answered."""

from __future__ import annotations

import json
import subprocess
import threading
import time

import httpx
import pytest
import yaml

from agents.human import PROBLEM_REASON
from agents.protocol import Outcome
from hmi.screen import ScreenResponder
from runtime.bus.config import BusConfig
from runtime.bus.messages import Command
from runtime.bus.session import ZenohBus
from tests.runtime.dashboard.browser import chromium_page
from tests.support.processes import (
    CELL,
    REPO,
    SHOPFLOOR,
    Monitor,
    endpoint,
    read_line,
    spawn,
    stop,
    wait_until,
)


def command(action_id: str, **details) -> Command:
    return Command(cell=CELL, action_id=action_id, plan_version=1, agent="human1",
                   action="move", args=["human1"], duration=1.0,
                   details=details or {"kind": "ring", "from": "storage_2", "to": "workspace"})


def give(screen: ScreenResponder, cmd: Command) -> tuple[threading.Thread, list[Outcome]]:
    """The proxy's side: `order()` on a thread, its outcome in the list."""
    outcome: list[Outcome] = []
    thread = threading.Thread(target=lambda: outcome.append(screen.order(cmd)), daemon=True)
    thread.start()
    wait_until(lambda: (screen.view()["order"] or {}).get("action_id") == cmd.action_id, 5,
               "the order on the screen")
    return thread, outcome


def test_answers_over_http_finish_repeat_problem_and_stale_presses():
    screen = ScreenResponder(agent="human1")
    try:
        with httpx.Client(base_url=screen.url, timeout=10) as http:
            assert http.get("/api/screen").json()["order"] is None
            thread, outcome = give(screen, command("a1"))
            shown = http.get("/api/screen").json()["order"]
            assert shown["text"] == "Worker, please carry the ring from storage two to the workspace."
            assert 55 < shown["left_s"] <= 60  # the command's timeout, counting down
            nonce = shown["nonce"]
            assert http.post("/api/answer", json={"answer": "finish", "order": "a1"}
                             ).status_code == 409  # the action id is not the order's nonce
            assert http.post("/api/answer", data={"answer": "finish"}).status_code == 415
            assert http.post("/api/answer", json={"answer": "dance", "order": nonce}
                             ).status_code == 409
            assert http.post("/api/answer", json={"answer": "repeat", "order": nonce}
                             ).status_code == 200
            assert http.get("/api/screen").json()["order"]["repeats"] == 1
            assert thread.is_alive()  # repeat is no answer
            assert http.post("/api/answer", json={"answer": "finish", "order": nonce}
                             ).status_code == 200
            thread.join(5)
            (done,) = outcome
            assert done.succeeded and done.evidence["nonce"] == nonce
            assert (done.evidence["channel"], done.evidence["identity"]) == ("screen", "human1")
            assert http.get("/api/screen").json() == {"agent": "human1", "order": None,
                                                      "said": "Got it, finished.",
                                                      "stopped": False}
            # the same press again, or one with the old order's nonce on the next: refused
            assert http.post("/api/answer", json={"answer": "finish", "order": nonce}
                             ).status_code == 409
            thread, outcome = give(screen, command("a2"))
            assert http.post("/api/answer", json={"answer": "finish", "order": nonce}
                             ).status_code == 409
            second = http.get("/api/screen").json()["order"]["nonce"]
            assert second != nonce
            http.post("/api/answer", json={"answer": "problem", "order": second,
                                           "reason": "the ring is bent"})
            thread.join(5)
            assert outcome == [Outcome(False, f"{PROBLEM_REASON}: the ring is bent")]

            thread, outcome = give(screen, command("a3"))
            screen.cancel()  # the proxy stops
            thread.join(5)
            assert outcome == [Outcome(False, "order cancelled")]
    finally:
        screen.close()


def test_an_order_times_out_on_the_screen_and_says_so():
    """The worker's time runs out: the order fails as timed out, the screen says what
    happens next, and a press on the gone order is refused."""
    screen = ScreenResponder(agent="human1")
    try:
        with httpx.Client(base_url=screen.url, timeout=10) as http:
            cmd = Command(cell=CELL, action_id="q1", plan_version=1, agent="human1",
                          action="move", args=["human1"], timeout=1.0,
                          details={"kind": "ring", "from": "storage_2", "to": "workspace"})
            thread, outcome = give(screen, cmd)
            nonce = http.get("/api/screen").json()["order"]["nonce"]
            thread.join(5)
            assert outcome == [Outcome(False, "the worker did not answer in time (1 s)")]
            said = http.get("/api/screen").json()["said"]
            assert "timed out" in said and "wait for the next order" in said
            assert http.post("/api/answer", json={"answer": "finish", "order": nonce}
                             ).status_code == 409
    finally:
        screen.close()


@pytest.mark.slow
def test_the_screen_process_in_a_real_browser(tmp_path, free_port):
    port = free_port()
    config = tmp_path / "human1.yaml"
    config.write_text(yaml.safe_dump({"cell": CELL, "agent": "human1", "heartbeat_period": 0.2,
                                      "journal": "human1.journal",  # beside the config
                                      "bus": {"mode": "peer", "listen": [endpoint(port)]}}))
    proc = spawn([*SHOPFLOOR, "screen", "--config", str(config), "--http", "127.0.0.1:0"])
    bus = None
    try:
        url = read_line(proc, 30).rpartition(" ")[2].strip()
        assert url.startswith("http://127.0.0.1:")
        assert "ready on cell" in read_line(proc, 30)
        bus = ZenohBus.open(BusConfig(mode="peer", connect=[endpoint(port)]), CELL)
        monitor = Monitor(bus, "human1")
        with chromium_page(1280, 800) as page:
            page.goto(url)
            page.wait_for_selector("#order.idle", timeout=10_000)
            monitor.send(command("t1", kind="nothing", **{"from": "storage_3", "to": "workspace"}))
            page.wait_for_selector("#order.current", timeout=10_000)
            # the empty hand is not spoken of as a part
            assert page.inner_text("#order") == "Worker, please go from storage three to the workspace."
            page.click("#repeat")
            page.wait_for_function("document.getElementById('said').textContent.includes('repeat')",
                                   timeout=10_000)
            assert monitor.states("t1")[-1] == "progress"  # still waiting for the worker
            page.screenshot(path=str(tmp_path / "worker-screen.png"))
            page.click("#finish")
            assert monitor.wait_final("t1", 10).state == "succeeded"
            page.wait_for_selector("#order.idle", timeout=10_000)
            assert page.inner_text("#said") == "Got it, finished."

            monitor.send(command("t2"))
            page.wait_for_selector("#order.current", timeout=10_000)
            page.fill("#reason", "no ring left")
            page.click("#problem")
            final = monitor.wait_final("t2", 10)
            assert (final.state, final.reason) == ("failed", f"{PROBLEM_REASON}: no ring left")
            # nothing but the order and the worker's answers is on the screen
            text = page.inner_text("body")
            assert "ready on cell" not in text and "[" not in text
    finally:
        if bus is not None:
            bus.close()
        stop(proc)


@pytest.mark.slow
def test_a_run_with_the_worker_on_the_screen(tmp_path, free_port):
    """`shopfloor run --human screen`: the in-process worker's orders go to the browser
    screen (its address logged at start) and its answers drive the run to the goal."""
    log = tmp_path / "run.log"
    proc = subprocess.Popen(
        [*SHOPFLOOR, "run", "domains/paper_cell", "--sim-agents", "--human", "screen",
         "--screen", "127.0.0.1:0", "--time-scale", "0.02", "--listen",
         endpoint(free_port()), "--journal", str(tmp_path / "run.journal"), "--json"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=log.open("w"), text=True)
    try:
        url, deadline = None, time.monotonic() + 60
        while url is None and time.monotonic() < deadline and proc.poll() is None:
            for line in log.read_text().splitlines():
                if "the worker screen: " in line:
                    url = line.split("the worker screen: ")[1].strip()
            time.sleep(0.05)
        assert url, "the screen's address is logged"
        answered = 0
        with httpx.Client(base_url=url, timeout=5) as http:
            while proc.poll() is None and time.monotonic() < deadline:
                try:
                    order = http.get("/api/screen").json()["order"]
                except httpx.TransportError:  # the run ended and the screen with it
                    break
                if order:
                    http.post("/api/answer", json={"answer": "finish",
                                                   "order": order["nonce"]})
                    answered += 1
                time.sleep(0.05)
        out, _ = proc.communicate(timeout=30)
        assert proc.returncode == 0 and json.loads(out)["goal_reached"]
        assert answered >= 1
    finally:
        stop(proc)
