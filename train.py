"""train.py -- learning object representations, Section 2.4: perception, physics and rendering
trained jointly on predicting I1 from the segments of I0.

    python train.py --tiny       # makes data/tiny if missing, trains 2,000 steps on one thread, runs/tiny/
    python train.py              # the default: medium sizes on data/train, 90 min budget on 2 cores, runs/default/
    python train.py --paper      # appendix sizes on data/train, 90 min budget, runs/paper/

The losses of Sec. 2.4, with L2 the mean squared pixel error and L_VGG the mean squared error
between VGG16 relu2_2 features (Johnson et al. 2016 reconstruct features at relu2_2):

    O = f_percept(S0),   O_bar = f_physics(O),   I0_hat = f_render(O),   I1_hat = f_render(O_bar)
    L_percept = L2(I0_hat, I0) + L_VGG(I0_hat, I0)
    L_physics = L2(I1_hat, I1) + L_VGG(I1_hat, I1)
    L_render  = L_percept + L_physics

"The perception module is supervised by the reconstruction of I0, the physics engine is supervised
by the reconstruction of I1, and the rendering engine is supervised by the reconstruction of both
images."  Literally, with one optimiser over all parameters:

    f_percept  <- grad of L_percept  only   (physics reads O.detach(), so L_physics stops there)
    f_physics  <- grad of L_physics  only   (it is not on L_percept's path)
    f_render   <- grad of L_render = L_percept + L_physics

so one backward pass of ``L_percept + L_physics`` gives each module exactly its own loss
(``image_losses`` and ``train_step`` below).

L_VGG is normalised by the feature scale of the targets, so that ``vgg_weight`` means the same for
any weights file (Caffe-scale features are ~255x torchvision's, so their squared error ~65,000x):

    L_VGG(I_hat, I) = w_VGG * mean((phi(I_hat) - phi(I))^2) / sigma2,   sigma2 = mean(phi(I_ref)^2)

with phi = VGG16 up to relu2_2 and sigma2 measured once, at the start of a run, on 64 training
images (it is stored in the checkpoint).  L2 is taken on every pair of the batch; L_VGG, the
costly half, on its first ``vgg_batch`` pairs: 8 of 32 by default, 4 of 16 with --tiny, and every
pair with --paper (vgg_batch 0), as in the paper.

Optimisation (not in the paper, which gives only Adam at 1e-3; see the README's differences):
bf16 autocast where the hardware runs it fast (master weights, Adam state and losses stay fp32);
a linear warmup to the paper's 1e-3, then cosine decay to ``lr_floor`` x 1e-3 over the run's
``steps`` or ``minutes``, whichever ends first; gradient-norm clipping per module (f_percept,
f_physics, f_render each clipped on its own, so one module's spike cannot shrink the others' steps).
A held-out evaluation runs every ``eval_every`` steps; ``best.pt`` keeps the weights with the lowest
held-out mse_I0 + mse_I1, and the export writes those.

Held-out figures printed last: mse_I0 = L2(f_render(O), I0); mse_I1 = L2(f_render(O_bar), I1);
mse_I1_nophysics = L2(f_render(O), I1) (O_bar = O); mse_I1_copyI0 = L2(I0, I1).

Probes (diagnostics printed before the held-out line; s1_k is block k's segment of I1, cut with the
dataset's M1 masks, and p_k = f_percept(s1_k) is "where perception puts block k after it settles"):
    held_ratio  median over pairs of ||o_bar_0 - p_0|| / ||o_0 - p_0|| for the held block (object 0);
                below 1 means f_physics moves it toward where it lands (identity physics gives 1)
    match_held  share of held blocks whose o_bar_0 is nearer (L2) to p_0 than to any other p_j of its scene
    match_all   the same over all blocks k: argmin_j ||o_bar_k - p_j|| == k
    colour_err  mean over blocks of |mean RGB of I1_hat inside M1_k - mean RGB of I1 inside M1_k|, 0-255
    straight_* / moved_*   held_ratio and match_held over the straight drops only (the held block's
                x, y moved less than 0.1 from I0 to I1) and over the held blocks that slid, tipped or
                fell (moved more than 0.3), where the dataset stores the poses
Blocks with an empty M1 (hidden in I1) take no part in any probe.

Letters: B scenes in a batch, N objects per scene (the fullest scene of the batch; the others are
padded), D object size, H = W = 64.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

import data
import util
from util import UserError
from perceive import Perception, images, segments
from physics import Physics
from render import Renderer

VGG_URL = "https://download.pytorch.org/models/vgg16-397923af.pth"  # torchvision's published weights
MODEL_FIELDS = ("D", "percept_width", "physics_hidden", "render_width")  # what a checkpoint must match


@dataclass
class TrainConfig:
    """Train O2P2 on (I0, I1) pairs."""
    data: str = "data/train"
    "dataset folder made by data.py"
    out: str = "runs/default"
    "run folder: ckpt.pt, config.json, metrics.jsonl, grid.png, loss.png"
    heldout: int = 500
    "last pairs of the dataset kept out of training for evaluation"
    D: int = 128
    "object vector size (paper 256; --paper)"
    percept_width: int = 16
    "perception channels are {1, 2, 4, 8} x this (paper: 32 -> 32, 64, 128, 256)"
    physics_hidden: int = 256
    "hidden size of f_trans and f_interact (paper 512)"
    render_width: int = 16
    "decoder channels are {4, 2, 1} x this (paper: 32 -> 128, 64, 32)"
    batch: int = 32
    "pairs per step"
    lr: float = 1e-3
    "peak Adam learning rate (paper 1e-3, constant)"
    warmup: int = 200
    "steps of linear warmup to --lr"
    lr_floor: float = 0.05
    "cosine decay ends at lr_floor x --lr"
    clip: float = 1.0
    "max gradient norm, per module (f_percept, f_physics, f_render); 0 = no clipping"
    precision: str = "auto"
    "bf16 (autocast; fp32 weights, Adam and losses), fp32, or auto (bf16 where the hardware has fast bf16)"
    steps: int = 200000
    "training steps (stops earlier at --minutes)"
    minutes: float = 90.0
    "wall-clock budget of the whole run (steps and evaluations), resumes included; 0 = none.  It also sets the lr schedule"
    vgg: str = "auto"
    "VGG16 weights file (torchvision layout), 'download' (torch.hub), 'none' (L2 only) or 'auto' (torch's hub cache, else download, else none)"
    vgg_weight: float = 0.1
    "weight w_VGG of the normalised L_VGG beside L2 (see the docstring; paper: 1 on raw features)"
    vgg_batch: int = 8
    "pairs per step that L_VGG is computed on; 0 = all (the paper's form, --paper)"
    seed: int = 0
    "seeds python, numpy, torch and the tiny dataset"
    device: str = "cpu"
    "cpu or cuda (cuda when asked and present)"
    threads: int = 2
    "torch CPU threads (one per core; more threads contend)"
    save_every: float = 120.0
    "seconds between checkpoints"
    snapshot_every: float = 0.0
    "minutes of training between candidate snapshots (float16 weights in OUT/snapshots/, for choosing by planning); 0 = none"
    eval_every: int = 500
    "steps between held-out evaluations (logged to metrics.jsonl; best.pt keeps the best)"
    extra_data: str = ""
    "other dataset folders, comma-separated, whose pairs join the training split only (e.g. experiments/planner_pairs.py's); held-out pairs stay --data's"
    init: str = ""
    "start a new run from these weights (e.g. results/o2p2_medium.pt) with a new optimiser; ignored when OUT already holds ckpt.pt (that run resumes)"
    probe: str = ""
    "instead of training: print the probe and heldout lines of this checkpoint on --data's held-out pairs"
    export: str = ""
    "also write the best float16 weights here at the end (OUT/model.pt always gets them; e.g. --export results/o2p2_medium.pt)"
    make_data: bool = False
    "generate --data (tiny preset) when it is missing"


PRESETS = {  # the bare command is the medium model (the dataclass defaults); results/ is written only with --export
    "tiny": dict(data="data/tiny", out="runs/tiny", heldout=64, D=64, percept_width=8, physics_hidden=128,
                 render_width=8, batch=16, steps=2000, minutes=0.0, make_data=True, warmup=100, eval_every=500, vgg_batch=4,
                 threads=1),  # one thread: two threads on cores that other jobs keep busy ran 12x slower (NOTES 15)
    "paper": dict(out="runs/paper", D=256, percept_width=32, physics_hidden=512, render_width=32, vgg_batch=0),
}


# ----------------------------------------------------------------------------------------------
# The model: f_percept, f_physics, f_render
# ----------------------------------------------------------------------------------------------
class O2P2(nn.Module):
    """The three modules together.  ``forward`` returns I0_hat, I1_hat and the pieces.

    >>> m = O2P2(TrainConfig(D=8, percept_width=2, physics_hidden=8, render_width=2))
    >>> S0 = torch.zeros(2, 5, 3, 64, 64); valid = torch.ones(2, 5, dtype=torch.bool)
    >>> out = m(S0, valid); tuple(out["I0_hat"].shape), tuple(out["O_bar"].shape)
    ((2, 3, 64, 64), (2, 5, 8))
    """

    def __init__(self, cfg: TrainConfig):
        super().__init__()
        self.percept = Perception(cfg.D, cfg.percept_width)
        self.physics = Physics(cfg.D, cfg.physics_hidden)
        self.render = Renderer(cfg.D, cfg.render_width)
        self.to(memory_format=torch.channels_last)  # conv weights NHWC: measured faster on CPU (results/NOTES.md)

    def forward(self, S0: torch.Tensor, valid: torch.Tensor) -> dict:
        B = len(S0)
        O = self.percept(S0, valid)  # (B, N, D) = f_percept(S0), the real segments only
        O_bar = self.physics(O.detach(), valid)  # (B, N, D) = f_physics(O); no L_physics gradient into f_percept
        I_hat, A, H = self.render(torch.cat([O, O_bar]), torch.cat([valid, valid]))  # f_render(O), f_render(O_bar): one call
        return dict(O=O, O_bar=O_bar, I0_hat=I_hat[:B], I1_hat=I_hat[B:], A0=A[:B], H0=H[:B], A1=A[B:], H1=H[B:])


# ----------------------------------------------------------------------------------------------
# The losses of Sec. 2.4 and the step that sums them
# ----------------------------------------------------------------------------------------------
def image_losses(I_hat, I, vgg: VGGFeatures | None, vgg_weight: float, sigma2: float = 1.0, vgg_batch: int = 0):
    """L2(I_hat, I) and L_VGG(I_hat, I) (0 without weights); images (B, 3, H, W) in [0, 1].

    L_VGG = w_VGG * mean((phi(I_hat) - phi(I))^2) / sigma2, on the first ``vgg_batch`` images (0 = all).
    Both are computed in fp32 whatever the autocast precision of the features.

    >>> I = torch.zeros(2, 3, 4, 4); [float(x) for x in image_losses(I + 0.5, I, None, 1.0)]
    [0.25, 0.0]
    """
    l2 = ((I_hat.float() - I.float()) ** 2).mean()
    if vgg is None:
        return l2, torch.zeros((), device=I.device)
    n = vgg_batch or len(I)
    with torch.no_grad():
        f_true = vgg(I[:n]).float()  # targets need no graph
    return l2, vgg_weight * ((vgg(I_hat[:n]).float() - f_true) ** 2).mean() / sigma2


def train_step(model: O2P2, opt, b: dict, vgg, sigma2: float, cfg: TrainConfig, device, precision: str) -> dict:
    """One step of Sec. 2.4: forward under autocast, fp32 losses, one backward, per-module clipping, Adam."""
    with autocast(device, precision):
        res = model(b["S0"], b["valid"])
        l2_0, vgg_0 = image_losses(res["I0_hat"], b["I0"], vgg, cfg.vgg_weight, sigma2, cfg.vgg_batch)
        l2_1, vgg_1 = image_losses(res["I1_hat"], b["I1"], vgg, cfg.vgg_weight, sigma2, cfg.vgg_batch)
    L_percept = l2_0 + vgg_0  # L2(I0_hat, I0) + L_VGG(I0_hat, I0)
    L_physics = l2_1 + vgg_1  # L2(I1_hat, I1) + L_VGG(I1_hat, I1)
    loss = L_percept + L_physics  # = L_render; the detach in O2P2.forward routes each part to its module
    opt.zero_grad(set_to_none=True)
    loss.backward()
    norms = clip_per_module(model, cfg.clip)
    opt.step()
    return dict(L_percept=L_percept.item(), L_physics=L_physics.item(), l2_I0=l2_0.item(), l2_I1=l2_1.item(), **norms)


def clip_per_module(model: O2P2, max_norm: float) -> dict:
    """Clip each module's gradient norm on its own (max_norm 0: no clipping); returns the norms before clipping."""
    limit = max_norm if max_norm > 0 else math.inf
    return {f"g_{name}": float(torch.nn.utils.clip_grad_norm_(getattr(model, name).parameters(), limit))
            for name in ("percept", "physics", "render")}


