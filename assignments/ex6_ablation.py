"""Exercise 6 -- what does the physics module buy?  Open-ended (Sec. 2.4; the questions are in
assignments/README.md).

    python -m assignments.ex6_ablation                    # physics vs nophysics, 3.5 min each: ~8.5 min on 2 cores
    python -m assignments.ex6_ablation --variants nophysics --minutes 1                   # one variant, ~1.5 min
    python -m assignments.ex6_ablation --steps 600 --minutes 0                            # equal steps, not equal time

Trains the ``--tiny`` model of train.py once per variant (same data, seed and initial weights), each
under its own time budget, then prints one table of the held-out numbers and the probes (train.py's
docstring defines them) and writes it to OUT/table.md.  A finished variant is not retrained: its
run folder is resumed, which only re-evaluates it.  Variants (add your own to VARIANTS):

    physics    the model as the paper trains it (train.O2P2)
    nophysics  f_physics is the identity, O_bar = O: I1_hat = f_render(O), as plan.py's "nophysics"

Your own change goes in as another subclass of train.O2P2 and an entry of VARIANTS (for instance,
after exercise 3: a forward that lets L_physics train f_percept too).

The variants are subclasses of train.O2P2 put in place for the run; train.py itself is unchanged.
Runtime on 2 cores: data/tiny (1024 pairs) is generated first if missing, ~30 s; then per variant
the budget (--minutes) plus ~15 s of start-up, held-out evaluations and figures.
"""
from __future__ import annotations

import argparse
import json
from contextlib import contextmanager
from dataclasses import fields
from pathlib import Path

import torch
from torch import nn

import util
import train


class Identity(nn.Module):
    """f_physics(O) = O: the "no physics" baseline.  Padded objects are unchanged too."""

    def forward(self, O: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        return O

    def first(self, O: torch.Tensor) -> torch.Tensor:
        return O[:, 0]


class NoPhysics(train.O2P2):
    """O_bar = O.  The physics MLPs are built (so the other modules get the same initial weights as
    in the physics run) and then dropped."""

    def __init__(self, cfg: train.TrainConfig):
        super().__init__(cfg)
        self.physics = Identity()


VARIANTS = {"physics": train.O2P2, "nophysics": NoPhysics}  # name -> a train.O2P2 (sub)class
ABOUT = {"physics": "the model as the paper trains it", "nophysics": "f_physics is the identity, O_bar = O"}
COLUMNS = ("mse_I0", "mse_I1", "mse_I1_nophysics", "mse_I1_copyI0")
PROBES = ("held_ratio", "match_held", "match_all", "colour_err")


@contextmanager
def model_class(cls):
    """train.train builds ``train.O2P2(cfg)``: make that ``cls`` for the run."""
    old = train.O2P2
    train.O2P2 = cls
    try:
        yield
    finally:
        train.O2P2 = old


def config(name: str, a: argparse.Namespace) -> train.TrainConfig:
    """The --tiny preset of train.py, with this script's flags on top."""
    cfg = {f.name: f.default for f in fields(train.TrainConfig)}
    cfg.update(train.PRESETS["tiny"])
    cfg.update(data=a.data, out=str(Path(a.out) / name), minutes=a.minutes, seed=a.seed, vgg=a.vgg,
               heldout=a.heldout, threads=a.threads)
    if a.steps:
        cfg["steps"] = a.steps
    return train.TrainConfig(**cfg)


def table(rows: dict[str, dict]) -> str:
    """A markdown table: one row per variant, the held-out figures then the probes."""
    head = ["variant", "steps", *COLUMNS, *PROBES]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in rows.items():
        m, p = r["metrics"], r["metrics"].get("probe", {})
        cells = [name, str(r["steps"])] + [f"{m[k]:.5f}" for k in COLUMNS] + [f"{p[k]:.3f}" if k in p else "-" for k in PROBES]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> str:
    p = argparse.ArgumentParser(prog="python -m assignments.ex6_ablation",
                                description="Exercise 6: train --tiny with and without physics, print the table.")
    p.add_argument("--variants", default="physics,nophysics", help=f"comma-separated, of {', '.join(VARIANTS)}")
    p.add_argument("--minutes", type=float, default=3.5, help="training budget per variant (0 = none: use --steps)")
    p.add_argument("--steps", type=int, default=0, help=f"step cap per variant (0 = the tiny preset's {train.PRESETS['tiny']['steps']})")
    p.add_argument("--data", default="data/tiny", help="dataset folder (made with the tiny preset if missing)")
    p.add_argument("--heldout", type=int, default=64, help="last pairs of the dataset held out")
    p.add_argument("--out", default="runs/ex6", help="one run folder per variant under here, and table.md")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--vgg", default="auto", help="as train.py --vgg ('none' trains on L2 alone)")
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(argv)
    names = [v for v in a.variants.split(",") if v]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown or not names:
        raise util.UserError(f"unknown variant(s) {unknown}: choose from {', '.join(VARIANTS)}")
    if a.minutes <= 0 and not a.steps:
        raise util.UserError("give a budget: --minutes > 0 or --steps > 0")
    rows = {}
    for name in names:
        cfg = config(name, a)
        print(f"== variant {name}: {ABOUT.get(name, VARIANTS[name].__name__)}")
        with model_class(VARIANTS[name]):
            metrics = train.train(cfg)
        steps = json.loads((Path(cfg.out) / "metrics.json").read_text())["step"]
        rows[name] = dict(metrics=metrics, steps=steps)
    out = table(rows)
    util.atomic_write(Path(a.out) / "table.md", lambda path: Path(path).write_text(out + "\n"))
    print(f"\n{out}\n\nwrote {Path(a.out) / 'table.md'}; the questions are in assignments/README.md")
    return out


if __name__ == "__main__":
    util.main_guard(main)
