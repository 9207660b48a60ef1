"""The cell's identities: a certificate authority of its own and one certificate + key per
process that may join the bus.

A folder written by `init_pki` holds `ca.pem` (the cell CA's certificate), `ca.key` (its
key: needed only to issue more), `cell.json` (the cell and every identity with its role) and
`<name>.pem` / `<name>.key` per identity. A certificate's common name is the identity's name:
that is what Zenoh's access control matches (runtime/bus/access.py). Keys are EC P-256,
written 0600 and refused when others can read them.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import secrets
import stat
import tempfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from cryptography.x509.verification import PolicyBuilder, Store, VerificationError

from runtime.bus.keys import check_id
from runtime.errors import ConfigError, ShopfloorError

MANIFEST = "cell.json"
CA_CERT = "ca.pem"
CA_KEY = "ca.key"
CA_DAYS = 3650
DAYS = 365
# Every certificate names loopback, so TLS name checks pass for 127.0.0.1 endpoints.
LOOPBACK_IPS = ("127.0.0.1", "::1")
LOOPBACK_DNS = ("localhost",)


class Role(StrEnum):
    """What an identity is for; the access rules follow from it (runtime/bus/access.py)."""

    DAEMON = "daemon"      # plans and dispatches: commands, plan, events, the state answer
    OPERATOR = "operator"  # orders, and reads state and events
    ROUTER = "router"      # routes, speaks for nobody
    AGENT = "agent"        # one agent of the cell: its own status, heartbeat and knowledge


# The fixed identities every cell gets; their names are their roles.
SERVICE_IDENTITIES = (Role.DAEMON, Role.OPERATOR, Role.ROUTER)


class PkiError(ConfigError):
    """A missing, unreadable or wrong certificate folder, file or certificate."""

    exit_code = 1  # like the other bus configuration errors; 2 stays "bad cell file"


@dataclass(frozen=True)
class Identity:
    """One identity's files: its certificate and key, and the cell CA that vouches for it."""

    name: str
    role: Role
    cert: Path
    key: Path
    ca: Path
    cell: str
    prefix: str = ""  # a factory's cell identities: common name `<cell>.<name>`

    @property
    def common_name(self) -> str:
        """The name access control and signature checks see in the certificate."""
        return self.prefix + self.name

    def private_key(self) -> ec.EllipticCurvePrivateKey:
        """The identity's private key, checked to be an EC key."""
        key = serialization.load_pem_private_key(self.key.read_bytes(), password=None)
        if not isinstance(key, ec.EllipticCurvePrivateKey):
            raise PkiError(str(self.key), "", "not an EC private key")
        return key


