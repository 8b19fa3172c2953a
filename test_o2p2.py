"""test_o2p2.py -- smoke tests that fail when the world or the model is wrong.

    python -m pytest -q   # these tests, every module's doctests, experiments/ and the assignments' checkers (pytest.ini); the time is in the README
"""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import data
import util
import observe
import perceive
import plan
import train
from data import Block, World
from util import UserError

HERE = Path(__file__).resolve().parent


def run(*args, cwd=HERE):
    """Run a script as a user would; returns (exit code, stdout + stderr)."""
    p = subprocess.run([sys.executable, *args], cwd=cwd, capture_output=True, text=True, timeout=300)
    return p.returncode, p.stdout + p.stderr


def bottom_z(b: Block) -> float:
    return b.pos[2] - data.HALF[b.shape][2]


# ---------------------------------------------------------------------------------------------
# The block world (data.py)
# ---------------------------------------------------------------------------------------------
def test_dropped_block_rests_on_floor_then_on_block():
    w = World(2)
    w.reset([Block("cube", [0.0, -0.2, 1.0])])
    w.settle(max_steps=2000)
    (b,) = w.blocks()
    assert abs(bottom_z(b) - data.FLOOR_Z) < 0.01, b.pos  # on the floor: not sunk, not floating
    w.reset([b, Block("cube", [0.05, -0.2, 2.0])])
    w.settle(max_steps=2000)
    lower, upper = w.blocks()
    assert abs(bottom_z(upper) - (lower.pos[2] + 0.4)) < 0.01, (lower.pos, upper.pos)  # on top of it
    assert abs(upper.pos[0] - 0.05) < 0.05  # it did not slide off
    assert min((c.dist for c in w.data.contact[:w.data.ncon]), default=0) > -0.01  # nothing inside anything


@pytest.mark.skipif(__import__("importlib.util").util.find_spec("triton") is None,
                    reason="no triton: torch's CPU build (the crash needs the CUDA build's triton beside Mesa's llvmpipe)")
def test_a_render_then_an_optimizer_and_triton_do_not_crash():
    """torch's CUDA build: a MuJoCo EGL frame, then torch.optim.Adam (which imports torch._dynamo and triton),
    segfaulted (exit 139) until data.py loaded triton before the first GL context (results/NOTES.md section 18)."""
    code = ("import data, torch; w = data.World(1); w.reset([data.Block('cube', [0, 0, 0])]); img = w.render(); "
            "torch.optim.Adam(torch.nn.Linear(2, 2).parameters()); import triton; print('ok', img.shape)")
    rc, log = run("-c", code)
    assert rc == 0 and "ok (64, 64, 3)" in log, (rc, log[-2000:])


def test_held_block_does_not_move_until_released():
    w = World(2)
    w.reset([Block("tetrahedron", [1.2, -0.2, 1.5], data.yaw_quat(0.7)), Block("cube", [0.0, -0.2, -0.1])])
    w.hold(0)
    before = w.blocks()[0]
    w.step(500)  # one second
    held = w.blocks()[0]
    np.testing.assert_allclose(held.pos, before.pos, atol=1e-9)
    np.testing.assert_allclose(held.quat, before.quat, atol=1e-9)
    w.release(0)
    w.settle(max_steps=2000)
    assert abs(bottom_z(w.blocks()[0]) - data.FLOOR_Z) < 0.01  # once let go it falls to the floor


def test_masks_cover_their_block_and_no_other():
    # a red cube in front of (nearer the camera than) a green rectangle, overlapping in the image
    red, green = np.array([1.0, 0.1, 0.1]), np.array([0.1, 1.0, 0.1])
    w = World.from_blocks([Block("cube", [0.3, 0.5, -0.1], rgb=red), Block("horizontal_rectangle", [0.0, -0.5, -0.1], rgb=green)])
    img, (m_red, m_green) = w.render().astype(int), w.masks()
    reddish, greenish = img[..., 0] > img[..., 1] + 60, img[..., 1] > img[..., 0] + 60
    assert m_red.sum() > 50 and m_green.sum() > 50
    inner = lambda m: m & np.roll(m, 1, 0) & np.roll(m, -1, 0) & np.roll(m, 1, 1) & np.roll(m, -1, 1)
    # inside its one-pixel rim (the original's dilation) a mask holds its block and nothing else
    assert reddish[inner(m_red)].mean() > 0.97 and greenish[inner(m_green)].mean() > 0.97
    assert not reddish[inner(m_green)].any() and not greenish[inner(m_red)].any()
    assert (reddish & ~m_red).sum() == 0 and (greenish & ~m_green).sum() == 0  # every coloured pixel is covered
    w_alone = World.from_blocks([Block("horizontal_rectangle", [0.0, -0.5, -0.1], rgb=green)])
    assert w_alone.masks()[0].sum() > m_green.sum() + 20  # occlusion: the cube hides part of it


def test_one_block_renders_where_the_camera_says():
    x, z = 1.0, -0.1
    w = World.from_blocks([Block("cube", [x, 0.0, z])])
    (m,) = w.masks()
    f = 32 / np.tan(np.radians(45 / 2))  # pinhole focal length in 64-pixel units, fovy 45
    u = 32 + f * x / 5.0 - 0.5  # camera at y = 5: depth 5; pixel centres at i + 0.5
    v = 32 - f * (z - 1.0) / 5.0 - 0.5  # +z is up in the image
    rows, cols = np.nonzero(m)
    assert abs(cols.mean() - u) < 1.5 and abs(rows.mean() - v) < 2.0, (cols.mean(), u, rows.mean(), v)
    assert rows.max() - rows.min() > 8  # a block, not a speck


