"""experiments/sawyer_eval.py -- the simulated Sawyer of sawyer_sim.py builds the 25 goals of
goals/sawyer from camera images (O2P2, Janner et al. ICLR 2019, Sec. 4.4 and appendix "Sawyer results").

    python -m experiments.sawyer_eval                         # 25 goals, last line `sawyer built n/25`
    python -m experiments.sawyer_eval --no-extra-terms        # an ablation (also --no-nn-masks, --no-mean-fill, --no-embedder)
    python -m experiments.sawyer_eval --true-actions          # pick and place alone, with the goals' true actions
    python -m experiments.sawyer_eval --make-goals            # (re)write goals/sawyer

Outputs go under runs/sawyer/ by default: OUT.json (every goal, the config), OUT.png (goal | final
camera image, green = built) and OUT_strip.png (the first build frame by frame).  The committed
results are refreshed with ``--out results/sawyer_eval --strip results/sawyer_strip.png`` (and
``--true-actions --out results/sawyer_true_actions``).  Measured numbers: README, section 4.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

import data
import plan
from data import UserError
from sawyer_sim import PICKABLE, WORKSPACE, Builder, SawyerConfig, SawyerWorld


@dataclass
class SawyerEvalConfig(SawyerConfig):
    """Build goal towers with the simulated Sawyer from camera images (Sec. 4.4), and score them."""
    true_actions: bool = False
    "instead of planning: pick and place every goal block at its true pose; how often within --place-tol"
    make_goals: bool = False
    "(re)write the goal set --goals: 15 random stable structures (seed 2019) + 10 bridge goals"
    goals: str = "goals/sawyer"
    "the goal set (made with --make-goals if missing)"
    limit: int = 0
    "build at most this many goals (0 = all)"
    out: str = ""
    "output prefix: PREFIX.json, PREFIX.png (default runs/sawyer/eval, with --true-actions runs/sawyer/true_actions)"
    strip: str = ""
    "where the frame strip of the first build goes (default PREFIX_strip.png)"
    place_tol: float = 0.1
    "with --true-actions: a placement counts when the block rests within this of its target (max over x, y, z)"


PRESETS = {"tiny": dict(limit=2, samples=60, iters=2, embed_steps=300),
           "paper": dict(iters=5, samples=1000)}


def make_goals(folder: str = "goals/sawyer", n_random: int = 15, seed: int = 2019, quiet: bool = False) -> Path:
    """25 goals of cubes and rectangles, 2 to 5 blocks: ``n_random`` from data.random_goal (numpy
    Generator(seed), block counts 2, 3, 4, 5 in turn; a structure with a block outside WORKSPACE
    is drawn again), then the shared bridge goals (5 blocks, cubes and rectangles only).  Written
    as a goal set (goals.json, <id>.png = the training camera's image, masks.npz)."""
    rng = np.random.default_rng(seed)
    goals = []
    inside = lambda b: all(WORKSPACE[k][0] - 0.01 <= v <= WORKSPACE[k][1] + 0.01 for k, v in zip("xyz", b.pos))  # resting blocks sink ~1e-3
    while len(goals) < n_random:
        n = 2 + len(goals) % 4
        g = data.random_goal(rng, n, shapes=PICKABLE)  # the two shapes the arm picks
        if all(b.shape in PICKABLE and inside(b) for b in g["blocks"]):
            goals.append({**g, "id": len(goals)})
            if not quiet:
                print(f"goal {len(goals) - 1}: {n} blocks", flush=True)
    for g in data.load_goals("goals/bridge"):
        if len(goals) < 25 and all(b.shape in PICKABLE and inside(b) for b in g["blocks"]):
            goals.append({"id": len(goals), "blocks": g["blocks"], "image": g["image"], "masks": g["masks"]})
    out = data.save_goal_set(goals, folder)
    meta = json.loads((out / "goals.json").read_text())
    meta["source"] = (f"sawyer_sim.make_goals: goals 0-{n_random - 1} from data.random_goal (numpy Generator({seed}), "
                      f"cubes and rectangles only), goals {n_random}-{len(goals) - 1} = goals/bridge (the public towers)")
    data.write_json(out / "goals.json", meta)
    return out


def load_sawyer_goals(cfg: SawyerEvalConfig) -> list[dict]:
    if not (Path(cfg.goals) / "goals.json").exists():
        if cfg.goals != "goals/sawyer":
            raise UserError(f"no goals.json in {cfg.goals}: make the set with "
                            f"`python -m experiments.sawyer_eval --make-goals --goals {cfg.goals}`")
        make_goals(cfg.goals)
    goals = data.load_goals(cfg.goals)[: cfg.limit or None]
    for g in goals:
        for b in g["blocks"]:
            if b.shape not in PICKABLE:
                raise UserError(f"{cfg.goals}, goal {g['id']}: a {b.shape}, which the arm cannot pick "
                                f"(its parallel gripper holds only {' and '.join(PICKABLE)})")
    return goals


def evaluate(cfg: SawyerEvalConfig) -> dict:
    """Build every goal; write OUT.json, OUT.png (goal | final camera image) and the frame strip."""
    t_start = time.time()
    out = cfg.out or "runs/sawyer/eval"
    strip = cfg.strip or f"{out}_strip.png"
    goals = load_sawyer_goals(cfg)
    builder = Builder(cfg)
    prog = data.Progress(len(goals), unit="goals", name="sawyer", every=0.0)
    results, pics = [], []
    for j, g in enumerate(goals):
        r = builder.build(g, np.random.default_rng([cfg.seed, j]), record=j == 0)
        if j == 0 and r["frames"]:
            f = r["frames"]
            pick = np.linspace(0, len(f) - 1, min(12, len(f))).round().astype(int)
            data.write_png(strip,
                           data.image_grid([[r["goal_image"]] + [f[i] for i in pick]]).repeat(2, 0).repeat(2, 1))
        pics.append(np.concatenate([r["goal_image"], plan.frame(r["final_image"], r["success"])], 1))
        results.append({k: v for k, v in r.items() if k not in ("goal_image", "final_image", "frames")})
        n_ok = sum(x["success"] for x in results)
        prog.update(j + 1, built=f"{n_ok}/{j + 1}", segs=f"{r['n_segments']}/{r['n_goal']}",
                    err=float(min(r["max_error"], 99.0)), s_plan=r["plan_seconds_per_action"])
    n_ok = sum(r["success"] for r in results)
    n_act = sum(len(r["actions"]) for r in results)
    summary = dict(built=n_ok, n=len(results), paper="17/25",
                   plan_seconds_per_action=sum(r["plan_seconds_per_action"] * len(r["actions"]) for r in results) / max(n_act, 1),
                   segments_match=sum(r["n_segments"] == r["n_goal"] for r in results),
                   embedder_loss=[builder.embed_loss[0], builder.embed_loss[-1]] if builder.embed_loss else None,
                   seconds=time.time() - t_start, config=asdict(cfg), goals=results)
    data.write_json(out + ".json", summary)
    data.write_png(out + ".png", data.image_grid([pics[i:i + 5] for i in range(0, len(pics), 5)]).repeat(2, 0).repeat(2, 1))
    print(f"wrote {out}.json, {out}.png (goal | final camera image, green = built)"
          + (f", {strip}" if results else ""))
    print(f"seconds/planned action {summary['plan_seconds_per_action']:.2f} (CEM {cfg.iters} x {cfg.samples}, "
          f"{'embedder' if cfg.embedder else 'rendering path'}); segment count right on {summary['segments_match']}/{len(results)} goals; "
          f"{summary['seconds']:.0f}s in all")
    print(f"sawyer built {n_ok}/{len(results)}")
    return summary


def true_actions(cfg: SawyerEvalConfig) -> dict:
    """Pick and place alone: every goal's blocks, bottom up, at their true poses (data.true_action).
    Counts the placements that come to rest within ``place_tol`` (max over x, y, z) of the target."""
    goals = load_sawyer_goals(cfg)
    w = SawyerWorld(6)
    errs, built = [], 0
    t0 = time.time()
    for g in goals:
        w.reset([])
        for b in sorted(g["blocks"], key=lambda b: b.pos[2]):
            r = w.pick_and_place(data.true_action(b))
            errs.append(float(np.abs(r["rest"].pos - b.pos).max()))
        built += plan.score_build(g["blocks"], w.blocks(), cfg.threshold)["success"]
    ok = sum(e < cfg.place_tol for e in errs)
    out = dict(placements=len(errs), within_tol=ok, tol=cfg.place_tol, median_error=float(np.median(errs)),
               goals_built=built, n_goals=len(goals), seconds_per_pick_and_place=(time.time() - t0) / max(len(errs), 1),
               errors=errs)
    path = (cfg.out or "runs/sawyer/true_actions") + ".json"
    data.write_json(path, {**out, "config": asdict(cfg)})
    print(f"wrote {path}")
    print(f"pick and place with the true actions: {ok}/{len(errs)} blocks within {cfg.place_tol} of their target "
          f"(median error {out['median_error']:.3f}); goals built {built}/{len(goals)}; "
          f"{out['seconds_per_pick_and_place']:.2f}s per pick and place")
    return out


def main(argv=None):
    cfg = data.cli(SawyerEvalConfig, PRESETS, argv, description=__doc__.split("\n")[0])
    if cfg.iters < 1 or cfg.samples < 2 or not 0 < cfg.extra_frac <= 1:
        raise UserError("--iters must be >= 1, --samples >= 2 and --extra-frac in (0, 1]")
    if cfg.make_goals:
        print(f"wrote {make_goals(cfg.goals)}")
    elif cfg.true_actions:
        true_actions(cfg)
    else:
        evaluate(cfg)


if __name__ == "__main__":
    data.main_guard(main)
