"""Signed state answers: a client believes a state answer only if the cell's daemon signed it.

Access control already keeps other identities from answering the state query; the
signature also holds when the answer passed through something that is not trusted to
speak (a router, a misconfigured access list). The querier sends a fresh nonce; the daemon
signs `nonce + "\\n" + state JSON` with its certificate's key and sends the certificate
along; the querier checks that the certificate chains to the cell CA, is valid now and
has common name `daemon`, and that the signature covers its own nonce (no replays).
"""

from __future__ import annotations

import base64
import binascii
import json
import secrets

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric import ec

from runtime.bus.pki import Identity, Role, verify_certificate
from runtime.errors import ShopfloorError

SIGNER = Role.DAEMON.value  # the one identity whose state answers count


class SignatureError(ShopfloorError):
    """A state answer that is unsigned, signed by someone else, or not for this query."""


def new_nonce() -> str:
    """A fresh, unpredictable nonce for one state query."""
    return secrets.token_hex(16)


def _signed_bytes(nonce: str, state: bytes) -> bytes:
    return nonce.encode() + b"\n" + state


class StateSigner:
    """Signs state answers with an identity's key (the daemon's)."""

    def __init__(self, identity: Identity) -> None:
        self._key = identity.private_key()
        self._cert = identity.cert.read_text()

    def sign(self, nonce: str, state: bytes) -> bytes:
        """The answer to send: the state JSON, the nonce, the signature and the certificate."""
        signature = self._key.sign(_signed_bytes(nonce, state), ec.ECDSA(hashes.SHA256()))
        return json.dumps({"state": state.decode(), "nonce": nonce,
                           "signature": base64.b64encode(signature).decode(),
                           "certificate": self._cert}).encode()


def state_signing(identity: Identity) -> tuple[StateSigner | None, StateVerifier]:
    """What a session of `identity` uses: a signer if it is the daemon, and a verifier."""
    signer = StateSigner(identity) if identity.role is Role.DAEMON else None
    return signer, StateVerifier(x509.load_pem_x509_certificate(identity.ca.read_bytes()),
                                 identity.prefix + SIGNER)


class StateVerifier:
    """Accepts state answers signed by the cell CA's `daemon` certificate."""

    def __init__(self, ca: x509.Certificate, signer: str = SIGNER) -> None:
        self._ca = ca
        self._signer = signer

    def verify(self, nonce: str, answer: bytes) -> bytes:
        """The state JSON inside `answer`, or a SignatureError saying why it is refused."""
        try:
            doc = json.loads(answer)
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise SignatureError("answer is not JSON") from err
        if not isinstance(doc, dict) or not all(
                isinstance(doc.get(k), str) for k in ("state", "nonce", "signature",
                                                      "certificate")):
            raise SignatureError("answer is not signed")
        if doc["nonce"] != nonce:
            raise SignatureError("answer is for another query (replayed?)")
        try:
            signature = base64.b64decode(doc["signature"], validate=True)
        except (binascii.Error, ValueError) as err:
            raise SignatureError("signature is not base64") from err
        state = doc["state"].encode()
        try:
            self._public_key(doc["certificate"]).verify(
                signature, _signed_bytes(nonce, state), ec.ECDSA(hashes.SHA256()))
        except InvalidSignature as err:
            raise SignatureError("signature does not match the answer") from err
        return state

    def _public_key(self, pem: str) -> ec.EllipticCurvePublicKey:
        try:
            cert = verify_certificate(pem.encode(), self._ca, self._signer)
        except ShopfloorError as err:
            raise SignatureError(f"signer: {err}") from err
        key = cert.public_key()
        if not isinstance(key, ec.EllipticCurvePublicKey):
            raise SignatureError("signer's key is not an EC key")
        return key