def test_same_seed_same_data_whatever_the_workers(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    data.generate(data.DataConfig(n=6, out=str(a), shard=3, workers=1, seed=3))
    data.generate(data.DataConfig(n=6, out=str(b), shard=3, workers=2, seed=3))
    da, db = data.load_dataset(a), data.load_dataset(b)
    for k in da:
        np.testing.assert_array_equal(da[k], db[k], err_msg=k)
    assert not np.array_equal(da["I0"][0], da["I0"][1])
    assert da["valid"].sum(1).min() >= 2  # a held block and at least one resting block
    c = tmp_path / "c"  # a small job with the default shard size: cut into one shard per worker, same data
    data.generate(data.DataConfig(n=6, out=str(c), workers=2, seed=3))
    assert json.loads((c / "config.json").read_text())["shard"] == 3 and len(list(c.glob("shard_*.npz"))) == 2
    dc = data.load_dataset(c)
    for k in da:
        np.testing.assert_array_equal(da[k], dc[k], err_msg=k)


def test_drop_builds_a_tower_and_lifts_a_block_out_of_another():
    w = data.scene_world(3)
    base = Block("horizontal_rectangle", [0.0, -0.2, -0.1], rgb=[1, 0, 0])
    placed = w.drop([], base)
    cube = Block("cube", [0.3, -0.2, -0.1], rgb=[0, 1, 0])  # released inside the rectangle: raised until free
    placed2 = w.drop(placed, cube)
    assert cube.pos[2] == -0.1 and len(placed) == 1  # the inputs are left alone
    lower, upper = placed2
    assert [b.shape for b in placed2] == ["horizontal_rectangle", "cube"]
    assert abs(lower.pos[2] + 0.1) < 0.01 and abs(bottom_z(upper) - (lower.pos[2] + 0.4)) < 0.01  # on top of it
    assert abs(upper.pos[0] - 0.3) < 0.05  # raised straight up, not pushed sideways
    placed3 = w.drop(placed2, Block("tetrahedron", [0.3, -0.2, 1.2], rgb=[0, 0, 1]))  # dropped from above
    assert abs(bottom_z(placed3[2]) - (upper.pos[2] + 0.4)) < 0.02 and max(w.speeds()) < 0.05
    assert all(np.abs(a.pos - b.pos).max() < 0.01 for a, b in zip(placed3, placed2))  # nothing below moved


def test_generation_resumes_and_rejects_bad_input(tmp_path):
    out = tmp_path / "d"
    rc, log = run("data.py", "--n", "4", "--shard", "2", "--workers", "1", "--out", str(out))
    assert rc == 0, log
    first = (out / "shard_00000.npz").read_bytes()
    (out / "shard_00001.npz").unlink()  # as if interrupted
    rc, log = run("data.py", "--n", "4", "--shard", "2", "--workers", "1", "--out", str(out))
    assert rc == 0 and "resuming: 2 of 4" in log, log
    assert (out / "shard_00000.npz").read_bytes() == first

    rc, log = run("data.py", "--n", "0", "--out", str(tmp_path / "e"))
    assert rc == 2 and "--n must be a positive" in log and "Traceback" not in log
    rc, log = run("data.py", "--n", "4", "--seed", "5", "--shard", "2", "--out", str(out))
    assert rc == 2 and "holds another dataset" in log and "Traceback" not in log
    rc, log = run("data.py", "--n", "6", "--shard", "2", "--workers", "1", "--out", str(out))  # a dataset grows
    assert rc == 0 and "growing" in log and "resuming: 4 of 6" in log, log
    assert (out / "shard_00000.npz").read_bytes() == first and len(data.load_dataset(out)["I0"]) == 6
    (out / "shard_00001.npz").write_bytes(b"not a zip")
    with pytest.raises(util.UserError, match="corrupt shard"):
        data.load_dataset(out)


def test_off_support_drops_sit_beside_a_block_centre_and_zero_keeps_the_original_draws(tmp_path):
    w = data.World(data.K)
    a = data.sample_pair(w, np.random.default_rng([0, 3]))
    b = data.sample_pair(w, np.random.default_rng([0, 3]), off_support=0.0)
    np.testing.assert_array_equal(a["I1"], b["I1"])  # the flag off draws exactly what the original rule drew
    for i in range(3):
        p = data.sample_pair(w, np.random.default_rng([1, i]), off_support=1.0)
        h = p["S0"][0].pos  # the held block where it was let go
        assert any(0.3 <= abs(h[0] - r.pos[0]) <= 1.0 and abs(h[1] - r.pos[1]) <= 0.25 and 0.8 <= h[2] - r.pos[2] <= 1.2
                   for r in p["S0"][1:]), (h, [r.pos for r in p["S0"][1:]])
    rc, log = run("data.py", "--n", "4", "--off-support", "2", "--out", str(tmp_path / "o"))
    assert rc == 2 and "--off-support is a share" in log and "Traceback" not in log


def test_random_goal_takes_its_shapes_and_leaves_the_world_cache_whole():
    g = data.random_goal(np.random.default_rng(3), 3, shapes=("cube", "horizontal_rectangle"))
    assert {b.shape for b in g["blocks"]} <= {"cube", "horizontal_rectangle"} and len(g["blocks"]) == 3
    assert set(data.WORLDS[(3, False)].capacity) == set(data.SHAPES)  # the cached world still holds every shape
    assert data.scene_world(3) is data.WORLDS[(3, False)]  # one explicit cache, reused
    assert data.SHAPES == ("cube", "horizontal_rectangle", "tetrahedron")  # nothing was patched


# ---------------------------------------------------------------------------------------------
# The model and its training (perceive.py, physics.py, render.py, train.py)
# ---------------------------------------------------------------------------------------------
def vgg_state_dict():
    """A made-up state dict in torchvision's vgg16().features layout (first 16 entries)."""
    torch.manual_seed(0)
    sd, c_in = {}, 3
    for i, c in [(0, 64), (2, 64), (5, 128), (7, 128), (10, 256), (12, 256), (14, 256)]:
        sd[f"{i}.weight"], sd[f"{i}.bias"] = torch.randn(c, c_in, 3, 3) * 0.05, torch.zeros(c)
        c_in = c
    return sd


def test_vgg_loader_accepts_torchvision_layout_and_rejects_others(tmp_path):
    good, full, bad = tmp_path / "good.pth", tmp_path / "full.pth", tmp_path / "bad.pth"
    torch.save(vgg_state_dict(), good)
    torch.save({"features." + k: v for k, v in vgg_state_dict().items()}, full)  # whole vgg16() layout
    wrong = vgg_state_dict()
    wrong["2.weight"] = torch.zeros(32, 64, 3, 3)
    torch.save(wrong, bad)
    for p in (good, full):
        vgg = train.load_vgg(str(p))
        assert tuple(vgg(torch.rand(1, 3, 64, 64)).shape) == (1, 128, 32, 32)  # relu2_2
    torch.testing.assert_close(train.load_vgg(str(good)).features[2].weight, vgg_state_dict()["2.weight"])
    with pytest.raises(util.UserError, match="wrong shapes at"):
        train.load_vgg(str(bad))
    (tmp_path / "junk.pth").write_text("hello")
    with pytest.raises(util.UserError, match="not a torch weights file"):
        train.load_vgg(str(tmp_path / "junk.pth"))


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    data.generate(data.DataConfig(n=48, out=str(out), shard=24, workers=2, seed=1))
    return out


def test_each_module_gets_only_its_own_loss(tiny_data):
    cfg = train.TrainConfig(D=16, percept_width=4, physics_hidden=16, render_width=4)
    model = train.O2P2(cfg)
    b = train.Pairs(str(tiny_data)).batch(np.arange(4), "cpu")
    out = model(b["S0"], b["valid"])
    l2_1, _ = train.image_losses(out["I1_hat"], b["I1"], None, 0.0)
    l2_1.backward()  # L_physics alone: reaches physics and renderer, not perception
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in model.percept.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.physics.parameters())
    model.zero_grad(set_to_none=True)
    out = model(b["S0"], b["valid"])
    train.image_losses(out["I0_hat"], b["I0"], None, 0.0)[0].backward()  # L_percept alone
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in model.physics.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.percept.parameters())


def tiny_cfg(**kw) -> "train.TrainConfig":
    return train.TrainConfig(**{**dict(D=32, percept_width=4, physics_hidden=32, render_width=4, vgg="none"), **kw})


