"""`shopfloor dashboard`: the live cell (or a factory of cells) in a browser, as its own process."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
from collections.abc import Callable
from contextlib import ExitStack

from runtime.bus.session import ZenohBus
from runtime.cell.model import Cell
from runtime.cli._common import bus_options, http_address, http_options, open_bus, open_cell
from runtime.errors import ShopfloorError
from runtime.signals import Shutdown


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "dashboard", help="serve the live dashboard of one or more cells (a web page)",
        description="Follow cells on the bus and serve a page per cell: the cell map with "
        "each agent where it is and its state, the agents' actions, progress and heartbeats, "
        "a live Gantt of the plan executed against planned with every replan marked, the "
        "orders, parts done and the last journal events; controls to pause, resume and "
        "cancel the run, add and remove orders and take agents out of service; /metrics "
        "for Prometheus on the same port. Several cells on one bus make a factory view at /. "
        "Runs until SIGTERM or Ctrl-C; prints the page's address on stdout.")
    p.add_argument("cells", nargs="*", metavar="CELL",
                   help="the cell(s) to follow (with --factory: names of its cells, default all)")
    p.add_argument("--factory", metavar="FACTORY",
                   help="follow the cells of this factory (its factory.yaml or folder)")
    p.add_argument("--http", default=("127.0.0.1", 8080), type=http_address, metavar="HOST:PORT",
                   help="where to serve the page and /metrics (default 127.0.0.1:8080; port 0 "
                   "picks a free one)")
    p.add_argument("--read-only", action="store_true",
                   help="show the controls greyed out and refuse them (a wall screen)")
    p.add_argument("--json", action="store_true",
                   help='print {"url": ..., "cells": [...]} instead of a line of text')
    bus_options(p)
    http_options(p)
    p.set_defaults(handler=cmd_dashboard)


def _cells(args: argparse.Namespace) -> list[Cell]:
    if not args.factory:
        if not args.cells:
            raise ShopfloorError("dashboard: name at least one cell (or --factory FACTORY)")
        return [open_cell(path) for path in args.cells]
    from runtime.factory.model import load_factory

    factory = load_factory(args.factory)
    names = args.cells or list(factory.cells)
    return [dataclasses.replace(open_cell(factory.cell_of(n).dir), name=n) for n in names]


def _factory_state(args: argparse.Namespace, bus: ZenohBus) -> Callable[[], dict | None] | None:
    """With --factory: what asks the coordinator for its state, on the dashboard's session."""
    if not args.factory:
        return None
    from runtime.bus.keys import FactoryKeys
    from runtime.cli.factory import ask_on
    from runtime.factory.model import load_factory

    key = FactoryKeys(load_factory(args.factory).name).state()
    return lambda: ask_on(bus.session, key, timeout=1.0)


def cmd_dashboard(args: argparse.Namespace) -> int:
    from runtime.dashboard.auth import http_security
    from runtime.dashboard.server import DashboardServer

    host, port = args.http
    guard, tls = http_security(host, "--http", args.secure, args.identity or "operator",
                               insecure_http=args.insecure_http)
    cells = _cells(args)
    names = [c.name for c in cells]
    if len(set(names)) != len(names):
        raise ShopfloorError(f"a cell is given twice: {', '.join(names)}")
    with Shutdown() as stop, ExitStack() as stack:
        buses = [stack.enter_context(open_bus(args, cell)) for cell in cells]
        server = DashboardServer(list(zip(buses, cells)), host, port,
                                 controls=not args.read_only,
                                 operator=args.identity or "operator", guard=guard, tls=tls,
                                 factory=_factory_state(args, buses[0]))
        stack.callback(server.close)
        if args.json:
            print(json.dumps({"url": server.url, "cells": names}), flush=True)
        else:
            print(f"shopfloor dashboard: {server.url} ({', '.join(names)}); metrics at "
                  f"{server.url}/metrics", flush=True)
        guard.announce(logging.getLogger("dashboard"), server.url)
        stop.wait()
    logging.getLogger("dashboard").info("stopped")
    return 0
