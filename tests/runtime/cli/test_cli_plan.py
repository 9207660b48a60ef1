"""The CLI's JSON contracts and exit codes."""

import json
import shutil

import pytest

from runtime.cli import main


def run_json(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr().out
    return code, json.loads(out)


def test_costs_json_contract(capsys):
    code, doc = run_json(capsys, "costs", "domains/paper_cell", "--json")
    assert code == 0 and doc["cell"] == "paper_cell"
    e = next(e for e in doc["entries"]
             if (e["agent"], e["action"], e["place"]) == ("worker", "pick", "storage_1"))
    assert e["total"] == pytest.approx(3.976) and e["origin"]["C_S"] == "pinned"
    assert set(e["terms"]) == {"F_S", "F_I", "F_R", "R_R", "C_I", "C_S"}
    inf = next(e for e in doc["entries"]
               if (e["agent"], e["action"], e["place"]) == ("robot1", "pick", "storage_2"))
    assert inf["total"] == "inf"
    moves = {e["place"] for e in doc["entries"] if e["action"] == "move"}
    assert moves == {"path_1", "path_2", "path_3"}
    coop = next(c for c in doc["cooperative"] if c["agents"] == ["worker", "robot2"])
    assert coop["C_P"] == pytest.approx(1.6) and round(coop["total"], 2) == 2.98


def test_plan_json_contract(capsys, tmp_path):
    gantt = tmp_path / "plan.png"
    code, doc = run_json(capsys, "plan", "domains/paper_cell", "--cycles", "1", "--json",
                         "--gantt", str(gantt), "--quiet")
    assert code == 0 and doc["optimal"] is True and doc["planner"] == "fd-opt"
    assert doc["total_cost"] == pytest.approx(sum(s["cost"] for s in doc["steps"]))
    assert doc["makespan"] == max(s["end"] for s in doc["steps"])
    first = doc["steps"][0]
    assert {"index", "action", "agents", "args", "cost", "start", "end"} <= set(first)
    assert gantt.stat().st_size > 1000


def test_plan_human_output(capsys):
    assert main(["plan", "domains/paper_cell", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "worker guides robot2 to mount ring_1 on base_1" in out
    assert "optimal (proven)" in out


def test_bad_cycles_and_bad_cell_exit_codes(capsys):
    with pytest.raises(SystemExit) as bad:  # a bad option value: argparse's exit 2
        main(["plan", "domains/paper_cell", "--cycles", "0"])
    assert bad.value.code == 2
    assert main(["plan", "tests/runtime/cell/bad_cells/negative_weight.yaml"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "--cycles: must be at least 1, got 0" in err


@pytest.mark.parametrize("argv, said", [
    (["plan", "domains/paper_cell", "--time-limit", "-3"], "--time-limit: must be above 0, got -3"),
    (["plan", "domains/paper_cell", "--time-limit", "nan"], "--time-limit: must be above 0"),
    (["run", "domains/paper_cell", "--time-scale", "-1"], "--time-scale: must be at least 0"),
    (["run", "domains/paper_cell", "--quick-limit", "0"], "--quick-limit: must be above 0"),
    (["pause", "domains/paper_cell", "--timeout", "soon"], "--timeout: expected a number, got"),
    (["capability", "domains/paper_cell", "robot1", "--workers", "0"],
     "--workers: must be at least 1"),
    (["factory", "run", "domains/factory", "--restart-delay", "-2"],
     "--restart-delay: must be at least 0"),
])
def test_a_bad_number_of_seconds_is_a_usage_error(capsys, argv, said):
    """Not accepted and then planned with (a negative time limit planned, unproven)."""
    with pytest.raises(SystemExit) as bad:
        main(argv)
    assert bad.value.code == 2
    err = capsys.readouterr().err
    assert said in err and "Traceback" not in err


def test_unreachable_goal_exit_code(tmp_path, capsys):
    text = open("domains/paper_cell/cell.yaml").read().replace("weight: 0.135", "weight: 25")
    (tmp_path / "cell.yaml").write_text(text)
    assert main(["plan", str(tmp_path), "--quiet"]) == 3
    assert "no agent can lift part base" in capsys.readouterr().err


def test_no_plan_in_time_exits_6_not_3(capsys):
    """Running out of time proves nothing: exit 6, while a proven impossibility is exit 3."""
    code = main(["plan", "domains/paper_cell", "--cycles", "8", "--planner", "fd-mono",
                 "--time-limit", "0.5", "--quiet"])
    err = capsys.readouterr().err
    assert code == 6 and "no plan found within 0.5 s" in err and "not proven impossible" in err
    assert "Traceback" not in err


@pytest.mark.skipif(shutil.which("popf") is not None, reason="popf is installed here")
def test_missing_planner_exits_6(capsys):
    assert main(["plan", "domains/paper_cell", "--planner", "popf", "--quiet"]) == 6
    assert "planner popf is not available" in capsys.readouterr().err


def test_costs_per_kind_and_the_default_says_which(tmp_path, capsys):
    """With base 2.9 kg and ring 0.2 kg the finished part (3.1 kg) is too heavy for the 3 kg
    robots, the base is not: the table depends on the kind, so it must say which it shows."""
    text = open("domains/paper_cell/cell.yaml").read().replace("weight: 0.135", "weight: 2.9")
    (tmp_path / "cell.yaml").write_text(text.replace("weight: 0.073", "weight: 0.2"))

    def robot1_picks_at_storage_1(*extra):
        code, doc = run_json(capsys, "costs", str(tmp_path), "--json", *extra)
        assert code == 0
        e = next(e for e in doc["entries"]
                 if (e["agent"], e["action"], e["place"]) == ("robot1", "pick", "storage_1"))
        return doc, e

    doc, e = robot1_picks_at_storage_1()
    assert (doc["kind"], doc["kind_chosen_as"]) == ("finished_part", "heaviest")
    assert e["terms"]["F_S"] == "inf" and e["total"] == "inf"
    doc, e = robot1_picks_at_storage_1("--kind", "base")
    assert (doc["kind"], doc["kind_chosen_as"]) == ("base", "given") and e["total"] == 1
    assert main(["costs", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "for part kind finished_part (from workspace), the heaviest (--kind for another: base, " \
        "ring)" in out
    assert main(["costs", str(tmp_path), "--kind", "nope"]) == 1
    assert "--kind: unknown part kind 'nope'" in capsys.readouterr().err