def test_the_model_can_fit_four_pairs(tiny_data):
    """Overfitting 4 pairs must reach a low absolute error: a model stuck at the mean colour fails."""
    torch.manual_seed(0)
    cfg = tiny_cfg(lr=3e-3, clip=0.0, batch=4)
    model, pairs = train.O2P2(cfg), train.Pairs(str(tiny_data))
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    b = pairs.batch(np.arange(4), "cpu")
    mean_colour = float(((b["I1"] - b["I1"].mean((0, 2, 3), keepdim=True)) ** 2).mean())
    for _ in range(300):
        res = train.train_step(model, opt, b, None, 1.0, cfg, torch.device("cpu"), "fp32")
    assert res["l2_I0"] < 0.3 * mean_colour and res["l2_I1"] < 0.3 * mean_colour, (res, mean_colour)


def test_bf16_step_matches_fp32_step(tiny_data):
    cfg = tiny_cfg(batch=4)
    b = train.Pairs(str(tiny_data)).batch(np.arange(4), "cpu")
    losses = {}
    for precision in ("fp32", "bf16"):
        torch.manual_seed(0)  # the same weights for both
        model = train.O2P2(cfg)
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        losses[precision] = train.train_step(model, opt, b, None, 1.0, cfg, torch.device("cpu"), precision)
        assert all(p.dtype == torch.float32 for p in model.parameters())  # master weights stay fp32
    for k in ("l2_I0", "l2_I1"):  # bf16 keeps 8 bits of mantissa: about 1% on a mean of squares
        assert abs(losses["bf16"][k] - losses["fp32"][k]) < 0.02 * losses["fp32"][k], (k, losses)


def test_precision_falls_back_with_one_line(monkeypatch, capsys):
    monkeypatch.setattr(train, "fast_bf16", lambda device: (False, "CPU lacks AMX/AVX-512 bf16 units"))
    assert train.choose_precision("bf16", torch.device("cpu")) == "fp32"
    assert "falling back to fp32" in capsys.readouterr().out
    assert train.choose_precision("auto", torch.device("cpu")) == "fp32"
    with pytest.raises(UserError, match="--precision must be"):
        train.choose_precision("fp8", torch.device("cpu"))


def test_probes_on_hand_made_cases(tiny_data, tmp_path):
    pairs = train.Pairs(str(tiny_data))
    torch.manual_seed(0)
    model = train.O2P2(tiny_cfg())
    for f in (model.physics.f_trans, model.physics.f_interact):  # identity physics: o_bar = o
        torch.nn.init.zeros_(f[-1].weight), torch.nn.init.zeros_(f[-1].bias)
    probe = train.evaluate(model, pairs, np.arange(16), "cpu")["probe"]
    assert abs(probe["held_ratio"] - 1.0) < 1e-4, probe  # physics that does nothing moves nothing
    moved = np.linalg.norm(pairs.pos1[:16, 0, :2] - pairs.pos0[:16, 0, :2], axis=-1)  # the fall probe's split, by the poses
    assert probe.get("straight_n", 0) + probe.get("moved_n", 0) <= 16 and probe.get("straight_n", 0) <= (moved < 0.1).sum(), probe
    assert all(abs(probe[k] - 1.0) < 1e-4 for k in ("straight_held_ratio", "moved_held_ratio") if k in probe), probe
    pairs.I1, pairs.M1 = pairs.I0, pairs.M0  # nothing moves: then p_k = o_k = o_bar_k for every block
    probe = train.evaluate(model, pairs, np.arange(16), "cpu")["probe"]
    assert probe["match_all"] == 1.0 and probe["match_held"] == 1.0, probe
    assert 0 < probe["colour_err"] < 255
    no_m1 = tmp_path / "no_m1"  # a dataset without M1: --probe names the problem and the fix
    no_m1.mkdir()
    (no_m1 / "config.json").write_text((tiny_data / "config.json").read_text())
    for p in sorted(tiny_data.glob("shard_*.npz")):
        with np.load(p) as z:
            np.savez(no_m1 / p.name, **{k: z[k] for k in z.files if k != "M1"})
    train.export_weights(model, tiny_cfg(), tmp_path / "w.pt")
    rc, log = run("train.py", "--probe", str(tmp_path / "w.pt"), "--data", str(no_m1), "--heldout", "8")
    assert rc == 2 and "has no M1 masks" in log and "Traceback" not in log, log
    rc, log = run("train.py", "--probe", str(tmp_path / "w.pt"), "--data", str(tiny_data), "--heldout", "8")
    assert rc == 0 and log.strip().splitlines()[-2].startswith("probe held_ratio 1.000"), log


def test_training_run_saves_resumes_inits_and_refuses(tiny_data, tmp_path):
    cfg = tiny_cfg(data=str(tiny_data), out=str(tmp_path / "run"), heldout=8, batch=8, steps=40, eval_every=20,
                   warmup=5, save_every=1e9, export=str(tmp_path / "w.pt"))
    metrics = train.train(cfg)
    split = {f"{a}_{b}" for a in ("straight", "moved") for b in ("held_ratio", "match_held", "n")}  # the fall probe, where it has pairs
    assert {"held_ratio", "match_held", "match_all", "colour_err"} <= set(metrics["probe"]) <= {"held_ratio", "match_held", "match_all", "colour_err"} | split
    run_dir = Path(cfg.out)
    for f in ("ckpt.pt", "best.pt", "config.json", "metrics.json", "grid.png", "loss.png", "metrics.jsonl"):
        assert (run_dir / f).exists(), f
    saved = json.loads((run_dir / "metrics.json").read_text())
    assert [e["step"] for e in saved["evals"]] == [20, 40] and saved["best_step"] in (20, 40)
    assert train.load_model(run_dir / "ckpt.pt").percept.D == 32

    # resuming continues from the saved step, with L_VGG on made-up weights
    torch.save(vgg_state_dict(), tmp_path / "vgg.pth")
    train.train(train.TrainConfig(**{**cfg.__dict__, "steps": 42, "vgg": str(tmp_path / "vgg.pth")}))
    assert torch.load(run_dir / "ckpt.pt", weights_only=True)["step"] == 42

    # --init starts a new run from the exported float16 weights of the best step
    model = train.O2P2(cfg)
    train.init_from(model, cfg, str(tmp_path / "w.pt"))
    best = torch.load(run_dir / "best.pt", weights_only=True)["model"]
    torch.testing.assert_close(model.state_dict()["render.image.0.weight"], best["render.image.0.weight"].half().float())
    with pytest.raises(UserError, match="has model config"):
        train.init_from(train.O2P2(tiny_cfg(D=48)), tiny_cfg(D=48), str(tmp_path / "w.pt"))

    # another config's checkpoint is refused; so is a checkpoint with a model flag this code lacks
    rc, log = run("train.py", "--data", cfg.data, "--out", cfg.out, "--heldout", "8", "--D", "48", "--steps", "1", "--vgg", "none")
    assert rc == 2 and "was trained with" in log and "Traceback" not in log, log
    ck = torch.load(tmp_path / "w.pt", weights_only=True)
    ck["model_config"]["slot_attention"] = True
    torch.save(ck, tmp_path / "future.pt")
    with pytest.raises(UserError, match="model flags this code lacks"):
        train.load_model(tmp_path / "future.pt")


