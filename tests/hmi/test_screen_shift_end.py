"""The worker screen through a whole run, on a phone: `shopfloor run --sim-agents --human
screen`, every order answered with the page's Finish button in headless chromium at 390 px
(each button on screen, none over another), and at the end the screen says the shift's
work is done instead of a red "no connection"."""

from __future__ import annotations

import re
import subprocess
import time

import pytest

from tests.runtime.dashboard.browser import chromium_page
from tests.support.processes import REPO, SHOPFLOOR, endpoint, stop

pytestmark = pytest.mark.slow
PHONE = (390, 844)
CONTROLS = ["#finish", "#repeat", "#reason", "#problem"]
ON_SCREEN = """(ids) => {
    const width = document.documentElement.clientWidth, height = window.innerHeight;
    const boxes = ids.map((id) => [id, document.querySelector(id).getBoundingClientRect()]);
    const off = boxes.filter(([, r]) => r.left < 0 || r.right > width + 0.5 || r.top < 0
                                        || r.bottom > height + 0.5).map(([id]) => id);
    const over = [];
    boxes.forEach(([a, r], i) => boxes.slice(i + 1).forEach(([b, q]) => {
        if (Math.min(r.right, q.right) - Math.max(r.left, q.left) > 1
            && Math.min(r.bottom, q.bottom) - Math.max(r.top, q.top) > 1) over.push(`${a}/${b}`);
    }));
    return { off, over, page: document.documentElement.scrollWidth, width };
}"""


def test_a_whole_run_on_the_worker_screen_ends_saying_the_work_is_done(tmp_path, free_port):
    log = tmp_path / "daemon.log"
    with open(log, "w") as err:
        daemon = subprocess.Popen(
            [*SHOPFLOOR, "run", "domains/paper_cell", "--sim-agents", "--human", "screen",
             "--screen", "127.0.0.1:0", "--cycles", "1", "--time-scale", "0.05",
             "--journal", str(tmp_path / "run.journal"), "--listen", endpoint(free_port())],
            cwd=REPO, stdout=subprocess.DEVNULL, stderr=err)
    try:
        deadline = time.monotonic() + 30
        while not (found := re.search(r"the worker screen: (http://\S+)", log.read_text())):
            assert daemon.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.1)
        with chromium_page(*PHONE) as page:
            page.goto(found.group(1))
            answered, checked = 0, False
            while daemon.poll() is None and answered < 40:  # one cycle: a handful of orders
                try:
                    page.wait_for_selector("#finish:enabled", timeout=2_000)
                except Exception:  # no order now: the robots are working, or the run ended
                    continue
                if not checked:
                    layout = page.evaluate(ON_SCREEN, CONTROLS)
                    assert not layout["off"] and not layout["over"], layout
                    assert layout["page"] <= layout["width"], layout
                    page.screenshot(path=str(tmp_path / "worker-screen-390.png"))
                    checked = True
                page.click("#finish")
                answered += 1
                page.wait_for_timeout(150)
            assert daemon.wait(60) == 0, log.read_text()[-2000:]
            assert checked and answered >= 1
            page.wait_for_function("document.getElementById('order').textContent"
                                   ".includes(\"shift's work here is done\")", timeout=10_000)
            page.wait_for_timeout(1500)  # the server has gone: still calm, no red banner
            assert "No connection" not in page.inner_text("body")
            assert page.inner_text("#link") == ""
            page.screenshot(path=str(tmp_path / "worker-screen-done.png"))
            print(f"screenshots in {tmp_path}")
    finally:
        stop(daemon)
