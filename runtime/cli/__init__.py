"""The `shopfloor` command. Each sibling module adds its subcommands through `register`.

Subcommand modules are found by listing this package, so a new command is one new file
(modules named `_…` hold what several commands share).
Every handler returns an exit code; a `ShopfloorError` becomes a one-line message.
Every command takes `--log-format text|json` and `--log-level`; its log goes to standard
error (runtime/logs.py), its answer to standard output. `--help` lists the commands in the
order of a day's work (`ORDER`), and a `cell` argument means the same everywhere.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import pkgutil
import signal
import sys

from runtime import logs
from runtime.cli._common import log_options
from runtime.errors import ShopfloorError

# The commands as a newcomer meets them: check and plan a cell, run it, watch and steer the
# run, then the bus and its security, then the agents and the worker's side. A command
# not named here is listed after these, alphabetically.
ORDER = ("validate", "costs", "plan", "pddl", "run", "sim-agents", "status", "watch",
         "dashboard", "report", "pause", "resume", "cancel", "order", "service", "unban",
         "journal", "router", "factory", "pki", "agent", "console", "screen", "hmi", "say",
         "hear", "enroll", "capability")
CELL_HELP = ("the cell: its folder (holding cell.yaml, e.g. domains/paper_cell) or the YAML "
             "file itself")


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
    rank = {name: i for i, name in enumerate(ORDER)}
    sub._choices_actions.sort(key=lambda a: (rank.get(a.dest, len(ORDER)), a.dest))
    _explain_cell(parser)
    _add_log_options(parser)
    return parser


def _explain_cell(parser: argparse.ArgumentParser) -> None:
    """Every positional `cell` argument without a help text of its own gets `CELL_HELP`."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in {id(p): p for p in action.choices.values()}.values():
                _explain_cell(child)
        elif action.dest == "cell" and not action.option_strings and not action.help:
            action.help = CELL_HELP


def _add_log_options(parser: argparse.ArgumentParser) -> None:
    """--log-format and --log-level on every command that runs (the leaves of the tree),
    so they go after the command like its other options."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if subs:
        for child in {id(p): p for p in subs[0].choices.values()}.values():
            _add_log_options(child)
        return
    log_options(parser)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        logs.setup(*logs.choose(args.log_format, args.log_level))
        return int(args.handler(args) or 0)
    except ShopfloorError as err:
        report_error(str(err), err.exit_code)
        return err.exit_code
    except KeyboardInterrupt:
        report_error("interrupted", 130)
        return 130
    except BrokenPipeError:  # the reader left (`| head`): no error of ours, and no traceback
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + signal.SIGPIPE


def report_error(message: str, exit_code: int) -> None:
    """The one line a failing command ends with: `shopfloor: error: ...` (scripts match
    it), a JSON record with `--log-format json`, with its syslog priority in the journal."""
    text = message if exit_code == 130 else f"error: {message}"
    match logs.current_format():
        case "json":
            record = logging.LogRecord("shopfloor", logging.ERROR, "", 0, message, None, None)
            record.exit_code = exit_code
            print(logs.JsonFormatter().format(record), file=sys.stderr, flush=True)
        case "journal":
            print(f"<{logs.SYSLOG[logging.ERROR]}>shopfloor: {text}", file=sys.stderr, flush=True)
        case _:
            print(f"shopfloor: {text}", file=sys.stderr, flush=True)


if __name__ == "__main__":
    sys.exit(main())