def test_continued_run_starts_from_the_loaded_weights_and_says_init_is_ignored_on_resume(tiny_data, tmp_path):
    torch.manual_seed(0)
    cfg = tiny_cfg(data=str(tiny_data), heldout=8, batch=8, warmup=2, save_every=1e9, eval_every=4, precision="fp32")
    model = train.O2P2(cfg)
    train.export_weights(model, cfg, tmp_path / "w.pt")
    loaded = train.evaluate(train.load_model(tmp_path / "w.pt"), train.Pairs(cfg.data), np.arange(40, 48), "cpu")
    train.train(train.TrainConfig(**{**cfg.__dict__, "out": str(tmp_path / "run"), "steps": 4, "init": str(tmp_path / "w.pt")}))
    evals = json.loads((tmp_path / "run" / "metrics.json").read_text())["evals"]
    assert [e["step"] for e in evals] == [0, 4]  # step 0 is the loaded model's own held-out line
    assert abs(evals[0]["mse_I1"] - loaded["mse_I1"]) < 1e-6 and abs(evals[0]["mse_I0"] - loaded["mse_I0"]) < 1e-6
    assert abs(evals[1]["mse_I1"] - loaded["mse_I1"]) > 1e-6  # and then it trains
    # --init X into a folder that holds a checkpoint resumes that checkpoint, and says --init X is ignored
    rc, log = run("train.py", "--tiny", "--data", cfg.data, "--out", str(tmp_path / "run"), "--heldout", "8", "--D", "32",
                  "--percept-width", "4", "--physics-hidden", "32", "--render-width", "4", "--vgg", "none",
                  "--steps", "5", "--init", "/etc/passwd")
    assert rc == 0 and f"it started from {tmp_path / 'w.pt'}" in log and "--init /etc/passwd is ignored on resume" in log, log
    # --init with weights of another size names both sizes
    with pytest.raises(UserError, match="'D': 32.*'D': 48"):
        train.init_from(train.O2P2(tiny_cfg(D=48)), tiny_cfg(D=48), str(tmp_path / "w.pt"))


def test_snapshots_are_the_weights_as_they_were_at_each_snapshot(tiny_data, tmp_path):
    """--snapshot-every M exports float16 weights every M minutes of training (here: after every step)."""
    cfg = tiny_cfg(data=str(tiny_data), out=str(tmp_path / "run"), heldout=8, batch=8, steps=3, eval_every=3,
                   warmup=1, save_every=1e9, snapshot_every=1e-9)
    train.train(cfg)
    snaps = sorted((tmp_path / "run" / "snapshots").glob("step*.pt"))
    assert [p.name.split("_")[0] for p in snaps] == ["step000001", "step000002", "step000003"]
    last = torch.load(snaps[-1], weights_only=True)["model"]
    ckpt = torch.load(tmp_path / "run" / "ckpt.pt", weights_only=True)["model"]  # saved after step 3
    assert all(v.dtype == torch.float16 for v in last.values())
    torch.testing.assert_close(last["render.image.0.weight"].float(), ckpt["render.image.0.weight"].half().float())
    first = torch.load(snaps[0], weights_only=True)["model"]
    assert not torch.equal(first["render.image.0.weight"], last["render.image.0.weight"])  # it trained in between


def test_train_py_tiny_runs_as_a_user_runs_it(tiny_data, tmp_path):
    rc, log = run("train.py", "--tiny", "--data", str(tiny_data), "--out", str(tmp_path / "r"), "--heldout", "8",
                  "--steps", "3", "--eval-every", "3", "--vgg", "none")
    assert rc == 0, log
    assert log.strip().splitlines()[-1].startswith("heldout mse_I0 ") and "mse_I1_copyI0" in log, log
    for f in ("model.pt", "grid.png", "loss.png", "config.json", "metrics.json"):
        assert (tmp_path / "r" / f).exists(), f


def test_bench_runs_at_tiny_sizes(capsys):
    from experiments import bench_train
    res = bench_train.bench(util.cli(bench_train.BenchConfig, bench_train.PRESETS, ["--tiny", "--precision", "fp32"]))
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith("bench fp32 ") and " fast " in last and " speedup " in last and "matmul_bf16" in last, last
    assert res["precision"] == "fp32" and f"fast {res['fast']:.3f} s/step" in last


def test_an_incomplete_dataset_says_how_many_pairs_and_how_to_resume(tiny_data, tmp_path):
    part = tmp_path / "part"
    part.mkdir()
    (part / "config.json").write_text((tiny_data / "config.json").read_text())
    first = sorted(tiny_data.glob("shard_*.npz"))[0]
    (part / first.name).write_bytes(first.read_bytes())
    with pytest.raises(UserError, match=r"holds 24 of its 48 pairs.*resume it with `python data.py --out"):
        data.load_dataset(part)


def test_extra_data_joins_the_training_split_and_leaves_the_held_out_pairs(tiny_data):
    alone, both = train.Pairs(str(tiny_data)), train.Pairs(str(tiny_data), extra=str(tiny_data))
    assert both.n == 2 * alone.n
    np.testing.assert_array_equal(both.I1[-5:], alone.I1[-5:])  # the last pairs, held out, are --data's own


def test_train_bad_input_is_one_clear_line(tmp_path):
    rc, log = run("train.py", "--data", str(tmp_path / "nothing"), "--out", str(tmp_path / "r"))
    assert rc == 2 and "no dataset at" in log and "Traceback" not in log, log
    (tmp_path / "v.pth").write_text("not weights")
    rc, log = run("train.py", "--data", str(tmp_path / "nothing"), "--vgg", str(tmp_path / "v.pth"))
    assert rc == 2 and "not a torch weights file" in log and "Traceback" not in log, log
    with pytest.raises(util.UserError, match="no checkpoint at"):
        train.load_model(tmp_path / "missing.pt")
    (tmp_path / "bad.pt").write_bytes(b"junk")
    with pytest.raises(util.UserError, match="not an O2P2 checkpoint"):
        train.load_model(tmp_path / "bad.pt")


# ---------------------------------------------------------------------------------------------
# Planning (plan.py)
# ---------------------------------------------------------------------------------------------
GOALS = HERE / "goals"  # the repository's own copy of the public goal towers


# -- the metric --------------------------------------------------------------------------------
def _tower():
    return [Block("cube", [-0.6, -0.25, -0.1], rgb=[1, 0, 0]), Block("cube", [0.6, -0.25, -0.1], rgb=[0, 1, 0]),
            Block("horizontal_rectangle", [0, -0.25, 0.7], rgb=[0, 0, 1]), Block("tetrahedron", [0, -0.25, 1.5], rgb=[1, 1, 0])]


def test_metric_exact_build_succeeds_and_small_offset_passes():
    goal = _tower()
    assert plan.score_build(goal, goal)["success"]
    built = [Block(b.shape, b.pos + [0.1, 0.05, -0.05], b.quat, np.clip(b.rgb + 0.05, 0, 1)) for b in goal]
    r = plan.score_build(goal, built)
    assert r["success"] and 0 < r["max_error"] < 0.02


