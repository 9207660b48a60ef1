"""Loading a cell: `domains/<cell>/cell.yaml` checked field by field into `runtime.cell.model`.

Every check on user input lives here, and every error names the file, the field path and the
problem, so a bad cell never gets as far as the planner.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Any

from runtime.cell.actions import ACTION_NAMES, NO_INFO, NOTHING, SOLO_ACTION_TYPES
from runtime.cell.ids import id_problem
from runtime.cell.model import (
    AGENT_KINDS,
    DEFAULT_DURATIONS,
    OBSTACLE_SHAPES,
    TERMS,
    AdapterChoice,
    Agent,
    AgentKind,
    Cell,
    CellPath,
    Execution,
    Goal,
    Location,
    Obstacle,
    PartType,
    Pin,
    Product,
    Retry,
    RetryPolicy,
)
from runtime.config import FieldReader, describe, load_yaml
from runtime.errors import CellError


def cell_file(path: str | Path) -> Path:
    """Accept a cell directory (holding cell.yaml) or the YAML file itself."""
    p = Path(path)
    return p / "cell.yaml" if p.is_dir() else p


def load_cell(path: str | Path) -> Cell:
    """Load and validate a cell. Raises `CellError` naming file, field and problem."""
    file = cell_file(path)
    return parse_cell(load_yaml(file, CellError), str(file))


def parse_cell(data: Any, file: str) -> Cell:
    r = FieldReader(file, CellError)
    top = r.mapping(data, "(top level)")
    r.only(top, {"cell", "description", "gains", "locations", "paths", "parts", "products",
                 "goal", "agents", "execution", "retry", "pinned", "templates", "obstacles"}, "")
    name = r.text(r.get(top, "cell", ""), "cell")
    if id_problem(name):
        raise r.fail("cell", f"invalid cell id {name!r}: {id_problem(name)} (it names the "
                     "cell's keys on the bus)")

    gains = r.mapping(r.get(top, "gains", "", {}), "gains")
    r.only(gains, {"K_C", "C_H", "C_R", "C_K"}, "gains")
    K_C = r.number(gains.get("K_C", 3.0), "gains.K_C", minimum=0)
    C_H = r.number(gains.get("C_H", 0.2), "gains.C_H", minimum=0)
    C_R = r.number(gains.get("C_R", 1.0), "gains.C_R", minimum=0)
    risk = _risk_table(r, gains.get("C_K", {}), "gains.C_K")

    locations: dict[str, Location] = {}
    for loc, spec in r.mapping(r.get(top, "locations", ""), "locations").items():
        where = f"locations.{loc}"
        spec = r.mapping(spec, where)
        r.only(spec, {"position"}, where)
        locations[loc] = Location(loc, r.vector(r.get(spec, "position", where), f"{where}.position"))
    if not locations:
        raise r.fail("locations", "no locations defined")

    paths: dict[str, CellPath] = {}
    for pname, spec in r.mapping(r.get(top, "paths", "", {}), "paths").items():
        where = f"paths.{pname}"
        if pname in locations:
            raise r.fail(where, f"duplicate id: '{pname}' is already a location")
        spec = r.mapping(spec, where)
        r.only(spec, {"between", "waypoints"}, where)
        ends = r.seq(r.get(spec, "between", where), f"{where}.between")
        if len(ends) != 2:
            raise r.fail(f"{where}.between", f"expected two locations, got {len(ends)}")
        a = r.ref(ends[0], f"{where}.between[0]", locations, "location")
        b = r.ref(ends[1], f"{where}.between[1]", locations, "location")
        if a == b:
            raise r.fail(f"{where}.between", f"a path must join two different locations, got {a} twice")
        mids = [r.vector(w, f"{where}.waypoints[{i}]")
                for i, w in enumerate(r.seq(spec.get("waypoints", []), f"{where}.waypoints"))]
        points = (locations[a].position, *mids, locations[b].position)
        paths[pname] = CellPath(pname, (a, b), points)

    parts: dict[str, PartType] = {}
    for kind, spec in r.mapping(r.get(top, "parts", ""), "parts").items():
        where = f"parts.{kind}"
        spec = r.mapping(spec, where)
        r.only(spec, {"weight", "at", "count"}, where)
        parts[kind] = PartType(
            kind,
            r.number(r.get(spec, "weight", where), f"{where}.weight", minimum=0),
            _supply(r, r.get(spec, "at", where), f"{where}.at", locations),
            r.integer(spec.get("count", 1), f"{where}.count", minimum=1),
        )

    products: dict[str, Product] = {}
    for pname, spec in r.mapping(r.get(top, "products", "", {}), "products").items():
        where = f"products.{pname}"
        if pname in parts:
            raise r.fail(where, f"duplicate id: '{pname}' is already a part")
        spec = r.mapping(spec, where)
        r.only(spec, {"host", "add", "at"}, where)
        host = r.ref(r.get(spec, "host", where), f"{where}.host", parts, "part")
        adds = tuple(r.ref(k, f"{where}.add[{i}]", parts, "part")
                     for i, k in enumerate(r.seq(r.get(spec, "add", where), f"{where}.add")))
        if not adds:
            raise r.fail(f"{where}.add", "a product needs at least one part to add to its host")
        if host in adds:
            raise r.fail(f"{where}.add", f"'{host}' is the host; it cannot also be added")
        at = r.ref(r.get(spec, "at", where), f"{where}.at", locations, "location")
        products[pname] = Product(pname, host, adds, at)
    products = _stage_kinds(products, parts)

    agents: dict[str, Agent] = {}
    for aname, spec in r.mapping(r.get(top, "agents", ""), "agents").items():
        where = f"agents.{aname}"
        if aname in locations or aname in parts or aname in paths:
            raise r.fail(where, f"duplicate id: '{aname}' is already used")
        if id_problem(aname):
            raise r.fail(where, f"invalid agent id {aname!r}: {id_problem(aname)} (it names "
                         "the agent's keys on the bus)")
        agents[aname] = _agent(r, aname, r.mapping(spec, where), where, locations, paths)
    if not agents:
        raise r.fail("agents", "no agents defined")
    _check_reserved(r, parts, products, agents)

    kinds = set(parts) | {s[2] for p in products.values() for s in p.stages()}
    goal: list[Goal] = []
    for i, g in enumerate(r.seq(r.get(top, "goal", ""), "goal")):
        where = f"goal[{i}]"
        g = r.mapping(g, where)
        r.only(g, {"kind", "at", "count"}, where)
        kind = r.ref(r.get(g, "kind", where), f"{where}.kind", kinds, "part or product")
        goal.append(Goal(kind, r.ref(r.get(g, "at", where), f"{where}.at", locations, "location"),
                         r.integer(g.get("count", 1), f"{where}.count", minimum=1)))
    if not goal:
        raise r.fail("goal", "the goal is empty")
    _check_goal_supply(r, goal, parts, products)

    execution = _execution(r, top.get("execution", {}))
    retry = _retry_policy(r, top.get("retry", {}), agents)
    pins = tuple(_pin(r, p, f"pinned[{i}]", agents, locations, paths)
                 for i, p in enumerate(r.seq(top.get("pinned", []), "pinned")))
    templates = r.mapping(top.get("templates", {}), "templates")
    for key, value in templates.items():
        r.text(value, f"templates.{key}")

    obstacles = {oname: _obstacle(r, oname, spec, f"obstacles.{oname}")
                 for oname, spec in r.mapping(top.get("obstacles", {}), "obstacles").items()}

    return Cell(name, file, str(top.get("description", "")), K_C, C_H, C_R, risk, locations,
                paths, parts, products, tuple(goal), agents, execution, pins, dict(templates),
                obstacles, retry)


def _retry_policy(r: FieldReader, data: Any, agents: dict) -> RetryPolicy:
    """`retry: {attempts, backoff, ban: {after_actions, after_seconds} | never, agents:
    {NAME: {attempts, backoff, ban}}}`; an agent's rule starts from the cell's."""
    data = r.mapping(data, "retry")
    r.only(data, {"attempts", "backoff", "ban", "agents"}, "retry")
    default = _retry(r, data, Retry(), "retry")
    own = {}
    for name, spec in r.mapping(data.get("agents", {}), "retry.agents").items():
        where = f"retry.agents.{name}"
        r.ref(name, where, agents, "agent")
        spec = r.mapping(spec, where)
        r.only(spec, {"attempts", "backoff", "ban"}, where)
        own[name] = _retry(r, spec, default, where)
    return RetryPolicy(default, own)


def _retry(r: FieldReader, data: dict, base: Retry, where: str) -> Retry:
    ban_actions, ban_seconds = base.ban_actions, base.ban_seconds
    ban = data.get("ban", ...)
    if ban == "never":
        ban_actions = ban_seconds = None
    elif ban is not ...:
        ban = r.mapping(ban, f"{where}.ban")
        r.only(ban, {"after_actions", "after_seconds"}, f"{where}.ban")
        if not ban:
            raise r.fail(f"{where}.ban", "give after_actions, after_seconds (or both), or "
                         "write `ban: never` for a ban only an operator lifts")
        ban_actions = ban_seconds = None
        if "after_actions" in ban:
            ban_actions = r.integer(ban["after_actions"], f"{where}.ban.after_actions",
                                    minimum=1)
        if "after_seconds" in ban:
            ban_seconds = r.number(ban["after_seconds"], f"{where}.ban.after_seconds",
                                   positive=True)
    return Retry(
        attempts=r.integer(data.get("attempts", base.attempts), f"{where}.attempts", minimum=0),
        backoff=r.number(data.get("backoff", base.backoff), f"{where}.backoff", positive=True),
        ban_actions=ban_actions, ban_seconds=ban_seconds)


_SHAPE_SIZES = {"box": 3, "cylinder": 2, "sphere": 1}


def _obstacle(r: FieldReader, name: str, spec: Any, where: str) -> Obstacle:
    """`{box: [x, y, z] | cylinder: [radius, length] | sphere: radius | mesh: FILE,
    scale: [sx, sy, sz], position: [x, y, z], rpy: [r, p, y]}` in the cell frame."""
    spec = r.mapping(spec, where)
    r.only(spec, {*OBSTACLE_SHAPES, "scale", "position", "rpy"}, where)
    shapes = [k for k in OBSTACLE_SHAPES if k in spec]
    if len(shapes) != 1:
        raise r.fail(where, f"give exactly one shape of {', '.join(OBSTACLE_SHAPES)}, "
                     f"got {len(shapes)}")
    shape = shapes[0]
    position = r.vector(r.get(spec, "position", where), f"{where}.position")
    rpy = r.vector(spec.get("rpy", [0, 0, 0]), f"{where}.rpy")
    mesh = ""
    if shape == "mesh":
        path = (Path(r.file).parent / r.text(spec["mesh"], f"{where}.mesh")).resolve()
        if not path.is_file():
            raise r.fail(f"{where}.mesh", f"no such file: {path}")
        mesh = str(path)
        size = r.vector(spec.get("scale", [1, 1, 1]), f"{where}.scale")
    else:
        if "scale" in spec:
            raise r.fail(f"{where}.scale", "applies to meshes only")
        value = spec[shape]
        size = r.vector(value if isinstance(value, list) else [value], f"{where}.{shape}",
                        _SHAPE_SIZES[shape])
    if any(v <= 0 for v in size):
        raise r.fail(f"{where}.{'scale' if shape == 'mesh' else shape}",
                     f"sizes must be positive, got {list(size)}")
    return Obstacle(name, shape, size, position, rpy, mesh)


def _supply(r: FieldReader, value: Any, where: str, locations: dict) -> tuple[str, ...]:
    """A part kind's supply: one location, or a list of distinct ones."""
    if not isinstance(value, list):
        return (r.ref(value, where, locations, "location"),)
    if not value:
        raise r.fail(where, "expected a location or a list of locations, got an empty list")
    places = [r.ref(v, f"{where}[{i}]", locations, "location") for i, v in enumerate(value)]
    for i, place in enumerate(places):
        if place in places[:i]:
            raise r.fail(f"{where}[{i}]", f"'{place}' is listed twice")
    return tuple(places)


