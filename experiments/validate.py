"""experiments/validate.py -- choose a trained model by what it builds, on goals Table 1 does not use.

    python -m experiments.validate results/o2p2_medium.pt runs/default/snapshots/*.pt

The validation goals are goals 10-29 of the pyramid, stacked and three-shapes sets (60 goals);
Table 1 uses goals 0-9 of those sets and all of bridge, double-bridge and spike, so choosing a model
here leaves Table 1 for the final report.  Each checkpoint builds them with Ours (Algorithm 1,
Sec. 2.5) with one CEM of 3 x 300, and one line is printed per checkpoint:

    validation CKPT  seed s  built n/60  pyramid a/20  stacked b/20  three-shapes c/20  order-error builds k/60  s/action t

The search's own randomness moves the count by several goals (a model that built 26 of the 60
with seed 0 built 18 and 21 with seeds 1 and 2), so compare candidates over ``--seeds 0,1,2``: a last line then gives
``validation CKPT  mean m/60 over seeds 0,1,2 (a/60, b/60, c/60)``.

The test split, goals 30-49 of the same sets, which no choice here has used, is built the same way
at the paper's budget with the per-goal search, once, to report and never to choose:

    python -m experiments.validate results/o2p2_medium.pt --first 30 --iters 5 --samples 1000 --search per-goal --out runs/test_split

``--order bottom-up`` builds them with plan.py's line-14 order of that name, and the
run's folder and line say so.  ``order-error builds`` counts builds with a step aimed at a goal block whose support no earlier step
aimed at (experiments/closed_loop.py).  The lines are also appended to OUT/validation.jsonl.  The
checkpoints are the positional arguments; each is read before anything is built, and a file that
is not one is refused by name.
"""
from __future__ import annotations

import json
import sys
from dataclasses import dataclass, fields, replace
from pathlib import Path

import util
import plan
import train
from experiments import closed_loop
from experiments.common import parse_seeds

SETS = ("pyramid", "stacked", "three-shapes")


@dataclass
class ValidateConfig:
    """Build the validation goals with each checkpoint."""
    goals: str = "goals"
    "folder holding the pyramid, stacked and three-shapes sets"
    first: int = 10
    "first validation goal of each set (Table 1 uses 0-9)"
    limit: int = 20
    "validation goals per set"
    out: str = "runs/validate"
    "output folder: one plan.py run per checkpoint, and validation.jsonl"
    iters: int = 3
    "CEM iterations per action (plan.py's default)"
    samples: int = 300
    "samples per CEM iteration (plan.py's default)"
    threads: int = 1
    "torch CPU threads"
    seeds: str = "0"
    "search seeds, comma-separated: goal j is planned with numpy Generator([seed, j]) once per seed, and a last line gives the mean"
    search: str = "cem"
    "plan.py's --search, the same for every candidate (the test split, goals 30-49, is built with per-goal at 5 x 1000)"
    order: str = "greedy"
    "plan.py's --order (line 14): greedy (the paper's) or bottom-up"
    hand_lift: bool = False
    "plan.py's --hand-lift (line 6 sees each block where the hand releases it)"


def validation_goals(cfg: ValidateConfig) -> Path:
    """A folder of links to the three sets (plan.py builds every set under a folder)."""
    folder = Path(cfg.out) / "goals"
    folder.mkdir(parents=True, exist_ok=True)
    for s in SETS:
        src = Path(cfg.goals).resolve() / s
        if not (src / "goals.json").exists():
            raise util.UserError(f"{src} is not a goal set (no goals.json): pass --goals FOLDER holding {', '.join(SETS)}")
        link = folder / s
        if not link.exists():
            link.symlink_to(src, target_is_directory=True)
    return folder


def validate(cfg: ValidateConfig, checkpoint: str, seed: int = 0) -> dict:
    c = Path(checkpoint)
    name = f"{c.parent.parent.name}_{c.stem}" if c.parent.name == "snapshots" else c.stem  # RUN_stepN_Mmin
    out = Path(cfg.out) / (name + (f"_{cfg.search}" if cfg.search != "cem" else "")
                           + (f"_{cfg.order}" if cfg.order != "greedy" else "")
                           + ("_lift" if cfg.hand_lift else "")
                           + (f"_seed{seed}" if seed else ""))
    pcfg = replace(plan.PlanConfig(), checkpoint=checkpoint, goals=str(validation_goals(cfg)), method="ours",
                   first=cfg.first, limit=cfg.limit, out=str(out), iters=cfg.iters, samples=cfg.samples,
                   threads=cfg.threads, seed=seed, search=cfg.search, order=cfg.order, hand_lift=cfg.hand_lift)  # fixed, so candidates compare
    summary = plan.run(pcfg, quiet=True)
    s = closed_loop.shares(closed_loop.load_records(out))
    res = dict(checkpoint=checkpoint, built=summary["n_success"], n=summary["n"],
               per_set={k: sum(v) for k, v in summary["per_set"].items()},
               order_error_builds=s["builds_with_order_error"], first_error=s["first_error"],
               seconds_per_action=summary["seconds_per_action"], cem=summary["cem"], seed=seed, search=cfg.search,
               order=cfg.order, hand_lift=cfg.hand_lift)
    order = cfg.order + ("  --hand-lift" if cfg.hand_lift else "")
    print(f"validation {checkpoint}  --search {cfg.search}  --order {order}  seed {seed}  built {res['built']}/{res['n']}  "
          + "  ".join(f"{k} {res['per_set'].get(k, 0)}/{cfg.limit}" for k in SETS)
          + f"  order-error builds {res['order_error_builds']}/{res['n']}  s/action {res['seconds_per_action']:.2f}",
          flush=True)
    with open(Path(cfg.out) / "validation.jsonl", "a") as f:
        f.write(json.dumps(res) + "\n")
    return res


def split_positional(argv: list[str]) -> tuple[list[str], list[str]]:
    """(positional arguments, flags with their values) of a ValidateConfig command line.

    >>> split_positional(["a.pt", "--limit", "2", "b", "--seeds=0,1"])
    (['a.pt', 'b'], ['--limit', '2', '--seeds=0,1'])
    """
    takes_value = {"--" + f.name.replace("_", "-") for f in fields(ValidateConfig) if f.type not in (bool, "bool")}
    pos, flags = [], []
    argv = list(argv)
    while argv:
        a = argv.pop(0)
        if not a.startswith("-"):
            pos.append(a)
        else:
            flags += [a] + ([argv.pop(0)] if a in takes_value and argv else [])
    return pos, flags


def main(argv=None):
    ckpts, flags = split_positional(sys.argv[1:] if argv is None else argv)
    cfg = util.cli(ValidateConfig, {}, flags, description=__doc__.split("\n")[0])
    plan.check_search(cfg.search)
    plan.check_order(cfg.order)
    if not ckpts:
        raise util.UserError("name one or more checkpoints, e.g. python -m experiments.validate results/o2p2_medium.pt")
    for c in ckpts:  # every candidate, before anything is built: "no checkpoint at ..." or "... is not an O2P2 checkpoint"
        train.read_weights(c)
    seeds = parse_seeds(cfg.seeds)
    for c in ckpts:
        runs = [validate(cfg, c, s) for s in seeds]
        built, n = [r["built"] for r in runs], runs[0]["n"]
        if len(seeds) > 1:
            print(f"validation {c}  mean {sum(built) / len(built):.1f}/{n} over seeds {cfg.seeds} "
                  f"({', '.join(f'{b}/{n}' for b in built)})", flush=True)


if __name__ == "__main__":
    util.main_guard(main)
