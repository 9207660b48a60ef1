"""The Zenoh bus: the one place that declares key expressions, message schemas and sessions.

Everything that crosses a process boundary goes through here, so the daemon, the agent
adapters and the HMI agree on names and shapes by importing one module instead of sharing
string conventions. The wire format is documented in docs/bus.md.
"""

from __future__ import annotations

import dataclasses
import functools
import ipaddress
import json
import logging
import queue
import signal
import socket
import threading
import time
import types
import typing
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import yaml
import zenoh

from runtime.errors import ShopfloorError

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
ROOT = "shopfloor"
DEFAULT_ROUTER = "tcp/127.0.0.1:7447"

ACTIONS = ("pick", "place", "move", "assemble", "cooperate")
ROLES = ("lead", "partner")
STATES = ("accepted", "running", "progress", "succeeded", "failed", "unknown")
FINAL_STATES = ("succeeded", "failed")
MODES = ("peer", "client", "router")

# Characters with a meaning in Zenoh key expressions; an id containing one would address
# other keys than intended.
_KEY_SPECIALS = set("/*$?#")


class BusMessageError(ShopfloorError):
    """A message that cannot be decoded or encoded: callers log it and drop the message."""


class BusConfigError(ShopfloorError):
    """A bus configuration that is malformed or would leave loopback without permission."""


def check_id(kind: str, value: str) -> str:
    """Validate an id used inside a key expression, so it names exactly one key chunk."""
    if not isinstance(value, str) or not value or _KEY_SPECIALS & set(value) or " " in value:
        raise ShopfloorError(f"invalid {kind} id {value!r}: non-empty, without '/*$?#' or spaces")
    return value


class Keys:
    """Key expressions of one cell, all under `shopfloor/<cell>/`."""

    def __init__(self, cell: str) -> None:
        self.cell = check_id("cell", cell)
        self.prefix = f"{ROOT}/{cell}"

    def cmd(self, agent: str) -> str:
        """Commands and queries for one agent."""
        return f"{self.prefix}/agent/{check_id('agent', agent)}/cmd"

    def status(self, agent: str = "*") -> str:
        """Status replies of one agent (default: every agent)."""
        return f"{self.prefix}/agent/{_id_or_star(agent)}/status"

    def heartbeat(self, agent: str = "*") -> str:
        """Liveness of one agent (default: every agent)."""
        return f"{self.prefix}/agent/{_id_or_star(agent)}/heartbeat"

    def knowledge(self, agent: str = "*") -> str:
        """Information-level updates of one agent (default: every agent)."""
        return f"{self.prefix}/knowledge/{_id_or_star(agent)}"

    def plan(self) -> str:
        """The current plan and schedule."""
        return f"{self.prefix}/plan"

    def events(self) -> str:
        """The daemon's monitor stream."""
        return f"{self.prefix}/events"

    def state(self) -> str:
        """The queryable that answers the daemon's current state."""
        return f"{self.prefix}/state"

    def order(self) -> str:
        """New goals submitted at run time."""
        return f"{self.prefix}/order"

    def all_status(self) -> str:
        """Every agent's statuses: what the dispatcher follows."""
        return self.status("*")

    def all_heartbeats(self) -> str:
        """Every agent's heartbeats: how the dispatcher tells who is alive."""
        return self.heartbeat("*")

    def all_knowledge(self) -> str:
        """Every agent's knowledge updates: what triggers replanning."""
        return self.knowledge("*")

    def everything(self) -> str:
        """Every key of the cell, for monitors and recorders."""
        return f"{self.prefix}/**"


def _id_or_star(agent: str) -> str:
    return agent if agent == "*" else check_id("agent", agent)


# --------------------------------------------------------------------------- messages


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
    role: str = "lead"
    duration: float = 0.0
    timeout: float = 60.0
    details: dict[str, Any] = field(default_factory=dict)

    def validate(self) -> None:
        if self.action not in ACTIONS:
            raise BusMessageError(f"command: action must be one of {ACTIONS}, got {self.action!r}")
        if self.role not in ROLES:
            raise BusMessageError(f"command: role must be one of {ROLES}, got {self.role!r}")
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
    state: str
    reason: str | None = None
    progress: float | None = None
    learned: list[dict[str, Any]] = field(default_factory=list)

    def validate(self) -> None:
        if self.state not in STATES:
            raise BusMessageError(f"status: state must be one of {STATES}, got {self.state!r}")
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
class Plan(Message):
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
    cls.type: cls for cls in (Command, Query, Status, Heartbeat, Knowledge, Order, Plan, Event)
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