def lr_at(cfg: TrainConfig, step: int, seconds: float) -> float:
    """Linear warmup to cfg.lr, then cosine decay to lr_floor * cfg.lr.  The run's progress is
    step / steps or seconds / minutes, whichever is further along.

    >>> cfg = TrainConfig(lr=1.0, warmup=10, steps=110, lr_floor=0.0)
    >>> [round(lr_at(cfg, s, 0), 3) for s in (0, 5, 10, 60, 110)]
    [0.1, 0.6, 1.0, 0.5, 0.0]
    """
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    p = (step - cfg.warmup) / max(cfg.steps - cfg.warmup, 1)
    if cfg.minutes > 0:
        p = max(p, seconds / (cfg.minutes * 60))
    p = min(p, 1.0)
    return cfg.lr * (cfg.lr_floor + (1 - cfg.lr_floor) * 0.5 * (1 + math.cos(math.pi * p)))


# ----------------------------------------------------------------------------------------------
# Training: the loop, its held-out evaluation and probes
# ----------------------------------------------------------------------------------------------
def train(cfg: TrainConfig) -> dict:
    """A training run: train_step on random batches of the training split until --steps or --minutes,
    a held-out evaluation every --eval-every steps (best.pt keeps the best), checkpoints every
    --save-every seconds (OUT/ckpt.pt, which the same command resumes), then the figures and the
    held-out line, printed last.  Returns the held-out figures."""
    if cfg.steps <= 0 or cfg.batch <= 0 or cfg.heldout <= 0 or cfg.lr <= 0 or cfg.eval_every <= 0:
        raise UserError("--steps, --batch, --heldout, --lr and --eval-every must be positive")
    device, precision = setup(cfg)
    rng = util.seed_everything(cfg.seed)
    out = Path(cfg.out)
    ckpt_path, best_path = out / "ckpt.pt", out / "best.pt"

    vgg = load_vgg(cfg.vgg)
    if vgg is None:
        print(f"no VGG weights (--vgg {cfg.vgg}): training on L2 alone, without the perceptual loss")
    else:
        vgg = vgg.to(device)
    if not (Path(cfg.data) / "config.json").exists() and cfg.make_data:
        print(f"no dataset at {cfg.data}: generating it (data.py --tiny)")
        data.generate(data.DataConfig(**{**data.DATA_PRESETS["tiny"], "out": cfg.data, "seed": cfg.seed}))
    pairs = Pairs(cfg.data, cfg.extra_data)
    if pairs.n <= cfg.heldout:
        raise UserError(f"{cfg.data} has {pairs.n} pairs, not more than --heldout {cfg.heldout}")
    train_idx, held_idx = np.arange(pairs.n - cfg.heldout), np.arange(pairs.n - cfg.heldout, pairs.n)

    model = O2P2(cfg).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    st = dict(step=0, seconds=0.0, history=[], evals=[], best=math.inf, best_step=0)
    ck = resume(ckpt_path, model, opt, model_config(cfg), st, device)
    if ck is not None:
        rng = np.random.default_rng([cfg.seed, st["step"]])  # a resumed run draws new batches
        init = ck.get("config", {}).get("init", "")  # the run's own start
        print(f"resuming {ckpt_path} at step {st['step']} ({util.fmt_time(st['seconds'])} trained; it started from "
              f"{init or 'random weights'})" + (f"; --init {cfg.init} is ignored on resume" if cfg.init and cfg.init != init else ""))
        cfg = TrainConfig(**{**asdict(cfg), "init": init})  # config.json keeps the run's own start
    else:
        if cfg.init:
            init_from(model, cfg, cfg.init)
            print(f"initialised from {cfg.init}, with a new optimiser")
        st["sigma2"] = vgg_scale(vgg, images(pairs.I1[train_idx[:64]]).to(device))  # sigma2 = mean(phi(I_ref)^2)
    util.write_json(out / "config.json", asdict(cfg))
    n_params = sum(p.numel() for p in model.parameters())
    print(f"training on {len(train_idx)} pairs ({len(held_idx)} held out), {n_params:,} parameters, device {device}, "
          f"VGG " + (f"relu2_2, sigma2 {st['sigma2']:.4g}" if vgg is not None else "off"))

    budget = cfg.minutes * 60 if cfg.minutes > 0 else math.inf
    prog = util.Progress(cfg.steps, start=st["step"], unit="steps", every=5.0, budget_s=budget - st["seconds"])
    t_saved, avg, n_img = time.time(), {}, 0
    t_start = time.time()
    snap_dir = out / "snapshots"
    next_snap = (math.floor(st["seconds"] / 60 / cfg.snapshot_every) + 1) * cfg.snapshot_every if cfg.snapshot_every > 0 else math.inf

    def checkpoint():
        save_checkpoint(ckpt_path, model, opt, cfg, **st)

    def held_out_eval():
        t_eval = time.time()
        m = evaluate(model, pairs, held_idx, device, precision)
        st["seconds"] += time.time() - t_eval  # the budget (and the progress line's ETA) counts evaluations too
        st["evals"].append(dict(step=st["step"], seconds=round(st["seconds"], 1), **m))
        log.write(json.dumps(dict(eval=st["evals"][-1])) + "\n")
        print(f"eval step {st['step']}  " + report(m).replace("\n", "  |  "))
        loss = m["mse_I0"] + m["mse_I1"]
        if loss < st["best"]:
            st["best"], st["best_step"] = loss, st["step"]
            save_checkpoint(best_path, model, None, cfg, step=st["step"], metrics=m, sigma2=st["sigma2"])
        return m

    with open(out / "metrics.jsonl", "a") as log:
        if cfg.init and st["step"] == 0 and not st["evals"]:
            held_out_eval()  # step 0 of a continued run: the loaded model's own held-out line
        while st["step"] < cfg.steps and st["seconds"] < budget:
            t0 = time.time()
            lr = lr_at(cfg, st["step"], st["seconds"])
            for group in opt.param_groups:
                group["lr"] = lr
            b = pairs.batch(rng.choice(train_idx, cfg.batch), device)
            res = train_step(model, opt, b, vgg, st["sigma2"], cfg, device, precision)
            if not math.isfinite(res["L_percept"] + res["L_physics"]):
                checkpoint()
                raise UserError(f"the loss became {res['L_percept'] + res['L_physics']} at step {st['step']}: "
                                f"try a lower --lr or --clip; {best_path} holds the best weights so far")
            st["step"] += 1
            n_img += cfg.batch
            for k, v in res.items():
                avg[k] = 0.98 * avg.get(k, v) + 0.02 * v
            if st["step"] % 25 == 0:
                st["history"].append(dict(step=st["step"], lr=lr, **{k: round(v, 6) for k, v in avg.items()}))
                log.write(json.dumps(st["history"][-1]) + "\n")
                log.flush()
            st["seconds"] += time.time() - t0
            if st["step"] % cfg.eval_every == 0:
                held_out_eval()
            prog.update(st["step"], **{k: avg[k] for k in ("L_percept", "L_physics", "l2_I0", "l2_I1")})
            if time.time() - t_saved > cfg.save_every:
                checkpoint()
                t_saved = time.time()
            if st["seconds"] / 60 >= next_snap:  # a candidate for choosing by planning (weights as they are now)
                name = snap_dir / f"step{st['step']:06d}_{int(round(next_snap))}min.pt"
                snap_dir.mkdir(parents=True, exist_ok=True)
                export_weights(model, cfg, name)
                print(f"snapshot {name}")
                next_snap += cfg.snapshot_every
        dt = time.time() - t_start
        final = held_out_eval() if not st["evals"] or st["evals"][-1]["step"] != st["step"] else st["evals"][-1]
    checkpoint()
    speed = dict(images_per_s=n_img / max(dt, 1e-9), seconds_total=st["seconds"], steps=st["step"], precision=precision)
    print(f"trained to step {st['step']} in {util.fmt_time(st['seconds'])} ({precision}): "
          f"{speed['images_per_s']:.1f} pairs/s since this start")
    best = torch.load(best_path, map_location=device, weights_only=True)
    model.load_state_dict(best["model"])
    metrics = {k: v for k, v in final.items() if k not in ("step", "seconds")}
    util.write_json(out / "metrics.json", dict(heldout=metrics, best=best["metrics"], best_step=best["step"],
                                               speed=speed, step=st["step"], evals=st["evals"]))
    util.write_png(out / "grid.png", prediction_grid(model, pairs.batch(held_idx[:6], device)))
    util.write_png(out / "loss.png", loss_figure(st["history"], st["evals"]))
    util.write_png(out / "probe.png", probe_figure(st["evals"]))
    export_weights(model, cfg, out / "model.pt")
    if cfg.export:
        export_weights(model, cfg, cfg.export)
        print(f"exported the best weights (step {best['step']}) as float16 to {cfg.export}")
    print(f"wrote {out}/ckpt.pt, best.pt (step {best['step']}), model.pt (float16), config.json, metrics.json, grid.png, loss.png, probe.png")
    print(report(metrics))
    return metrics


