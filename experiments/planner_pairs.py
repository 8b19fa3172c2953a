"""experiments/planner_pairs.py -- training pairs from the planner's own builds (data aggregation).

    python -m experiments.planner_pairs --goals 200 --out ~/.cache/o2p2/planner1   # collect
    python -m experiments.planner_pairs --replay runs/plan/ours                     # the model's error there

The paper trains on pairs of its sampling only (Sec. 3.1: a held block over up to four resting
blocks).  Algorithm 1 (Sec. 2.5) visits other states: partial towers of up to eight blocks, its own
earlier mistakes, and candidate actions gathered where the model scores them well, which includes
where the model is wrong.  Not in the paper: this script builds random goal structures
(``data.random_goal``, 3-9 blocks, from seeds apart from every goal set) with Ours (CEM 3 x 300 by
default, even goals with one CEM, odd ones with the per-goal search), and at every step t turns the
state before the action (the blocks placed so far, as they lie) into pairs, each with one block held
over them (``data.drop_pair``: I1 and the masks are MuJoCo's settled outcome, as data.py makes them):

    kind 0  the chosen action a_m*
    kind 1  the best ``--elites`` other actions of the search (distinct: 0.15 apart in x, y, z or of
            another shape), the candidates the model liked most
    kind 2  the expert: the goal block that a correct build places next (its supports are placed),
            at its true pose (``data.true_action``)

Training on them with the simulator's outcome as the label, and repeating with each new model, is
data aggregation (DAgger).  Scenes hold up to K = 10 objects (``K_MAX``); train.py pads and cuts
batches to the fullest scene.  Shards of ``--goals-per-shard`` builds are written atomically, and
config.json lists the finished ones, so an interrupted collection resumes with the same command.

``--replay RUN_DIR`` instead replays the recorded builds of a plan.py run (its SET/ID.json files)
step by step as the kind-0 pairs and prints the model's image error on them, against pairs of the
training sampling:

    replay DIR  pairs n  mse_I1 m (no physics m0)  |  > 5 objects n  mse_I1 m (...)  |  falls > 0.2 n  mse_I1 m (...)
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

import data
import util
import plan
import train
from data import Block
from util import UserError
from experiments.closed_loop import load_records, supports

K_MAX = 10  # objects per stored scene: a 9-block goal's last step holds 8 placed + 1 held
FALL = 0.2  # a held block "falls" when it settles this far from where it was held


@dataclass
class CollectConfig:
    """Collect (I0, I1) pairs from Algorithm 1's own builds of random goals, or replay recorded builds."""
    checkpoint: str = "results/o2p2_medium.pt"
    "the model that plans the builds"
    out: str = "runs/planner_pairs"
    "dataset folder (data.py's format: shards + config.json); an interrupted collection resumes here"
    goals: int = 40
    "random goal structures to build"
    min_blocks: int = 3
    "fewest blocks in a goal"
    max_blocks: int = 9
    "most blocks in a goal (a scene holds at most K_MAX = 10 objects)"
    seed: int = 1000
    "goal i is data.random_goal(Generator([seed, 31, i])) and is planned with Generator([seed, 32, i])"
    iters: int = 3
    "CEM iterations per action"
    samples: int = 300
    "samples per CEM iteration"
    search: str = "mix"
    "cem | per-goal | mix (even goals cem, odd goals per-goal)"
    elites: int = 3
    "kind-1 pairs per step: the search's best distinct actions other than the chosen one"
    goals_per_shard: int = 5
    "builds per shard file"
    workers: int = 2
    "processes, one build at a time each"
    threads: int = 1
    "torch CPU threads per worker"
    replay: str = ""
    "instead of collecting: a plan.py output folder whose builds are replayed as pairs, and the model's error printed"
    reference: int = 300
    "--replay: pairs of the training sampling (data.sample_pair, seed 99) to compare with (0: none)"


PRESETS = {"tiny": dict(checkpoint="runs/tiny/ckpt.pt", goals=2, max_blocks=4, iters=2, samples=60,
                        goals_per_shard=1, workers=1, out="runs/planner_pairs_tiny", reference=32)}
_DEFINING = ("seed", "min_blocks", "max_blocks", "iters", "samples", "search", "elites", "goals_per_shard")


