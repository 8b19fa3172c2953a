"""experiments/test_experiments.py -- smoke tests of the experiment scripts, run as a user runs them.

    python -m pytest -q experiments/test_experiments.py
"""
import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import data
import util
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
    assert saved["goals"] == 50 and abs(saved["mask_iou"] - iou) < 1e-9 and util.read_png(fig).shape[2] == 3


def test_goal_file_with_unknown_shape_is_refused(tmp_path):
    goal = {"goals": [{"id": 0, "blocks": [{"shape": "sphere", "pos": [0, 0, 0], "quat": [1, 0, 0, 0], "rgb": [1, 0, 0]}]}]}
    (tmp_path / "goals.json").write_text(json.dumps(goal))
    rc, log = run("experiments.compare_goals", "--goals", str(tmp_path), "--figure", "")
    assert rc == 2 and "unknown shape 'sphere'" in log and "Traceback" not in log, log


def test_table1_with_the_object_oracle_on_one_goal(tmp_path, capsys):
    out = tmp_path / "t.md"
    row = table1.table(table1.parse(["--goals", str(GOALS / "air-cube"), "--limit", "1", "--table-methods",
                                     "oracle-objects,oracle-objects:per-goal", "--oracle-iters", "2",
                                     "--oracle-samples", "20", "--out", str(tmp_path / "plan"), "--table-out", str(out)]))
    lines = out.read_text().splitlines()
    assert lines[2].startswith("| | paper | all | air-cube | s/action |"), lines
    assert row == lines[4] and row.startswith("| Oracle (objects) | 92% | 100% (1/1) | 1/1 | "), lines
    assert lines[5].startswith("| Oracle (objects), per-goal | 92% | ") and "out-of-order step: 0" in lines[5], lines
    assert (tmp_path / "plan/oracle-objects/summary_air-cube.json").exists()
    assert json.loads((tmp_path / "plan/oracle-objects-per-goal/summary_air-cube.json").read_text())["search"] == "per-goal"
    assert (tmp_path / "t_accuracy.png").exists() and (tmp_path / "t.json").exists()
    assert capsys.readouterr().out.strip().splitlines()[-1].startswith(f"wrote {out}")
    # --reuse reads the builds made the same way, and rebuilds a row whose budget changed
    rec = tmp_path / "plan/oracle-objects/air-cube" / f"{data.load_goals(GOALS / 'air-cube')[0]['id']}.json"
    stamp = rec.stat().st_mtime_ns
    args = ["--goals", str(GOALS / "air-cube"), "--limit", "1", "--table-methods", "oracle-objects", "--oracle-iters", "2",
            "--out", str(tmp_path / "plan"), "--table-out", str(out), "--reuse"]
    assert table1.table(table1.parse(args + ["--oracle-samples", "20"])) == row and rec.stat().st_mtime_ns == stamp
    table1.table(table1.parse(args + ["--oracle-samples", "21"]))
    assert rec.stat().st_mtime_ns != stamp
    stamp = rec.stat().st_mtime_ns  # a run of more goals holds the builds of fewer: read, not rebuilt
    assert "/2 |" in table1.table(table1.parse(args + ["--oracle-samples", "21", "--limit", "2"])) and rec.stat().st_mtime_ns != stamp
    stamp = rec.stat().st_mtime_ns
    table1.table(table1.parse(args + ["--oracle-samples", "21"]))
    assert rec.stat().st_mtime_ns == stamp
    with pytest.raises(util.UserError, match="unknown method 'magic'"):
        table1.parse(["--table-methods", "ours,magic"])
    with pytest.raises(util.UserError, match="unknown search 'beam'"):
        table1.parse(["--table-methods", "ours:beam"])