@torch.no_grad()
def evaluate(model: O2P2, pairs: Pairs, idx: np.ndarray, device, precision: str = "fp32", batch: int = 64) -> dict:
    """The held-out figures (pixel MSE in [0, 1]) and, where the dataset has M1, the probes.

    mse_I0 = L2(f_render(O), I0), mse_I1 = L2(f_render(O_bar), I1), mse_I1_nophysics = L2(f_render(O), I1),
    mse_I1_copyI0 = L2(I0, I1); the probes are defined in the module docstring."""
    was_training = model.training
    model.eval()
    sums = dict(mse_I0=0.0, mse_I1=0.0, mse_I1_nophysics=0.0, mse_I1_copyI0=0.0)
    ratios, hit_held, hit_all, colour, dxy = [], [], [], [], []
    for i in range(0, len(idx), batch):
        b = pairs.batch(idx[i:i + batch], device, with_S1=pairs.M1 is not None)
        with autocast(device, precision):
            out = model(b["S0"], b["valid"])
            P = model.percept(b["S1"]).float() if "S1" in b else None  # (B, N, D): p_k = f_percept(s1_k)
        I0_hat, I1_hat, n = out["I0_hat"].float(), out["I1_hat"].float(), len(b["S0"])
        sums["mse_I0"] += ((I0_hat - b["I0"]) ** 2).mean().item() * n
        sums["mse_I1"] += ((I1_hat - b["I1"]) ** 2).mean().item() * n
        sums["mse_I1_nophysics"] += ((I0_hat - b["I1"]) ** 2).mean().item() * n
        sums["mse_I1_copyI0"] += ((b["I0"] - b["I1"]) ** 2).mean().item() * n
        if P is None:
            continue
        O, O_bar, M1 = out["O"].float(), out["O_bar"].float(), b["M1"].float()  # (B, N, D), (B, N, D), (B, N, H, W)
        area = M1.sum((-1, -2))  # (B, N) visible pixels of each block in I1
        seen = b["valid"] & (area > 0)  # (B, N): blocks that take part
        r = (O_bar[:, 0] - P[:, 0]).norm(dim=-1) / (O[:, 0] - P[:, 0]).norm(dim=-1)  # ||o_bar_0 - p_0|| / ||o_0 - p_0||
        ratios.append(r[seen[:, 0]])
        if pairs.pos0 is not None:  # how far the held block moved across, I0 -> I1   (B,)
            j = idx[i:i + batch]
            dxy.append(torch.from_numpy(np.linalg.norm(pairs.pos1[j, 0, :2] - pairs.pos0[j, 0, :2], axis=-1))[seen[:, 0].cpu()])
        dist = torch.cdist(O_bar, P).masked_fill(~seen[:, None, :], float("inf"))  # (B, N, N): ||o_bar_k - p_j||
        hit = dist.argmin(-1) == torch.arange(O.shape[1], device=O.device)  # (B, N): nearest p_j is its own
        hit_held.append(hit[:, 0][seen[:, 0]].float())
        hit_all.append(hit[seen].float())
        mean_rgb = lambda I: torch.einsum("bchw,bnhw->bnc", I, M1) / area.clamp(min=1)[..., None]  # (B, N, 3)
        colour.append(((mean_rgb(I1_hat) - mean_rgb(b["I1"])).abs().mean(-1) * 255)[seen])
    model.train(was_training)
    metrics = {k: v / len(idx) for k, v in sums.items()}
    if ratios:
        metrics["probe"] = dict(held_ratio=torch.cat(ratios).median().item(), match_held=torch.cat(hit_held).mean().item(),
                                match_all=torch.cat(hit_all).mean().item(), colour_err=torch.cat(colour).mean().item())
        if dxy:  # the fall probe: straight drops against held blocks that slid, tipped or fell
            r, h, m = torch.cat(ratios).cpu(), torch.cat(hit_held).cpu(), torch.cat(dxy)
            for name, sel in (("straight", m < 0.1), ("moved", m > 0.3)):
                if sel.any():
                    metrics["probe"].update({f"{name}_held_ratio": r[sel].median().item(), f"{name}_match_held": h[sel].mean().item(),
                                             f"{name}_n": float(sel.sum())})
    return metrics


