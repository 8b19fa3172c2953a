"""train.py -- learning object representations, Section 2.4: perception, physics and rendering
trained jointly on predicting I1 from the segments of I0.

    python train.py --tiny       # makes data/tiny if missing, trains ~4 min on 2 cores, runs/tiny/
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

so one backward pass of ``L_percept + L_physics`` gives each module exactly its own loss.

Held-out figures printed last: mse_I0 = L2(f_render(O), I0); mse_I1 = L2(f_render(O_bar), I1);
mse_I1_nophysics = L2(f_render(O), I1) (O_bar = O); mse_I1_copyI0 = L2(I0, I1).

Letters: B scenes in a batch, N = K = 5 objects (padded), D object size, H = W = 64.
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
from data import UserError
from perceive import Perception, images, segments
from physics import Physics
from render import Renderer

DEFAULT_VGG = str(Path(__file__).resolve().parent.parent / "shared/vgg/vgg16_imagenet_features_relu3_3.pth")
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
    D: int = 256
    "object vector size"
    percept_width: int = 32
    "perception channels are {1, 2, 4, 8} x this (paper: 32 -> 32, 64, 128, 256)"
    physics_hidden: int = 512
    "hidden size of f_trans and f_interact (paper 512)"
    render_width: int = 32
    "decoder channels are {4, 2, 1} x this (paper: 32 -> 128, 64, 32)"
    batch: int = 32
    "pairs per step"
    lr: float = 1e-3
    "Adam learning rate (paper 1e-3)"
    steps: int = 20000
    "training steps (stops earlier at --minutes)"
    minutes: float = 0.0
    "wall-clock budget; 0 = none.  The run saves and evaluates when it is used up"
    vgg: str = "auto"
    "VGG16 weights file (torchvision layout), 'download' (torch.hub), 'none' (L2 only) or 'auto' (../shared/vgg, else download, else none)"
    vgg_weight: float = 2e-7
    "weight of L_VGG beside L2 (paper: 1; these Caffe-scale features are ~255x torchvision's, see README)"
    vgg_batch: int = 8
    "pairs per step that L_VGG is computed on (paper: all; VGG costs ~3x the model on 2 cores)"
    seed: int = 0
    "seeds python, numpy, torch and the tiny dataset"
    device: str = "cpu"
    "cpu or cuda (cuda when asked and present)"
    threads: int = 2
    "torch CPU threads (one per core; more threads contend)"
    save_every: float = 120.0
    "seconds between checkpoints"
    export: str = ""
    "also write float16 weights here at the end (what plan.py loads)"
    make_data: bool = False
    "generate --data (tiny preset) when it is missing"
    bench: int = 0
    "instead of training: time this many steps with and without the VGG loss, print pairs/s"


PRESETS = {
    "tiny": dict(data="data/tiny", out="runs/tiny", heldout=64, D=64, percept_width=8, physics_hidden=128, vgg_batch=4,
                 render_width=8, batch=16, steps=1500, minutes=4.0, make_data=True),
    "paper": dict(data="data/train", out="runs/paper", heldout=500, steps=200000, minutes=90.0,
                  export="results/o2p2_pretrained.pt"),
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

    def forward(self, S0: torch.Tensor, valid: torch.Tensor) -> dict:
        O = self.percept(S0)  # (B, N, D) = f_percept(S0)
        O_bar = self.physics(O.detach(), valid)  # (B, N, D) = f_physics(O); no L_physics gradient into f_percept
        I0_hat, A0, H0 = self.render(O, valid)  # f_render(O)
        I1_hat, A1, H1 = self.render(O_bar, valid)  # f_render(O_bar)
        return dict(O=O, O_bar=O_bar, I0_hat=I0_hat, I1_hat=I1_hat, A0=A0, H0=H0, A1=A1, H1=H1)


def model_config(cfg: TrainConfig) -> dict:
    return {k: getattr(cfg, k) for k in MODEL_FIELDS}


def load_model(path, device: str = "cpu") -> O2P2:
    """A trained O2P2 from a checkpoint (ckpt.pt) or exported weights (float16 is fine)."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"no checkpoint at {path}: train one with `python train.py --tiny` "
                        f"(runs/tiny/ckpt.pt) or use results/o2p2_pretrained.pt")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
        cfg = TrainConfig(**ck["model_config"])
        model = O2P2(cfg)
        model.load_state_dict({k: v.float() for k, v in ck["model"].items()})
    except Exception as e:
        raise UserError(f"{path} is not an O2P2 checkpoint this code can load ({type(e).__name__}: "
                        f"{str(e).splitlines()[0][:200]})")
    return model.to(device).eval()


