"""experiments/bench_train.py -- how fast one training step of train.py runs (Sec. 2.4's losses).

    python -m experiments.bench_train              # medium sizes (train.py's default), 5 timed steps
    python -m experiments.bench_train --paper      # the appendix sizes

It times ``train.train_step`` on random inputs (4 of 5 objects valid, L_VGG as training uses it):
first the fp32 path, then the fast path (bf16 autocast where the hardware runs it fast), and
then the bf16 matmul rate of the machine.  The last line is

    bench fp32 A s/step  fast B s/step  speedup S  matmul_bf16 P GFLOP/s

Measured figures and what each speed change gave are in results/NOTES.md.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import torch

import data
import util
import train


@dataclass
class BenchConfig:
    """Time training steps of train.py's model."""
    steps: int = 5
    "timed steps per path (after two warm-up steps)"
    D: int = 128
    "object vector size (train.py's default)"
    percept_width: int = 16
    "perception width (train.py's default)"
    physics_hidden: int = 256
    "physics hidden size (train.py's default)"
    render_width: int = 16
    "decoder width (train.py's default)"
    batch: int = 32
    "pairs per step"
    vgg: str = "auto"
    "VGG16 weights as train.py's --vgg (auto, a file, download or none)"
    vgg_batch: int = 8
    "pairs per step that L_VGG is computed on; 0 = all"
    precision: str = "auto"
    "the fast path's precision: auto, bf16 or fp32"
    threads: int = 2
    "torch CPU threads"
    device: str = "cpu"
    "cpu or cuda"
    matmul: int = 4096
    "side of the bf16 matmul timed last (0 = skip)"
    seed: int = 0
    "seeds torch"


PRESETS = {"tiny": dict(steps=1, D=16, percept_width=2, physics_hidden=16, render_width=2, batch=4, vgg="none", matmul=256),
           "paper": dict(D=256, percept_width=32, physics_hidden=512, render_width=32, vgg_batch=0)}


def bench(cfg: BenchConfig) -> dict:
    if cfg.steps <= 0 or cfg.batch <= 0:
        raise util.UserError("--steps and --batch must be positive")
    tcfg = train.TrainConfig(D=cfg.D, percept_width=cfg.percept_width, physics_hidden=cfg.physics_hidden,
                             render_width=cfg.render_width, batch=cfg.batch, vgg_batch=cfg.vgg_batch,
                             precision=cfg.precision, threads=cfg.threads, device=cfg.device, seed=cfg.seed)
    device, precision = train.setup(tcfg)
    vgg = train.load_vgg(cfg.vgg)
    vgg = vgg.to(device) if vgg is not None else None
    B = cfg.batch
    valid = torch.ones(B, data.K, dtype=torch.bool, device=device)
    valid[:, -1] = False  # 4 of 5 objects real
    b = dict(S0=torch.rand(B, data.K, 3, 64, 64, device=device), valid=valid,
             I0=torch.rand(B, 3, 64, 64, device=device), I1=torch.rand(B, 3, 64, 64, device=device))
    times, vgg_pairs = {}, "off" if vgg is None else f"on {cfg.vgg_batch or 'all'} pairs"
    for name, prec in [("fp32", "fp32"), ("fast", precision)]:
        torch.manual_seed(cfg.seed)
        model = train.O2P2(tcfg).to(device)
        opt = torch.optim.Adam(model.parameters(), lr=tcfg.lr)
        for i in range(cfg.steps + 2):  # two warm-up steps
            if i == 2:
                t0 = time.time()
            train.train_step(model, opt, b, vgg, 1.0, tcfg, device, prec)
        times[name] = (time.time() - t0) / cfg.steps
        print(f"bench {name:5s} ({prec})  batch {B}  {times[name]:.3f} s/step  {B / times[name]:.1f} pairs/s  "
              f"threads {cfg.threads}  device {device}  VGG {vgg_pairs}")
    gflops = 0.0
    if cfg.matmul:
        a = torch.randn(cfg.matmul, cfg.matmul, device=device, dtype=torch.bfloat16)
        a @ a
        t0, reps = time.time(), 5
        for _ in range(reps):
            a @ a
        gflops = 2 * cfg.matmul ** 3 * reps / (time.time() - t0) / 1e9
    speedup = times["fp32"] / times["fast"]
    print(f"bench fp32 {times['fp32']:.3f} s/step  fast {times['fast']:.3f} s/step  "
          f"speedup {speedup:.2f}  matmul_bf16 {gflops:.0f} GFLOP/s")
    return dict(fp32=times["fp32"], fast=times["fast"], speedup=speedup, matmul_bf16=gflops, precision=precision)


def main(argv=None):
    bench(util.cli(BenchConfig, PRESETS, argv, description=__doc__.split("\n")[0]))


if __name__ == "__main__":
    util.main_guard(main)
