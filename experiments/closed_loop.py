"""experiments/closed_loop.py -- why a closed-loop build failed: the first step that went wrong.

    python -m experiments.closed_loop runs/plan/ours          # shares over every build of a plan.py run
    python -m experiments.closed_loop runs/plan/ours runs/plan/ours-per-goal --diagnose runs/plan/diagnose/diagnose.json

The second form prints one line per run, labelled with the search it ran (plan.py --search, read
from the run's summary), and the teacher-forced shares of experiments/diagnose.py beside them.

Algorithm 1 (Sec. 2.5) builds a goal one block at a time; each step's record names the goal object
it was aimed at, g_t (line 14's g_m*).  A teacher-forced diagnosis (experiments/diagnose.py) only
sees states of a bottom-up rebuild.  This one reads finished builds, so it sees the states the
planner made itself.  For a failed build, the first step t (in execution order) that is wrong gets
one label:

    order      g_t rests on a goal block that no earlier step aimed at (placed before its support)
    shape      the block placed at step t is not g_t's shape
    fell       the right shape, but block_error(built_t, goal_{g_t}) >= threshold, mostly position,
               and the block settled more than half a block (0.4) away from where it was released:
               0.4 across (x, y), or 0.4 below both its release and its goal height (it tipped,
               slid or fell off, or was knocked down later)
    missed     the same, but it rests where it was released: the place itself was wrong
    colour     the right place, mostly colour (the rgb term of block_error is the larger)

A block that fell is then replayed in MuJoCo (``support_off``): its goal block dropped at exactly
its goal pose onto the blocks as they were built below it.  If that falls too, the blocks below
were off (within the metric's threshold, but not where this block needs them), and no better
release of this block alone would have stood; if it stands, this block's own release was wrong.

"Rests on": goal block k's bottom is within ``tol`` of goal block j's top, and their axis-aligned
footprints (half sizes from data.HALF, yaw ignored) overlap.  The built blocks are read in their
final state, so a block knocked off later is charged to the step that placed it.  A failed build
whose steps all pass these checks is labelled ``other`` (the final greedy matching disagrees).

The record line (runs whose records keep the hand's release poses) says how often a block came to
rest away from where the hand let it go, which is where ``--hand-lift``'s record goes wrong.

The depth line reads every step of every build: the correlation of the action's y (depth) with its
goal block's y, by the goal block's height (floor z < 0.3, middle 0.3-1.2, above 1.2), the mean
y - goal y there (negative: behind the goal), and of the blocks that fell, how many were released
more than 0.3 behind their goal.
"""
from __future__ import annotations

import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np

import util
from data import HALF, Block

LABELS = ("order", "shape", "fell", "missed", "colour", "other")
HALF_BLOCK = 0.4  # "fell": settled more than this from where it was released
BANDS = (("floor", -9.0, 0.3), ("middle", 0.3, 1.2), ("above 1.2", 1.2, 99.0))  # goal heights of the depth line


def supports(blocks: list[Block], tol: float = 0.15) -> list[set[int]]:
    """below[k] = the goal blocks that block k rests on.

    >>> base, top = Block("cube", [0, 0, -0.1]), Block("cube", [0.2, 0, 0.7])
    >>> supports([top, base, Block("cube", [1.5, 0, -0.1])])
    [{1}, set(), set()]
    """
    below = []
    for k, a in enumerate(blocks):
        bottom = a.pos[2] - HALF[a.shape][2]
        below.append({j for j, b in enumerate(blocks) if j != k and abs(bottom - (b.pos[2] + HALF[b.shape][2])) < tol
                      and abs(a.pos[0] - b.pos[0]) < HALF[a.shape][0] + HALF[b.shape][0] - 0.05
                      and abs(a.pos[1] - b.pos[1]) < HALF[a.shape][1] + HALF[b.shape][1] - 0.05})
    return below


def out_of_order(goal: list[Block], aimed: list[int]) -> list[bool]:
    """For each step t: does g_t rest on a goal block that no earlier step aimed at?

    >>> goal = [Block("cube", [0, 0, -0.1]), Block("cube", [0, 0, 0.7])]
    >>> out_of_order(goal, [1, 0]), out_of_order(goal, [0, 1])
    ([True, False], [False, False])
    """
    below = supports(goal)
    return [bool(below[g] - set(aimed[:t])) for t, g in enumerate(aimed)]


