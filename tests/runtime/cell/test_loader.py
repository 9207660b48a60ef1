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


PAPER_TEXT = Path("domains/paper_cell/cell.yaml").read_text()


def _variant(tmp_path: Path, old: str, new: str) -> Path:
    """The paper cell with one line changed, as a file."""
    assert PAPER_TEXT.count(old) == 1
    path = tmp_path / "cell.yaml"
    path.write_text(PAPER_TEXT.replace(old, new))
    return path


def _line_of(path: Path, text: str, nth: int = 1) -> int:
    lines = [i for i, line in enumerate(path.read_text().splitlines(), 1) if text in line]
    return lines[nth - 1]


@pytest.mark.parametrize("old, new, key", [
    # nested: a second payload for robot1, a line below the first
    ("    payload: 3.0\n    reach: 0.855\n    base: {position: [0.0, 0.0, 0.0]}\n    at: storage_1",
     "    payload: 3.0\n    reach: 0.855\n    payload: 0.5\n    base: {position: [0.0, 0.0, 0.0]}\n"
     "    at: storage_1", "payload"),
    # a flow mapping on one line
    ("  ring: {weight: 0.073, at: storage_2, count: 1}",
     "  ring: {weight: 0.073, at: storage_2, weight: 5.0, count: 1}", "weight"),
    # a whole agent twice: the second would replace the first without a word
    ("  worker:\n    kind: human", "  robot2:\n    kind: human", "robot2"),
    # top level
    ("cell: paper_cell", "cell: paper_cell\ncell: other", "cell"),
])
def test_duplicate_key_is_exit_2_with_its_line(tmp_path, capsys, old, new, key):
    path = _variant(tmp_path, old, new)
    with pytest.raises(CellError) as err:
        load_cell(path)
    first, second = _line_of(path, f"{key}:"), _line_of(path, f"{key}:", 2)
    if key == "weight":  # both on one line
        first = second = _line_of(path, "weight: 5.0")
    assert err.value.field == f"line {second}"
    assert f"duplicate key '{key}'" in err.value.problem and f"line {first}" in err.value.problem
    assert main(["validate", str(path)]) == 2
    out = capsys.readouterr().err
    assert str(path) in out and f"line {second}" in out and "Traceback" not in out


def test_merge_keys_may_still_override(tmp_path):
    """`<<` is YAML's way to share fields: overriding a merged key is not a duplicate."""
    path = _variant(tmp_path, "  robot2:\n    kind: robot\n    payload: 3.0\n",
                    "  robot2:\n    <<: {kind: robot, payload: 1.0}\n    payload: 3.0\n")
    assert load_cell(path).agents["robot2"].limit == 3.0


@pytest.mark.parametrize("old, new, field, problem", [
    ("    strength: 23.0\n", "    strength: 23.0\n    payload: 5.0\n",
     "agents.worker.payload", "applies to robots only ('worker' is a human)"),
    ("    strength: 23.0\n", "    strength: 23.0\n    knows: [base_pose_at_workspace]\n",
     "agents.worker.knows", "applies to robots only"),
    ("    payload: 3.0\n    reach: 0.855\n    base: {position: [1.0",
     "    payload: 3.0\n    strength: 23.0\n    reach: 0.855\n    base: {position: [1.0",
     "agents.robot2.strength", "applies to humans only ('robot2' is a robot)"),
    ("terms: {C_S: 0.404}", "terms: {C_S: 0.404, R_R: 1.0}",
     "pinned[5].terms.R_R", "is not a term of a human's cost"),
    ("places: [storage_1], terms: {R_R: 0, C_S: 0}}",
     "places: [storage_1], terms: {R_R: 0, C_S: 0, C_I: 3}}",
     "pinned[0].terms.C_I", "is not a term of a robot's cost"),
])
def test_field_of_the_other_kind_is_exit_2(tmp_path, capsys, old, new, field, problem):
    path = _variant(tmp_path, old, new)
    with pytest.raises(CellError) as err:
        load_cell(path)
    assert (err.value.field, problem in err.value.problem) == (field, True), str(err.value)
    assert main(["validate", str(path)]) == 2
    assert f"{field}: " in capsys.readouterr().err