def report(metrics: dict) -> str:
    """The probe line (when there are probes) and the heldout line, which stays last."""
    lines = []
    if "probe" in metrics:
        lines.append("probe " + "  ".join(f"{k} {v:.0f}" if k.endswith("_n") else f"{k} {v:.3f}" for k, v in metrics["probe"].items()))
    lines.append("heldout " + "  ".join(f"{k} {v:.5f}" for k, v in metrics.items() if k != "probe"))
    return "\n".join(lines)


def probe(cfg: TrainConfig) -> dict:
    """--probe CKPT: the probe and heldout lines of any checkpoint on --data's last --heldout pairs."""
    device, precision = setup(cfg)
    model = load_model(cfg.probe, cfg.device)
    pairs = Pairs(cfg.data)
    if pairs.M1 is None:
        pairs.batch([0], device, with_S1=True)  # raises the error that names the fix
    held = np.arange(max(pairs.n - cfg.heldout, 0), pairs.n)
    metrics = evaluate(model, pairs, held, device, precision)
    print(f"{cfg.probe} on the last {len(held)} pairs of {cfg.data}")
    print(report(metrics))
    return metrics


# ----------------------------------------------------------------------------------------------
# What the loop runs with: the data, VGG16's features, the precision, checkpoints
# ----------------------------------------------------------------------------------------------
# -- the data ----------------------------------------------------------------------------------
class Pairs:
    """The dataset as uint8/bool arrays; ``batch(idx)`` gives the model's float tensors."""

    def __init__(self, folder: str, extra: str = ""):
        d = data.load_dataset(folder)
        for name in filter(None, extra.split(",")):  # --extra-data goes first: the held-out pairs stay ``folder``'s last
            e = data.load_dataset(name)
            if ("M1" in e) != ("M1" in d):
                raise UserError(f"{name} and {folder} differ in whether they store M1 masks: regenerate the older one")
            K = max(e["valid"].shape[1], d["valid"].shape[1])  # scenes of the planner's builds hold more blocks
            e, d = data.pad_objects(e, K), data.pad_objects(d, K)
            d = {k: np.concatenate([e[k], d[k]]) for k in d}
        self._keep(d, folder)

    @classmethod
    def from_arrays(cls, d: dict[str, np.ndarray], name: str = "(arrays)") -> "Pairs":
        """Pairs held in memory (padded arrays as ``data.load_dataset`` returns them)."""
        self = cls.__new__(cls)
        self._keep(d, name)
        return self

    def _keep(self, d: dict, folder: str) -> None:
        self.folder = folder
        self.I0, self.I1, self.M0, self.valid = d["I0"], d["I1"], d["M0"], d["valid"]
        self.M1 = d.get("M1")  # the masks of I1: the probes need them
        self.pos0, self.pos1 = d.get("pos0"), d.get("pos1")  # (P, K, 3) poses, where stored: the probe's split
        self.n = len(self.I0)

    def batch(self, idx, device, with_S1: bool = False) -> dict:
        N = max(int(self.valid[idx].sum(1).max()), 1)  # objects of the fullest scene: padding past it is cut
        b = dict(S0=segments(self.I0[idx], self.M0[idx][:, :N]).to(device),  # (B, N, 3, H, W)
                 valid=torch.from_numpy(self.valid[idx][:, :N]).to(device),  # (B, N)
                 I0=images(self.I0[idx]).to(device), I1=images(self.I1[idx]).to(device))  # (B, 3, H, W)
        if with_S1:
            if self.M1 is None:
                raise UserError(f"{self.folder} has no M1 masks (the masks of I1), which the probes need: "
                                f"regenerate it with `python data.py --out {self.folder}`")
            b["S1"] = segments(self.I1[idx], self.M1[idx][:, :N]).to(device)  # (B, N, 3, H, W)
            b["M1"] = torch.from_numpy(self.M1[idx][:, :N]).to(device)  # (B, N, H, W)
        return b


