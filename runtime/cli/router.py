"""`shopfloor router`: a Zenoh router for the cell's bus (no zenohd binary is needed)."""

from __future__ import annotations

import argparse
import dataclasses
import json

import zenoh

from runtime.bus.config import DEFAULT_ROUTER, BusConfig
from runtime.bus.session import open_session
from runtime.errors import ShopfloorError
from runtime.signals import Shutdown


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "router", help="run a Zenoh router for the bus until SIGINT/SIGTERM",
        description="Open a Zenoh session in router mode and keep it until SIGINT or SIGTERM. "
        "Daemon and agents in client mode connect to it (deploy/zenoh/client.json5). "
        f"Listens on {DEFAULT_ROUTER} unless told otherwise; endpoints off loopback are "
        "refused unless the config file says allow_remote: true.",
    )
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help=f"endpoint to listen on, repeatable (default {DEFAULT_ROUTER}; "
                   "replaces the config file's)")
    p.add_argument("--config", metavar="FILE",
                   help="bus config (.json5/.json/.yaml) with mode router, e.g. "
                   "deploy/zenoh/router.json5")
    p.add_argument("--json", action="store_true",
                   help="print where it listens as one JSON line")
    p.set_defaults(handler=cmd_router)


def cmd_router(args: argparse.Namespace) -> int:
    config = BusConfig.load(args.config) if args.config else None
    if config is not None and config.mode != "router":
        raise ShopfloorError(f"{args.config}: mode: must be \"router\", got {config.mode!r}")
    if config is None:
        config = BusConfig(mode="router", listen=args.listen or [DEFAULT_ROUTER],
                           source="--listen")
    elif args.listen:
        config = dataclasses.replace(config, listen=args.listen)
    with Shutdown() as shutdown:
        session = open_session(config)
        try:
            _announce(session, config, args.json)
            shutdown.wait()
        finally:
            session.close()
    return 0


def _announce(session: zenoh.Session, config: BusConfig, as_json: bool) -> None:
    info = {"mode": "router", "zid": str(session.zid()), "listen": config.listen,
            "connect": config.connect}
    if as_json:
        print(json.dumps(info), flush=True)
    else:
        print(f"shopfloor router {info['zid']} listening on {', '.join(config.listen)}"
              + (f", connected to {', '.join(config.connect)}" if config.connect else ""),
              flush=True)
