"""Bus configuration: where a session listens and connects, checked before Zenoh sees it.

Scouting is always off and endpoints off loopback need explicit permission, so a session
only ever talks to the endpoints named here.
"""

from __future__ import annotations

import ipaddress
import json
import socket
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import zenoh

from runtime.bus.messages import MAX_MESSAGE_BYTES
from runtime.config import load_yaml
from runtime.errors import ConfigError

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"


class SessionMode(StrEnum):
    """Zenoh's session modes."""

    PEER = "peer"
    CLIENT = "client"
    ROUTER = "router"


MODES = tuple(str(m) for m in SessionMode)


class BusConfigError(ConfigError):
    """A bus configuration that is malformed or would leave loopback without permission."""

    exit_code = 1  # as before the shared ConfigError: exit 2 stays "bad cell file"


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
    max_message_bytes: int = MAX_MESSAGE_BYTES  # larger messages are dropped unread
    source: str = "<defaults>"

    def __post_init__(self) -> None:
        where = self.source
        if self.mode not in MODES:
            raise BusConfigError(where, "", f"mode must be one of {MODES}, got {self.mode!r}")
        if self.connect is None:
            self.connect = [DEFAULT_ROUTER] if self.mode == "client" else []
        for name in ("listen", "connect"):
            eps = getattr(self, name)
            if not isinstance(eps, list) or not all(isinstance(e, str) for e in eps):
                raise BusConfigError(where, "", f"{name} must be a list of endpoint strings")
            for ep in eps:
                check_endpoint(ep, self.allow_remote, f"{where}: {name}")
        if self.mode == "client" and not self.connect:
            raise BusConfigError(where, "", "a client needs at least one connect endpoint")
        if self.mode == "client" and self.listen:
            raise BusConfigError(where, "", "a client does not listen; use mode peer or router")
        if self.mode == "router" and not self.listen:
            raise BusConfigError(where, "", "a router needs at least one listen endpoint")
        if not self.connect_timeout > 0:
            raise BusConfigError(where, "", "connect_timeout must be > 0 seconds")
        if type(self.max_message_bytes) is not int or self.max_message_bytes < 1024:
            raise BusConfigError(where, "", "max_message_bytes must be a whole number >= 1024")

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "<dict>") -> BusConfig:
        """Build from a mapping shaped like a Zenoh config subset (see docs/bus.md):
        `mode`, `listen`/`connect` (a list or {endpoints: [...]}), `scouting` (must stay
        off), `allow_remote`, `connect_timeout`, `max_message_bytes`. Unknown keys are
        errors, not ignored."""
        if not isinstance(data, dict):
            raise BusConfigError(source, "", "a bus config must be a mapping")
        known = {"mode", "listen", "connect", "scouting", "allow_remote", "connect_timeout",
                 "max_message_bytes"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise BusConfigError(source, "", f"unknown key(s) {', '.join(unknown)}")
        _check_scouting_off(data.get("scouting", {}), source)
        kwargs: dict[str, Any] = {"source": source, "mode": data.get("mode", "client")}
        for name in ("listen", "connect"):
            value = data.get(name)
            if isinstance(value, dict):
                extra = sorted(set(value) - {"endpoints"})
                if extra:
                    raise BusConfigError(source, "", f"{name}: unsupported key(s) {extra}")
                value = value.get("endpoints", [])
            if value is not None:
                kwargs[name] = value
        if "allow_remote" in data:
            if not isinstance(data["allow_remote"], bool):
                raise BusConfigError(source, "", "allow_remote must be true or false")
            kwargs["allow_remote"] = data["allow_remote"]
        if "connect_timeout" in data:
            if type(data["connect_timeout"]) not in (int, float):
                raise BusConfigError(source, "", "connect_timeout must be a number of seconds")
            kwargs["connect_timeout"] = float(data["connect_timeout"])
        if "max_message_bytes" in data:
            kwargs["max_message_bytes"] = data["max_message_bytes"]
        return cls(**kwargs)

    @classmethod
    def load(cls, path: str | Path) -> BusConfig:
        """Load a .json5, .json or .yaml/.yml bus config file."""
        path = Path(path)
        suffix = path.suffix.lower()
        if suffix in (".yaml", ".yml"):
            return cls.from_dict(load_yaml(path, BusConfigError), str(path))
        if suffix not in (".json5", ".json"):
            raise BusConfigError(str(path), "(file)", "use a .json5, .json or .yaml file")
        try:
            text = path.read_text()
        except OSError as err:
            raise BusConfigError(str(path), "(file)", f"cannot read: {err.strerror}") from err
        try:
            data = _parse_json5(text) if suffix == ".json5" else json.loads(text)
        except (json.JSONDecodeError, zenoh.ZError) as err:
            raise BusConfigError(str(path), "(file)", f"cannot parse: {err}") from err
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
        raise BusConfigError(source, "", "scouting must be a mapping")
    for kind, conf in scouting.items():
        if kind not in ("multicast", "gossip") or not isinstance(conf, dict):
            raise BusConfigError(source, "", "scouting: only multicast/gossip may be given")
        if conf.get("enabled", False) is not False or set(conf) - {"enabled"}:
            raise BusConfigError(source, "", f"scouting/{kind} must be {{enabled: false}}")


def check_endpoint(endpoint: str, allow_remote: bool, where: str = "endpoint") -> None:
    """Refuse endpoints that could leave this machine unless remote use is allowed."""
    proto, sep, rest = endpoint.partition("/")
    if not sep or not proto or not rest:
        raise BusConfigError(where, "", f"{endpoint!r} is not PROTO/ADDRESS")
    if proto.startswith("unixsock"):
        return
    address = rest.split("?", 1)[0].split("#", 1)[0]
    host, colon, port = address.rpartition(":")
    if not colon or not port.isdigit() or not host:
        raise BusConfigError(where, "", f"{endpoint!r} needs HOST:PORT")
    if allow_remote:
        return
    name = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    try:
        loopback = ipaddress.ip_address(name).is_loopback
    except ValueError:
        loopback = name == "localhost"
    if not loopback:
        raise BusConfigError(
            where, "", f"{endpoint!r} is not on loopback (127.0.0.0/8 or [::1]); "
            "set allow_remote: true for a multi-host deployment"
        )


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now (for tests, benchmarks)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]