def _risk_table(r: FieldReader, data: Any, where: str) -> dict[str, dict[str, float]]:
    table = {kind: dict.fromkeys(SOLO_ACTION_TYPES, 0.0) for kind in AGENT_KINDS}
    for kind, actions in r.mapping(data, where).items():
        if kind not in AGENT_KINDS:
            raise r.fail(f"{where}.{kind}", f"unknown agent kind (allowed: {', '.join(AGENT_KINDS)})")
        for action, gain in r.mapping(actions, f"{where}.{kind}").items():
            if action not in SOLO_ACTION_TYPES:
                raise r.fail(f"{where}.{kind}.{action}",
                             f"unknown action type (allowed: {', '.join(SOLO_ACTION_TYPES)})")
            table[kind][action] = r.number(gain, f"{where}.{kind}.{action}", minimum=0)
    return table


# The agent fields that only one kind has: a human has no payload, range, base, capability
# map or information requirements (the cost model gives humans F_I = F_R = R_R = 0), a robot
# no strength. Given for the other kind, they would be silently ignored.
_KIND_FIELDS = {
    **dict.fromkeys(("payload", "reach", "base", "reachability", "requires", "knows", "model",
                     "urdf"), AgentKind.ROBOT),
    "strength": AgentKind.HUMAN,
}

