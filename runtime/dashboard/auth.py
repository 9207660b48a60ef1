"""Who may do what over HTTP: logins, roles and the checks on every request.

The dashboard and the worker screen are guarded by one `HttpGuard`, in one of three modes:

- `login` (`--secure DIR`): every page and API needs a session from a login of the cell
  (`shopfloor pki login NAME --role R`; a token, kept in DIR only as its argon2 hash). Roles:
  `viewer` reads, `operator` also sends controls, `worker` answers the orders on the worker
  screen of the same name only. The session is a cookie signed with DIR's session key
  (itsdangerous), HttpOnly, SameSite=Strict and Secure; every state-changing request must
  also carry the session's CSRF token in the X-CSRF-Token header. Logins are rate-limited
  per client address.
- `open` (loopback without --secure): no login; whoever can reach the loopback port may
  press everything, and start-up says so.
- `insecure` (`--insecure-http`): nothing is checked at all.

In `login` and `open` mode the Host header must name this server (a page of another site
cannot reach it through a DNS name of its own), and a request's Origin, when it has one,
must be this server's (another page cannot press a button).
"""

from __future__ import annotations

import asyncio
import functools
import hashlib
import hmac
import ipaddress
import logging
import secrets
import threading
import time
from collections import deque
from collections.abc import Awaitable, Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerifyMismatchError
from cryptography import x509
from itsdangerous import BadSignature, URLSafeTimedSerializer
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, RedirectResponse, Response
from starlette.routing import Route

from runtime.bus.pki import CellPki, HttpLogin, load_logins, session_key
from runtime.dashboard.web import STATIC, json_object
from runtime.errors import ShopfloorError

SESSION_COOKIE = "shopfloor_session"
CSRF_COOKIE = "shopfloor_csrf"  # readable by the page, which echoes it in the header below
CSRF_HEADER = "x-csrf-token"
SESSION_S = 12 * 3600  # a login lasts a shift
LOGIN_TRIES = 5  # failed logins per client address ...
LOGIN_WINDOW_S = 60.0  # ... in this many seconds, then 429 until the window has passed
UNSAFE = frozenset({"POST", "PUT", "PATCH", "DELETE"})
LOOPBACK_NAMES = ("127.0.0.1", "::1", "localhost")

Handler = Callable[[Request], Awaitable[Response]]


@dataclass(frozen=True)
class Person:
    """Who sent a request: their login name and role."""

    name: str
    role: str

    @property
    def label(self) -> str:
        """How the journal names them: `alice (operator)`."""
        return f"{self.name} ({self.role})"


ANYONE = Person("anyone on this host", "operator")  # open mode: no login


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and localhost."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_exposure(host: str, what: str, *, secure: bool, insecure_http: bool) -> None:
    """Refuse to serve HTTP off loopback without TLS and logins, unless --insecure-http,
    exactly as the bus refuses a plain endpoint off loopback."""
    if not is_loopback(host) and not secure and not insecure_http:
        raise ShopfloorError(f"{what} {host}: serving HTTP off loopback needs --secure DIR "
                             "(TLS and logins); give --insecure-http to serve it to anyone "
                             "on the network without either")


