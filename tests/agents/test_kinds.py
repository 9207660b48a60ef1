"""The adapter table (agents/kinds.py): `shopfloor agent --help`, `shopfloor validate` and the
in-process team all read it, a cell file's `adapter:` picks a row, and a bad one is exit 2
naming the file and the field."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from agents.kinds import DEFAULT, KINDS, AdapterKind, Seat, choices
from agents.protocol import Adapter
from agents.sim import Fault, SimArm
from agents.team import start_team, stop_team
from runtime.bus.messages import Command
from runtime.cell.loader import load_cell
from runtime.cell.model import AdapterChoice, AgentKind
from runtime.cli import main
from runtime.errors import ShopfloorError
from tests.support.memory_bus import MemoryNetwork
from tests.support.processes import REPO, Monitor

PAPER_TEXT = (REPO / "domains/paper_cell/cell.yaml").read_text()
ROBOT2 = "  robot2:\n    kind: robot\n"
WORKER = "  worker:\n    kind: human\n"
ARM1 = REPO / "deploy/franka_robot1.yaml"


def _cell(tmp_path: Path, robot2: str | None = None, worker: str | None = None) -> Path:
    """The paper cell with `adapter:` lines for robot2 and the worker, as a file."""
    text = PAPER_TEXT
    for head, adapter in ((ROBOT2, robot2), (WORKER, worker)):
        assert text.count(head) == 1
        if adapter is not None:
            text = text.replace(head, f"{head}    adapter: {adapter}\n")
    path = tmp_path / "cell.yaml"
    path.write_text(text)
    return path


@pytest.fixture
def bus():
    network = MemoryNetwork()
    daemon, agents = network.bus("paper_cell"), network.bus("paper_cell")
    yield daemon, agents
    agents.close()
    daemon.close()


def test_agent_help_lists_the_kinds_of_the_table(capsys) -> None:
    with pytest.raises(SystemExit) as done:
        main(["agent", "--help"])
    assert done.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines anywhere
    assert f"{{{','.join(KINDS)}}}" in text  # the positional's choices, in table order
    for kind in KINDS.values():
        assert f"{kind.name}, for a {kind.stands_for}: {kind.description} ({kind.module})" in text


def test_without_adapter_a_robot_is_simulated_and_a_worker_proxied() -> None:
    cell = load_cell(REPO / "domains/paper_cell")
    assert {name: kind.name for name, (kind, _) in choices(cell).items()} == {
        "robot1": "sim", "robot2": "sim", "worker": "human"}
    assert set(DEFAULT.values()) <= set(KINDS)


@pytest.mark.parametrize("robot2, worker, field, problem", [
    ("frank", None, "agents.robot2.adapter", "unknown adapter kind 'frank' (robot adapters: "
     "sim, franka)"),
    (None, "sim", "agents.worker.adapter", "'sim' is an adapter for a robot, not a human "
     "(human adapters: human)"),
    ("franka", None, "agents.robot2.adapter", "the franka adapter needs its arm file"),
    ("{kind: sim, config: cell.yaml}", None, "agents.robot2.adapter.config",
     "the sim adapter takes no file"),
    ("{kind: sim, host: 127.0.0.2}", None, "agents.robot2.adapter.host",
     "the sim adapter has no host"),
    ("{kind: franka, config: arm.yaml}", None, "agents.robot2.adapter.config", "no such file"),
    ("{kind: franka, arm: x.yaml}", None, "agents.robot2.adapter.arm",
     "unknown field (allowed: config, host, kind)"),
    ("{config: x.yaml}", None, "agents.robot2.adapter.kind", "is missing"),
    ("[sim]", None, "agents.robot2.adapter", "expected an adapter kind (e.g. sim) or"),
    ("3", None, "agents.robot2.adapter", "expected an adapter kind"),
])
def test_a_bad_adapter_is_exit_2_naming_file_and_field(tmp_path, capsys, robot2, worker,
                                                       field, problem) -> None:
    path = _cell(tmp_path, robot2, worker)
    for command in (["validate", str(path)], ["sim-agents", str(path)]):
        assert main(command) == 2, command
        err = capsys.readouterr().err
        assert f"{path}: {field}: {problem}" in err, err
        assert "Traceback" not in err


def test_validate_shows_the_adapter_the_cell_file_picks(tmp_path, capsys) -> None:
    path = _cell(tmp_path, f"{{kind: franka, config: {ARM1}}}", "human")
    assert main(["validate", str(path)]) == 0
    assert "adapters   robot1 sim, robot2 franka, worker human" in capsys.readouterr().out
    assert main(["validate", str(path), "--json"]) == 0
    assert '"robot2": "franka"' in capsys.readouterr().out


def test_the_team_builds_the_kind_the_cell_file_names(tmp_path, bus) -> None:
    # robot2 gets the Franka adapter, which checks its arm file before it loads franky:
    # robot1's file given for robot2 proves the cell's choice reached that builder.
    cell = load_cell(_cell(tmp_path, f"{{kind: franka, config: {ARM1}, host: 127.0.0.9}}"))
    with pytest.raises(ShopfloorError, match=re.escape(
            f"{ARM1}: agent is 'robot1', but it was given for 'robot2'")):
        start_team(cell, bus[1], faults={})
    # The command line's choice (--franka) wins over the cell file's.
    with pytest.raises(ShopfloorError, match="faults are for simulated agents; robot2 is a Franka"):
        start_team(cell, bus[1], faults={"robot2": [Fault("fail", 1)]},
                   adapters={"robot2": AdapterChoice("franka", str(ARM1))})
    team = start_team(cell, bus[1], faults={}, adapters={"robot2": AdapterChoice("sim")})
    try:
        assert [type(a).__name__ for a in team] == ["SimArm", "SimArm", "HumanProxy"]
    finally:
        stop_team(team)


class InstantArm(SimArm):
    """The adapter of a kind the table does not ship: an arm done at once."""


def _instant(seat: Seat) -> Adapter:
    return InstantArm(seat.bus, seat.agent, seat.heartbeat_period, time_scale=0.0)


def test_a_new_kind_is_one_row(tmp_path, bus, capsys, monkeypatch) -> None:
    monkeypatch.setitem(KINDS, "instant", AdapterKind("instant", "agents.sim", "an arm done at once",
                                               AgentKind.ROBOT, _instant))
    path = _cell(tmp_path, "instant")
    assert main(["validate", str(path)]) == 0
    assert "robot2 instant" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["agent", "--help"])
    assert "instant, for a robot: an arm done at once" in " ".join(capsys.readouterr().out.split())
    team = start_team(load_cell(path), bus[1], faults={})
    try:
        arm = next(a for a in team if a.agent_id == "robot2")
        assert isinstance(arm, InstantArm)
        watch = Monitor(bus[0], "robot2")
        watch.send(Command(cell="paper_cell", action_id="a1", plan_version=1, agent="robot2",
                           action="pick", args=["robot2", "ring", "storage_2"], duration=30.0))
        assert watch.wait_final("a1", timeout=5.0).state == "succeeded"
    finally:
        stop_team(team)