def test_diagnose_with_the_shipped_model_blames_neither_perception_nor_physics(tmp_path):
    """With the shipped weights, the true action of every step of bridge/0 is nearest its own goal
    object, without f_physics and with it (README, section 3)."""
    cfg = diagnose.DiagnoseConfig(goals=str(GOALS / "bridge"), limit=1, iters=1, samples=8, threads=1,
                                  out=str(tmp_path / "diag"), scan_x=True, scan_z=True, scan_y=True)
    blame = diagnose.diagnose(cfg)
    saved = json.loads((tmp_path / "diag/diagnose.json").read_text())
    steps = saved["steps"]
    # the x-scan: offset 0 is the true action, which rebuilds the goal, so every tolerance holds 0
    assert all(s["scan"]["tol_lo"] is not None and s["scan"]["tol_lo"] <= 0 <= s["scan"]["tol_hi"] for s in steps), steps
    assert saved["scan_x"]["bridge"]["steps"] == 5 and saved["scan_z"]["bridge"]["steps"] == 5
    assert saved["scan_y"]["bridge"]["steps"] == 5 and [s["scan_y"]["goal_z"] > 1.2 for s in steps] == [False] * 4 + [True]
    y = steps[-1]["scan_y"]  # the top block's depth scan: MuJoCo's band holds the true depth
    assert y["tol_lo"] <= 0 <= y["tol_hi"] and y["within_nophysics"] == (y["tol_lo"] <= y["model_offset_nophysics"] <= y["tol_hi"]), y
    assert all(s["scan_z"]["tol_lo"] is not None and s["scan_z"]["tol_lo"] <= 0 <= s["scan_z"]["tol_hi"] for s in steps)
    chosen = [s["scan"] for s in steps if s["scan"]["chosen_offset"] is not None]  # where the search chose that block
    assert all(c["chosen_within"] == (c["tol_lo"] <= c["chosen_offset"] <= c["tol_hi"]) for c in chosen), chosen
    assert [s["step"] for s in steps] == [0, 1, 2, 3, 4]  # one per goal block, bottom up
    assert all(s["d_true"] > 0 for s in steps)  # our render of a true action is not the goal png's pixels
    assert all(s["perception_ok"] and s["physics_ok"] for s in steps), steps
    assert blame["perception"] == 0 and blame["physics"] == 0


def test_sawyer_eval_refuses_a_goal_set_with_a_pyramid():
    rc, log = run("experiments.sawyer_eval", "--goals", str(GOALS / "three-shapes"), "--limit", "1")
    assert rc == 2 and "error:" in log and "cannot pick" in log and "Traceback" not in log, log


# ---------------------------------------------------------------------------------------------
# The Sawyer's segmentation (sawyer_sim.py, Sec. 3.4) and its count probe (sawyer_eval --probe-segments)
# ---------------------------------------------------------------------------------------------
def test_two_touching_blocks_with_a_blended_edge_are_two_segments():
    import sawyer_sim as S
    A, B = np.array([200, 100, 60.0]), np.array([150, 100, 110.0])  # chromaticity 0.14 apart
    img = np.zeros((16, 30, 3))
    img[:, :14], img[:, 16:] = A, B
    img[:, 14], img[:, 15] = A + (B - A) / 3, A + 2 * (B - A) / 3  # the downsample's blend: steps of 0.05
    img = np.clip(img + np.random.default_rng(0).normal(0, 2, img.shape), 0, 255).astype(np.uint8)
    keep = S.colour_filter(img)
    assert keep.all()
    assert len(S.components(img, keep, edge_aware=False)) == 1  # the plain rule chains across the blend
    masks = S.components(img, keep)  # edge-aware: the blended columns do not link
    assert len(masks) == 2 and masks[:, :, :14].any(0).all() and masks[:, :, 16:].any(0).all()
    left = masks[int(masks[0, 0, 0] == 0)]
    assert left[:, :14].all() and not left[:, 16:].any()  # each block whole, and only itself


