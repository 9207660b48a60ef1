"""Bus configuration: where a session listens and connects, checked before Zenoh sees it.

Scouting is always off and endpoints off loopback need explicit permission, so a session
only ever talks to the endpoints named here. Off loopback a link must also be TLS (mutual
TLS for a listener) unless the config says `insecure`. `Security` turns a config into a
secure one: mutual TLS with one of the cell's identities and the cell's access control.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import json
import socket
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import zenoh

from runtime.bus.access import cell_access_control, check_access_control
from runtime.bus.messages import MAX_MESSAGE_BYTES
from runtime.bus.pki import CellPki, Identity, stored_access_control
from runtime.config import load_yaml
from runtime.errors import ConfigError

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
# Zenoh's transport/link/tls options that a bus config may set; paths are file names.
TLS_FILES = ("root_ca_certificate", "listen_private_key", "listen_certificate",
             "connect_private_key", "connect_certificate")
TLS_FLAGS = ("enable_mtls", "verify_name_on_connect", "close_link_on_expiration")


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
    endpoints named here; endpoints off loopback need `allow_remote: true` and, unless
    `insecure`, TLS. `tls` holds Zenoh's transport/link/tls options, `access_control` Zenoh's
    block; `identity` is set by `secured` (the state answer is then signed or verified).
    """

    mode: str = "client"
    listen: list[str] = field(default_factory=list)
    connect: list[str] | None = None
    allow_remote: bool = False
    connect_timeout: float = 10.0
    max_message_bytes: int = MAX_MESSAGE_BYTES  # larger messages are dropped unread
    insecure: bool = False
    tls: dict[str, Any] | None = None
    access_control: dict[str, Any] | None = None
    identity: Identity | None = None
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
                check_endpoint(ep, self.allow_remote, f"{where}: {name}", self.insecure)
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
    def from_dict(cls, data: dict[str, Any], source: str = "<dict>", *,
                  insecure: bool = False, base: Path | None = None) -> BusConfig:
        """Build from a mapping shaped like a Zenoh config subset (see docs/bus.md):
        `mode`, `listen`/`connect` (a list or {endpoints: [...]}), `scouting` (must stay
        off), `transport: {link: {tls: {...}}}`, `access_control`, `allow_remote`,
        `insecure`, `connect_timeout`, `max_message_bytes`. Unknown keys are errors, not
        ignored. `insecure` (the command line's `--insecure`) overrides the file's; relative
        certificate paths are taken from `base` (the file's folder)."""
        if not isinstance(data, dict):
            raise BusConfigError(source, "", "a bus config must be a mapping")
        known = {"mode", "listen", "connect", "scouting", "allow_remote", "connect_timeout",
                 "max_message_bytes", "insecure", "transport", "access_control"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise BusConfigError(source, "", f"unknown key(s) {', '.join(unknown)}")
        _check_scouting_off(data.get("scouting", {}), source)
        kwargs: dict[str, Any] = {"source": source, "mode": data.get("mode", "client")}
        if "transport" in data:
            kwargs["tls"] = _tls_block(data["transport"], source, base or Path.cwd())
        if "access_control" in data:
            kwargs["access_control"] = check_access_control(data["access_control"], source,
                                                            BusConfigError)
        for name in ("listen", "connect"):
            value = data.get(name)
            if isinstance(value, dict):
                extra = sorted(set(value) - {"endpoints"})
                if extra:
                    raise BusConfigError(source, "", f"{name}: unsupported key(s) {extra}")
                value = value.get("endpoints", [])
            if value is not None:
                kwargs[name] = value
        for flag in ("allow_remote", "insecure"):
            if flag in data:
                if not isinstance(data[flag], bool):
                    raise BusConfigError(source, flag, "must be true or false")
                kwargs[flag] = data[flag]
        if insecure:
            kwargs["insecure"] = True
        if "connect_timeout" in data:
            if type(data["connect_timeout"]) not in (int, float):
                raise BusConfigError(source, "", "connect_timeout must be a number of seconds")
            kwargs["connect_timeout"] = float(data["connect_timeout"])
        if "max_message_bytes" in data:
            kwargs["max_message_bytes"] = data["max_message_bytes"]
        return cls(**kwargs)

    @classmethod
    def load(cls, path: str | Path, *, insecure: bool = False) -> BusConfig:
        """Load a .json5, .json or .yaml/.yml bus config file (`insecure`: see from_dict)."""
        path = Path(path)
        suffix = path.suffix.lower()
        if suffix in (".yaml", ".yml"):
            return cls.from_dict(load_yaml(path, BusConfigError), str(path), insecure=insecure,
                                 base=path.parent)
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
        return cls.from_dict(data, str(path), insecure=insecure, base=path.parent)

    def secured(self, pki: CellPki, name: str) -> BusConfig:
        """This config with mutual TLS as identity `name` of `pki` and the cell's access
        control: every endpoint must be `tls/`, every peer must show a certificate of the
        cell CA, and each may say only what its role allows (runtime/bus/access.py)."""
        plain = [ep for ep in [*self.listen, *(self.connect or [])] if not _is_tls(ep)]
        if plain:
            raise BusConfigError(self.source, "", f"{', '.join(plain)}: a secure session "
                                 "uses only tls/ endpoints, e.g. tls/127.0.0.1:7447")
        ident = pki.identity(name)
        tls = {"root_ca_certificate": str(ident.ca), "enable_mtls": True,
               "verify_name_on_connect": True,
               "listen_private_key": str(ident.key), "listen_certificate": str(ident.cert),
               "connect_private_key": str(ident.key), "connect_certificate": str(ident.cert)}
        # A factory's folders carry the whole factory's access control (runtime/bus/pki.py).
        acl = stored_access_control(pki.directory) or cell_access_control(pki.cell,
                                                                           pki.identities)
        return dataclasses.replace(self, tls=tls, identity=ident, access_control=acl)

    def to_zenoh(self) -> zenoh.Config:
        """The Zenoh config: explicit endpoints (never Zenoh's all-interfaces default),
        scouting off, the TLS options and access control if any."""
        self._check_tls()
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        conf.insert_json5("listen/endpoints", json.dumps(self.listen))
        conf.insert_json5("connect/endpoints", json.dumps(self.connect))
        conf.insert_json5("connect/timeout_ms", json.dumps(int(self.connect_timeout * 1000)))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")
        if self.tls is not None:
            conf.insert_json5("transport/link/tls", json.dumps(self.tls))
        if self.access_control is not None:
            conf.insert_json5("access_control", json.dumps(self.access_control))
        return conf

    def _check_tls(self) -> None:
        """TLS endpoints need their certificates; a TLS listener off loopback needs mutual
        TLS (else anyone may connect) unless insecure. Checked when the session opens, since
        a file may name tls/ endpoints and leave the certificates to `--secure`."""
        where, tls = self.source, self.tls or {}
        need = []
        if any(_is_tls(ep) for ep in self.connect or []):
            need.append("root_ca_certificate")
        if any(_is_tls(ep) for ep in self.listen):
            need += ["listen_certificate", "listen_private_key"]
        missing = [k for k in need if not tls.get(k)]
        if missing:
            raise BusConfigError(where, "transport.link.tls", f"tls/ endpoints need "
                                 f"{', '.join(missing)} (or give --secure DIR)")
        remote = [ep for ep in self.listen if _is_tls(ep) and not _on_loopback(ep)]
        if remote and not tls.get("enable_mtls") and not self.insecure:
            raise BusConfigError(where, "transport.link.tls.enable_mtls", f"{remote[0]!r} "
                                 "listens off loopback: it must be true (or insecure: true)")

    def describe(self) -> str:
        """One line for progress output and error messages."""
        parts = [self.mode]
        if self.identity is not None:
            parts.append(f"as {self.identity.name} (mTLS)")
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


def check_endpoint(endpoint: str, allow_remote: bool, where: str = "endpoint",
                   insecure: bool = False) -> None:
    """Refuse endpoints that could leave this machine unless remote use is allowed, and off
    loopback anything but TLS unless `insecure`."""
    proto, sep, rest = endpoint.partition("/")
    if not sep or not proto or not rest:
        raise BusConfigError(where, "", f"{endpoint!r} is not PROTO/ADDRESS")
    if proto.startswith("unixsock"):
        return
    host, colon, port = _address(endpoint).rpartition(":")
    if not colon or not port.isdigit() or not host:
        raise BusConfigError(where, "", f"{endpoint!r} needs HOST:PORT")
    if _on_loopback(endpoint):
        return
    if not allow_remote:
        raise BusConfigError(
            where, "", f"{endpoint!r} is not on loopback (127.0.0.0/8 or [::1]); "
            "set allow_remote: true for a multi-host deployment"
        )
    if proto != "tls" and not insecure:
        raise BusConfigError(
            where, "", f"{endpoint!r} leaves this host without TLS: use tls/ with the "
            "cell's certificates (--secure DIR), or --insecure on a network you trust"
        )


def _address(endpoint: str) -> str:
    return endpoint.partition("/")[2].split("?", 1)[0].split("#", 1)[0]


def _on_loopback(endpoint: str) -> bool:
    if endpoint.startswith("unixsock"):
        return True
    host = _address(endpoint).rpartition(":")[0]
    name = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return name == "localhost"


def _is_tls(endpoint: str) -> bool:
    return endpoint.startswith("tls/")


def _tls_block(transport: Any, source: str, base: Path) -> dict[str, Any]:
    """`transport: {link: {tls: {...}}}` -> the TLS options, paths made absolute and checked
    to exist (Zenoh would only say that the handshake failed)."""
    link = transport.get("link") if isinstance(transport, dict) else None
    if not isinstance(transport, dict) or set(transport) != {"link"} or \
            not isinstance(link, dict) or set(link) != {"tls"}:
        raise BusConfigError(source, "transport", "only transport: {link: {tls: {...}}} may "
                             "be given")
    tls = link["tls"]
    if not isinstance(tls, dict):
        raise BusConfigError(source, "transport.link.tls", "must be a mapping")
    out: dict[str, Any] = {}
    for key, value in tls.items():
        at = f"transport.link.tls.{key}"
        if key in TLS_FLAGS:
            if not isinstance(value, bool):
                raise BusConfigError(source, at, "must be true or false")
            out[key] = value
        elif key in TLS_FILES:
            if not isinstance(value, str) or not value:
                raise BusConfigError(source, at, "must be a file name")
            path = base / value
            if not path.is_file():
                raise BusConfigError(source, at, f"no such file: {path}")
            out[key] = str(path.resolve())
        else:
            raise BusConfigError(source, at, f"unknown option (known: "
                                 f"{', '.join(TLS_FILES + TLS_FLAGS)})")
    return out


@dataclass(frozen=True)
class Security:
    """How a process secures its sessions, as the command line said: `--secure DIR` (a
    folder `shopfloor pki init` wrote), `--as NAME` (else the role's identity), `--insecure`
    (allow plain links off loopback)."""

    directory: Path | None = None
    identity: str | None = None
    insecure: bool = False

    def __post_init__(self) -> None:
        if self.directory is not None and self.insecure:
            raise BusConfigError("--secure", "", "--secure and --insecure exclude each other")
        if self.identity is not None and self.directory is None:
            raise BusConfigError("--as", "", "--as NAME goes with --secure DIR")

    @property
    def secure(self) -> bool:
        return self.directory is not None

    def pki(self, cell: str | None = None) -> CellPki:
        """The certificate folder, checked to belong to `cell` if given."""
        if self.directory is None:
            raise BusConfigError("--secure", "", "no certificate folder given")
        pki = CellPki.load(self.directory)
        if cell is not None and pki.cell != cell:
            raise BusConfigError(str(self.directory), "cell", f"the certificates are for cell "
                                 f"{pki.cell!r}, not {cell!r}")
        return pki

    def apply(self, config: BusConfig, role_identity: str, cell: str | None = None) -> BusConfig:
        """`config` secured as `--as` or else `role_identity`; unchanged without --secure."""
        if self.directory is None:
            return dataclasses.replace(config, insecure=True) if self.insecure else config
        return config.secured(self.pki(cell), self.identity or role_identity)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now (for tests, benchmarks)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]
