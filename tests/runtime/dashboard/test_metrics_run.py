"""Every /metrics series read back after a real run that must move it: `shopfloor run
--sim-agents` with an injected failure, through a router, followed by a `shopfloor
dashboard` process; the figures are checked against the run's own JSON report."""

from __future__ import annotations

import json
import subprocess
import time
from collections import Counter

import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families

from tests.runtime.dashboard.test_browser import CELL, client_config
from tests.support.processes import REPO, SHOPFLOOR, read_line, spawn, stop, wait_until

pytestmark = pytest.mark.slow


def scrape(url: str) -> dict[tuple[str, tuple], float]:
    text = httpx.get(f"{url}/metrics", timeout=10).text
    return {(s.name, tuple(sorted((k, v) for k, v in s.labels.items() if k != "cell"))): s.value
            for family in text_string_to_metric_families(text) for s in family.samples}


def series(metrics: dict, name: str) -> dict[tuple, float]:
    return {labels: v for (n, labels), v in metrics.items() if n == name}


def test_every_metric_read_back_after_a_run_that_moves_it(tmp_path, router):
    bus = ["--bus", client_config(tmp_path, router)]
    dashboard = spawn([*SHOPFLOOR, "dashboard", CELL, "--http", "127.0.0.1:0", "--json", *bus])
    daemon = None
    try:
        url = json.loads(read_line(dashboard, 30))["url"]
        daemon = subprocess.Popen(
            [*SHOPFLOOR, "run", CELL, "--sim-agents", "--cycles", "3", "--time-scale", "0.05",
             "--inject", "robot1:fail:2", "--json", "--journal", str(tmp_path / "run.journal"),
             *bus], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        # while it runs: the daemon and its three agents are up, beating
        wait_until(lambda: series(scrape(url), "shopfloor_parts_done_total").get((), 0) >= 1,
                   60, "a part done")
        live = scrape(url)
        assert series(live, "shopfloor_daemon_up") == {(): 1.0}
        assert series(live, "shopfloor_agents_up") == {(): 3.0}
        ages = series(live, "shopfloor_heartbeat_age_seconds")
        assert len(ages) == 3 and all(0 <= a < 3.0 for a in ages.values()), ages
        report = json.loads(daemon.communicate(timeout=120)[0])
        assert report["goal_reached"]
        wait_until(lambda: series(scrape(url), "shopfloor_daemon_up") == {(): 0.0}, 20,
                   "the daemon's exit seen")
        wait_until(lambda: series(scrape(url), "shopfloor_parts_done_total") == {(): 3.0}, 10,
                   "the last part counted")
        end = scrape(url)

        executed = report["executed"]
        by_agent = Counter((a, e["status"]) for e in executed for a in e["agents"])
        assert series(end, "shopfloor_actions_total") == {
            (("agent", a), ("status", s)): float(n) for (a, s), n in by_agent.items()}
        assert by_agent[("robot1", "failed")] == 1
        triggers = Counter(r["trigger"] for r in report["replans"])
        assert series(end, "shopfloor_replans_total") == {
            (("trigger", t),): float(n) for t, n in triggers.items()}
        proven = Counter("yes" if v["proven"] else "no" for v in report["plan_history"])
        assert series(end, "shopfloor_plan_versions") == {
            (("proven", p),): float(n) for p, n in proven.items()}
        # the first plan counts too (it read 0.0 when only replans were summed)
        planning = series(end, "shopfloor_planning_seconds_total")[()]
        assert planning > 0 and planning == pytest.approx(report["timing"]["planning_s"],
                                                          abs=0.01)
        counts = Counter(e["action"] for e in executed)
        assert {labels[0][1]: v for labels, v in
                series(end, "shopfloor_action_duration_seconds_count").items()} == {
            a: float(n) for a, n in counts.items()}
        sums = series(end, "shopfloor_action_duration_seconds_sum")
        assert all(v > 0 for v in sums.values())
        # after the run: nothing beats (within the heartbeat timeout of the last beat),
        # and the ages stay as they were when it ended
        wait_until(lambda: series(scrape(url), "shopfloor_agents_up") == {(): 0.0}, 10,
                   "no agent up once the team has stopped")
        frozen = series(scrape(url), "shopfloor_heartbeat_age_seconds")
        time.sleep(1.0)
        assert series(scrape(url), "shopfloor_heartbeat_age_seconds") == frozen
        assert all(a < 3.0 for a in frozen.values()), frozen
    finally:
        if daemon is not None:
            stop(daemon)
        stop(dashboard)