# The cost terms a kind does not have (docs/cost-model.md, Terms): a human's F_I, F_R and R_R
# are 0 by definition, a robot has no intersection term. A pin of one would be a silent no-op
# or would put into a total what the model says is not there.
_TERMS_OF_OTHER_KIND = {AgentKind.HUMAN: {"F_I", "F_R", "R_R"}, AgentKind.ROBOT: {"C_I"}}


def _agent(r: FieldReader, name: str, spec: dict, where: str, locations: dict,
           paths: dict) -> Agent:
    r.only(spec, {"kind", "payload", "strength", "reach", "base", "at", "knows", "requires",
                  "risk", "reachability", "model", "urdf", "adapter"}, where)
    kind = r.text(r.get(spec, "kind", where), f"{where}.kind")
    if kind not in AGENT_KINDS:
        raise r.fail(f"{where}.kind", f"unknown agent kind '{kind}' (allowed: robot, human)")
    kind = AgentKind(kind)
    for key in sorted(set(spec) & _KIND_FIELDS.keys()):
        if _KIND_FIELDS[key] is not kind:
            raise r.fail(f"{where}.{key}", f"applies to {_KIND_FIELDS[key]}s only "
                         f"('{name}' is a {kind})")
    limit_key = "payload" if kind == "robot" else "strength"
    limit = r.number(r.get(spec, limit_key, where), f"{where}.{limit_key}", positive=True)
    at = r.ref(r.get(spec, "at", where), f"{where}.at", locations, "location")
    risk = {}
    for action, gain in r.mapping(spec.get("risk", {}), f"{where}.risk").items():
        if action not in SOLO_ACTION_TYPES:
            raise r.fail(f"{where}.risk.{action}",
                         f"unknown action type (allowed: {', '.join(SOLO_ACTION_TYPES)})")
        risk[action] = r.number(gain, f"{where}.risk.{action}", minimum=0)
    adapter = _adapter(r, spec["adapter"], f"{where}.adapter") if "adapter" in spec else None
    if kind == "human":
        return Agent(name, kind, limit, at, risk=risk, adapter=adapter)

    reach = r.number(r.get(spec, "reach", where), f"{where}.reach", positive=True)
    base = r.mapping(spec.get("base", {}), f"{where}.base")
    r.only(base, {"position", "rpy"}, f"{where}.base")
    position = r.vector(base.get("position", [0, 0, 0]), f"{where}.base.position")
    rpy = r.vector(base.get("rpy", [0, 0, 0]), f"{where}.base.rpy")
    knows = frozenset(r.text(k, f"{where}.knows[{i}]")
                      for i, k in enumerate(r.seq(spec.get("knows", []), f"{where}.knows")))
    requires: dict[tuple[str, str], str] = {}
    for action, places in r.mapping(spec.get("requires", {}), f"{where}.requires").items():
        if action not in ("pick", "place"):
            raise r.fail(f"{where}.requires.{action}", "information can be required for pick or place")
        for place, item in r.mapping(places, f"{where}.requires.{action}").items():
            r.ref(place, f"{where}.requires.{action}.{place}", locations, "location")
            requires[(action, place)] = r.text(item, f"{where}.requires.{action}.{place}")
    reach_spec = spec.get("reachability", {})
    computed = reach_spec == "computed"
    given: dict[str, float] = {}
    if not computed:
        for place, d in r.mapping(reach_spec, f"{where}.reachability").items():
            field_ = f"{where}.reachability.{place}"
            if place not in locations and place not in paths:
                raise r.fail(field_, f"unknown location or path '{place}'")
            d = r.number(d, field_, minimum=0)
            if d > 100:
                raise r.fail(field_, f"a reachability index is a percentage (0..100), got {d}")
            given[place] = d
        for loc in locations.values():
            dist = math.dist(loc.position, position)
            if dist <= reach and loc.name not in given:
                raise r.fail(f"{where}.reachability",
                             f"no D for {loc.name}, which is within reach "
                             f"({dist:.3f} m <= {reach} m); give it or say 'computed'")
    model = r.text(spec.get("model", "panda"), f"{where}.model")
    if "urdf" in spec:  # a robot described by its own URDF, relative to the cell file
        if "model" in spec:
            raise r.fail(f"{where}.urdf", "give either model or urdf, not both")
        urdf, _, frame = r.text(spec["urdf"], f"{where}.urdf").partition("#")
        path = (Path(r.file).parent / urdf).resolve()
        if not path.exists():
            raise r.fail(f"{where}.urdf", f"no such file: {path}")
        model = f"{path}#{frame}" if frame else str(path)
    return Agent(name, kind, limit, at, reach, position, rpy, model, knows, requires, risk,
                 computed, given, adapter=adapter)


