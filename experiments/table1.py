"""experiments/table1.py -- Table 1 of O2P2 (Janner et al., ICLR 2019, Sec. 3.2): the accuracy of each
planning method on the goal towers, built with plan.py's Algorithm 1.

    python -m experiments.table1 --goals goals --limit 10 --table-methods ours   # Ours on the 60 goals of the README
    python -m experiments.table1 --paper --limit 10 --table-methods nophysics,ours,ours:per-goal

Every entry of --table-methods, METHOD or METHOD:SEARCH (plan.py's --search for that row), runs
``plan.run`` on each tower set (per-goal results under runs/plan/METHOD or runs/plan/METHOD-SEARCH),
and one markdown table is printed and written to --table-out, with a json of its cells and config
and the accuracy-vs-threshold plot (TABLE_accuracy.png) beside it.  One row per entry: successes
per set, seconds per action, and the closed-loop first errors of its failed builds
(experiments/closed_loop.py).  ``--order bottom-up`` (plan.py's line-14 order, not the paper's)
applies to every row and is named in each row and folder.  ``savp`` in --table-methods adds the column that
``python -m experiments.unet_baseline --table`` built (read from --savp-dir; experiments/unet_baseline.py).  The
default goes under runs/; ``--table-out results/table1.md`` refreshes the committed table.  The
bare command runs No physics and Ours on 3 goals per set (about 5 minutes on 2 cores).
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import data
import util
import plan
from util import UserError
from experiments import closed_loop
from experiments.common import tower_sets
from plan import run

PLAN_DEFAULTS = {**asdict(plan.PlanConfig()), "footprint": False}  # what a summary written before a field existed ran with
TABLE_NAMES = {"nophysics": "No physics", "ours": "Ours", "oracle-pixels": "Oracle (pixels)",
               "oracle-objects": "Oracle (objects)"}
PAPER_TABLE1 = {"nophysics": 0, "savp": 24, "ours": 76, "oracle-pixels": 71, "oracle-objects": 92}


@dataclass
class Table1Config(plan.PlanConfig):
    """Table 1: every method of --table-methods over the tower sets of --goals."""
    goals: str = "goals"
    "a folder of goal sets (the six tower sets of Table 1 are taken from it), or one set"
    limit: int = 3
    "build at most this many goals per set (0 = all)"
    table_methods: str = "nophysics,ours"
    "methods, comma-separated (of ours, nophysics, oracle-pixels, oracle-objects)"
    table_out: str = "runs/plan/table1.md"
    "where the markdown table goes (its json beside it); --table-out results/table1.md refreshes the committed one"
    table_sets: str = ""
    "sets, comma-separated names (empty = the six tower sets of Table 1 found under --goals)"
    savp_dir: str = "runs/savp/table"
    "where `python -m experiments.unet_baseline --table` wrote its builds (the savp row, when --table-methods names savp)"
    reuse: bool = False
    "read a set's builds from OUT/ROW/ when an earlier run made them with the same checkpoint, goals and search (rows can then run as parallel processes and be joined)"


REUSE_KEYS = ("checkpoint", "search", "iters", "samples", "elite_frac", "oracle_iters", "oracle_samples", "footprint",
              "seed", "threshold", "order", "hand_lift")
RETIRED = dict(action_range="train", goal_source="files", extra_terms=False, oracle_shadows=False,
               shadows=False)  # fields of summaries written before these variants left plan.py (a728ab4): reused only at these values


def covers(made: dict, want: dict) -> bool:
    """Whether a run of goals made["first"] .. (+ made["limit"]; 0 = all) holds every goal of ``want``'s range
    (goal j is planned with Generator([seed, j]) whatever the range, so a subset's builds are the same).

    >>> covers(dict(first=0, limit=10), dict(first=0, limit=3)), covers(dict(first=0, limit=3), dict(first=0, limit=10))
    (True, False)
    """
    if made.get("first", 0) > want["first"]:
        return False
    return not made.get("limit") or (bool(want["limit"]) and made["first"] + made["limit"] >= want["first"] + want["limit"])


def reusable(cfg: Table1Config, folder: Path, s: Path, m: str, search: str) -> dict | None:
    """The stored summary of set ``s`` in ``folder`` when --reuse is on and it was made the same way."""
    f = folder / f"summary_{s.name}.json"
    if not cfg.reuse or not f.exists():
        return None
    summ = json.loads(f.read_text())
    want = {**asdict(cfg), "method": m, "search": search}
    same = (all(summ["config"].get(k, PLAN_DEFAULTS.get(k)) == want.get(k) for k in REUSE_KEYS) and summ.get("method") == m
            and all(summ["config"].get(k, v) == v for k, v in RETIRED.items()))
    return summ if same and covers(summ["config"], want) else None


def entries(cfg: Table1Config) -> list[tuple[str, str, str]]:
    """--table-methods as (method, search, folder name) per row; METHOD alone runs --search.  An
    --order other than greedy (the paper's line 14) is in every folder name.

    >>> entries(Table1Config(table_methods="ours,ours:per-goal"))
    [('ours', 'cem', 'ours'), ('ours', 'per-goal', 'ours-per-goal')]
    >>> entries(Table1Config(table_methods="ours:per-goal", order="bottom-up"))
    [('ours', 'per-goal', 'ours-per-goal-bottom-up')]
    """
    tail = ("" if cfg.order == "greedy" else f"-{cfg.order}") + ("-lift" if cfg.hand_lift else "")  # --hand-lift too
    out = []
    for tok in (t.strip() for t in cfg.table_methods.split(",") if t.strip()):
        m, _, search = tok.partition(":")
        if m == "savp":
            out.append(("savp", "", "savp"))
            continue
        plan.check_method(m)
        if search and search not in plan.SEARCHES:
            raise UserError(f"--table-methods {tok}: unknown search {search!r}: use one of {', '.join(plan.SEARCHES)}")
        out.append((m, search or cfg.search, (f"{m}-{search}" if search else m) + tail))
    return out


def row_name(m: str, search: str, explicit: bool, order: str = "greedy") -> str:
    return "SAVP (stand-in)" if m == "savp" else (TABLE_NAMES[m] + (f", {search}" if explicit else "")
                                                  + (f", {order} order" if order != "greedy" else ""))


def records(folder: Path, set_dir: Path, goals: list[dict]) -> list[dict]:
    """The build records (plan.py's SET/ID.json) of exactly these goals."""
    paths = [folder / set_dir.name / f"{g['id']}.json" for g in goals]
    missing = [str(p) for p in paths if not p.exists()]
    if missing:
        raise UserError(f"no build record {missing[0]}" + (" (run `python -m experiments.unet_baseline --table` with the "
                                                           "same --goals and --limit first)" if "savp" in str(folder) else ""))
    return [json.loads(p.read_text()) for p in paths]


def accuracy_plot(curves: dict[str, list]) -> "np.ndarray":
    """Accuracy (0-1) against the threshold, one line per row, thresholds evenly spaced (plan.THRESHOLDS)."""
    return util.line_plot({k: (list(range(len(c))), [a for _, a in c]) for k, c in curves.items()}, log=False)


def table(cfg: Table1Config, path: str = "") -> str:
    """Table 1: every entry of --table-methods over the tower sets; one markdown row each (written
    to ``path``, default --table-out).  Returns the first row."""
    path = path or cfg.table_out
    rows_in = entries(cfg)
    sets = tower_sets(cfg.goals, cfg.table_sets)  # the paper's six tower sets, unless named
    goals = {s: data.load_goals(s)[cfg.first: cfg.first + cfg.limit if cfg.limit else None] for s in sets}
    explicit = [":" in t for t in cfg.table_methods.split(",") if t.strip()]
    cells = {}
    for (m, search, name), ex in zip(rows_in, explicit):
        folder = Path(cfg.savp_dir) if m == "savp" else Path(f"{cfg.out or 'runs/plan'}/{name}")
        recs = []
        for s in sets:
            if m != "savp":
                reusable(cfg, folder, s, m, search) or run(replace(cfg, goals=str(s), out=str(folder), search=search), m,
                                                           quiet=True, summary_name=f"summary_{s.name}.json")
            rs = records(folder, s, goals[s])
            recs += rs
            if m != "savp":
                sec = sum(r["seconds"] for r in rs) / max(sum(len(r["actions"]) for r in rs), 1)
                print(f"table  {name:24s} {s.name:15s} {sum(r['success'] for r in rs)}/{len(rs)}  {sec:.2f} s/action",
                      flush=True)
        n_act = sum(len(r["actions"]) for r in recs)
        cells[name] = dict(label=row_name(m, search, ex, cfg.order), folder=str(folder), search=search, order=cfg.order,
                           per_set={s.name: [r["success"] for r in recs if r["set"] == s.name] for s in sets},
                           seconds_per_action=sum(r["seconds"] for r in recs) / max(n_act, 1),
                           closed_loop=closed_loop.shares(recs, cfg.threshold), curve=plan.accuracy_curve(recs))
    budget = (f"--search {cfg.search} unless named, --order {cfg.order}, seed {cfg.seed}, CEM {cfg.iters}x{cfg.samples}, oracles {cfg.oracle_iters}x"
              f"{cfg.oracle_samples}{', --footprint' if cfg.footprint else ''}{', --hand-lift' if cfg.hand_lift else ''}, "
              f"{'all' if not cfg.limit else cfg.limit} goals/set from goal {cfg.first}")
    head = ("| | paper | all | " + " | ".join(s.name for s in sets)
            + " | s/action | closed-loop first error of the failed builds |")
    rule = "|---|---|---|" + "---|" * len(sets) + "---|---|"
    lines = [f"Table 1 ({budget})", "", head, rule]
    for (m, *_), c in zip(rows_in, cells.values()):
        ok = [x for v in c["per_set"].values() for x in v]
        fe = c["closed_loop"]["first_error"]
        lines.append(f"| {c['label']} | {PAPER_TABLE1[m]}% | {100 * sum(ok) / max(len(ok), 1):.0f}% ({sum(ok)}/{len(ok)}) | "
                     + " | ".join(f"{sum(v)}/{len(v)}" for v in c["per_set"].values())
                     + f" | {c['seconds_per_action']:.2f} | " + (", ".join(f"{k} {n}" for k, n in fe.items() if n) or "none")
                     + f" (builds with an out-of-order step: {c['closed_loop']['builds_with_order_error']}) |")
    text = "\n".join(lines) + "\n"
    util.atomic_write(path, lambda p: Path(p).write_text(text))
    util.write_json(Path(path).with_suffix(".json"), dict(rows=cells, config=asdict(cfg)))
    png = Path(path).with_name(Path(path).stem + "_accuracy.png")
    util.write_png(png, accuracy_plot({c["label"]: c["curve"] for c in cells.values()}))
    print(text)
    print(f"wrote {path}, its json and {png} (accuracy at thresholds {', '.join(f'{t:g}' for t in plan.THRESHOLDS)})")
    return lines[4]


def parse(argv=None) -> Table1Config:
    """The command line as a checked Table1Config.

    >>> c = parse(["--paper", "--table-methods", "ours"]); c.iters, c.table_methods
    (5, 'ours')
    """
    cfg = util.cli(Table1Config, plan.PRESETS, argv, description=__doc__.split("\n")[0])
    plan.check_config(cfg)
    entries(cfg)
    return cfg


def main(argv=None):
    table(parse(argv))


if __name__ == "__main__":
    util.main_guard(main)