def fell(action: dict, built: Block, goal: Block) -> bool:
    """Did the block settle more than half a block from its release: 0.4 across, or 0.4 below both
    the release and the goal height?

    >>> goal = Block("cube", [0, 0, 1.5])
    >>> fell(dict(x=0, y=-0.4, z=1.5), Block("cube", [0, -1.9, -0.1]), goal)   # toppled backward to the floor
    True
    >>> fell(dict(x=0.5, y=0, z=1.5), Block("cube", [0.5, 0, 1.5]), goal)      # rests where it was released
    False
    """
    dxy = np.hypot(built.pos[0] - action["x"], built.pos[1] - action["y"])
    return bool(dxy > HALF_BLOCK or built.pos[2] < min(action["z"], goal.pos[2]) - HALF_BLOCK)


def support_off(r: dict, t: int) -> bool:
    """Would step t's goal block fall too if dropped at exactly its goal pose onto the blocks built
    before it (read in their final state)?  The replay of a block that fell.

    >>> goal = [Block("cube", [0, 0, -0.1]), Block("cube", [0, 0, 0.7])]
    >>> r = dict(goal=[b.to_json() for b in goal], actions=[dict(goal_object=0), dict(goal_object=1)])
    >>> support_off(dict(r, built=[goal[0].to_json()]), 1), support_off(dict(r, built=[Block("cube", [0.6, 0, -0.1]).to_json()]), 1)
    (False, True)
    """
    from data import scene_world
    g = Block(**r["goal"][int(r["actions"][t]["goal_object"])])
    after = scene_world(len(r["goal"]) + 1).drop([Block(**b) for b in r["built"][:t]], g)[-1]
    return fell(dict(zip("xyz", g.pos)), after, g)  # released at its goal pose


def classify_build(r: dict, threshold: float = 0.2) -> dict:
    """A build record (plan.py's SET/ID.json) -> dict(label, step); label None for a success.

    A hand-made build that placed the upper block first:
    >>> goal = [Block("cube", [0, 0, -0.1], rgb=[1, 0, 0]), Block("cube", [0, 0, 0.7], rgb=[0, 0, 1])]
    >>> built = [Block("cube", [0, 0, -0.1], rgb=[0, 0, 1]), Block("cube", [0, 0, 0.7], rgb=[1, 0, 0])]
    >>> r = dict(success=False, goal=[b.to_json() for b in goal], built=[b.to_json() for b in built],
    ...          actions=[dict(goal_object=1), dict(goal_object=0)])
    >>> classify_build(r)
    {'label': 'order', 'step': 0}
    """
    if r["success"]:
        return dict(label=None, step=None)
    goal = [Block(**b) for b in r["goal"]]
    built = [Block(**b) for b in r["built"]]
    aimed = [int(a["goal_object"]) for a in r["actions"]]
    order = out_of_order(goal, aimed)
    for t, g in enumerate(aimed):
        if order[t]:
            return dict(label="order", step=t)
        if t >= len(built):
            break
        a, b = built[t], goal[g]
        if a.shape != b.shape:
            return dict(label="shape", step=t)
        e_pos, e_rgb = float(np.mean((a.pos - b.pos) ** 2)), float(np.mean((a.rgb - b.rgb) ** 2))
        if e_pos + e_rgb >= threshold:
            if e_pos < e_rgb:
                return dict(label="colour", step=t)
            a = r["actions"][t]
            moved = "x" in a and fell(a, built[t], b)  # records without the action's pose: "missed"
            return dict(label="fell" if moved else "missed", step=t)
    return dict(label="other", step=None)


