"""What a receiver lets through: one check for every bus implementation.

A message is refused before anything acts on it when it is oversized, undecodable (including
NaN, infinities, deep nesting and broken Unicode), of another cell, or names another agent
than the key it arrived on (agent X's key carries only agent X's statuses and knowledge).
"""

from __future__ import annotations

from runtime.bus.keys import Keys
from runtime.bus.messages import BusMessageError, Message, Rejected, decode


def screen(keys: Keys, key: str, payload: bytes, max_bytes: int) -> Message | Rejected:
    """The message in `payload`, received on `key`, or why it is refused."""
    try:
        msg = decode(payload, max_bytes)
    except BusMessageError as err:
        return Rejected(key, str(err), len(payload))
    if msg.cell != keys.cell:
        return Rejected(key, f"{msg.type} for cell {msg.cell!r}", len(payload))
    owner = keys.agent_in(key)
    sender = getattr(msg, "agent", None)
    if owner is not None and sender is not None and sender != owner:
        return Rejected(key, f"{msg.type} from agent {sender!r} on the key of {owner!r}",
                        len(payload))
    return msg