@dataclass(frozen=True)
class CellPki:
    """A certificate folder: the cell it belongs to and its identities (name -> role)."""

    directory: Path
    cell: str
    identities: Mapping[str, Role]
    prefix: str = ""  # written by `init_factory_pki`: every common name is prefix + name

    @property
    def ca_cert(self) -> Path:
        return self.directory / CA_CERT

    @classmethod
    def load(cls, directory: str | Path) -> CellPki:
        """Read `cell.json` of a folder `init_pki` wrote; errors name the file and field."""
        directory = Path(directory)
        manifest = directory / MANIFEST
        try:
            data = json.loads(manifest.read_text())
        except FileNotFoundError as err:
            raise PkiError(str(directory), "", f"no {MANIFEST}: not a folder written by "
                           "`shopfloor pki init`") from err
        except OSError as err:
            raise PkiError(str(manifest), "", f"cannot read: {err.strerror}") from err
        except json.JSONDecodeError as err:
            raise PkiError(str(manifest), "", f"not JSON: {err}") from err
        if not isinstance(data, dict) or not isinstance(data.get("cell"), str):
            raise PkiError(str(manifest), "cell", "required, a string")
        entries = data.get("identities")
        if not isinstance(entries, dict):
            raise PkiError(str(manifest), "identities", "required, a mapping name -> role")
        roles: dict[str, Role] = {}
        for name, role in entries.items():
            if role not in tuple(Role):
                raise PkiError(str(manifest), f"identities.{name}",
                               f"role must be one of {', '.join(Role)}, got {role!r}")
            roles[name] = Role(role)
        prefix = data.get("prefix", "")
        if not isinstance(prefix, str):
            raise PkiError(str(manifest), "prefix", "must be a string")
        return cls(directory, data["cell"], roles, prefix)

    def names(self, role: Role) -> list[str]:
        """The identities with `role`, in the order they were issued."""
        return [name for name, r in self.identities.items() if r is role]

    def identity(self, name: str) -> Identity:
        """The files of identity `name`, checked: known, present, key private to its owner."""
        if name not in self.identities:
            raise PkiError(str(self.directory / MANIFEST), "identities",
                           f"no identity {name!r} (known: {', '.join(self.identities)}); "
                           f"add it with `shopfloor pki issue {name} --dir {self.directory}`")
        ident = Identity(name, self.identities[name], self.directory / f"{name}.pem",
                         self.directory / f"{name}.key", self.ca_cert, self.cell, self.prefix)
        for path in (ident.ca, ident.cert, ident.key):
            if not path.is_file():
                raise PkiError(str(path), "", f"missing (identity {name!r})")
        mode = stat.S_IMODE(ident.key.stat().st_mode)
        if mode & 0o077:
            raise PkiError(str(ident.key), "", f"readable by others (mode {mode:04o}); "
                           "run chmod 600 on it")
        return ident

    def ca(self) -> x509.Certificate:
        """The cell CA's certificate."""
        return _read_cert(self.ca_cert)

    def issue(self, name: str, role: Role = Role.AGENT, *, ips: Iterable[str] = (),
              dns: Iterable[str] = (), days: int = DAYS, renew: bool = False) -> Identity:
        """Issue a new key and certificate for `name` (CN = name), signed by the cell CA, and
        record it in `cell.json`. An existing identity is replaced only with `renew`."""
        check_id("identity", name)
        if name in self.identities and not renew:
            raise PkiError(str(self.directory / MANIFEST), "identities",
                           f"{name!r} exists; use --renew to replace its key and certificate")
        if name in self.identities and self.identities[name] is not role:
            raise PkiError(str(self.directory / MANIFEST), f"identities.{name}",
                           f"has role {self.identities[name]}, not {role}")
        if name in tuple(Role) and role.value != name:
            raise PkiError(str(self.directory), "", f"the name {name!r} is reserved for the "
                           f"{name} identity")
        ca_key_path = self.directory / CA_KEY
        if not ca_key_path.is_file():
            raise PkiError(str(ca_key_path), "", "missing: issue from the folder that holds "
                           "the CA key (`shopfloor pki init` wrote it)")
        ca_key = serialization.load_pem_private_key(ca_key_path.read_bytes(), password=None)
        if not isinstance(ca_key, ec.EllipticCurvePrivateKey):
            raise PkiError(str(ca_key_path), "", "not an EC private key")
        key = ec.generate_private_key(ec.SECP256R1())
        cert = _leaf(self.prefix + name, self.cell, key, self.ca(), ca_key, _sans(ips, dns),
                     days)
        _write(self.directory / f"{name}.key", _key_pem(key), 0o600)
        _write(self.directory / f"{name}.pem", cert.public_bytes(serialization.Encoding.PEM),
               0o644)
        identities = {**self.identities, name: role}
        _write_manifest(self.directory, self.cell, identities, self.prefix)
        object.__setattr__(self, "identities", identities)  # this object stays current
        return self.identity(name)


