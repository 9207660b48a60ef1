"""The factory file: the example loads; every malformed one names file, field and problem."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from runtime.cli import main
from runtime.factory.model import FactoryError, is_factory, load_factory

EXAMPLE = Path("domains/factory")
PAPER = str(Path("domains/paper_cell").resolve())


def test_the_example_factory_has_three_routers_and_cells_of_three_kinds():
    factory = load_factory(EXAMPLE)
    assert len(factory.routers) >= 3
    assert {c.dir.name for c in factory.cells.values()} >= {"paper_cell", "three_stage",
                                                            "heavy_line"}
    # two lines of the paper cell bid for a finished part, each delivering at its goal
    assert factory.makers("finished_part") == {"paper_cell": "storage_3", "line_b": "storage_3"}
    assert factory.router_config("hall_c").connect == ["tcp/127.0.0.1:7451",
                                                       "tcp/127.0.0.1:7452"]
    assert is_factory(EXAMPLE) and not is_factory("domains/paper_cell")


def test_validate_prints_a_summary_and_json(capsys):
    assert main(["factory", "validate", str(EXAMPLE), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["products"]["pump"] == {"heavy_line": "dock"}
    assert main(["factory", "validate", str(EXAMPLE)]) == 0
    assert "product finished_part: paper_cell (to storage_3), line_b" in capsys.readouterr().out


def _good() -> dict:
    return {"factory": "f", "routers": {"a": {"listen": "tcp/127.0.0.1:17001"},
                                        "b": {"listen": "tcp/127.0.0.1:17002", "connect": ["a"]}},
            "cells": {"one": {"dir": PAPER, "routers": ["a"]},
                      "two": {"dir": PAPER, "routers": ["b", "a"]}},
            "products": {"finished_part": {}}}


BAD = {
    "unknown top field": (lambda d: d.update(hall=1), "hall: unknown field"),
    "no routers": (lambda d: d.update(routers={}), "routers: no routers defined"),
    "router connects to unknown": (lambda d: d["routers"]["b"].update(connect=["c"]),
                                   "routers.b.connect[0]: unknown router 'c'"),
    "router off loopback": (lambda d: d["routers"]["a"].update(listen="tcp/10.0.0.1:7447"),
                            "routers.a.listen: 'tcp/10.0.0.1:7447' is not on loopback"),
    "two routers one port": (lambda d: d["routers"]["b"].update(listen="tcp/127.0.0.1:17001"),
                             "routers.b.listen: tcp/127.0.0.1:17001 is also routers.a's"),
    "cell without folder": (lambda d: d["cells"]["one"].update(dir="/nonexistent"),
                            "cells.one.dir: no cell file at /nonexistent"),
    "cell on unknown router": (lambda d: d["cells"]["two"].update(routers=["z"]),
                               "cells.two.routers[0]: unknown router 'z'"),
    "bad cell name": (lambda d: d["cells"].update({"a/b": {"dir": PAPER, "routers": ["a"]}}),
                      "cells.a/b: invalid id"),
    "product nobody makes": (lambda d: d["products"].update(gearbox={}),
                             "products.gearbox: no cell of the factory makes gearbox"),
    "delivery at unknown place": (
        lambda d: d["products"].update(finished_part={"at": {"one": "moon"}}),
        "products.finished_part.at.one: unknown location 'moon'"),
    "bad routing": (lambda d: d.update(routing={"choose": "luck"}),
                    "routing.choose: must be one of cost, completion"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_factory_names_file_field_and_problem(case, tmp_path, capsys):
    data = _good()
    change, expected = BAD[case]
    change(data)
    path = tmp_path / "factory.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(FactoryError) as err:
        load_factory(tmp_path)
    assert expected in str(err.value) and str(path) in str(err.value)
    assert main(["factory", "validate", str(path)]) == 2
    out = capsys.readouterr()
    assert "Traceback" not in out.err and expected in out.err
