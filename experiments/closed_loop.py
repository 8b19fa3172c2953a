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
    placement  the right shape, but block_error(built_t, goal_{g_t}) >= threshold, mostly position
    colour     the same, mostly colour (the rgb term of block_error is the larger)

"Rests on": goal block k's bottom is within ``tol`` of goal block j's top, and their axis-aligned
footprints (half sizes from data.HALF, yaw ignored) overlap.  The built blocks are read in their
final state, so a block knocked off later is charged to the step that placed it.  A failed build
whose steps all pass these checks is labelled ``other`` (the final greedy matching disagrees).
"""
from __future__ import annotations

import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np

import util
from data import HALF, Block

LABELS = ("order", "shape", "placement", "colour", "other")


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
            return dict(label="placement" if e_pos >= e_rgb else "colour", step=t)
    return dict(label="other", step=None)


def shares(records: list[dict], threshold: float = 0.2) -> dict:
    """Counts of first-error labels over failed builds, how many builds hold any out-of-order step,
    and how many failed builds end with a block of the wrong shape (``shapes_ok`` false)."""
    labels = Counter(classify_build(r, threshold)["label"] for r in records)
    has_order = [any(out_of_order([Block(**b) for b in r["goal"]], [int(a["goal_object"]) for a in r["actions"]]))
                 for r in records]  # one check per build, shared by both counts below
    failed = len(records) - labels.pop(None, 0)
    return dict(builds=len(records), failed=failed, first_error={k: labels.get(k, 0) for k in LABELS},
                builds_with_order_error=sum(has_order),
                built_with_order_error=sum(r["success"] and o for r, o in zip(records, has_order)),
                failed_with_wrong_shape=sum(not r["success"] and not r.get("shapes_ok", True) for r in records))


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
    """One closed-loop line per plan.py run folder (with its search and order), then the teacher-forced lines."""
    out = [f"closed-loop --search {flag_of(f)} --order {flag_of(f, 'order', 'greedy')} ({f}): "
           + line(shares(load_records(f), threshold)) for f in folders]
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
