"""experiments/test_unet_baseline.py -- smoke tests of the U-Net stand-in for SAVP and its planning
(experiments/unet_baseline.py).

    python -m pytest -q experiments/test_unet_baseline.py experiments/unet_baseline.py   # these tests and the file's doctests
"""
from pathlib import Path

import numpy as np
import pytest
import torch

import data
import util
import observe
import plan
import train
from data import Block
from util import UserError
from experiments import unet_baseline as ub
from perceive import images

ROOT = Path(__file__).resolve().parent.parent
GOALS = ROOT / "goals"


@pytest.fixture(autouse=True)
def one_thread():
    """One torch thread: on a busy machine two threads per test contend with everything else."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def random_vgg() -> "train.VGGFeatures":
    """VGG16 up to relu2_2 with random weights: L_VGG's code path without a weights file."""
    g = torch.Generator().manual_seed(0)
    shapes = {0: (64, 3), 2: (64, 64), 5: (128, 64), 7: (128, 128)}
    sd = {}
    for i, (o, c) in shapes.items():
        sd[f"{i}.weight"] = torch.randn(o, c, 3, 3, generator=g) * (2 / (9 * c)) ** 0.5
        sd[f"{i}.bias"] = torch.zeros(o)
    return train.VGGFeatures(sd)


def test_predictor_keeps_I0_where_its_mask_is_one_and_paints_its_colours_elsewhere():
    """I1_hat = m * I0 + (1 - m) * c, with channel 0 of the head the mask's logit and 1-3 the colours':
    with the head's weights zero its biases alone set m and c."""
    torch.manual_seed(0)
    m = ub.UNet(width=4, levels=3)
    I0 = torch.rand(3, 3, 64, 64)
    with torch.no_grad():
        m.head.weight.zero_()
        m.head.bias.copy_(torch.tensor([30.0, -1.0, 0.0, 1.0]))  # m = 1: I0 kept
    torch.testing.assert_close(m(I0), I0)
    with torch.no_grad():
        m.head.bias[0] = -30.0  # m = 0: every pixel is c = sigmoid(-1, 0, 1), whatever I0
    c = torch.sigmoid(torch.tensor([-1.0, 0.0, 1.0])).view(1, 3, 1, 1)
    torch.testing.assert_close(m(I0), c.expand(3, 3, 64, 64))
    torch.nn.init.normal_(m.head.weight, std=2.0)  # now the network's own output shows
    assert (m(I0) - I0).abs().max() > 0.05


def test_training_steps_lower_the_loss_on_a_fixed_batch():
    """L2 + L_VGG (random VGG weights) on one fixed batch: a held block above a grey floor falls 4
    pixels.  One step lowers the batch's loss; 30 steps lower it by more than a tenth."""
    torch.manual_seed(0)
    cfg = train.TrainConfig(vgg_batch=1, lr=3e-3)  # the U-Net trains with train.py's settings
    m = ub.UNet(width=4, levels=3)
    opt = torch.optim.Adam(m.parameters(), lr=cfg.lr)
    I0 = torch.zeros(4, 3, 64, 64)
    I0[:, :, 32:] = 0.6  # the floor
    I0[:, :, 10:20, 20:30] = torch.rand(4, 3, 1, 1)  # the held block
    I1 = I0.clone()
    I1[:, :, 10:14] = 0.0
    I1[:, :, 14:24, 20:30] = I0[:, :, 10:11, 20:21]  # it fell 4 pixels
    vgg = random_vgg()
    sigma2 = train.vgg_scale(vgg, I1)

    def loss():
        with torch.no_grad():
            return sum(train.image_losses(m(I0), I1, vgg, cfg.vgg_weight, sigma2, cfg.vgg_batch)).item()

    before = loss()
    assert ub.train_step(m, opt, I0, I1, vgg, sigma2, cfg, "cpu", "fp32")["loss"] == pytest.approx(before, rel=1e-5)
    assert loss() < before
    for _ in range(29):
        ub.train_step(m, opt, I0, I1, vgg, sigma2, cfg, "cpu", "fp32")
    assert loss() < 0.9 * before, (loss(), before)


