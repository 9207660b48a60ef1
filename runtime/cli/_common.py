"""What several commands share.

Opening a cell: the file checked (its agents' adapters against agents/kinds.py), then
capability maps applied where the cell asks for computed reachability (the only step that
needs robot kinematics).

Opening the bus: every command that opens a session takes `--bus FILE` (or an endpoint)
and the same security options, `--secure DIR` (the folder `shopfloor pki init` wrote),
`--as NAME` and `--insecure`; the identity defaults to the command's role.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable
from pathlib import Path

from agents.kinds import choices as adapter_choices
from runtime import logs
from runtime.bus.config import BusConfig, Security
from runtime.bus.interface import Bus
from runtime.bus.per_agent import PerAgentBus
from runtime.bus.session import ZenohBus
from runtime.cell.loader import load_cell
from runtime.cell.model import Cell
from runtime.errors import ShopfloorError

DAEMON_ENDPOINT = "tcp/127.0.0.1:7448"


def log_options(p: argparse.ArgumentParser) -> None:
    """--log-format and --log-level (runtime/logs.py), which every command takes."""
    group = p.add_argument_group("logging")
    group.add_argument("--log-format", choices=logs.FORMATS, default=None,
                       help=f"log lines on stderr: text (timestamp, level, source, message) "
                       f"or json (one object per line); default ${logs.FORMAT_ENV} or text")
    group.add_argument("--log-level", choices=logs.LEVELS, default=None,
                       help=f"the least severe level logged (default ${logs.LEVEL_ENV} or info)")


def open_cell(path: str | Path) -> Cell:
    """The cell at `path` (a directory or its cell.yaml), ready for the cost model. Its
    agents' `adapter:` fields are checked against the adapter table here: the loader sits
    below the agents, and a bad one is a bad cell file whatever the command."""
    cell = load_cell(path)
    adapter_choices(cell)
    if not any(a.computed_reachability for a in cell.agents.values()):
        return cell
    from runtime.robots.capability import with_mapped_reachability  # loads pinocchio

    return with_mapped_reachability(cell)


def factory_option(p: argparse.ArgumentParser) -> None:
    """--factory FACTORY: the `cell` argument names a cell of that factory."""
    p.add_argument("--factory", metavar="FACTORY",
                   help="CELL is the name of a cell of this factory (its factory.yaml or "
                   "folder): the cell as the factory names it, and without --bus a client "
                   "of the cell's routers; `run` makes the daemon a "
                   "member of the factory (it answers calls for quotes, keeps running for "
                   "orders, starts with the file's cycles instead of --cycles, and a resumed "
                   "run gives back the orders the factory moved away; docs/factory.md)")


def cell_of(args: argparse.Namespace) -> Cell:
    """The cell `args.cell` names: a path, or with --factory a cell of that factory (a cell
    file may be a factory's cell more than once, under other names)."""
    if not getattr(args, "factory", None):
        return open_cell(args.cell)
    from runtime.factory.model import load_factory

    entry = load_factory(args.factory).cell_of(args.cell)
    return dataclasses.replace(open_cell(entry.dir), name=entry.name)


def tls_default(endpoint: str, secure: bool) -> str:
    """A default endpoint, as tls/ when the session is secure."""
    return "tls/" + endpoint.partition("/")[2] if secure else endpoint


def security_options(p: argparse.ArgumentParser, identity: str) -> None:
    """--secure, --as, --insecure; `identity` says whom the command speaks as by default."""
    p.add_argument("--secure", metavar="DIR",
                   help="the cell's certificate folder (from `shopfloor pki init`): mutual TLS "
                   "on tls/ endpoints, the cell's access control, daemon-signed state answers "
                   f"(default endpoints become tls/); speaks as {identity} unless --as")
    p.add_argument("--as", dest="identity", metavar="NAME",
                   help="with --secure: the identity to speak as (a name in DIR/cell.json)")
    p.add_argument("--insecure", action="store_true",
                   help="allow plain (non-TLS) endpoints off loopback; only on a network where "
                   "every host is trusted")


def http_options(p: argparse.ArgumentParser) -> None:
    """--insecure-http, for a command that serves a web page (with --secure: HTTPS and logins)."""
    p.add_argument("--insecure-http", action="store_true",
                   help="serve the web page off loopback without TLS and logins: anyone who "
                   "reaches the port may press everything (with --secure DIR the page is "
                   "HTTPS with logins from `shopfloor pki login`)")


def security(args: argparse.Namespace) -> Security:
    """The security options as given."""
    return Security(Path(args.secure) if args.secure else None, args.identity, args.insecure)


def bus_options(p: argparse.ArgumentParser, listen: bool = False,
                identity: str | None = None) -> None:
    """--bus, --listen (the daemon) or --connect (its tools), and the security options."""
    p.add_argument("--bus", metavar="FILE", help="bus config (.json5/.json/.yaml), e.g. "
                   "deploy/zenoh/client.json5 to go through `shopfloor router`")
    if listen:
        p.add_argument("--listen", metavar="ENDPOINT",
                       help=f"where the daemon listens as a peer (default {DAEMON_ENDPOINT})")
    else:
        p.add_argument("--connect", metavar="ENDPOINT",
                       help=f"the daemon's endpoint (default {DAEMON_ENDPOINT})")
    security_options(p, identity or ("daemon" if listen else "operator"))


def bus_config(args: argparse.Namespace, daemon: bool) -> BusConfig:
    """The session config: the --bus file or the daemon's peer endpoint, secured as the
    daemon (`daemon`) or the operator unless --as says otherwise."""
    sec = security(args)
    return sec.apply(_plain_config(args, daemon, sec), "daemon" if daemon else "operator")


def _plain_config(args: argparse.Namespace, daemon: bool, sec: Security) -> BusConfig:
    if args.bus:
        return BusConfig.load(args.bus, insecure=sec.insecure)
    if getattr(args, "factory", None):  # a factory's cell: a client of the cell's routers
        from runtime.factory.model import load_factory

        factory = load_factory(args.factory)
        return factory.client_config(factory.cell_of(args.cell).routers, "--factory")
    default = tls_default(DAEMON_ENDPOINT, sec.secure)
    if daemon:
        return BusConfig(mode="peer", listen=[args.listen or default], connect=[],
                         insecure=sec.insecure, source="--listen")
    return BusConfig(mode="peer", connect=[getattr(args, "connect", None) or default],
                     insecure=sec.insecure, source="--connect")


def open_bus(args: argparse.Namespace, cell: Cell) -> ZenohBus:
    """A session for one of the daemon's tools (status, watch, order)."""
    return ZenohBus.open(bus_config(args, daemon=False), cell.name)


def team_bus(args: argparse.Namespace, config: BusConfig, cell: Cell) -> Bus:
    """The bus of a team of agents in one process. `config` is the daemon's (then the team
    connects to it as peers, or to the same router) or the team's own. With --secure each
    agent gets its own session as its own identity, since access control lets a session
    speak only for its identity."""
    if config.mode != "client":
        config = dataclasses.replace(config, mode="peer", listen=[],
                                     connect=list(config.listen or config.connect or []))
    sec = security(args)
    if not sec.secure:
        return ZenohBus.open(config, cell.name)
    pki = sec.pki(cell.name)
    buses: dict[str, Bus] = {}
    try:
        for agent in cell.agents:
            buses[agent] = ZenohBus.open(config.secured(pki, agent), cell.name)
    except BaseException:
        for bus in buses.values():
            bus.close()
        raise
    return PerAgentBus(cell.name, buses)


def positive_int(text: str) -> int:
    """An option's whole number of at least 1, for argparse's `type=`: anything else exits
    2 with the usage line, as every bad option value does."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def positive_float(text: str) -> float:
    """An option's number of seconds (or metres) above 0, for argparse's `type=`."""
    return _number(text, lambda v: v > 0, "must be above 0")


def non_negative_float(text: str) -> float:
    """An option's number of at least 0 (a time scale, a delay), for argparse's `type=`."""
    return _number(text, lambda v: v >= 0, "must be at least 0")


def _number(text: str, ok: Callable[[float], bool], rule: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not ok(value):  # nan is neither above nor at least anything
        raise argparse.ArgumentTypeError(f"{rule}, got {text}")
    return value


def http_address(text: str) -> tuple[str, int]:
    """An `--http` option's HOST:PORT or PORT (host 127.0.0.1), for argparse's `type=`: a bad
    value exits 2 with the usage line. The dashboard module (starlette, uvicorn) loads only
    when the option is given."""
    try:
        from runtime.dashboard.web import parse_address

        return parse_address(text if ":" in text else f":{text}")
    except ImportError as err:
        raise argparse.ArgumentTypeError(f"the dashboard is not available: {err}") from err
    except ShopfloorError as err:  # argparse names the option already
        raise argparse.ArgumentTypeError(str(err).removeprefix("--http ")) from err
