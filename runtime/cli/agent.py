"""`shopfloor agent KIND --config FILE`: run one agent adapter as its own process."""

from __future__ import annotations

import argparse
import importlib

from agents.kinds import KINDS
from runtime import logs
from runtime.cli._common import log_options, security, security_options
from runtime.errors import ShopfloorError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "agent", help="run one agent adapter on the bus until SIGTERM",
        description="Run one agent adapter as a process: it takes commands on "
        "shopfloor/<cell>/agent/<id>/cmd, answers on .../status and heartbeats. Kinds: "
        + "; ".join(f"{k.name}, for a {k.stands_for}: {k.description} ({k.module})"
                    for k in KINDS.values())
        + ". In a cell's own team (shopfloor run --sim-agents, shopfloor sim-agents) an "
        "agent's `adapter:` in the cell file picks its kind. Arguments after the config go "
        "to the kind (try: shopfloor agent sim --config FILE --help).",
    )
    p.add_argument("kind", choices=list(KINDS), help="which adapter to run (the kinds above)")
    p.add_argument("--config", metavar="FILE",
                   help="agent YAML (required): cell, agent, bus, heartbeat_period and kind "
                   "options")
    security_options(p, "the config's agent")
    p.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    p.set_defaults(handler=cmd_agent)


def cmd_agent(args: argparse.Namespace) -> int:
    from agents.protocol import AgentConfig

    # After KIND, argparse hands everything on unparsed; --config and the security options
    # may be among it.
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--config")
    security_options(pre, "")
    log_options(pre)
    found, rest = pre.parse_known_args(args.rest)
    config = args.config or found.config
    if not config:
        raise ShopfloorError("agent: --config FILE is required")
    for name in ("secure", "identity", "insecure", "log_format", "log_level"):
        setattr(args, name, getattr(args, name) or getattr(found, name))
    logs.setup(*logs.choose(args.log_format, args.log_level))
    AgentConfig.security = security(args)  # the kind's main loads the config itself
    known = AgentConfig.load(config)  # (a bad file fails here as it would there)
    logs.bind(cell=known.cell, agent=known.agent)  # named on each of its JSON log lines
    # Import only the requested kind: franka pulls in hardware bindings the others avoid.
    try:
        module = importlib.import_module(KINDS[args.kind].module)
    except ImportError as err:
        raise ShopfloorError(f"agent kind {args.kind!r} is not available: {err}") from err
    return int(module.main(config, rest))