def test_a_single_rendered_block_is_not_split_and_the_layer_cut_splits_a_one_colour_stack():
    import sawyer_sim as S
    w = S.SawyerWorld(1)
    seg = S.SegConfig(nn_masks=False)
    for shape, yaw, rgb in (("cube", 0.6, [0.9, 0.85, 0.3]), ("horizontal_rectangle", 0.0, [0.2, 0.5, 0.9])):
        w.reset([data.Block(shape, [-0.4, -0.3, -0.1], data.yaw_quat(yaw), rgb)])
        assert len(S.segment(w.camera(), seg, None)[1]) == 1, shape  # two lit faces, a highlight: one segment
    red = [0.9, 0.2, 0.2]
    w.reset([data.Block("cube", [0.0, -0.25, -0.1], data.yaw_quat(0.0), red),
             data.Block("horizontal_rectangle", [0.0, -0.25, 0.7], data.yaw_quat(0.0), red)])
    img, true = w.camera(), w.camera_masks()
    rows = sawyer_eval.layer_rows(w)
    mid = [float(np.flatnonzero(t.any(1)).mean()) for t in true]  # the cube's and the rectangle's middle rows
    assert mid[1] < rows[0] < mid[0] and abs(rows[0] - rows[1] - 12) < 1  # layers 0.8 apart are ~12 rows here
    assert len(S.segment(img, seg, None)[1]) == 1  # the paper's rule cannot split one colour
    cut = S.segment(img, seg, None, None, lambda m: sawyer_eval.layer_cut(m, rows))[1]  # --layer-cut, by the refine hook
    assert len(cut) == 2 and all((c & t).sum() / (c | t).sum() > 0.8 for c, t in zip(cut, true[[1, 0]])), cut.sum((1, 2))  # IoU 0.95, 0.83
    w.close()


def test_pixel_terms_render_each_sample_once_per_batch():
    """The per-goal search scores each batch twice (against the nearest goal object, then against its
    own): a second call with the same ``o_bar`` renders only what the first did not; frac 0.5
    renders the best one of the two samples; a new batch renders again."""
    import torch
    import sawyer_sim as S
    calls = []
    f = lambda O: (calls.append(len(O)) or O[:, 0, :3, None, None].expand(-1, 3, 64, 64),)  # paints o's first 3 numbers
    cost = S.pixel_terms(f, torch.eye(4)[:2], torch.zeros(2, 3, 64, 64), frac=0.5)
    o_m, o_bar = torch.zeros(2, 4), torch.tensor([[0.0, 0, 0, 0], [1, 0, 0, 0]])
    cost(None, o_m, o_bar, np.array([0, 0]))
    cost(None, o_m, o_bar, np.array([1, 0]))
    assert calls == [2]  # f_render(o_bar) and f_render(o_m) of one sample, once
    cost(None, o_m, o_bar.clone(), np.array([1, 0]))
    assert calls == [2, 2]


def test_a_shaded_side_face_joins_its_block_and_the_rim_grows_as_a_blend():
    import sawyer_sim as S
    lowest = min(data.load_goals(GOALS / "sawyer")[22]["blocks"], key=lambda b: b.pos[2])  # a cube, its side face in shade
    w = S.SawyerWorld(1)
    w.reset([lowest])
    img, (true,) = w.camera(), w.camera_masks()
    w.close()
    iou = lambda m: float((m & true).sum() / (m | true).sum())
    plain = S.segment(img, S.SegConfig(nn_masks=False, face_w=0, blend=0.0), None)[1]
    faces = S.segment(img, S.SegConfig(nn_masks=False, face_w=8, blend=0.0), None)[1]
    blend = S.segment(img, S.SegConfig(nn_masks=False, face_w=8, blend=0.06), None)[1]
    assert len(plain) == 2 and len(faces) == 1 and len(blend) == 1  # merge_similar joins the side face to its block
    assert iou(blend[0]) > iou(faces[0]) + 0.02 and iou(blend[0]) > 0.95, (iou(faces[0]), iou(blend[0]))  # the rim: only blended pixels


