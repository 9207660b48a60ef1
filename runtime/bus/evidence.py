"""The one rule for a worker's "finish", and the evidence that goes with it on the bus.

A false finish is the error that puts a person in danger: the plan moves on and a robot
starts into the workspace while the worker is still in it. So on every channel (speech,
console, worker screen, a script) a finish counts only

- for the order that channel actually delivered: the HMI hands out a fresh nonce when the
  order is shown or spoken and reports that delivery to the daemon (a progress status
  whose `evidence` is a `Delivery`);
- after that delivery (input that came earlier is discarded by the HMI);
- from the worker's own identity (the agent the order was for);
- once: a nonce settles one order.

The HMI applies the rule before it answers, and the daemon applies it again to the
succeeded status (whose `evidence` is a `Finish`): the HMI is not trusted to have checked.
`shopfloor journal check` applies it a third time, to what the daemon journaled.
"""

from __future__ import annotations

import math
from collections.abc import Collection
from dataclasses import asdict, dataclass
from typing import Any

DELIVERED = "delivered"
FINISHED = "finished"
CHANNELS = ("console", "screen", "speech", "scripted")
NONCE_LENGTH = 16  # hex digits of secrets.token_hex(8)


class EvidenceError(ValueError):
    """Evidence that is not of the expected shape; the message says what is wrong."""


@dataclass(frozen=True)
class Delivery:
    """An order as one channel delivered it: its nonce, the channel, and when (UTC s)."""

    nonce: str
    channel: str
    delivered: float

    def to_json(self) -> dict[str, Any]:
        return {"kind": DELIVERED, **asdict(self)}

    @classmethod
    def parse(cls, data: Any) -> Delivery:
        """A delivery from a status's `evidence`; raises EvidenceError."""
        fields = _fields(data, DELIVERED, {"nonce", "channel", "delivered"})
        return cls(_nonce(fields), _channel(fields), _stamp(fields, "delivered"))


@dataclass(frozen=True)
class Finish:
    """A worker's finish as its channel took it: for which delivery (nonce, channel and
    time), from whom (`identity`), when (`answered`, UTC s), and for speech what was heard
    (`transcript`) and how it was verified (`confidence`: "verified" alone, or "confirmed"
    by a yes to "did you say finish?")."""

    nonce: str
    channel: str
    identity: str
    delivered: float
    answered: float
    transcript: str | None = None
    confidence: str | None = None

    @property
    def delay_s(self) -> float:
        """Seconds from the order's delivery to the finish."""
        return self.answered - self.delivered

    def to_json(self) -> dict[str, Any]:
        return {"kind": FINISHED, **asdict(self), "delay_s": round(self.delay_s, 3)}

    @classmethod
    def parse(cls, data: Any) -> Finish:
        """A finish from a status's `evidence`; raises EvidenceError."""
        fields = _fields(data, FINISHED, {"nonce", "channel", "identity", "delivered",
                                          "answered", "transcript", "confidence", "delay_s"})
        identity = fields.get("identity")
        if not isinstance(identity, str) or not identity:
            raise EvidenceError("finish evidence: identity must be a name")
        texts = {k: fields.get(k) for k in ("transcript", "confidence")}
        if any(v is not None and not isinstance(v, str) for v in texts.values()):
            raise EvidenceError("finish evidence: transcript and confidence are text or null")
        return cls(_nonce(fields), _channel(fields), identity, _stamp(fields, "delivered"),
                   _stamp(fields, "answered"), texts["transcript"], texts["confidence"])


def finish_problem(delivery: Delivery | None, finish: Finish, agent: str,
                   used: Collection[str]) -> str | None:
    """Why `finish` does not count for the order `delivery` gave worker `agent`, or None
    if it does. `used` are the nonces that already settled an order."""
    if delivery is None:
        return "no delivery of this order was reported: a finish before the order was given"
    if finish.nonce != delivery.nonce or finish.channel != delivery.channel:
        return (f"the finish is for order {finish.nonce} on {finish.channel}, but the order "
                f"delivered is {delivery.nonce} on {delivery.channel}")
    if finish.identity != agent:
        return f"the finish came from {finish.identity!r}, not from the worker {agent!r}"
    if finish.delivered != delivery.delivered or finish.answered < delivery.delivered:
        return "the finish is dated before the order was delivered"
    if finish.nonce in used:
        return f"order {finish.nonce} was already finished once"
    return None


def _fields(data: Any, kind: str, names: set[str]) -> dict[str, Any]:
    if not isinstance(data, dict) or data.get("kind") != kind:
        raise EvidenceError(f"expected {kind} evidence, got {str(data)[:80]}")
    unknown = sorted(set(data) - names - {"kind"})
    if unknown:
        raise EvidenceError(f"{kind} evidence: unknown field(s) {', '.join(unknown)}")
    return data


def _nonce(fields: dict[str, Any]) -> str:
    nonce = fields.get("nonce")
    if not isinstance(nonce, str) or len(nonce) != NONCE_LENGTH or \
            any(c not in "0123456789abcdef" for c in nonce):
        raise EvidenceError(f"evidence: nonce must be {NONCE_LENGTH} hex digits")
    return nonce


def _channel(fields: dict[str, Any]) -> str:
    channel = fields.get("channel")
    if channel not in CHANNELS:
        raise EvidenceError(f"evidence: channel must be one of {', '.join(CHANNELS)}")
    return channel


def _stamp(fields: dict[str, Any], name: str) -> float:
    value = fields.get(name)
    if type(value) not in (int, float) or not math.isfinite(value) or value <= 0:
        raise EvidenceError(f"evidence: {name} must be a time stamp (UTC seconds)")
    return float(value)
