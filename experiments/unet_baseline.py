"""experiments/unet_baseline.py -- Table 1's black-box column, with a deterministic U-Net standing in
for SAVP: an object-agnostic pixel predictor planned with the same Algorithm 1 and CEM as ours
(O2P2, Janner et al. ICLR 2019, Sec. 3.2, the SAVP row of Table 1).

    python -m experiments.unet_baseline --tiny                         # on data/tiny (python data.py --tiny), 1 min -> runs/savp_tiny/
    python -m experiments.unet_baseline --export results/savp_unet.pt  # the shipped stand-in: 55 min on 2 cores -> runs/savp/
    python -m experiments.unet_baseline --table --goals goals --limit 10   # its Table 1 column -> runs/savp/table1_savp.md
    python -m experiments.unet_baseline --figure --goals goals         # goal | predicted | MuJoCo -> runs/savp/fig_savp.png

The paper's question 2 is whether the object factorisation helps against "an object-agnostic black-box
video prediction model", SAVP (Lee et al. 2018), which builds 24% of Table 1's towers against 76% for
O2P2.  SAVP is stochastic and adversarially trained.  The stand-in here is not SAVP: it is a small
deterministic U-Net f_pixels trained on the same (I0, I1) pairs with train.py's image losses, schedule
and checkpoints; it sees no segments, masks or objects (README, "Differences from the paper"):

    I1_hat = f_pixels(I0)                            I0 already shows the held block where it is released
    L      = L2(I1_hat, I1) + L_VGG(I1_hat, I1)      train.image_losses, as L_physics of Sec. 2.4

Planning (Sec. 3.2: "the cost function of samples is evaluated directly on pixels; the sampling-based
planning routine is otherwise the same") runs plan.algorithm1 with plan.py's search, budget and flags:

    line 6      I0_m = the current scene image with a_m's block pasted in at its pose (observe.SegmentRenderer)
    lines 3, 7  nothing to concatenate: the placed blocks are already in I0_m
    line 8      f_percept = the pixels themselves
    lines 9-10  f_physics = f_pixels: I1_hat_m = f_pixels(I0_m)
    lines 11-12 d_m = ||I1_hat_m - I_goal||_2 (S_goal is N copies of the goal image, one used up per step)
    line 15     the same MuJoCo drop and the same scoring as ours (plan.Episode.execute, plan.score_build)

Its Table 1 column keeps the paper's name, savp (experiments/table1.py --table-methods savp), and so
do its run folders and its shipped weights, results/savp_unet.pt.

Letters in shape comments: B images in a batch, M action samples, N goal blocks, C channels, H = W = 64.
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch
from torch import nn

import data
import util
import observe
import plan
import train
from util import UserError
from experiments.common import tower_sets
from perceive import images

MODES = ("train", "table", "figure")
MODE_FLAGS = {"--train": "train", "--table": "table", "--figure": "figure"}
KIND = "savp-unet"  # marks our checkpoints, so that an O2P2 checkpoint is refused by name
TRAIN_COMMAND = "python -m experiments.unet_baseline --export results/savp_unet.pt"  # trains the weights --weights loads
PAPER_SAVP = 24  # Table 1 of the paper, %
TRAIN_FIELDS = ("data", "out", "heldout", "steps", "minutes", "warmup", "eval_every", "vgg", "vgg_batch", "export",
                "precision", "seed", "device", "threads")  # ours that train.TrainConfig also has (train_config)


@dataclass
class UNetBaselineConfig(plan.PlanConfig):
    """Train the U-Net stand-in for SAVP, or plan with it (plan.py's flags and these)."""
    mode: str = "train"
    "train | table (its Table 1 column) | figure (goal | predicted | MuJoCo); --train etc. are short for it"
    weights: str = "results/savp_unet.pt"
    "predictor weights to plan with (an --export file or a run's ckpt.pt)"
    goals: str = "goals"
    "a goal set or a folder of sets (plan.py's --goals); --table and --figure use the six tower sets found there"
    table_sets: str = ""
    "sets for --table and --figure, comma-separated names (empty = the six tower sets of Table 1)"
    figure_goals: int = 1
    "--figure: rows per set (its goals from --first on), one first action each"
    out: str = "runs/savp"
    "run folder: ckpt.pt, config.json, metrics.json, grid.png; --table writes table/ and table1_savp.md, --figure fig_savp.png"
    precision: str = "auto"
    "bf16 (autocast), fp32, or auto (bf16 where the hardware has fast bf16), as train.py: the predictor's, training and planning"
    data: str = "data/train"
    "dataset folder made by data.py (the pairs O2P2 trains on)"
    heldout: int = 500
    "last pairs of the dataset kept out of training for evaluation (as train.py)"
    width: int = 16
    "U-Net channels are {1, 2, 4, 8} x this at 64, 32, 16, 8 pixels"
    levels: int = 4
    "U-Net resolutions (64 down to 64 / 2^(levels-1))"
    train_batch: int = 32
    "pairs per training step (train.py's --batch; --batch is plan.py's, images per predictor call while planning)"
    steps: int = 100000
    "training steps (stops earlier at --minutes)"
    minutes: float = 55.0
    "wall-clock budget of the training (steps and evaluations), resumes included; it also sets the lr schedule (train.lr_at)"
    warmup: int = 200
    "steps of linear warmup to train.py's peak lr"
    eval_every: int = 500
    "steps between held-out evaluations"
    vgg: str = "auto"
    "VGG16 weights for L_VGG: a file, 'download', 'none' (L2 only) or 'auto' (train.load_vgg)"
    vgg_batch: int = 8
    "pairs per step that L_VGG is computed on; 0 = all"
    export: str = ""
    "also write float16 weights here at the end (e.g. results/savp_unet.pt, what --weights loads)"


PRESETS = {
    "tiny": dict(data="data/tiny", out="runs/savp_tiny", heldout=64, width=8, train_batch=16, steps=2000, minutes=1.0,
                 warmup=20, eval_every=200, vgg_batch=2, weights="runs/savp_tiny/ckpt.pt",
                 iters=2, samples=100, limit=2),
    "paper": dict(iters=5, samples=1000, elite_frac=0.1),  # the paper's CEM for planning (plan.py's --paper)
}


def train_config(cfg: UNetBaselineConfig) -> train.TrainConfig:
    """train.py's settings for training f_pixels: ours where we have them (TRAIN_FIELDS, --train-batch),
    train.TrainConfig's defaults for the rest (peak lr 1e-3, lr_floor, clip, vgg_weight, save_every).

    >>> t = train_config(UNetBaselineConfig(train_batch=16)); t.batch, t.lr, t.out, t.steps
    (16, 0.001, 'runs/savp', 100000)
    """
    return train.TrainConfig(**{k: getattr(cfg, k) for k in TRAIN_FIELDS}, batch=cfg.train_batch)


def plan_config(cfg: UNetBaselineConfig, out: str) -> plan.PlanConfig:
    """plan.py's own config: its flags as given here, OUT as given.  Our --precision is the
    predictor's, so plan.py's (O2P2's f_percept, unused here) stays fp32."""
    return plan.PlanConfig(**{**{f.name: getattr(cfg, f.name) for f in fields(plan.PlanConfig)}, "out": out, "precision": "fp32"})


# ----------------------------------------------------------------------------------------------
# The predictor: a small U-Net f_pixels, I0 -> I1_hat
# ----------------------------------------------------------------------------------------------
def block(c_in: int, c_out: int) -> nn.Sequential:
    """Two 3x3 convolutions with ReLU, same size."""
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1), nn.ReLU(), nn.Conv2d(c_out, c_out, 3, padding=1), nn.ReLU())


