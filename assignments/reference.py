"""The reference solutions: the project's own functions, under the names the exercises use.

``python -m assignments.check N --reference`` runs checker N on these, to prove that it passes on
correct code.  Where the project has no function of exactly the exercise's form, the adapter below
calls the project's code and only translates arguments (nothing is re-implemented here).
"""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import torch

import physics
import plan
import render
import train


# Exercise 1: physics.Physics.forward
ex1 = SimpleNamespace(Physics=physics.Physics)

# Exercise 2: render.composite
ex2 = SimpleNamespace(composite=render.composite)


# Exercise 3: the forward of train.O2P2 (the O.detach() that routes L_physics away from f_percept)
def _forward(model, S0, valid):
    return train.O2P2.forward(model, S0, valid)


ex3 = SimpleNamespace(forward=_forward)


# Exercise 4: lines 11-14 are inside plan.algorithm1; run it for one step with f_percept and
# f_physics the identity on vectors, so that sample m "observes" as o_bar[m].
class _Stop(Exception):
    pass


def _algorithm1_step(actions, o_bar, O_goal) -> dict:
    o_bar, O_goal = torch.as_tensor(o_bar), torch.as_tensor(O_goal)
    D = O_goal.shape[1]
    taken = {}

    def on_step(step):
        taken.update(step)
        raise _Stop  # one step is lines 3-15 once

    try:
        plan.algorithm1(
            S_goal=O_goal,  # (R, D): "segments" that the identity f_percept maps to themselves
            percept=lambda S: torch.as_tensor(S, dtype=O_goal.dtype),  # (B, n, D) -> (B, n, D)
            physics_new=lambda O_m: O_m[:, 0],  # o_bar is the sample's own vector
            observe=lambda idx: o_bar[torch.as_tensor(idx[:, 0]).long()],  # "actions" are row numbers
            segment_placed=lambda: O_goal.new_zeros(0, D),  # nothing placed yet
            execute=lambda a: None,
            search=lambda cost_fn: cost_fn(np.arange(len(o_bar))[:, None]),  # all M samples, one call
            on_step=on_step)
    except _Stop:
        pass
    m_star = int(taken["action"][0])
    return dict(a=np.asarray(actions)[m_star], g=int(taken["goal_object"]), d=float(taken["d"]))


def _nearest_goal(o_bar, O_goal):
    if hasattr(plan, "nearest_goal"):  # lines 11-12 as a function of their own
        d, g = plan.nearest_goal(torch.as_tensor(o_bar), torch.as_tensor(O_goal))
        return torch.as_tensor(d), torch.as_tensor(g).long()
    steps = [_algorithm1_step(np.arange(1)[:, None], o_bar[m:m + 1], O_goal) for m in range(len(o_bar))]
    return (torch.tensor([s["d"] for s in steps], dtype=torch.float64),
            torch.tensor([s["g"] for s in steps], dtype=torch.int64))


def _choose(actions, o_bar, O_goal):
    s = _algorithm1_step(actions, o_bar, O_goal)
    return s["a"], s["g"], s["d"]


ex4 = SimpleNamespace(nearest_goal=_nearest_goal, choose=_choose, cem=plan.cem)

# Exercise 5: the tower metric
ex5 = SimpleNamespace(block_error=plan.block_error, match_blocks=plan.match_blocks, score_build=plan.score_build)

EXERCISES = {1: ex1, 2: ex2, 3: ex3, 4: ex4, 5: ex5}