def _adapter(r: FieldReader, value: Any, where: str) -> AdapterChoice:
    """`adapter: KIND` or `adapter: {kind: KIND, config: FILE, host: ADDRESS}`, the file
    relative to the cell file. Whether KIND exists and fits the agent is the adapter table's
    to say (agents/kinds.py), checked before any team is built."""
    if isinstance(value, str):
        return AdapterChoice(r.text(value, where))
    if not isinstance(value, dict):
        raise r.fail(where, f"expected an adapter kind (e.g. sim) or {{kind: KIND, config: "
                     f"FILE, host: ADDRESS}}, got {describe(value)}")
    r.only(value, {"kind", "config", "host"}, where)
    kind = r.text(r.get(value, "kind", where), f"{where}.kind")
    config = None
    if "config" in value:
        config = (Path(r.file).parent / r.text(value["config"], f"{where}.config")).resolve()
        if not config.is_file():
            raise r.fail(f"{where}.config", f"no such file: {config}")
    host = r.text(value["host"], f"{where}.host") if "host" in value else None
    return AdapterChoice(kind, str(config) if config else None, host)


def _stage_kinds(products: dict[str, Product], parts: dict) -> dict[str, Product]:
    """Name each product's intermediate kinds `<product>_stage<i>`, with a suffix where a part,
    a product or an earlier stage already has that name: every kind needs its own name."""
    taken = {*parts, *products, NOTHING}
    named = {}
    for pname, product in products.items():
        kinds = []
        for i in range(1, len(product.add)):
            base = kind = f"{pname}_stage{i}"
            n = 1
            while kind in taken:
                n += 1
                kind = f"{base}_{n}"
            taken.add(kind)
            kinds.append(kind)
        named[pname] = replace(product, stage_kinds=tuple(kinds))
    return named