def test_probe_segments_on_two_goals_and_its_bad_input(tmp_path, capsys):
    out = tmp_path / "probe"
    cfg = util.cli(sawyer_eval.SawyerEvalConfig, sawyer_eval.PRESETS,
                   ["--probe-segments", "--limit", "2", "--out", str(out)])
    summary = sawyer_eval.probe_segments(cfg)
    lines = capsys.readouterr().out.strip().splitlines()
    assert [l.split("count right")[0].split(None, 1)[1].strip() for l in lines[:4]] == \
        ["goal images", "views while building", "recoloured goals", "stored goal images"], lines
    s = summary["views while building"]
    assert summary["goal images"]["views"] == 2 and summary["recoloured goals"]["views"] == 8 and s["views"] == 1 + 2
    assert 0 <= s["right"] <= s["views"] and 0 < s["iou_mean"] <= 1
    saved = json.loads(out.with_suffix(".json").read_text())
    assert saved["variant"] == "edge-aware, grown into blends > 0.06 + side faces < 8 columns + layer cut" and len(saved["views"]) == 2 + 3 + 8 + 2
    # a goal set without masks.npz, and --seeds that are not numbers: one clear line each
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "goals.json").write_text((GOALS / "sawyer" / "goals.json").read_text())
    rc, log = run("experiments.sawyer_eval", "--probe-segments", "--goals", str(bare), "--limit", "1")
    assert rc == 2 and "no true masks (masks.npz)" in log and "Traceback" not in log, log
    rc, log = run("experiments.sawyer_eval", "--seeds", "0,one")
    assert rc == 2 and "--seeds '0,one': give comma-separated integers" in log and "Traceback" not in log, log
    rc, log = run("experiments.sawyer_eval", "--search", "per-goal", "--samples", "8")  # goals of 5 blocks need 10
    assert rc == 2 and "over 5 goal objects left" in log and "Traceback" not in log, log
    rc, log = run("experiments.sawyer_eval", "--true-at", "goals")  # the places are goal, line3, embedder
    assert rc == 2 and "--true-at takes a comma-separated list of goal, line3, embedder" in log and "Traceback" not in log, log


def test_oracle_masks_build_a_one_block_goal(tmp_path):
    import sawyer_sim as S
    cfg = S.SawyerConfig(oracle_masks=True, nn_masks=False, embedder=False, iters=3, samples=100)
    b = S.Builder(cfg, quiet=True)
    goal = {"id": 0, "blocks": [data.Block("cube", [0.3, -0.2, -0.1], data.yaw_quat(0.2), [0.2, 0.4, 0.9])]}
    b.world.reset(goal["blocks"])
    b.world.camera()
    true = b.world.camera_masks()
    segs, masks = S.segment(b.world.camera(), b.seg, None, true)
    assert (masks == true).all()  # the oracle's masks are MuJoCo's, untouched
    r = b.build(goal, np.random.default_rng([0, 0]))
    assert r["n_segments"] == 1 and r["success"], r
    b.cfg = replace(cfg, search="per-goal")  # lines 4-5 by plan.search_actions, as plan.py's --search
    r = b.build(goal, np.random.default_rng([0, 1]))
    assert r["n_segments"] == 1 and r["success"], r


def test_diagnose_shapes_scores_each_resting_rectangle_against_cubes(tmp_path):
    """Goal 1 of goals/sawyer is three rectangles stacked: two rest on others.  With true masks,
    the shipped model's d_m prefers the true rectangle to every cube in its place."""
    cfg = sawyer_eval.SawyerEvalConfig(oracle_masks=True, nn_masks=False, embedder=False, limit=2,
                                       out=str(tmp_path / "shapes"))
    summary = sawyer_eval.diagnose_shapes(cfg)
    assert [(r["goal"], r["block"]) for r in summary["rows"]] == [(1, 1), (1, 2)], summary["rows"]
    assert summary["cube_wins_d"] == 0 and (tmp_path / "shapes.json").exists()
    for r in summary["rows"]:
        total = lambda who: sum(r[who][t] for t in ("d", "obs", "move"))  # d_m + the two pixel terms
        assert r["segments"] == 3 and r["rect"]["obs"] > 0 and r["cube"]["move"] > 0, r  # the terms were rendered
        assert r["cube_wins_total"] == (total("cube") < total("rect")), r  # and the verdict is on their sum