# --------------------------------------------------------------------------- sessions


@dataclass
class BusConfig:
    """Where a session listens and connects. Defaults: a client of the local router
    (`connect` left out means DEFAULT_ROUTER for a client and nothing otherwise).

    Scouting (multicast and gossip) is always off, so a session only ever talks to the
    endpoints named here; endpoints off loopback need `allow_remote: true`.
    """

    mode: str = "client"
    listen: list[str] = field(default_factory=list)
    connect: list[str] | None = None
    allow_remote: bool = False
    connect_timeout: float = 10.0
    source: str = "<defaults>"

    def __post_init__(self) -> None:
        where = self.source
        if self.mode not in MODES:
            raise BusConfigError(f"{where}: mode must be one of {MODES}, got {self.mode!r}")
        if self.connect is None:
            self.connect = [DEFAULT_ROUTER] if self.mode == "client" else []
        for name in ("listen", "connect"):
            eps = getattr(self, name)
            if not isinstance(eps, list) or not all(isinstance(e, str) for e in eps):
                raise BusConfigError(f"{where}: {name} must be a list of endpoint strings")
            for ep in eps:
                check_endpoint(ep, self.allow_remote, f"{where}: {name}")
        if self.mode == "client" and not self.connect:
            raise BusConfigError(f"{where}: a client needs at least one connect endpoint")
        if self.mode == "client" and self.listen:
            raise BusConfigError(f"{where}: a client does not listen; use mode peer or router")
        if self.mode == "router" and not self.listen:
            raise BusConfigError(f"{where}: a router needs at least one listen endpoint")
        if not self.connect_timeout > 0:
            raise BusConfigError(f"{where}: connect_timeout must be > 0 seconds")

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "<dict>") -> BusConfig:
        """Build from a mapping shaped like a Zenoh config subset (see docs/bus.md):
        `mode`, `listen`/`connect` (a list or {endpoints: [...]}), `scouting` (must stay
        off), `allow_remote`, `connect_timeout`. Unknown keys are errors, not ignored."""
        if not isinstance(data, dict):
            raise BusConfigError(f"{source}: a bus config must be a mapping")
        known = {"mode", "listen", "connect", "scouting", "allow_remote", "connect_timeout"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise BusConfigError(f"{source}: unknown key(s) {', '.join(unknown)}")
        _check_scouting_off(data.get("scouting", {}), source)
        kwargs: dict[str, Any] = {"source": source, "mode": data.get("mode", "client")}
        for name in ("listen", "connect"):
            value = data.get(name)
            if isinstance(value, dict):
                extra = sorted(set(value) - {"endpoints"})
                if extra:
                    raise BusConfigError(f"{source}: {name}: unsupported key(s) {extra}")
                value = value.get("endpoints", [])
            if value is not None:
                kwargs[name] = value
        if "allow_remote" in data:
            if not isinstance(data["allow_remote"], bool):
                raise BusConfigError(f"{source}: allow_remote must be true or false")
            kwargs["allow_remote"] = data["allow_remote"]
        if "connect_timeout" in data:
            if type(data["connect_timeout"]) not in (int, float):
                raise BusConfigError(f"{source}: connect_timeout must be a number of seconds")
            kwargs["connect_timeout"] = float(data["connect_timeout"])
        return cls(**kwargs)

    @classmethod
    def load(cls, path: str | Path) -> BusConfig:
        """Load a .json5, .json or .yaml/.yml bus config file."""
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as err:
            raise BusConfigError(f"{path}: cannot read: {err.strerror}") from err
        suffix = path.suffix.lower()
        try:
            if suffix == ".json5":
                data = _parse_json5(text)
            elif suffix == ".json":
                data = json.loads(text)
            elif suffix in (".yaml", ".yml"):
                data = yaml.safe_load(text)
            else:
                raise BusConfigError(f"{path}: use a .json5, .json or .yaml file")
        except (json.JSONDecodeError, yaml.YAMLError, zenoh.ZError) as err:
            raise BusConfigError(f"{path}: cannot parse: {err}") from err
        return cls.from_dict(data, str(path))

    def to_zenoh(self) -> zenoh.Config:
        """The Zenoh config: explicit endpoints (never Zenoh's all-interfaces default),
        scouting off."""
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        conf.insert_json5("listen/endpoints", json.dumps(self.listen))
        conf.insert_json5("connect/endpoints", json.dumps(self.connect))
        conf.insert_json5("connect/timeout_ms", json.dumps(int(self.connect_timeout * 1000)))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")
        return conf

    def describe(self) -> str:
        """One line for progress output and error messages."""
        parts = [self.mode]
        if self.listen:
            parts.append("listen " + ",".join(self.listen))
        if self.connect:
            parts.append("connect " + ",".join(self.connect))
        return " ".join(parts)


def _parse_json5(text: str) -> Any:
    """Parse JSON5 with the parser Zenoh ships: its free-form `metadata` field takes any
    JSON5 value, which we read back as plain JSON (no extra dependency)."""
    conf = zenoh.Config.from_json5("{metadata: " + text + "\n}")
    return json.loads(conf.get_json("metadata"))


def _check_scouting_off(scouting: Any, source: str) -> None:
    if not isinstance(scouting, dict):
        raise BusConfigError(f"{source}: scouting must be a mapping")
    for kind, conf in scouting.items():
        if kind not in ("multicast", "gossip") or not isinstance(conf, dict):
            raise BusConfigError(f"{source}: scouting: only multicast/gossip may be given")
        if conf.get("enabled", False) is not False or set(conf) - {"enabled"}:
            raise BusConfigError(f"{source}: scouting/{kind} must be {{enabled: false}}")


def check_endpoint(endpoint: str, allow_remote: bool, where: str = "endpoint") -> None:
    """Refuse endpoints that could leave this machine unless remote use is allowed."""
    proto, sep, rest = endpoint.partition("/")
    if not sep or not proto or not rest:
        raise BusConfigError(f"{where}: {endpoint!r} is not PROTO/ADDRESS")
    if proto.startswith("unixsock"):
        return
    address = rest.split("?", 1)[0].split("#", 1)[0]
    host, colon, port = address.rpartition(":")
    if not colon or not port.isdigit() or not host:
        raise BusConfigError(f"{where}: {endpoint!r} needs HOST:PORT")
    if allow_remote:
        return
    name = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    try:
        loopback = ipaddress.ip_address(name).is_loopback
    except ValueError:
        loopback = name == "localhost"
    if not loopback:
        raise BusConfigError(
            f"{where}: {endpoint!r} is not on loopback (127.0.0.0/8 or [::1]); "
            "set allow_remote: true for a multi-host deployment"
        )


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now (for tests, benchmarks)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def open_session(config: BusConfig) -> zenoh.Session:
    """Open a Zenoh session, turning Zenoh's errors into one clear line."""
    try:
        return zenoh.open(config.to_zenoh())
    except zenoh.ZError as err:
        hint = " (is `shopfloor router` running?)" if config.mode == "client" else ""
        raise ShopfloorError(f"cannot open bus session ({config.describe()}){hint}: {err}") from err


class Shutdown:
    """SIGINT/SIGTERM as a flag, for processes that serve the bus until told to stop.

    The handler only sets an attribute: calling `Event.set()` from a signal handler can
    deadlock, because the handler runs in the main thread, possibly while that thread
    holds the same event's lock inside `Event.wait()`.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> Shutdown:
        for sig in self.SIGNALS:
            self._previous[sig] = signal.signal(sig, self._on_signal)
        return self

    def __exit__(self, *_exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def _on_signal(self, signum: int, _frame: object) -> None:
        self.signum = signum

    def wait(self, until: Callable[[], bool] = lambda: False, period: float = 0.1) -> bool:
        """Block until a signal arrives (True) or `until()` holds (False)."""
        while self.signum is None:
            if until():
                return False
            time.sleep(period)
        return True


# --------------------------------------------------------------------------- bus


class Bus:
    """A session bound to one cell: typed publish/subscribe, an event queue, the state query.

    Callbacks run on Zenoh's threads: they must be quick and must not block on the bus.
    """

    def __init__(self, session: zenoh.Session, cell: str, *, owns_session: bool = False) -> None:
        self.keys = Keys(cell)
        self.cell = cell
        self.session = session
        self._owns_session = owns_session
        self._lock = threading.Lock()
        self._declared: list[Any] = []
        self._closed = False

    @classmethod
    def open(cls, config: BusConfig, cell: str) -> Bus:
        """Open a session for `cell` that this bus closes on `close()`."""
        Keys(cell)  # validate before opening anything
        return cls(open_session(config), cell, owns_session=True)

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        """True after `close()`: adapters stop publishing rather than raise."""
        return self._closed

    def publish(self, key: str, msg: Message) -> None:
        """Publish a message; its `cell` must be this bus's cell."""
        if msg.cell != self.cell:
            raise BusMessageError(f"message for cell {msg.cell!r} on the bus of {self.cell!r}")
        self.session.put(key, msg.to_json())

    def subscribe(self, key: str, callback: Callable[[Message], None]) -> zenoh.Subscriber:
        """Deliver every decodable message on `key` (wildcards allowed) to `callback`, as
        sent: duplicates and reordering are the receiver's to judge. Undecodable messages
        and messages of another cell are logged and dropped."""

        def on_sample(sample: zenoh.Sample) -> None:
            msg = self._decode(sample)
            if msg is None:
                return
            try:
                callback(msg)
            except Exception:  # a subscriber's bug must not kill Zenoh's thread
                log.exception("subscriber callback for %s failed", key)

        sub = self.session.declare_subscriber(key, on_sample)
        with self._lock:
            self._declared.append(sub)
        return sub

    def queue_subscribe(self, keys: Iterable[str]) -> queue.Queue[Message]:
        """One thread-safe queue fed by subscriptions on all `keys`, for a single consumer
        thread (the dispatcher's event loop)."""
        events: queue.Queue[Message] = queue.Queue()
        for key in keys:
            self.subscribe(key, events.put)
        return events

    def declare_state_queryable(self, fn: Callable[[], dict[str, Any]]) -> zenoh.Queryable:
        """Answer state queries with `fn()` as JSON; a failing `fn` answers with an error."""

        def on_query(query: zenoh.Query) -> None:
            try:
                payload = json.dumps(fn(), allow_nan=False).encode()
            except Exception as err:
                log.exception("state queryable failed")
                query.reply_err(f"{type(err).__name__}: {err}".encode())
                return
            query.reply(query.key_expr, payload)

        qbl = self.session.declare_queryable(self.keys.state(), on_query)
        with self._lock:
            self._declared.append(qbl)
        return qbl

    def query_state(self, timeout: float = 1.0) -> dict[str, Any] | None:
        """The current state from whoever answers the state query, or None if nobody does
        within `timeout` seconds (or the answer is unusable)."""
        for reply in self.session.get(self.keys.state(), timeout=timeout):
            if reply.ok is None:
                log.warning("state query error: %s", reply.err.payload.to_string())
                continue
            try:
                data = json.loads(reply.ok.payload.to_bytes())
            except (UnicodeDecodeError, json.JSONDecodeError):
                log.warning("state query: reply is not JSON")
                continue
            if isinstance(data, dict):
                return data
        return None

    def wait_for_subscriber(self, key: str, timeout: float) -> bool:
        """Wait until some remote subscriber matches `key` (declarations travel
        asynchronously); True if one did within `timeout` seconds."""
        pub = self.session.declare_publisher(key)
        try:
            deadline = time.monotonic() + timeout
            while not pub.matching_status.matching:
                if time.monotonic() >= deadline:
                    return False
                time.sleep(0.005)
            return True
        finally:
            pub.undeclare()

    def undeclare(self, entity: Any) -> None:
        """Undeclare one subscriber or queryable made by this bus."""
        with self._lock:
            if entity in self._declared:
                self._declared.remove(entity)
        entity.undeclare()

    def close(self) -> None:
        """Undeclare everything this bus declared and close its session if it owns it."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            declared, self._declared = self._declared, []
        for entity in declared:
            try:
                entity.undeclare()
            except zenoh.ZError:
                pass  # already gone with a closed session
        if self._owns_session:
            self.session.close()

    def _decode(self, sample: zenoh.Sample) -> Message | None:
        try:
            msg = decode(sample.payload.to_bytes())
        except BusMessageError as err:
            log.warning("dropped message on %s: %s", sample.key_expr, err)
            return None
        if msg.cell != self.cell:
            log.warning("dropped %s for cell %r on %s", msg.type, msg.cell, sample.key_expr)
            return None
        return msg
