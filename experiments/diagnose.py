"""experiments/diagnose.py -- which part of O2P2 (Janner et al., ICLR 2019) is to blame when a tower
fails: perception, physics or the search of Algorithm 1 (Sec. 2.5)?  Teacher-forced: every goal is
rebuilt bottom-up from its true blocks, and each step is scored with plan.py's lines 6-12.

    python -m experiments.diagnose --goals goals --limit 2     # 2 goals of every set; last line: the shares
    python -m experiments.diagnose --goals goals --limit 10 --scan-x   # and how precisely each block must land in x
    python -m experiments.diagnose --goals goals --limit 10 --scan-x --scan-z   # in x and in z (drop height)
    python -m experiments.diagnose --goals goals --limit 10 --scan-y --scan-above 1.2   # in y (depth), upper blocks only

Writes OUT/diagnose.json (default runs/plan/diagnose; ``--out results`` refreshes the committed
one) with every step and the config, and prints ``diagnose --search S steps N  perception ..%  physics ..%
sampling ..%  model ..%  best_action_ok ..%``.  With ``--scan-x``, one line per set first: how often
the x where the model puts a block (its own goal object's d, everything else true) lies inside
the x range where MuJoCo lets the block and those below it stay (``scan``), and how often the
search's own choice does, where it chose that block; ``--scan-z`` does the same along z, the
height the block is released at (offsets -0.4 to +2.0); ``--scan-y`` along y, the depth (+-0.6; the
camera looks along +y, so a negative offset is behind the goal).  Every scan also gives the offset
where d is lowest with f_physics left out (o_m against the goal object: perception alone,
``model_offset_nophysics``), and ``--scan-above Z`` scans only blocks whose goal rests above z Z
(the upper layers; each scan costs 25 MuJoCo drops a step).  The y-scan also prints one line per
block with its goal height.  The rebuild is bottom-up (the true blocks
sorted by height), so these say how precisely the model places a block whose supports are in place.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

import data
import util
import plan
import train
from experiments import common
from observe import SegmentRenderer
from plan import ActionDist, Episode, Learned, action_block, action_dist, block_error


@dataclass
class DiagnoseConfig(plan.PlanConfig):
    """Rebuild goals from their true blocks and say which part is to blame at each step."""
    goals: str = "goals"
    "a folder of goal sets, or one set"
    limit: int = 2
    "diagnose at most this many goals per set (0 = all)"
    out: str = ""
    "output folder for diagnose.json (default runs/plan/diagnose)"
    scan_x: bool = False
    "also scan the true action's x over +-0.6: where the model puts each block, against where the simulator lets it stay"
    scan_z: bool = False
    "the same along z (the release height) over -0.4..+2.0"
    scan_y: bool = False
    "the same along y (depth; negative = behind the goal) over +-0.6"
    scan_above: float = -9.0
    "scan only the blocks whose goal z is above this (e.g. 1.2: the upper layers); the default scans all"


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

    plan.search_actions(cfg.search, cost_fn, len(O_left), dist, rng, cfg.iters, cfg.samples, cfg.elite_frac)
    a, d = np.concatenate([x for x, _ in seen]), np.concatenate([y for _, y in seen])
    return dict(x=a[int(np.argmin(d))], cost=float(d.min()))


SCAN = np.round(np.linspace(-0.6, 0.6, 25), 2)  # offsets of the x-scan, 0.05 apart
SCANS = {"x": (plan.A_X, SCAN),  # --scan-x, --scan-y, --scan-z: the action's column and its offsets
         "y": (plan.A_Y, SCAN),  # depth: the camera looks along +y, so -0.4 is 0.4 behind the goal
         "z": (plan.A_Z, np.round(np.linspace(-0.4, 2.0, 25), 2))}  # z: 0.1 apart, up to 2 above the true release


def scan(ep: Episode, blocks: list, order: list, t: int, o_goal: torch.Tensor, cfg, axis: str = "x",
         chosen: np.ndarray | None = None, nophys: Episode | None = None) -> dict:
    """Step t of a teacher-forced rebuild (the true blocks order[:t] placed): the true action of
    block order[t] moved by each offset of SCANS[axis] along ``axis`` (x, or z: the release height;
    a negative z offset starts the block inside its support, which MuJoCo pushes it out of).
    ``chosen``: the search's best action where it aimed at this block: ``chosen_within`` says
    whether its offset along the axis lies inside the tolerance.  ``model``: the offset whose d (lines
    6-12, to this block's own goal object ``o_goal`` (1, D)) is lowest; ``nophys`` (the same episode
    without f_physics) gives ``model_offset_nophysics``, where perception alone puts it.  ``tolerance``: the offsets
    around 0 at which MuJoCo leaves this block and every placed one within the metric's threshold
    of its goal pose (a block that tips, or knocks one down, fails).  An offset of 0 is the true
    action, so the tolerance holds it unless the true pose itself is not stable."""
    col, offsets = SCANS[axis]
    true = data.true_action(blocks[order[t]])
    a = np.repeat(true[None], len(offsets), 0)  # (S, 8)
    a[:, col] += offsets
    d = common.score(ep, a, o_goal)[0].numpy()  # (S,)
    ok = []
    for a_s in a:
        after = ep.world.drop(ep.placed, action_block(a_s), cfg.settle_steps)
        ok.append(all(b.shape == blocks[i].shape and block_error(blocks[i], b) < cfg.threshold
                      for i, b in zip(order[: t + 1], after)))
    m = float(offsets[int(np.argmin(d))])
    extra = dict(goal_z=round(float(blocks[order[t]].pos[2]), 3))
    if nophys is not None:  # its placed blocks are ep's (diagnose sets both)
        extra["model_offset_nophysics"] = float(offsets[int(np.argmin(common.score(nophys, a, o_goal)[0].numpy()))])
    c = None if chosen is None else round(float(chosen[col] - true[col]), 3)  # the search's offset
    lo = hi = int(np.argmin(np.abs(offsets)))  # offset 0
    if not ok[lo]:  # the true pose itself does not stay: no tolerance
        return dict(model_offset=m, tol_lo=None, tol_hi=None, within=False, chosen_offset=c,
                    chosen_within=None if c is None else False, **extra)
    while lo > 0 and ok[lo - 1]:
        lo -= 1
    while hi < len(offsets) - 1 and ok[hi + 1]:
        hi += 1
    t_lo, t_hi = float(offsets[lo]), float(offsets[hi])
    within = lambda o: o is not None and bool(t_lo <= o <= t_hi)
    if "model_offset_nophysics" in extra:
        extra["within_nophysics"] = within(extra["model_offset_nophysics"])
    return dict(model_offset=m, tol_lo=t_lo, tol_hi=t_hi, within=within(m), chosen_offset=c,
                chosen_within=None if c is None else within(c), **extra)


def scan_summary(rows: list[dict], key: str = "scan") -> dict:
    """Per set: steps, the share whose model offset lies inside the tolerance, the median
    tolerance width, the median |model offset|, and of the steps where the search aimed at the
    block, how many and the share whose chosen offset lies inside (``key``: "scan" for x, "scan_y",
    "scan_z"); where the scans hold it, the median model offset with and without f_physics.

    >>> scan_summary([dict(set="s", scan=dict(model_offset=0.1, tol_lo=-0.1, tol_hi=0.2, within=True))])["s"]
    {'steps': 1, 'within': 1.0, 'tolerance_width': 0.3, 'abs_model_offset': 0.1, 'chosen_steps': 0, 'chosen_within': None}
    """
    out = {}
    for name in dict.fromkeys(r["set"] for r in rows):
        sc = [r[key] for r in rows if r["set"] == name]
        width = [x["tol_hi"] - x["tol_lo"] if x["tol_lo"] is not None else 0.0 for x in sc]
        out[name] = dict(steps=len(sc), within=round(float(np.mean([x["within"] for x in sc])), 3),
                         tolerance_width=round(float(np.median(width)), 3),
                         abs_model_offset=round(float(np.median([abs(x["model_offset"]) for x in sc])), 3))
        ch = [x["chosen_within"] for x in sc if x.get("chosen_within") is not None]
        out[name].update(chosen_steps=len(ch), chosen_within=round(float(np.mean(ch)), 3) if ch else None)
        if all("model_offset_nophysics" in x for x in sc):
            out[name].update(model_offset=round(float(np.median([x["model_offset"] for x in sc])), 3),
                             model_offset_nophysics=round(float(np.median([x["model_offset_nophysics"] for x in sc])), 3),
                             within_nophysics=round(float(np.mean([x["within_nophysics"] for x in sc])), 3))
    return out


def scans_asked(cfg) -> tuple:
    """(axis, row key, asked for) of each scan."""
    return ("x", "scan", cfg.scan_x), ("y", "scan_y", cfg.scan_y), ("z", "scan_z", cfg.scan_z)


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
    renderer, rows = SegmentRenderer(), []
    for set_dir in common.tower_sets(cfg.goals):  # Table 1's six sets under a folder, or the one set named
        for j, goal in enumerate(data.load_goals(set_dir)[cfg.first: cfg.first + cfg.limit if cfg.limit else None], cfg.first):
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
                best = search(ours, O_goal[left], action_dist(cfg), rng, cfg)
                built = ours.world.drop(ours.placed, action_block(best["x"]), cfg.settle_steps)[-1]
                ok = any(b.shape == built.shape and block_error(b, built) < cfg.threshold for b in (blocks[i] for i in left))
                rows.append(dict(set=set_dir.name, id=goal["id"], step=t, d_true=float(d_true[0]), d_best=best["cost"],
                                 perception_ok=bool(g_true_np[0] == k), physics_ok=bool(g_true[0] == k), best_ok=bool(ok)))
                aimed = (cost(best["x"][None], ours)[1][0] == k
                         and data.SHAPES[int(best["x"][plan.A_SHAPE])] == blocks[k].shape)  # the search chose block k
                for ax, key, on in scans_asked(cfg):
                    if on and blocks[k].pos[2] > cfg.scan_above:
                        rows[-1][key] = scan(ours, blocks, order, t, O_goal[[k]], cfg, ax, best["x"] if aimed else None, nophys)
    renderer.close()
    n = max(len(rows), 1)
    blame = dict(
        perception=sum(not r["perception_ok"] for r in rows) / n,
        physics=sum(r["perception_ok"] and not r["physics_ok"] for r in rows) / n,
        sampling=sum(r["d_best"] > r["d_true"] for r in rows) / n,
        model=sum(r["d_best"] <= r["d_true"] and not r["best_ok"] for r in rows) / n,
        best_action_ok=sum(r["best_ok"] for r in rows) / n)
    scans = {ax: scan_summary([r for r in rows if key in r], key) for ax, key, on in scans_asked(cfg) if on}
    out = Path(cfg.out or "runs/plan/diagnose")
    util.write_json(out / "diagnose.json", dict(blame=blame, search=cfg.search, steps=rows, config=asdict(cfg),
                                                **{f"scan_{ax}": v for ax, v in scans.items()}))
    print(f"wrote {out / 'diagnose.json'}")
    for r in rows:
        if "scan_y" in r:
            v = r["scan_y"]
            band = "-" if v["tol_lo"] is None else f"{v['tol_lo']:+.2f}..{v['tol_hi']:+.2f}"
            print(f"y-scan {r['set']}/{r['id']} step {r['step']}  goal z {v['goal_z']:.2f}  MuJoCo's band {band}  "
                  f"model's best y {v['model_offset']:+.2f}  without f_physics {v['model_offset_nophysics']:+.2f}  "
                  f"search's choice {'-' if v['chosen_offset'] is None else format(v['chosen_offset'], '+.2f')}")
    for ax, summary in scans.items():
        for name, v in summary.items():
            chosen = "" if v["chosen_within"] is None else f"{100 * v['chosen_within']:.0f}% of {v['chosen_steps']}"
            print(f"{ax}-scan {name:<14s} steps {v['steps']:3d}  model within tolerance {100 * v['within']:.0f}%  "
                  f"tolerance width {v['tolerance_width']:.2f}  |model offset| {v['abs_model_offset']:.2f}  "
                  f"search's choice within tolerance {chosen or '-'}"
                  + (f"  median model offset {v['model_offset']:+.2f} (without f_physics {v['model_offset_nophysics']:+.2f}, "
                     f"within {100 * v['within_nophysics']:.0f}%)" if "model_offset" in v else ""))
    print(f"diagnose --search {cfg.search} steps {len(rows)}  " + "  ".join(f"{k} {100 * v:.0f}%" for k, v in blame.items()))
    return blame


def main(argv=None):
    cfg = util.cli(DiagnoseConfig, plan.PRESETS, argv, description=__doc__.split("\n")[0])
    plan.check_config(cfg)
    diagnose(cfg)


if __name__ == "__main__":
    util.main_guard(main)
