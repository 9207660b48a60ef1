"""The dashboard in a real browser (Debian's chromium, headless, via playwright) on a real
run: `shopfloor run --sim-agents` with an injected failure, through a router, followed by
a `shopfloor dashboard` process, and serving its own page with `--http`. Everything is
read from the page: progress, the replan, a pause and a resume that hold and release the
run, the end of the run, and the daemon's own page."""

from __future__ import annotations

import contextlib
import json
import re
import statistics
import subprocess
import time
from pathlib import Path

import pytest
from playwright.sync_api import TimeoutError as PlaywrightTimeout

from runtime.exec.journal import REPLAN, replay
from tests.runtime.dashboard.browser import chromium_page
from tests.support.processes import REPO, SHOPFLOOR, read_line, spawn, stop, wait_until

pytestmark = pytest.mark.slow
CELL = "domains/paper_cell"
WAIT_MS = 30_000  # the longest any page wait may take


def client_config(tmp_path: Path, router: str) -> str:
    conf = tmp_path / "client.json"
    conf.write_text(json.dumps({"mode": "client", "connect": [router],
                                "scouting": {"multicast": {"enabled": False}}}))
    return str(conf)


def shown(page, selector: str) -> None:
    """Wait until the Gantt has drawn an item matching `selector` (the timeline keeps items
    that scrolled out of its window in the page, so "the first match visible" would not do)."""
    page.wait_for_function(f"document.querySelectorAll({json.dumps(selector)}).length > 0",
                           timeout=WAIT_MS)


def card(page, name: str) -> str:
    return page.inner_text(f"#{name} .value")