# ----------------------------------------------------------------------------------------------
# The perceptual loss: ImageNet VGG16 features
# ----------------------------------------------------------------------------------------------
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
    """``spec``: a weights file, 'download' or 'none'.  A file may hold torchvision's whole vgg16
    state dict (keys ``features.0.weight`` ...) or just its features (``0.weight`` ...).

    >>> load_vgg("none") is None
    True
    """
    if spec in ("", "none"):
        return None
    if spec == "auto":  # the workplace copy, else torchvision's download, else L2 alone
        if Path(DEFAULT_VGG).exists():
            return load_vgg(DEFAULT_VGG)
        try:
            return load_vgg("download")
        except UserError:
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


def image_losses(I_hat, I, vgg: VGGFeatures | None, vgg_weight: float, vgg_batch: int = 0):
    """L2(I_hat, I) and L_VGG(I_hat, I) (0 without weights); images (B, 3, H, W) in [0, 1].
    L_VGG is taken on the first ``vgg_batch`` images only (0 = all): an unbiased estimate of the
    batch mean, since batches are drawn at random."""
    l2 = ((I_hat - I) ** 2).mean()
    if vgg is None:
        return l2, torch.zeros((), device=I.device)
    n = vgg_batch or len(I)
    with torch.no_grad():
        f_true = vgg(I[:n])  # targets need no graph
    return l2, vgg_weight * ((vgg(I_hat[:n]) - f_true) ** 2).mean()


# ----------------------------------------------------------------------------------------------
# Data
# ----------------------------------------------------------------------------------------------
class Pairs:
    """The dataset as uint8/bool arrays; ``batch(idx)`` gives the model's float tensors."""

    def __init__(self, folder: str):
        d = data.load_dataset(folder)
        self.I0, self.I1, self.M0, self.valid = d["I0"], d["I1"], d["M0"], d["valid"]
        self.n = len(self.I0)

    def batch(self, idx, device) -> dict:
        S0 = segments(self.I0[idx], self.M0[idx]).to(device)  # (B, N, 3, H, W)
        return dict(S0=S0, valid=torch.from_numpy(self.valid[idx]).to(device),
                    I0=images(self.I0[idx]).to(device), I1=images(self.I1[idx]).to(device))  # (B, 3, H, W)


# ----------------------------------------------------------------------------------------------
# Figures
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
    return data.image_grid(rows)


def line_plot(series: dict[str, list[float]], w: int = 480, h: int = 240, log: bool = True) -> np.ndarray:
    """A minimal line plot (numpy only): each series a coloured polyline on a white canvas,
    log-scaled y.  No axes text; the caption goes in the README."""
    img = np.full((h, w, 3), 255, np.uint8)
    colours = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189)]
    vals = [np.log10(np.maximum(v, 1e-8)) if log else np.asarray(v) for v in series.values() if len(v)]
    if not vals:
        return img
    lo, hi = min(v.min() for v in vals), max(v.max() for v in vals)
    for y in np.linspace(0, h - 1, 5).astype(int):
        img[y, :] = 230
    for v, c in zip(vals, colours):
        xs = np.linspace(0, w - 1, len(v))
        ys = (h - 1) - (v - lo) / max(hi - lo, 1e-9) * (h - 1)
        for x0, y0, x1, y1 in zip(xs[:-1], ys[:-1], xs[1:], ys[1:]):
            for t in np.linspace(0, 1, int(max(abs(x1 - x0), abs(y1 - y0))) + 2):
                img[int(round(y0 + t * (y1 - y0))), int(round(x0 + t * (x1 - x0)))] = c
    return img