def init_pki(cell: str, agents: Iterable[str], out: str | Path, *, ips: Iterable[str] = (),
             dns: Iterable[str] = (), days: int = DAYS) -> CellPki:
    """Create the cell CA in `out` (a new or empty folder, made 0700) and issue daemon,
    operator, router and one identity per agent. `ips`/`dns` are extra addresses for the
    daemon's and router's certificates (the hosts others connect to)."""
    check_id("cell", cell)
    agents = list(agents)
    clash = sorted(set(agents) & set(Role))
    if clash:
        raise PkiError(cell, "agents", f"agent name(s) {', '.join(clash)} clash with the "
                       "daemon, operator and router identities")
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise PkiError(str(out), "", "exists and is not an empty folder; pick a new one "
                       "(a second CA would not trust the first one's certificates)")
    out.mkdir(mode=0o700, parents=True, exist_ok=True)
    out.chmod(0o700)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    _write(out / CA_KEY, _key_pem(ca_key), 0o600)
    _write(out / CA_CERT, _ca(cell, ca_key).public_bytes(serialization.Encoding.PEM), 0o644)
    _write_manifest(out, cell, {})
    pki = CellPki(out, cell, {})
    for role in SERVICE_IDENTITIES:
        hosts = (ips, dns) if role in (Role.DAEMON, Role.ROUTER) else ((), ())
        pki.issue(role.value, role, ips=hosts[0], dns=hosts[1], days=days)
    for agent in agents:
        pki.issue(agent, Role.AGENT, days=days)
    return pki


FACTORY_ACL = "access.json"  # a factory folder's access control, the same in every folder
COORDINATOR = "coordinator"  # the factory coordinator's identity (its folder's name too)
ROUTERS = "routers"  # the folder of a factory's routers' identities


def init_factory_pki(factory: str, cells: Mapping[str, Iterable[str]], routers: Iterable[str],
                     out: str | Path, acl: Any, *, ips: Iterable[str] = (),
                     dns: Iterable[str] = (), days: int = DAYS) -> dict[str, CellPki]:
    """One factory CA in `out` (new or empty, 0700; its key only there) and a folder per cell
    (`out/<cell>`: daemon, operator and each agent, common names `<cell>.<name>`), one for
    the coordinator (`out/coordinator`) and one for the routers (`out/routers`, one identity
    per router, with `ips`/`dns`), each with the CA certificate, its manifest and `acl`
    (the factory's access control, `access.json`), so that each host gets only its folder."""
    check_id("factory", factory)
    clash = sorted({COORDINATOR, ROUTERS} & set(cells))
    if clash:
        raise PkiError(factory, "cells", f"cell name(s) {', '.join(clash)} are the "
                       "coordinator's and the routers' folders")
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise PkiError(str(out), "", "exists and is not an empty folder; pick a new one")
    out.mkdir(mode=0o700, parents=True, exist_ok=True)
    out.chmod(0o700)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = _ca(factory, ca_key)
    _write(out / CA_KEY, _key_pem(ca_key), 0o600)
    _write(out / CA_CERT, ca.public_bytes(serialization.Encoding.PEM), 0o644)
    folders: dict[str, tuple[str, dict[str, Role]]] = {
        cell: (f"{cell}.", {**{r.value: r for r in (Role.DAEMON, Role.OPERATOR)},
                           **dict.fromkeys(agents, Role.AGENT)})
        for cell, agents in cells.items()}
    folders[COORDINATOR] = ("", {COORDINATOR: Role.OPERATOR})
    folders[ROUTERS] = ("", dict.fromkeys(routers, Role.ROUTER))
    made = {}
    for folder, (prefix, identities) in folders.items():
        d = out / folder
        d.mkdir(mode=0o700)
        _write(d / CA_CERT, ca.public_bytes(serialization.Encoding.PEM), 0o644)
        _write(d / FACTORY_ACL, (json.dumps(acl, indent=2) + "\n").encode(), 0o644)
        for name, role in identities.items():
            check_id("identity", name)
            key = ec.generate_private_key(ec.SECP256R1())
            hosts = _sans(ips, dns) if role in (Role.DAEMON, Role.ROUTER) else _sans((), ())
            cert = _leaf(prefix + name, folder, key, ca, ca_key, hosts, days)
            _write(d / f"{name}.key", _key_pem(key), 0o600)
            _write(d / f"{name}.pem", cert.public_bytes(serialization.Encoding.PEM), 0o644)
        _write_manifest(d, folder, identities, prefix)
        made[folder] = CellPki(d, folder, identities, prefix)
    return made


