"""plan.py -- planning with the learned model: build goal towers (O2P2, Janner et al. ICLR 2019,
Section 2.5, Algorithm 1), and score the builds as Table 1 does (Sec. 3.2).

    python plan.py --goals goals/pyramid --limit 3                  # ours, results/o2p2_medium.pt

The file follows the paper: Algorithm 1 first, then what it runs with (lines 4-5: the actions and
CEM; lines 8-10: f_percept and f_physics; the four methods), then the metric, then the runner that
builds a folder of goals.  Line 6's renderer is observe.py.  Table 1, the diagnosis and Figs. 6-9
run this planner from experiments/ (table1.py, diagnose.py, figures.py).

Methods (Sec. 3.2, Table 1): ``ours`` (learned physics), ``nophysics`` (O_bar = O),
``oracle-pixels`` (MuJoCo simulates each sampled action; cost = pixel L2 between the simulated
outcome and the goal image) and ``oracle-objects`` (MuJoCo, and the cost of a sample is the pixel
L2 between the simulated new block's segment and its nearest remaining goal segment).  All four run
through the same ``algorithm1``: the oracles put the true simulator into line 6 (they observe the
settled outcome) and make lines 8-9 the identity on pixels.

Metric (goals/README.md, OP3's public code): each goal block in turn is matched to the remaining
built block with the smallest error = mean over xyz of the squared position difference + mean over
rgb of the squared colour difference; a build succeeds when every matched pair has the same shape
and the largest error is below 0.2.

Letters in shape comments: M action samples, N goal objects, R goal objects still to build, n blocks
placed so far, D object size.  An action is 8 numbers (shape id, x, y, z, yaw, r, g, b): (M, 8).
"""
from __future__ import annotations

import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

import data  # (sets MUJOCO_GL before mujoco is imported)
import util
import train
from data import HALF, SHAPES, Block, World, scene_world
from util import UserError
from observe import (A_RGB, A_SHAPE, A_X, A_XYZ, A_Y, A_YAW, A_Z, TIMERS, SegmentProcess,  # noqa: F401  (line 6)
                     SegmentRenderer, action_block)
from perceive import images, segments as to_segments  # the model's input forms

METHODS = ("ours", "nophysics", "oracle-pixels", "oracle-objects")
ORACLES = ("oracle-pixels", "oracle-objects")
THRESHOLDS = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0)  # accuracy-vs-threshold curve
RECT = SHAPES.index("horizontal_rectangle")


# ==============================================================================================
# ALGO LOGIC: Algorithm 1 and what it runs with (Sec. 2.5), the metric (Sec. 3.2)
# ==============================================================================================
# ----------------------------------------------------------------------------------------------
# Algorithm 1 (Planning Procedure)
# ----------------------------------------------------------------------------------------------
#   Input: perception, physics and rendering modules f_percept, f_physics, f_render
#   Input: goal image I_goal with N segments S_goal = {s_k^goal}, k = 1..N
#    1  Encode the goal image into N object representations O_goal = f_percept(S_goal)
#    2  while O_goal is nonempty do
#    3      Segment the objects that have already been placed to yield S_curr
#    4      for m = 1 to M do
#    5          Sample action a_m of the form (shape, position, orientation, color) from uniform distribution
#    6          Observe action a_m as a segment s_m by moving object to specified position and orientation
#    7          Concatenate the observation and segments of existing objects S_m = {s_m} u S_curr
#    8          Encode segments S_m into a set of object representations O_m = f_percept(S_m)
#    9          Predict the effects of simulating physics on the object representations O_bar_m = f_physics(O_m)
#   10          Select the representation o_bar in O_bar_m of the object placed by sampled action a_m
#   11          Find the goal object g_m that is closest to o_bar: g_m = argmin_i ||o_i^goal - o_bar||_2
#   12          Compute the corresponding distance d_m = ||o_{g_m}^goal - o_bar||_2
#   13      end for
#   14      Select action a_m* with the minimal distance to its nearest goal object: m* = argmin_m d_m
#           (--order bottom-up, beyond the paper: only among the lowest goal objects left; ``line14_order``)
#   15      Execute action a_m* and remove object g_m* from the goal: O_goal = O_goal \ {o_{g_m*}^goal}
#   16  end while
#
# Sec. 2.5: "we used CEM starting from a uniform distribution with five iterations, 1000 samples per
# iteration, and used the top 10% of samples to fit the subsequent iteration's sampling distribution"
# (--paper).  Here lines 4-5 are `search_actions` (--search cem, the paper's, by default; per-goal
# shares the same budget), and line 14 takes the best action of every sample drawn (the paper does
# not say which round's samples line 14 sees; README, Differences from the paper).
def algorithm1(S_goal, percept, physics_new, observe, segment_placed, execute, search, on_step=None, *,
               embed=None, extra_cost=None, order=None) -> list[dict]:
    """Algorithm 1 of the paper, line by line.  Every input is a function, so one loop serves all
    four methods (``Episode`` makes them for each):

    S_goal          goal segments, (N, ...) (the learned methods: float (N, 3, 64, 64))
    percept         S (B, n, ...) -> O (B, n, D): f_percept (the oracles: flatten the pixels)
    physics_new     O_m (M, n+1, D) -> (M, D): row 0 of O_bar_m = f_physics(O_m) (nophysics, oracles: O_m[:, 0])
    observe         actions (M, 8) -> s_m (M, ...): line 6 (the oracles: simulate, then segment)
    segment_placed  () -> S_curr (n, ...): line 3
    execute         action (8,) -> None: line 15, in MuJoCo
    search          cost_fn -> anything: draws actions and calls ``cost_fn(actions (M, 8)) -> d (M,)``
                    (lines 4-5; CEM calls it once per iteration); ``cost_fn(actions, r)`` returns the
                    distance to the r-th of the ``cost_fn.R`` goal objects left alone (the per-goal
                    search); either way every draw is recorded for line 14
    on_step         optional callback with each step's record

    Three optional hooks, for variants of the paper's algorithm (None, the default, is the paper's):

    embed           actions (M, 8) numpy -> o_m torch (M, 1, D): replaces lines 6-8's
                    f_percept(observe(a)) (``observe`` is then not called), e.g. an embedder of
                    actions, o_m = f_embed(a_m) (Sec. 3.4, sawyer_sim.py), or lines 6 and 8
                    overlapped over two processes (``observe.SegmentProcess.encode``, the same values)
    extra_cost      (actions (M, 8), o_m (M, D), o_bar (M, D), goal_index (M,) numpy ints into the
                    original S_goal / O_goal rows) -> torch or numpy (M,): added to d_m before line
                    14 (so CEM minimises the sum as well; the Sawyer's pixel terms, sawyer_sim.py)
    order           remaining (list of O_goal rows) -> the rows that may go next (``line14_order``,
                    --order bottom-up): lines 11-14 look only at those (None: all of them, the
                    paper's greedy line 14)

    Returns one record per executed action: the action, its cost d (d_m*, plus extra_cost), the
    goal object removed, and all the samples scored for it with their costs.
    """
    O_goal = percept(S_goal[None])[0]  # 1: O_goal = f_percept(S_goal)   (N, D)
    remaining = list(range(len(O_goal)))  #    which o_goal are still in O_goal
    steps = []
    while remaining:  # 2: while O_goal is nonempty
        S_curr = segment_placed()  # 3: segment the objects already placed   (n, ...)
        O_curr = percept(S_curr[None])[0]  # 8 (its S_curr part), encoded once per step   (n, D)
        eligible = list(remaining if order is None else order(list(remaining)))  # 14 (--order): who may go next
        O_left = O_goal[eligible]  # (R, D)
        scored = []  # every (a_m, d_m, g_m) of this step

        def cost_fn(a, r=None):  # 4: for m = 1..M, all M at once; a (M, 8) drawn by `search` (5)
            o_m, o_bar, d_m, g_m = score_actions(a, observe, percept, physics_new, O_curr, O_left, embed)  # 6-12
            goal_index = np.asarray(eligible)[g_m.numpy()]  # (M,) rows of the original O_goal
            d = d_m.numpy()
            if extra_cost is not None:
                d = d + np.asarray(torch.as_tensor(extra_cost(a, o_m, o_bar, goal_index)).double())
            scored.append((np.asarray(a), d, goal_index))
            if r is None:
                return d
            d_r = (o_bar.double() - O_left[r].double()).norm(dim=1).numpy()  # ||o_r^goal - o_bar||_2, goal r alone
            if extra_cost is not None:
                d_r = d_r + np.asarray(torch.as_tensor(extra_cost(a, o_m, o_bar, np.full(len(a), eligible[r]))).double())
            return d_r

        cost_fn.R = len(eligible)  # a search may also score against goal object r < R alone: cost_fn(a, r)
        search(cost_fn)  # 4-5 (13): sample and score M actions (search_actions: one CEM, or one per goal object)
        a_all, d_all, g_all = (np.concatenate([s[i] for s in scored]) for i in range(3))  # (M * iters, ...)
        m_star = int(np.argmin(d_all))  # 14: m* = argmin_m d_m
        k = int(g_all[m_star])  #     g_m*, as an index into the original O_goal
        execute(a_all[m_star])  # 15: execute a_m* in MuJoCo ...
        remaining.remove(k)  #     ... and remove o_{g_m*}^goal from O_goal
        steps.append(dict(action=a_all[m_star], d=float(d_all[m_star]), goal_object=k, samples=a_all, d_all=d_all,
                          S_curr=S_curr, eligible=eligible))
        if on_step is not None:
            on_step(steps[-1])
    return steps