# ----------------------------------------------------------------------------------------------
# The pairs of one build
# ----------------------------------------------------------------------------------------------
def expert_next(goal: list[Block], aimed: list[int], prefer: int) -> int | None:
    """The goal block a correct build places next: one not yet aimed at whose supports all are
    (``prefer``, the planner's own g_t, when it qualifies; else the lowest).

    >>> goal = [Block("cube", [0, 0, -0.1]), Block("cube", [0, 0, 0.7])]
    >>> expert_next(goal, [], prefer=1), expert_next(goal, [0], prefer=1), expert_next(goal, [0, 1], prefer=0)
    (0, 1, None)
    """
    below = supports(goal)
    ready = [k for k in range(len(goal)) if k not in aimed and below[k] <= set(aimed)]
    if not ready:
        return None
    return prefer if prefer in ready else min(ready, key=lambda k: goal[k].pos[2])


def distinct_elites(samples: np.ndarray, d: np.ndarray, chosen: np.ndarray, n: int, sep: float = 0.15) -> list[np.ndarray]:
    """The ``n`` lowest-cost samples (M, 8) that differ from the chosen action and from each other
    (another shape, or more than ``sep`` apart in x, y or z).

    >>> a = np.zeros((4, 8)); a[1, 1] = 0.1; a[2, 1] = 1.0; a[3, 0] = 1
    >>> [e[:2].tolist() for e in distinct_elites(a, np.arange(4.0), a[0], 2)]
    [[0.0, 1.0], [1.0, 0.0]]
    """
    picked = [chosen]
    for i in np.argsort(d, kind="stable"):
        a = samples[i]
        if all(a[plan.A_SHAPE] != b[plan.A_SHAPE] or np.abs(a[plan.A_XYZ] - b[plan.A_XYZ]).max() > sep for b in picked):
            picked.append(a)
            if len(picked) > n:
                break
    return picked[1:]


def held_moved(p: dict) -> float:
    """How far the held block (object 0) went between I0 and I1."""
    return float(np.linalg.norm(p["S1"][0].pos - p["S0"][0].pos))


def stored(p: dict, **extra) -> dict:
    """A pair as the shards store it: padded to K_MAX objects, with ``extra`` fields and ``moved``."""
    q = data.pad_pair(p, K_MAX)
    q.update(extra)
    q["moved"] = np.float32(held_moved(p))
    return q


def build_pairs(ep: plan.Episode, world: data.World, elites: int) -> list[dict]:
    """Run one build (``ep.run``) and return its padded pairs, each with ``kind``, ``step``, ``moved``."""
    goal = ep.goal["blocks"]
    state = dict(before=[], aimed=[])
    pairs = []

    def on_step(step):
        before, aimed = state["before"], state["aimed"]
        held = [(0, step["action"])] + [(1, a) for a in distinct_elites(step["samples"], step["d_all"], step["action"], elites)]
        k = expert_next(goal, aimed, prefer=step["goal_object"])
        if k is not None:
            held.append((2, data.true_action(goal[k])))
        for kind, a in held:
            p = data.drop_pair(world, before, plan.action_block(a))
            pairs.append(stored(p, kind=np.int8(kind), step=np.int16(len(aimed))))
        state["before"], state["aimed"] = list(ep.placed), aimed + [step["goal_object"]]

    ep.run(on_step=on_step)
    return pairs


# ----------------------------------------------------------------------------------------------
# Collection: shards of builds, in worker processes, resumable
# ----------------------------------------------------------------------------------------------
_WORKER = {}


def _worker(cfg: CollectConfig):
    if "learned" not in _WORKER:
        torch.set_num_threads(cfg.threads)
        _WORKER["learned"] = plan.Learned(train.load_model(cfg.checkpoint), True, "cpu", 500, "fp32")
        _WORKER["renderer"] = plan.SegmentRenderer()
        _WORKER["world"] = data.World(K_MAX)
    return _WORKER


def plan_config(cfg: CollectConfig, i: int) -> plan.PlanConfig:
    search = cfg.search if cfg.search != "mix" else ("cem", "per-goal")[i % 2]
    return replace(plan.PlanConfig(), checkpoint=cfg.checkpoint, iters=cfg.iters, samples=cfg.samples, search=search,
                   threads=cfg.threads)