def _check_reserved(r: FieldReader, parts: dict, products: dict, agents: dict) -> None:
    """The two names the action library keeps for itself (every other name is free): the kind
    an empty hand carries and the information item every agent has."""
    for section, names in (("parts", parts), ("products", products)):
        if NOTHING in names:
            raise r.fail(f"{section}.{NOTHING}",
                         f"'{NOTHING}' is reserved: it is the kind an empty hand carries")
    for agent in agents.values():
        if NO_INFO in agent.knows:
            raise r.fail(f"agents.{agent.name}.knows",
                         f"'{NO_INFO}' is reserved: it is the information every agent has")
        for (action, place), item in agent.requires.items():
            if item == NO_INFO:
                raise r.fail(f"agents.{agent.name}.requires.{action}.{place}",
                             f"'{NO_INFO}' is reserved: it is the information every agent has")


def _check_goal_supply(r: FieldReader, goal: list[Goal], parts: dict, products: dict) -> None:
    """A goal kind must be a part or something a recipe produces from supplied parts."""
    need: dict[str, int] = {}
    for i, g in enumerate(goal):
        if g.kind in parts:
            need[g.kind] = need.get(g.kind, 0) + g.count
            continue
        product = next((p for p in products.values() if g.kind in {s[2] for s in p.stages()}), None)
        if product is None:
            raise r.fail(f"goal[{i}].kind", f"no recipe produces '{g.kind}'")
        stage = [s[2] for s in product.stages()].index(g.kind)
        for kind in (product.host, *product.add[: stage + 1]):
            need[kind] = need.get(kind, 0) + g.count
    for kind, count in need.items():
        supplied = parts[kind].count * len(parts[kind].supply)
        if supplied < count:
            raise r.fail(f"parts.{kind}.count",
                         f"the goal needs {count} {kind} per cycle, only {supplied} supplied")