def stored_access_control(directory: Path) -> Any:
    """A factory folder's access control (`access.json`), or None in a cell's own folder."""
    path = directory / FACTORY_ACL
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise PkiError(str(path), "", f"cannot read the factory's access control: {err}") from err


def verify_certificate(cert_pem: bytes, ca: x509.Certificate, name: str) -> x509.Certificate:
    """The certificate in `cert_pem` if it chains to `ca`, is valid now and names `name` as
    its common name; else a ShopfloorError saying why."""
    try:
        cert = x509.load_pem_x509_certificate(cert_pem)
    except ValueError as err:
        raise ShopfloorError(f"not a PEM certificate: {err}") from err
    try:
        PolicyBuilder().store(Store([ca])).build_client_verifier().verify(cert, [])
    except VerificationError as err:
        raise ShopfloorError(f"certificate not issued by the cell CA: {err}") from err
    cns = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    if [a.value for a in cns] != [name]:
        raise ShopfloorError(f"certificate is for {', '.join(str(a.value) for a in cns)!r}, "
                             f"not {name!r}")
    return cert


def common_name(cert: x509.Certificate) -> str:
    """The certificate's (first) common name, or '' without one."""
    cns = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(cns[0].value) if cns else ""


# --------------------------------------------------------------------------- internals


def _read_cert(path: Path) -> x509.Certificate:
    try:
        return x509.load_pem_x509_certificate(path.read_bytes())
    except OSError as err:
        raise PkiError(str(path), "", f"cannot read: {err.strerror}") from err
    except ValueError as err:
        raise PkiError(str(path), "", f"not a PEM certificate: {err}") from err


def _sans(ips: Iterable[str], dns: Iterable[str]) -> list[x509.GeneralName]:
    names: list[x509.GeneralName] = []
    for ip in (*LOOPBACK_IPS, *ips):
        try:
            address = ipaddress.ip_address(ip)
        except ValueError as err:
            raise PkiError("--ip", "", f"{ip!r} is not an IP address") from err
        if x509.IPAddress(address) not in names:
            names.append(x509.IPAddress(address))
    for host in (*LOOPBACK_DNS, *dns):
        if not host or any(c in host for c in " /*"):
            raise PkiError("--dns", "", f"{host!r} is not a host name")
        if x509.DNSName(host) not in names:
            names.append(x509.DNSName(host))
    return names


def _name(cn: str, cell: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "shopfloor"),
                      x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, cell),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _validity(days: int) -> tuple[datetime.datetime, datetime.datetime]:
    if days < 1:
        raise PkiError("--days", "", f"must be at least 1, got {days}")
    now = datetime.datetime.now(datetime.UTC)
    # Backdated a little so a host whose clock lags slightly still accepts a fresh one.
    return now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days)


def _ca(cell: str, key: ec.EllipticCurvePrivateKey) -> x509.Certificate:
    name = _name(f"shopfloor {cell} CA", cell)
    start, end = _validity(CA_DAYS)
    public = key.public_key()
    return (
        x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(public)
        .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(
            digital_signature=False, content_commitment=False, key_encipherment=False,
            data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
            encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(public), critical=False)
        .sign(key, hashes.SHA256())
    )


