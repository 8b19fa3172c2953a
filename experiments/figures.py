"""experiments/figures.py -- Figs. 6-9 of O2P2 (Janner et al., ICLR 2019, Secs. 3.2-3.3), drawn with
plan.py's planner and the trained model (numpy only).

    python -m experiments.figures                 # Figs. 6-9 -> runs/figures/fig*.png

fig6_trajectory.png (per step: scores of the first CEM iteration over x and z | chosen block |
predicted outcome f_render(O_bar) | MuJoCo result), fig7_heatmaps.png and fig8_occluded.png (goal |
scores of the first action over x and z, ours | no physics; Fig. 8 on the goal whose bottom block
is most hidden), fig9a_tallest.png and fig9b_stabilise.png.  ``--out results`` refreshes the
committed figures.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

import data
import util
import plan
import train
from data import Block, World, scene_world
from util import UserError
from experiments import common
from perceive import segments as to_segments
from observe import SegmentRenderer
from plan import (A_X, A_Z, Episode, Learned, PlanConfig, action_block, action_dist, action_ranges, block_error, cem,
                  frame, goal_views, score_build)


@dataclass
class FiguresConfig(plan.PlanConfig):
    """Draw Figs. 6-9 with the trained model."""
    out: str = "runs/figures"
    "folder for the PNGs (and figures_config.json); --out results refreshes the committed figures"
    figure_goals: str = "goals"
    "folder holding the pyramid and air-cube sets"


# ----------------------------------------------------------------------------------------------
# For the figures: a colour map and a score heatmap
# ----------------------------------------------------------------------------------------------
_CMAP = np.array([(0, 0, 4), (40, 11, 84), (101, 21, 110), (159, 42, 99), (212, 72, 66), (245, 125, 21),
                  (250, 193, 39), (252, 255, 164)], float)  # inferno-like, low -> high


def colourize(v: np.ndarray) -> np.ndarray:
    """Values in [0, 1] (nan = no data, grey) -> uint8 colours."""
    x = np.clip(np.nan_to_num(v, nan=0.0), 0, 1) * (len(_CMAP) - 1)
    i = np.minimum(x.astype(int), len(_CMAP) - 2)
    c = _CMAP[i] + (x - i)[..., None] * (_CMAP[i + 1] - _CMAP[i])
    c[np.isnan(v)] = 128
    return c.round().astype(np.uint8)


def heatmap(x: np.ndarray, z: np.ndarray, score: np.ndarray, x_range, z_range, bins=None, size: int = 64,
            mark=None) -> np.ndarray:
    """Scores of samples binned on an (x, z) grid (best score per bin), x to the right, z up, as a
    (size, size, 3) colour image (bright = high score); empty bins are grey.  ``bins`` defaults to
    about two samples a bin; ``mark`` = (x, z) draws a white square there (the chosen action).

    >>> heatmap(np.array([0.0, 1.0]), np.array([0.0, 1.0]), np.array([1.0, 2.0]), (0, 1), (0, 1)).shape
    (64, 64, 3)
    """
    if bins is None:
        nx = int(np.clip(np.sqrt(len(x) / 2), 4, 32))
        bins = (nx, max(int(nx * 0.9), 4))
    nx, nz = bins
    fx = lambda v: np.clip(((v - x_range[0]) / (x_range[1] - x_range[0]) * nx).astype(int), 0, nx - 1)
    fz = lambda v: np.clip(((v - z_range[0]) / (z_range[1] - z_range[0]) * nz).astype(int), 0, nz - 1)
    grid = np.full((nz, nx), -np.inf)
    np.maximum.at(grid, (fz(np.asarray(z)), fx(np.asarray(x))), score)
    grid[np.isinf(grid)] = np.nan
    lo, hi = (np.nanmin(grid), np.nanmax(grid)) if np.isfinite(grid).any() else (0.0, 1.0)
    img = colourize((grid - lo) / max(hi - lo, 1e-12))[::-1]  # z up
    ry = np.minimum((np.arange(size) * nz) // size, nz - 1)
    rx = np.minimum((np.arange(size) * nx) // size, nx - 1)
    img = img[ry][:, rx]
    if mark is not None:
        cx = int(np.clip((mark[0] - x_range[0]) / (x_range[1] - x_range[0]) * size, 2, size - 3))
        cz = size - 1 - int(np.clip((mark[1] - z_range[0]) / (z_range[1] - z_range[0]) * size, 2, size - 3))
        img[cz - 2:cz + 3, [cx - 2, cx + 2]] = 255
        img[[cz - 2, cz + 2], cx - 2:cx + 3] = 255
    return img


@torch.no_grad()
def predicted_outcome(learned: Learned, seg: np.ndarray, mask: np.ndarray, S_curr: torch.Tensor, physics=True):
    """f_render(O_bar) of one sampled block dropped among the placed ones (Fig. 6c)."""
    S = torch.cat([to_segments(seg, mask[None]), S_curr])[None]  # (1, n+1, 3, 64, 64)
    O = learned.model.percept(S)
    O_bar = learned.model.physics(O, None) if physics else O
    return train.to_uint8(learned.model.render(O_bar, None)[0][0])


def figure_heatmaps(cfg: PlanConfig, model, goal: dict, renderer: SegmentRenderer, bins=(32, 28)) -> np.ndarray:
    """Fig. 7: goal | scores (-d, bright = good) of the first action over its drop position (x, z)
    on a grid, ours | the same for no physics.  Shape, depth, yaw and colour are those of the
    action each method chose (white square)."""
    lo, hi = action_ranges()
    row = [goal_views(goal)[0]]
    for method in ("ours", "nophysics"):
        learned = Learned(model, physics=method == "ours", device=cfg.device, batch=cfg.batch)
        ep = Episode(method, goal, cfg, np.random.default_rng(cfg.seed), learned, renderer)
        O_goal = ep.percept(ep.S_goal()[None])[0]  # (N, D)
        cost = lambda a: common.score(ep, a, O_goal)[0].numpy()  # lines 6-12: d_m
        best = cem(cost, action_dist(cfg), ep.rng, cfg.iters, cfg.samples, cfg.elite_frac)["x"]
        gx, gz = (np.arange(bins[0]) + 0.5) / bins[0], (np.arange(bins[1]) + 0.5) / bins[1]  # bin centres
        a = np.repeat(best[None], bins[0] * bins[1], 0)
        a[:, A_X] = np.tile(lo[0] + gx * (hi[0] - lo[0]), bins[1])
        a[:, A_Z] = np.repeat(lo[2] + gz * (hi[2] - lo[2]), bins[0])
        row.append(heatmap(a[:, A_X], a[:, A_Z], -cost(a), (lo[0], hi[0]), (lo[2], hi[2]), bins, mark=best[[A_X, A_Z]]))
    return util.image_grid([row])


def figure_trajectory(cfg: PlanConfig, learned: Learned, goal: dict, renderer: SegmentRenderer) -> np.ndarray:
    """Fig. 6: at each step of one build, (a) the scored samples of the first (uniform) CEM
    iteration over (x, z), (b) the chosen block as observed, (c) the model's prediction
    f_render(O_bar) after dropping it, (d) what MuJoCo made of it."""
    lo, hi = action_ranges()
    ep = Episode("ours", goal, cfg, np.random.default_rng(cfg.seed), learned, renderer)
    rows = [[goal_views(goal)[0]]]

    def show(step):
        n0 = cfg.samples  # the first iteration's samples
        a_m, d = step["samples"][:n0], step["d_all"][:n0]  # (n0, 8), (n0,)
        seg, mask = renderer.segment(action_block(step["action"]))
        pred = predicted_outcome(learned, seg, mask, step["S_curr"])
        ep.world.reset(ep.placed)
        a = step["action"]
        rows.append([heatmap(a_m[:, A_X], a_m[:, A_Z], -d, (lo[0], hi[0]), (lo[2], hi[2]), mark=a[[A_X, A_Z]]),
                     seg, pred, ep.world.render()])

    ep.run(on_step=show)
    s = score_build(goal["blocks"], ep.placed, cfg.threshold)
    rows[0].append(frame(rows[-1][-1], s["success"]))
    return util.image_grid(rows)


@torch.no_grad()
def figure_tallest(cfg: PlanConfig, learned: Learned, renderer: SegmentRenderer, n_blocks: int = 4,
                   samples: int = 150, iters: int = 2) -> np.ndarray:
    """Fig. 9a: maximise the height of a tower.  No goal image: the score of a sample is the highest
    non-black pixel row of f_render(O_bar) of the scene after dropping it (the sky is black)."""
    rng = np.random.default_rng(cfg.seed)
    world, placed, row = scene_world(n_blocks), [], []
    model = learned.model
    for _ in range(n_blocks):
        world.reset(placed)
        S_curr = to_segments(world.render(), world.masks()) if placed else torch.zeros(0, 3, 64, 64)

        def cost(a):
            S = torch.cat([renderer(a)[:, None], S_curr[None].expand(len(a), -1, -1, -1, -1)], 1)  # (M, n+1, 3, 64, 64)
            I_hat = torch.cat([model.render(model.physics(model.percept(S[i:i + 50]), None), None)[0]
                               for i in range(0, len(S), 50)])  # (M, 3, 64, 64)
            lit = I_hat.amax(1) > 0.15  # (M, 64, 64): not sky
            top = torch.where(lit.any(2), torch.arange(64).expand(len(a), 64), 64).amin(1)  # first lit row from the top
            return top.numpy().astype(float)  # lower row index = taller

        best = cem(cost, action_dist(cfg), rng, iters, samples, cfg.elite_frac)["x"]
        seg, mask = renderer.segment(action_block(best))
        pred = predicted_outcome(learned, seg, mask, S_curr)
        placed = world.drop(placed, action_block(best), cfg.settle_steps)
        world.reset(placed)
        row.append(np.concatenate([pred, world.render()], 0))
    return util.image_grid([row])


@torch.no_grad()
def figure_stabilise(cfg: PlanConfig, learned: Learned, renderer: SegmentRenderer, set_dir: Path, k: int = 3) -> np.ndarray:
    """Fig. 9b: make an observed block, held in the air, stable with other blocks.  Its designed
    (held) pose from goals.json is the goal; k actions are planned at once (joint CEM over k x 8
    numbers): the first k-1 are supports, and the cost is the distance between the last block's
    o_bar, predicted through k chained steps of f_physics, and the goal object."""
    meta = json.loads((set_dir / "goals.json").read_text())["goals"][0]["blocks"][0]
    target = Block(meta["shape"], meta["designed_pos"], meta.get("designed_quat", meta["quat"]), meta["rgb"])
    seg_g, mask_g = renderer.segment(target)
    model = learned.model
    o_goal = model.percept(to_segments(seg_g, mask_g[None])[None])[0, 0]  # (D,)
    rng = np.random.default_rng(cfg.seed)

    def cost(a):  # a (M, k, 8)
        O_prev = torch.zeros(len(a), 0, o_goal.shape[0])
        for j in range(k):
            o = model.percept(renderer(a[:, j])[:, None])  # (M, 1, D)
            O_prev = model.physics(torch.cat([o, O_prev], 1), None)  # the new block first
        return (O_prev[:, 0] - o_goal).norm(dim=1).numpy()

    dist = action_dist(cfg, k)
    best = cem(cost, dist, rng, cfg.iters, max(cfg.samples // 2, 20), cfg.elite_frac)["x"]  # (k, 8)
    world, placed = scene_world(k), []
    row = [np.where(mask_g[..., None], seg_g, 0).astype(np.uint8)]
    for j in range(k):
        placed = world.drop(placed, action_block(best[j]), cfg.settle_steps)
        world.reset(placed)
        row.append(world.render())
    err = block_error(target, placed[-1])
    row[-1] = frame(row[-1], err < cfg.threshold and placed[-1].shape == target.shape)
    return util.image_grid([row])


def occluded_goal(sets: dict) -> dict:
    """For Fig. 8: the goal (of the tower sets) whose bottom block is most hidden in its image:
    the fewest visible pixels, as a share of the block's pixels when it is seen alone."""
    best, best_share = None, 2.0
    for name in ("stacked", "bridge", "double-bridge", "three-shapes"):
        for g in data.load_goals(sets[name]) if name in sets else []:
            k = int(np.argmin([b.pos[2] for b in g["blocks"]]))  # the bottom block
            alone = World.from_blocks([g["blocks"][k]]).masks()[0].sum()
            share = g["masks"][k].sum() / max(alone, 1)
            if share < best_share:
                best, best_share = g, share
    return best