def goal_of(cfg: CollectConfig, i: int) -> dict:
    rng = np.random.default_rng([cfg.seed, 31, i])
    n = int(rng.integers(cfg.min_blocks, cfg.max_blocks + 1))
    for tries in range(max(12, 3 * (n - cfg.min_blocks + 1))):  # a dead end: another draw, every third a block fewer
        try:
            return dict(data.random_goal(rng, max(n - tries // 3, cfg.min_blocks)), id=f"random{i}")
        except UserError:
            continue
    raise UserError(f"no stable structure of {cfg.min_blocks}-{n} blocks for goal {i}: try another --seed")


def _collect_shard(args) -> tuple[int, int, float, dict]:
    cfg, s, path = args
    w = _worker(cfg)
    t0, pairs, built = time.time(), [], 0
    for i in range(s * cfg.goals_per_shard, min((s + 1) * cfg.goals_per_shard, cfg.goals)):
        goal = goal_of(cfg, i)
        pcfg = plan_config(cfg, i)
        ep = plan.Episode("ours", goal, pcfg, np.random.default_rng([cfg.seed, 32, i]), w["learned"], w["renderer"])
        pairs += build_pairs(ep, w["world"], cfg.elites)
        built += plan.score_build(goal["blocks"], ep.placed)["success"]
    data.write_shard(path, pairs)
    kinds = np.array([p["kind"] for p in pairs])
    moved = np.array([p["moved"] for p in pairs])
    return s, len(pairs), time.time() - t0, dict(built=built, falls=int((moved > FALL).sum()),
                                                 many=int(sum(p["valid"].sum() > 5 for p in pairs)),
                                                 per_kind=[int((kinds == k).sum()) for k in range(3)])


def check_collect(cfg: CollectConfig) -> None:
    if cfg.goals <= 0 or cfg.goals_per_shard <= 0 or cfg.workers <= 0 or cfg.elites < 0:
        raise UserError("--goals, --goals-per-shard and --workers must be positive, --elites at least 0")
    if not 1 <= cfg.min_blocks <= cfg.max_blocks <= K_MAX - 1:
        raise UserError(f"need 1 <= --min-blocks <= --max-blocks <= {K_MAX - 1} (a scene holds {K_MAX} objects), "
                        f"got {cfg.min_blocks} and {cfg.max_blocks}")
    if cfg.search not in ("cem", "per-goal", "mix"):
        raise UserError(f"--search must be cem, per-goal or mix, not {cfg.search!r}")


def model_size(checkpoint: str) -> dict:
    return train.read_weights(checkpoint)["model_config"]


def collect(cfg: CollectConfig) -> dict:
    """Write the pairs of ``cfg.goals`` builds under ``cfg.out``; finished shards are kept (resume)."""
    check_collect(cfg)
    out = Path(cfg.out)
    size = model_size(cfg.checkpoint)
    meta_path = out / "config.json"
    meta = dict(source="experiments.planner_pairs", K=K_MAX, **{k: getattr(cfg, k) for k in _DEFINING},
                checkpoint=cfg.checkpoint, model_config=size, goals=cfg.goals, files=[], n=0, stats={})
    if meta_path.exists():
        old = json.loads(meta_path.read_text())
        if old.get("source") != meta["source"]:
            raise UserError(f"{out} holds another dataset (not a planner_pairs collection): use another --out")
        if old["model_config"] != size:
            raise UserError(f"{out} was collected with a model of size {old['model_config']} ({old['checkpoint']}), "
                            f"but {cfg.checkpoint} is of size {size}: use another --out for another model")
        diff = {k: (old[k], getattr(cfg, k)) for k in _DEFINING if old[k] != getattr(cfg, k)}
        if diff:
            raise UserError(f"{out} was collected with other settings {diff} (stored, asked): use another --out")
        meta.update(files=old["files"], n=old["n"], stats=old["stats"])
    n_shards = -(-cfg.goals // cfg.goals_per_shard)
    todo = [(cfg, s, out / f"shard_{s:05d}.npz") for s in range(n_shards) if f"shard_{s:05d}.npz" not in meta["files"]]
    if len(todo) < n_shards:
        print(f"resuming: {n_shards - len(todo)} of {n_shards} shards already in {out}")
    out.mkdir(parents=True, exist_ok=True)
    util.write_json(meta_path, meta)
    prog = util.Progress(n_shards, start=n_shards - len(todo), unit="shards", every=10.0, name="shards")
    t0, new = time.time(), 0
    with util.worker_map(_collect_shard, todo, cfg.workers) as results:
        for s, n, sec, st in results:
            new += n
            meta["files"] = sorted(meta["files"] + [f"shard_{s:05d}.npz"])
            meta["n"] += n
            meta["stats"][str(s)] = dict(pairs=n, seconds=round(sec, 1), **st)
            util.write_json(meta_path, meta)  # atomic: the shard is listed only once it is on disk
            prog.update(len(meta["files"]), force=True, pairs=meta["n"], rate=f"{new / (time.time() - t0) * 3600:.0f}/h")
    st = list(meta["stats"].values())
    n = max(meta["n"], 1)
    summary = dict(pairs=meta["n"], builds=cfg.goals, built=sum(x["built"] for x in st),
                   falls=sum(x["falls"] for x in st) / n, many_objects=sum(x["many"] for x in st) / n,
                   per_kind=[sum(x["per_kind"][k] for x in st) for k in range(3)],
                   pairs_per_hour=sum(x["pairs"] for x in st) / max(sum(x["seconds"] for x in st), 1e-9) * 3600 * cfg.workers)
    print(f"planner pairs {summary['pairs']} from {cfg.goals} builds ({summary['built']} built)  kinds chosen/elite/expert "
          f"{'/'.join(map(str, summary['per_kind']))}  falls > {FALL} {100 * summary['falls']:.1f}%  "
          f"> 5 objects {100 * summary['many_objects']:.1f}%  rate {summary['pairs_per_hour']:.0f} pairs/h with {cfg.workers} workers")
    print(f"dataset {out}  pairs {meta['n']}  shards {len(meta['files'])}")
    return summary


# ----------------------------------------------------------------------------------------------
# The diagnostic: the model's error on the planner's own steps
# ----------------------------------------------------------------------------------------------
def replay_pairs(records: list[dict], world: data.World) -> list[dict]:
    """Each recorded build step by step: the chosen block held over the blocks placed before it (kind 0)."""
    out = []
    for r in records:
        placed: list[Block] = []
        for a in r["actions"]:
            act = np.array([data.SHAPES.index(a["shape"]), a["x"], a["y"], a["z"], a["yaw"], *a["rgb"]])
            p = data.drop_pair(world, placed, plan.action_block(act))
            out.append(stored(p))
            placed = list(p["S1"][1:]) + [p["S1"][0]]  # World.drop's order: the placed blocks, then the new one
    return out


def arrays_of(pairs: list[dict]) -> dict[str, np.ndarray]:
    return {k: np.stack([p[k] for p in pairs]) for k in pairs[0]}


def error_line(model, d: dict, label: str) -> str:
    """mse_I1 (and the no-physics render's) over all pairs, > 5 objects, and falls."""
    P = train.Pairs.from_arrays(d)
    parts = [("pairs", np.arange(P.n)), ("> 5 objects", np.flatnonzero(d["valid"].sum(1) > 5)),
             (f"falls > {FALL}", np.flatnonzero(d["moved"] > FALL))]
    cells = []
    for name, idx in parts:
        if len(idx) == 0:
            cells.append(f"{name} 0")
            continue
        m = train.evaluate(model, P, idx, "cpu")
        cells.append(f"{name} {len(idx)}  mse_I1 {m['mse_I1']:.5f} (no physics {m['mse_I1_nophysics']:.5f})")
    return f"{label}  " + "  |  ".join(cells)


def replay(cfg: CollectConfig) -> list[str]:
    torch.set_num_threads(cfg.threads)
    model = train.load_model(cfg.checkpoint)
    world = data.World(K_MAX)
    steps = replay_pairs(load_records(cfg.replay), world)
    if not steps:
        raise UserError(f"the build records under {cfg.replay} hold no actions to replay")
    lines = [error_line(model, arrays_of(steps), f"replay {cfg.replay}")]
    print(lines[-1])
    if cfg.reference > 0:  # the training sampling, for comparison
        ref = [stored(data.sample_pair(world, np.random.default_rng([99, i]))) for i in range(cfg.reference)]
        lines.append(error_line(model, arrays_of(ref), f"training sampling ({cfg.reference} pairs, seed 99)"))
        print(lines[-1])
    return lines


def main(argv=None):
    cfg = util.cli(CollectConfig, PRESETS, argv, description=__doc__.split("\n")[0])
    replay(cfg) if cfg.replay else collect(cfg)


if __name__ == "__main__":
    util.main_guard(main)
