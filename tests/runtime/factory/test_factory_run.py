"""A factory brought up by `shopfloor factory run` on three meshed routers on loopback: orders
go to the best quote, an order no cell can make is refused with the planner's reason, a lost
cell's unstarted order moves and its started one waits for it, and a router going down
leaves the cells that still have a path working. What was made is counted from the agents'
own journals (tests/support/factory.py)."""

from __future__ import annotations

import json
import subprocess
import time

import pytest
import yaml

from lab.factory import DOMAINS, FactoryRun, write_factory
from runtime.bus.messages import Control, ControlCommand
from tests.runtime.dashboard.browser import chromium_page
from tests.support.processes import SHOPFLOOR

pytestmark = pytest.mark.slow


def _heavy_seal(tmp_path):
    """heavy_line with a 35 kg seal: nobody can carry it."""
    data = yaml.safe_load((DOMAINS / "heavy_line" / "cell.yaml").read_text())
    data["parts"]["seal"]["weight"] = 35.0
    folder = tmp_path / "heavy_seal"
    folder.mkdir()
    (folder / "cell.yaml").write_text(yaml.safe_dump(data))
    return str(folder)


def _done(state, order_id):
    order = next(o for o in state["orders"] if o["id"] == order_id)
    return (order.get("progress") or {}).get("state") == "done"


