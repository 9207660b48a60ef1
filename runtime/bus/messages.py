"""Message schemas: every message that crosses the bus, typed and validated on both ends.

The wire format is UTF-8 JSON with a `type` field (see docs/bus.md); closed sets such as a
status's state are enums here and plain strings on the wire.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import re
import time
import types
import typing
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, ClassVar

from runtime.cell.actions import ACTION_NAMES
from runtime.cell.ids import id_problem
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


# Limits on what a receiver decodes at all: a message bigger or deeper than this is dropped
# before any parsing (deep JSON would overflow the parser's recursion). The size is
# configurable per bus (`max_message_bytes`); the depth is generous for every real message.
MAX_MESSAGE_BYTES = 1 << 20
MAX_DEPTH = 16
# Ids (cell, agent, action, information item) are short names; anything longer is garbage.
_ID_FIELDS = ("cell", "agent", "action_id", "item", "run")


def _names(enum: type[StrEnum]) -> tuple[str, ...]:
    return tuple(str(member) for member in enum)


# An action's id: `<run id>-v<plan version>s<step index>`, unique across runs; agents key
# their records by it, and monitors read the plan version and step back out of it.
ACTION_ID = re.compile(r"\b(?P<run>r[0-9a-f]+)-v(?P<version>\d+)s(?P<index>\d+)\b")


def action_id(run_id: str, version: int, index: int) -> str:
    """The id of step `index` of plan `version` of run `run_id` (see `ACTION_ID`)."""
    return f"{run_id}-v{version}s{index}"


def parse_action_id(aid: str) -> tuple[str, int, int]:
    """(run id, plan version, step index) of an action id; ValueError if it is none."""
    m = ACTION_ID.fullmatch(aid)
    if m is None:
        raise ValueError(f"not an action id: {aid!r}")
    return m["run"], int(m["version"]), int(m["index"])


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
                    f"{self.type}: field {f!r} must be {_hint_name(hint)}, got {_short(value)}"
                )
            if f in _ID_FIELDS and value is not None:
                _check_name(self.type, f, value)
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
        _check_depth(data)
        try:
            obj = json.loads(data, parse_constant=_no_constant, parse_float=_finite_float)
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise BusMessageError(f"not JSON: {_short(err)}") from err
        _check_text(obj)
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
    """Asks an adapter to re-send its last status for `action_id` (after a daemon restart),
    or, with `run` (and no action id), one status for every action of that run it has
    recorded, each with the step it executed (`Status.execution`): how a restarted daemon
    takes up what its own journal lost."""

    type: ClassVar[str] = "query"
    agent: str
    run: str | None = None

    def validate(self) -> None:
        if self.run is not None and self.action_id is not None:
            raise BusMessageError("query: give an action_id or a run, not both")


@dataclass(kw_only=True)
class Status(Message):
    """An adapter's report on one action. `reason` explains a failure or annotates progress;
    `learned` lists information the agent acquired, as {"item": str, "value": any};
    `evidence` is a worker's order delivery or finish (runtime.bus.evidence); `interrupted`
    marks a failure that is not the agent's: it was stopped or restarted before the action
    completed, so the action may simply be tried again."""

    type: ClassVar[str] = "status"
    agent: str
    state: ActionState
    reason: str | None = None
    progress: float | None = None
    learned: list[dict[str, Any]] = field(default_factory=list)
    evidence: dict[str, Any] | None = None
    interrupted: bool = False
    execution: dict[str, Any] | None = None  # answering a run query: action, args, agents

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
    """Periodic liveness; `busy` is the action the agent is executing, if any. `boot` is
    drawn afresh by every adapter process, so a restart shows as a new boot, whatever the
    sequence number (which starts again at 1 but may not have got past it)."""

    type: ClassVar[str] = "heartbeat"
    agent: str
    seq: int
    busy: str | None = None
    boot: str = ""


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


class ControlCommand(StrEnum):
    """What an operator may ask of a running daemon."""

    PAUSE = "pause"  # dispatch nothing new; actions in flight finish
    RESUME = "resume"
    CANCEL = "cancel"  # end the run after the actions in flight
    ORDER_ADD = "order_add"  # `goal` as in Order
    ORDER_REMOVE = "order_remove"  # `target`: the order id the daemon gave it
    AGENT_OUT = "agent_out"  # `target`: the agent taken out of service (replans without it)
    AGENT_IN = "agent_in"  # `target`: the agent back in service
    UNBAN = "unban"  # `target`: the agent whose bans are lifted (or "agent:action:place")


@dataclass(kw_only=True)
class Control(Message):
    """An operator's control of a running daemon. The daemon journals what it honours and
    answers every control with a `control` event saying whether it was applied, and why not."""

    type: ClassVar[str] = "control"
    command: ControlCommand
    target: str | None = None
    goal: list[dict[str, Any]] = field(default_factory=list)
    reason: str = ""
    by: str = ""  # who asked, for the journal (the operator's name)

    def validate(self) -> None:
        if self.command not in tuple(ControlCommand):
            raise BusMessageError(f"control: command must be one of {_names(ControlCommand)}, "
                                  f"got {self.command!r}")
        self.command = ControlCommand(self.command)
        needs_target = (ControlCommand.ORDER_REMOVE, ControlCommand.AGENT_OUT,
                        ControlCommand.AGENT_IN, ControlCommand.UNBAN)
        if (self.command in needs_target) != (self.target is not None):
            raise BusMessageError(f"control: {self.command} "
                                  f"{'needs' if self.command in needs_target else 'takes no'} target")
        if (self.command == ControlCommand.ORDER_ADD) != bool(self.goal):
            raise BusMessageError(f"control: {self.command} "
                                  f"{'needs' if self.command == ControlCommand.ORDER_ADD else 'takes no'}"
                                  " goal")
        if self.goal:
            Order(cell=self.cell, goal=self.goal)  # the same entries as an order's


@dataclass(kw_only=True)
class PlanUpdate(Message):
    """The plan being executed: its steps as JSON data, its cost and makespan."""

    type: ClassVar[str] = "plan"
    steps: list[dict[str, Any]]
    cost: float | None = None
    makespan: float | None = None


class EventKind(StrEnum):
    """What an event of the daemon's monitor stream reports (its `data` by kind: docs/bus.md)."""

    AGENT_IN = "agent_in"  # an agent back in service
    AGENT_OUT = "agent_out"  # an agent taken out of service
    BACK = "back"  # a lost agent heard again
    BAN = "ban"  # a failed (agent, action, place) banned from plans
    CONTROL = "control"  # the answer to a control, honoured or not
    DISPATCH = "dispatch"  # a step's commands leave
    DONE = "done"  # an action ended
    FAILING = "failing"  # an agent held out: the same failure too often
    FINISHED = "finished"  # the run ended
    HOLDING = "holding"  # no plan without agents that are missing
    JOURNAL_HELD = "journal_held"  # the journal cannot be written: nothing moves
    JOURNAL_OK = "journal_ok"  # the journal can be written again
    KNOWLEDGE = "knowledge"  # what an agent knows was taken up
    LATE = "late"  # a timed-out action's late result
    LOST = "lost"  # an agent silent past its grace
    PAUSED = "paused"  # nothing new is dispatched
    PLAN = "plan"  # a plan version adopted
    PROOF = "proof"  # what a background search found of a plan version
    REACHABLE = "reachable"  # an unreachable agent heard again
    REJECTED = "rejected"  # a message refused
    REPLAN = "replan"  # a replan's outcome
    RESTARTED = "restarted"  # an agent's process restarted
    RESUMED = "resumed"  # dispatching again after a pause
    UNBAN = "unban"  # bans lifted
    UNREACHABLE = "unreachable"  # an agent silent for its heartbeat timeout
    ORDER_REJECTED = "order_rejected"  # an order refused


