"""The one rule for the names that become bus key chunks: the cell's and every agent's.

A Zenoh key expression gives `/*$?#` a meaning, and a space breaks the command lines that name
them, so such a name could address other keys than its own. `shopfloor validate` refuses it
with the same words the bus would (`runtime.bus.keys.check_id`), so a cell that validates
also runs. The PDDL side needs no rule: `pddl.names_for` maps any name to an identifier.
"""

from __future__ import annotations

# Characters with a meaning in Zenoh key expressions
KEY_SPECIALS = frozenset("/*$?#")
MAX_ID_LENGTH = 128
RULE = f"1-{MAX_ID_LENGTH} printable characters, without spaces or '/*$?#'"


def id_problem(value: object) -> str | None:
    """What is wrong with `value` as a key chunk or a message's id, or None when it is fine."""
    if not isinstance(value, str) or not value or len(value) > MAX_ID_LENGTH \
            or not value.isprintable() or " " in value or KEY_SPECIALS & set(value):
        return RULE
    return None
