"""The cell loader: the paper cell loads; every malformed cell names file, field and problem."""

from pathlib import Path

import pytest
import yaml

from runtime.cell.loader import load_cell
from runtime.cli import main
from runtime.errors import CellError

BAD = Path(__file__).parent / "bad_cells"
EXPECTED = yaml.safe_load((BAD / "expected.yaml").read_text())


def test_paper_cell_loads():
    cell = load_cell("domains/paper_cell")
    assert set(cell.agents) == {"robot1", "robot2", "worker"}
    assert cell.weight("finished_part") == pytest.approx(0.135 + 0.073)
    assert cell.products["finished_part"].stages() == [("base", "ring", "finished_part")]
    assert cell.place_points("path_1")[0] == cell.locations["storage_1"].position


def test_there_are_enough_bad_cells():
    assert len(EXPECTED) >= 12


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_bad_cell_is_rejected_with_its_reason(name, capsys):
    path = BAD / f"{name}.yaml"
    with pytest.raises(CellError) as err:
        load_cell(path)
    assert EXPECTED[name] in str(err.value)
    assert str(path) in str(err.value)
    assert main(["validate", str(path)]) == 2
    out = capsys.readouterr()
    assert "Traceback" not in out.err and EXPECTED[name] in out.err


def test_missing_file(tmp_path, capsys):
    assert main(["validate", str(tmp_path / "nowhere")]) == 2
    assert "does not exist" in capsys.readouterr().err