def shares(records: list[dict], threshold: float = 0.2) -> dict:
    """Counts of first-error labels over failed builds, how many builds hold any out-of-order step,
    and how many failed builds end with a block of the wrong shape (``shapes_ok`` false)."""
    first = [classify_build(r, threshold) for r in records]
    labels = Counter(c["label"] for c in first)
    off = sum(support_off(r, c["step"]) for r, c in zip(records, first) if c["label"] == "fell")
    has_order = [any(out_of_order([Block(**b) for b in r["goal"]], [int(a["goal_object"]) for a in r["actions"]]))
                 for r in records]  # one check per build, shared by both counts below
    failed = len(records) - labels.pop(None, 0)
    return dict(builds=len(records), failed=failed, first_error={k: labels.get(k, 0) for k in LABELS},
                builds_with_order_error=sum(has_order),
                built_with_order_error=sum(r["success"] and o for r, o in zip(records, has_order)),
                failed_with_wrong_shape=sum(not r["success"] and not r.get("shapes_ok", True) for r in records),
                fell_support_off=off)


def depth(records: list[dict]) -> dict:
    """The depth line's figures over every step of ``records`` (those that carry the action's pose):
    per band of goal height, n, the correlation of the action's y with the goal's y and the mean
    y - goal y; and the fallen blocks, with how many were released more than 0.3 behind their goal.

    >>> g = [Block("cube", [0, -0.2, -0.1]), Block("cube", [0, -0.3, 1.5])]
    >>> acts = [dict(x=0, y=-0.2, z=-0.1, goal_object=0), dict(x=0, y=-0.7, z=1.5, goal_object=1)]
    >>> r = dict(goal=[b.to_json() for b in g], built=[g[0].to_json(), Block("cube", [0, -1.9, -0.1]).to_json()], actions=acts)
    >>> d = depth([r]); d["fallen"], d["fallen_behind"], d["bands"]["above 1.2"]["dy"]
    (1, 1, -0.4)
    """
    ys, fallen, behind = [], 0, 0
    for r in records:
        goal, built = [Block(**b) for b in r["goal"]], [Block(**b) for b in r["built"]]
        for t, a in enumerate(r["actions"]):
            if "y" not in a:
                continue
            g = goal[int(a["goal_object"])]
            ys.append((float(a["y"]), float(g.pos[1]), float(g.pos[2])))
            if t < len(built) and fell(a, built[t], g):
                fallen += 1
                behind += float(a["y"]) - float(g.pos[1]) < -0.3
    y = np.array(ys).reshape(-1, 3)  # (steps, 3): action y, goal y, goal z
    bands = {}
    for name, lo, hi in BANDS:
        m = (y[:, 2] >= lo) & (y[:, 2] < hi)
        a, g = y[m, 0], y[m, 1]
        corr = float(np.corrcoef(a, g)[0, 1]) if m.sum() > 2 and a.std() > 0 and g.std() > 0 else float("nan")
        bands[name] = dict(n=int(m.sum()), corr=round(corr, 3), dy=round(float((a - g).mean()), 3) if m.any() else float("nan"))
    return dict(bands=bands, fallen=fallen, fallen_behind=int(behind))


def depth_line(d: dict) -> str:
    return ("depth: corr(action y, goal y) " + "  ".join(f"{k} {v['corr']:.2f} (n {v['n']}, mean y - goal y {v['dy']:+.2f})"
                                                      for k, v in d["bands"].items())
            + f"  |  fallen blocks {d['fallen']}, released more than 0.3 behind their goal {d['fallen_behind']}")


def record(records: list[dict], far: float = 0.3) -> dict:
    """How far the hand's record (plan.py's ``Episode.released``, the pose each block was let go at)
    lies from where the block came to rest: over every placed block of the ``records`` that carry
    it, the blocks more than 0.1 and more than ``far`` off (largest |x|, |y| or |z| difference),
    and the builds with a block before the last more than ``far`` off (later lifts read a wrong
    record there), with how many of them failed.

    >>> r = dict(success=False, built=[dict(shape="cube", pos=[0, 0, -0.1]), dict(shape="cube", pos=[1, 0, -0.1])],
    ...          released=[dict(shape="cube", pos=[0, 0, 0.5]), dict(shape="cube", pos=[1, 0, 0.0])])
    >>> record([r])
    {'blocks': 2, 'off_01': 1, 'off_far': 1, 'builds_broken': 1, 'broken_failed': 1}
    """
    out = dict(blocks=0, off_01=0, off_far=0, builds_broken=0, broken_failed=0)
    for r in records:
        if "released" not in r:
            continue
        off = [float(np.abs(np.asarray(a["pos"]) - np.asarray(b["pos"])).max()) for a, b in zip(r["released"], r["built"])]
        out["blocks"] += len(off)
        out["off_01"] += sum(e > 0.1 for e in off)
        out["off_far"] += sum(e > far for e in off)
        broken = any(e > far for e in off[:-1])
        out["builds_broken"] += broken
        out["broken_failed"] += broken and not r["success"]
    return out