def test_metric_large_offset_fails_and_missing_block_fails():
    goal = _tower()
    far = [Block(b.shape, b.pos + [1.0, 0, 0], b.quat, b.rgb) for b in goal]
    assert not plan.score_build(goal, far)["success"]  # error 1/3 > 0.2
    r = plan.score_build(goal, goal[:3])
    assert not r["success"] and r["max_error"] == float("inf")


def test_metric_does_not_depend_on_the_order_of_the_built_blocks():
    rng = np.random.default_rng(0)
    goal = _tower()
    built = [Block(b.shape, b.pos + rng.normal(0, 0.3, 3), b.quat, b.rgb) for b in goal]
    built.append(Block("tetrahedron", built[0].pos, rgb=built[0].rgb))  # an exact tie with block 0 (other shape)
    ref = plan.match_blocks(goal, built)
    for _ in range(10):
        p = rng.permutation(len(built))
        got = plan.match_blocks(goal, [built[i] for i in p])
        assert [m["error"] for m in got] == [m["error"] for m in ref]
        assert [p[m["built"]] for m in got] == [m["built"] for m in ref]  # the same built blocks
        assert plan.score_build(goal, [built[i] for i in p])["success"] == plan.score_build(goal, built)["success"]


def test_accuracy_curve_is_monotone():
    res = [dict(max_error=e, shapes_ok=True) for e in (0.001, 0.03, 0.15, 0.4)] + [dict(max_error=0.0, shapes_ok=False)]
    acc = [a for _, a in plan.accuracy_curve(res)]
    assert acc == sorted(acc) and acc[-1] == 0.8


# -- CEM ---------------------------------------------------------------------------------------
def test_action_dist_fits_each_named_column():
    lo, hi = np.array([-1.0, -0.5, 0.0, 0.0, 0, 0, 0]), np.array([1.0, 0.0, 2.0, np.pi, 1, 1, 1])
    e = np.zeros((4, 8))
    e[:, plan.A_SHAPE] = [0, 0, 2, 1]  # cube, cube, pyramid, rectangle
    e[:, plan.A_X], e[:, plan.A_Z], e[:, plan.A_YAW] = [0.1, 0.2, 0.3, 0.4], 1.5, [0.5, 0.7, 0.9, 0.0]
    e[:, plan.A_RGB] = [0.2, 0.4, 0.6]
    d = plan.ActionDist(lo, hi).fit(e)
    col = lambda a: a - plan.A_X  # a column of the action -> its column in mean / std
    assert d.mean[0, col(plan.A_X)] == pytest.approx(0.25) and d.mean[0, col(plan.A_Z)] == pytest.approx(1.5)
    assert d.mean[0, col(plan.A_YAW)] == pytest.approx(0.7)  # yaw: the three that turn, not the rectangle's 0
    assert d.std[0, col(plan.A_YAW)] == pytest.approx(np.std([0.5, 0.7, 0.9]))
    np.testing.assert_allclose(d.mean[0, col(plan.A_RGB.start):], [0.2, 0.4, 0.6])
    a = d.sample(np.random.default_rng(0), 2000)
    turn = a[:, plan.A_SHAPE] != plan.RECT
    assert abs(a[turn, plan.A_YAW].mean() - 0.7) < 0.02 and (a[~turn, plan.A_YAW] == 0).all()
    assert abs(a[:, plan.A_X].mean() - 0.25) < 0.02 and ((a[:, plan.A_Z] >= 0) & (a[:, plan.A_Z] <= 2)).all()


def test_action_cem_finds_shape_and_position():
    lo, hi = plan.action_ranges()
    want = np.array([2, 1.0, -0.2, 1.5, 0.0, 0.2, 0.8, 0.4])
    cost = lambda a: (a[:, 0] != 2) * 10.0 + ((a[:, 1:4] - want[1:4]) ** 2).sum(1) + ((a[:, 5:] - want[5:]) ** 2).sum(1)
    r = plan.cem(cost, plan.ActionDist(lo, hi), np.random.default_rng(0), iters=5, samples=300)
    assert r["x"][0] == 2 and r["cost"] < 0.05
    assert r["dist"].probs.min() >= 0.02 / (1 + 2 * 0.02) - 1e-9  # the floor: no shape ever at probability 0


# -- the searches of lines 4-5 ---------------------------------------------------------------------
def test_search_cem_reproduces_the_recorded_actions():
    """--search cem at the training data's action range plans exactly the actions it planned when
    recorded (the shipped model, 2 blocks of bridge/0, CEM 2 x 50).  The first record was made with
    the planner before the searches existed and an earlier shipped model; each time the weights
    changed, the current code first gave the old record with the old weights, then this was
    re-recorded with the new ones."""
    goal = data.load_goals(GOALS / "bridge")[0]
    goal = {**goal, "blocks": goal["blocks"][:2], "masks": goal["masks"][:2]}
    cfg = plan.PlanConfig(iters=2, samples=50, threads=1, search="cem", footprint=False)
    torch.set_num_threads(1)
    ep = plan.Episode("ours", goal, cfg, np.random.default_rng([0, 0]), plan.Learned(train.load_model(cfg.checkpoint)),
                      observe.SegmentRenderer())
    steps = ep.run()
    recorded = [[2.0, -1.105022814538273, -0.22887701013600645, -0.09701058941900181, 1.9575719657024222, 0.0,
                 0.07542875675978761, 0.34627821979399914],
                [0.0, 0.6795061749166036, -0.07741819071202218, -0.1, 1.5358686461030047, 0.37178564676829734,
                 0.6529575039102368, 0.6280458085891147]]
    assert [s["action"].tolist() for s in steps] == recorded and [s["goal_object"] for s in steps] == [0, 1]


def test_footprint_keeps_rectangles_in_view_and_changes_nothing_else():
    """At the box's edge a rectangle is cut by the image border down to about a cube's segment,
    which is why --footprint exists; with it no rectangle is drawn there, and every other draw is
    the one it would be without."""
    r = observe.SegmentRenderer()
    px = lambda shape, x: int(r.segment(Block(shape, [x, -0.25, 1.0]))[1].sum())
    assert px("horizontal_rectangle", 0.0) > 1.7 * px("cube", 0.0)  # in view: about twice a cube
    assert px("horizontal_rectangle", 1.75) < 1.3 * px("cube", 1.35)  # at the edge: about a cube
    r.close()
    dist, dist0 = plan.action_dist(plan.PlanConfig()), plan.action_dist(plan.PlanConfig(footprint=False))
    for _ in range(2):  # uniform, then fitted to draws that reach the edge
        a, a0 = dist.sample(np.random.default_rng(1), 2000), dist0.sample(np.random.default_rng(1), 2000)
        rect = a[:, plan.A_SHAPE] == plan.RECT
        assert np.abs(a[rect, plan.A_X]).max() <= 1.35 + 1e-9 and np.abs(a0[rect, plan.A_X]).max() > 1.6
        assert np.array_equal(a[~rect], a0[~rect])
        edge = a0[np.argsort(-np.abs(a0[:, plan.A_X]))[:200]]
        dist, dist0 = dist.fit(edge), dist0.fit(edge)