# -- VGG16's features, phi of L_VGG ------------------------------------------------------------
VGG_LAYERS = [(3, 64), (64, 64), "M", (64, 128), (128, 128)]  # conv1_1 .. relu2_2 = features[:9]
IMAGENET_MEAN, IMAGENET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)


class VGGFeatures(nn.Module):
    """VGG16 up to relu2_2 in torchvision's ``features`` layout (keys 0.weight ... 7.bias) and input
    convention (RGB in [0, 1], ImageNet mean/std).  Frozen."""

    def __init__(self, state_dict: dict):
        super().__init__()
        layers = []
        for spec in VGG_LAYERS:
            layers += [nn.MaxPool2d(2)] if spec == "M" else [nn.Conv2d(*spec, 3, padding=1), nn.ReLU()]
        self.features = nn.Sequential(*layers)  # indices 0..8, as in torchvision
        want = {k: v.shape for k, v in self.features.state_dict().items()}
        got = {k: state_dict[k].shape for k in want if k in state_dict}
        if got != want:
            missing = [k for k in want if k not in state_dict]
            wrong = [k for k in got if got[k] != want[k]]
            raise UserError("VGG weights are not torchvision vgg16().features: "
                            + (f"missing {missing[:4]}" if missing else f"wrong shapes at {wrong[:4]}"))
        self.features.load_state_dict({k: state_dict[k].float() for k in want})
        self.features.to(memory_format=torch.channels_last)  # measured ~15% faster here for VGG
        self.requires_grad_(False)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))

    def forward(self, x):
        return self.features(((x - self.mean) / self.std).contiguous(memory_format=torch.channels_last))


