"""experiments.py -- the experiments of Sections 4.2 and 4.3 of O2P2 (Janner et al., ICLR 2019),
run with the planner of plan.py: Table 1, the figures (Figs. 6, 7 and 9), and a diagnosis of
which part of the model is to blame when a tower fails.  Run them through plan.py:

    python plan.py --table --goals goals --limit 5      # Table 1 -> results/table1.md
    python plan.py --figures                           # Figs. 6, 7, 9 -> results/fig*.png
    python plan.py --diagnose --goals goals --limit 2  # perception, physics or sampling?

Table 1 runs ``plan.run`` for every method of --table-methods over the tower sets and writes one
markdown row; the figures are the heatmaps of Fig. 7, the trajectory of Fig. 6 and the alternate
goals of Fig. 9 (the tallest tower, making a floating block stable).
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

import data
import train
from data import Block, UserError, scene_world
from perceive import segments as to_segments
from plan import (A_X, A_Z, ActionDist, ActionRenderer, Episode, Learned, PlanConfig, action_block, action_ranges,
                  block_error, cem, frame, goal_views, run, score_build)

TABLE_NAMES = {"nophysics": "No physics", "ours": "Ours", "oracle-pixels": "Oracle (pixels)",
               "oracle-objects": "Oracle (objects)"}
PAPER_TABLE1 = {"nophysics": 0, "savp": 24, "ours": 76, "oracle-pixels": 71, "oracle-objects": 92}


# ----------------------------------------------------------------------------------------------
# Table 1 (Sec. 4.2)
# ----------------------------------------------------------------------------------------------
def table(cfg: PlanConfig, path: str = "") -> str:
    """Table 1: every method of --table-methods over the tower sets; one markdown row (written to
    ``path``, default --table-out)."""
    path = path or cfg.table_out
    methods = [m.strip() for m in cfg.table_methods.split(",") if m.strip()]
    all_sets = data.goal_sets(cfg.goals)
    if cfg.table_sets:
        names = [s.strip() for s in cfg.table_sets.split(",") if s.strip()]
        sets = [s for s in all_sets if s.name in names]
        if len(sets) != len(names):
            raise UserError(f"--table-sets {cfg.table_sets}: not all found under {cfg.goals} "
                            f"(there: {', '.join(s.name for s in all_sets)})")
    else:
        sets = [s for s in all_sets if not s.name.startswith("air-")] or all_sets
    cells, per_set = {}, {}
    for m in methods:
        acc = []
        for s in sets:
            summ = run(replace(cfg, goals=str(s), out=f"{cfg.out or 'runs/plan'}/{m}"), m,
                       quiet=True, summary_name=f"summary_{s.name}.json")
            acc += summ["per_set"][s.name]
            per_set[(m, s.name)] = summ
            print(f"table  {m:15s} {s.name:15s} {summ['n_success']}/{summ['n']}  "
                  f"{summ['seconds_per_action']:.2f} s/action", flush=True)
        cells[m] = (sum(acc), len(acc))
    head = "| | " + " | ".join(TABLE_NAMES[m] for m in methods) + " |"
    rule = "|---|" + "---|" * len(methods)
    paper = "| paper | " + " | ".join(str(PAPER_TABLE1[m]) for m in methods) + " |"
    label = (f"this code (CEM {cfg.iters}x{cfg.samples}, oracles {cfg.oracle_iters}x{cfg.oracle_samples}, "
             f"{'all' if not cfg.limit else cfg.limit} goals/set of {', '.join(s.name for s in sets)})")
    row = f"| {label} | " + " | ".join(f"{100 * k / max(n, 1):.0f} ({k}/{n})" for k, n in cells.values()) + " |"
    lines = [head, rule, paper, row, "", "Per set (successes/goals):", "",
             "| set | " + " | ".join(TABLE_NAMES[m] for m in methods) + " |", rule]
    for s in sets:
        lines.append(f"| {s.name} | " + " | ".join(f"{per_set[(m, s.name)]['n_success']}/{per_set[(m, s.name)]['n']}"
                                                  for m in methods) + " |")
    text = "\n".join(lines) + "\n"
    data.atomic_write(path, lambda p: Path(p).write_text(text))
    print(text)
    print(f"wrote {path}")
    return row


# ----------------------------------------------------------------------------------------------
# Diagnosis: which part is to blame when a tower fails
# ----------------------------------------------------------------------------------------------
def diagnose(cfg: PlanConfig) -> dict:
    """Which part is to blame when a tower fails: perception, physics or sampling?

    Each goal is rebuilt bottom-up from its *true* blocks.  At every step, with the true blocks
    below already in place, we score (lines 6-12, ``Episode.score``) (a) the true action (the next
    block dropped exactly at its goal pose, ``data.true_action``) with and without f_physics, and
    (b) CEM's best action.  Then:
    - perception: without physics, the true action's o is not nearest to its own goal object;
    - physics: it is without physics but not with it (f_physics moves a block that is at rest);
    - sampling: CEM's best cost is above the true action's (the search missed a better action);
    - model: CEM found a lower cost than the true action's, but that action builds the wrong
      block (checked in MuJoCo with the metric of ``score_build`` on that block).
    """
    model = train.load_model(cfg.checkpoint, cfg.device)
    torch.set_num_threads(cfg.threads)
    learned = {m: Learned(model, m == "ours", cfg.device, cfg.batch) for m in ("ours", "nophysics")}
    renderer, (lo, hi), rows = ActionRenderer(), action_ranges(cfg), []
    for set_dir in data.goal_sets(cfg.goals):
        for j, goal in enumerate(data.load_goals(set_dir)[: cfg.limit or None]):
            rng, blocks = np.random.default_rng([cfg.seed, j]), goal["blocks"]
            ours, nophys = (Episode(m, goal, cfg, rng, learned[m], renderer) for m in ("ours", "nophysics"))
            O_goal = ours.percept(ours.S_goal()[None])[0]  # (N, D)
            order = list(np.argsort([b.pos[2] for b in blocks], kind="stable"))  # bottom up
            for t, k in enumerate(order):
                left = order[t:]
                ours.placed = nophys.placed = [blocks[i] for i in order[:t]]

                def cost(a, ep):  # d_m, and g_m as an index into the goal
                    d, g = ep.score(a, O_goal[left])
                    return d.numpy(), np.asarray(left)[g.numpy()]

                a_true = data.true_action(blocks[k])[None]  # (1, 8)
                d_true, g_true = cost(a_true, ours)
                g_true_np = cost(a_true, nophys)[1]
                best = cem(lambda a: cost(a, ours)[0], ActionDist(lo, hi, floor=cfg.shape_floor), rng,
                           cfg.iters, cfg.samples, cfg.elite_frac)
                built = ours.world.drop(ours.placed, action_block(best["x"]), cfg.settle_steps)[-1]
                ok = any(b.shape == built.shape and block_error(b, built) < cfg.threshold for b in (blocks[i] for i in left))
                rows.append(dict(set=set_dir.name, id=goal["id"], step=t, d_true=float(d_true[0]), d_best=best["cost"],
                                 perception_ok=bool(g_true_np[0] == k), physics_ok=bool(g_true[0] == k), best_ok=bool(ok)))
    renderer.close()
    n = max(len(rows), 1)
    blame = dict(
        perception=sum(not r["perception_ok"] for r in rows) / n,
        physics=sum(r["perception_ok"] and not r["physics_ok"] for r in rows) / n,
        sampling=sum(r["d_best"] > r["d_true"] for r in rows) / n,
        model=sum(r["d_best"] <= r["d_true"] and not r["best_ok"] for r in rows) / n,
        best_action_ok=sum(r["best_ok"] for r in rows) / n)
    out = Path(cfg.out or "runs/plan/diagnose")
    data.write_json(out / "diagnose.json", dict(blame=blame, steps=rows, config=asdict(cfg)))
    print(f"wrote {out / 'diagnose.json'}")
    print(f"diagnose steps {len(rows)}  " + "  ".join(f"{k} {100 * v:.0f}%" for k, v in blame.items()))
    return blame


# ----------------------------------------------------------------------------------------------
# Figures (Figs. 6, 7 and 9), numpy only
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


def figure_heatmaps(cfg: PlanConfig, model, goal: dict, renderer: ActionRenderer, bins=(32, 28)) -> np.ndarray:
    """Fig. 7: goal | scores (-d, bright = good) of the first action over its drop position (x, z)
    on a grid, ours | the same for no physics.  Shape, depth, yaw and colour are those of the
    action each method chose (white square)."""
    lo, hi = action_ranges(cfg)
    row = [goal_views(goal, cfg)[0]]
    for method in ("ours", "nophysics"):
        learned = Learned(model, physics=method == "ours", device=cfg.device, batch=cfg.batch)
        ep = Episode(method, goal, cfg, np.random.default_rng(cfg.seed), learned, renderer)
        O_goal = ep.percept(ep.S_goal()[None])[0]  # (N, D)
        cost = lambda a: ep.score(a, O_goal)[0].numpy()  # lines 6-12: d_m
        best = cem(cost, ActionDist(lo, hi, floor=cfg.shape_floor), ep.rng, cfg.iters, cfg.samples, cfg.elite_frac)["x"]
        gx, gz = (np.arange(bins[0]) + 0.5) / bins[0], (np.arange(bins[1]) + 0.5) / bins[1]  # bin centres
        a = np.repeat(best[None], bins[0] * bins[1], 0)
        a[:, A_X] = np.tile(lo[0] + gx * (hi[0] - lo[0]), bins[1])
        a[:, A_Z] = np.repeat(lo[2] + gz * (hi[2] - lo[2]), bins[0])
        row.append(heatmap(a[:, A_X], a[:, A_Z], -cost(a), (lo[0], hi[0]), (lo[2], hi[2]), bins, mark=best[[A_X, A_Z]]))
    return data.image_grid([row])


def figure_trajectory(cfg: PlanConfig, learned: Learned, goal: dict, renderer: ActionRenderer) -> np.ndarray:
    """Fig. 6: at each step of one build, (a) the scored samples of the first (uniform) CEM
    iteration over (x, z), (b) the chosen block as observed, (c) the model's prediction
    f_render(O_bar) after dropping it, (d) what MuJoCo made of it."""
    lo, hi = action_ranges(cfg)
    ep = Episode("ours", goal, cfg, np.random.default_rng(cfg.seed), learned, renderer)
    rows = [[goal_views(goal, cfg)[0]]]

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
    return data.image_grid(rows)


@torch.no_grad()
def figure_tallest(cfg: PlanConfig, learned: Learned, renderer: ActionRenderer, n_blocks: int = 4,
                   samples: int = 150, iters: int = 2) -> np.ndarray:
    """Fig. 9a: maximise the height of a tower.  No goal image: the score of a sample is the highest
    non-black pixel row of f_render(O_bar) of the scene after dropping it (the sky is black)."""
    lo, hi = action_ranges(cfg)
    rng = np.random.default_rng(cfg.seed)
    world, placed, row = scene_world(n_blocks, cfg.shadows), [], []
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

        best = cem(cost, ActionDist(lo, hi, floor=cfg.shape_floor), rng, iters, samples, cfg.elite_frac)["x"]
        seg, mask = renderer.segment(action_block(best))
        pred = predicted_outcome(learned, seg, mask, S_curr)
        placed = world.drop(placed, action_block(best), cfg.settle_steps)
        world.reset(placed)
        row.append(np.concatenate([pred, world.render()], 0))
    return data.image_grid([row])


@torch.no_grad()
def figure_stabilise(cfg: PlanConfig, learned: Learned, renderer: ActionRenderer, set_dir: Path, k: int = 3) -> np.ndarray:
    """Fig. 9b: make an observed block, held in the air, stable with other blocks.  Its designed
    (held) pose from goals.json is the goal; k actions are planned at once (joint CEM over k x 8
    numbers): the first k-1 are supports, and the cost is the distance between the last block's
    o_bar, predicted through k chained steps of f_physics, and the goal object."""
    meta = json.loads((set_dir / "goals.json").read_text())["goals"][0]["blocks"][0]
    target = Block(meta["shape"], meta["designed_pos"], meta.get("designed_quat", meta["quat"]), meta["rgb"])
    seg_g, mask_g = renderer.segment(target)
    model = learned.model
    o_goal = model.percept(to_segments(seg_g, mask_g[None])[None])[0, 0]  # (D,)
    lo, hi = action_ranges(cfg)
    rng = np.random.default_rng(cfg.seed)

    def cost(a):  # a (M, k, 8)
        O_prev = torch.zeros(len(a), 0, o_goal.shape[0])
        for j in range(k):
            o = model.percept(renderer(a[:, j])[:, None])  # (M, 1, D)
            O_prev = model.physics(torch.cat([o, O_prev], 1), None)  # the new block first
        return (O_prev[:, 0] - o_goal).norm(dim=1).numpy()

    dist = ActionDist(lo, hi, k=k, floor=cfg.shape_floor)
    best = cem(cost, dist, rng, cfg.iters, max(cfg.samples // 2, 20), cfg.elite_frac)["x"]  # (k, 8)
    world, placed = scene_world(k, cfg.shadows), []
    row = [np.where(mask_g[..., None], seg_g, 0).astype(np.uint8)]
    for j in range(k):
        placed = world.drop(placed, action_block(best[j]), cfg.settle_steps)
        world.reset(placed)
        row.append(world.render())
    err = block_error(target, placed[-1])
    row[-1] = frame(row[-1], err < cfg.threshold and placed[-1].shape == target.shape)
    return data.image_grid([row])


def figures(cfg: PlanConfig) -> None:
    sets = {s.name: s for s in data.goal_sets(cfg.figure_goals)}
    if "pyramid" not in sets or "air-cube" not in sets:
        raise UserError(f"--figures needs the pyramid and air-cube sets under --figure-goals {cfg.figure_goals}")
    torch.set_num_threads(cfg.threads)
    model = train.load_model(cfg.checkpoint, cfg.device)
    learned = Learned(model, True, cfg.device, cfg.batch)
    renderer = ActionRenderer()
    goal = data.load_goals(sets["pyramid"])[0]
    out = Path("results")
    jobs = [("fig7_heatmaps.png", lambda: figure_heatmaps(cfg, model, goal, renderer)),
            ("fig6_trajectory.png", lambda: figure_trajectory(cfg, learned, goal, renderer)),
            ("fig9a_tallest.png", lambda: figure_tallest(cfg, learned, renderer)),
            ("fig9b_stabilise.png", lambda: figure_stabilise(cfg, learned, renderer, sets["air-cube"]))]
    for name, fn in jobs:
        t = time.time()
        img = fn()
        data.write_png(out / name, img.repeat(2, 0).repeat(2, 1))
        print(f"wrote {out / name} ({time.time() - t:.0f}s)", flush=True)
    renderer.close()