def figures(cfg: FiguresConfig) -> None:
    sets = {s.name: s for s in data.goal_sets(cfg.figure_goals)}
    if "pyramid" not in sets or "air-cube" not in sets:
        raise UserError(f"the figures need the pyramid and air-cube sets under --figure-goals {cfg.figure_goals}")
    torch.set_num_threads(cfg.threads)
    model = train.load_model(cfg.checkpoint, cfg.device)
    learned = Learned(model, True, cfg.device, cfg.batch)
    renderer = SegmentRenderer()
    goal = data.load_goals(sets["pyramid"])[0]
    out = Path(cfg.out)
    util.write_json(out / "figures_config.json", asdict(cfg))
    jobs = [("fig7_heatmaps.png", lambda: figure_heatmaps(cfg, model, goal, renderer)),
            ("fig6_trajectory.png", lambda: figure_trajectory(cfg, learned, goal, renderer)),
            ("fig8_occluded.png", lambda: figure_heatmaps(cfg, model, occluded_goal(sets), renderer)),
            ("fig9a_tallest.png", lambda: figure_tallest(cfg, learned, renderer)),
            ("fig9b_stabilise.png", lambda: figure_stabilise(cfg, learned, renderer, sets["air-cube"]))]
    for name, fn in jobs:
        t = time.time()
        img = fn()
        util.write_png(out / name, img.repeat(2, 0).repeat(2, 1))
        print(f"wrote {out / name} ({time.time() - t:.0f}s)", flush=True)
    renderer.close()


def main(argv=None):
    cfg = util.cli(FiguresConfig, plan.PRESETS, argv, description=__doc__.split("\n")[0])
    plan.check_config(cfg)
    figures(cfg)


if __name__ == "__main__":
    util.main_guard(main)