def test_a_run_live_in_the_browser_with_replan_pause_and_resume(tmp_path, router):
    bus = ["--bus", client_config(tmp_path, router)]
    dashboard = spawn([*SHOPFLOOR, "dashboard", CELL, "--http", "127.0.0.1:0", "--json", *bus])
    daemon_log = tmp_path / "daemon.log"
    daemon = None
    try:
        url = json.loads(read_line(dashboard, 30))["url"]
        with chromium_page() as page:
            page.goto(f"{url}/")  # one cell: the index opens its page
            assert page.url == f"{url}/cell/paper_cell"
            page.wait_for_selector("#daemon.waiting", timeout=WAIT_MS)
            # Latency: what the page receives, against the daemon's own stamp of the event.
            page.evaluate("""() => { window.lags = [];
                const s = new EventSource('/api/cell/paper_cell/stream');
                s.addEventListener('delta', (e) => { const d = JSON.parse(e.data);
                    for (const ev of d.events || []) window.lags.push(Date.now() / 1000 - ev.stamp); });
            }""")
            with open(daemon_log, "w") as log:
                daemon = subprocess.Popen(
                    [*SHOPFLOOR, "run", CELL, "--sim-agents", "--cycles", "3", "--time-scale",
                     "0.1", "--inject", "robot1:fail:2", "--keep-running", "--json",
                     "--journal", str(tmp_path / "run.journal"), "--http", "127.0.0.1:0", *bus],
                    cwd=REPO, stdout=subprocess.PIPE, stderr=log, text=True)
            page.wait_for_selector("#daemon.running", timeout=WAIT_MS)

            # progress, live: actions done counts up, bars appear in the Gantt
            page.wait_for_function("parseInt(document.querySelector('#actions-done .value')"
                                   ".textContent) >= 2", timeout=WAIT_MS)
            shown(page, ".vis-item.exec.ok")
            # the injected failure, and the replan it caused, with its trigger
            page.wait_for_selector("#replans tbody tr", timeout=WAIT_MS)
            assert "failure" in page.inner_text("#replans tbody tr")
            assert "injected failure" in page.inner_text("#replans tbody tr")
            shown(page, ".vis-item.replan")
            shown(page, ".vis-item.exec.failed")
            assert card(page, "plan-version") == "v2"

            # pause: the daemon says so, and nothing new is dispatched while paused
            page.click("#pause")
            page.wait_for_function("document.querySelector('#run-state .value').textContent"
                                   " === 'PAUSED'", timeout=WAIT_MS)
            assert "control pause" in page.inner_text("#events")
            # the actions in flight finish; then none starts (the page's own view of them)
            running = "Object.values(view.actions).filter((a) => a.result === 'running').length"
            page.wait_for_function(f"{running} === 0", timeout=WAIT_MS)
            dispatched = page.evaluate("Object.keys(view.actions).length")
            time.sleep(1.0)  # ten nominal seconds at this time scale: long enough to dispatch
            assert page.evaluate("Object.keys(view.actions).length") == dispatched
            assert page.evaluate(running) == 0
            held = card(page, "actions-done")
            page.screenshot(path=str(tmp_path / "dashboard-paused.png"), full_page=True)

            page.click("#resume")
            page.wait_for_function("document.querySelector('#run-state .value').textContent"
                                   " !== 'PAUSED'", timeout=WAIT_MS)
            page.wait_for_function(f"document.querySelector('#actions-done .value').textContent"
                                   f" !== {json.dumps(held)}", timeout=WAIT_MS)
            page.wait_for_function("document.querySelector('#parts-done .value').textContent"
                                   " === '3/3'", timeout=60_000)
            page.click("#view-fit")
            page.screenshot(path=str(tmp_path / "dashboard.png"), full_page=True)
            lags = page.evaluate("window.lags")
            print(f"bus event -> page: {len(lags)} events, median "
                  f"{statistics.median(lags) * 1000:.0f} ms, max {max(lags) * 1000:.0f} ms")

            # the daemon's own page (run --http) shows the same run
            served = re.search(r"dashboard on (http://127\.0\.0\.1:\d+)", daemon_log.read_text())
            assert served, daemon_log.read_text()
            own = page.context.new_page()
            own.goto(f"{served.group(1)}/cell/paper_cell")
            own.wait_for_function("document.querySelector('#parts-done .value').textContent"
                                  " === '3/3'", timeout=WAIT_MS)
            assert own.inner_text("#run-id .value") == page.inner_text("#run-id .value")
            own.close()

            # an order from the page: the daemon plans for it and the cell makes one more part
            page.fill("#order-count", "1")
            page.select_option("#order-kind", "finished_part")
            page.select_option("#order-at", "storage_3")
            page.click("#order-add")
            page.wait_for_function("document.querySelector('#parts-done .value').textContent"
                                   " === '4/4'", timeout=60_000)
            page.wait_for_function("document.querySelector('#orders td.order-state')?.textContent"
                                   " === 'done 1/1'", timeout=WAIT_MS)
            # another, removed before anything is done for it (paused meanwhile: an order
            # already begun cannot be removed, and the daemon would say so)
            page.click("#pause")
            page.wait_for_function("document.querySelector('#run-state .value').textContent"
                                   " === 'PAUSED'", timeout=WAIT_MS)
            page.click("#order-add")
            page.wait_for_selector("#orders tr[data-order='o2'] button", timeout=WAIT_MS)
            page.click("#orders tr[data-order='o2'] button")
            page.wait_for_function("document.getElementById('events').textContent"
                                   ".includes('control order_remove o2: applied')",
                                   timeout=WAIT_MS)
            page.click("#resume")
            page.wait_for_function("document.querySelector('#run-state .value').textContent"
                                   " !== 'PAUSED'", timeout=WAIT_MS)
            # robot2 out of service and back, from its row
            robot2 = "#agents tr[data-agent='robot2']"
            page.click(f"{robot2} button")
            page.wait_for_function(f"document.querySelector(\"{robot2} .pill\").textContent"
                                   " === 'out of service'", timeout=WAIT_MS)
            page.click(f"{robot2} button")
            page.wait_for_function(f"document.querySelector(\"{robot2} .pill\").textContent"
                                   " !== 'out of service'", timeout=WAIT_MS)
            assert "control agent_in robot2: applied" in page.inner_text("#events")

            # cancel ends the run; the page says the run finished, then that the daemon left
            page.once("dialog", lambda dialog: dialog.accept())
            page.click("#cancel")
            report = json.loads(daemon.communicate(timeout=60)[0])
            assert report["goal_reached"]
            # calmly: the run ended with its goal reached, then its daemon exited
            page.wait_for_selector("#daemon.finished[data-status='exited']", timeout=WAIT_MS)
            assert page.inner_text("#daemon").startswith("finished: cancelled; goal reached")
    finally:
        if daemon is not None:
            stop(daemon)
        stop(dashboard)


