"""The paper cell run by the daemon with both robots on franky-sim (libfranka protocol) and a
scripted worker: the same `shopfloor run` that drives simulated arms drives Franka arms, one
chosen on the command line (`--franka`), the other by its `adapter:` in the cell file."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

pytest.importorskip("franky")
pytest.importorskip("franky_sim")

from agents.franka.config import ArmConfig  # noqa: E402
from agents.sim import learned_pose  # noqa: E402
from lab.franka_sim import FrankaSim, Mount, SimPart, free_loopback_address  # noqa: E402
from runtime.exec.journal import DONE, replay  # noqa: E402
from tests.support.processes import REPO, SHOPFLOOR, endpoint  # noqa: E402

pytestmark = [pytest.mark.franka, pytest.mark.slow]
DEPLOY = REPO / "deploy"


def test_paper_cell_with_two_franka_arms(tmp_path: Path, free_port):
    c1 = ArmConfig.load(DEPLOY / "franka_robot1.yaml")
    c2 = ArmConfig.load(DEPLOY / "franka_robot2.yaml")
    host1 = free_loopback_address()
    host2 = free_loopback_address(exclude=[host1])
    workspace = c1.locations["workspace"].grasp[:3, 3]
    parts = [SimPart("base_1", tuple(c1.locations["storage_1"].grasp[:3, 3]), 0.04),
             SimPart("ring_1", tuple(c2.locations["storage_2"].grasp[:3, 3]), 0.03)]
    mounts = [Mount(host1, tuple(c1.base[:3, 3]), 0.0), Mount(host2, tuple(c2.base[:3, 3]), 180.0)]
    journal = tmp_path / "franka.journal"
    cell = tmp_path / "cell.yaml"
    paper = (REPO / "domains/paper_cell/cell.yaml").read_text()
    cell.write_text(paper.replace("  robot2:\n    kind: robot\n", "  robot2:\n    kind: robot\n"
                                  f"    adapter: {{kind: franka, config: {DEPLOY / 'franka_robot2.yaml'}, "
                                  f"host: {host2}}}\n"))
    assert cell.read_text() != paper
    with FrankaSim(mounts=mounts, parts=parts,
                   surfaces=[(workspace[0], workspace[1], workspace[2] - 0.02)]):
        run = subprocess.run(
            [*SHOPFLOOR, "run", str(cell), "--sim-agents", "--time-scale", "2",
             "--franka", f"robot1={DEPLOY / 'franka_robot1.yaml'}@{host1}",
             "--listen", endpoint(free_port()), "--journal", str(journal), "--json"],
            cwd=REPO, capture_output=True, text=True, timeout=600,
            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert run.stdout.strip(), run.stderr[-3000:]
    rep = json.loads(run.stdout)
    assert rep["goal_reached"], run.stderr[-3000:]
    # Every robot primitive succeeded, and the adapter fails any motion that ends > 1 cm off
    # its target as read back from the robot state, so each one reached its pose.
    robot_steps = [e for e in rep["executed"] if set(e["agents"]) & {"robot1", "robot2"}]
    assert robot_steps and all(e["status"] == "succeeded" for e in robot_steps)
    assert {"pick", "move", "place", "cooperate"} <= {e["action"] for e in robot_steps}
    learned = [d for r in replay(journal) if r["kind"] == DONE for d in r["data"]["learned"]]
    assert learned and learned[0]["item"] == "base_pose_at_workspace"
    assert len(learned[0]["value"]) == 7  # the pose where robot2 ended, x y z + quaternion
    # Read back from robot2's compliant arm at "finish", not the pose a simulated arm draws
    # for that location: the cell file's adapter was the Franka one.
    assert learned[0]["value"] != learned_pose("workspace")
