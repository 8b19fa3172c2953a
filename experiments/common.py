"""experiments/common.py -- what more than one experiment script needs from the planner.

    python -m pytest -q experiments     # the experiments' tests and doctests

``score`` is Algorithm 1's lines 6-12 (plan.score_actions) on the blocks an Episode has placed so
far: the diagnosis scores the true action and CEM's best with it, and Fig. 7 scores a grid of drop
positions.  The planner itself never needs it (algorithm1 scores inside its own loop).
``tower_sets`` is the goal sets of Table 1 under a folder.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

import data
import plan
from util import UserError

TABLE1_SETS = ("bridge", "double-bridge", "pyramid", "spike", "stacked", "three-shapes")  # not air-*, not sawyer


def tower_sets(goals, table_sets: str = "") -> list[Path]:
    """The sets named in ``table_sets`` (comma-separated), else the six tower sets of Table 1 found
    under ``goals`` (else every set there)."""
    all_sets = data.goal_sets(goals)
    if table_sets:
        names = [s.strip() for s in table_sets.split(",") if s.strip()]
        sets = [s for s in all_sets if s.name in names]
        if len(sets) != len(names):
            raise UserError(f"--table-sets {table_sets}: not all found under {goals} "
                            f"(there: {', '.join(s.name for s in all_sets)})")
        return sets
    return [s for s in all_sets if s.name in TABLE1_SETS] or all_sets


def score(ep: plan.Episode, a: np.ndarray, O_left: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Lines 6-12 for actions a (M, 8) on the blocks ``ep`` has placed so far: d_m (M,) and g_m
    (M,), indices into O_left (R, D)."""
    O_curr = ep.percept(ep.segment_placed()[None])[0]  # 3 and 8: the placed blocks, encoded   (n, D)
    return plan.score_actions(a, ep.observe, ep.percept, ep.physics_new, O_curr, O_left)[2:]


def parse_seeds(text: str) -> list[int]:
    """'0,1' -> [0, 1]; anything else is one clear line.

    >>> parse_seeds("0, 1")
    [0, 1]
    """
    try:
        seeds = [int(s) for s in text.split(",")]
    except ValueError:
        raise UserError(f"--seeds {text!r}: give comma-separated integers, e.g. --seeds 0,1")
    if len(set(seeds)) != len(seeds):
        raise UserError(f"--seeds {text!r} repeats a seed: give each once, e.g. --seeds 0,1")
    return seeds