def test_closed_loop_report_names_each_search_beside_the_teacher_forced_shares(tmp_path):
    from experiments import closed_loop
    goal = [data.Block("cube", [0, 0, -0.1], rgb=[1, 0, 0]), data.Block("cube", [0, 0, 0.7], rgb=[0, 0, 1])]
    built = [data.Block("cube", [0, 0, -0.1], rgb=[0, 0, 1]), data.Block("cube", [0, 0, 0.7], rgb=[1, 0, 0])]
    rec = dict(set="s", id=0, success=False, goal=[b.to_json() for b in goal], built=[b.to_json() for b in built],
               actions=[dict(goal_object=1), dict(goal_object=0)])  # the upper block first
    (tmp_path / "run/s").mkdir(parents=True)
    (tmp_path / "run/s/0.json").write_text(json.dumps(rec))
    (tmp_path / "run/s/1.json").write_text(json.dumps({**rec, "id": 1, "shapes_ok": False}))  # also a wrong shape
    (tmp_path / "run/summary_s.json").write_text(json.dumps(dict(search="per-goal", order="bottom-up")))
    (tmp_path / "diagnose.json").write_text(json.dumps(dict(search="cem", steps=[{}] * 4, blame=dict(perception=0.25))))
    lines = closed_loop.report([tmp_path / "run"], [tmp_path / "diagnose.json"])
    assert lines[0].startswith("closed-loop --search per-goal --order bottom-up (") and "order 2 (100%)" in lines[0], lines
    assert "failed 2  ended by an out-of-order step 2  first error" in lines[0], lines
    assert lines[0].endswith("failed builds holding a block of the wrong shape 1/2"), lines
    assert lines[1].startswith("closed-loop (") and "depth: corr(action y, goal y) floor nan (n 0" in lines[1], lines
    assert lines[2].startswith("teacher-forced --search cem (") and "4 steps): perception 25%" in lines[2], lines
    with pytest.raises(util.UserError, match="no .*diagnose.json: run `python -m experiments.diagnose"):
        closed_loop.main([str(tmp_path / "run"), "--diagnose", str(tmp_path / "none/diagnose.json")])


def test_closed_loop_prints_the_hands_record_line_for_runs_that_kept_it(tmp_path):
    """A build whose first block fell 0.8 from where the hand let it go: the record line counts it,
    and the build as one whose record was wrong before its last step."""
    from experiments import closed_loop
    cube = lambda x, z: data.Block("cube", [x, 0, z]).to_json()
    rec = dict(set="s", id=0, success=False, goal=[cube(0, -0.1), cube(0, 0.7)], built=[cube(0.8, -0.1), cube(0, -0.1)],
               released=[cube(0, -0.1), cube(0, -0.05)], actions=[dict(goal_object=0), dict(goal_object=1)])
    (tmp_path / "run/s").mkdir(parents=True)
    (tmp_path / "run/s/0.json").write_text(json.dumps(rec))
    lines = closed_loop.report([tmp_path / "run"])
    assert lines[2].endswith("hand's record: blocks 2, released more than 0.1 from where they rest 1, more than 0.3 1  |  "
                             "builds with such a block before the last 1 (failed 1)"), lines


def test_closed_loop_tells_a_block_that_fell_from_one_released_in_the_wrong_place():
    from experiments import closed_loop
    goal = [data.Block("cube", [0, -0.25, -0.1]), data.Block("cube", [0, -0.25, 0.7])]
    act = lambda x, y, z, g: dict(x=x, y=y, z=z, goal_object=g)
    toppled = dict(success=False, goal=[b.to_json() for b in goal],  # released 0.45 behind its support: it fell back
                   built=[goal[0].to_json(), data.Block("cube", [0, -1.6, -0.1]).to_json()],
                   actions=[act(0, -0.25, -0.1, 0), act(0, -0.7, 0.7, 1)])
    wrong = dict(toppled, built=[goal[0].to_json(), data.Block("cube", [1.2, -0.25, -0.1]).to_json()],
                 actions=[act(0, -0.25, -0.1, 0), act(1.2, -0.25, -0.1, 1)])  # it rests where it was put: beside
    assert closed_loop.classify_build(toppled) == dict(label="fell", step=1)
    assert closed_loop.classify_build(wrong) == dict(label="missed", step=1)
    assert closed_loop.shares([toppled])["fell_support_off"] == 0  # at its goal pose on the true base it stands: its release was wrong
    d = closed_loop.depth([toppled, wrong])
    assert (d["fallen"], d["fallen_behind"]) == (1, 1) and d["bands"]["middle"]["n"] == 2, d  # one step of each build
    assert "fallen blocks 1, released more than 0.3 behind their goal 1" in closed_loop.depth_line(d)


