"""`shopfloor factory validate | run | coordinator | status`: a factory of cells on a router mesh.

Orders to a factory are `shopfloor order add FACTORY --kind K --count N` (runtime/cli/control.py).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

import zenoh

from runtime.bus.config import BusConfig
from runtime.bus.keys import FactoryKeys
from runtime.bus.session import open_session
from runtime.cli._common import (
    http_address,
    non_negative_float,
    positive_float,
    security,
    security_options,
)
from runtime.errors import NoDaemonError, ShopfloorError
from runtime.factory.model import Factory, load_factory
from runtime.signals import Shutdown
from runtime.systemd import Notifier

FACTORY_HELP = "the factory: its folder (holding factory.yaml, e.g. domains/factory) or the file"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("factory", help="a factory of cells: validate it, run it, ask its state",
                       description="A factory file names its cells, the Zenoh routers of its "
                       "mesh and which cells attach to which, the products it takes orders "
                       "for and how orders are routed: to the cell whose own planner quotes "
                       "the order best (docs/factory.md).")
    fsub = p.add_subparsers(dest="verb", required=True)

    v = fsub.add_parser("validate", help="check a factory file and every cell it names",
                        description="Check the factory file field by field and load each "
                        "cell it names; print a summary (exit 2 naming file and field when "
                        "something is wrong).")
    v.add_argument("factory", help=FACTORY_HELP)
    v.add_argument("--json", action="store_true", help="the summary as JSON")
    v.set_defaults(handler=cmd_validate)

    r = fsub.add_parser(
        "run", help="bring the whole factory up on this host (routers, cells, coordinator)",
        description="Start the factory's routers (each a router-mode session on its own "
        "endpoint, meshed by their connect lists), a daemon per cell with its own journal "
        "(and with --sim-agents the cell's simulated team as its own process), the "
        "coordinator, and with --http the factory view. A process that dies is started again "
        "after --restart-delay (a daemon resumes from its journal). Runs until SIGTERM or "
        "Ctrl-C, then stops every process it started.")
    r.add_argument("factory", help=FACTORY_HELP)
    r.add_argument("--sim-agents", action="store_true",
                   help="simulated arms and scripted workers for every cell")
    r.add_argument("--time-scale", type=non_negative_float, default=0.02,
                   help="multiply the cells' action durations (default 0.02; 0: instant)")
    r.add_argument("--dir", metavar="DIR",
                   help="where journals, bus files and logs go (default .shopfloor/factory/"
                   "<factory>); an earlier run's folder is kept under a timestamped name")
    r.add_argument("--resume", action="store_true",
                   help="continue the runs recorded in --dir: every daemon and the coordinator "
                   "resume from their journals")
    r.add_argument("--http", metavar="HOST:PORT", type=http_address,
                   help="serve the factory view (every cell's card) on HOST:PORT")
    r.add_argument("--restart-delay", type=non_negative_float, default=2.0, metavar="S",
                   help="seconds before a process that died is started again (default 2)")
    r.add_argument("--seconds", type=positive_float, help="stop after this long (default: until a signal)")
    r.add_argument("--ready-timeout", type=positive_float, default=120.0, metavar="S",
                   help="how long every cell's daemon and the coordinator have to come up "
                   "(default 120 s)")
    r.add_argument("--json", action="store_true",
                   help="print one JSON line with every process's pid and log once started")
    r.add_argument("--secure", metavar="DIR",
                   help="the factory's certificate folder (`shopfloor pki init FACTORY`): "
                   "every link mutual TLS (tls/ endpoints), every session under the "
                   "factory's access control, each process as its own identity")
    r.set_defaults(handler=cmd_run)

    c = fsub.add_parser(
        "coordinator", help="the factory's coordinator: quotes, assignments, moves",
        description="Take orders for the factory, call the cells that make the kind for "
        "quotes, give each order to the best one and journal why; move a lost cell's orders "
        "not yet started to other cells. One per factory (a lock beside the journal, a "
        "token on the bus).")
    c.add_argument("factory", help=FACTORY_HELP)
    c.add_argument("--bus", metavar="FILE", help="bus config (default: a client of the "
                   "routers the factory file gives the coordinator)")
    c.add_argument("--journal", metavar="FILE",
                   help="journal file (default .shopfloor/factory/<factory>/coordinator.journal)")
    c.add_argument("--resume", action="store_true", help="continue the journal's orders")
    security_options(c, "coordinator")
    c.set_defaults(handler=cmd_coordinator)

    a = fsub.add_parser(
        "acl", help="print the access control for the whole factory",
        description="Print the Zenoh access_control block generated from the factory file "
        "for every cell, the coordinator and the routers, as JSON: each cell's identities "
        "(certificate common names <cell>.<name>: daemon, operator, one per agent) speak "
        "only in their own cell's key space, the coordinator only on the factory's keys and "
        "its cells' quote, control, state and event keys, the routers route (docs/factory.md).")
    a.add_argument("factory", help=FACTORY_HELP)
    a.set_defaults(handler=cmd_acl)

    s = fsub.add_parser("status", help="the coordinator's state: cells, orders, quotes",
                        description="Ask the factory's coordinator for its state: each cell "
                        "(alive or not, its routers, its orders) and each order (where it "
                        "went and why, the quotes, moves, progress). Exit 7 when no "
                        "coordinator answers.")
    s.add_argument("factory", help=FACTORY_HELP)
    s.add_argument("--bus", metavar="FILE", help="bus config (default: a client of the "
                   "coordinator's routers)")
    s.add_argument("--timeout", type=positive_float, default=3.0, help="wait this long for an answer, s")
    s.add_argument("--json", action="store_true", help="the state as JSON")
    security_options(s, "operator")
    s.set_defaults(handler=cmd_status)


def cmd_validate(args: argparse.Namespace) -> int:
    factory = load_factory(args.factory)
    summary = {"factory": factory.name, "source": factory.source,
               "routers": {n: {"listen": list(r.listen), "connect": list(r.connect)}
                           for n, r in factory.routers.items()},
               "cells": {n: {"dir": str(c.dir), "routers": list(c.routers), "cycles": c.cycles}
                         for n, c in factory.cells.items()},
               "coordinator": {"routers": list(factory.coordinator_routers)},
               "products": factory.products,
               "routing": {"choose": factory.routing.choose,
                           "quote_timeout": factory.routing.quote_timeout}}
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(f"factory {factory.name}: {len(factory.cells)} cells, {len(factory.routers)} "
          f"routers, {len(factory.products)} products ({factory.source})")
    for n, r in factory.routers.items():
        print(f"  router {n}: {', '.join(r.listen)}"
              + (f", meshed to {', '.join(r.connect)}" if r.connect else ""))
    for n, c in factory.cells.items():
        print(f"  cell {n}: {c.dir} via {', '.join(c.routers)}")
    for kind, makers in factory.products.items():
        print(f"  product {kind}: " + ", ".join(f"{c} (to {at})" for c, at in makers.items()))
    print(f"  orders go to the {'cheapest' if factory.routing.choose == 'cost' else 'soonest'} "
          f"quote within {factory.routing.quote_timeout:g} s")
    return 0


def factory_acl(factory: Factory) -> dict[str, Any]:
    """The access control of the whole factory: each cell's daemon, operator and agents, the
    coordinator and the routers (runtime/bus/access.py)."""
    from runtime.bus.access import factory_access_control

    return factory_access_control(factory.name, cell_identities(factory), factory.routers)


def cell_identities(factory: Factory) -> dict[str, dict[str, Any]]:
    """Per cell: its identities and their roles (daemon, operator, one per agent)."""
    from runtime.bus.pki import Role
    from runtime.cell.loader import load_cell

    return {name: {"daemon": Role.DAEMON, "operator": Role.OPERATOR,
                   **dict.fromkeys(load_cell(entry.dir).agents, Role.AGENT)}
            for name, entry in factory.cells.items()}


def cmd_acl(args: argparse.Namespace) -> int:
    print(json.dumps(factory_acl(load_factory(args.factory)), indent=2))
    return 0


def default_dir(factory: Factory) -> Path:
    return Path(".shopfloor/factory") / factory.name


def cmd_run(args: argparse.Namespace) -> int:
    from runtime.factory.mesh import Mesh

    factory = load_factory(args.factory)
    log = logging.getLogger("factory")
    if args.secure and args.http:
        raise ShopfloorError("--http with --secure is not supported yet: serve the view with "
                             "`shopfloor dashboard` on a plain loopback factory")
    mesh = Mesh(factory, args.factory, Path(args.dir) if args.dir else default_dir(factory),
                sim_agents=args.sim_agents, time_scale=args.time_scale, resume=args.resume,
                http=args.http, restart_delay=args.restart_delay, say=log.info,
                secure=Path(args.secure).resolve() if args.secure else None)
    notifier = Notifier.from_env()
    until = time.monotonic() + args.seconds if args.seconds else None
    with Shutdown() as stop:
        try:
            mesh.start()
            mesh.wait_ready(args.ready_timeout)
            url = mesh.view_url()
            if args.json:
                print(json.dumps({**mesh.describe(), "view": url}), flush=True)
            else:
                print(f"shopfloor factory {factory.name}: {len(factory.routers)} routers, "
                      f"{len(factory.cells)} cells up; logs in {mesh.run_dir / 'logs'}"
                      + (f"; the factory view on {url}/" if url else ""), flush=True)
            notifier.ready(f"factory {factory.name} up")

            def tended() -> bool:
                mesh.tend()
                return until is not None and time.monotonic() > until

            stop.wait(until=tended)
        finally:
            notifier.stopping()
            mesh.close()
            notifier.close()
    return 0


def _config(args: argparse.Namespace, factory: Factory, role: str = "operator") -> BusConfig:
    """The --bus file, or a client of the coordinator's routers (tls/ with --secure), secured
    as `role` (or --as) with --secure."""
    config = BusConfig.load(args.bus) if args.bus else factory.client_config(
        factory.coordinator_routers, f"{factory.source}: coordinator", bool(args.secure))
    return security(args).apply(config, role)


def cmd_coordinator(args: argparse.Namespace) -> int:
    from runtime.factory.coordinator import Coordinator

    factory = load_factory(args.factory)
    journal = Path(args.journal) if args.journal else default_dir(factory) / "coordinator.journal"
    log = logging.getLogger("coordinator")
    notifier = Notifier.from_env()
    with Shutdown() as stop:
        coordinator = Coordinator(factory, _config(args, factory, "coordinator"), journal,
                                  resume=args.resume,
                                  say=lambda msg, level="info": getattr(log, level)(msg))
        try:
            print(f"shopfloor factory coordinator {factory.name}: journal {journal}",
                  flush=True)
            notifier.ready(f"coordinator of {factory.name}")
            stop.wait(until=notifier.pinging())
        finally:
            notifier.stopping()
            coordinator.close()
            notifier.close()
    return 0


def ask(config: BusConfig, key: str, timeout: float, payload: bytes | None = None
        ) -> dict[str, Any] | None:
    """The first JSON answer to a query on `key`, or None within `timeout`, from a session
    of its own; an error answer is raised as a ShopfloorError."""
    session = open_session(config)
    try:
        return ask_on(session, key, timeout, payload)
    finally:
        session.close()


def ask_on(session: zenoh.Session, key: str, timeout: float, payload: bytes | None = None
           ) -> dict[str, Any] | None:
    """`ask` on an open session."""
    for reply in session.get(key, payload=payload, timeout=timeout):
        if reply.ok is None:
            raise ShopfloorError(reply.err.payload.to_string())
        data = json.loads(reply.ok.payload.to_bytes())
        if isinstance(data, dict):
            return data
    return None


def cmd_status(args: argparse.Namespace) -> int:
    factory = load_factory(args.factory)
    state = ask(_config(args, factory), FactoryKeys(factory.name).state(), args.timeout)
    if state is None:
        raise NoDaemonError(f"no coordinator of factory {factory.name} answered within "
                            f"{args.timeout:g} s")
    if args.json:
        print(json.dumps(state, indent=2))
        return 0
    for name, cell in state["cells"].items():
        print(f"{name:<16} {'alive' if cell['alive'] else 'DOWN':<6} {cell['orders']} order(s)"
              f"  via {', '.join(cell['routers'])}")
    for o in state["orders"]:
        where = f"-> {o['cell']} ({o['cell_order']})" if o["cell"] else ""
        done = o.get("progress") or {}
        print(f"{o['id']}: {o['count']} {o['kind']}: {o['state']} {where}"
              + (f", {done.get('achieved')}/{done.get('units')} done" if done else "")
              + (f"; moved from {', '.join(m['cell'] for m in o['moved'])}" if o["moved"]
                 else "") + f"\n    {o['reason']}")
    return 0


def order_factory(args: argparse.Namespace, kind: str, count: int, by: str) -> int:
    """`shopfloor order add FACTORY`: the coordinator's answer (exit 0 assigned, 1 refused,
    7 no coordinator)."""
    factory = load_factory(args.cell)
    if args.at_opt or args.at:
        raise ShopfloorError("an order to a factory names no location: each cell delivers "
                             "where the factory file says")
    config = _config(args, factory)
    began = time.monotonic()
    answer = ask(config, FactoryKeys(factory.name).order(), args.timeout,
                 json.dumps({"kind": kind, "count": count, "by": by}).encode())
    if answer is None:
        raise NoDaemonError(f"no coordinator of factory {factory.name} answered within "
                            f"{args.timeout:g} s")
    answer["round_trip_s"] = round(time.monotonic() - began, 4)
    if args.json:
        print(json.dumps(answer, indent=2))
    elif answer["state"] == "assigned":
        print(f"order {answer['id']}: {count} {kind} -> {answer['cell']} as "
              f"{answer['cell_order']}: {answer['reason']}")
    else:
        print(f"refused: {answer['reason']}", file=sys.stdout)
    return 0 if answer["state"] == "assigned" else 1