def load_vgg(spec: str) -> VGGFeatures | None:
    """``spec``: a weights file, 'download', 'none' or 'auto' (--vgg's help).  A file may hold torchvision's whole vgg16
    state dict (keys ``features.0.weight`` ...) or just its features (``0.weight`` ...).

    >>> load_vgg("none") is None
    True
    """
    if spec in ("", "none"):
        return None
    if spec == "auto":  # torchvision's file in torch's hub cache, else its download, else L2 alone
        cached = Path(torch.hub.get_dir()) / "checkpoints" / VGG_URL.rsplit("/", 1)[1]  # where 'download' writes it
        if cached.exists():
            return load_vgg(str(cached))
        try:
            return load_vgg("download")
        except UserError:
            print(f"--vgg auto: no VGG16 weights in {cached.parent} and no download; L2 alone "
                  f"(pass --vgg PATH for the perceptual loss)")
            return None
    if spec == "download":
        try:
            sd = torch.hub.load_state_dict_from_url(VGG_URL, map_location="cpu", progress=False)
        except Exception as e:
            raise UserError(f"could not download VGG16 weights ({type(e).__name__}); pass --vgg PATH or --vgg none")
    else:
        if not Path(spec).exists():
            raise UserError(f"--vgg {spec}: no such file; pass a torchvision VGG16 weights file, 'download' or 'none'")
        try:
            sd = torch.load(spec, map_location="cpu", weights_only=True)
        except Exception as e:
            raise UserError(f"--vgg {spec} is not a torch weights file ({type(e).__name__}); "
                            f"expected torchvision vgg16 features weights")
    if not isinstance(sd, dict):
        raise UserError(f"--vgg {spec} does not hold a state dict")
    if any(k.startswith("features.") for k in sd):
        sd = {k[len("features."):]: v for k, v in sd.items() if k.startswith("features.")}
    return VGGFeatures(sd)