def test_orders_go_to_the_best_quote_and_impossible_ones_are_refused(tmp_path):
    path = write_factory(tmp_path / "f", {"line_a": "paper_cell", "line_b": "paper_cell",
                                          "pumps": _heavy_seal(tmp_path)})
    with FactoryRun(path, tmp_path / "run", extra=["--http", "127.0.0.1:0"]) as run:
        run.wait_ready()
        first = run.order("finished_part", 2)
        assert first["state"] == "assigned"
        quotes = {q["cell"]: q for q in first["quotes"]}
        assert quotes and all(q["able"] for q in quotes.values()), first
        # a cell that quotes late (a loaded machine) is passed over, and the reason says so
        assert all(f"{c}: no quote in 1 call(s)" in first["reason"]
                   for c in {"line_a", "line_b"} - set(quotes)), first
        best = min(quotes.values(), key=lambda q: (q["marginal_cost"], q["completion_s"],
                                                   q["cell"]))
        assert first["cell"] == best["cell"] and "least cost" in first["reason"]
        assert first["assigned_s"] < 5.0

        refused = run.order("pump")
        assert refused["state"] == "refused"
        assert "no agent can lift part seal: it weighs 35 kg" in refused["reason"]
        run.wait(lambda s: _done(s, first["id"]), 60, "the first order made")

        # The CLI: the same through `shopfloor order add FACTORY` and `factory status`.
        bus = ["--bus", run.info["coordinator_bus"]]
        out = subprocess.run([*SHOPFLOOR, "order", "add", str(path), "--kind", "finished_part",
                              *bus, "--json"], capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        second = json.loads(out.stdout)
        assert second["state"] == "assigned" and second["cell"] in ("line_a", "line_b")
        out = subprocess.run([*SHOPFLOOR, "order", "add", str(path), "--kind", "pump", *bus],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 1 and "35 kg" in out.stdout
        run.wait(lambda s: _done(s, second["id"]), 60, "the second order made")
        out = subprocess.run([*SHOPFLOOR, "factory", "status", str(path), *bus, "--json"],
                             capture_output=True, text=True, timeout=60)
        status = json.loads(out.stdout)
        assert [o["state"] for o in status["orders"]] == ["assigned", "refused", "assigned",
                                                          "refused"]
        made = run.made()
        assert not made.problems, made.problems
        assert made.total("finished_part") == 3 and made.total("pump") == 0
        for o in (first, second):
            assert made.products[o["cell"]]["finished_part"] >= o["count"]

        # The factory view shows every order: where it went and why, or why not.
        with chromium_page() as page:
            page.goto(run.info["view"] + "/")
            page.wait_for_selector(f"tr[data-order={second['id']}]", timeout=30_000)
            assert second["cell"] in page.inner_text(f"tr[data-order={second['id']}]")
            assert "35 kg" in page.inner_text(f"tr[data-order={refused['id']}]")
            assert page.locator(".cellcard").count() == 3

        # The coordinator killed and restarted (--resume) knows every order and goes on.
        run.kill("coordinator")
        run.refresh("coordinator")
        again = run.wait(lambda s: s["coordinator"]["pid"] == run.pid("coordinator"), 30,
                         "the restarted coordinator")
        assert [(o["id"], o["cell"], o["cell_order"]) for o in again["orders"]] == [
            (o["id"], o["cell"], o["cell_order"]) for o in status["orders"]]
        third = run.order("finished_part")
        assert third["id"] == "f5" and third["state"] == "assigned"


def test_a_lost_cells_orders_move_or_wait_and_nothing_is_made_twice(tmp_path):
    path = write_factory(tmp_path / "f", {"line_a": "paper_cell", "line_b": "paper_cell",
                                          "gears": "three_stage"})
    # Slow enough that an order is caught in progress; a daemon is restarted after 3 s.
    with FactoryRun(path, tmp_path / "run", time_scale=0.05, restart_delay=3.0) as run:
        run.wait_ready()
        # line_a paused (by its name in the factory, through its routers): it wins the tie
        # on name, takes the order and starts nothing.
        out = subprocess.run([*SHOPFLOOR, "pause", "line_a", "--factory", str(path)],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        assert run.cell_state("line_a")["paused"]
        waiting = run.order("finished_part")
        assert waiting["cell"] == "line_a", waiting
        run.kill("daemon:line_a")
        state = run.wait(lambda s: next(o for o in s["orders"] if o["id"] == waiting["id"])
                         ["cell"] == "line_b", 30, "the unstarted order moved to line_b")
        moved = next(o for o in state["orders"] if o["id"] == waiting["id"])
        assert moved["moved"][0]["cell"] == "line_a"
        run.refresh("daemon:line_a")
        run.wait(lambda s: s["cells"]["line_a"]["alive"], 60, "line_a resumed")
        # The resumed line_a gave the moved order back before dispatching anything.
        lost_order = moved["moved"][0]["cell_order"]

        def given_back() -> bool:
            line_a = run.cell_state("line_a") or {}
            return any(o["id"] == lost_order and o["state"] == "removed"
                       for o in line_a.get("orders") or [])

        deadline = time.monotonic() + 20
        while not given_back():
            assert time.monotonic() < deadline, "line_a kept the moved order"
            time.sleep(0.2)
        assert run.cell_state("line_a")["done"] == 0  # nothing of it was dispatched there
        out = subprocess.run([*SHOPFLOOR, "resume", "line_a", "--factory", str(path)],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr

        # A started order stays with its cell through a crash and is finished there.
        started = run.order("finished_part")
        cell = started["cell"]
        run.wait(lambda s: next(o for o in s["orders"] if o["id"] == started["id"])["started"],
                 30, "the second order started")
        run.kill(f"daemon:{cell}")
        run.refresh(f"daemon:{cell}")
        state = run.wait(lambda s: _done(s, started["id"]) and _done(s, waiting["id"]), 90,
                         "both orders made")
        assert next(o for o in state["orders"] if o["id"] == started["id"])["cell"] == cell
        gear = run.order("gearbox")
        assert gear["cell"] == "gears"
        run.wait(lambda s: _done(s, gear["id"]), 60, "the gearbox made")
        made = run.made()
        assert not made.problems, made.problems
        assert made.total("finished_part") == 2, made.products
        assert made.products["line_b"]["finished_part"] >= 1  # the moved order
        assert made.products["gears"]["gearbox"] == 1


def test_a_router_down_leaves_the_cells_with_a_path_working(tmp_path):
    path = write_factory(tmp_path / "f", {"line_a": "paper_cell", "line_b": "paper_cell",
                                          "gears": "three_stage"})
    # No restarts within the test: the router stays down.
    with FactoryRun(path, tmp_path / "run", restart_delay=600) as run:
        run.wait_ready()
        # line_a with every agent out of service makes nothing: line_b must take them.
        for agent in ("robot1", "robot2", "worker"):
            assert run.control("line_a", Control(cell="line_a", target=agent, by="test",
                                                 command=ControlCommand.AGENT_OUT))["applied"]
        # line_b's first router: line_b fails over to hall_3 within milliseconds, or was on
        # hall_3 all along (started before hall_2 listened, on a loaded machine). A call for
        # quotes that finds it silent meanwhile asks again, longer, before refusing.
        run.kill("router:hall_2")
        for kind in ("finished_part", "finished_part", "gearbox"):
            order = run.order(kind)
            assert order["state"] == "assigned", order["reason"]
            assert order["cell"] == ("gears" if kind == "gearbox" else "line_b"), order
            run.wait(lambda s, o=order: _done(s, o["id"]), 60, f"{kind} made with hall_2 down")
        line_a = next(q for q in order_quotes(run, "finished_part") if q["cell"] == "line_a")
        assert not line_a["able"] and line_a["reason"]
        made = run.made()
        assert not made.problems
        assert made.products["line_b"]["finished_part"] == 2 and made.total("gearbox") == 1


def order_quotes(run, kind):
    """The quotes of one more order of `kind` (it is placed too)."""
    return run.order(kind)["quotes"]
