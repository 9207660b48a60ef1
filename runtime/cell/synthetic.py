"""Seeded random valid cells, for testing the planner on inputs nobody tuned it for.

`random_cell(seed, ...)` writes a cell document (what `cell.yaml` holds) that `parse_cell`
accepts: one product of 1 to 4 stages (or a raw part to move), parts on one or two shelves,
robots with random bases, ranges, reachability indices, information they need and pinned
terms, workers of random strength, paths in a star around the assembly place and a few more.
Nothing guarantees that the goal can be reached: a cell where no agent can carry the host is
valid, and a planner must say so. The same seed gives the same cell, on any machine.

`benchmark_cell(robots, workers)` is the larger, regular cell of the planning benchmark:
one line where every arm serves its own shelf and the jig, and workers carry the products.
"""

from __future__ import annotations

import math
import random
from typing import Any

_GAINS = {"K_C": 3.0, "C_H": 0.2, "C_R": 1.0,
          "C_K": {"robot": {"pick": 0.4, "place": 0.4, "move": 0.6},
                  "human": {"pick": 0.1, "place": 0.1, "move": 0.4}}}
_D_CHOICES = (0, 10, 35, 55, 70, 85, 96)


def random_cell(seed: int, *, agents: tuple[int, int] = (2, 12), kinds: tuple[int, int] = (1, 5),
                stages: tuple[int, int] = (1, 4)) -> dict[str, Any]:
    """A random valid cell document; ranges are inclusive (agents 2-12, kinds 1-5, product
    stages 1-4 by default; kinds bound stages: k kinds make at most k - 1 stages)."""
    rng = random.Random(seed)
    n_kinds = rng.randint(*kinds)
    n_stages = min(n_kinds - 1, rng.randint(*stages)) if n_kinds > 1 else 0
    n_kinds = n_stages + 1
    names = [f"k{i}" for i in range(n_kinds)]
    locations: dict[str, dict] = {"jig": {"position": [0.0, 0.0, 0.1]},
                                  "out": {"position": _polar(rng, 0.6, 1.4)}}
    paths: dict[str, dict] = {"out_path": {"between": ["jig", "out"]}}
    parts: dict[str, dict] = {}
    for kind in names:
        shelves = [f"{kind}_shelf"] + ([f"{kind}_shelf2"] if rng.random() < 0.3 else [])
        for shelf in shelves:
            locations[shelf] = {"position": _polar(rng, 0.3, 1.2)}
            paths[f"{shelf}_path"] = {"between": [shelf, "jig"]}
        parts[kind] = {"weight": round(rng.uniform(0.1, 4.0), 2),
                       "at": shelves[0] if len(shelves) == 1 else shelves}
    spots = [n for n in locations if n != "jig"]
    for i in range(rng.randint(0, 2)):  # a few shortcuts besides the star
        a, b = rng.sample(spots, 2)
        paths[f"extra_{i}"] = {"between": [a, b]}
    doc: dict[str, Any] = {"cell": f"random_{seed}", "description": f"random cell, seed {seed}",
                           "gains": _GAINS, "locations": locations, "paths": paths,
                           "parts": parts}
    if n_stages:
        doc["products"] = {"product": {"host": names[0], "add": names[1:], "at": "jig"}}
        goal_kind = "product"
    else:
        goal_kind = names[0]
    doc["goal"] = [{"kind": goal_kind, "at": "out", "count": 1}]
    n_agents = rng.randint(*agents)
    n_robots = rng.randint(1 if n_agents > 1 else 0, n_agents - 1)
    doc["agents"] = {}
    for i in range(n_robots):
        doc["agents"][f"robot{i + 1}"] = _robot(rng, locations, paths, names)
    for i in range(n_agents - n_robots):
        doc["agents"][f"worker{i + 1}"] = {"kind": "human",
                                           "strength": round(rng.uniform(3.0, 25.0), 1),
                                           "at": rng.choice(list(locations))}
    pins = _pins(rng, doc)
    if pins:
        doc["pinned"] = pins
    return doc


def _polar(rng: random.Random, lo: float, hi: float) -> list[float]:
    r, a = rng.uniform(lo, hi), rng.uniform(0, 2 * math.pi)
    return [round(r * math.cos(a), 3), round(r * math.sin(a), 3), 0.1]


