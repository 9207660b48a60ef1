"""Message schemas: every message that crosses the bus, typed and validated on both ends.

The wire format is UTF-8 JSON with a `type` field (see docs/bus.md); closed sets such as a
status's state are enums here and plain strings on the wire.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
import types
import typing
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, ClassVar

from runtime.cell.actions import ACTION_NAMES
from runtime.errors import ShopfloorError

SCHEMA_VERSION = 1


class ActionState(StrEnum):
    """What an agent reports about one action."""

    ACCEPTED = "accepted"
    RUNNING = "running"
    PROGRESS = "progress"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    UNKNOWN = "unknown"


class Role(StrEnum):
    """An agent's part in a command: the lead acts, a partner (a guide) helps."""

    LEAD = "lead"
    PARTNER = "partner"


FINAL_STATES = (ActionState.SUCCEEDED, ActionState.FAILED)


def _names(enum: type[StrEnum]) -> tuple[str, ...]:
    return tuple(str(member) for member in enum)

class BusMessageError(ShopfloorError):
    """A message that cannot be decoded or encoded: callers log it and drop the message."""


@dataclass(kw_only=True)
class Message:
    """Fields every message carries. Subclasses set `type` and add their own fields."""

    type: ClassVar[str] = ""
    cell: str
    action_id: str | None = None
    plan_version: int | None = None
    stamp: float = field(default_factory=time.time)
    schema: int = SCHEMA_VERSION

    def __post_init__(self) -> None:
        for f, hint in _hints(type(self)).items():
            value = getattr(self, f)
            if not _conforms(value, hint):
                raise BusMessageError(
                    f"{self.type}: field {f!r} must be {_hint_name(hint)}, got {value!r}"
                )
            if type(value) is int and (hint is float or float in typing.get_args(hint)):
                setattr(self, f, float(value))  # JSON writes 2.0 as 2
        if self.schema != SCHEMA_VERSION:
            raise BusMessageError(
                f"{self.type}: schema version {self.schema} not supported "
                f"(this build speaks {SCHEMA_VERSION})"
            )
        self.validate()

    def validate(self) -> None:
        """Checks beyond field types; subclasses override."""

    def to_dict(self) -> dict[str, Any]:
        """The message as JSON data, `type` first (the wire form before encoding)."""
        data = {"type": self.type}
        data.update({f.name: getattr(self, f.name) for f in dataclasses.fields(self)})
        return data

    def to_json(self) -> bytes:
        """Encode as UTF-8 JSON. Values must be JSON data (no NaN, no objects)."""
        try:
            return json.dumps(self.to_dict(), separators=(",", ":"), allow_nan=False).encode()
        except (TypeError, ValueError) as err:
            raise BusMessageError(f"{self.type}: cannot encode: {err}") from err

    @classmethod
    def from_json(cls, data: bytes | str) -> Message:
        """Decode bytes into a message. On `Message` any type is accepted, on a subclass
        only that type; anything malformed raises `BusMessageError`."""
        try:
            obj = json.loads(data)
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise BusMessageError(f"not JSON: {err}") from err
        if not isinstance(obj, dict):
            raise BusMessageError(f"message must be a JSON object, got {type(obj).__name__}")
        kind = obj.pop("type", None)
        target = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
        if target is None:
            raise BusMessageError(f"unknown message type {kind!r}")
        if cls is not Message and target is not cls:
            raise BusMessageError(f"expected a {cls.type!r} message, got {kind!r}")
        if "schema" in obj and obj["schema"] != SCHEMA_VERSION:
            raise BusMessageError(
                f"{kind}: schema version {obj['schema']!r} not supported "
                f"(this build speaks {SCHEMA_VERSION})"
            )
        names = [f.name for f in dataclasses.fields(target)]
        missing = [n for n in names if n not in obj]
        if missing:
            raise BusMessageError(f"{kind}: missing field(s) {', '.join(missing)}")
        unknown = sorted(set(obj) - set(names))
        if unknown:
            raise BusMessageError(f"{kind}: unknown field(s) {', '.join(unknown)}")
        return target(**obj)


@dataclass(kw_only=True)
class Command(Message):
    """An action for one agent; every participant of a cooperation gets its own command."""

    type: ClassVar[str] = "command"
    agent: str
    action: str
    args: list[str] = field(default_factory=list)
    agents: list[str] = field(default_factory=list)
    role: Role = Role.LEAD
    duration: float = 0.0
    timeout: float = 60.0
    details: dict[str, Any] = field(default_factory=dict)

    def validate(self) -> None:
        if self.action not in ACTION_NAMES:
            raise BusMessageError(f"command: action must be one of {ACTION_NAMES}, got {self.action!r}")
        if self.role not in tuple(Role):
            raise BusMessageError(f"command: role must be one of {_names(Role)}, got {self.role!r}")
        self.role = Role(self.role)
        if not self.agents:
            self.agents = [self.agent]
        if self.agent not in self.agents:
            raise BusMessageError(f"command: agent {self.agent!r} not among agents {self.agents}")
        if self.duration < 0 or self.timeout <= 0:
            raise BusMessageError("command: duration must be >= 0 and timeout > 0")


