"""What a newcomer meets first: option values checked with exit 2, help that explains,
the command list in the order of a day's work, and tables that line up."""

from __future__ import annotations

import re
import subprocess

import pytest

from runtime.cli import ORDER, build_parser
from tests.support.processes import REPO, SHOPFLOOR


def shopfloor(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*SHOPFLOOR, *args], cwd=REPO, capture_output=True, text=True,
                          timeout=120)


@pytest.mark.parametrize("command", ["run", "plan", "pddl"])
@pytest.mark.parametrize("value", ["0", "-1", "two"])
def test_a_bad_cycles_value_exits_2_with_the_usage_line(command, value):
    extra = ["--out", "unused"] if command == "pddl" else []
    done = shopfloor(command, "domains/paper_cell", *extra, "--cycles", value)
    assert done.returncode == 2
    assert "usage:" in done.stderr and "argument --cycles" in done.stderr
    assert "Traceback" not in done.stderr


def test_help_explains_the_cell_and_every_option():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    listed = [a.dest for a in sub._choices_actions]
    assert listed[:len([n for n in ORDER if n in listed])] == [n for n in ORDER if n in listed]
    for name, command in sub.choices.items():
        for action in command._actions:
            if action.dest == "cell":
                assert "folder" in action.help and "cell.yaml" in action.help, name
            if action.dest in ("planner", "inject", "cycles"):
                assert action.help, f"{name} {action.option_strings}: no help text"


def test_counts_are_in_words_and_the_terms_columns_line_up():
    assert "(2 robots, 1 human)" in shopfloor("validate", "domains/paper_cell").stdout
    text = shopfloor("costs", "domains/three_stage").stdout
    terms = text[text.index("TERMS"):].splitlines()[1:]
    assert len(terms) > 10
    # every row's total ends in the same column as the header's "total"
    end = terms[0].index("total") + len("total")
    for row in terms[1:]:
        assert re.match(r"\S+", row[end - 8:end].strip()) and row[end:end + 1] in ("", " "), row