def test_bad_search_and_a_budget_too_small_are_one_clear_line():
    with pytest.raises(UserError, match=r"unknown --search 'beam': use one of cem, per-goal$"):
        plan.parse(["--search", "beam"])
    with pytest.raises(UserError, match=r"shares 9 samples a round over 5 goal objects left.*--search cem"):
        plan.run(plan.PlanConfig(method="oracle-objects", goals=str(GOALS / "bridge"), limit=1, search="per-goal",
                                 oracle_samples=9))
    goal = {"id": "two", "blocks": [Block("cube", [0, 0, -0.1]), Block("cube", [1, 0, -0.1])], "image": None, "masks": None}
    ep = plan.Episode("oracle-objects", goal, plan.PlanConfig(method="oracle-objects", search="per-goal", oracle_samples=3,
                                                             oracle_iters=1), np.random.default_rng(0), None, None)
    with pytest.raises(UserError, match="shares 3 samples a round over 2 goal objects left"):
        ep.run()


# -- Algorithm 1 ---------------------------------------------------------------------------------
def test_algorithm1_with_stubs_picks_the_argmin_and_removes_the_goal():
    S_goal = torch.tensor([[0.0, 0.0], [5.0, 5.0], [9.0, 0.0]])  # 3 "goal objects" in a 2-d space
    candidates = np.array([[0, 4.8, 5.1, 0, 0, 0, 0, 0], [0, 0.5, 0.5, 0, 0, 0, 0, 0],
                           [0, 8.0, 0.0, 0, 0, 0, 0, 0], [0, 20.0, 20.0, 0, 0, 0, 0, 0]])
    executed = []
    steps = plan.algorithm1(
        S_goal, percept=lambda S: S, physics_new=lambda O: O[:, 0],
        observe=lambda a: torch.as_tensor(a[:, 1:3], dtype=torch.float32),
        segment_placed=lambda: torch.zeros(0, 2), execute=lambda a: executed.append(a[1:3].tolist()),
        search=lambda cost: cost(candidates))
    assert executed == [[4.8, 5.1], [0.5, 0.5], [8.0, 0.0]]  # distances 0.22, 0.71, then 1.0
    assert [s["goal_object"] for s in steps] == [1, 0, 2]
    assert steps[0]["d"] == pytest.approx(np.hypot(0.2, 0.1))


def test_algorithm1_hooks_embed_and_extra_cost():
    S_goal = torch.tensor([[0.0, 0.0], [5.0, 5.0]])
    candidates = np.array([[0, 0.1, 0.0, 0, 0, 0, 0, 0], [0, 5.0, 5.3, 0, 0, 0, 0, 0], [1, 5.0, 5.0, 0, 0, 0, 0, 0]])
    seen = []

    def extra_cost(a, o_m, o_bar, goal_index):  # forbid shape 1, and record what the hook is given
        seen.append((o_m.shape, o_bar.shape, goal_index.tolist()))
        return torch.as_tensor(a[:, 0] * 100.0)

    def never(a):
        raise AssertionError("observe must not be called when embed is given")

    steps = plan.algorithm1(
        S_goal, percept=lambda S: S, physics_new=lambda O: O[:, 0] + 0.0, observe=never,
        segment_placed=lambda: torch.zeros(0, 2), execute=lambda a: None, search=lambda cost: cost(candidates),
        embed=lambda a: torch.as_tensor(a[:, None, 1:3], dtype=torch.float32), extra_cost=extra_cost)
    assert [s["goal_object"] for s in steps] == [0, 1]  # 0.1 from goal 0 first; then candidate 1, not the exact 2
    assert steps[1]["action"][0] == 0 and steps[1]["d"] == pytest.approx(0.3)
    assert steps[0]["d_all"][2] == pytest.approx(100.0)  # the extra cost is in what line 14 and CEM see
    assert seen[0] == ((3, 2), (3, 2), [0, 1, 1]) and seen[1][2] == [1, 1, 1]  # rows of the original O_goal


def test_algorithm1_order_hook_restricts_line_14_to_the_eligible_goal_objects():
    S_goal = torch.tensor([[0.0, 0.0], [5.0, 5.0]])  # goal 1 is matched exactly, goal 0 only within 0.1
    candidates = np.array([[0, 0.1, 0.0, 0, 0, 0, 0, 0], [0, 5.0, 5.0, 0, 0, 0, 0, 0]])
    asked = []

    def order(remaining):  # goal 1 may go only once goal 0 is placed
        asked.append(list(remaining))
        return [0] if 0 in remaining else remaining

    common = dict(percept=lambda S: S, physics_new=lambda O: O[:, 0],
                  observe=lambda a: torch.as_tensor(a[:, 1:3], dtype=torch.float32),
                  segment_placed=lambda: torch.zeros(0, 2), execute=lambda a: None, search=lambda cost: cost(candidates))
    assert [s["goal_object"] for s in plan.algorithm1(S_goal, **common)] == [1, 0]  # greedy: the exact match first
    steps = plan.algorithm1(S_goal, **common, order=order)
    assert [s["goal_object"] for s in steps] == [0, 1] and [s["eligible"] for s in steps] == [[0], [1]]
    assert asked == [[0, 1], [1]] and steps[0]["d"] == pytest.approx(0.1)


def test_a_bottom_up_build_places_the_lower_block_first():
    """A cube on a cube, the upper one listed first: the rule, read off the rendered goal's masks,
    lets only the lower one go first, whatever the (untrained) model prefers."""
    goal = {"id": "two", "blocks": [Block("cube", [0.2, -0.25, 0.7], rgb=[0.9, 0.2, 0.1]),
                                    Block("cube", [0.2, -0.25, -0.1], rgb=[0.1, 0.3, 0.9])], "image": None, "masks": None}
    cfg = plan.PlanConfig(iters=1, samples=16, order="bottom-up")
    ep = plan.Episode("ours", goal, cfg, np.random.default_rng(0), plan.Learned(_tiny_model()), observe.SegmentRenderer())
    steps = ep.run()
    assert [s["goal_object"] for s in steps] == [1, 0] and [s["eligible"] for s in steps] == [[1], [0]]


def test_hand_lift_shows_line_6_no_block_inside_a_placed_one():
    """--hand-lift: after the first cube is placed, every sample line 6 draws overlaps nothing
    (it was raised as World.drop raises it) of the cube as the hand let it go; without the flag
    some are drawn inside it."""
    goal = {"id": "two", "blocks": [Block("cube", [0.2, -0.25, -0.1], rgb=[0.1, 0.3, 0.9]),
                                    Block("cube", [0.2, -0.25, 0.7], rgb=[0.9, 0.2, 0.1])], "image": None, "masks": None}
    inside = {}
    for lift in (False, True):
        cfg = plan.PlanConfig(iters=1, samples=200, order="bottom-up", hand_lift=lift)
        ep = plan.Episode("ours", goal, cfg, np.random.default_rng(0), plan.Learned(_tiny_model()), observe.SegmentRenderer())
        seen, draw = [], ep.renderer
        ep.renderer = lambda a: (seen.append((len(ep.placed), a.copy())), draw(a))[1]
        ep.run()
        world = plan.oracle_world(ep.released[:1])
        drawn = [a for n, A in seen if n == 1 for a in A]  # the second step's samples, with one cube placed
        inside[lift] = sum(world.reset(ep.released[:1] + [plan.action_block(a)]) or world.overlaps(1, margin=1e-3) for a in drawn)
    assert inside[False] > 0 and inside[True] == 0, inside


