"""`shopfloor screen`: the worker's orders on a browser screen, as a human agent process."""

from __future__ import annotations

import argparse
import logging

from runtime.cli._common import http_address, http_options, security, security_options


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "screen", help="run the worker's browser screen as a human agent (no audio)",
        description="Run a human agent proxy on the bus whose orders appear on a web page: "
        "the one current order in large text, with Finish, Problem and Repeat buttons; "
        "nothing else (no log lines) is shown on it. Open the printed address on the "
        "worker's tablet or screen. The YAML config holds cell, agent, bus and "
        "heartbeat_period, like `shopfloor console` and `shopfloor agent human`.")
    p.add_argument("--config", required=True, metavar="FILE", help="agent config (YAML)")
    p.add_argument("--templates", metavar="FILE", default=None,
                   help="YAML order templates overriding the defaults")
    p.add_argument("--http", default=("127.0.0.1", 8090), type=http_address, metavar="HOST:PORT",
                   help="where to serve the screen (default 127.0.0.1:8090; port 0 picks one)")
    security_options(p, "the config's agent (the worker)")
    http_options(p)
    p.set_defaults(handler=cmd_screen)


def cmd_screen(args: argparse.Namespace) -> int:
    from agents.human import serve_worker, worker_journal
    from agents.protocol import AgentConfig
    from hmi.phrasing import Phrasebook
    from hmi.screen import ScreenResponder
    from runtime.dashboard.auth import http_security

    host, port = args.http
    config = AgentConfig.load(args.config, security(args))
    journal = worker_journal(config)
    guard, tls = http_security(host, "--http", args.secure, config.agent,
                               insecure_http=args.insecure_http)
    responder = ScreenResponder(Phrasebook(args.templates), host=host, port=port,
                                agent=config.agent, guard=guard, tls=tls)
    try:
        print(f"shopfloor screen {config.agent}: {responder.url}", flush=True)
        guard.announce(logging.getLogger("screen"), responder.url)
        return serve_worker(config, responder, journal, "screen")
    finally:
        responder.close()