def _execution(r: FieldReader, data: Any) -> Execution:
    data = r.mapping(data, "execution")
    for old, new in (("max_retries", "attempts"), ("retry_backoff", "backoff")):
        if old in data:
            raise r.fail(f"execution.{old}", f"moved to the retry policy: write it as "
                         f"`retry: {{{new}: ...}}` (see docs/cells.md)")
    r.only(data, {"durations", "timeout_factor", "heartbeat_period", "heartbeat_timeout",
                  "recovery_grace", "max_order_count", "max_open_goals", "human_timeout"},
           "execution")
    durations = dict(DEFAULT_DURATIONS)
    for action, d in r.mapping(data.get("durations", {}), "execution.durations").items():
        if action not in ACTION_NAMES:
            raise r.fail(f"execution.durations.{action}",
                         f"unknown action (allowed: {', '.join(ACTION_NAMES)})")
        durations[action] = r.number(d, f"execution.durations.{action}", minimum=0)
    period = r.number(data.get("heartbeat_period", 0.5), "execution.heartbeat_period", positive=True)
    timeout = r.number(data.get("heartbeat_timeout", 3.0), "execution.heartbeat_timeout",
                       positive=True)
    if timeout <= period:
        raise r.fail("execution.heartbeat_timeout",
                     f"must exceed heartbeat_period ({period} s), got {timeout} s")
    order = r.integer(data.get("max_order_count", 100), "execution.max_order_count", minimum=1)
    open_goals = r.integer(data.get("max_open_goals", 1000), "execution.max_open_goals",
                           minimum=1)
    if open_goals < order:
        raise r.fail("execution.max_open_goals",
                     f"must be at least max_order_count ({order}), got {open_goals}")
    return Execution(
        durations,
        r.number(data.get("timeout_factor", 4.0), "execution.timeout_factor", positive=True),
        period, timeout,
        recovery_grace=r.number(data.get("recovery_grace", 15.0), "execution.recovery_grace",
                                minimum=0),
        max_order_count=order, max_open_goals=open_goals,
        human_timeout=r.number(data.get("human_timeout", 120.0), "execution.human_timeout",
                               positive=True))


def _pin(r: FieldReader, data: Any, where: str, agents: dict, locations: dict, paths: dict) -> Pin:
    data = r.mapping(data, where)
    r.only(data, {"agents", "actions", "places", "terms", "note"}, where)
    names = [r.ref(a, f"{where}.agents[{i}]", agents, "agent")
             for i, a in enumerate(r.seq(r.get(data, "agents", where), f"{where}.agents"))]
    actions = []
    for i, a in enumerate(r.seq(r.get(data, "actions", where), f"{where}.actions")):
        if a not in SOLO_ACTION_TYPES:
            raise r.fail(f"{where}.actions[{i}]",
                         f"unknown action type '{a}' (allowed: {', '.join(SOLO_ACTION_TYPES)})")
        actions.append(a)
    places = []
    for i, p in enumerate(r.seq(r.get(data, "places", where), f"{where}.places")):
        p = r.text(p, f"{where}.places[{i}]")
        wanted = paths if actions and all(a == "move" for a in actions) else locations
        if p not in wanted:
            what = "path" if wanted is paths else "location"
            raise r.fail(f"{where}.places[{i}]", f"unknown {what} '{p}' for {'/'.join(actions)}")
        places.append(p)
    terms = {}
    for term, value in r.mapping(r.get(data, "terms", where), f"{where}.terms").items():
        if term not in TERMS:
            raise r.fail(f"{where}.terms.{term}", f"unknown term (allowed: {', '.join(TERMS)})")
        terms[term] = math.inf if value in ("inf", "infinity") else r.number(
            value, f"{where}.terms.{term}", minimum=0)
        for agent in names:
            kind = agents[agent].kind
            if term in _TERMS_OF_OTHER_KIND[kind]:
                raise r.fail(f"{where}.terms.{term}", f"is not a term of a {kind}'s cost "
                             f"('{agent}' is a {kind}; see docs/cost-model.md, Terms)")
    return Pin(frozenset(names), frozenset(actions), frozenset(places), terms)