def test_hand_lift_reads_the_hands_record_not_the_simulator():
    """--hand-lift raises a sample out of the pose the hand let go at (Episode.released), so a
    placed block that the simulator then moves (as a block that slides would) does not move the lift."""
    goal = {"id": "one", "blocks": [Block("cube", [0.2, -0.25, -0.1])], "image": None, "masks": None}
    ep = plan.Episode("ours", goal, plan.PlanConfig(hand_lift=True), np.random.default_rng(0), None, None)
    ep.execute(np.array([0, 0.2, -0.25, -0.1, 0, 0.9, 0.2, 0.1]))  # line 15: a cube on the floor
    assert len(ep.released) == 1 and np.allclose(ep.released[0].pos, ep.placed[0].pos, atol=0.06)
    ep.placed = [Block("cube", [1.4, -0.25, -0.1])]  # the simulator's block moves away after the release
    a = np.array([[0, 0.2, -0.25, 0.2, 0, 1, 0, 0], [0, 1.4, -0.25, 0.2, 0, 1, 0, 0]])  # into the record; into the moved block
    assert ep.lift(a)[:, plan.A_Z].round(2).tolist() == [plan.hand_lift(a[:1], ep.released)[0, plan.A_Z].round(2), 0.2]
    assert ep.lift(a)[0, plan.A_Z] > 0.6  # raised out of the record's cube (its top is at 0.5)


# -- line 6 and the learned model ------------------------------------------------------------------
def test_fast_segments_equal_data_render_segment():
    r = observe.SegmentRenderer()
    lo, hi = plan.action_ranges()
    A = plan.ActionDist(lo, hi).sample(np.random.default_rng(3), 40)
    A[:3, 1] = [-2.9, 2.9, 0.0]  # partly out of view / at the edge
    A[2, 3] = 3.4
    A[3, 5:] = 0.02  # a dark block: data.render_segment's own path
    ref = data.World({s: 1 for s in data.SHAPES})
    S = r(A)  # the model's input form, (M, 3, 64, 64)
    for a, s_m in zip(A, S):
        s, m = r.segment(plan.action_block(a))
        s_ref, m_ref = data.render_segment(ref, plan.action_block(a))
        assert (m == m_ref).all() and (s == s_ref).all()
        assert torch.equal(s_m, perceive.segments(s_ref, m_ref[None])[0])
    assert 0 < (S.sum(1) > 0).float().mean() < 0.5  # blocks seen, the rest black
    r.close()
    ref.close()


def test_render_process_gives_the_same_segments_and_vectors():
    lo, hi = plan.action_ranges()
    A = plan.ActionDist(lo, hi).sample(np.random.default_rng(4), 150)  # two chunks of SegmentProcess.CHUNK
    r, p = observe.SegmentRenderer(), observe.SegmentProcess()
    try:
        S = r(A)
        assert torch.equal(p(A), S)
        learned = plan.Learned(_tiny_model())
        assert torch.equal(p.encode(A, learned.percept), learned.percept(S[:, None]))  # lines 6-8 overlapped
    finally:
        r.close()
        p.close()
    assert not p.proc.is_alive()


def _tiny_model():
    import train
    torch.manual_seed(0)
    return train.O2P2(train.TrainConfig(D=16, percept_width=4, physics_hidden=32, render_width=4)).eval()


def test_learned_method_runs_end_to_end_on_one_goal():
    goal = data.load_goals(GOALS / "bridge")[0]
    goal = {**goal, "blocks": goal["blocks"][:2], "masks": goal["masks"][:2]}
    cfg = plan.PlanConfig(iters=2, samples=16)
    ep = plan.Episode("ours", goal, cfg, np.random.default_rng(0), plan.Learned(_tiny_model()), observe.SegmentRenderer())
    after = []  # the placed blocks after each step, as line 3 of the next step sees them
    steps = ep.run(on_step=lambda s: after.append(list(ep.placed)))
    assert len(steps) == 2 and len(ep.placed) == 2 and all(len(s["samples"]) == 32 for s in steps)
    assert sorted(s["goal_object"] for s in steps) == [0, 1]  # line 15: each goal object is removed once
    # line 15 in MuJoCo: the placed blocks are the executed actions' shapes and colours, in order
    assert [b.shape for b in ep.placed] == [data.SHAPES[int(s["action"][plan.A_SHAPE])] for s in steps]
    for b, s in zip(ep.placed, steps):
        np.testing.assert_allclose(b.rgb, s["action"][plan.A_RGB], atol=1e-6)
    # lines 3-12 again, by hand, for step 2's action on the block placed first: the same cost d
    O_goal = ep.percept(ep.S_goal()[None])[0]
    ep.world.reset(after[0])
    S_curr = perceive.segments(ep.world.render(), ep.world.masks())
    o = ep.percept(torch.cat([ep.observe(steps[1]["action"][None]), S_curr])[None])  # (1, 2, D)
    d = (ep.physics_new(o)[0].double() - O_goal[steps[1]["goal_object"]].double()).norm()
    assert float(d) == pytest.approx(steps[1]["d"], rel=1e-4)


# -- the oracle builds a one-block goal -------------------------------------------------------------
def test_oracle_objects_builds_a_one_block_goal():
    goal = {"id": "one", "blocks": [Block("cube", [0.6, -0.25, -0.1], data.yaw_quat(0.3), [0.9, 0.3, 0.1])],
            "image": None, "masks": None}  # rendered from its state
    cfg = plan.PlanConfig(method="oracle-objects", oracle_iters=3, oracle_samples=60)
    ep = plan.Episode("oracle-objects", goal, cfg, np.random.default_rng(0), None, None)
    ep.run()
    r = plan.score_build(goal["blocks"], ep.placed)
    assert r["success"], r
    assert r["max_error"] < 0.1


def test_shipped_default_checkpoint_builds_a_one_block_goal():
    """The weights plan.py loads by default, through one step of Algorithm 1 (one block, so one step)."""
    cfg = plan.PlanConfig(iters=2, samples=150, threads=1)
    model = train.load_model(cfg.checkpoint)  # the shipped default loads
    goal = {"id": "one", "blocks": [Block("cube", [-0.5, -0.25, -0.1], data.yaw_quat(0.3), [0.9, 0.3, 0.1])],
            "image": None, "masks": None}  # rendered from its state
    ep = plan.Episode("ours", goal, cfg, np.random.default_rng(0), plan.Learned(model, True), observe.SegmentRenderer())
    steps = ep.run()
    r = plan.score_build(goal["blocks"], ep.placed)
    assert len(steps) == 1 and r["success"], r


# -- bad input ---------------------------------------------------------------------------------------
def test_unknown_method_lists_the_valid_ones():
    with pytest.raises(UserError, match="oracle-objects"):
        plan.main(["--method", "magic", "--goals", str(GOALS / "pyramid")])