def score_actions(a, observe, percept, physics_new, O_curr, O_left, embed=None):
    """Algorithm 1, lines 6-12, for M actions at once (used by ``algorithm1``, and by
    experiments/ to score chosen actions).  a (M, 8); O_curr (n, D), the placed blocks encoded; O_left (R, D).
    Returns o_m (M, D), o_bar (M, D), d_m (M,) and g_m (M,) (indices into O_left).

    f_percept encodes each segment on its own, so encoding s_m and S_curr apart and concatenating
    the vectors is lines 7 then 8 exactly.
    """
    o_m = embed(a) if embed is not None else percept(observe(a)[:, None])  # 6: s_m;  8: f_percept(s_m)   (M, 1, D)
    O_m = torch.cat([o_m, O_curr[None].expand(len(a), -1, -1)], 1)  # 7-8: O_m = f_percept({s_m} u S_curr)   (M, n+1, D)
    o_bar = physics_new(O_m)  # 9: O_bar_m = f_physics(O_m);  10: o_bar = the new block's row   (M, D)
    d_m, g_m = nearest_goal(o_bar, O_left)  # 11-12
    return o_m[:, 0], o_bar, d_m, g_m


def nearest_goal(o_bar: torch.Tensor, O_left: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Lines 11-12: g_m = argmin_i ||o_i^goal - o_bar||_2 and d_m = ||o_{g_m}^goal - o_bar||_2,
    in float64.  o_bar (M, D), O_left (R, D) -> d_m (M,), g_m (M,) (indices into O_left).

    >>> d, g = nearest_goal(torch.tensor([[0.0, 1.0], [3.0, 0.0]]), torch.tensor([[0.0, 0.0], [4.0, 0.0]]))
    >>> d.tolist(), g.tolist()
    ([1.0, 1.0], [0, 1])
    """
    dist = torch.cdist(o_bar[None].double(), O_left[None].double(),
                       compute_mode="donot_use_mm_for_euclid_dist")[0]  # ||o_i^goal - o_bar||_2   (M, R)
    return dist.min(1)  # 11: g_m = argmin_i;  12: d_m   (M,), (M,)


# ----------------------------------------------------------------------------------------------
# Line 14's order (beyond the paper: --order)
# ----------------------------------------------------------------------------------------------
# Line 14 is greedy: it takes the sample closest to any goal object left, whatever that object
# rests on.  Sec. 2.5: "these orderings are essentially constraints on the physical stability of
# intermediate towers, and should be derivable from a model with sufficient understanding of
# physical interactions."  Ours does not derive it: f_physics moves an unsupported block's vector
# only a little of the way to where it lands (held_ratio ~0.96, results/NOTES.md), so a block placed
# before its support can cost as little as one placed after.  --order bottom-up restricts lines
# 11-14 to the goal objects left that may go next (``eligible``), read off the goal segments'
# masks alone (never the goal's states); ``greedy`` is the paper's line 14.  (--order model, the
# model choosing by its predicted movement, built 23.0 against 33.0 and left: NOTES section 19.)
ORDERS = ("greedy", "bottom-up")
LOW_ROWS = 6  # bottom-up: within this many pixel rows (about half a block) of the lowest goal segment left


def check_order(order: str) -> str:
    """``order`` when it is one of ORDERS, else one line.

    >>> check_order("model")
    Traceback (most recent call last):
    ...
    util.UserError: unknown --order 'model': use one of greedy, bottom-up
    """
    if order not in ORDERS:
        raise UserError(f"unknown --order {order!r}: use one of {', '.join(ORDERS)}")
    return order


def lowest_rows(masks: np.ndarray) -> np.ndarray:
    """The lowest image row (rows grow downward) each goal segment reaches.  masks (N, H, W) -> (N,).

    >>> m = np.zeros((2, 8, 8), bool); m[0, 5:8, 2:6] = True; m[1, 2:5, 3:5] = True
    >>> lowest_rows(m).tolist()
    [7, 4]
    """
    rows = np.arange(masks.shape[1])[None, :, None]  # (1, H, 1)
    return np.where(masks, rows, -1).max((1, 2))  # (N,)


def line14_order(order: str, masks: np.ndarray):
    """Line 14's order as a function ``eligible(remaining) -> the goal objects that may go next``
    (indices into O_goal), from the goal segments' masks (N, H, W); None for ``greedy`` (all of them):

    bottom-up   the goal objects left whose lowest row is within LOW_ROWS of the lowest row among them

    (A support graph, where k may go once no goal segment left lies under k's bottom edge, built
    31.0 of the 60 validation goals against bottom-up's 33.0 and left: results/NOTES.md section 19.)

    A two-block goal, a cube on a cube: the upper block is not eligible first, and is once the lower is placed.

    >>> m = np.zeros((2, 64, 64), bool); m[0, 10:24, 20:34] = True; m[1, 24:38, 20:34] = True
    >>> line14_order("bottom-up", m)([0, 1]), line14_order("bottom-up", m)([0])
    ([1], [0])
    >>> line14_order("greedy", m) is None
    True
    """
    check_order(order)
    if order == "greedy":
        return None  # 14: m* = argmin_m d_m over every goal object left (the paper)
    low = lowest_rows(np.asarray(masks, bool))  # (N,)

    def eligible(remaining: list[int]) -> list[int]:
        lowest = max(low[k] for k in remaining)  # the lowest goal segment left (rows grow downward)
        return [k for k in remaining if low[k] >= lowest - LOW_ROWS]  # 14: only those within LOW_ROWS of it

    return eligible


def goal_scale(O_goal: torch.Tensor) -> float:
    """c, the mean distance between the goal's object vectors (O_goal (N, D); one object: its norm),
    which puts pixel terms in the units of d_m whatever the model's scale (``sawyer_sim.pixel_terms``).

    >>> goal_scale(torch.tensor([[0.0, 0.0], [3.0, 4.0]])), goal_scale(torch.tensor([[3.0, 4.0]]))
    (5.0, 5.0)
    """
    return float(torch.pdist(O_goal).mean()) if len(O_goal) > 1 else float(O_goal.norm(dim=1).mean())


# ----------------------------------------------------------------------------------------------
# Lines 4-5: actions and the cross-entropy method (Sec. 2.5)
# ----------------------------------------------------------------------------------------------
# The box of (x, y, z) a block is dropped from, as (low, high): where the training data holds its
# block (x ~ U[-1.75, 1.75], y ~ U[-0.5, 0], z ~ U[0, 3]; z down to a block on the floor).  The
# model never saw a held block outside it.
TRAIN_RANGE = ((-1.75, -0.5, -0.1), (1.75, 0.0, 3.0))


def action_ranges(box=TRAIN_RANGE) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of the continuous part of an action (x, y, z, yaw, r, g, b): ``box``'s (x, y, z) low
    and high (TRAIN_RANGE; the Sawyer's WORKSPACE), yaw in [0, pi], rgb in [0, 1].

    >>> lo, hi = action_ranges(); lo[:3].tolist(), hi[:3].tolist()
    ([-1.75, -0.5, -0.1], [1.75, 0.0, 3.0])
    """
    (x0, y0, z0), (x1, y1, z1) = box
    return np.array([x0, y0, z0, 0.0, 0.0, 0.0, 0.0]), np.array([x1, y1, z1, np.pi, 1.0, 1.0, 1.0])


def x_margins(cfg: PlanConfig) -> np.ndarray:
    """How far inside the box's x bounds each shape's centre must stay (--footprint): the part of
    its half length beyond a cube's, so that every shape's footprint stays inside the footprint a
    cube can have in the box.  Beyond the paper: at the box's edge, x = +-1.75, a rectangle (half
    length 0.8) reaches x +-2.55, past the image border (about +-1.9 at the front of a block at
    y = 0: the camera at y = 5 with fovy 45), and its visible segment is the size of a cube's; no
    goal rectangle lies beyond |x| = 1.11 (results/NOTES.md, the footprint).

    >>> x_margins(PlanConfig()).tolist(), x_margins(PlanConfig(footprint=False)).tolist()
    ([0.0, 0.4, 0.0], [0.0, 0.0, 0.0])
    """
    return np.array([HALF[s][0] - HALF["cube"][0] if cfg.footprint else 0.0 for s in SHAPES])


def action_dist(cfg: PlanConfig, k: int = 1) -> "ActionDist":
    """Line 5's uniform distribution over actions for a config: its box, shape floor and x margins."""
    return ActionDist(*action_ranges(), k=k, floor=cfg.shape_floor, x_margin=x_margins(cfg))


class BoxGaussian:
    """A distribution over a box [lo, hi]^D: uniform until fitted, then a diagonal Gaussian
    (clipped to the box).  The plain form of CEM's sampler, for tests and for other cost functions.

    >>> d = BoxGaussian([0, 0], [1, 2]); x = d.sample(np.random.default_rng(0), 5); x.shape
    (5, 2)
    """

    def __init__(self, lo, hi, mean=None, std=None, min_std: float = 1e-3):
        self.lo, self.hi = np.asarray(lo, float), np.asarray(hi, float)
        self.mean, self.std, self.min_std = mean, std, min_std

    def sample(self, rng: np.random.Generator, m: int) -> np.ndarray:
        if self.mean is None:
            return rng.uniform(self.lo, self.hi, (m, len(self.lo)))
        return np.clip(rng.normal(self.mean, self.std, (m, len(self.lo))), self.lo, self.hi)

    def fit(self, elite: np.ndarray) -> "BoxGaussian":
        std = np.maximum(elite.std(0), self.min_std * (self.hi - self.lo))
        return BoxGaussian(self.lo, self.hi, elite.mean(0), std, self.min_std)


class ActionDist:
    """CEM's sampling distribution over k actions at once (k = 1 for Algorithm 1): per action a
    categorical over the shape (never below ``floor``) and a clipped diagonal Gaussian over
    (x, y, z, yaw, r, g, b).  Unfitted, it is uniform: Algorithm 1's line 5.  The rectangle keeps
    its long axis along x (yaw 0), as in the training data.  ``x_margin`` (per shape, ``x_margins``)
    narrows each shape's x bounds.  Samples: (m, 8), or (m, k, 8) for k > 1.

    >>> d = ActionDist(np.zeros(7), np.ones(7)); a = d.sample(np.random.default_rng(0), 4); a.shape
    (4, 8)
    >>> bool((a[a[:, A_SHAPE] == RECT, A_YAW] == 0).all())   # rectangles: yaw 0
    True
    """
    C_YAW = A_YAW - A_X  # yaw's column in the continuous part (x, y, z, yaw, r, g, b) that lo, hi, mean, std cover

    def __init__(self, lo, hi, k: int = 1, probs=None, mean=None, std=None, floor: float = 0.02,
                 min_std: float = 1e-3, x_margin=None):
        self.lo, self.hi, self.k, self.floor, self.min_std = np.asarray(lo, float), np.asarray(hi, float), k, floor, min_std
        self.probs = np.full((k, len(SHAPES)), 1 / len(SHAPES)) if probs is None else probs  # (k, 3)
        self.mean, self.std = mean, std  # (k, 7) each, None = uniform
        self.x_margin = np.zeros(len(SHAPES)) if x_margin is None else np.asarray(x_margin, float)  # (3,) x_margins

    def sample(self, rng: np.random.Generator, m: int) -> np.ndarray:
        a = np.zeros((m, self.k, 8))
        for j in range(self.k):
            a[:, j, A_SHAPE] = rng.choice(len(SHAPES), m, p=self.probs[j])
            if self.mean is None:
                a[:, j, A_X:] = rng.uniform(self.lo, self.hi, (m, 7))
            else:
                a[:, j, A_X:] = np.clip(rng.normal(self.mean[j], self.std[j], (m, 7)), self.lo, self.hi)
        a[..., A_YAW] = np.where(a[..., A_SHAPE] == RECT, 0.0, a[..., A_YAW])
        if self.x_margin.any():  # --footprint: each shape's own x bounds (the same draws, so margins 0 change nothing)
            mx = self.x_margin[a[..., A_SHAPE].astype(int)]  # (m, k) each draw's margin
            x0, x1 = self.lo[0], self.hi[0]
            if self.mean is None:  # uniform: squeeze [x0, x1] into [x0 + mx, x1 - mx]
                x = x0 + mx + (a[..., A_X] - x0) * (x1 - x0 - 2 * mx) / (x1 - x0)
            else:
                x = np.clip(a[..., A_X], x0 + mx, x1 - mx)
            a[..., A_X] = np.where(mx > 0, x, a[..., A_X])
        return a[:, 0] if self.k == 1 else a

    def fit(self, elite: np.ndarray) -> "ActionDist":
        e = elite.reshape(len(elite), self.k, 8)  # (E, k, 8)
        counts = np.stack([np.bincount(e[:, j, A_SHAPE].astype(int), minlength=len(SHAPES)) for j in range(self.k)])
        p = np.maximum(counts / len(e), self.floor)
        probs = p / p.sum(1, keepdims=True)
        mean, std = e[..., A_X:].mean(0), e[..., A_X:].std(0)  # (k, 7): x, y, z, yaw, r, g, b
        y = self.C_YAW
        for j in range(self.k):  # yaw: fitted to the elites that have one (not the rectangles)
            turn = e[:, j, A_SHAPE] != RECT
            if turn.any():
                mean[j, y], std[j, y] = e[turn, j, A_YAW].mean(), e[turn, j, A_YAW].std()
            else:
                mean[j, y], std[j, y] = (self.lo[y] + self.hi[y]) / 2, (self.hi[y] - self.lo[y]) / np.sqrt(12)
        std = np.maximum(std, self.min_std * (self.hi - self.lo))
        return ActionDist(self.lo, self.hi, self.k, probs, mean, std, self.floor, self.min_std, self.x_margin)


def cem(cost_fn, dist, rng: np.random.Generator, iters: int = 5, samples: int = 1000, elite_frac: float = 0.1) -> dict:
    """The cross-entropy method: ``iters`` rounds of ``samples`` draws from ``dist`` (uniform at
    first), each round refitting ``dist`` to its best ``elite_frac``.  ``cost_fn(x) -> (samples,)``.
    Returns the best sample seen, its cost, the last fitted distribution and every round's draws.

    >>> r = cem(lambda x: ((x - 0.3) ** 2).sum(1), BoxGaussian([0, 0], [1, 1]), np.random.default_rng(0), 4, 200)
    >>> bool(np.abs(r["x"] - 0.3).max() < 0.05), len(r["history"])
    (True, 4)
    """
    if iters < 1 or samples < 2 or not 0 < elite_frac <= 1:
        raise UserError(f"CEM needs iters >= 1, samples >= 2 and 0 < elite_frac <= 1 "
                        f"(got {iters}, {samples}, {elite_frac})")
    n_elite = max(2, int(round(elite_frac * samples)))
    history, best_x, best_c = [], None, np.inf
    for _ in range(iters):
        x = dist.sample(rng, samples)  # (samples, ...)
        c = np.asarray(cost_fn(x), float)  # (samples,)
        i = int(np.argmin(c))
        if c[i] < best_c:
            best_x, best_c = x[i], float(c[i])
        history.append(dict(x=x, cost=c))
        dist = dist.fit(x[np.argsort(c, kind="stable")[:n_elite]])
    return dict(x=best_x, cost=best_c, dist=dist, history=history)


SEARCHES = ("cem", "per-goal")


def search_actions(kind: str, cost_fn, R: int, dist, rng: np.random.Generator, iters: int = 5, samples: int = 1000,
                   elite_frac: float = 0.1) -> list[dict]:
    """Lines 4-5 by one of SEARCHES, on one budget of ``iters`` rounds of ``samples`` draws:

    cem        one CEM on d_m (Sec. 2.5)
    per-goal   R CEMs (R goal objects left); CEM r minimises the distance to goal object r alone,
               ``cost_fn(x, r)``, and draws samples / R a round

    ``cost_fn(x)`` -> d_m (M,); ``cost_fn(x, r)`` -> the distance to the r-th goal object left.  Every
    draw goes through ``cost_fn``, so line 14 still takes the best d_m of them all.  Returns the
    result of each CEM (``cem``'s dicts).

    Two goal objects at 0.2 and 0.8 on a line.  One CEM on the distance to the nearer settles on
    one of them (its last round's draws all at 0.2); one CEM per goal object finds each, with half
    the samples a round:

    >>> goals = np.array([0.2, 0.8])
    >>> cost = lambda x, r=None: np.abs(x - goals).min(1) if r is None else np.abs(x[:, 0] - goals[r])
    >>> box, rng = BoxGaussian([0], [1]), np.random.default_rng(1)
    >>> last = search_actions("cem", cost, 2, box, rng, 4, 100)[0]["history"][-1]["x"]   # (100, 1)
    >>> round(float(last.mean()), 1), round(float(last.std()), 1)
    (0.2, 0.0)
    >>> rs = search_actions("per-goal", cost, 2, box, rng, 4, 100)
    >>> [round(float(r["x"][0]), 1) for r in rs], [len(h["x"]) for h in rs[0]["history"]]
    ([0.2, 0.8], [50, 50, 50, 50])
    """
    if kind == "cem":
        return [cem(cost_fn, dist, rng, iters, samples, elite_frac)]
    check_search(kind)
    check_split(kind, samples, R)
    split = [samples // R + (i < samples % R) for i in range(R)]  # the round's samples, shared out
    return [cem(lambda x, r=r: cost_fn(x, r), dist, rng, iters, m, elite_frac) for r, m in enumerate(split)]


def check_search(kind: str) -> str:
    if kind not in SEARCHES:
        raise UserError(f"unknown --search {kind!r}: use one of {', '.join(SEARCHES)}")
    return kind


def check_split(kind: str, samples: int, n: int) -> None:
    """--search per-goal shares a round's samples over the n goal objects left: at least 2 for each."""
    if n < 1 or samples < 2 * n:
        raise UserError(f"--search {kind} shares {samples} samples a round over {n} goal objects left, but each CEM "
                        f"needs at least 2: raise the samples to {2 * max(n, 1)} or more, or use --search cem")


# ----------------------------------------------------------------------------------------------
# Lines 8-10: f_percept and f_physics as Algorithm 1 calls them (line 6 is observe.py)
# ----------------------------------------------------------------------------------------------
class Learned:
    """f_percept and f_physics in the form ``algorithm1`` calls them, batched in chunks."""

    def __init__(self, model, physics: bool = True, device: str = "cpu", batch: int = 500, precision: str = "fp32"):
        self.model, self.use_physics, self.device, self.batch = model, physics, torch.device(device), batch
        self.autocast = torch.autocast(self.device.type, torch.bfloat16, enabled=precision == "bf16")

    @torch.no_grad()
    def percept(self, S: torch.Tensor) -> torch.Tensor:
        """S (B, n, 3, 64, 64) -> O (B, n, D)."""
        B, n = S.shape[:2]
        if n == 0:
            return torch.zeros(B, 0, self.model.percept.D)
        with TIMERS("percept", B * n), self.autocast:
            return torch.cat([self.model.percept(S[i:i + self.batch].to(self.device)).float().cpu()
                              for i in range(0, B, self.batch)])

    @torch.no_grad()
    def physics_new(self, O_m: torch.Tensor) -> torch.Tensor:
        """Lines 9-10: O_bar_m = f_physics(O_m), and its row 0 (the new block).  O_m (M, n+1, D) -> (M, D).
        Row 0 is f_trans(o_0) + sum_{j>0} f_interact(o_0, o_j) + o_0 (physics.py), so only it is computed."""
        if not self.use_physics:
            return O_m[:, 0]  # No physics: O_bar = O
        with TIMERS("physics", len(O_m)), self.autocast:
            return torch.cat([self.model.physics.first(O_m[i:i + self.batch].to(self.device)).float().cpu()
                              for i in range(0, len(O_m), self.batch)])


# ----------------------------------------------------------------------------------------------
# The four methods: the functions algorithm1 is run with
# ----------------------------------------------------------------------------------------------
class Episode:
    """The state of one build: the MuJoCo world, the blocks placed so far, and the functions
    ``algorithm1`` needs for a method."""

    def __init__(self, method: str, goal: dict, cfg: PlanConfig, rng: np.random.Generator, learned: Learned | None,
                 renderer: SegmentRenderer | SegmentProcess | None):
        self.method, self.goal, self.cfg, self.rng, self.learned, self.renderer = method, goal, cfg, rng, learned, renderer
        self.oracle = method in ORACLES
        self.world = scene_world(len(goal["blocks"]))  # the real world: line 15 and line 3
        self.placed: list[Block] = []  # the simulator's poses: line 3 renders them, score_build scores them
        self.released: list[Block] = []  # the planner's own record: the pose line 15's hand let go of each block at

    def S_goal(self) -> torch.Tensor:
        img, masks = goal_views(self.goal)
        if self.method == "oracle-pixels":  # N copies of the whole goal image: one is used up per step
            return images(img)[None].expand(len(masks), -1, -1, -1)  # (N, 3, 64, 64)
        return to_segments(img, masks)  # (N, 3, 64, 64)

    def percept(self, S):
        if self.oracle:
            return S.flatten(2)  # pixels are the objects' representations   (B, n, 3*64*64)
        return self.learned.percept(S)

    def physics_new(self, O_m):
        if self.oracle:
            return O_m[:, 0]  # the simulator already ran, in observe
        return self.learned.physics_new(O_m)

    def segment_placed(self) -> torch.Tensor:
        if self.oracle or not self.placed:  # the oracles compare pixels of the new block only
            return torch.zeros(0, 3, data.IMG, data.IMG)
        with TIMERS("segment placed"):
            self.world.reset(self.placed)
            return to_segments(self.world.render(), self.world.masks())  # (n, 3, 64, 64)

    def lift(self, actions: np.ndarray) -> np.ndarray:
        """--hand-lift: line 6 at the pose line 15 will release at (``hand_lift``), judged against the
        hand's record of its releases, never the simulator's poses; else the actions as drawn."""
        return hand_lift(actions, self.released) if self.cfg.hand_lift and self.released else actions

    def observe(self, actions: np.ndarray) -> torch.Tensor:
        if not self.oracle:
            return self.renderer(self.lift(actions))  # (M, 3, 64, 64)
        with TIMERS("simulate", len(actions)):
            out, sim = [], oracle_world(self.placed)
            for a in actions:  # MuJoCo: drop a_m onto the placed blocks, let it settle, look
                sim.drop(self.placed, action_block(a), self.cfg.settle_steps)
                img = sim.render()
                if self.method == "oracle-objects":
                    img = img * sim.masks()[-1][..., None]  # the new block's segment
                out.append(img)
            return images(np.stack(out))  # (M, 3, 64, 64)

    def execute(self, a: np.ndarray) -> None:
        with TIMERS("execute"):
            self.placed = self.world.drop(self.placed, action_block(a), self.cfg.settle_steps)
            self.released.append(self.world.let_go)  # what the hand knows: where it let go, not where the block came to rest

    def search(self, cost_fn):
        iters, samples = (self.cfg.oracle_iters, self.cfg.oracle_samples) if self.oracle else (self.cfg.iters, self.cfg.samples)
        return search_actions(self.cfg.search, cost_fn, getattr(cost_fn, "R", 1), action_dist(self.cfg), self.rng,
                              iters, samples, self.cfg.elite_frac)

    def run(self, on_step=None, **hooks) -> list[dict]:
        if isinstance(self.renderer, SegmentProcess) and not self.oracle:  # lines 6 and 8 overlapped, same values
            hooks.setdefault("embed", lambda a: self.renderer.encode(self.lift(a), self.percept))
        hooks.setdefault("order", line14_order(self.cfg.order, goal_views(self.goal)[1]))  # --order (greedy: None)
        return algorithm1(self.S_goal(), self.percept, self.physics_new, self.observe, self.segment_placed,
                          self.execute, self.search, on_step, **hooks)


def hand_lift(actions: np.ndarray, released: list[Block]) -> np.ndarray:
    """Each action's release height raised by 0.05 until its block overlaps none of the ``released``
    blocks, as ``World.drop`` raises it before it lets go (line 15): a hand cannot put a block inside
    another.  Beyond the paper (--hand-lift): line 6 then shows f_percept the pose the block is
    released from, not one inside its neighbour, whose outcome the training pairs never show.  The
    planner passes its hand's record of where it let go (``Episode.released``), never the
    simulator's poses; a block that slid or fell after its release is then not where the record
    says (results/NOTES.md section 23).  actions (M, 8).

    >>> a = np.array([[0, 0.2, 0, -0.1, 0, 1, 0, 0], [0, 2.0, 0, -0.1, 0, 1, 0, 0]])   # into a placed cube, beside it
    >>> hand_lift(a, [Block("cube", [0, 0, -0.1])])[:, A_Z].round(2).tolist()
    [0.7, -0.1]
    """
    out, world = actions.copy(), oracle_world(released)
    reach = {s: float(np.hypot(*HALF[s][:2])) for s in SHAPES}  # the farthest a footprint reaches at any yaw
    P = np.array([b.pos for b in released])  # (n, 3)
    r_P = np.array([reach[b.shape] for b in released])  # (n,)
    r_a = np.array([reach[SHAPES[int(k)]] for k in actions[:, A_SHAPE]])  # (M,)
    d = np.abs(actions[:, None, A_XYZ] - P[None])  # (M, n, 3)
    near = ((d[..., 0] < r_a[:, None] + r_P) & (d[..., 1] < r_a[:, None] + r_P) & (d[..., 2] < 0.8)).any(1)  # (M,) only these can overlap
    for shape in np.unique(actions[near, A_SHAPE]).astype(int):
        world.reset(released + [action_block(actions[np.flatnonzero(actions[:, A_SHAPE] == shape)[0]])])
        for m in np.flatnonzero(near & (actions[:, A_SHAPE] == shape)):
            b = action_block(out[m])
            world.set_block(len(released), b)
            out[m, A_Z] = world.raise_clear(len(released), b, forward=False).pos[2]
    return out


def oracle_world(placed: list[Block]) -> World:
    """The oracles' simulator: room for the placed blocks and one more block of any shape, and no
    more, since every parked body still costs MuJoCo collision checks (results/NOTES.md: a drop
    onto 3 placed blocks, 21.7 CPU ms in scene_world(5)'s 16 bodies, 13.0 in this world's 7).
    Cached in ``data.WORLDS``.

    >>> w = oracle_world([Block("cube", [0, 0, 0])]); sorted(w.capacity.values())
    [1, 1, 2]
    """
    cap = tuple(sum(b.shape == s for b in placed) + 1 for s in SHAPES)
    key = ("oracle", cap)
    if key not in data.WORLDS:
        data.WORLDS[key] = World(dict(zip(SHAPES, cap)))
    return data.WORLDS[key]


def goal_views(goal: dict) -> tuple[np.ndarray, np.ndarray]:
    """The goal image (64, 64, 3) and its visible masks (N, 64, 64): the set's own png and
    masks.npz, or our render of the goal's json state for a goal that has none."""
    if goal.get("image") is not None and goal.get("masks") is not None:
        return goal["image"], goal["masks"]
    w = scene_world(len(goal["blocks"]))
    w.reset(goal["blocks"])
    return w.render(), w.masks()


# ----------------------------------------------------------------------------------------------
# The metric (goals/README.md; OP3's public code)
# ----------------------------------------------------------------------------------------------
def block_error(a: Block, b: Block) -> float:
    """Mean over xyz of the squared position difference + mean over rgb of the squared colour
    difference.

    >>> block_error(Block("cube", [0, 0, 0], rgb=[1, 0, 0]), Block("cube", [0, 0, 0.3], rgb=[1, 0, 0]))
    0.03
    """
    return round(float(np.mean((a.pos - b.pos) ** 2) + np.mean((a.rgb - b.rgb) ** 2)), 12)


def match_blocks(goal: list[Block], built: list[Block]) -> list[dict]:
    """Greedy matching: each goal block, in goal order, takes the remaining built block with the
    smallest ``block_error``.  Ties are broken by the built blocks' contents, never by their
    order, so permuting ``built`` permutes nothing in the result.  A goal block left without a
    built block gets error inf.

    >>> g = [Block("cube", [0, 0, 0], rgb=[1, 0, 0]), Block("cube", [1, 0, 0], rgb=[0, 0, 1])]
    >>> b = [Block("cube", [1, 0, 0.3], rgb=[0, 0, 1]), Block("tetrahedron", [0, 0, 0], rgb=[1, 0, 0])]
    >>> [(m["built"], m["error"], m["same_shape"]) for m in match_blocks(g, b)]
    [(1, 0.0, False), (0, 0.03, True)]
    """
    key = lambda j: (built[j].shape, *built[j].pos.round(9), *built[j].rgb.round(9))
    left = sorted(range(len(built)), key=key)  # a canonical order: first minimum = same block whatever the input order
    out = []
    for i, g in enumerate(goal):
        if not left:
            out.append(dict(goal=i, built=None, error=float("inf"), same_shape=False))
            continue
        errs = [block_error(g, built[j]) for j in left]
        j = left.pop(int(np.argmin(errs)))
        out.append(dict(goal=i, built=j, error=min(errs), same_shape=g.shape == built[j].shape))
    return out


def score_build(goal: list[Block], built: list[Block], threshold: float = 0.2) -> dict:
    """Success of a build: every matched pair of the same shape and the largest error below
    ``threshold``.  A block of the wrong shape fails the build even where it lies exactly:

    >>> g = [Block("cube", [0, 0, 0]), Block("cube", [1, 0, 0])]
    >>> r = score_build(g, [Block("cube", [1, 0, 0.3]), Block("cube", [0, 0, 0])]); r["success"], r["max_error"]
    (True, 0.03)
    >>> r = score_build(g, [Block("cube", [1, 0, 0]), Block("tetrahedron", [0, 0, 0])]); r["success"], r["max_error"]
    (False, 0.0)
    """
    matches = match_blocks(goal, built)
    max_error = max((m["error"] for m in matches), default=0.0)
    shapes_ok = all(m["same_shape"] for m in matches) and len(built) == len(goal)
    return dict(success=bool(shapes_ok and max_error < threshold), max_error=max_error, shapes_ok=shapes_ok,
                matches=matches)


def accuracy_curve(results: list[dict], thresholds=THRESHOLDS) -> list[tuple[float, float]]:
    """Accuracy (0-1) of scored builds at each threshold (shapes must match at every threshold).

    >>> accuracy_curve([dict(max_error=0.03, shapes_ok=True), dict(max_error=0.3, shapes_ok=True)], (0.1, 0.5))
    [(0.1, 0.5), (0.5, 1.0)]
    """
    n = max(len(results), 1)
    return [(t, sum(r["shapes_ok"] and r["max_error"] < t for r in results) / n) for t in thresholds]


# ==============================================================================================
# Plumbing: the config, building every goal of a folder, and the command line
# ==============================================================================================
@dataclass
class PlanConfig:
    """Build goal towers with Algorithm 1 + CEM and score them."""
    checkpoint: str = "results/o2p2_medium.pt"
    "trained O2P2 weights (train.load_model); the oracle methods do not need them"
    goals: str = "goals/pyramid"
    "a goal set (goals.json, <id>.png, masks.npz), a folder of sets, or random:K (K random structures, saved under OUT)"
    method: str = "ours"
    "ours | nophysics | oracle-pixels | oracle-objects"
    limit: int = 0
    "build at most this many goals per set (0 = all)"
    first: int = 0
    "skip the first this many goals of each set (the validation goals: --first 10 --limit 20)"
    out: str = ""
    "output folder (default runs/plan/METHOD): SET/ID.json, SET.png, summary.json"
    iters: int = 3
    "CEM iterations per action (paper 5)"
    samples: int = 300
    "M, action samples per CEM iteration (paper 1000)"
    elite_frac: float = 0.1
    "fraction of the samples the next iteration's distribution is fitted to (paper 0.1)"
    oracle_iters: int = 3
    "CEM iterations per action for the oracle methods"
    oracle_samples: int = 100
    "samples per CEM iteration for the oracle methods (each is a MuJoCo rollout)"
    search: str = "cem"
    "lines 4-5: cem (the paper's one CEM) | per-goal (one CEM per goal object left, on its distance alone; the same budget)"
    order: str = "greedy"
    "line 14: greedy (the paper's: any goal object left) | bottom-up (only the lowest goal segments left, read off the goal image's masks; beyond the paper)"
    shape_floor: float = 0.02
    "CEM: no shape's probability drops below this"
    hand_lift: bool = False
    "line 6 sees each sampled block where line 15's hand releases it: raised by 0.05 until it overlaps none of the poses the hand let go of the placed blocks at (not in the paper)"
    footprint: bool = True
    "x bounds per shape: a block's footprint stays where a cube's can be in the box (rectangles |x| <= 1.35); at the box edge a rectangle is cut by the image border and its segment passes for a cube's (results/NOTES.md)"
    settle_steps: int = 1000
    "physics steps after a release (1000 = 2 s, the original's horizon; stops early at rest)"
    threshold: float = 0.2
    "a build succeeds when every shape matches and the largest matched error is below this"
    batch: int = 500
    "samples per model call"
    precision: str = "fp32"
    "f_percept and f_physics while planning: fp32, or bf16 (autocast; f_percept about a third faster on CPUs with bf16 units, object vectors within ~0.2%, so costs and chosen actions can differ slightly)"
    render_process: bool = False
    "line 6 in a second process, chunk by chunk, while f_percept encodes the chunk before (same segments and values; it needs a second core)"
    device: str = "cpu"
    "cpu or cuda"
    threads: int = 2
    "torch CPU threads"
    seed: int = 0
    "goal j of a set is planned with numpy Generator([seed, j])"


PRESETS = {
    "tiny": dict(checkpoint="runs/tiny/ckpt.pt", iters=2, samples=100, oracle_iters=2, oracle_samples=30, limit=2),
    "paper": dict(iters=5, samples=1000, elite_frac=0.1, oracle_iters=5, oracle_samples=1000),
}  # --extended: the paper's budget and all beyond the paper that builds more, from what the planner knows (the
PRESETS["extended"] = {**PRESETS["paper"], "order": "bottom-up", "hand_lift": True}  # goal masks, its hand's record)


def check_method(method: str) -> str:
    if method not in METHODS:
        raise UserError(f"unknown method {method!r}: use one of {', '.join(METHODS)}")
    return method


def check_config(cfg: PlanConfig) -> None:
    """Bad settings as one clear message, before anything slow starts."""
    check_method(cfg.method)
    if cfg.goals.startswith("random:") and not cfg.goals[7:].isdigit():
        raise UserError(f"--goals random:K needs a number of goals K, got {cfg.goals!r}")
    if cfg.limit < 0:
        raise UserError(f"--limit must be 0 (all goals) or a positive number, got {cfg.limit}")
    check_search(cfg.search)
    check_order(cfg.order)
    for name in ("iters", "oracle_iters"):
        if getattr(cfg, name) < 1:
            raise UserError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(cfg, name)}")
    for name in ("samples", "oracle_samples"):
        if getattr(cfg, name) < 2:
            raise UserError(f"--{name.replace('_', '-')} must be at least 2, got {getattr(cfg, name)}")
    if not 0 < cfg.elite_frac <= 1:
        raise UserError(f"--elite-frac must be in (0, 1], got {cfg.elite_frac}")
    if not 0 <= cfg.shape_floor < 1 / len(SHAPES):
        raise UserError(f"--shape-floor must be in [0, 1/3), got {cfg.shape_floor}")
    if not cfg.threshold > 0:
        raise UserError(f"--threshold must be positive (a build succeeds when its largest matched error is below it; "
                        f"Table 1's is 0.2), got {cfg.threshold:g}")
    if cfg.precision not in ("fp32", "bf16"):
        raise UserError(f"--precision must be fp32 or bf16, not {cfg.precision!r}")
    if cfg.batch < 1 or cfg.settle_steps < 1:
        raise UserError("--batch and --settle-steps must be positive")
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise UserError("--device cuda asked for, but torch sees no CUDA GPU; use --device cpu")


def goal_folder(cfg: PlanConfig, out: Path) -> str:
    """--goals itself, or for random:K, K random stable structures (2-6 blocks, data.random_goal)
    saved as the set out/random_goals."""
    if not cfg.goals.startswith("random:"):
        return cfg.goals
    rng = np.random.default_rng([cfg.seed, 7])
    made = [{**data.random_goal(rng, int(rng.integers(2, 7))), "id": i} for i in range(int(cfg.goals[7:]))]
    folder = data.save_goal_set(made, out / "random_goals")
    print(f"made {len(made)} random goals in {folder}")
    return str(folder)


def frame(img: np.ndarray, ok: bool) -> np.ndarray:
    """A 2-pixel green (success) or red (failure) border."""
    img = img.copy()
    c = (40, 200, 40) if ok else (220, 40, 40)
    img[:2], img[-2:], img[:, :2], img[:, -2:] = c, c, c, c
    return img


def build_set(set_dir: Path, goals: list[dict], method: str, cfg: PlanConfig, learned, renderer, out: Path,
              prog=None, done=0, episode=None):
    """Build the goals of one set; writes out/SET/ID.json and out/SET.png.  Returns the results.
    ``episode`` makes each build (default ``Episode``; experiments/ may pass a planner of their own)."""
    episode = episode or Episode
    results, pics = [], []
    for j, goal in enumerate(goals):
        ep = episode(method, goal, cfg, np.random.default_rng([cfg.seed, cfg.first + j]), learned, renderer)
        t0 = time.perf_counter()

        def tick(step):
            nonlocal done
            done += 1
            if prog is not None:
                acc = sum(r["success"] for r in results) / max(len(results), 1)
                prog.update(done, goal=f"{set_dir.name}/{goal['id']}", d=step["d"], acc=acc)

        steps = ep.run(on_step=tick)
        sec = (time.perf_counter() - t0) / max(len(steps), 1)
        s = score_build(goal["blocks"], ep.placed, cfg.threshold)
        ep.world.reset(ep.placed)
        built_img = ep.world.render()
        r = dict(set=set_dir.name, id=goal["id"], method=method, success=s["success"], max_error=s["max_error"],
                 shapes_ok=s["shapes_ok"], errors=[m["error"] for m in s["matches"]], matches=s["matches"],
                 seconds_per_action=sec, seconds=sec * len(steps), goal=[b.to_json() for b in goal["blocks"]],
                 built=[b.to_json() for b in ep.placed], released=[b.to_json() for b in ep.released],
                 actions=[dict(shape=SHAPES[int(st["action"][A_SHAPE])], x=st["action"][A_X], y=st["action"][A_Y],
                               z=st["action"][A_Z], yaw=st["action"][A_YAW], rgb=st["action"][A_RGB].tolist(),
                               d=st["d"], goal_object=st["goal_object"]) for st in steps])
        util.write_json(out / set_dir.name / f"{goal['id']}.json", r)
        results.append(r)
        pics.append(np.concatenate([goal_views(goal)[0], frame(built_img, s["success"])], 1))
    if pics:
        util.write_png(out / f"{set_dir.name}.png", util.image_grid([pics[i:i + 4] for i in range(0, len(pics), 4)]))
    return results, done


def run(cfg: PlanConfig, method: str | None = None, quiet: bool = False, summary_name: str = "summary.json") -> dict:
    """Build every goal under ``cfg.goals`` with one method.  Returns the summary."""
    method = method or cfg.method
    out = Path(cfg.out or f"runs/plan/{method}")
    cfg = replace(cfg, goals=goal_folder(cfg, out))
    sets = data.goal_sets(cfg.goals)
    torch.set_num_threads(cfg.threads)
    learned, renderer = None, None
    if method not in ORACLES:
        learned = Learned(train.load_model(cfg.checkpoint, cfg.device), method == "ours", cfg.device, cfg.batch,
                          cfg.precision)
        renderer = SegmentProcess() if cfg.render_process else SegmentRenderer()
    goals = {s: data.load_goals(s)[cfg.first: cfg.first + cfg.limit if cfg.limit else None] for s in sets}
    if cfg.search == "per-goal":  # the first step shares its samples over every goal object
        check_split("per-goal", cfg.oracle_samples if method in ORACLES else cfg.samples,
                    max((len(g["blocks"]) for gs in goals.values() for g in gs), default=1))
    prog = util.Progress(sum(len(g["blocks"]) for gs in goals.values() for g in gs), unit="actions", every=5.0, name="plan")
    TIMERS.clear()
    results, done = [], 0
    for s in sets:
        res, done = build_set(s, goals[s], method, cfg, learned, renderer, out, prog, done)
        results += res
    if renderer is not None:
        renderer.close()
    n_ok, n = sum(r["success"] for r in results), len(results)
    n_actions = sum(len(r["actions"]) for r in results)
    sec = sum(r["seconds"] for r in results) / max(n_actions, 1)  # mean over every planned action
    iters, samples = (cfg.oracle_iters, cfg.oracle_samples) if method in ORACLES else (cfg.iters, cfg.samples)
    curve = accuracy_curve(results)
    summary = dict(method=method, goals=str(cfg.goals), accuracy=n_ok / max(n, 1), n_success=n_ok, n=n,
                   seconds_per_action=sec, search=cfg.search, order=cfg.order,
                   cem=dict(iters=iters, samples=samples, elite_frac=cfg.elite_frac),
                   time_share={k: round(v, 3) for k, v in TIMERS.items()}, accuracy_vs_threshold=curve,
                   per_set={s.name: [r["success"] for r in results if r["set"] == s.name] for s in sets},
                   config=asdict(cfg))
    util.write_json(out / summary_name, summary)
    if not quiet:
        print(f"seconds/action {sec:.2f} (mean over {n_actions} actions; --search {cfg.search}, {iters} x {samples} "
              f"samples; {TIMERS.share()})")
        print("accuracy vs threshold: " + "  ".join(f"{t:g}: {100 * a:.0f}%" for t, a in curve))
        print(f"wrote {out}/{summary_name}, per-goal json and goal | built pictures")
        print(f"accuracy {100 * n_ok / max(n, 1):.1f}% ({n_ok}/{n})  method {method}  goals {cfg.goals}")
    return summary


def parse(argv=None) -> PlanConfig:
    """The command line as a checked PlanConfig; ``--random-goals K`` is short for ``--goals random:K``.

    >>> c = parse(["--random-goals", "3", "--paper"]); c.goals, c.iters, c.samples
    ('random:3', 5, 1000)
    >>> c = parse(["--tiny", "--samples", "7"]); c.checkpoint, c.iters, c.samples   # a flag wins over its preset
    ('runs/tiny/ckpt.pt', 2, 7)
    """
    argv, out = list(sys.argv[1:] if argv is None else argv), []
    while argv:
        a = argv.pop(0)
        out += ["--goals", f"random:{argv.pop(0)}"] if a == "--random-goals" and argv else [a]
    cfg = util.cli(PlanConfig, PRESETS, out, description=__doc__.split("\n")[0])
    check_config(cfg)
    return cfg


def main(argv=None):
    run(parse(argv))


if __name__ == "__main__":
    util.main_guard(main)
