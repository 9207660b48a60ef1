"""`shopfloor pki init | issue | login | acl`: the cell's certificate authority, identities
and the logins to its web pages."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from cryptography import x509

from runtime.bus.access import cell_access_control
from runtime.bus.pki import (
    DAYS,
    HTTP_ROLES,
    LOGINS,
    CellPki,
    Identity,
    Role,
    init_factory_pki,
    init_pki,
    issue_login,
)
from runtime.cell.loader import load_cell

_ADDRESSES = ("extra addresses others reach this identity at, for a listener off loopback "
              "(127.0.0.1, ::1 and localhost are always in)")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "pki", help="make the cell's certificates: a CA and one identity per process",
        description="A secure bus (--secure DIR on every command) needs one certificate "
        "authority per cell and one certificate + key per identity: daemon (commands, plan, "
        "events, the state answer), operator (orders; reads state and events), router "
        "(routes, speaks for nobody) and one per agent of the cell (its own status, "
        "heartbeat and knowledge; a worker's HMI speaks as the worker's agent). A "
        "certificate's common name is its identity's name; access control matches on it.")
    psub = p.add_subparsers(dest="verb", required=True, metavar="VERB")

    init = psub.add_parser(
        "init", help="create the cell CA and every identity of a cell",
        description="Create DIR (new or empty, mode 0700) with ca.pem and ca.key (the cell "
        "CA), cell.json (cell and identities) and NAME.pem + NAME.key (0600) for daemon, "
        "operator, router and each agent of CELL. Keep ca.key off the cell's hosts: copy "
        "each host only ca.pem, cell.json and its own identities.")
    init.add_argument("cell", help="the cell directory or its cell.yaml; or a factory (its "
                      "factory.yaml or folder): one factory CA and a folder per cell (common "
                      "names <cell>.<name>), one for the coordinator and one for the routers, "
                      "each with the factory's access control (docs/factory.md)")
    init.add_argument("--out", required=True, metavar="DIR", help="folder to create")
    _issue_options(init)
    init.set_defaults(handler=cmd_init)

    issue = psub.add_parser(
        "issue", help="add (or --renew) one identity",
        description="Issue a new key and certificate for NAME with the CA in DIR and record "
        "it in DIR/cell.json; --renew replaces an existing one (certificate rotation: restart "
        "the process that uses it). Routers and daemons that load the folder pick a new "
        "agent up when they restart.")
    issue.add_argument("name", help="identity name, also the certificate's common name")
    issue.add_argument("--dir", required=True, metavar="DIR", help="folder from `pki init`")
    issue.add_argument("--role", choices=[str(r) for r in Role], default=str(Role.AGENT),
                       help="what the identity may do (default agent; daemon, operator and "
                       "router are issued by init)")
    issue.add_argument("--renew", action="store_true",
                       help="replace the key and certificate of an existing identity")
    _issue_options(issue)
    issue.set_defaults(handler=cmd_issue)

    login = psub.add_parser(
        "login", help="add (or replace) a person's login to the dashboard or a worker screen",
        description="Make a login token for NAME with ROLE and keep only its argon2 hash in "
        f"DIR/{LOGINS}; the token is printed once. Roles: viewer (reads the dashboard), "
        "operator (also sends controls: pause, resume, cancel, orders, agents out of "
        "service), worker (answers the orders on the worker screen of the same name: NAME "
        "must be the worker's agent identity). Servers started with --secure DIR load the "
        "logins at start. To pair a worker's tablet, open the printed pairing link on it "
        "once (--url: the screen's address).")
    login.add_argument("name", help="the person's login name (a worker: their agent's name)")
    login.add_argument("--dir", required=True, metavar="DIR", help="folder from `pki init`")
    login.add_argument("--role", choices=HTTP_ROLES, default="viewer",
                       help="what the login may do (default viewer)")
    login.add_argument("--url", metavar="URL",
                       help="the page's address (https://HOST:PORT): print a pairing link "
                       "that logs the device in when opened")
    login.add_argument("--json", action="store_true", help="print the result as JSON")
    login.set_defaults(handler=cmd_login)

    acl = psub.add_parser(
        "acl", help="print the access control the cell's sessions use",
        description="Print the Zenoh access_control block generated from DIR/cell.json (the "
        "same one every --secure session loads), as JSON.")
    acl.add_argument("dir", metavar="DIR")
    acl.set_defaults(handler=cmd_acl)


def _issue_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ip", action="append", default=[], metavar="ADDRESS",
                   help=f"IP address, repeatable: {_ADDRESSES}; with init, for daemon and router")
    p.add_argument("--dns", action="append", default=[], metavar="NAME",
                   help="host name, repeatable, like --ip")
    p.add_argument("--days", type=int, default=DAYS,
                   help=f"certificate lifetime in days (default {DAYS})")
    p.add_argument("--json", action="store_true", help="print the result as JSON")


def cmd_init(args: argparse.Namespace) -> int:
    from runtime.factory.model import is_factory

    if is_factory(args.cell):  # one factory CA, a folder per cell, coordinator and routers
        return _init_factory(args)
    cell = load_cell(args.cell)
    pki = init_pki(cell.name, list(cell.agents), args.out, ips=args.ip, dns=args.dns,
                   days=args.days)
    _print(pki, [pki.identity(n) for n in pki.identities], args.json)
    return 0


def _init_factory(args: argparse.Namespace) -> int:
    from runtime.cli.factory import cell_identities, factory_acl
    from runtime.factory.model import load_factory

    factory = load_factory(args.cell)
    agents = {cell: [n for n, r in ids.items() if r is Role.AGENT]
              for cell, ids in cell_identities(factory).items()}
    folders = init_factory_pki(factory.name, agents, factory.routers, args.out,
                               factory_acl(factory), ips=args.ip, dns=args.dns, days=args.days)
    for pki in folders.values():
        _print(pki, [pki.identity(n) for n in pki.identities], args.json)
    return 0


def cmd_issue(args: argparse.Namespace) -> int:
    pki = CellPki.load(args.dir)
    ident = pki.issue(args.name, Role(args.role), ips=args.ip, dns=args.dns, days=args.days,
                      renew=args.renew)
    _print(pki, [ident], args.json)
    return 0


def cmd_login(args: argparse.Namespace) -> int:
    pki = CellPki.load(args.dir)
    token = issue_login(pki, args.name, args.role)
    # the fragment (after #) stays in the browser: it is never sent to the server or logged
    link = f"{args.url.rstrip('/')}/login#{args.name}:{token}" if args.url else None
    if args.json:
        print(json.dumps({"name": args.name, "role": args.role, "token": token,
                          "pairing_link": link}))
        return 0
    print(f"{args.name} ({args.role}): token {token}")
    print(f"  shown once; {pki.directory / LOGINS} keeps only its hash. Restart the "
          "servers that use the folder to take it up.")
    if link:
        print(f"  pairing link (open it once on the device): {link}")
    return 0


def cmd_acl(args: argparse.Namespace) -> int:
    pki = CellPki.load(args.dir)
    print(json.dumps(cell_access_control(pki.cell, pki.identities), indent=2))
    return 0


def _print(pki: CellPki, idents: list[Identity], as_json: bool) -> None:
    rows = [_describe(i) for i in idents]
    if as_json:
        print(json.dumps({"cell": pki.cell, "dir": str(pki.directory), "ca": str(pki.ca_cert),
                          "identities": rows}, indent=2))
        return
    print(f"cell {pki.cell}: CA {pki.ca_cert}")
    for r in rows:
        print(f"  {r['name']:<12} {r['role']:<9} {r['cert']}  (key {r['key']}, "
              f"until {r['not_after'][:10]}; {', '.join(r['addresses'])})")


def _describe(ident: Identity) -> dict:
    cert = x509.load_pem_x509_certificate(Path(ident.cert).read_bytes())
    sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    return {"name": ident.name, "role": str(ident.role), "cert": str(ident.cert),
            "key": str(ident.key), "not_after": cert.not_valid_after_utc.isoformat(),
            "addresses": [str(n.value) for n in sans]}
