"""An arm's YAML is read and checked without franky, so these run where the bindings are
missing; only the `shopfloor agent franka` check needs them."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from agents.franka.config import ArmConfig
from runtime.errors import ConfigError
from tests.support.processes import REPO, SHOPFLOOR

DEPLOY = REPO / "deploy"


def bad_copy(tmp_path: Path, old: str, new: str) -> Path:
    """deploy/franka_robot1.yaml with one text replaced."""
    path = tmp_path / "arm.yaml"
    path.write_text((DEPLOY / "franka_robot1.yaml").read_text().replace(old, new))
    return path


def test_config_loads_without_franky() -> None:
    code = ("import sys; from agents.franka.config import ArmConfig; "
            f"ArmConfig.load({str(DEPLOY / 'franka_robot1.yaml')!r}); "
            "assert 'franky' not in sys.modules, 'franky was imported'")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO, timeout=60)


def test_config_maps_cell_poses_to_the_base_frame() -> None:
    # robot2 stands at x = 1 m facing -x, so the workspace at x = 0.5 is 0.5 m ahead of it.
    config = ArmConfig.load(DEPLOY / "franka_robot2.yaml")
    cell = config.locations["workspace"].grasp
    base = config.to_base(cell)
    assert np.allclose(base[:3, 3], [0.5, 0.0, cell[2, 3]])
    assert np.allclose(base[:3, 2], [0.0, 0.0, -1.0])  # still pointing down
    assert np.allclose(config.to_cell(base), cell)


def test_config_errors_name_the_field(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="gripper.force"):
        ArmConfig.load(bad_copy(tmp_path, "force: 20.0", "force: -3"))


@pytest.mark.parametrize(
    ("change", "field"),
    [(lambda d: d.update(colour="red"), "colour"),
     (lambda d: d["robot"].update(host=""), "robot.host"),
     (lambda d: d["base"].update(xyz=[0, 0]), "base.xyz"),
     (lambda d: d["locations"]["workspace"].pop("grasp"), "locations.workspace.grasp"),
     (lambda d: d["paths"].update(path_1=[[0, 0]]), r"paths.path_1\[0\]"),
     (lambda d: d["motion"].update(lift="high"), "motion.lift")],
)
def test_each_bad_field_is_named(change, field: str) -> None:
    data = yaml.safe_load((DEPLOY / "franka_robot1.yaml").read_text())
    change(data)
    with pytest.raises(ConfigError, match=rf"^arm.yaml: {field}: "):
        ArmConfig.from_dict(data, "arm.yaml")


def test_agent_franka_reports_a_bad_arm_file(tmp_path: Path) -> None:
    pytest.importorskip("franky")
    run = subprocess.run([*SHOPFLOOR, "agent", "franka", "--config",
                          str(bad_copy(tmp_path, "force: 20.0", "force: -3")), "--check"],
                         capture_output=True, text=True, cwd=REPO, timeout=60)
    assert run.returncode == 2, run.stderr
    assert "gripper.force" in run.stderr and "Traceback" not in run.stderr
