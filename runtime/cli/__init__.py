"""The `shopfloor` command. Each sibling module adds its subcommands through `register`.

Subcommand modules are found by listing this package, so a new command is one new file
(modules named `_…` hold what several commands share).
Every handler returns an exit code; a `ShopfloorError` becomes a one-line message.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from runtime.errors import ShopfloorError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="shopfloor",
        description="Plan and run collaborative work in a human-robot manufacturing cell.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        importlib.import_module(f"{__name__}.{info.name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except ShopfloorError as err:
        print(f"shopfloor: error: {err}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        print("shopfloor: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