def test_a_killed_daemon_is_said_plainly(tmp_path, router):
    bus = ["--bus", client_config(tmp_path, router)]
    # 20 cycles at a fifth of real time: about a minute, killed long before its end
    daemon = spawn([*SHOPFLOOR, "run", CELL, "--sim-agents", "--cycles", "20", "--time-scale",
                    "0.2", "--keep-running", "--journal", str(tmp_path / "run.journal"), *bus])
    dashboard = spawn([*SHOPFLOOR, "dashboard", CELL, "--http", "127.0.0.1:0", "--json", *bus])
    try:
        url = json.loads(read_line(dashboard, 30))["url"]
        with chromium_page() as page:
            page.goto(f"{url}/cell/paper_cell")
            shown(page, ".vis-item.exec.ok")
            daemon.kill()  # kill -9: no goodbye on the bus
            killed = time.monotonic()
            page.wait_for_selector("#daemon.gone", timeout=WAIT_MS)
            print(f"kill -9 -> 'DAEMON GONE' on the page: {time.monotonic() - killed:.2f} s")
            assert "DAEMON GONE" in page.inner_text("#daemon")
            # the controls are off: nothing would answer them
            assert page.is_disabled("#pause")
            # 20 cycles stay readable: the window follows now, and "Whole run" shows it all
            page.click("#view-fit")
            page.screenshot(path=str(tmp_path / "dashboard-gone.png"), full_page=True)
    finally:
        daemon.wait(10) if daemon.poll() is not None else stop(daemon)
        stop(dashboard)
    wait_until(lambda: daemon.poll() is not None, 10, "the killed daemon reaped")


WIDTHS = (1400, 768, 390)  # a desk, a tablet, a phone
SECTIONS = ("#summary", "#controls", "#map", "#agents", "#gantt", "#orders", "#replans",
            "#events")
LAYOUT = """(sections) => {
    const width = document.documentElement.clientWidth;
    const box = (node) => node.getBoundingClientRect();
    const seen = (r) => r.width > 0 && r.height > 0;
    const rects = sections.map((s) => [s, box(document.querySelector(s))]);
    const overlaps = [];
    rects.forEach(([a, r], i) => rects.slice(i + 1).forEach(([b, q]) => {
        const w = Math.min(r.right, q.right) - Math.max(r.left, q.left);
        const h = Math.min(r.bottom, q.bottom) - Math.max(r.top, q.top);
        if (w > 1 && h > 1) overlaps.push(`${a} and ${b}`);
    }));
    const off = [...document.querySelectorAll("button, select, input")].filter((n) => seen(box(n)))
        .filter((n) => box(n).left < 0 || box(n).right > width + 0.5)
        .map((n) => n.id || n.textContent);
    const cut = [...document.querySelectorAll("th")].filter((n) => n.scrollWidth > n.clientWidth + 1)
        .map((n) => n.textContent);
    return { width, page: document.documentElement.scrollWidth, overlaps, off, cut,
             gantt: box(document.querySelector("#gantt")).height };
}"""
# Gantt bars inside the window now shown whose label does not fit in the bar
CUT_LABELS = """() => {
    const panel = document.querySelector("#gantt .vis-panel.vis-center").getBoundingClientRect();
    const inside = [...document.querySelectorAll("#gantt .vis-item.vis-range")].filter((n) => {
        const r = n.getBoundingClientRect();
        return r.left >= panel.left && r.right <= panel.right && r.width > 0; });
    return { shown: inside.length, cut: inside.filter((n) => {
        const c = n.querySelector(".vis-item-content");
        return c && c.scrollWidth > n.clientWidth + 1; }).map((n) => n.textContent) };
}"""
# replan markers drawn on top of each other
MARKERS_OVERLAP = """() => {
    const r = [...document.querySelectorAll("#gantt .vis-item.replan, #gantt .vis-item.start")]
        .map((n) => n.getBoundingClientRect());
    return r.some((a, i) => r.slice(i + 1).some((b) =>
        Math.min(a.right, b.right) - Math.max(a.left, b.left) > 1
        && Math.min(a.bottom, b.bottom) - Math.max(a.top, b.top) > 1));
}"""
AGES = "[...document.querySelectorAll('#agents td.age')].map((n) => n.textContent)"