def vgg_scale(vgg: VGGFeatures | None, I_ref: torch.Tensor) -> float:
    """sigma2 = mean(phi(I_ref)^2), the targets' mean squared feature (1.0 without VGG)."""
    if vgg is None:
        return 1.0
    with torch.no_grad():
        return float((vgg(I_ref).float() ** 2).mean())


# -- precision: bf16 autocast where the hardware runs it fast ----------------------------------
def fast_bf16(device: torch.device) -> tuple[bool, str]:
    """(does this device run bf16 fast?, why).  CPU: AMX or AVX-512 bf16 units; CUDA: Ampere or later."""
    if device.type == "cuda":
        ok = torch.cuda.is_bf16_supported()
        return ok, f"CUDA {torch.cuda.get_device_name(device)} {'supports' if ok else 'lacks'} bf16"
    try:
        flags = Path("/proc/cpuinfo").read_text().split("flags", 2)[1].split("\n")[0].split()
    except (OSError, IndexError):
        flags = []
    units = [f for f in ("amx_bf16", "avx512_bf16") if f in flags]
    return bool(units), f"CPU has {' and '.join(units)}" if units else "CPU lacks AMX/AVX-512 bf16 units"


def choose_precision(asked: str, device: torch.device) -> str:
    """'bf16' or 'fp32' for ``--precision asked``, printing one line that says which and why."""
    if asked not in ("auto", "bf16", "fp32"):
        raise UserError(f"--precision must be auto, bf16 or fp32, not {asked!r}")
    ok, why = fast_bf16(device)
    if asked == "fp32" or (asked == "auto" and not ok):
        print(f"precision fp32 ({why})")
        return "fp32"
    if not ok:  # asked for bf16 where it would be slow or unsupported: fall back, and say so
        print(f"precision fp32: --precision bf16 asked for, but the {why}; falling back to fp32")
        return "fp32"
    print(f"precision bf16 autocast ({why}); weights, Adam state and losses stay fp32")
    return "bf16"


def autocast(device, precision: str):
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16, enabled=precision == "bf16")