class UNet(nn.Module):
    """f_pixels: I0 (B, 3, 64, 64) in [0, 1] -> I1_hat (B, 3, 64, 64) in [0, 1]; deterministic.

    Encoder: at level l (64 / 2^l pixels) two 3x3 convs with width * 2^l channels, then 2x2 max pool.
    Decoder: nearest 2x upsampling, a 3x3 conv to the level's channels, concatenation with the
    encoder's features of that level (the skip), two 3x3 convs.  A last 1x1 conv gives a mask m and
    colours c, and the prediction keeps I0 where m is 1 and paints c elsewhere (SAVP and CDNA also
    composite their frames with masks, over moved copies of the last frame):

        I1_hat = m * I0 + (1 - m) * c,   m = sigmoid(.) (B, 1, 64, 64),   c = sigmoid(.) (B, 3, 64, 64)

    The head starts with small weights and m's bias at KEEP, so an untrained predictor is near a
    copy of I0 (the copy-I0 baseline of train.py's held-out line: it mixes in 12% of c = 0.5) and
    training learns what moves.

    >>> m = UNet(width=2, levels=3); I0 = torch.rand(2, 3, 64, 64)
    >>> I1_hat = m(I0); tuple(I1_hat.shape), bool((I1_hat - I0).abs().max() < 0.07)
    ((2, 3, 64, 64), True)
    """

    KEEP = 2.0  # the mask's starting logit: m = sigmoid(2) = 0.88

    def __init__(self, width: int = 16, levels: int = 4):
        super().__init__()
        if width < 1 or not 2 <= levels <= 6:
            raise UserError(f"the U-Net needs --width >= 1 and 2 <= --levels <= 6, got {width} and {levels}")
        self.width, self.levels = width, levels
        C = [width * 2 ** l for l in range(levels)]  # channels per level
        self.down = nn.ModuleList([block(3 if l == 0 else C[l - 1], C[l]) for l in range(levels)])
        self.up = nn.ModuleList([nn.Conv2d(C[l + 1], C[l], 3, padding=1) for l in range(levels - 1)])
        self.merge = nn.ModuleList([block(2 * C[l], C[l]) for l in range(levels - 1)])
        self.head = nn.Conv2d(C[0], 4, 1)  # channel 0: the mask's logit; 1-3: the colours' logits
        with torch.no_grad():  # at the start m ~ sigmoid(KEEP), c ~ 0.5: I1_hat ~ I0
            self.head.weight.mul_(0.1)  # small, not zero: every layer gets gradients from the first step
            self.head.bias.copy_(torch.tensor([self.KEEP, 0.0, 0.0, 0.0]))

    def forward(self, I0: torch.Tensor) -> torch.Tensor:
        skips, x = [], I0
        for l, f in enumerate(self.down):
            x = f(x if l == 0 else nn.functional.max_pool2d(x, 2))  # (B, C_l, 64 / 2^l, 64 / 2^l)
            skips.append(x)
        for l in reversed(range(self.levels - 1)):
            x = self.up[l](nn.functional.interpolate(x, scale_factor=2.0, mode="nearest"))  # (B, C_l, ...)
            x = self.merge[l](torch.cat([x, skips[l]], 1))  # (B, 2 C_l, ...) -> (B, C_l, ...)
        h = torch.sigmoid(self.head(x).float())  # (B, 4, 64, 64)
        m, c = h[:, :1], h[:, 1:]  # (B, 1, 64, 64), (B, 3, 64, 64)
        return m * I0.float() + (1 - m) * c  # I1_hat = m * I0 + (1 - m) * c