def _leaf(name: str, cell: str, key: ec.EllipticCurvePrivateKey, ca: x509.Certificate,
          ca_key: ec.EllipticCurvePrivateKey, sans: list[x509.GeneralName],
          days: int) -> x509.Certificate:
    start, end = _validity(days)
    ca_ski = ca.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    return (
        x509.CertificateBuilder().subject_name(_name(name, cell)).issuer_name(ca.subject)
        .public_key(key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(start).not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(
            digital_signature=True, content_commitment=False, key_encipherment=False,
            data_encipherment=False, key_agreement=False, key_cert_sign=False, crl_sign=False,
            encipher_only=False, decipher_only=False), critical=True)
        # Every process may both listen (daemon, router) and connect (everyone).
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                              ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
        .add_extension(x509.SubjectAlternativeName(sans), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                       critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski),
                       critical=False)
        .sign(ca_key, hashes.SHA256())
    )


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _write(path: Path, data: bytes, mode: int) -> None:
    """Write atomically with `mode` from the first byte (a key is never briefly readable)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _write_manifest(directory: Path, cell: str, identities: Mapping[str, Role],
                    prefix: str = "") -> None:
    doc = {"schema": 1, "cell": cell, "ca": CA_CERT,
           "identities": {name: str(role) for name, role in identities.items()},
           **({"prefix": prefix} if prefix else {})}
    _write(directory / MANIFEST, (json.dumps(doc, indent=2) + "\n").encode(), 0o644)


# -- logins for the dashboard and the worker screen (HTTP) --------------------------------

LOGINS = "http-logins.json"  # name -> {role, hash}: argon2 hashes, never the tokens
SESSION_KEY = "http-session.key"  # signs the HTTP session cookies (runtime.dashboard.auth)
HTTP_ROLES = ("viewer", "operator", "worker")


@dataclass(frozen=True)
class HttpLogin:
    """A person's login to the cell's web pages: a name, a role and a token's argon2 hash.
    A `worker` login is bound to the worker identity of the same name."""

    name: str
    role: str
    hash: str


def issue_login(pki: CellPki, name: str, role: str) -> str:
    """A new login token for `name` with `role` (replacing any earlier one): returns the
    token, which is shown once and kept only as its hash. A worker's login must name one of
    the cell's agents (their screen speaks as that agent)."""
    from argon2 import PasswordHasher

    check_id("login", name)
    if role not in HTTP_ROLES:
        raise PkiError("--role", "", f"must be one of {', '.join(HTTP_ROLES)}, got {role!r}")
    if role == "worker" and pki.identities.get(name) is not Role.AGENT:
        raise PkiError(str(pki.directory / MANIFEST), "identities",
                       f"a worker login names the worker's agent identity; {name!r} is none")
    token = secrets.token_urlsafe(24)
    logins = {n: {"role": x.role, "hash": x.hash} for n, x in load_logins(pki).items()}
    logins[name] = {"role": role, "hash": PasswordHasher().hash(token)}
    _write(pki.directory / LOGINS, json.dumps(logins, indent=2).encode(), 0o600)
    if not (pki.directory / SESSION_KEY).exists():
        _write(pki.directory / SESSION_KEY, secrets.token_hex(32).encode(), 0o600)
    return token


def load_logins(pki: CellPki) -> dict[str, HttpLogin]:
    """The logins of a certificate folder (none yet: empty); errors name the file."""
    path = pki.directory / LOGINS
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise PkiError(str(path), "", f"cannot read: {err}") from err
    if not isinstance(data, dict):
        raise PkiError(str(path), "", "must be a mapping name -> {role, hash}")
    logins = {}
    for name, entry in data.items():
        if not isinstance(entry, dict) or entry.get("role") not in HTTP_ROLES or \
                not isinstance(entry.get("hash"), str):
            raise PkiError(str(path), name, f"needs role ({', '.join(HTTP_ROLES)}) and hash")
        logins[name] = HttpLogin(name, entry["role"], entry["hash"])
    return logins


def session_key(pki: CellPki) -> bytes:
    """The key that signs HTTP sessions: made with the first login, private to its owner."""
    path = pki.directory / SESSION_KEY
    if not path.is_file():
        raise PkiError(str(path), "", "missing: issue a login first (`shopfloor pki login`)")
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o077:
        raise PkiError(str(path), "", f"readable by others (mode {mode:04o}); run chmod 600")
    return path.read_bytes().strip()
