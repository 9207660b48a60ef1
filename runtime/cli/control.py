"""`shopfloor pause | resume | cancel | order | service | unban`: an operator's controls of a
running daemon.

Each command sends one `Control` on the cell's `control` key and waits (bounded by
`--timeout`) for the daemon's answer, the `control` event that carries the control's own
stamp. The answer also stays in the daemon's state for a while, which is asked for should the
event not arrive (a subscription still travelling). Exit codes: 0 applied, 1 refused (the
reason is printed) or a usage error, 7 no daemon answered. `--json` prints the answer.
"""

from __future__ import annotations

import argparse
import getpass
import json
import socket

from runtime.bus.exchange import exchange
from runtime.bus.messages import Control, ControlCommand
from runtime.cell.model import Cell
from runtime.cli._common import bus_options, cell_of, factory_option, open_bus, positive_float
from runtime.errors import NoDaemonError, ShopfloorError


def _common(p: argparse.ArgumentParser, reason: bool = True) -> None:
    bus_options(p)
    factory_option(p)
    p.add_argument("--timeout", type=positive_float, default=10.0,
                   help="seconds to wait for the daemon's answer (default 10)")
    p.add_argument("--json", action="store_true", help="print the daemon's answer as JSON")
    p.add_argument("--by", help="who asks, for the daemon's journal (default: the --as "
                   "identity, else user@host)")
    if reason:
        p.add_argument("--reason", default="", help="why, for the journal and the monitors")


# The commands with no argument but the cell: name, command, help, description.
_SIMPLE = (
    ("pause", ControlCommand.PAUSE, "dispatch nothing new; the actions running finish",
     "Pause a running daemon: it dispatches nothing new, the actions in flight finish and "
     "their results are applied. The pause is journaled: a restarted daemon is still paused. "
     "Time paused does not count against the run's --max-seconds."),
    ("resume", ControlCommand.RESUME, "dispatch again after a pause",
     "Resume a paused daemon (not `shopfloor run --resume`, which continues a journal's run "
     "after a restart)."),
    ("cancel", ControlCommand.CANCEL, "end the run once the actions running finish",
     "Cancel a running daemon's run: nothing new is dispatched, the actions in flight finish, "
     "then the run ends with reason 'cancelled' and its journal is closed (`--resume auto` "
     "starts a new run after it)."),
)


def register(sub: argparse._SubParsersAction) -> None:
    for name, command, short, description in _SIMPLE:
        p = sub.add_parser(name, help=short, description=description)
        p.add_argument("cell")
        _common(p)
        p.set_defaults(handler=cmd_simple, command=command)

    p = sub.add_parser("order", help="add, remove or list a running daemon's orders",
                       description="Orders are goals added at run time; the daemon gives each "
                       "an id (o1, o2, ...) and replans for it.")
    osub = p.add_subparsers(dest="verb", required=True)
    add = osub.add_parser("add", help="add COUNT parts of KIND at location AT",
                          description="Add an order; prints the id the daemon gave it. "
                          "Given a factory (its factory.yaml or folder) instead of a cell, "
                          "the order goes to the factory's coordinator, which gives it to the "
                          "cell that quotes it best (no AT: each cell delivers where the "
                          "factory file says); prints where it went and why, or why no cell "
                          "can make it (exit 1).")
    add.add_argument("cell", help="the cell, or a factory (docs/factory.md)")
    add.add_argument("kind", nargs="?", help="part kind (or --kind)")
    add.add_argument("at", nargs="?", help="location (or --at)")
    add.add_argument("--kind", dest="kind_opt", metavar="KIND", help="part kind")
    add.add_argument("--at", dest="at_opt", metavar="LOCATION", help="where it must end up")
    add.add_argument("--count", type=int, default=1, help="how many (default 1)")
    _common(add, reason=False)
    add.set_defaults(handler=cmd_order_add)
    remove = osub.add_parser(
        "remove", help="remove an order's units not yet achieved or in progress",
        description="Remove an order: its goal units neither achieved nor in progress go, "
        "the others stay (the answer says how many), and the daemon replans. Refused for an "
        "unknown id, an order already removed, or one whose units are all achieved or in "
        "progress.")
    remove.add_argument("cell")
    remove.add_argument("order_id", metavar="ORDER_ID")
    _common(remove)
    remove.set_defaults(handler=cmd_order_remove)
    listing = osub.add_parser("list", help="the daemon's orders and their states",
                              description="Each order: id, goal, state (open, done, removed).")
    listing.add_argument("cell")
    bus_options(listing)
    factory_option(listing)
    listing.add_argument("--timeout", type=positive_float, default=3.0)
    listing.add_argument("--json", action="store_true")
    listing.set_defaults(handler=cmd_order_list)

    p = sub.add_parser("service", help="take an agent out of service or back in",
                       description="An agent out of service gets no new actions (the one it "
                       "is running finishes) and the daemon replans without it; back in "
                       "service, it replans with it. Journaled: a restarted daemon keeps it "
                       "out.")
    ssub = p.add_subparsers(dest="verb", required=True)
    out = ssub.add_parser("out", help="take AGENT out of service")
    back = ssub.add_parser("in", help="put AGENT back in service")
    for q, command in ((out, ControlCommand.AGENT_OUT), (back, ControlCommand.AGENT_IN)):
        q.add_argument("cell")
        q.add_argument("agent")
        _common(q)
        q.set_defaults(handler=cmd_service, command=command)


    p = sub.add_parser("unban", help="let plans use what an agent failed at again",
                       description="A failed action bans its (agent, action, place) from "
                       "plans until the cell's retry policy lets it expire (`retry:` in the "
                       "cell file; `shopfloor status` lists the bans, why and until when). "
                       "Lift them now: every ban of AGENT, or one ban given as "
                       "AGENT:ACTION:PLACE. `shopfloor service in AGENT` lifts an agent's "
                       "bans too. Journaled, and the daemon replans.")
    p.add_argument("cell")
    p.add_argument("target", metavar="AGENT[:ACTION:PLACE]")
    _common(p)
    p.set_defaults(handler=cmd_unban)