def model_config(m: UNet) -> dict:
    return dict(width=m.width, levels=m.levels)


def read(path) -> dict:
    """A checkpoint or export of this file, or one clear line naming the command that trains one."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"no trained pixel predictor at {path}: train it with `{TRAIN_COMMAND}` "
                        f"(55 min on 2 cores), or `python -m experiments.unet_baseline --tiny` for a quick one (runs/savp_tiny/ckpt.pt)")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise UserError(f"{path} is not a torch file ({type(e).__name__}): train the predictor with `{TRAIN_COMMAND}`")
    if not isinstance(ck, dict) or ck.get("kind") != KIND:
        what = "an O2P2 checkpoint" if isinstance(ck, dict) and "model_config" in ck else "not a pixel predictor"
        raise UserError(f"{path} is {what}, not the U-Net pixel predictor (the SAVP stand-in): train one with `{TRAIN_COMMAND}`")
    return ck


def load_predictor(path, device: str = "cpu") -> UNet:
    """The trained f_pixels from a checkpoint or an export (float16 is fine)."""
    ck = read(path)
    model = UNet(**ck["model_config"])
    model.load_state_dict({k: v.float() for k, v in ck["model"].items()})
    return model.to(device).eval()


# ----------------------------------------------------------------------------------------------
# Training, with train.py's losses, schedule, resume and checkpoints
# ----------------------------------------------------------------------------------------------
def train_step(model: UNet, opt, I0, I1, vgg, sigma2: float, tcfg: train.TrainConfig, device, precision: str) -> dict:
    """One step: L = L2(f_pixels(I0), I1) + L_VGG(f_pixels(I0), I1) (fp32 losses), clipping, Adam."""
    with train.autocast(device, precision):
        I1_hat = model(I0)  # (B, 3, 64, 64)
        l2, l_vgg = train.image_losses(I1_hat, I1, vgg, tcfg.vgg_weight, sigma2, tcfg.vgg_batch)
    loss = l2 + l_vgg
    opt.zero_grad(set_to_none=True)
    loss.backward()
    if tcfg.clip > 0:
        torch.nn.utils.clip_grad_norm_(model.parameters(), tcfg.clip)
    opt.step()
    return dict(loss=loss.item(), l2=l2.item(), l_vgg=l_vgg.item())


@torch.no_grad()
def evaluate(model: UNet, I0: np.ndarray, I1: np.ndarray, device, precision: str = "fp32", batch: int = 64) -> dict:
    """train.py's held-out figures for a pixel predictor: mse_I1 = L2(f_pixels(I0), I1) and
    mse_I1_copyI0 = L2(I0, I1), pixel MSE in [0, 1]; I0, I1 uint8 (P, 64, 64, 3)."""
    was_training = model.training
    model.eval()
    sums = dict(mse_I1=0.0, mse_I1_copyI0=0.0)
    for i in range(0, len(I0), batch):
        x, y = images(I0[i:i + batch]).to(device), images(I1[i:i + batch]).to(device)  # (B, 3, 64, 64)
        with train.autocast(device, precision):
            y_hat = model(x).float()
        sums["mse_I1"] += ((y_hat - y) ** 2).mean().item() * len(x)
        sums["mse_I1_copyI0"] += ((x - y) ** 2).mean().item() * len(x)
    model.train(was_training)
    return {k: v / len(I0) for k, v in sums.items()}


@torch.no_grad()
def prediction_grid(model: UNet, I0: np.ndarray, I1: np.ndarray) -> np.ndarray:
    """Rows of I0 | predicted I1 | I1 (uint8)."""
    was_training = model.training
    model.eval()
    pred = model(images(I0).to(next(model.parameters()).device))
    model.train(was_training)
    return util.image_grid([[I0[i], train.to_uint8(pred[i]), I1[i]] for i in range(len(I0))])


def train_predictor(cfg: UNetBaselineConfig) -> dict:
    """Train f_pixels on --data as train.py trains O2P2 (train_config); resumes from OUT/ckpt.pt.
    Prints train.py's held-out line last."""
    tcfg = train_config(cfg)
    if min(tcfg.steps, tcfg.batch, tcfg.heldout, tcfg.eval_every) <= 0:
        raise UserError("--steps, --train-batch, --heldout and --eval-every must be positive")
    device, precision = train.setup(tcfg)  # device, threads and precision as train.py chooses them
    rng = util.seed_everything(cfg.seed)
    out = Path(cfg.out)
    ckpt_path = out / "ckpt.pt"
    vgg = train.load_vgg(cfg.vgg)
    vgg = vgg.to(device) if vgg is not None else None
    d = data.load_dataset(cfg.data)
    I0, I1, n = d["I0"], d["I1"], len(d["I0"])  # uint8 (P, 64, 64, 3); segments and masks are not used
    if n <= cfg.heldout:
        raise UserError(f"{cfg.data} has {n} pairs, not more than --heldout {cfg.heldout}")
    train_idx, held_idx = np.arange(n - cfg.heldout), np.arange(n - cfg.heldout, n)

    model = UNet(cfg.width, cfg.levels).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=tcfg.lr)
    st = dict(step=0, seconds=0.0, history=[], evals=[])
    if train.resume(ckpt_path, model, opt, model_config(model), st, device) is not None:
        rng = np.random.default_rng([cfg.seed, st["step"]])  # a resumed run draws new batches
        print(f"resuming {ckpt_path} at step {st['step']} ({util.fmt_time(st['seconds'])} trained)")
    else:
        st["sigma2"] = train.vgg_scale(vgg, images(I1[train_idx[:64]]).to(device))  # sigma2 = mean(phi(I_ref)^2)
    util.write_json(out / "config.json", asdict(cfg))
    n_params = sum(p.numel() for p in model.parameters())
    print(f"training f_pixels on {len(train_idx)} pairs ({len(held_idx)} held out), {n_params:,} parameters, "
          f"device {device}, threads {cfg.threads}, VGG " + (f"relu2_2, sigma2 {st['sigma2']:.4g}" if vgg is not None else "off"))

    budget = tcfg.minutes * 60 if tcfg.minutes > 0 else math.inf
    prog = util.Progress(tcfg.steps, start=st["step"], unit="steps", every=5.0, budget_s=budget - st["seconds"])
    ours = dict(kind=KIND, model_config=model_config(model), config=asdict(cfg))  # in place of O2P2's entries
    checkpoint = lambda: train.save_checkpoint(ckpt_path, model, opt, tcfg, **ours, **st)
    t_saved, avg = time.time(), {}

    def held_out_eval() -> dict:
        t = time.time()
        m = evaluate(model, I0[held_idx], I1[held_idx], device, precision)
        st["seconds"] += time.time() - t  # the budget counts evaluations too
        st["evals"].append(dict(step=st["step"], seconds=round(st["seconds"], 1), **m))
        print(f"eval step {st['step']}  " + train.report(m))
        return m

    while st["step"] < tcfg.steps and st["seconds"] < budget:  # train.train's loop, on whole images
        t0 = time.time()
        for group in opt.param_groups:
            group["lr"] = train.lr_at(tcfg, st["step"], st["seconds"])
        idx = rng.choice(train_idx, tcfg.batch)
        res = train_step(model, opt, images(I0[idx]).to(device), images(I1[idx]).to(device), vgg, st["sigma2"], tcfg,
                         device, precision)
        if not math.isfinite(res["loss"]):
            raise UserError(f"the loss became {res['loss']} at step {st['step']}: try a lower --lr or --clip")
        st["step"] += 1
        for k, v in res.items():
            avg[k] = 0.98 * avg.get(k, v) + 0.02 * v
        if st["step"] % 25 == 0:
            st["history"].append(dict(step=st["step"], **{k: round(v, 6) for k, v in avg.items()}))
        st["seconds"] += time.time() - t0
        if st["step"] % tcfg.eval_every == 0:
            held_out_eval()
        prog.update(st["step"], **avg)
        if time.time() - t_saved > tcfg.save_every:
            checkpoint()
            t_saved = time.time()
    final = st["evals"][-1] if st["evals"] and st["evals"][-1]["step"] == st["step"] else None
    metrics = {k: final[k] for k in ("mse_I1", "mse_I1_copyI0")} if final else held_out_eval()
    checkpoint()
    util.write_json(out / "metrics.json", dict(heldout=metrics, step=st["step"], seconds=st["seconds"],
                                               parameters=n_params, threads=cfg.threads, precision=precision,
                                               evals=st["evals"], history=st["history"]))
    util.write_png(out / "grid.png", prediction_grid(model, I0[held_idx[:6]], I1[held_idx[:6]]))
    if cfg.export:
        train.save_checkpoint(cfg.export, model.half(), None, tcfg, **ours)
        model.float()
        print(f"exported the weights as float16 to {cfg.export}")
    print(f"trained to step {st['step']} in {util.fmt_time(st['seconds'])} ({precision}, {cfg.threads} threads)")
    print(f"wrote {out}/ckpt.pt, config.json, metrics.json, grid.png (I0 | predicted I1 | I1)")
    print(train.report(metrics))
    return metrics


