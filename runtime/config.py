"""Reading configuration files: cell, arm, agent and bus files share one loader and one
field reader, so every bad value is reported the same way, naming file, field and problem."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from runtime.errors import ConfigError


class _UniqueKeyLoader(yaml.SafeLoader):
    """The safe loader, refusing a key given twice in one mapping: plain YAML keeps the last
    value silently, so a cell with two `payload:` lines would plan with one of them unseen.
    Merge keys (`<<`) may still be overridden, as YAML means them to be."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        seen: dict[Any, int] = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=True)
            try:
                first = seen.get(key)
            except TypeError:  # an unhashable key: the base class reports it
                continue
            if first is not None:
                raise yaml.constructor.ConstructorError(
                    None, None, f"duplicate key {key!r} (first given at line {first})",
                    key_node.start_mark)
            seen[key] = key_node.start_mark.line + 1
        return super().construct_mapping(node, deep)


def load_yaml(path: str | Path, error: type[ConfigError] = ConfigError) -> Any:
    """The parsed YAML document at `path`. A missing file, an unreadable one, bad YAML or a
    key given twice in one mapping raises `error(file, where, problem)`, with the line where
    YAML names one."""
    file = str(path)
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        raise error(file, "(file)", "does not exist") from None
    except OSError as err:
        raise error(file, "(file)", f"cannot read: {err.strerror}") from None
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark else "(file)"
        raise error(file, where, f"not valid YAML: {getattr(err, 'problem', err)}") from None


def describe(value: Any) -> str:
    """A value as an error message shows it: its type and its text."""
    return f"{type(value).__name__} {value!r}" if value is not None else "nothing"


class FieldReader:
    """Typed access to a parsed file that reports the field path on every error.

    Each method takes the value and the path it was found at (`where`, e.g.
    `agents.robot1.payload`) and returns it checked, or raises `error(file, where, problem)`.
    """

    def __init__(self, file: str, error: type[ConfigError] = ConfigError) -> None:
        self.file = file
        self.error = error

    def fail(self, where: str, problem: str) -> ConfigError:
        return self.error(self.file, where, problem)

    def mapping(self, value: Any, where: str) -> dict:
        if not isinstance(value, dict):
            raise self.fail(where, f"expected a mapping, got {describe(value)}")
        return value

    def seq(self, value: Any, where: str) -> list:
        if not isinstance(value, list):
            raise self.fail(where, f"expected a list, got {describe(value)}")
        return value

    def get(self, data: dict, key: str, where: str, default: Any = ...) -> Any:
        if key not in data:
            if default is ...:
                raise self.fail(f"{where}.{key}" if where else key, "is missing")
            return default
        return data[key]

    def number(self, value: Any, where: str, *, minimum: float | None = None,
               maximum: float | None = None, positive: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(where, f"expected a number, got {describe(value)}")
        if math.isnan(value):
            raise self.fail(where, "is NaN")
        if positive and value <= 0:
            raise self.fail(where, f"must be positive, got {value}")
        if minimum is not None and value < minimum:
            raise self.fail(where, f"must be >= {minimum}, got {value}")
        if maximum is not None and value > maximum:
            raise self.fail(where, f"must be <= {maximum}, got {value}")
        return float(value)

    def integer(self, value: Any, where: str, *, minimum: int = 0) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(where, f"expected a whole number, got {describe(value)}")
        if value < minimum:
            raise self.fail(where, f"must be >= {minimum}, got {value}")
        return value

    def boolean(self, value: Any, where: str) -> bool:
        if not isinstance(value, bool):
            raise self.fail(where, f"expected true or false, got {describe(value)}")
        return value

    def text(self, value: Any, where: str) -> str:
        if not isinstance(value, str) or not value:
            raise self.fail(where, f"expected a name, got {describe(value)}")
        return value

    def vector(self, value: Any, where: str, size: int = 3) -> tuple[float, ...]:
        items = self.seq(value, where)
        if len(items) != size:
            shape = "[x, y, z]" if size == 3 else f"{size} numbers"
            raise self.fail(where, f"expected {shape}, got {len(items)} values")
        return tuple(self.number(v, f"{where}[{i}]") for i, v in enumerate(items))

    def ref(self, value: Any, where: str, known: dict | set, what: str) -> str:
        name = self.text(value, where)
        if name not in known:
            choices = ", ".join(sorted(known)) or "none defined"
            raise self.fail(where, f"unknown {what} '{name}' (known: {choices})")
        return name

    def only(self, data: dict, allowed: set[str] | Sequence[str], where: str) -> None:
        extra = sorted(set(data) - set(allowed))
        if extra:
            raise self.fail(f"{where}.{extra[0]}" if where else extra[0],
                            f"unknown field (allowed: {', '.join(sorted(allowed))})")
