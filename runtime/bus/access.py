"""Zenoh access control for a cell: who may say what, by certificate common name.

`cell_access_control` turns a cell's identities (runtime/bus/pki.py) into Zenoh's
`access_control` block, default deny. Zenoh applies it per link to the remote end's
certificate common name: `ingress` is what that remote may send into this session, `egress`
what this session forwards to it. Every secure session carries the same block, so the rules
hold wherever a link ends: in the router, in a daemon that agents connect to as peers, and
in an agent's own session (an impostor with a valid cell certificate still gets only its
own rights).

`check_access_control` checks a hand-written block in a bus config file.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from typing import Any

from runtime.bus.keys import FACTORY_ROOT, ROOT, FactoryKeys, Keys
from runtime.bus.pki import Role
from runtime.errors import ConfigError

MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
            "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")
FLOWS = ("ingress", "egress")
LIVELINESS = ("liveliness_token", "liveliness_query", "declare_liveliness_subscriber")

# (flow, messages, keys) per role; `{agent}` is the identity's own name. `ingress` = what the
# identity may send, `egress` = what it may be sent.
Grant = tuple[str, tuple[str, ...], tuple[str, ...]]
_GRANTS: dict[Role, tuple[Grant, ...]] = {
    Role.DAEMON: (
        ("ingress", ("put",), ("agent/*/cmd", "plan", "events")),
        ("ingress", ("declare_subscriber",),
         ("agent/*/status", "agent/*/heartbeat", "knowledge/*", "order", "control")),
        ("ingress", ("declare_queryable", "reply"), ("state",)),
        ("ingress", LIVELINESS, ("daemon/*",)),
        ("egress", ("put",), ("agent/*/status", "agent/*/heartbeat", "knowledge/*", "order",
                              "control")),
        # what lets the daemon see that an agent listens before the first command
        ("egress", ("declare_subscriber",), ("agent/*/cmd", "plan", "events")),
        ("egress", ("query",), ("state",)),
        ("egress", ("liveliness_token",), ("daemon/*",)),
    ),
    Role.OPERATOR: (
        ("ingress", ("put",), ("order", "control")),
        ("ingress", ("query",), ("state",)),
        # a supervisor (the dashboard) also follows the agents' own reports
        ("ingress", ("declare_subscriber",),
         ("events", "plan", "agent/*/status", "agent/*/heartbeat")),
        ("ingress", ("liveliness_query", "declare_liveliness_subscriber"), ("daemon/*",)),
        ("egress", ("put",), ("events", "plan", "agent/*/status", "agent/*/heartbeat")),
        ("egress", ("reply", "declare_queryable"), ("state",)),
        ("egress", ("declare_subscriber",), ("order", "control")),
        ("egress", ("liveliness_token",), ("daemon/*",)),
    ),
    Role.AGENT: (
        ("ingress", ("put",), ("agent/{agent}/status", "agent/{agent}/heartbeat",
                               "knowledge/{agent}")),
        ("ingress", ("declare_subscriber",), ("agent/{agent}/cmd",)),
        ("egress", ("put",), ("agent/{agent}/cmd",)),
        # A peer sends only to sessions it knows subscribe: it must learn of the daemon's
        # wildcard subscribers, or its statuses never leave it (ingress still limits them).
        ("egress", ("declare_subscriber",), ("agent/*/status", "agent/*/heartbeat",
                                             "knowledge/*")),
    ),
    # The router forwards what the rules above let through; it is trusted to route, and has
    # no voice of its own in any message.
    Role.ROUTER: (
        ("ingress", MESSAGES, ("**",)),
        ("egress", MESSAGES, ("**",)),
    ),
}


def cell_access_control(cell: str, identities: Mapping[str, Role]) -> dict[str, Any]:
    """Zenoh's `access_control` block for `cell`: each identity gets the grants of its role
    on the cell's keys, matched by certificate common name; everything else is denied,
    including any session without a certificate of one of these names."""
    prefix = Keys(cell).prefix
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for name, role in identities.items():
        ids = []
        for n, (flow, messages, keys) in enumerate(_GRANTS[role]):
            rule_id = f"{name}-{flow}-{n}"
            rules.append({"id": rule_id, "permission": "allow", "flows": [flow],
                          "messages": list(messages),
                          "key_exprs": [f"{prefix}/{k.format(agent=name)}" for k in keys]})
            ids.append(rule_id)
        subjects.append({"id": name, "cert_common_names": [name]})
        policies.append({"id": name, "rules": ids, "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


# What a factory adds to its cells' grants (runtime/factory): `{cell}` is the cell's prefix,
# `{factory}` the factory's. A cell's daemon answers the factory's calls for quotes and reads
# the coordinator's state when it resumes; an operator may order from the factory.
_FACTORY_GRANTS: dict[Role, tuple[Grant, ...]] = {
    Role.DAEMON: (
        ("ingress", ("declare_queryable", "reply"), ("{cell}/quote",)),
        ("ingress", ("query",), ("{factory}/state",)),
        ("egress", ("query",), ("{cell}/quote",)),
        ("egress", ("reply", "declare_queryable"), ("{factory}/state",)),
    ),
    Role.OPERATOR: (
        ("ingress", ("query",), ("{factory}/order", "{factory}/state")),
        ("ingress", ("declare_subscriber",), ("{factory}/events",)),
        ("egress", ("reply", "declare_queryable"), ("{factory}/order", "{factory}/state")),
        ("egress", ("put",), ("{factory}/events",)),
    ),
}
# The coordinator: the factory's own keys, and on each of its cells only what contract net
# needs (quotes, the order_add control and its answer, the state, the daemon's token).
_COORDINATOR: tuple[Grant, ...] = (
    ("ingress", ("declare_queryable", "reply"), ("{factory}/order", "{factory}/state")),
    ("ingress", ("put",), ("{factory}/events",)),
    ("ingress", LIVELINESS, ("{factory}/coordinator/*",)),
    ("egress", ("query",), ("{factory}/order", "{factory}/state")),
    ("egress", ("declare_subscriber",), ("{factory}/events",)),
    ("egress", ("liveliness_token", "liveliness_query", "declare_liveliness_subscriber"),
     ("{factory}/coordinator/*",)),
)
_COORDINATOR_PER_CELL: tuple[Grant, ...] = (
    ("ingress", ("query",), ("{cell}/quote", "{cell}/state")),
    ("ingress", ("put",), ("{cell}/control",)),
    ("ingress", ("declare_subscriber",), ("{cell}/events",)),
    ("ingress", ("liveliness_query", "declare_liveliness_subscriber"), ("{cell}/daemon/*",)),
    ("egress", ("reply", "declare_queryable"), ("{cell}/quote", "{cell}/state")),
    ("egress", ("put",), ("{cell}/events",)),
    ("egress", ("declare_subscriber",), ("{cell}/control",)),
    ("egress", ("liveliness_token",), ("{cell}/daemon/*",)),
)


def factory_identity(cell: str, name: str) -> str:
    """A cell identity's certificate common name in a factory: `<cell>.<name>`, so that
    robot1 of one cell is never robot1 of another."""
    return f"{cell}.{name}"


def factory_access_control(factory: str, cells: Mapping[str, Mapping[str, Role]],
                           routers: Iterable[str], coordinator: str = "coordinator"
                           ) -> dict[str, Any]:
    """Zenoh's `access_control` block for a whole factory, default deny: every cell's
    identities (common names `<cell>.<name>`) get their role's grants on their own cell's
    keys only (plus the factory's quote and state keys for daemons and operators); the
    coordinator gets the factory's keys and, cell by cell, quotes, controls, state, events
    and the daemon's token; routers (by name) route everything and speak for nobody."""
    fprefix = FactoryKeys(factory).prefix
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def grant(subject: str, grants: Iterable[tuple[str, Grant]]) -> None:
        ids = []
        for n, (prefix, (flow, messages, keys)) in enumerate(grants):
            ids.append(f"{subject}-{flow}-{n}")
            rules.append({"id": ids[-1], "permission": "allow", "flows": [flow],
                          "messages": list(messages),
                          "key_exprs": [_key(prefix, k, subject, fprefix) for k in keys]})
        subjects.append({"id": subject, "cert_common_names": [subject]})
        policies.append({"id": subject, "rules": ids, "subjects": [subject]})

    for cell, identities in cells.items():
        prefix = Keys(cell).prefix
        for name, role in identities.items():
            if role is Role.ROUTER:
                continue  # a factory's routers are its halls', named below
            cn = factory_identity(cell, name)
            grant(cn, [(prefix, g) for g in _GRANTS[role]] + [
                (prefix, g) for g in _FACTORY_GRANTS.get(role, ())])
    grant(coordinator, [("", g) for g in _COORDINATOR] + [
        (Keys(cell).prefix, g) for cell in cells for g in _COORDINATOR_PER_CELL])
    for router in routers:
        grant(router, [("", g) for g in _GRANTS[Role.ROUTER]])
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def _key(prefix: str, key: str, subject: str, factory: str) -> str:
    """A grant's key: `{cell}`/`{factory}` filled in, a bare key under the cell's prefix,
    `{agent}` the identity's own name within its cell."""
    agent = subject.rpartition(".")[2]
    key = key.format(agent=agent, cell=prefix, factory=factory)
    if key.startswith((f"{ROOT}/", f"{FACTORY_ROOT}/")) or key == "**":
        return key
    return f"{prefix}/{key}"


def check_access_control(block: Any, where: str,
                         error: type[ConfigError] = ConfigError) -> dict[str, Any]:
    """A hand-written `access_control` block, checked for shape and references (Zenoh would
    refuse it at open time with a less helpful message); problems raise `error`."""

    def fail(field: str, problem: str) -> ConfigError:
        return error(where, field, problem)

    if not isinstance(block, dict):
        raise fail("access_control", "must be a mapping")
    extra = sorted(set(block) - {"enabled", "default_permission", "rules", "subjects",
                                 "policies"})
    if extra:
        raise fail("access_control", f"unknown key(s) {', '.join(extra)}")
    if not isinstance(block.get("enabled", False), bool):
        raise fail("access_control.enabled", "must be true or false")
    if block.get("default_permission", "deny") not in ("allow", "deny"):
        raise fail("access_control.default_permission", "must be allow or deny")
    rules = _ids(block, "rules", fail)
    subjects = _ids(block, "subjects", fail)
    for i, rule in enumerate(block.get("rules", [])):
        at = f"access_control.rules[{i}]"
        if rule.get("permission") not in ("allow", "deny"):
            raise fail(f"{at}.permission", "must be allow or deny")
        for key, allowed in (("messages", MESSAGES), ("flows", FLOWS)):
            values = rule.get(key, list(allowed) if key == "flows" else None)
            if not isinstance(values, list) or not values or set(values) - set(allowed):
                raise fail(f"{at}.{key}", f"a non-empty list of {', '.join(allowed)}")
        exprs = rule.get("key_exprs")
        if not isinstance(exprs, list) or not exprs or not all(
                isinstance(k, str) and k for k in exprs):
            raise fail(f"{at}.key_exprs", "a non-empty list of key expressions")
    for i, policy in enumerate(block.get("policies", [])):
        at = f"access_control.policies[{i}]"
        if not isinstance(policy, dict):
            raise fail(at, "must be a mapping")
        for key, known in (("rules", rules), ("subjects", subjects)):
            refs = policy.get(key)
            if not isinstance(refs, list) or not refs:
                raise fail(f"{at}.{key}", "a non-empty list of ids")
            unknown = sorted(set(map(str, refs)) - known)
            if unknown:
                raise fail(f"{at}.{key}", f"unknown id(s) {', '.join(unknown)}")
    return block


def _ids(block: dict, key: str, fail: Callable[[str, str], ConfigError]) -> set[str]:
    entries = block.get(key, [])
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        raise fail(f"access_control.{key}", "must be a list of mappings")
    ids = [e.get("id") for e in entries]
    if not all(isinstance(i, str) and i for i in ids):
        raise fail(f"access_control.{key}", "every entry needs an id (a string)")
    if len(set(ids)) != len(ids):
        raise fail(f"access_control.{key}", "ids must be unique")
    return set(ids)

