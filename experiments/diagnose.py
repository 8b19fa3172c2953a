"""experiments/diagnose.py -- which part of O2P2 (Janner et al., ICLR 2019) is to blame when a tower
fails: perception, physics or the search of Algorithm 1 (Sec. 2.5)?  Teacher-forced: every goal is
rebuilt bottom-up from its true blocks, and each step is scored with plan.py's lines 6-12.

    python -m experiments.diagnose --goals goals --limit 2     # 2 goals of every set; last line: the shares

Writes OUT/diagnose.json (default runs/plan/diagnose; ``--out results`` refreshes the committed
one) with every step and the config, and prints ``diagnose --search S steps N  perception ..%  physics ..%
sampling ..%  model ..%  best_action_ok ..%``.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

import data
import plan
import train
from experiments import common
from plan import ActionDist, ActionRenderer, Episode, Learned, action_block, action_ranges, block_error


@dataclass
class DiagnoseConfig(plan.PlanConfig):
    """Rebuild goals from their true blocks and say which part is to blame at each step."""
    goals: str = "goals"
    "a folder of goal sets, or one set"
    limit: int = 2
    "diagnose at most this many goals per set (0 = all)"
    out: str = ""
    "output folder for diagnose.json (default runs/plan/diagnose)"


def search(ep: Episode, O_left: torch.Tensor, dist: ActionDist, rng: np.random.Generator, cfg) -> dict:
    """Lines 4-5 by --search (plan.search_actions) on the blocks ``ep`` has placed, and line 14: the
    best action of every sample drawn, as dict(x, cost)."""
    O_curr = ep.percept(ep.segment_placed()[None])[0]  # (n, D)
    seen = []

    def cost_fn(a, r=None):
        o_bar = plan.score_actions(a, ep.observe, ep.percept, ep.physics_new, O_curr, O_left)[1]  # (M, D)
        d = plan.nearest_goal(o_bar, O_left)[0].numpy()  # d_m
        seen.append((a, d))
        return d if r is None else (o_bar.double() - O_left[r].double()).norm(dim=1).numpy()

    plan.search_actions(cfg.search, cost_fn, len(O_left), dist, rng, cfg.iters, cfg.samples, cfg.elite_frac,
                        cfg.restarts)
    a, d = np.concatenate([x for x, _ in seen]), np.concatenate([y for _, y in seen])
    return dict(x=a[int(np.argmin(d))], cost=float(d.min()))


def diagnose(cfg: DiagnoseConfig) -> dict:
    """Which part is to blame when a tower fails: perception, physics or sampling?

    Each goal is rebuilt bottom-up from its *true* blocks.  At every step, with the true blocks
    below already in place, we score (lines 6-12, ``common.score``) (a) the true action (the next
    block dropped exactly at its goal pose, ``data.true_action``) with and without f_physics, and
    (b) the search's best action (--search, as the planner runs it).  Then:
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
                    d, g = common.score(ep, a, O_goal[left])
                    return d.numpy(), np.asarray(left)[g.numpy()]

                a_true = data.true_action(blocks[k])[None]  # (1, 8)
                d_true, g_true = cost(a_true, ours)
                g_true_np = cost(a_true, nophys)[1]
                best = search(ours, O_goal[left], ActionDist(lo, hi, floor=cfg.shape_floor), rng, cfg)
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
    data.write_json(out / "diagnose.json", dict(blame=blame, search=cfg.search, steps=rows, config=asdict(cfg)))
    print(f"wrote {out / 'diagnose.json'}")
    print(f"diagnose --search {cfg.search} steps {len(rows)}  " + "  ".join(f"{k} {100 * v:.0f}%" for k, v in blame.items()))
    return blame


def main(argv=None):
    cfg = data.cli(DiagnoseConfig, plan.PRESETS, argv, description=__doc__.split("\n")[0])
    plan.check_config(cfg)
    diagnose(cfg)


if __name__ == "__main__":
    data.main_guard(main)
