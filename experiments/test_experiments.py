"""experiments/test_experiments.py -- smoke tests of the experiment scripts, run as a user runs them.

    python -m pytest -q experiments/test_experiments.py
"""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import data
import plan
from experiments import compare_goals, diagnose, figures, sawyer_eval, table1

ROOT = Path(__file__).resolve().parent.parent
GOALS = ROOT / "goals"


def run(*args):
    """``python -m experiments.NAME ARGS`` from the repository root; returns (exit code, stdout + stderr)."""
    p = subprocess.run([sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True, timeout=300)
    return p.returncode, p.stdout + p.stderr


def test_default_outputs_go_under_runs():
    """Nothing writes into the committed results/ unless asked with an explicit flag."""
    assert table1.Table1Config().table_out.startswith("runs/")
    assert figures.FiguresConfig().out.startswith("runs/")
    assert compare_goals.CompareConfig().figure.startswith("runs/")
    assert diagnose.DiagnoseConfig().out == "" and sawyer_eval.SawyerEvalConfig().out == ""  # -> runs/... (below)


def test_our_world_renders_the_public_goals(tmp_path):
    fig = tmp_path / "cmp.png"
    iou, mae = compare_goals.compare_goals(GOALS / "stacked", figure=str(fig))
    assert iou > 0.98 and mae < 1.5
    saved = json.loads(fig.with_suffix(".json").read_text())
    assert saved["goals"] == 50 and abs(saved["mask_iou"] - iou) < 1e-9 and data.read_png(fig).shape[2] == 3


def test_goal_file_with_unknown_shape_is_refused(tmp_path):
    goal = {"goals": [{"id": 0, "blocks": [{"shape": "sphere", "pos": [0, 0, 0], "quat": [1, 0, 0, 0], "rgb": [1, 0, 0]}]}]}
    (tmp_path / "goals.json").write_text(json.dumps(goal))
    rc, log = run("experiments.compare_goals", "--goals", str(tmp_path), "--figure", "")
    assert rc == 2 and "unknown shape 'sphere'" in log and "Traceback" not in log, log


def test_table1_with_the_object_oracle_on_one_goal(tmp_path, capsys):
    out = tmp_path / "t.md"
    row = table1.table(table1.parse(["--goals", str(GOALS / "air-cube"), "--limit", "1", "--table-methods",
                                     "oracle-objects", "--oracle-iters", "2", "--oracle-samples", "20",
                                     "--out", str(tmp_path / "plan"), "--table-out", str(out)]))
    text = out.read_text()
    assert text.splitlines()[2] == "| paper | 92 |" and row in text and "| air-cube | 1/1 |" in text, text
    assert (tmp_path / "plan/oracle-objects/summary_air-cube.json").exists()
    assert capsys.readouterr().out.strip().splitlines()[-1] == f"wrote {out}"
    with pytest.raises(data.UserError, match="unknown method 'magic'"):
        table1.parse(["--table-methods", "ours,magic"])


def test_diagnose_with_the_shipped_model_blames_neither_perception_nor_physics(tmp_path):
    """With the shipped weights, the true action of every step of bridge/0 is nearest its own goal
    object, without f_physics and with it (README, section 3)."""
    cfg = diagnose.DiagnoseConfig(goals=str(GOALS / "bridge"), limit=1, iters=1, samples=8, threads=1,
                                  out=str(tmp_path / "diag"))
    blame = diagnose.diagnose(cfg)
    steps = json.loads((tmp_path / "diag/diagnose.json").read_text())["steps"]
    assert [s["step"] for s in steps] == [0, 1, 2, 3, 4]  # one per goal block, bottom up
    assert all(s["d_true"] > 0 for s in steps)  # our render of a true action is not the goal png's pixels
    assert all(s["perception_ok"] and s["physics_ok"] for s in steps), steps
    assert blame["perception"] == 0 and blame["physics"] == 0


def test_sawyer_eval_refuses_a_goal_set_with_a_pyramid():
    rc, log = run("experiments.sawyer_eval", "--goals", str(GOALS / "three-shapes"), "--limit", "1")
    assert rc == 2 and "error:" in log and "cannot pick" in log and "Traceback" not in log, log


def test_moved_plan_flags_point_to_their_scripts():
    p = subprocess.run([sys.executable, "plan.py", "--table"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "python -m experiments.table1" in p.stderr and "Traceback" not in p.stderr, p.stderr
    with pytest.raises(data.UserError, match="python -m experiments.figures"):
        plan.parse(["--figures"])
