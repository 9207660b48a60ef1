"""Errors that the CLI turns into a clear message and a non-zero exit, never a traceback."""

from __future__ import annotations


class ShopfloorError(Exception):
    """Base class: a problem the user can act on. `exit_code` is what the CLI returns."""

    exit_code = 1


class ConfigError(ShopfloorError):
    """A bad input file (cell, arm, agent, bus): names the file, the field path and what is
    wrong."""

    exit_code = 2

    def __init__(self, file: str, field: str, problem: str) -> None:
        self.file, self.field, self.problem = file, field, problem
        super().__init__(f"{file}: {field}: {problem}" if field else f"{file}: {problem}")


class CellError(ConfigError):
    """Bad cell input."""


class PlanningError(ShopfloorError):
    """No plan, and no proof that none exists: the time limit ran out, or the planner is
    missing or failed. Planning again with more time (or a planner) may succeed. (Exit 5 is
    the execution layer's: an unsound journal.)"""

    exit_code = 6

    def __init__(self, message: str, cause: str | None = None) -> None:
        self.cause = cause
        super().__init__(message if cause is None else f"{message}: {cause}")


class NoPlanError(PlanningError):
    """Proven: no plan reaches the goal from this state; `cause` says why where it is known."""

    exit_code = 3


class NoDaemonError(ShopfloorError):
    """No daemon of the cell answers: none runs, or the one followed stopped answering
    (killed, hung, or cut off the bus) before it announced its end."""

    exit_code = 7
