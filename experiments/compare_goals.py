"""experiments/compare_goals.py -- is our block world the authors' world?  Re-render every public goal
tower of O2P2 (Janner et al., ICLR 2019, Sec. 3.1) from its json state in data.py's scene and compare
with the authors' png and masks.

    python -m experiments.compare_goals --goals goals     # one line per set, then `goals 240  mask_iou ..  pixel_mae ..`

The picture (original | ours, the first two goals of each set) and a json of the numbers go to
--figure (default runs/compare_goals/compare_goals.png); ``--figure results/compare_goals.png``
refreshes the committed one.  The measured numbers are in the README (section 1).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

import util
from data import SHAPES, World, goal_sets, load_goals
from util import image_grid, write_png


@dataclass
class CompareConfig:
    """Re-render the public goal towers and compare with the authors' images and masks."""
    goals: str = "goals"
    "a folder of goal sets (goals.json, <id>.png, masks.npz each), or one set"
    figure: str = "runs/compare_goals/compare_goals.png"
    "where the original | ours picture goes, its json beside it ('' = none)"
    shadows: bool = True
    "shadow maps on, as in the goal images"


def compare_goals(folder, figure: str, shadows: bool = True) -> tuple[float, float]:
    """Re-render every goal from its json state and compare with its png and masks."""
    ious, maes, rows, n, per_set = [], [], [], 0, {}
    for set_dir in goal_sets(folder):
        goals = load_goals(set_dir)
        cap = {s: max(sum(b.shape == s for b in g["blocks"]) for g in goals) for s in SHAPES}
        world = World(cap, shadows=shadows)
        s_iou, s_mae = [], []
        for g in goals:
            world.reset(g["blocks"])
            img, m = world.render(), world.masks()
            if g["image"] is not None:
                s_mae.append(np.abs(img.astype(float) - g["image"]).mean())
            if g["masks"] is not None:
                inter = (m & g["masks"]).sum((1, 2))
                union = (m | g["masks"]).sum((1, 2))
                s_iou.extend((inter / np.maximum(union, 1))[union > 0])
            if len(rows) < 12 and any(g is h for h in goals[:2]):  # the first two goals of each set
                rows.append([g["image"] if g["image"] is not None else img * 0, img])
        world.close()
        n += len(goals)
        ious += s_iou
        maes += s_mae
        per_set[set_dir.name] = dict(goals=len(goals), mask_iou=float(np.mean(s_iou)), pixel_mae=float(np.mean(s_mae)))
        print(f"set {set_dir.name:26s} goals {len(goals):3d}  mask_iou {np.mean(s_iou):.4f}  pixel_mae {np.mean(s_mae):.3f}")
    if figure:
        pairs = [np.concatenate(r, 1) for r in rows]
        write_png(figure, image_grid([pairs[i:i + 3] for i in range(0, len(pairs), 3)]))
        util.write_json(Path(figure).with_suffix(".json"), dict(folder=str(folder), shadows=shadows, sets=per_set,
                        goals=n, mask_iou=float(np.mean(ious)), pixel_mae=float(np.mean(maes))))
        print(f"wrote {figure} (original | ours)")
    print(f"goals {n}  mask_iou {np.mean(ious):.4f}  pixel_mae {np.mean(maes):.3f}")
    return float(np.mean(ious)), float(np.mean(maes))


def main(argv=None):
    cfg = util.cli(CompareConfig, {}, argv, description=__doc__.split("\n")[0])
    compare_goals(cfg.goals, cfg.figure, cfg.shadows)


if __name__ == "__main__":
    util.main_guard(main)