# ----------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------
@torch.no_grad()
def evaluate(model: O2P2, pairs: Pairs, idx: np.ndarray, device, batch: int = 64) -> dict:
    """The held-out figures: mse_I0, mse_I1, mse_I1_nophysics, mse_I1_copyI0 (pixel MSE in [0, 1])."""
    model.eval()
    sums = dict(mse_I0=0.0, mse_I1=0.0, mse_I1_nophysics=0.0, mse_I1_copyI0=0.0)
    for i in range(0, len(idx), batch):
        b = pairs.batch(idx[i:i + batch], device)
        out = model(b["S0"], b["valid"])
        n = len(b["S0"])
        sums["mse_I0"] += ((out["I0_hat"] - b["I0"]) ** 2).mean().item() * n
        sums["mse_I1"] += ((out["I1_hat"] - b["I1"]) ** 2).mean().item() * n
        sums["mse_I1_nophysics"] += ((out["I0_hat"] - b["I1"]) ** 2).mean().item() * n
        sums["mse_I1_copyI0"] += ((b["I0"] - b["I1"]) ** 2).mean().item() * n
    model.train()
    return {k: v / len(idx) for k, v in sums.items()}


def save_checkpoint(path: Path, model, opt, step: int, cfg: TrainConfig, history: list) -> None:
    state = dict(model=model.state_dict(), opt=opt.state_dict(), step=step, model_config=model_config(cfg),
                 config=asdict(cfg), history=history)
    data.atomic_write(path, lambda p: torch.save(state, p))


def export_weights(model: O2P2, cfg: TrainConfig, path) -> None:
    """Weights only, float16: the pretrained model plan.py loads."""
    state = dict(model={k: v.half() for k, v in model.state_dict().items()}, model_config=model_config(cfg))
    data.atomic_write(path, lambda p: torch.save(state, p))