def setup(cfg: TrainConfig) -> tuple[torch.device, str]:
    device = torch.device(cfg.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise UserError("--device cuda asked for, but torch sees no CUDA GPU; use --device cpu")
    torch.set_num_threads(cfg.threads)
    return device, choose_precision(cfg.precision, device)


# -- checkpoints: resume, --init, the exported weights -----------------------------------------
def model_config(cfg: TrainConfig) -> dict:
    return {k: getattr(cfg, k) for k in MODEL_FIELDS}


def save_checkpoint(path: Path, model, opt, cfg: TrainConfig, **state) -> None:
    """Atomic: model, optimiser, config and ``state`` (step, seconds, history, sigma2, best ...).
    Entries of ``state`` replace those of the same name (experiments/unet_baseline.py saves its
    U-Net with its own model_config and config)."""
    ck = {"model": model.state_dict(), "opt": opt.state_dict() if opt is not None else None,
          "model_config": model_config(cfg), "config": asdict(cfg), **state}
    util.atomic_write(path, lambda p: torch.save(ck, p))


def resume(path: Path, model, opt, want: dict, st: dict, device) -> dict | None:
    """A run folder's ckpt.pt into ``model`` and ``opt``, its step, seconds, history ... and sigma2
    into ``st``; returns the checkpoint, or None where there is none (a fresh run).  A checkpoint
    whose model_config is not ``want`` is refused."""
    if not path.exists():
        return None
    ck = torch.load(path, map_location=device, weights_only=True)
    if ck["model_config"] != want:
        raise UserError(f"{path} was trained with {ck['model_config']}, not {want}: "
                        f"use another --out, or delete {path} to start afresh")
    model.load_state_dict(ck["model"])
    opt.load_state_dict(ck["opt"])
    st.update({k: ck.get(k, v) for k, v in st.items()}, sigma2=ck["sigma2"])
    return ck


def export_weights(model: O2P2, cfg: TrainConfig, path) -> None:
    """Weights only, float16: the pretrained model plan.py loads."""
    state = dict(model={k: v.half() for k, v in model.state_dict().items()}, model_config=model_config(cfg))
    util.atomic_write(path, lambda p: torch.save(state, p))


def read_weights(path, what: str = "checkpoint") -> dict:
    """The dict saved by save_checkpoint or export_weights, with a clear error for anything else."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"no {what} at {path}: train one with `python train.py --tiny` "
                        f"(runs/tiny/ckpt.pt) or use results/o2p2_medium.pt")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise UserError(f"{path} is not an O2P2 checkpoint (not a torch file: {type(e).__name__}); train one with `python train.py --tiny`")
    if not isinstance(ck, dict) or "model_config" not in ck or "model" not in ck:
        raise UserError(f"{path} is not an O2P2 checkpoint this code can load (no model_config or model)")
    lacking = sorted(set(ck["model_config"]) - set(MODEL_FIELDS))
    if lacking:
        raise UserError(f"{path} was trained with model flags this code lacks ({', '.join(lacking)}): "
                        f"load it with the version of train.py that wrote it, or retrain")
    return ck


def load_model(path, device: str = "cpu") -> O2P2:
    """A trained O2P2 from a checkpoint (ckpt.pt) or exported weights (float16 is fine)."""
    ck = read_weights(path)
    try:
        model = O2P2(TrainConfig(**ck["model_config"]))
        model.load_state_dict({k: v.float() for k, v in ck["model"].items()})
    except Exception as e:
        raise UserError(f"{path} is not an O2P2 checkpoint this code can load ({type(e).__name__}: "
                        f"{str(e).splitlines()[0][:200]})")
    return model.to(device).eval()


def init_from(model: O2P2, cfg: TrainConfig, path: str) -> None:
    """--init: copy exported (or checkpoint) weights into ``model``; the sizes must match."""
    ck = read_weights(path, "weights for --init")
    theirs, ours = ck["model_config"], model_config(cfg)
    if theirs != ours:
        flags = " ".join(f"--{k.replace('_', '-')} {v}" for k, v in theirs.items())
        raise UserError(f"--init {path} has model config {theirs}, this run has {ours}: "
                        f"pass the same sizes ({flags}) or other weights")
    model.load_state_dict({k: v.float() for k, v in ck["model"].items()})


# ----------------------------------------------------------------------------------------------
# Figures: grid.png, loss.png, probe.png
# ----------------------------------------------------------------------------------------------
def to_uint8(x: torch.Tensor) -> np.ndarray:
    """(3, H, W) float in [0, 1] -> (H, W, 3) uint8."""
    return (x.clamp(0, 1).permute(1, 2, 0).cpu().numpy() * 255).round().astype(np.uint8)


def heat_uint8(h: torch.Tensor) -> np.ndarray:
    """(1, H, W) heatmap -> grey (H, W, 3), dark = low = near."""
    h = h[0].cpu().numpy()
    h = (h - h.min()) / max(h.max() - h.min(), 1e-6)
    return np.repeat((h[..., None] * 255).astype(np.uint8), 3, -1)


def prediction_grid(model: O2P2, b: dict, n: int = 6) -> np.ndarray:
    """Columns: I0 | I0_hat | I1 | I1_hat | no-physics render | per-object heatmaps (of I1_hat)."""
    with torch.no_grad():
        out = model(b["S0"][:n], b["valid"][:n])
    rows = []
    for i in range(min(n, len(b["S0"]))):
        row = [to_uint8(b["I0"][i]), to_uint8(out["I0_hat"][i]), to_uint8(b["I1"][i]), to_uint8(out["I1_hat"][i]),
               to_uint8(out["I0_hat"][i])]  # the no-physics render of I1 is f_render(O) = I0_hat
        row += [heat_uint8(out["H1"][i, k]) for k in range(int(b["valid"][i].sum()))]
        rows.append(row)
    return util.image_grid(rows)


def loss_figure(history: list, evals: list) -> np.ndarray:
    """Training L_percept (blue) and L_physics (red), held-out mse_I0 (green) and mse_I1 (purple)."""
    xs = [h["step"] for h in history]
    ex = [e["step"] for e in evals]
    return util.line_plot({"L_percept": (xs, [h["L_percept"] for h in history]),
                      "L_physics": (xs, [h["L_physics"] for h in history]),
                      "mse_I0": (ex, [e["mse_I0"] for e in evals]), "mse_I1": (ex, [e["mse_I1"] for e in evals])})


def probe_figure(evals: list) -> np.ndarray:
    """The probes over training: held_ratio (blue), match_held (red), match_all (green), linear y.

    >>> probe_figure([dict(step=1, probe=dict(held_ratio=1.0, match_held=0.5, match_all=0.6))]).shape
    (240, 480, 3)
    """
    ev = [e for e in evals if "probe" in e]
    xs = [e["step"] for e in ev]
    return util.line_plot({k: (xs, [e["probe"][k] for e in ev]) for k in ("held_ratio", "match_held", "match_all")}, log=False)


def main(argv=None):
    cfg = util.cli(TrainConfig, PRESETS, argv, description=__doc__.split("\n")[0])
    if cfg.probe:
        probe(cfg)
    else:
        train(cfg)


if __name__ == "__main__":
    util.main_guard(main)