@dataclass(kw_only=True)
class Query(Message):
    """Asks an adapter to re-send its last status for `action_id` (after a daemon restart)."""

    type: ClassVar[str] = "query"
    agent: str


@dataclass(kw_only=True)
class Status(Message):
    """An adapter's report on one action. `reason` explains a failure or annotates progress;
    `learned` lists information the agent acquired, as {"item": str, "value": any}."""

    type: ClassVar[str] = "status"
    agent: str
    state: ActionState
    reason: str | None = None
    progress: float | None = None
    learned: list[dict[str, Any]] = field(default_factory=list)

    def validate(self) -> None:
        if self.state not in tuple(ActionState):
            raise BusMessageError(f"status: state must be one of {_names(ActionState)}, "
                                  f"got {self.state!r}")
        self.state = ActionState(self.state)
        if self.progress is not None and not 0.0 <= self.progress <= 1.0:
            raise BusMessageError(f"status: progress must be in [0, 1], got {self.progress}")
        for entry in self.learned:
            if not isinstance(entry.get("item"), str) or "value" not in entry:
                raise BusMessageError(f"status: learned entries need 'item' and 'value': {entry}")

    @property
    def final(self) -> bool:
        """True for succeeded/failed: nothing more will come for this action."""
        return self.state in FINAL_STATES


@dataclass(kw_only=True)
class Heartbeat(Message):
    """Periodic liveness; `busy` is the action the agent is executing, if any."""

    type: ClassVar[str] = "heartbeat"
    agent: str
    seq: int
    busy: str | None = None


@dataclass(kw_only=True)
class Knowledge(Message):
    """A change in what an agent knows (the paper's information level I_k)."""

    type: ClassVar[str] = "knowledge"
    agent: str
    item: str
    known: bool
    value: Any = None
    source: str


@dataclass(kw_only=True)
class Order(Message):
    """New goals at run time: each {"kind": part kind, "at": location, "count": n}."""

    type: ClassVar[str] = "order"
    goal: list[dict[str, Any]]

    def validate(self) -> None:
        for g in self.goal:
            ok = (
                isinstance(g.get("kind"), str)
                and isinstance(g.get("at"), str)
                and type(g.get("count")) is int
                and g["count"] >= 0
                and set(g) == {"kind", "at", "count"}
            )
            if not ok:
                raise BusMessageError(f"order: goal entries are {{kind, at, count>=0}}, got {g}")


@dataclass(kw_only=True)
class PlanUpdate(Message):
    """The plan being executed: its steps as JSON data, its cost and makespan."""

    type: ClassVar[str] = "plan"
    steps: list[dict[str, Any]]
    cost: float | None = None
    makespan: float | None = None


@dataclass(kw_only=True)
class Event(Message):
    """One entry of the daemon's monitor stream."""

    type: ClassVar[str] = "event"
    kind: str
    data: dict[str, Any] = field(default_factory=dict)


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.type: cls for cls in (Command, Query, Status, Heartbeat, Knowledge, Order, PlanUpdate, Event)
}


def decode(data: bytes | str) -> Message:
    """Decode any message; raises `BusMessageError`."""
    return Message.from_json(data)


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    names = {f.name for f in dataclasses.fields(cls)}
    return {k: v for k, v in typing.get_type_hints(cls).items() if k in names}


def _conforms(value: Any, hint: Any) -> bool:
    """A small structural check of JSON data against a field annotation."""
    if hint is Any:
        return True
    origin = typing.get_origin(hint)
    if origin in (types.UnionType, typing.Union):
        return any(_conforms(value, h) for h in typing.get_args(hint))
    if hint is type(None):
        return value is None
    if hint is float:
        return type(value) in (int, float)
    if hint in (int, str, bool):
        return type(value) is hint
    if isinstance(hint, type) and issubclass(hint, StrEnum):
        return isinstance(value, str)  # membership is the message's own validate()
    if origin is list:
        (item,) = typing.get_args(hint)
        return isinstance(value, list) and all(_conforms(v, item) for v in value)
    if origin is dict:
        key, val = typing.get_args(hint)
        return isinstance(value, dict) and all(
            _conforms(k, key) and _conforms(v, val) for k, v in value.items()
        )
    raise TypeError(f"unsupported annotation {hint!r}")


def _hint_name(hint: Any) -> str:
    return getattr(hint, "__name__", None) or str(hint).replace("typing.", "")
