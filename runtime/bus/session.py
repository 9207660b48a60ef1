"""The Zenoh session bound to one cell: typed publish/subscribe, an event queue, the state query.

This is the one implementation of the `Bus` interface (`runtime.bus.interface`) that talks
to Zenoh; tests use an in-memory one with the same interface.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from runtime.bus.config import BusConfig
from runtime.bus.keys import Keys
from runtime.bus.messages import MAX_MESSAGE_BYTES, BusMessageError, Message, Rejected
from runtime.bus.screen import RefusalLog, screen
from runtime.bus.signing import (
    SignatureError,
    StateSigner,
    StateVerifier,
    new_nonce,
    state_signing,
)
from runtime.errors import ShopfloorError

log = logging.getLogger(__name__)


def open_session(config: BusConfig) -> zenoh.Session:
    """Open a Zenoh session, turning Zenoh's errors into one clear line."""
    try:
        return zenoh.open(config.to_zenoh())
    except zenoh.ZError as err:
        hint = " (is `shopfloor router` running?)" if config.mode == "client" else ""
        if config.identity is not None:
            hint = " (is the other end running, with certificates of the same cell CA?)"
        raise ShopfloorError(f"cannot open bus session ({config.describe()}){hint}: {err}") from err


class ZenohBus:
    """A session bound to one cell: typed publish/subscribe, an event queue, the state query.

    Callbacks run on Zenoh's threads: they must be quick and must not block on the bus.
    """

    def __init__(self, session: zenoh.Session, cell: str, *, owns_session: bool = False,
                 max_message_bytes: int = MAX_MESSAGE_BYTES, signer: StateSigner | None = None,
                 verifier: StateVerifier | None = None) -> None:
        self.keys = Keys(cell)
        self.signer = signer  # signs this session's state answers (the secure daemon)
        self.verifier = verifier  # state answers not signed for it are refused
        self.cell = cell
        self.session = session
        self.max_message_bytes = max_message_bytes
        self._owns_session = owns_session
        self._lock = threading.Lock()
        self._declared: list[Any] = []
        self._closed = False
        self._refusals = RefusalLog()

    @classmethod
    def open(cls, config: BusConfig, cell: str) -> ZenohBus:
        """Open a session for `cell` that this bus closes on `close()`. With an identity
        (a secured config) state answers are verified, and signed if it is the daemon."""
        Keys(cell)  # validate before opening anything
        if config.identity is not None and config.identity.cell != cell:
            raise ShopfloorError(f"identity {config.identity.name!r} belongs to cell "
                                 f"{config.identity.cell!r}, not {cell!r}")
        signer, verifier = state_signing(config.identity) if config.identity else (None, None)
        return cls(open_session(config), cell, owns_session=True,
                   max_message_bytes=config.max_message_bytes, signer=signer, verifier=verifier)

    def __enter__(self) -> ZenohBus:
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

    def subscribe(self, key: str, callback: Callable[[Message], None],
                  on_reject: Callable[[Rejected], None] | None = None) -> zenoh.Subscriber:
        """Deliver every valid message on `key` (wildcards allowed) to `callback`, as sent:
        duplicates and reordering are the receiver's to judge. Messages that are undecodable,
        oversized, of another cell, or for another agent than their key names are logged,
        passed to `on_reject` if given, and dropped."""

        def on_sample(sample: zenoh.Sample) -> None:
            payload = sample.payload.to_bytes()
            where = str(sample.key_expr)
            msg = screen(self.keys, where, payload, self.max_message_bytes)
            try:
                if isinstance(msg, Rejected):
                    self._refusals(msg)
                    if on_reject is not None:
                        on_reject(msg)
                else:
                    callback(msg)
            except Exception:  # a subscriber's bug must not kill Zenoh's thread
                log.exception("subscriber callback for %s failed", key)

        sub = self.session.declare_subscriber(key, on_sample)
        with self._lock:
            self._declared.append(sub)
        return sub

    def queue_subscribe(self, keys: Iterable[str]) -> queue.Queue[Message | Rejected]:
        """One thread-safe queue fed by subscriptions on all `keys`, for a single consumer
        thread (the dispatcher's event loop); refused messages arrive as `Rejected`."""
        events: queue.Queue[Message | Rejected] = queue.Queue()
        for key in keys:
            self.subscribe(key, events.put, events.put)
        return events

    def declare_token(self, key: str) -> zenoh.LivelinessToken:
        """Declare a liveliness token: Zenoh withdraws it when the session closes or the
        process dies, so it tells others who is really running."""
        token = self.session.liveliness().declare_token(key)
        with self._lock:
            self._declared.append(token)
        return token

    def live_tokens(self, key: str, timeout: float = 1.0) -> list[str]:
        """The keys of the live tokens matching `key`, as far as this session sees now."""
        found = []
        for reply in self.session.liveliness().get(key, timeout=timeout):
            if reply.ok is not None:
                found.append(str(reply.ok.key_expr))
        return found

    def declare_state_queryable(self, fn: Callable[[], dict[str, Any]]) -> zenoh.Queryable:
        """Answer state queries with `fn()` as JSON, signed for the query's nonce if this bus
        has a signer; a failing `fn` answers with an error."""

        def on_query(query: zenoh.Query) -> None:
            try:
                payload = json.dumps(fn(), allow_nan=False).encode()
                if self.signer is not None:
                    payload = self.signer.sign(query.parameters.get("nonce") or "", payload)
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
        within `timeout` seconds (or the answer is unusable; with a verifier, unless the
        daemon signed it for this query)."""
        nonce = new_nonce()
        # Every answer, not one per key: a forged one must not hide the daemon's.
        for reply in self.session.get(f"{self.keys.state()}?nonce={nonce}", timeout=timeout,
                                      consolidation=zenoh.ConsolidationMode.NONE):
            if reply.ok is None:
                log.warning("state query error: %s", reply.err.payload.to_string())
                continue
            payload = reply.ok.payload.to_bytes()
            try:
                if self.verifier is not None:
                    payload = self.verifier.verify(nonce, payload)
            except SignatureError as err:
                log.warning("state query: answer refused: %s", err)
                continue
            try:
                data = json.loads(payload)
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