# ----------------------------------------------------------------------------------------------
# Planning on pixels: the functions plan.algorithm1 is run with
# ----------------------------------------------------------------------------------------------
def compose(scene: np.ndarray, seg: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Line 6 on pixels: the block's segment pasted over the scene image (uint8 (64, 64, 3)).  The
    block is drawn in front of everything (a real render would hide it behind a nearer block).

    >>> scene = np.zeros((64, 64, 3), np.uint8); seg = np.full((64, 64, 3), 9, np.uint8)
    >>> mask = np.zeros((64, 64), bool); mask[0, :2] = True
    >>> int(compose(scene, seg, mask).sum()) // 9
    6
    """
    return np.where(mask[..., None], seg, scene)


class Pixels:
    """f_pixels as planning calls it: no gradients, batched in chunks."""

    def __init__(self, model: UNet, device: str = "cpu", batch: int = 500, precision: str = "fp32"):
        self.model, self.device, self.batch = model.to(memory_format=torch.channels_last), torch.device(device), batch
        self.autocast = torch.autocast(self.device.type, torch.bfloat16, enabled=precision == "bf16")

    @torch.no_grad()
    def __call__(self, I0: torch.Tensor) -> torch.Tensor:
        """I0 (B, 3, 64, 64) -> I1_hat (B, 3, 64, 64).  bf16 + channels_last: 1.9 against 9.4 CPU ms an image (one thread)."""
        with plan.TIMERS("predict", len(I0)), self.autocast:
            return torch.cat([self.model(I0[i:i + self.batch].to(self.device, memory_format=torch.channels_last)).float().cpu()
                              for i in range(0, len(I0), self.batch)])


class PixelEpisode(plan.Episode):
    """One build planned on pixels: plan.Episode's world, MuJoCo step (line 15) and search (CEM
    --iters x --samples, as ours), with lines 1-12 on whole images.  ``learned`` is a ``Pixels``."""

    def scene(self) -> np.ndarray:
        """The placed blocks as they rest, uint8 (64, 64, 3)."""
        self.world.reset(self.placed)
        return self.world.render()

    def S_goal(self) -> torch.Tensor:
        img, _ = plan.goal_views(self.goal)
        return images(img)[None].expand(len(self.goal["blocks"]), -1, -1, -1)  # N copies of I_goal   (N, 3, 64, 64)

    def segment_placed(self) -> torch.Tensor:
        return torch.zeros(0, 3, data.IMG, data.IMG)  # 3: the placed blocks are in I0_m already

    def percept(self, S: torch.Tensor) -> torch.Tensor:
        return S.flatten(2)  # 1, 8: the pixels are the representation   (B, n, 3*64*64)

    def observe(self, actions: np.ndarray) -> torch.Tensor:
        """Line 6: I0_m for each action, (M, 3, 64, 64)."""
        scene = self.scene()
        with plan.TIMERS("render", len(actions)):
            seg, mask = self.renderer.segments([observe.action_block(a) for a in actions])  # line 6, batched
            I0_m = [compose(scene, s, m) for s, m in zip(seg, mask)]
        return images(np.stack(I0_m))

    def physics_new(self, O_m: torch.Tensor) -> torch.Tensor:
        """Lines 9-10: I1_hat_m = f_pixels(I0_m).  O_m (M, 1, 3*64*64) -> (M, 3*64*64)."""
        return self.learned(O_m[:, 0].view(-1, 3, data.IMG, data.IMG)).flatten(1)


def setup_planning(cfg: UNetBaselineConfig) -> Pixels:
    """The trained predictor (or the error that names its training command), before anything slow."""
    torch.set_num_threads(cfg.threads)
    util.seed_everything(cfg.seed)
    model = load_predictor(cfg.weights, cfg.device)
    return Pixels(model, cfg.device, cfg.batch, train.choose_precision(cfg.precision, torch.device(cfg.device)))


def table_column(cfg: UNetBaselineConfig) -> dict:
    """Table 1's savp column: every goal of the tower sets built by Algorithm 1 on pixels, scored by
    plan.score_build.  Prints one line per set as plan.py's Table 1 does; writes OUT/table/SET/ID.json,
    OUT/table/SET.png, OUT/table/summary.json and OUT/table1_savp.md."""
    predictor = setup_planning(cfg)
    sets = tower_sets(cfg.goals, cfg.table_sets)
    out = Path(cfg.out) / "table"
    pcfg = plan_config(cfg, str(out))
    goals = {s: data.load_goals(s)[cfg.first: cfg.first + cfg.limit if cfg.limit else None] for s in sets}
    prog = util.Progress(sum(len(g["blocks"]) for gs in goals.values() for g in gs), unit="actions", every=5.0, name="plan")
    renderer, results, done, rows = observe.SegmentRenderer(), [], 0, []
    plan.TIMERS.clear()
    for s in sets:
        res, done = plan.build_set(s, goals[s], "savp", pcfg, predictor, renderer, out, prog, done, episode=PixelEpisode)
        results += res
        k, n, n_act = sum(r["success"] for r in res), len(res), sum(len(r["actions"]) for r in res)
        sec = sum(r["seconds"] for r in res) / max(n_act, 1)
        rows.append((s.name, k, n, sec))
        print(f"table  {'savp':15s} {s.name:15s} {k}/{n}  {sec:.2f} s/action", flush=True)
    renderer.close()
    n_ok, n = sum(r["success"] for r in results), len(results)
    n_actions = sum(len(r["actions"]) for r in results)
    sec = sum(r["seconds"] for r in results) / max(n_actions, 1)
    summary = dict(method="savp", weights=cfg.weights, goals=cfg.goals, accuracy=n_ok / max(n, 1), n_success=n_ok, n=n,
                   seconds_per_action=sec, search=dict(kind=cfg.search, iters=cfg.iters, samples=cfg.samples,
                                                       elite_frac=cfg.elite_frac),
                   time_share={k: round(v, 3) for k, v in plan.TIMERS.items()},
                   accuracy_vs_threshold=plan.accuracy_curve(results),
                   per_set={name: [r["success"] for r in results if r["set"] == name] for name, *_ in rows},
                   config=asdict(cfg))
    util.write_json(out / "summary.json", summary)
    label = (f"this code (U-Net stand-in {cfg.weights}, --search {cfg.search} {cfg.iters}x{cfg.samples}, "
             f"{'all' if not cfg.limit else cfg.limit} goals/set from goal {cfg.first} of "
             f"{', '.join(name for name, *_ in rows)})")
    lines = ["| | SAVP (stand-in: deterministic U-Net) |", "|---|---|", f"| paper | {PAPER_SAVP} |",
             f"| {label} | {100 * n_ok / max(n, 1):.0f} ({n_ok}/{n}) |", "",
             "Per set (successes/goals) and seconds per action:", "", "| set | savp | s/action |", "|---|---|---|"]
    lines += [f"| {name} | {k}/{m} | {s:.2f} |" for name, k, m, s in rows]
    text = "\n".join(lines) + "\n"
    path = Path(cfg.out) / "table1_savp.md"
    util.atomic_write(path, lambda p: Path(p).write_text(text))
    print(text)
    print(f"seconds/action {sec:.2f} (mean over {n_actions} actions; CEM {cfg.iters} x {cfg.samples}; {plan.TIMERS.share()})")
    print(f"wrote {path}, {out}/summary.json, per-goal json and goal | built pictures")
    print(f"accuracy {100 * n_ok / max(n, 1):.1f}% ({n_ok}/{n})  method savp  goals {cfg.goals}")
    return summary


def first_action(ep: PixelEpisode, predictor: Pixels) -> dict:
    """Plan and execute the first action of a build (the first step of Algorithm 1, as the build
    makes it: one copy of the goal image, the same rng).  Returns the goal, the predicted I1 for the
    chosen action and what MuJoCo did, as uint8 images, and the step's record."""
    scene = ep.scene()  # before the action
    step = plan.algorithm1(ep.S_goal()[:1], ep.percept, ep.physics_new, ep.observe, ep.segment_placed, ep.execute,
                           ep.search)[0]
    I0 = compose(scene, *ep.renderer.segment(observe.action_block(step["action"])))
    pred = train.to_uint8(predictor(images(I0)[None])[0])
    return dict(goal=plan.goal_views(ep.goal)[0], predicted=pred, mujoco=ep.scene(), step=step)


