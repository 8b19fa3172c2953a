"""experiments/common.py -- what more than one experiment script needs from the planner.

    python -m pytest -q experiments     # the experiments' tests and doctests

``score`` is Algorithm 1's lines 6-12 (plan.score_actions) on the blocks an Episode has placed so
far: the diagnosis scores the true action and CEM's best with it, and Fig. 7 scores a grid of drop
positions.  The planner itself never needs it (algorithm1 scores inside its own loop).
"""
from __future__ import annotations

import numpy as np
import torch

import plan


def score(ep: plan.Episode, a: np.ndarray, O_left: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Lines 6-12 for actions a (M, 8) on the blocks ``ep`` has placed so far: d_m (M,) and g_m
    (M,), indices into O_left (R, D)."""
    O_curr = ep.percept(ep.segment_placed()[None])[0]  # 3 and 8: the placed blocks, encoded   (n, D)
    return plan.score_actions(a, ep.observe, ep.percept, ep.physics_new, O_curr, O_left)[2:]