def test_every_config_prints_its_help(capsys):
    """Every script's --help (argparse %-formats help strings: a bare % in a field's docstring broke it once)."""
    import train
    from experiments import bench_plan, bench_train, unet_baseline, validate
    configs = [data.DataConfig, train.TrainConfig, plan.PlanConfig, sawyer_eval.SawyerEvalConfig, bench_plan.BenchPlanConfig,
               bench_train.BenchConfig, compare_goals.CompareConfig, diagnose.DiagnoseConfig, figures.FiguresConfig,
               unet_baseline.UNetBaselineConfig, table1.Table1Config, validate.ValidateConfig]
    for cls in configs:
        with pytest.raises(SystemExit) as e:
            util.cli(cls, {}, ["--help"])
        assert e.value.code == 0, cls
        assert "--seed" in capsys.readouterr().out or cls in (compare_goals.CompareConfig, bench_train.BenchConfig)


def test_validate_builds_once_per_seed_and_prints_the_mean(tmp_path, capsys):
    from experiments import validate
    root = Path(__file__).resolve().parent.parent
    args = [str(root / "results/o2p2_medium.pt"), "--goals", str(root / "goals"), "--limit", "1", "--iters", "1",
            "--samples", "8", "--out", str(tmp_path)]
    validate.main(args + ["--seeds", "0,1"])
    lines = [l for l in capsys.readouterr().out.splitlines() if l.startswith("validation")]
    assert len(lines) == 3 and "seed 0  built" in lines[0] and "seed 1  built" in lines[1], lines
    assert "over seeds 0,1 (" in lines[2], lines
    rows = [json.loads(l) for l in (tmp_path / "validation.jsonl").read_text().splitlines()]
    assert [r["seed"] for r in rows] == [0, 1] and all(r["n"] == 3 for r in rows)  # one goal of each of the 3 sets
    assert (tmp_path / "o2p2_medium").is_dir() and (tmp_path / "o2p2_medium_seed1").is_dir()
    with pytest.raises(util.UserError, match="repeats a seed"):
        validate.main(args + ["--seeds", "0,0"])


def test_validate_table1_and_sawyer_refuse_an_unknown_order_in_one_line():
    for script in ("experiments.validate", "experiments.table1", "experiments.sawyer_eval"):
        rc, log = run(script, *(["results/o2p2_medium.pt"] if script.endswith("validate") else []), "--order", "sideways")
        assert rc == 2 and "unknown --order 'sideways': use one of greedy, bottom-up" in log, (script, log)
        assert "Traceback" not in log, log


def test_validate_refuses_a_file_that_is_not_a_checkpoint_by_name():
    rc, log = run("experiments.validate", "/etc/passwd", "--limit", "1")
    assert rc == 2 and "/etc/passwd is not an O2P2 checkpoint" in log and "Traceback" not in log, log


# -- training pairs from the planner's own builds (experiments/planner_pairs.py) -----------------
def small_collection(out, **kw):
    from experiments import planner_pairs as pp
    cfg = pp.CollectConfig(checkpoint=str(ROOT / "results/o2p2_medium.pt"), out=str(out), goals=2, min_blocks=6,
                           max_blocks=6, iters=1, samples=30, elites=1, goals_per_shard=1, workers=1, **kw)
    return pp, cfg, pp.collect(cfg)


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    return small_collection(tmp_path_factory.mktemp("pp") / "planner")


def test_a_tiny_collection_writes_a_dataset_that_trains_with_six_objects_a_scene(collected, tmp_path):
    import train
    pp, cfg, summary = collected
    d = data.load_dataset(cfg.out)
    n_obj = d["valid"].sum(1)
    assert d["valid"].shape[1] == pp.K_MAX and summary["pairs"] == len(d["I0"])
    assert n_obj.max() == 6 and set(np.unique(d["kind"])) == {0, 1, 2}  # chosen, elite, expert; a 6-block goal's last step
    assert (d["shape"][~d["valid"]] == -1).all()  # padding past each scene's objects
    # the planner's scenes, more than five blocks, train at tiny size (K padded per batch)
    run_cfg = train.TrainConfig(data=cfg.out, out=str(tmp_path / "run"), heldout=4, D=16, percept_width=4,
                                physics_hidden=16, render_width=4, batch=8, steps=3, minutes=0, vgg="none", eval_every=3,
                                threads=1, warmup=1)
    metrics = train.train(run_cfg)
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert saved["step"] == 3 and np.isfinite(metrics["mse_I1"]) and metrics["mse_I1"] < 1