def train(cfg: TrainConfig) -> dict:
    if cfg.steps <= 0 or cfg.batch <= 0 or cfg.heldout <= 0 or cfg.lr <= 0:
        raise UserError("--steps, --batch, --heldout and --lr must be positive")
    device = torch.device(cfg.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise UserError("--device cuda asked for, but torch sees no CUDA GPU; use --device cpu")
    torch.set_num_threads(cfg.threads)
    rng = data.seed_everything(cfg.seed)
    out = Path(cfg.out)
    ckpt_path = out / "ckpt.pt"

    vgg = load_vgg(cfg.vgg)
    if vgg is None:
        print(f"no VGG weights (--vgg {cfg.vgg}): training on L2 alone, without the perceptual loss")
    else:
        vgg = vgg.to(device)
    if not (Path(cfg.data) / "config.json").exists() and cfg.make_data:
        print(f"no dataset at {cfg.data}: generating it (data.py --tiny)")
        data.generate(data.DataConfig(**{**data.DATA_PRESETS["tiny"], "out": cfg.data, "seed": cfg.seed}))
    pairs = Pairs(cfg.data)
    if pairs.n <= cfg.heldout:
        raise UserError(f"{cfg.data} has {pairs.n} pairs, not more than --heldout {cfg.heldout}")
    train_idx, held_idx = np.arange(pairs.n - cfg.heldout), np.arange(pairs.n - cfg.heldout, pairs.n)

    model = O2P2(cfg).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    step, history = 0, []
    if ckpt_path.exists():
        ck = torch.load(ckpt_path, map_location=device, weights_only=True)
        if ck["model_config"] != model_config(cfg):
            raise UserError(f"{ckpt_path} was trained with {ck['model_config']}, not {model_config(cfg)}: "
                            f"use another --out, or delete {ckpt_path} to start afresh")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        for group in opt.param_groups:  # --lr of this command wins over the saved one (to anneal a run)
            group["lr"] = cfg.lr
        step, history = ck["step"], ck["history"]
        rng = np.random.default_rng([cfg.seed, step])  # a resumed run draws new batches
        print(f"resuming {ckpt_path} at step {step}")
    data.write_json(out / "config.json", asdict(cfg))
    n_params = sum(p.numel() for p in model.parameters())
    print(f"training on {len(train_idx)} pairs ({len(held_idx)} held out), {n_params:,} parameters, "
          f"device {device}, VGG {'relu2_2' if vgg is not None else 'off'}")

    budget = cfg.minutes * 60 if cfg.minutes > 0 else math.inf
    prog = data.Progress(cfg.steps, start=step, unit="steps", every=5.0, budget_s=budget)
    t_start, t_saved, t_vgg, n_img = time.time(), time.time(), 0.0, 0
    avg = {}
    with open(out / "metrics.jsonl", "a") as log:
        while step < cfg.steps and time.time() - t_start < budget:
            b = pairs.batch(rng.choice(train_idx, cfg.batch), device)
            res = model(b["S0"], b["valid"])
            tv = time.time()
            l2_0, vgg_0 = image_losses(res["I0_hat"], b["I0"], vgg, cfg.vgg_weight, cfg.vgg_batch)
            l2_1, vgg_1 = image_losses(res["I1_hat"], b["I1"], vgg, cfg.vgg_weight, cfg.vgg_batch)
            t_vgg += (time.time() - tv) if vgg is not None else 0.0
            L_percept = l2_0 + vgg_0  # L2(I0_hat, I0) + L_VGG(I0_hat, I0)
            L_physics = l2_1 + vgg_1  # L2(I1_hat, I1) + L_VGG(I1_hat, I1)
            loss = L_percept + L_physics  # = L_render; the detach in O2P2.forward routes each part
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            n_img += cfg.batch
            for k, v in dict(L_percept=L_percept, L_physics=L_physics, l2_I0=l2_0, l2_I1=l2_1).items():
                avg[k] = 0.98 * avg.get(k, v.item()) + 0.02 * v.item()
            if step % 25 == 0:
                history.append(dict(step=step, **{k: round(v, 6) for k, v in avg.items()}))
                log.write(json.dumps(history[-1]) + "\n")
                log.flush()
            prog.update(step, **avg)
            if time.time() - t_saved > cfg.save_every:
                save_checkpoint(ckpt_path, model, opt, step, cfg, history)
                t_saved = time.time()
    dt = time.time() - t_start
    save_checkpoint(ckpt_path, model, opt, step, cfg, history)
    speed = dict(images_per_s=n_img / max(dt, 1e-9), vgg_share=t_vgg / max(dt, 1e-9), seconds=dt, steps=step)
    print(f"trained to step {step} in {data.fmt_time(dt)}: {speed['images_per_s']:.1f} pairs/s, "
          f"VGG loss {100 * speed['vgg_share']:.0f}% of the time (forward only; its backward is in the rest)")
    metrics = evaluate(model, pairs, held_idx, device)
    data.write_json(out / "metrics.json", dict(heldout=metrics, speed=speed, step=step))
    data.write_png(out / "grid.png", prediction_grid(model, pairs.batch(held_idx[:6], device)))
    data.write_png(out / "loss.png", line_plot({k: [h[k] for h in history] for k in ("L_percept", "L_physics")}))
    if cfg.export:
        export_weights(model, cfg, cfg.export)
        print(f"exported float16 weights to {cfg.export}")
    print(f"wrote {out}/ckpt.pt, config.json, metrics.json, grid.png, loss.png")
    print("heldout " + "  ".join(f"{k} {v:.5f}" for k, v in metrics.items()))
    return metrics


def bench(cfg: TrainConfig) -> None:
    """Training speed at this config on random inputs: pairs/s with and without L_VGG."""
    torch.set_num_threads(cfg.threads)
    device = torch.device(cfg.device)
    model, vgg = O2P2(cfg).to(device), load_vgg(cfg.vgg)
    vgg = vgg.to(device) if vgg is not None else None
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    B = cfg.batch
    S0, valid = torch.rand(B, data.K, 3, 64, 64, device=device), torch.ones(B, data.K, dtype=torch.bool, device=device)
    I0, I1 = torch.rand(B, 3, 64, 64, device=device), torch.rand(B, 3, 64, 64, device=device)
    times = {}
    for name, v in [("without VGG", None), ("with VGG", vgg)] if vgg is not None else [("without VGG", None)]:
        for i in range(cfg.bench + 2):  # two warm-up steps
            if i == 2:
                t0 = time.time()
            out = model(S0, valid)
            loss = sum(sum(image_losses(out[k], I, v, cfg.vgg_weight, cfg.vgg_batch)) for k, I in (("I0_hat", I0), ("I1_hat", I1)))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        times[name] = (time.time() - t0) / cfg.bench
        print(f"bench {name:12s} batch {B}  {times[name]:.3f} s/step  {B / times[name]:.1f} pairs/s  "
              f"threads {cfg.threads}  device {device}")
    if len(times) == 2:
        print(f"bench VGG share of a step {100 * (1 - times['without VGG'] / times['with VGG']):.0f}%")


def main(argv=None):
    cfg = data.cli(TrainConfig, PRESETS, argv, description=__doc__.split("\n")[0])
    bench(cfg) if cfg.bench else train(cfg)


if __name__ == "__main__":
    data.main_guard(main)
