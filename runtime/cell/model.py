"""The cell model: typed, immutable objects for agents, parts, locations, paths and gains.

Everything downstream (costs, PDDL, planning, dispatch) reads these objects and never the YAML;
`runtime.cell.loader` builds them and holds every check on user input.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any


class AgentKind(StrEnum):
    ROBOT = "robot"
    HUMAN = "human"


AGENT_KINDS = tuple(str(k) for k in AgentKind)
TERMS = ("F_S", "F_I", "F_R", "R_R", "C_I", "C_S")
DEFAULT_DURATIONS = {"pick": 3.0, "place": 3.0, "assemble": 4.0, "move": 6.0, "cooperate": 10.0}
Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Location:
    name: str
    position: Vec3


@dataclass(frozen=True)
class CellPath:
    """A path between two locations; `points` are all waypoints, endpoints included."""

    name: str
    ends: tuple[str, str]
    points: tuple[Vec3, ...]


OBSTACLE_SHAPES = ("box", "cylinder", "sphere", "mesh")


@dataclass(frozen=True)
class Obstacle:
    """A static solid in the cell frame (`obstacles:` in the cell file): the table, a column, a
    fixture. Capability maps count a direction only if the arm's pose clears every obstacle."""

    name: str
    shape: str  # one of OBSTACLE_SHAPES
    # box: edge lengths x, y, z; cylinder: radius, length (along its z); sphere: radius;
    # mesh: scale x, y, z
    size: tuple[float, ...]
    position: Vec3
    rpy: Vec3 = (0.0, 0.0, 0.0)
    mesh: str = ""  # mesh file (absolute path), for shape "mesh"


@dataclass(frozen=True)
class PartType:
    """A raw part kind. It may be supplied at several places (`at: [shelf_a, shelf_b]` in the
    cell), `count` per cycle at each; the planner takes each part from the cheapest source."""

    name: str
    weight: float
    supply: tuple[str, ...]  # supply locations, at least one, each listed once
    count: int  # per cycle, at each supply location


@dataclass(frozen=True)
class Product:
    """A recipe: `add` kinds are mounted onto a `host` part at location `at`, in order."""

    name: str
    host: str
    add: tuple[str, ...]
    at: str
    # the kinds between host and product; the loader names them so that no name of the cell
    # is taken (default `<name>_stage<i>`)
    stage_kinds: tuple[str, ...] = ()

    def stages(self) -> list[tuple[str, str, str]]:
        """(host kind before, added kind, kind after) for each mounting step."""
        middle = self.stage_kinds or [f"{self.name}_stage{i}" for i in range(1, len(self.add))]
        kinds = [self.host, *middle, self.name]
        return [(kinds[i], self.add[i], kinds[i + 1]) for i in range(len(self.add))]


@dataclass(frozen=True)
class AdapterChoice:
    """Which adapter stands for an agent when a team is built (`adapter:` in the cell file,
    or `--franka` on the command line). agents/kinds.py holds the kinds and checks a choice
    against them: this layer sits below the agents and only reads the field."""

    kind: str
    config: str | None = None  # the adapter's own file (absolute), e.g. a Franka arm file
    host: str | None = None  # overrides the address that file gives


@dataclass(frozen=True)
class Agent:
    name: str
    kind: AgentKind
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
    # place -> D at each of its points, from a capability map (runtime.robots.capability
    # fills it in, so that the planning layer never loads kinematics itself)
    mapped_reachability: dict[str, tuple[float, ...]] = field(default_factory=dict)
    # place -> the obstacles (or other robots) that lower its mapped D, where any do
    lowered_by: dict[str, tuple[str, ...]] = field(default_factory=dict)
    adapter: AdapterChoice | None = None  # None: the default adapter of its kind

    @property
    def is_robot(self) -> bool:
        return self.kind is AgentKind.ROBOT

    def in_reach(self, point: Vec3) -> bool:
        """Inside the range sphere around the base (always, for a human)."""
        return math.dist(point, self.base_position) <= self.reach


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
    """How the daemon runs the cell (`execution:` in the cell file; defaults in the loader)."""

    durations: dict[str, float]
    timeout_factor: float
    heartbeat_period: float
    heartbeat_timeout: float
    recovery_grace: float = 15.0  # s an unreachable agent keeps its actions before it is lost
    max_order_count: int = 100  # goal units one order may add
    max_open_goals: int = 1000  # goal units not yet reached, orders included
    human_timeout: float = 120.0  # wall-clock s a worker has for an order (never time-scaled)


@dataclass(frozen=True)
class Retry:
    """What one agent's failure costs it. `attempts`: the same failure in a row before the
    agent goes out of service (until an operator puts it back); `backoff`: seconds before a
    failed agent gets work again, doubling per failure; a failure bans its (agent, action,
    place) from plans until `ban_actions` other actions have succeeded or `ban_seconds` have
    passed, whichever comes first (both None: until an operator lifts it)."""

    attempts: int = 3
    backoff: float = 1.0
    ban_actions: int | None = 10
    ban_seconds: float | None = 60.0

    def describe(self) -> str:
        until = [f"{self.ban_actions} other actions succeeded"] if self.ban_actions else []
        until += [f"{self.ban_seconds:g} s passed"] if self.ban_seconds else []
        ban = " or ".join(until) if until else "an operator lifts it"
        return (f"out of service after {self.attempts} failure(s) in a row; back-off "
                f"{self.backoff:g} s, doubling; a failed place banned until {ban}")


@dataclass(frozen=True)
class RetryPolicy:
    """The cell's retry policy (`retry:` in the cell file): one rule, and agents' own."""

    default: Retry = field(default_factory=Retry)
    agents: dict[str, Retry] = field(default_factory=dict)

    def of(self, agent: str) -> Retry:
        return self.agents.get(agent, self.default)


def ban_until(ban: dict[str, Any]) -> str:
    """When a ban the policy set ends, as its record (`until_done`: successes in all,
    `until`: a wall-clock stamp) says: `until 12 actions succeeded in all or 14:02:10`. The
    console, the dashboard and the shift report all say it in these words."""
    until = [f"{ban['until_done']} actions succeeded in all"] if ban.get("until_done") else []
    until += [time.strftime("%H:%M:%S", time.localtime(ban["until"]))] if ban.get("until") else []
    return "until " + " or ".join(until) if until else "until an operator lifts it"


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
    paths: dict[str, CellPath]
    parts: dict[str, PartType]
    products: dict[str, Product]
    goal: tuple[Goal, ...]
    agents: dict[str, Agent]
    execution: Execution
    pins: tuple[Pin, ...]
    hmi_templates: dict[str, str]
    obstacles: dict[str, Obstacle] = field(default_factory=dict)
    retry: RetryPolicy = field(default_factory=RetryPolicy)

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