def one_block_goal():
    return {"id": "one", "blocks": [Block("cube", [0.7, -0.25, -0.1], data.yaw_quat(0.3), [0.9, 0.3, 0.1])],
            "image": None, "masks": None}  # rendered from its state


def test_planning_on_a_one_block_goal_picks_a_nearer_prediction_than_random():
    """Algorithm 1 on pixels with an untrained f_pixels whose mask is set to keep all of I0 (it
    predicts I1_hat = I0_m, so what is tested is line 6, the pixel cost, the search and line 15):
    its chosen action's predicted image is nearer the goal image than that of any of 16 random
    actions, the cost it recorded is that distance, and MuJoCo puts a block where the goal block is
    (the shape is not checked: pixels alone may prefer another)."""
    torch.manual_seed(0)
    goal = one_block_goal()
    cfg = plan.PlanConfig(iters=2, samples=100, threads=1)
    f_pixels = ub.UNet(width=4, levels=3)
    with torch.no_grad():
        f_pixels.head.bias[0] = 30.0  # m = 1: I1_hat = I0
    predictor = ub.Pixels(f_pixels)
    renderer = observe.SegmentRenderer()
    ep = ub.PixelEpisode("savp", goal, cfg, np.random.default_rng(0), predictor, renderer)
    scene = ep.scene()
    I_goal = images(plan.goal_views(goal)[0])

    def distance(actions):  # ||f_pixels(I0_m) - I_goal||_2, computed here apart from algorithm1
        I0_m = np.stack([ub.compose(scene, *renderer.segment(observe.action_block(a))) for a in actions])
        return (predictor(images(I0_m)) - I_goal).flatten(1).norm(dim=1).numpy()

    steps = ep.run()
    chosen = steps[0]["action"]
    rand = plan.ActionDist(*plan.action_ranges()).sample(np.random.default_rng(1), 16)
    d_chosen, d_rand = distance(chosen[None])[0], distance(rand)
    renderer.close()
    assert len(steps) == 1 and d_chosen == pytest.approx(steps[0]["d"], rel=1e-4)
    assert d_chosen < d_rand.min(), (d_chosen, d_rand)
    built, target = ep.placed[0], goal["blocks"][0]
    assert np.abs(built.pos - target.pos).max() < 0.3, built  # dropped onto the goal block's place


def test_planning_without_weights_names_the_training_command(tmp_path, capsys):
    args = ["--table", "--goals", str(GOALS / "pyramid"), "--weights", str(tmp_path / "none.pt")]
    with pytest.raises(SystemExit) as e:
        util.main_guard(lambda: ub.main(args))
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and "\n" not in err
    assert err.startswith("error: no trained pixel predictor") and ub.TRAIN_COMMAND in err
    with pytest.raises(UserError, match=r"is an O2P2 checkpoint, not the U-Net pixel predictor \(the SAVP stand-in\)"):
        ub.main(["--figure", "--goals", str(GOALS / "pyramid"), "--weights", str(ROOT / "results/o2p2_medium.pt")])


def test_training_run_writes_its_files_resumes_and_exports(tmp_path, capsys):
    d = tmp_path / "data"
    data.generate(data.DataConfig(n=16, out=str(d), shard=16, workers=1, seed=1))
    args = ["--tiny", "--data", str(d), "--out", str(tmp_path / "run"), "--heldout", "4", "--train-batch", "4",
            "--vgg", "none", "--threads", "1", "--export", str(tmp_path / "w.pt")]
    ub.main(args + ["--steps", "2"])
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith("heldout mse_I1 ") and "  mse_I1_copyI0 " in last
    for f in ("ckpt.pt", "config.json", "metrics.json", "grid.png"):
        assert (tmp_path / "run" / f).exists(), f
    ub.main(args + ["--steps", "3"])
    assert "resuming" in capsys.readouterr().out and torch.load(tmp_path / "run/ckpt.pt")["step"] == 3
    m = ub.load_predictor(tmp_path / "w.pt")
    assert next(m.parameters()).dtype == torch.float32 and tuple(m(torch.rand(1, 3, 64, 64)).shape) == (1, 3, 64, 64)
    assert torch.load(tmp_path / "w.pt")["model"]["head.weight"].dtype == torch.float16
    with pytest.raises(UserError, match="was trained with"):
        ub.main(args + ["--steps", "4", "--width", "16"])