def _robot(rng: random.Random, locations: dict, paths: dict, kinds: list[str]) -> dict:
    base = _polar(rng, 0.0, 0.8)[:2] + [0.0]
    reach = round(rng.uniform(0.6, 1.6), 2)
    reachability = {}
    for name, loc in locations.items():
        if math.dist(loc["position"], base) <= reach:
            reachability[name] = rng.choice(_D_CHOICES)
    for name, path in paths.items():
        if rng.random() < 0.3 and all(e in reachability for e in path["between"]):
            reachability[name] = rng.choice(_D_CHOICES)
    robot: dict[str, Any] = {"kind": "robot", "payload": round(rng.uniform(0.5, 5.0), 1),
                             "reach": reach, "base": {"position": base},
                             "at": rng.choice(list(locations)), "reachability": reachability}
    requires: dict[str, dict] = {}
    if rng.random() < 0.35:
        requires["place"] = {"jig": "pose_at_jig"}
    if rng.random() < 0.15:
        requires["pick"] = {f"{rng.choice(kinds)}_shelf": "shelf_map"}
    if requires:
        robot["requires"] = requires
    if requires and rng.random() < 0.2:
        robot["knows"] = ["pose_at_jig"]
    return robot


def _pins(rng: random.Random, doc: dict) -> list[dict]:
    """A few pinned terms, of the kinds the paper's Table I pins: a robot's R_R, C_S or F_R,
    a worker's C_S or C_I."""
    pins = []
    for name, agent in doc["agents"].items():
        if rng.random() > 0.25:
            continue
        action = rng.choice(["pick", "place"])
        place = rng.choice(list(doc["locations"]))
        if agent["kind"] == "robot":
            terms = rng.choice([{"R_R": 0}, {"C_S": round(rng.uniform(0, 1.5), 3)}, {"F_R": 0}])
        else:
            terms = rng.choice([{"C_S": round(rng.uniform(0, 1.5), 3)}, {"C_I": 0}])
        pins.append({"agents": [name], "actions": [action], "places": [place], "terms": terms})
    return pins


def benchmark_cell(robots: int, workers: int) -> dict[str, Any]:
    """A regular line for scaling: `robots` arms in a row, each with its own shelf of one of
    the product's kinds (three stages on a frame, taken in turn), all reaching the jig; every
    third arm must be guided once; `workers` walk anywhere."""
    kinds = ["frame", "axle", "wheel", "cap"]
    locations = {"jig": {"position": [0.0, 0.0, 0.1]}, "dispatch": {"position": [0.0, 1.6, 0.1]}}
    paths = {"out_path": {"between": ["jig", "dispatch"]}}
    agents: dict[str, Any] = {}
    parts: dict[str, dict] = {}
    for i in range(robots):
        kind = kinds[i % len(kinds)]
        shelf = f"shelf_{i + 1}"
        angle = math.pi + math.pi * (i + 0.5) / robots
        shelf_at = [round(0.9 * math.cos(angle), 3), round(0.9 * math.sin(angle), 3), 0.1]
        base = [round(0.45 * math.cos(angle), 3), round(0.45 * math.sin(angle), 3), 0.0]
        locations[shelf] = {"position": shelf_at}
        paths[f"{shelf}_path"] = {"between": [shelf, "jig"]}
        parts.setdefault(kind, {"weight": [2.5, 1.2, 0.8, 0.2][kinds.index(kind)], "at": []})
        parts[kind]["at"].append(shelf)
        robot: dict[str, Any] = {"kind": "robot", "payload": 3.0, "reach": 0.6,
                                 "base": {"position": base}, "at": shelf,
                                 "reachability": {shelf: 90, "jig": 60 + (i * 7) % 30,
                                                  f"{shelf}_path": 75}}
        if i % 3 == 2:
            robot["requires"] = {"place": {"jig": "pose_at_jig"}}
        agents[f"arm_{i + 1}"] = robot
    for robot in agents.values():  # a neighbour's shelf within reach is poorly reachable
        for name, loc in locations.items():
            if math.dist(loc["position"], robot["base"]["position"]) <= robot["reach"]:
                robot["reachability"].setdefault(name, 30)
    for kind in kinds:  # every kind on a shelf of its own, for cells with few arms
        if kind not in parts:
            shelf = f"{kind}_rack"
            locations[shelf] = {"position": [1.2, round(-0.4 * kinds.index(kind), 3), 0.1]}
            paths[f"{shelf}_path"] = {"between": [shelf, "jig"]}
            parts[kind] = {"weight": [2.5, 1.2, 0.8, 0.2][kinds.index(kind)], "at": [shelf]}
    for i in range(workers):
        agents[f"worker_{i + 1}"] = {"kind": "human", "strength": 20.0,
                                     "at": "dispatch" if i % 2 else "jig"}
    return {"cell": f"line_{robots}r{workers}w",
            "description": f"{robots} arms and {workers} workers build carts on one line",
            "gains": _GAINS, "locations": locations, "paths": paths, "parts": parts,
            "products": {"cart": {"host": "frame", "add": ["axle", "wheel", "cap"], "at": "jig"}},
            "goal": [{"kind": "cart", "at": "dispatch", "count": 1}], "agents": agents}
