"""`shopfloor router`: a Zenoh router for the cell's bus (no zenohd binary is needed)."""

from __future__ import annotations

import argparse
import dataclasses
import json

import zenoh

from runtime.bus.config import DEFAULT_ROUTER, BusConfig
from runtime.bus.session import open_session
from runtime.cli._common import security, security_options, tls_default
from runtime.errors import ShopfloorError
from runtime.signals import Shutdown
from runtime.systemd import Notifier


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "router", help="run a Zenoh router for the bus until SIGINT/SIGTERM",
        description="Open a Zenoh session in router mode and keep it until SIGINT or SIGTERM. "
        "Daemon and agents in client mode connect to it (deploy/zenoh/client.json5). "
        f"Listens on {DEFAULT_ROUTER} unless told otherwise; endpoints off loopback are "
        "refused unless the config file says allow_remote: true. With --secure DIR it "
        f"listens on {tls_default(DEFAULT_ROUTER, True)}, admits only certificates of the "
        "cell's CA and lets each identity say only what the cell's access control allows.",
    )
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help=f"endpoint to listen on, repeatable (default {DEFAULT_ROUTER}; "
                   "replaces the config file's)")
    p.add_argument("--config", metavar="FILE",
                   help="bus config (.json5/.json/.yaml) with mode router, e.g. "
                   "deploy/zenoh/router.json5")
    security_options(p, "router")
    p.add_argument("--json", action="store_true",
                   help="print where it listens as one JSON line")
    p.set_defaults(handler=cmd_router)


def cmd_router(args: argparse.Namespace) -> int:
    sec = security(args)
    config = BusConfig.load(args.config, insecure=sec.insecure) if args.config else None
    if config is not None and config.mode != "router":
        raise ShopfloorError(f"{args.config}: mode: must be \"router\", got {config.mode!r}")
    if config is None:
        config = BusConfig(mode="router", insecure=sec.insecure, source="--listen",
                           listen=args.listen or [tls_default(DEFAULT_ROUTER, sec.secure)])
    elif args.listen:
        config = dataclasses.replace(config, listen=args.listen)
    config = sec.apply(config, "router")
    notifier = Notifier.from_env()
    with Shutdown() as shutdown:
        session = open_session(config)
        try:
            _announce(session, config, args.json)
            notifier.ready(f"listening on {', '.join(config.listen)}")
            shutdown.wait(until=notifier.pinging())
        finally:
            notifier.stopping()
            session.close()
            notifier.close()
    return 0


def _announce(session: zenoh.Session, config: BusConfig, as_json: bool) -> None:
    ident = config.identity
    info = {"mode": "router", "zid": str(session.zid()), "listen": config.listen,
            "connect": config.connect, "identity": ident.name if ident else None,
            "cell": ident.cell if ident else None}
    if as_json:
        print(json.dumps(info), flush=True)
    else:
        print(f"shopfloor router {info['zid']} listening on {', '.join(config.listen)}"
              + (f", connected to {', '.join(config.connect)}" if config.connect else "")
              + (f"; mTLS as {ident.name}, access control for cell {ident.cell}"
                 if ident else ""), flush=True)
