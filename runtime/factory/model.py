"""A factory file: the cells, the routers of the mesh and who attaches where, the products the
factory takes orders for and how orders are routed, checked field by field.

    factory: demo_factory
    routers:                       # router-mode Zenoh sessions, meshed by their connect lists
      hall_a: {listen: tcp/127.0.0.1:7451}
      hall_b: {listen: tcp/127.0.0.1:7452, connect: [hall_a]}
    cells:                         # the key is the cell's name on the bus
      paper_cell: {dir: ../paper_cell, routers: [hall_a, hall_b]}
      line_b: {dir: ../paper_cell, routers: [hall_b]}       # a second line of the same cell
    coordinator: {routers: [hall_a, hall_b]}
    products:                      # what the factory takes orders for
      finished_part: {}            # delivered where each cell's goal puts it
      gearbox: {at: {three_stage: outbox}}
    routing: {choose: cost, quote_timeout: 2.0}

Every error names the file, the field and what is wrong (`FactoryError`, exit 2), as a cell
file's do. Cells are loaded by the caller (`Factory.cells` holds each cell's folder), so the
CLI applies capability maps where a cell asks for them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from runtime.bus.config import BusConfig, BusConfigError
from runtime.cell.ids import id_problem
from runtime.cell.loader import cell_file, load_cell
from runtime.cell.model import Cell
from runtime.config import FieldReader, load_yaml
from runtime.errors import ConfigError

FACTORY_FILE = "factory.yaml"
CHOICES = ("cost", "completion")  # what picks the best quote; the other breaks ties


class FactoryError(ConfigError):
    """Bad factory input."""


@dataclass(frozen=True)
class Router:
    name: str
    listen: tuple[str, ...]
    connect: tuple[str, ...]  # other routers of the mesh, by name


@dataclass(frozen=True)
class CellEntry:
    name: str  # the cell's name on the bus (the file's own `cell:` unless renamed here)
    dir: Path
    routers: tuple[str, ...]  # the routers it connects to, in order of preference
    cycles: int  # the cell's own goal this many times before any order (default 0)


@dataclass(frozen=True)
class Routing:
    choose: str  # "cost": the least marginal cost wins; "completion": the soonest done
    quote_timeout: float  # s the coordinator waits for quotes


@dataclass(frozen=True)
class Factory:
    name: str
    source: str
    description: str
    routers: dict[str, Router]
    cells: dict[str, CellEntry]
    coordinator_routers: tuple[str, ...]
    products: dict[str, dict[str, str]]  # product kind -> cell -> where it is delivered
    routing: Routing

    def makers(self, kind: str) -> dict[str, str]:
        """The cells that make `kind` and where each delivers it."""
        return dict(self.products.get(kind, {}))

    def endpoints(self, routers: tuple[str, ...], secure: bool = False) -> list[str]:
        """The listen endpoints of `routers`, in order (as tls/ when `secure`)."""
        return [_tls(ep) if secure else ep for r in routers for ep in self.routers[r].listen]

    def client_config(self, routers: tuple[str, ...], source: str, secure: bool = False
                      ) -> BusConfig:
        """A client of `routers`: it takes the first it reaches and fails over to the next.
        `secure`: every endpoint tls/ (the certificates come with `--secure`)."""
        return BusConfig(mode="client", connect=self.endpoints(routers, secure), source=source)

    def router_config(self, name: str, secure: bool = False) -> BusConfig:
        router = self.routers[name]
        return BusConfig(mode="router", listen=self.endpoints((name,), secure),
                         connect=self.endpoints(router.connect, secure),
                         source=f"{self.source}: routers.{name}")

    def cell_of(self, name: str) -> CellEntry:
        if name not in self.cells:
            raise FactoryError(self.source, "cells", f"no cell {name!r} (cells: "
                               f"{', '.join(self.cells)})")
        return self.cells[name]


def factory_file(path: str | Path) -> Path:
    """Accept a factory directory (holding factory.yaml) or the YAML file itself."""
    p = Path(path)
    return p / FACTORY_FILE if p.is_dir() else p


def is_factory(path: str | Path) -> bool:
    """True when `path` names a factory (a factory.yaml, or a folder holding one)."""
    p = Path(path)
    return (p / FACTORY_FILE).is_file() if p.is_dir() else p.name == FACTORY_FILE or (
        p.is_file() and p.suffix in (".yaml", ".yml") and _top_key(p) == "factory")


def _top_key(path: Path) -> str | None:
    try:
        with path.open() as f:
            for line in f:
                if line.strip() and not line.startswith("#"):
                    return line.split(":", 1)[0].strip()
    except OSError:
        return None
    return None


def load_factory(path: str | Path) -> Factory:
    """Load and check a factory file, each cell file it names included."""
    file = factory_file(path)
    return parse_factory(load_yaml(file, FactoryError), file)


def parse_factory(data: Any, file: Path) -> Factory:
    r = FieldReader(str(file), FactoryError)
    top = r.mapping(data, "(top level)")
    r.only(top, {"factory", "description", "routers", "cells", "coordinator", "products",
                 "routing"}, "")
    name = _id(r, r.get(top, "factory", ""), "factory")
    routers = _routers(r, r.mapping(r.get(top, "routers", ""), "routers"))
    cells, loaded = _cells(r, r.mapping(r.get(top, "cells", ""), "cells"), routers, file.parent)
    coord = r.mapping(r.get(top, "coordinator", "", {}), "coordinator")
    r.only(coord, {"routers"}, "coordinator")
    coord_routers = _router_refs(r, coord.get("routers", list(routers)[:1]),
                                 "coordinator.routers", routers)
    products = _products(r, r.mapping(r.get(top, "products", ""), "products"), loaded)
    routing = r.mapping(r.get(top, "routing", "", {}), "routing")
    r.only(routing, {"choose", "quote_timeout"}, "routing")
    choose = routing.get("choose", "cost")
    if choose not in CHOICES:
        raise r.fail("routing.choose", f"must be one of {', '.join(CHOICES)}, got {choose!r}")
    timeout = r.number(routing.get("quote_timeout", 2.0), "routing.quote_timeout",
                       positive=True, maximum=60)
    return Factory(name, str(file), str(top.get("description", "")), routers, cells,
                   coord_routers, products, Routing(choose, timeout))


def _id(r: FieldReader, value: Any, where: str) -> str:
    name = r.text(value, where)
    if id_problem(name):
        raise r.fail(where, f"invalid id {name!r}: {id_problem(name)} (it names keys on the bus)")
    return name


def _routers(r: FieldReader, spec: dict) -> dict[str, Router]:
    if not spec:
        raise r.fail("routers", "no routers defined")
    out: dict[str, Router] = {}
    for name, entry in spec.items():
        where = f"routers.{name}"
        _id(r, name, where)
        entry = r.mapping(entry, where)
        r.only(entry, {"listen", "connect"}, where)
        listen = r.get(entry, "listen", where)
        listen = [listen] if isinstance(listen, str) else r.seq(listen, f"{where}.listen")
        connect = r.seq(entry.get("connect", []), f"{where}.connect")
        out[name] = Router(name, tuple(r.text(e, f"{where}.listen") for e in listen),
                           tuple(connect))
    for name, router in out.items():
        for i, other in enumerate(router.connect):
            r.ref(other, f"routers.{name}.connect[{i}]", out, "router")
            if other == name:
                raise r.fail(f"routers.{name}.connect[{i}]", "a router does not connect to itself")
        try:
            BusConfig(mode="router", listen=list(router.listen), source="")
        except BusConfigError as err:
            raise r.fail(f"routers.{name}.listen", err.problem) from None
    seen: dict[str, str] = {}
    for name, router in out.items():
        for ep in router.listen:
            if ep in seen:
                raise r.fail(f"routers.{name}.listen", f"{ep} is also routers.{seen[ep]}'s")
            seen[ep] = name
    return out


def _router_refs(r: FieldReader, value: Any, where: str, routers: dict[str, Router]
                 ) -> tuple[str, ...]:
    names = [value] if isinstance(value, str) else r.seq(value, where)
    if not names:
        raise r.fail(where, "needs at least one router")
    return tuple(r.ref(n, f"{where}[{i}]", routers, "router") for i, n in enumerate(names))


def _cells(r: FieldReader, spec: dict, routers: dict[str, Router], base: Path
           ) -> tuple[dict[str, CellEntry], dict[str, Cell]]:
    if not spec:
        raise r.fail("cells", "no cells defined")
    out: dict[str, CellEntry] = {}
    loaded: dict[str, Cell] = {}
    for name, entry in spec.items():
        where = f"cells.{name}"
        _id(r, name, where)
        entry = r.mapping(entry, where)
        r.only(entry, {"dir", "routers", "cycles"}, where)
        folder = (base / r.text(r.get(entry, "dir", where), f"{where}.dir")).resolve()
        if not cell_file(folder).is_file():
            raise r.fail(f"{where}.dir", f"no cell file at {cell_file(folder)}")
        loaded[name] = load_cell(folder)  # a bad cell file names itself
        out[name] = CellEntry(name, folder,
                              _router_refs(r, r.get(entry, "routers", where), f"{where}.routers",
                                           routers),
                              r.integer(entry.get("cycles", 0), f"{where}.cycles"))
    return out, loaded


def _products(r: FieldReader, spec: dict, cells: dict[str, Cell]) -> dict[str, dict[str, str]]:
    if not spec:
        raise r.fail("products", "no products: the factory would take no order")
    out: dict[str, dict[str, str]] = {}
    for kind, entry in spec.items():
        where = f"products.{kind}"
        entry = r.mapping(entry if entry is not None else {}, where)
        r.only(entry, {"at"}, where)
        at = r.mapping(entry.get("at", {}), f"{where}.at")
        for cell in at:
            r.ref(cell, f"{where}.at", cells, "cell")
        makers: dict[str, str] = {}
        for name, cell in cells.items():
            if kind not in cell.products:
                if name in at:
                    raise r.fail(f"{where}.at.{name}", f"cell {name} does not make {kind} "
                                 f"(it makes: {', '.join(cell.products) or 'nothing'})")
                continue
            place = at.get(name) or next((g.at for g in cell.goal if g.kind == kind), None)
            if place is None:
                raise r.fail(f"{where}.at", f"cell {name} makes {kind} but its goal does not "
                             f"say where it goes: give products.{kind}.at.{name}")
            makers[name] = r.ref(place, f"{where}.at.{name}", cell.locations, "location")
        if not makers:
            raise r.fail(where, f"no cell of the factory makes {kind}")
        out[kind] = makers
    return out


def _tls(endpoint: str) -> str:
    """An endpoint as TLS: a secure factory's links are all mutual TLS."""
    return "tls/" + endpoint.partition("/")[2] if endpoint.startswith("tcp/") else endpoint