def figure(cfg: UNetBaselineConfig) -> Path:
    """Rows: goal | what the black box predicts for its chosen first action | what MuJoCo did
    (green frame: the block landed within --threshold of a goal block of its shape)."""
    predictor = setup_planning(cfg)
    pcfg = plan_config(cfg, cfg.out)
    renderer, rows = observe.SegmentRenderer(), []
    for s in tower_sets(cfg.goals, cfg.table_sets):
        for j, goal in enumerate(data.load_goals(s)[cfg.first: cfg.first + cfg.figure_goals]):
            rng = np.random.default_rng([cfg.seed, cfg.first + j])  # as plan.build_set plans this goal
            ep = PixelEpisode("savp", goal, pcfg, rng, predictor, renderer)
            r = first_action(ep, predictor)
            built = ep.placed[-1]
            ok = any(b.shape == built.shape and plan.block_error(b, built) < cfg.threshold for b in goal["blocks"])
            rows.append([r["goal"], r["predicted"], plan.frame(r["mujoco"], ok)])
            print(f"figure {s.name}/{goal['id']}  d {r['step']['d']:.2f}  first block {'near' if ok else 'off'} the goal")
    renderer.close()
    path = Path(cfg.out) / "fig_savp.png"
    util.write_png(path, util.image_grid(rows).repeat(2, 0).repeat(2, 1))
    print(f"wrote {path} (goal | predicted I1 for the chosen first action | MuJoCo)")
    return path


# ==============================================================================================
# Not part of the paper: the command line
# ==============================================================================================
def check_config(cfg: UNetBaselineConfig) -> None:
    if cfg.mode not in MODES:
        raise UserError(f"--mode must be one of {', '.join(MODES)}, not {cfg.mode!r}")
    if cfg.mode != "train":
        plan.check_config(plan_config(cfg, cfg.out))  # plan.py's checks of the shared flags
        if cfg.figure_goals < 1:
            raise UserError("--figure-goals must be positive")


def parse(argv=None) -> UNetBaselineConfig:
    """The command line as a checked UNetBaselineConfig; --train, --table and --figure are short for --mode NAME.

    >>> c = parse(["--table", "--paper"]); c.mode, c.iters, c.samples
    ('table', 5, 1000)
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    argv = [x for a in argv for x in (["--mode", MODE_FLAGS[a]] if a in MODE_FLAGS else [a])]
    cfg = util.cli(UNetBaselineConfig, PRESETS, argv, description=__doc__.split("\n")[0])
    check_config(cfg)
    return cfg


def main(argv=None):
    cfg = parse(argv)
    {"train": train_predictor, "table": table_column, "figure": figure}[cfg.mode](cfg)


if __name__ == "__main__":
    util.main_guard(main)