def record_line(d: dict, far: float = 0.3) -> str:
    return (f"hand's record: blocks {d['blocks']}, released more than 0.1 from where they rest {d['off_01']}, more than "
            f"{far:g} {d['off_far']}  |  builds with such a block before the last {d['builds_broken']} (failed {d['broken_failed']})")


def load_records(folder) -> list[dict]:
    """Every SET/ID.json build record under a plan.py output folder."""
    paths = sorted(p for p in Path(folder).glob("*/*.json"))
    if not paths:
        raise util.UserError(f"no build records (SET/ID.json) under {folder}: run `python plan.py --out {folder}` first")
    return [json.loads(p.read_text()) for p in paths]


def line(s: dict) -> str:
    fe = s["first_error"]
    n = max(s["failed"], 1)
    return (f"closed-loop builds {s['builds']}  failed {s['failed']}  ended by an out-of-order step {fe['order']}  first error: "
            + "  ".join(f"{k} {fe[k]} ({100 * fe[k] / n:.0f}%)" for k in LABELS)
            + f"  |  fell on supports that were off (at its goal pose it falls too) {s.get('fell_support_off', 0)}/{fe['fell']}"
            + f"  |  builds with an out-of-order step {s['builds_with_order_error']}/{s['builds']}"
            + f"  |  failed builds holding a block of the wrong shape {s['failed_with_wrong_shape']}/{s['failed']}")


def flag_of(folder, key: str = "search", default: str = "cem") -> str:
    """The plan.py flag ``key`` (--search, --order) a plan.py run used, from its summary*.json
    (runs made before the flag existed: ``default``)."""
    for p in sorted(Path(folder).glob("summary*.json")):
        return json.loads(p.read_text()).get(key, default)
    return default


def teacher_forced_line(path) -> str:
    """experiments/diagnose.py's shares (a diagnose.json) as one line."""
    path = Path(path)
    if not path.exists():
        raise util.UserError(f"no {path}: run `python -m experiments.diagnose --out {path.parent}` first")
    d = json.loads(path.read_text())
    b = d["blame"]
    return (f"teacher-forced --search {d.get('search', 'cem')} ({path}, {len(d['steps'])} steps): "
            + "  ".join(f"{k} {100 * v:.0f}%" for k, v in b.items()))


def report(folders, diagnose_paths=(), threshold: float = 0.2) -> list[str]:
    """Two closed-loop lines per plan.py run folder (its first errors, with its search and order; its
    depth line), then the teacher-forced lines."""
    out = []
    for f in folders:
        recs = load_records(f)
        out += [f"closed-loop --search {flag_of(f)} --order {flag_of(f, 'order', 'greedy')} ({f}): "
                + line(shares(recs, threshold)), f"closed-loop ({f}) " + depth_line(depth(recs))]
        if any("released" in r for r in recs):  # plan.py runs that kept the hand's record
            out.append(f"closed-loop ({f}) " + record_line(record(recs)))
    return out + [teacher_forced_line(p) for p in diagnose_paths]


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    diag = []
    while "--diagnose" in argv:
        i = argv.index("--diagnose")
        if i + 1 >= len(argv):
            raise util.UserError("--diagnose needs a path to a diagnose.json (experiments/diagnose.py's output)")
        diag.append(argv.pop(i + 1))
        argv.pop(i)
    if not argv or any(a.startswith("-") for a in argv):
        raise util.UserError("usage: python -m experiments.closed_loop RUN_DIR [RUN_DIR ...] [--diagnose DIAGNOSE_JSON] "
                             "(plan.py --out folders)")
    for text in report(argv, diag):
        print(text)


if __name__ == "__main__":
    util.main_guard(main)
