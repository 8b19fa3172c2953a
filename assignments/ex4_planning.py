"""Exercise 4 -- choosing an action: Algorithm 1, lines 11-14, and the CEM refit (Sec. 2.5).
                                                              check: python -m assignments.check 4

For every sampled action a_m, lines 6-10 of Algorithm 1 (plan.algorithm1) predict o_bar_m: the
vector of the block a_m places, after f_physics.  Then:

    11  g_m = argmin_i ||o_i^goal - o_bar_m||_2          the goal object nearest to it
    12  d_m = ||o_{g_m}^goal - o_bar_m||_2               and its distance
    14  m*  = argmin_m d_m                               the action whose block is nearest its goal

The actions are drawn by the cross-entropy method (CEM): ``iters`` rounds; each round draws
``samples`` actions from ``dist`` (``dist.sample(rng, samples)``: use the rng for nothing else),
scores them with ``cost_fn`` (one call a round), and refits ``dist`` to the
``n_elite = max(2, int(round(elite_frac * samples)))`` samples of lowest cost of that round.  The
result is the best sample of all rounds.  ``dist`` is any object with

    dist.sample(rng, m) -> x (m, ...)      (an unfitted dist is uniform: Algorithm 1's line 5)
    dist.fit(elite)     -> a new dist fitted to elite (n_elite, ...)

such as plan.ActionDist (actions of the form shape id, x, y, z, yaw, r, g, b).
"""
from __future__ import annotations

import numpy as np
import torch

import plan  # noqa: F401  (read plan.ActionDist and the Algorithm 1 listing above plan.algorithm1, not its code)


def nearest_goal(o_bar: torch.Tensor, O_goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Lines 11-12.  o_bar (M, D), O_goal (R, D) -> d (M,) float64, g (M,) int64: g_m is the index i
    of the nearest goal object, a row number of O_goal; compute the distances in float64."""
    # YOUR CODE HERE
    raise NotImplementedError


def choose(actions: np.ndarray, o_bar: torch.Tensor, O_goal: torch.Tensor) -> tuple[np.ndarray, int, float]:
    """Lines 11-14.  actions (M, A), o_bar (M, D) (row m is a_m's block), O_goal (R, D)
    -> (a_m* (A,), g_m* (int: the index i of the goal object, not the row O_goal[i]), d_m* (float))."""
    # YOUR CODE HERE
    raise NotImplementedError


def cem(cost_fn, dist, rng: np.random.Generator, iters: int = 5, samples: int = 1000,
        elite_frac: float = 0.1) -> dict:
    """The cross-entropy method.  cost_fn(x (samples, ...)) -> costs (samples,) numpy.

    Returns dict(x=the lowest-cost sample of all rounds, cost=its cost (float),
                 dist=the distribution fitted to the last round's elite)."""
    # YOUR CODE HERE
    raise NotImplementedError