class HttpGuard:
    """The checks of one web app (see the module docstring)."""

    def __init__(self, mode: str, hosts: Iterable[str], *, logins: dict[str, HttpLogin]
                 | None = None, key: bytes = b"", tls: bool = False) -> None:
        if mode not in ("login", "open", "insecure"):
            raise ValueError(f"unknown HTTP guard mode {mode!r}")
        self.mode, self.tls = mode, tls
        self.hosts = {h.strip("[]").lower() for h in hosts} | set(LOOPBACK_NAMES)
        self._logins = logins or {}
        self._sessions = URLSafeTimedSerializer(key or secrets.token_bytes(32), "session")
        self._hasher = PasswordHasher()
        self._failures: dict[str, deque[float]] = {}
        self._lock = threading.Lock()

    @classmethod
    def for_server(cls, host: str, pki_dir: str | Path | None, *, insecure_http: bool = False,
                   names: Iterable[str] = ()) -> HttpGuard:
        """The guard for a server bound to `host`: logins from `pki_dir` (TLS on), else open
        on loopback, else insecure (check_exposure has refused that unless asked for)."""
        hosts = [host, *names]
        if insecure_http:
            return cls("insecure", hosts)
        if pki_dir is None:
            return cls("open", hosts)
        pki = CellPki.load(pki_dir)
        logins = load_logins(pki)
        if not logins:
            raise ShopfloorError(f"{pki_dir}: no HTTP logins yet; add one with `shopfloor pki "
                                 f"login NAME --role operator --dir {pki_dir}`")
        return cls("login", hosts, logins=logins, key=session_key(pki), tls=True)

    def describe(self, url: str) -> str:
        """Who can press what, for the start-up line."""
        if self.mode == "insecure":
            return (f"{url}: --insecure-http: NO login, anyone who reaches it may press "
                    "everything on it")
        if self.mode == "open":
            return (f"{url}: no login (loopback only): anyone on this host may press "
                    "everything on it; --secure DIR adds TLS and logins")
        roles = sorted({f"{x.name} ({x.role})" for x in self._logins.values()})
        return f"{url}: TLS and logins: {', '.join(roles)}"

    def announce(self, log: logging.Logger, url: str, what: str = "") -> None:
        """Log who can press what at start-up: a warning unless logins guard it."""
        (log.info if self.mode == "login" else log.warning)("%s%s", what, self.describe(url))

    # -- checks -----------------------------------------------------------------------

    def person(self, request: Request) -> Person | None:
        """The request's signed-in person (open and insecure mode: ANYONE), or None."""
        if self.mode != "login":
            return ANYONE
        session = self._session(request)
        return Person(session["n"], session["r"]) if session else None

    def refusal(self, request: Request, roles: tuple[str, ...]) -> Response | None:
        """Why `request` may not go on (a response to send), or None. `roles` may use it;
        a state-changing request also needs the CSRF token and a matching Origin."""
        foreign = self._foreign(request)
        if foreign is not None or self.mode != "login":
            return foreign
        session = self._session(request)
        if session is None:
            return JSONResponse({"error": "log in first (/login)"}, 401)
        if session["r"] not in roles:
            return JSONResponse({"error": f"{session['n']} ({session['r']}) may not do this "
                                 f"(needs {' or '.join(roles)})"}, 403)
        if request.method in UNSAFE and not hmac.compare_digest(
                request.headers.get(CSRF_HEADER, ""), session["c"]):
            return JSONResponse({"error": "missing or wrong CSRF token"}, 403)
        return None

    def guard(self, *roles: str) -> Callable[[Handler], Handler]:
        """A route decorator: refuses the request unless `refusal` lets it through; a page
        (GET of text/html) without a session goes to the login page instead."""

        def wrap(handler: Handler) -> Handler:
            @functools.wraps(handler)
            async def guarded(request: Request) -> Response:
                refused = self.refusal(request, roles)
                if refused is not None and refused.status_code == 401 and \
                        "text/html" in request.headers.get("accept", ""):
                    return RedirectResponse(f"/login?next={request.url.path}", 303)
                return refused or await handler(request)

            return guarded

        return wrap

    # -- login ------------------------------------------------------------------------

    def routes(self) -> list[Route]:
        """/login (the page), /api/login, /api/logout and /api/whoami."""

        async def page(request: Request) -> Response:
            return FileResponse(STATIC / "login.html")

        async def login(request: Request) -> Response:
            refused = self._foreign(request)
            if refused is not None:
                return refused
            if self.mode != "login":
                return JSONResponse({"error": "this server has no logins"}, 404)
            client = request.client.host if request.client else "?"
            if self._too_many(client):
                return JSONResponse({"error": f"too many failed logins; wait "
                                     f"{LOGIN_WINDOW_S:.0f} s"}, 429)
            body = await json_object(request)
            if isinstance(body, Response):
                return body
            found = self._logins.get(str(body.get("name")))
            token = str(body.get("token") or "")
            # argon2 takes tens of ms on purpose: off the loop, so no page stalls meanwhile
            if found is None or not await asyncio.to_thread(self._verify, found, token):
                self._failed(client)
                return JSONResponse({"error": "unknown name or wrong token"}, 401)
            csrf = secrets.token_urlsafe(24)
            reply = JSONResponse({"name": found.name, "role": found.role})
            cookie = {"httponly": True, "samesite": "strict", "secure": self.tls, "path": "/",
                      "max_age": SESSION_S}
            reply.set_cookie(SESSION_COOKIE, self._sessions.dumps(
                {"n": found.name, "r": found.role, "c": csrf, "t": _tag(found)}), **cookie)
            reply.set_cookie(CSRF_COOKIE, csrf, **{**cookie, "httponly": False})
            return reply

        async def logout(request: Request) -> Response:
            reply = JSONResponse({"logged_out": True})
            for name in (SESSION_COOKIE, CSRF_COOKIE):
                reply.delete_cookie(name, path="/")
            return reply

        async def whoami(request: Request) -> Response:
            who = self.person(request)
            return JSONResponse({"mode": self.mode, "name": who and who.name,
                                 "role": who and who.role})

        return [Route("/login", page), Route("/api/login", login, methods=["POST"]),
                Route("/api/logout", logout, methods=["POST"]), Route("/api/whoami", whoami)]

    # -- internals --------------------------------------------------------------------

    def _foreign(self, request: Request) -> Response | None:
        """A request for another Host, or from another page's Origin: refused (but in
        insecure mode)."""
        if self.mode == "insecure":
            return None
        host = (request.headers.get("host") or "").rpartition(":")[0] or \
            request.headers.get("host", "")
        if host.strip("[]").lower() not in self.hosts:
            return JSONResponse({"error": f"unknown Host {host!r}"}, 421)
        origin = request.headers.get("origin")
        if origin is not None and not self._own_origin(origin, request):
            return JSONResponse({"error": f"requests from {origin} are not accepted"}, 403)
        return None

    def _session(self, request: Request) -> dict | None:
        raw = request.cookies.get(SESSION_COOKIE)
        if not raw:
            return None
        try:
            data = self._sessions.loads(raw, max_age=SESSION_S)
        except BadSignature:
            return None
        login = self._logins.get(data.get("n")) if isinstance(data, dict) else None
        if login is None or login.role != data.get("r") or data.get("t") != _tag(login):
            return None  # the login is gone, or was issued again since (a new token)
        return data

    def _own_origin(self, origin: str, request: Request) -> bool:
        parts = urlsplit(origin)
        scheme = "https" if self.tls else "http"
        return parts.scheme == scheme and (parts.hostname or "") in self.hosts and \
            parts.port == request.url.port

    def _verify(self, login: HttpLogin, token: str) -> bool:
        try:
            return self._hasher.verify(login.hash, token)
        except (VerifyMismatchError, InvalidHashError):
            return False

    def _too_many(self, client: str) -> bool:
        with self._lock:
            recent = self._failures.get(client, deque())
            while recent and recent[0] < time.monotonic() - LOGIN_WINDOW_S:
                recent.popleft()
            return len(recent) >= LOGIN_TRIES

    def _failed(self, client: str) -> None:
        with self._lock:
            self._failures.setdefault(client, deque()).append(time.monotonic())


def _tag(login: HttpLogin) -> str:
    """Which token a session was opened with (a digest of its hash's tail), so that a
    login issued again ends the sessions of the old token."""
    return hashlib.sha256(login.hash.encode()).hexdigest()[:16]


def http_security(host: str, what: str, pki_dir: str | Path | None, identity: str, *,
                  insecure_http: bool = False) -> tuple[HttpGuard, tuple[Path, Path] | None]:
    """The guard and the TLS files (`identity`'s certificate and key from `pki_dir`) for a
    server on `host`; off loopback without --secure refused unless `insecure_http`."""
    check_exposure(host, what, secure=pki_dir is not None, insecure_http=insecure_http)
    if pki_dir is None or insecure_http:
        return HttpGuard.for_server(host, None, insecure_http=insecure_http), None
    ident = CellPki.load(pki_dir).identity(identity)
    # the names the certificate vouches for are the names clients may use (Host, Origin)
    cert = x509.load_pem_x509_certificate(ident.cert.read_bytes())
    sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    names = [str(n.value) for n in sans]
    return HttpGuard.for_server(host, pki_dir, names=names), (ident.cert, ident.key)