def test_the_expert_pair_lands_on_its_goal_block_at_every_step_of_a_correct_build():
    from experiments import planner_pairs as pp
    goal = data.random_goal(np.random.default_rng([5, 31, 0]), 5)["blocks"]
    world, aimed = data.World(pp.K_MAX), []
    while (k := pp.expert_next(goal, aimed, prefer=-1)) is not None:
        p = data.drop_pair(world, [goal[j] for j in aimed], plan.action_block(data.true_action(goal[k])))
        assert np.abs(p["S1"][0].pos - goal[k].pos).max() < 0.1, (k, aimed)
        aimed.append(k)
    assert sorted(aimed) == list(range(len(goal)))


def test_a_goal_that_hits_dead_ends_is_drawn_with_fewer_blocks_down_to_the_minimum(monkeypatch):
    from experiments import planner_pairs as pp
    asked = []

    def random_goal(rng, n):  # only structures of at most 3 blocks can be made
        asked.append(n)
        if n > 3:
            raise util.UserError("dead end")
        return dict(id="random", blocks=[None] * n)

    monkeypatch.setattr(data, "random_goal", random_goal)
    goal = pp.goal_of(pp.CollectConfig(min_blocks=3, max_blocks=9, seed=0), 2)  # goal 2 of seed 0 draws 9 blocks
    assert len(goal["blocks"]) == 3 and goal["id"] == "random2"
    assert asked == [9, 9, 9, 8, 8, 8, 7, 7, 7, 6, 6, 6, 5, 5, 5, 4, 4, 4, 3]  # three draws, then a block fewer
    monkeypatch.setattr(data, "random_goal", lambda rng, n: random_goal(rng, 99))
    with pytest.raises(util.UserError, match="try another --seed"):
        pp.goal_of(pp.CollectConfig(min_blocks=3, max_blocks=9, seed=0), 2)


def test_an_interrupted_collection_resumes_and_another_model_size_is_refused_by_name(collected, tmp_path):
    pp, cfg, summary = collected
    folder = tmp_path / "again"
    meta = json.loads((Path(cfg.out) / "config.json").read_text())
    folder.mkdir()
    (folder / "shard_00000.npz").write_bytes((Path(cfg.out) / "shard_00000.npz").read_bytes())
    first = meta["stats"]["0"]
    util.write_json(folder / "config.json", dict(meta, files=["shard_00000.npz"], n=first["pairs"], stats={"0": first}))
    _, _, again = small_collection(folder)  # shard 1 is made again, shard 0 is kept
    assert again["pairs"] == summary["pairs"]
    a, b = data.load_dataset(cfg.out), data.load_dataset(folder)
    assert all(np.array_equal(a[k], b[k]) for k in a)  # a build depends on its seeds alone
    util.write_json(folder / "config.json", dict(meta, model_config=dict(meta["model_config"], D=64)))
    with pytest.raises(util.UserError, match=r"size .*'D': 64.* is of size .*'D': 128"):
        small_collection(folder)


def test_replay_turns_each_recorded_step_into_a_pair_and_prints_the_three_cells(tmp_path):
    from experiments import planner_pairs as pp
    steps = [dict(shape="cube", x=0.0, y=-0.2, z=z, yaw=0.0, rgb=[1.0, 0.2, 0.2], d=0.0, goal_object=i)
             for i, z in enumerate((-0.1, 1.5))]  # a cube on the floor, then one dropped 0.8 onto it
    util.write_json(tmp_path / "set" / "0.json", dict(actions=steps))
    lines = pp.replay(pp.CollectConfig(checkpoint=str(ROOT / "results/o2p2_medium.pt"), replay=str(tmp_path), reference=3))
    assert lines[0].startswith(f"replay {tmp_path}  pairs 2  mse_I1 ") and "> 5 objects 0" in lines[0]
    assert "falls > 0.2 1  mse_I1" in lines[0]  # the second cube falls 0.8 - 0.0 onto the first
    assert lines[1].startswith("training sampling (3 pairs, seed 99)  pairs 3  mse_I1 ")