def test_unknown_order_lists_the_valid_ones():
    with pytest.raises(UserError, match="unknown --order 'top-down': use one of greedy, bottom-up"):
        plan.main(["--order", "top-down", "--goals", str(GOALS / "pyramid")])


def test_goals_folder_without_goals_json(tmp_path):
    with pytest.raises(UserError, match="goals.json"):
        plan.main(["--method", "oracle-objects", "--goals", str(tmp_path)])


def test_missing_or_bad_checkpoint(tmp_path):
    with pytest.raises(UserError, match="no checkpoint"):
        plan.main(["--checkpoint", str(tmp_path / "nope.pt"), "--goals", str(GOALS / "pyramid")])
    bad = tmp_path / "bad.pt"
    bad.write_text("not a checkpoint")
    with pytest.raises(UserError, match="checkpoint"):
        plan.main(["--checkpoint", str(bad), "--goals", str(GOALS / "pyramid")])


def test_main_guard_prints_one_line(capsys):
    with pytest.raises(SystemExit) as e:
        util.main_guard(lambda: plan.main(["--method", "magic"]))
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: unknown method 'magic'") and "\n" not in err


def test_a_threshold_that_is_not_positive_is_one_clear_line():
    for t in ("-1", "0"):  # every build would score 0%
        with pytest.raises(UserError, match=f"--threshold must be positive .*got {t}$"):
            plan.parse(["--threshold", t, "--limit", "1"])


def test_random_goal_is_stable():
    g = data.random_goal(np.random.default_rng(0), 3)
    assert len(g["blocks"]) == 3 and g["image"].shape == (64, 64, 3) and g["masks"].shape == (3, 64, 64)
    w = data.World.from_blocks(g["blocks"])
    w.settle(500)
    assert max(np.abs(a.pos - b.pos).max() for a, b in zip(w.blocks(), g["blocks"])) < 0.05


def test_random_goals_save_and_load_as_a_set(tmp_path):
    goals = [{**data.random_goal(np.random.default_rng(1), 2), "id": 0}]
    data.save_goal_set(goals, tmp_path / "mine")
    back = data.load_goals(tmp_path / "mine")
    assert len(back) == 1 and [b.shape for b in back[0]["blocks"]] == [b.shape for b in goals[0]["blocks"]]
    assert (back[0]["image"] == goals[0]["image"]).all() and (back[0]["masks"] == goals[0]["masks"]).all()


def test_cli_end_to_end_writes_results_and_the_last_line(tmp_path, capsys):
    out = tmp_path / "run"
    plan.main(["--method", "oracle-objects", "--goals", str(GOALS / "air-cube"), "--limit", "1",
               "--oracle-iters", "2", "--oracle-samples", "20", "--out", str(out)])
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith("accuracy ") and last.endswith(f"method oracle-objects  goals {GOALS / 'air-cube'}")
    r = json.loads((out / "air-cube" / "0.json").read_text())
    assert {"success", "errors", "built", "actions", "seconds_per_action"} <= set(r) and len(r["built"]) == 1
    assert (out / "air-cube.png").exists() and (out / "summary.json").exists()


# ---------------------------------------------------------------------------------------------
# The simulated Sawyer (sawyer_sim.py)
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sawyer():
    import sawyer_sim
    w = sawyer_sim.SawyerWorld(1)
    w.reset([])
    yield sawyer_sim, w
    w.close()


def test_sawyer_ik_reaches_a_target(sawyer):
    S, w = sawyer
    for p, yaw in (([0.8, -0.2, 0.5], 0.3), ([-1.5, -0.4, 2.0], -0.6)):
        q = w.solve_ik(p, yaw, q0=w.q_home)
        w.set_arm(q, S.OPEN)
        pos, R = w.tool()
        assert np.linalg.norm(pos - p) < 0.01, pos  # the tool point is where it was asked
        np.testing.assert_allclose(R, w.target_rot(yaw), atol=0.02)  # hand down, turned to yaw
    w.home()


def test_sawyer_colour_filter_recovers_a_rendered_block(sawyer):
    S, w = sawyer
    w.reset([Block("cube", [0.3, -0.2, -0.1], data.yaw_quat(0.4), [0.9, 0.3, 0.2])])
    img, (true,) = w.camera(), w.camera_masks()
    segs, masks = S.segment(img, S.SegConfig(nn_masks=False, grow=False), None)
    assert len(masks) == 1  # the grey arm, floor and shadows are not blocks
    inside, covered = (masks[0] & true).sum() / masks[0].sum(), (masks[0] & true).sum() / true.sum()
    assert inside > 0.98, inside  # the segment is the block's pixels and no others
    assert covered > 0.7, covered  # of the true mask, which (data.visible_masks) is one pixel wider all round, less
    # the blended rim that the colour filter drops (0.89 measured)
    assert np.ptp(segs[0][masks[0]], axis=0).max() == 0  # mean-colour fill: one colour inside the segment
    grown = S.segment(img, S.SegConfig(nn_masks=False), None)[1][0]  # the default grows it by one pixel
    assert (grown & true).sum() / true.sum() > covered and (grown & true).sum() / true.sum() > 0.95  # 1.00 measured
    assert (grown & true).sum() / grown.sum() > 0.8  # and what it adds is mostly the rim (0.90 measured)


def test_sawyer_embedder_training_lowers_its_loss():
    import sawyer_sim as S
    rng = np.random.default_rng(0)
    a = np.zeros((300, 8))
    a[:, 0] = rng.integers(0, 2, 300)
    a[:, 1:4] = rng.uniform([-1.7, -0.5, -0.1], [1.7, 0.0, 2.5], (300, 3))
    a[:, 5:8] = rng.uniform(0, 1, (300, 3))
    o = S.features(a) @ torch.as_tensor(rng.normal(size=(10, 16)), dtype=torch.float32)  # a smooth target
    f, losses = S.train_embedder(a, o, steps=400, quiet=True)
    assert losses[-1] < 0.2 * losses[0], losses
    assert tuple(f(a[:5]).shape) == (5, 16)


def test_sawyer_pick_and_place_puts_a_cube_within_tolerance(sawyer):
    S, w = sawyer
    w.reset([])
    a = np.array([0, 0.4, -0.25, -0.1, 0.3, 0.2, 0.8, 0.3])
    r = w.pick_and_place(a)
    assert r["grasped"]  # it left the supply area in the gripper (friction, no weld)
    assert np.abs(r["rest"].pos - a[1:4]).max() < 0.1, r["rest"].pos


def test_sawyer_refuses_unreachable_actions_and_unpickable_shapes(sawyer, tmp_path):
    S, w = sawyer
    with pytest.raises(UserError, match="workspace"):
        w.check_action(np.array([0, 2.6, -0.2, 0.5, 0, 1, 0, 0]))  # beyond x = 1.75
    with pytest.raises(UserError, match="cannot pick a tetrahedron"):
        w.check_action(np.array([2, 0.0, -0.2, 0.5, 0, 1, 0, 0]))
    with pytest.raises(UserError, match="cannot reach"):
        w.solve_ik([0.0, 4.0, 1.0], 0.0)