def test_runs_one_after_another_kept_apart_on_a_desk_a_tablet_and_a_phone(tmp_path, router):
    """Item by item what a supervisor saw go wrong: a standalone dashboard follows one run
    at a time and keeps the earlier ones as read-only history; a run that ended well says
    so calmly and its heartbeat ages stop; the Gantt's "Follow now" is not empty after a
    short run, its labels are whole and its markers apart; at 1400, 768 and 390 px nothing
    overlaps and every control is on screen."""
    bus = ["--bus", client_config(tmp_path, router)]
    dashboard = spawn([*SHOPFLOOR, "dashboard", CELL, "--http", "127.0.0.1:0", "--json", *bus])

    def run(name: str, *extra: str) -> dict:
        done = subprocess.run(
            [*SHOPFLOOR, "run", CELL, "--sim-agents", "--cycles", "2", "--time-scale", "0.05",
             "--json", "--journal", str(tmp_path / f"{name}.journal"), *extra, *bus],
            cwd=REPO, capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr[-2000:]
        return json.loads(done.stdout)

    def replans(name: str) -> int:
        return sum(r["kind"] == REPLAN for r in replay(tmp_path / f"{name}.journal"))

    def ended(page, report: dict) -> None:
        page.wait_for_function(f"document.querySelector('#run-id .value').textContent === "
                               f"{json.dumps(report['run_id'])} && document.querySelector("
                               "'#daemon').dataset.status === 'exited'", timeout=WAIT_MS)

    try:
        url = json.loads(read_line(dashboard, 30))["url"]
        with chromium_page(WIDTHS[0], 1000) as page:
            page.goto(f"{url}/cell/paper_cell")
            page.wait_for_selector("#daemon.waiting", timeout=WAIT_MS)
            first = run("first", "--inject", "robot1:fail:2")
            ended(page, first)
            second = run("second", "--inject", "robot1:fail:2", "--inject", "robot2:fail:3")
            assert len(second["replans"]) >= 2
            ended(page, second)

            # the second run alone: its plan version, its replans, its planned bars
            assert card(page, "plan-version") == f"v{second['plan_versions']}"
            # one row per replan, adopted or kept (an expired ban's replan may keep the plan)
            assert page.locator("#replans tbody tr").count() == replans("second")
            shown(page, ".vis-item.planned")
            cycle = float(card(page, "cycle-time").split()[0])
            assert cycle <= second["timing"]["execution_s"] + 1.0  # one run's parts, one run's time
            banner = page.locator("#daemon")
            assert banner.inner_text().startswith("finished: goal reached")
            assert "goal reached; goal reached" not in banner.inner_text()
            assert "finished" in banner.get_attribute("class")  # calm, not the red "gone"
            assert "gone" not in banner.get_attribute("class")
            ages = page.evaluate(AGES)
            time.sleep(1.5)
            assert page.evaluate(AGES) == ages  # the run is over: its beats do not go stale
            assert page.locator("#agents td.stale").count() == 0
            assert page.is_disabled("#pause")

            for width in WIDTHS:
                page.set_viewport_size({"width": width, "height": 1000})
                page.click("#view-follow")
                page.wait_for_timeout(300)
                layout = page.evaluate(LAYOUT, list(SECTIONS))
                assert layout["page"] <= width, layout  # no sideways scrolling
                assert not layout["overlaps"], layout
                assert not layout["off"], layout
                assert not layout["cut"], layout
                assert layout["gantt"] > 100, layout  # the Gantt is a chart, not a line
                # the timeline redraws after its window moves: on a loaded machine that takes
                # longer than the 300 ms above, so wait for bars (bounded), then judge them
                with contextlib.suppress(PlaywrightTimeout):
                    page.wait_for_function(f"() => ({CUT_LABELS})().shown > 0", timeout=WAIT_MS)
                labels = page.evaluate(CUT_LABELS)
                assert labels["shown"] > 0, f"{width} px: Follow now shows an empty Gantt"
                assert not labels["cut"], f"{width} px: labels cut: {labels['cut']}"
                page.click("#view-fit")
                # the markers are stacked anew once the timeline has redrawn: wait for it
                # (bounded), as for the bars above; markers that stay on top of each other fail
                with contextlib.suppress(PlaywrightTimeout):
                    page.wait_for_function(f"() => !({MARKERS_OVERLAP})()", timeout=WAIT_MS)
                assert not page.evaluate(MARKERS_OVERLAP), f"{width} px: replan markers overlap"
                page.screenshot(path=str(tmp_path / f"dashboard-{width}.png"), full_page=True)

            # the first run is history: chosen, it shows read-only with its own replan
            page.set_viewport_size({"width": WIDTHS[0], "height": 1000})
            page.select_option("#run-choice", first["run_id"])
            page.wait_for_function("document.querySelector('#daemon').dataset.status === 'past'",
                                   timeout=WAIT_MS)
            assert card(page, "run-id") == first["run_id"]
            assert card(page, "plan-version") == f"v{first['plan_versions']}"
            assert page.locator("#replans tbody tr").count() == replans("first")
            assert "read-only" in page.inner_text("#daemon")
            assert page.is_disabled("#pause") and page.is_disabled("#order-add")
            page.select_option("#run-choice", "")
            page.wait_for_function(f"document.querySelector('#run-id .value').textContent === "
                                   f"{json.dumps(second['run_id'])}", timeout=WAIT_MS)
    finally:
        stop(dashboard)


def test_a_ban_shows_on_its_agent_until_an_operator_lifts_it_from_the_page(tmp_path, router):
    """robot1's rule keeps a failed place banned until an operator lifts it: its row says
    what is banned, why and until when, and its Unban button lifts it, journaled as the
    operator's. Then the run is cancelled well after its last action, as a loaded machine
    ends a run late: "Follow now" still shows that action."""
    cell = tmp_path / "paper_cell"
    cell.mkdir()
    text = (REPO / CELL / "cell.yaml").read_text()
    rule = "  # agents: {robot1: {attempts: 1, ban: never}}   # an agent's own rule\n"
    assert rule in text
    (cell / "cell.yaml").write_text(text.replace(rule, "  agents: {robot1: {ban: never}}\n"))
    bus = ["--bus", client_config(tmp_path, router)]
    journal = tmp_path / "run.journal"
    dashboard = spawn([*SHOPFLOOR, "dashboard", str(cell), "--http", "127.0.0.1:0", "--json",
                       *bus])
    daemon = None
    try:
        url = json.loads(read_line(dashboard, 30))["url"]
        with chromium_page() as page:
            page.goto(f"{url}/cell/paper_cell")
            page.wait_for_selector("#daemon.waiting", timeout=WAIT_MS)
            daemon = spawn([*SHOPFLOOR, "run", str(cell), "--sim-agents", "--cycles", "2",
                            "--time-scale", "0.05", "--inject", "robot1:fail:2",
                            "--keep-running", "--json", "--journal", str(journal), *bus])
            ban = "#agents tr[data-agent='robot1'] .note.ban"
            page.wait_for_selector(ban, timeout=WAIT_MS)
            said = page.inner_text(ban)
            assert said.startswith("banned: ") and "(injected failure)" in said, said
            assert "until an operator lifts it" in said, said
            page.click(f"{ban} button")
            page.wait_for_function(f"document.querySelectorAll({json.dumps(ban)}).length === 0",
                                   timeout=WAIT_MS)
            page.wait_for_function("document.querySelector('#parts-done .value').textContent"
                                   " === '2/2'", timeout=60_000)
            # cancelled a while after its last action: "Follow now" on a phone still shows
            # that action whole, not the empty moment the run was said to end
            time.sleep(1.0)
            page.once("dialog", lambda dialog: dialog.accept())
            page.click("#cancel")
            page.wait_for_selector("#daemon.finished", timeout=WAIT_MS)
            page.set_viewport_size({"width": WIDTHS[-1], "height": 1000})
            page.click("#view-follow")
            with contextlib.suppress(PlaywrightTimeout):
                page.wait_for_function(f"() => ({CUT_LABELS})().shown > 0", timeout=5_000)
            labels = page.evaluate(CUT_LABELS)
            assert labels["shown"] > 0 and not labels["cut"], labels
    finally:
        if daemon is not None:
            stop(daemon)
        stop(dashboard)
    lifted = [r["data"] for r in replay(journal) if r["kind"] == "unban"]
    assert len(lifted) == 1 and lifted[0]["by"], lifted
    assert [p[0] for p in lifted[0]["places"]] == ["robot1"]
