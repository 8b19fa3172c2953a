"""experiments/table1.py -- Table 1 of O2P2 (Janner et al., ICLR 2019, Sec. 4.2): the accuracy of each
planning method on the goal towers, built with plan.py's Algorithm 1.

    python -m experiments.table1 --goals goals --limit 10 --table-methods ours   # Ours on the 60 goals of the README

Every method of --table-methods runs ``plan.run`` on each tower set (per-goal results under
runs/plan/METHOD/), and one markdown table (the paper's row, ours, then per set) is printed and
written to --table-out with a json of its cells and config beside it.  The default goes under
runs/; ``--table-out results/table1.md`` refreshes the committed table.  The bare command runs
No physics and Ours on 3 goals per set (about 5 minutes on 2 cores).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path

import data
import plan
from data import UserError
from plan import run

TABLE_NAMES = {"nophysics": "No physics", "ours": "Ours", "oracle-pixels": "Oracle (pixels)",
               "oracle-objects": "Oracle (objects)"}
TABLE1_SETS = ("bridge", "double-bridge", "pyramid", "spike", "stacked", "three-shapes")  # not air-*, not sawyer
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


def table(cfg: Table1Config, path: str = "") -> str:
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
        sets = [s for s in all_sets if s.name in TABLE1_SETS] or all_sets  # the paper's six tower sets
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
    data.write_json(Path(path).with_suffix(".json"), dict(rows={f"{m}/{s.name}": [per_set[(m, s.name)]["n_success"],
                    per_set[(m, s.name)]["n"]] for m in methods for s in sets}, config=asdict(cfg)))
    print(text)
    print(f"wrote {path}")
    return row


def parse(argv=None) -> Table1Config:
    """The command line as a checked Table1Config.

    >>> c = parse(["--paper", "--table-methods", "ours"]); c.iters, c.table_methods
    (5, 'ours')
    """
    cfg = data.cli(Table1Config, plan.PRESETS, argv, description=__doc__.split("\n")[0])
    plan.check_config(cfg)
    for m in cfg.table_methods.split(","):
        plan.check_method(m.strip())
    return cfg


def main(argv=None):
    table(parse(argv))


if __name__ == "__main__":
    data.main_guard(main)
