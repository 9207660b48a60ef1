"""The cell model: `domains/<cell>/cell.yaml` loaded into typed, validated objects.

Everything downstream (costs, PDDL, planning, dispatch) reads these objects and never the YAML,
so every check on user input lives here and names the file, the field path and the problem.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from runtime.errors import CellError

ACTIONS = ("pick", "place", "move")
AGENT_KINDS = ("robot", "human")
TERMS = ("F_S", "F_I", "F_R", "R_R", "C_I", "C_S")
EXECUTED_ACTIONS = ("pick", "place", "assemble", "move", "cooperate")
DEFAULT_DURATIONS = {"pick": 3.0, "place": 3.0, "assemble": 4.0, "move": 6.0, "cooperate": 10.0}
Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Location:
    name: str
    position: Vec3


@dataclass(frozen=True)
class Path_:
    """A path between two locations; `points` are all waypoints, endpoints included."""

    name: str
    ends: tuple[str, str]
    points: tuple[Vec3, ...]


@dataclass(frozen=True)
class PartType:
    name: str
    weight: float
    at: str
    count: int  # per cycle


@dataclass(frozen=True)
class Product:
    """A recipe: `add` kinds are mounted onto a `host` part at location `at`, in order."""

    name: str
    host: str
    add: tuple[str, ...]
    at: str

    def stages(self) -> list[tuple[str, str, str]]:
        """(host kind before, added kind, kind after) for each mounting step."""
        kinds = [self.host] + [f"{self.name}_stage{i}" for i in range(1, len(self.add))]
        kinds.append(self.name)
        return [(kinds[i], self.add[i], kinds[i + 1]) for i in range(len(self.add))]


@dataclass(frozen=True)
class Agent:
    name: str
    kind: str  # robot | human
    limit: float  # payload (robot) or strength limit (human), kg
    at: str
    reach: float = math.inf  # robots: radius of the range sphere around the base, m
    base_position: Vec3 = (0.0, 0.0, 0.0)
    base_rpy: Vec3 = (0.0, 0.0, 0.0)
    robot_model: str = "panda"
    knows: frozenset[str] = frozenset()
    requires: dict[tuple[str, str], str] = field(default_factory=dict)  # (action, place) -> item
    risk: dict[str, float] = field(default_factory=dict)  # C_K per action type
    computed_reachability: bool = False
    reachability: dict[str, float] = field(default_factory=dict)  # place -> D (given)

    @property
    def is_robot(self) -> bool:
        return self.kind == "robot"


@dataclass(frozen=True)
class Goal:
    kind: str
    at: str
    count: int  # per cycle


@dataclass(frozen=True)
class Pin:
    agents: frozenset[str]
    actions: frozenset[str]
    places: frozenset[str]
    terms: dict[str, float]


@dataclass(frozen=True)
class Execution:
    durations: dict[str, float]
    timeout_factor: float
    heartbeat_period: float
    heartbeat_timeout: float


@dataclass(frozen=True)
class Cell:
    name: str
    source: str
    description: str
    K_C: float
    C_H: float
    C_R: float
    risk: dict[str, dict[str, float]]  # agent kind -> action -> C_K
    locations: dict[str, Location]
    paths: dict[str, Path_]
    parts: dict[str, PartType]
    products: dict[str, Product]
    goal: tuple[Goal, ...]
    agents: dict[str, Agent]
    execution: Execution
    pins: tuple[Pin, ...]
    hmi_templates: dict[str, str]

    def weight(self, kind: str) -> float:
        """Weight of a part kind, including every stage of a product (host plus mounted parts)."""
        if kind in self.parts:
            return self.parts[kind].weight
        for product in self.products.values():
            for i, (_, _, after) in enumerate(product.stages()):
                if after == kind:
                    mounted = product.add[: i + 1]
                    return self.parts[product.host].weight + sum(
                        self.parts[k].weight for k in mounted
                    )
        raise KeyError(kind)

    def kinds(self) -> list[str]:
        """Every kind a part can have: raw parts, intermediate stages and products."""
        out = list(self.parts)
        for product in self.products.values():
            out += [after for _, _, after in product.stages()]
        return out

    def place_points(self, place: str) -> tuple[Vec3, ...]:
        """The points an action at `place` touches: one for a location, all waypoints of a path."""
        if place in self.locations:
            return (self.locations[place].position,)
        return self.paths[place].points

    def duration(self, action: str) -> float:
        return self.execution.durations[action]

    def timeout(self, action: str) -> float:
        return self.execution.durations[action] * self.execution.timeout_factor


class _Reader:
    """Typed access to a YAML mapping that reports the field path on every error."""

    def __init__(self, file: str) -> None:
        self.file = file

    def fail(self, where: str, problem: str) -> CellError:
        return CellError(self.file, where, problem)

    def mapping(self, value: Any, where: str) -> dict:
        if not isinstance(value, dict):
            raise self.fail(where, f"expected a mapping, got {_describe(value)}")
        return value

    def seq(self, value: Any, where: str) -> list:
        if not isinstance(value, list):
            raise self.fail(where, f"expected a list, got {_describe(value)}")
        return value

    def get(self, data: dict, key: str, where: str, default: Any = ...) -> Any:
        if key not in data:
            if default is ...:
                raise self.fail(f"{where}.{key}" if where else key, "is missing")
            return default
        return data[key]

    def number(self, value: Any, where: str, *, minimum: float | None = None,
               positive: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(where, f"expected a number, got {_describe(value)}")
        if math.isnan(value):
            raise self.fail(where, "is NaN")
        if positive and value <= 0:
            raise self.fail(where, f"must be positive, got {value}")
        if minimum is not None and value < minimum:
            raise self.fail(where, f"must be >= {minimum}, got {value}")
        return float(value)

    def integer(self, value: Any, where: str, *, minimum: int = 0) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(where, f"expected a whole number, got {_describe(value)}")
        if value < minimum:
            raise self.fail(where, f"must be >= {minimum}, got {value}")
        return value

    def text(self, value: Any, where: str) -> str:
        if not isinstance(value, str) or not value:
            raise self.fail(where, f"expected a name, got {_describe(value)}")
        return value

    def vec3(self, value: Any, where: str) -> Vec3:
        items = self.seq(value, where)
        if len(items) != 3:
            raise self.fail(where, f"expected [x, y, z], got {len(items)} values")
        return tuple(self.number(v, f"{where}[{i}]") for i, v in enumerate(items))  # type: ignore

    def ref(self, value: Any, where: str, known: dict | set, what: str) -> str:
        name = self.text(value, where)
        if name not in known:
            choices = ", ".join(sorted(known)) or "none defined"
            raise self.fail(where, f"unknown {what} '{name}' (known: {choices})")
        return name

    def only(self, data: dict, allowed: set[str], where: str) -> None:
        extra = sorted(set(data) - allowed)
        if extra:
            raise self.fail(f"{where}.{extra[0]}" if where else extra[0],
                            f"unknown field (allowed: {', '.join(sorted(allowed))})")


def _describe(value: Any) -> str:
    return f"{type(value).__name__} {value!r}" if value is not None else "nothing"


def cell_file(path: str | Path) -> Path:
    """Accept a cell directory (holding cell.yaml) or the YAML file itself."""
    p = Path(path)
    return p / "cell.yaml" if p.is_dir() else p


def load_cell(path: str | Path) -> Cell:
    """Load and validate a cell. Raises `CellError` naming file, field and problem."""
    file = cell_file(path)
    if not file.exists():
        raise CellError(str(file), "(file)", "does not exist")
    try:
        data = yaml.safe_load(file.read_text())
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark else "(file)"
        raise CellError(str(file), where, f"not valid YAML: {getattr(err, 'problem', err)}") from None
    return parse_cell(data, str(file))


def parse_cell(data: Any, file: str) -> Cell:
    r = _Reader(file)
    top = r.mapping(data, "(top level)")
    r.only(top, {"cell", "description", "gains", "locations", "paths", "parts", "products",
                 "goal", "agents", "execution", "pinned", "templates"}, "")
    name = r.text(r.get(top, "cell", ""), "cell")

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
        locations[loc] = Location(loc, r.vec3(r.get(spec, "position", where), f"{where}.position"))
    if not locations:
        raise r.fail("locations", "no locations defined")

    paths: dict[str, Path_] = {}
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
        mids = [r.vec3(w, f"{where}.waypoints[{i}]")
                for i, w in enumerate(r.seq(spec.get("waypoints", []), f"{where}.waypoints"))]
        points = (locations[a].position, *mids, locations[b].position)
        paths[pname] = Path_(pname, (a, b), points)

    parts: dict[str, PartType] = {}
    for kind, spec in r.mapping(r.get(top, "parts", ""), "parts").items():
        where = f"parts.{kind}"
        spec = r.mapping(spec, where)
        r.only(spec, {"weight", "at", "count"}, where)
        parts[kind] = PartType(
            kind,
            r.number(r.get(spec, "weight", where), f"{where}.weight", minimum=0),
            r.ref(r.get(spec, "at", where), f"{where}.at", locations, "location"),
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

    agents: dict[str, Agent] = {}
    for aname, spec in r.mapping(r.get(top, "agents", ""), "agents").items():
        where = f"agents.{aname}"
        if aname in locations or aname in parts or aname in paths:
            raise r.fail(where, f"duplicate id: '{aname}' is already used")
        agents[aname] = _agent(r, aname, r.mapping(spec, where), where, locations, paths)
    if not agents:
        raise r.fail("agents", "no agents defined")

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
    pins = tuple(_pin(r, p, f"pinned[{i}]", agents, locations, paths)
                 for i, p in enumerate(r.seq(top.get("pinned", []), "pinned")))
    templates = r.mapping(top.get("templates", {}), "templates")
    for key, value in templates.items():
        r.text(value, f"templates.{key}")

    return Cell(name, file, str(top.get("description", "")), K_C, C_H, C_R, risk, locations,
                paths, parts, products, tuple(goal), agents, execution, pins, dict(templates))


def _risk_table(r: _Reader, data: Any, where: str) -> dict[str, dict[str, float]]:
    table = {kind: dict.fromkeys(ACTIONS, 0.0) for kind in AGENT_KINDS}
    for kind, actions in r.mapping(data, where).items():
        if kind not in AGENT_KINDS:
            raise r.fail(f"{where}.{kind}", f"unknown agent kind (allowed: {', '.join(AGENT_KINDS)})")
        for action, gain in r.mapping(actions, f"{where}.{kind}").items():
            if action not in ACTIONS:
                raise r.fail(f"{where}.{kind}.{action}",
                             f"unknown action type (allowed: {', '.join(ACTIONS)})")
            table[kind][action] = r.number(gain, f"{where}.{kind}.{action}", minimum=0)
    return table


def _agent(r: _Reader, name: str, spec: dict, where: str, locations: dict,
           paths: dict) -> Agent:
    r.only(spec, {"kind", "payload", "strength", "reach", "base", "at", "knows", "requires",
                  "risk", "reachability", "model", "urdf"}, where)
    kind = r.text(r.get(spec, "kind", where), f"{where}.kind")
    if kind not in AGENT_KINDS:
        raise r.fail(f"{where}.kind", f"unknown agent kind '{kind}' (allowed: robot, human)")
    limit_key = "payload" if kind == "robot" else "strength"
    limit = r.number(r.get(spec, limit_key, where), f"{where}.{limit_key}", positive=True)
    at = r.ref(r.get(spec, "at", where), f"{where}.at", locations, "location")
    risk = {}
    for action, gain in r.mapping(spec.get("risk", {}), f"{where}.risk").items():
        if action not in ACTIONS:
            raise r.fail(f"{where}.risk.{action}", f"unknown action type (allowed: {', '.join(ACTIONS)})")
        risk[action] = r.number(gain, f"{where}.risk.{action}", minimum=0)
    if kind == "human":
        for key in ("reach", "base", "reachability", "requires", "knows", "model", "urdf"):
            if key in spec:
                raise r.fail(f"{where}.{key}", "applies to robots only")
        return Agent(name, kind, limit, at, risk=risk)

    reach = r.number(r.get(spec, "reach", where), f"{where}.reach", positive=True)
    base = r.mapping(spec.get("base", {}), f"{where}.base")
    r.only(base, {"position", "rpy"}, f"{where}.base")
    position = r.vec3(base.get("position", [0, 0, 0]), f"{where}.base.position")
    rpy = r.vec3(base.get("rpy", [0, 0, 0]), f"{where}.base.rpy")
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
                 computed, given)


def _check_goal_supply(r: _Reader, goal: list[Goal], parts: dict, products: dict) -> None:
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
        if parts[kind].count < count:
            raise r.fail(f"parts.{kind}.count",
                         f"the goal needs {count} {kind} per cycle, only {parts[kind].count} supplied")


def _execution(r: _Reader, data: Any) -> Execution:
    data = r.mapping(data, "execution")
    r.only(data, {"durations", "timeout_factor", "heartbeat_period", "heartbeat_timeout"}, "execution")
    durations = dict(DEFAULT_DURATIONS)
    for action, d in r.mapping(data.get("durations", {}), "execution.durations").items():
        if action not in EXECUTED_ACTIONS:
            raise r.fail(f"execution.durations.{action}",
                         f"unknown action (allowed: {', '.join(EXECUTED_ACTIONS)})")
        durations[action] = r.number(d, f"execution.durations.{action}", minimum=0)
    period = r.number(data.get("heartbeat_period", 0.5), "execution.heartbeat_period", positive=True)
    timeout = r.number(data.get("heartbeat_timeout", 3.0), "execution.heartbeat_timeout",
                       positive=True)
    if timeout <= period:
        raise r.fail("execution.heartbeat_timeout",
                     f"must exceed heartbeat_period ({period} s), got {timeout} s")
    return Execution(durations,
                     r.number(data.get("timeout_factor", 4.0), "execution.timeout_factor",
                              positive=True), period, timeout)


def _pin(r: _Reader, data: Any, where: str, agents: dict, locations: dict, paths: dict) -> Pin:
    data = r.mapping(data, where)
    r.only(data, {"agents", "actions", "places", "terms", "note"}, where)
    names = [r.ref(a, f"{where}.agents[{i}]", agents, "agent")
             for i, a in enumerate(r.seq(r.get(data, "agents", where), f"{where}.agents"))]
    actions = []
    for i, a in enumerate(r.seq(r.get(data, "actions", where), f"{where}.actions")):
        if a not in ACTIONS:
            raise r.fail(f"{where}.actions[{i}]",
                         f"unknown action type '{a}' (allowed: {', '.join(ACTIONS)})")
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
    return Pin(frozenset(names), frozenset(actions), frozenset(places), terms)