@dataclass(kw_only=True)
class Event(Message):
    """One entry of the daemon's monitor stream: what happened (`kind`), and its data."""

    type: ClassVar[str] = "event"
    kind: EventKind
    data: dict[str, Any] = field(default_factory=dict)

    def validate(self) -> None:
        if self.kind not in tuple(EventKind):
            raise BusMessageError(f"event: kind must be one of {_names(EventKind)}, "
                                  f"got {self.kind!r}")
        self.kind = EventKind(self.kind)


@dataclass(frozen=True)
class Rejected:
    """A message a bus refused (undecodable, oversized, another cell's, or sent on another
    agent's key), for receivers that record what they refused. Never the payload itself."""

    key: str
    reason: str
    size: int
    impostor: bool = False  # it spoke for another agent than its key's: a security event


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.type: cls for cls in (Command, Query, Status, Heartbeat, Knowledge, Order, Control,
                              PlanUpdate, Event)
}


def decode(data: bytes | str, max_bytes: int = MAX_MESSAGE_BYTES) -> Message:
    """Decode any message; raises `BusMessageError`. Oversized input is refused unread."""
    if len(data) > max_bytes:
        raise BusMessageError(f"message of {len(data)} bytes is over the limit of {max_bytes}")
    return Message.from_json(data)


def shorten(text: str, limit: int) -> str:
    """`text` cut to at most `limit` characters: never a whole oversized payload in a log, an
    error message or the journal."""
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _short(value: Any, limit: int = 120) -> str:
    """A value as an error message shows it, shortened."""
    return shorten(repr(value) if not isinstance(value, BaseException) else str(value), limit)


def _check_depth(data: bytes | str) -> None:
    """Refuse nesting deeper than MAX_DEPTH in one linear pass, before the recursive parser
    sees it. Brackets inside strings do not count."""
    raw = data.encode("utf-8", "surrogatepass") if isinstance(data, str) else data
    depth, in_string, escaped = 0, False, False
    for byte in raw:
        if in_string:
            if escaped:
                escaped = False
            elif byte == 0x5C:  # backslash
                escaped = True
            elif byte == 0x22:  # quote
                in_string = False
        elif byte == 0x22:
            in_string = True
        elif byte in (0x5B, 0x7B):  # [ {
            depth += 1
            if depth > MAX_DEPTH:
                raise BusMessageError(f"message nested deeper than {MAX_DEPTH} levels")
        elif byte in (0x5D, 0x7D):
            depth -= 1


def _no_constant(name: str) -> Any:
    raise BusMessageError(f"not JSON data: {name} (NaN and infinities are refused)")


def _finite_float(text: str) -> float:
    value = float(text)
    if math.isinf(value):
        raise BusMessageError(f"number {_short(text)} is out of range")
    return value


def _check_text(value: Any) -> None:
    """Every string must be valid Unicode text: a lone surrogate (valid in JSON escapes, not
    in UTF-8) would fail later, in the journal or on a terminal."""
    stack = [value]
    while stack:
        item = stack.pop()
        if isinstance(item, str):
            try:
                item.encode("utf-8")
            except UnicodeEncodeError:
                raise BusMessageError(f"text with a lone surrogate: {_short(item)}") from None
        elif isinstance(item, dict):
            stack.extend(item.keys())
            stack.extend(item.values())
        elif isinstance(item, list):
            stack.extend(item)


def _check_name(kind: str, field_name: str, value: str) -> None:
    """Ids name one key chunk or one cell item (`runtime.cell.ids`, the rule `validate` applies)."""
    problem = id_problem(value)
    if problem:
        raise BusMessageError(f"{kind}: {field_name} {_short(value)} is not a valid name ({problem})")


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