def cmd_unban(args: argparse.Namespace) -> int:
    cell = cell_of(args)
    parts = args.target.split(":")
    if parts[0] not in cell.agents or len(parts) not in (1, 3):
        raise ShopfloorError(f"unban {args.target!r}: give an agent ({', '.join(cell.agents)}) "
                             "or AGENT:ACTION:PLACE")
    return _send(args, cell, Control(cell=cell.name, command=ControlCommand.UNBAN,
                                     target=args.target, reason=args.reason, by=_by(args)))


def cmd_simple(args: argparse.Namespace) -> int:
    cell = cell_of(args)
    return _send(args, cell, Control(cell=cell.name, command=args.command, reason=args.reason,
                                     by=_by(args)))


def cmd_order_add(args: argparse.Namespace) -> int:
    from runtime.factory.model import is_factory

    if is_factory(args.cell):  # to the factory: the coordinator picks the cell
        from runtime.cli.factory import order_factory

        if args.count < 1:
            raise ShopfloorError(f"--count must be at least 1, got {args.count}")
        return order_factory(args, _pick(args.kind, args.kind_opt, "kind"), args.count,
                             _by(args))
    cell = cell_of(args)
    kind, at = _pick(args.kind, args.kind_opt, "kind"), _pick(args.at, args.at_opt, "at")
    if kind not in cell.kinds():
        raise ShopfloorError(f"unknown kind '{kind}' (known: {', '.join(cell.kinds())})")
    if at not in cell.locations:
        raise ShopfloorError(f"unknown location '{at}' (known: {', '.join(cell.locations)})")
    if args.count < 1:
        raise ShopfloorError(f"--count must be at least 1, got {args.count}")
    return _send(args, cell, Control(cell=cell.name, command=ControlCommand.ORDER_ADD,
                                     goal=[{"kind": kind, "at": at, "count": args.count}],
                                     by=_by(args)))


def cmd_order_remove(args: argparse.Namespace) -> int:
    cell = cell_of(args)
    return _send(args, cell, Control(cell=cell.name, command=ControlCommand.ORDER_REMOVE,
                                     target=args.order_id, reason=args.reason, by=_by(args)))


def cmd_service(args: argparse.Namespace) -> int:
    cell = cell_of(args)
    if args.agent not in cell.agents:
        raise ShopfloorError(f"unknown agent '{args.agent}' (agents: {', '.join(cell.agents)})")
    return _send(args, cell, Control(cell=cell.name, command=args.command, target=args.agent,
                                     reason=args.reason, by=_by(args)))


def cmd_order_list(args: argparse.Namespace) -> int:
    cell = cell_of(args)
    with open_bus(args, cell) as bus:
        state = bus.query_state(timeout=args.timeout)
    if state is None:
        raise NoDaemonError(f"no daemon answered for cell {cell.name} within {args.timeout:g} s")
    orders = state.get("orders") or []
    if args.json:
        print(json.dumps(orders, indent=2))
        return 0
    if not orders:
        print(f"{cell.name}: no orders")
    for o in orders:
        goal = ", ".join(f"{g['count']} {g['kind']} at {g['at']}" for g in o["goal"])
        extra = f", {o['removed']} removed" if o.get("removed") else ""
        print(f"{o['id']}: {goal}: {o['state']} ({o['achieved']}/{o['units']} achieved{extra})"
              + (f" by {o['by']}" if o.get("by") else ""))
    return 0


def _pick(positional: str | None, option: str | None, name: str) -> str:
    if positional and option and positional != option:
        raise ShopfloorError(f"two values for {name}: {positional!r} and --{name} {option!r}")
    value = positional or option
    if not value:
        raise ShopfloorError(f"order add needs a {name} (--{name})")
    return value


def _by(args: argparse.Namespace) -> str:
    return args.by or args.identity or f"{getpass.getuser()}@{socket.gethostname()}"


def _send(args: argparse.Namespace, cell: Cell, control: Control) -> int:
    """Send `control` and report the daemon's answer."""
    if not args.timeout > 0:
        raise ShopfloorError(f"--timeout must be > 0, got {args.timeout}")
    with open_bus(args, cell) as bus:
        answer = exchange(bus, control, args.timeout)
    if answer is None:
        raise NoDaemonError(f"no daemon of cell {cell.name} answered within {args.timeout:g} s")
    if args.json:
        print(json.dumps(answer, indent=2))
    elif answer["applied"]:
        print(answer.get("detail") or f"{control.command}: applied")
    else:
        print(f"refused: {answer['reason']}")
    return 0 if answer["applied"] else 1
