"""plan.py -- planning with the learned model: build goal towers (O2P2, Janner et al. ICLR 2019,
Section 2.5, Algorithm 1), and score the builds as Table 1 does (Sec. 4.2).

    python plan.py --goals goals/pyramid --limit 3                  # ours, results/o2p2_medium.pt

More: ``--method oracle-objects --goals goals --limit 3`` (every set, 3 goals each), ``--goals
random:5`` (5 random stable structures, data.random_goal).  The file follows the paper: Algorithm 1
first, then what it is run with (CEM for lines 4-5, line 6's renderer, f_percept and f_physics, the
four methods), then the metric, then the runner that builds a folder of goals.  Table 1, the
diagnosis and Figs. 6-9 run this planner from experiments/ (table1.py, diagnose.py, figures.py).

Methods (Sec. 4.2, Table 1): ``ours`` (learned physics), ``nophysics`` (O_bar = O),
``oracle-pixels`` (MuJoCo simulates each sampled action; cost = pixel L2 between the simulated
outcome and the goal image) and ``oracle-objects`` (MuJoCo, and the cost of a sample is the pixel
L2 between the simulated new block's segment and its nearest remaining goal segment).  All four run
through the same ``algorithm1``: the oracles put the true simulator into line 6 (they observe the
settled outcome) and make lines 8-9 the identity on pixels.  Table 1's black-box column (SAVP in
the paper) is an object-agnostic stand-in that plans through the same ``algorithm1``: experiments/savp.py.

Metric (SPEC.md, OP3's public code): each goal block in turn is matched to the remaining built
block with the smallest error = mean over xyz of the squared position difference + mean over rgb
of the squared colour difference; a build succeeds when every matched pair has the same shape and
the largest error is below 0.2.

Speed: every run prints seconds per action and where they went; the measured numbers (paper CEM
settings, oracles, a sample of line 6) are in the README (section 3) and results/NOTES.md.

Letters in shape comments: M action samples, N goal objects, R goal objects still to build, n blocks
placed so far, D object size.  An action is 8 numbers (shape id, x, y, z, yaw, r, g, b): (M, 8).
"""
from __future__ import annotations

import multiprocessing
import os
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

os.environ.setdefault("LP_NUM_THREADS", "0")  # Mesa's software GL draws in the calling thread: no thread handoffs per frame
import numpy as np  # noqa: E402
import torch  # noqa: E402

import data  # noqa: E402  (sets MUJOCO_GL before mujoco is imported)
import mujoco  # noqa: E402
import train  # noqa: E402
from data import HALF, SHAPES, Block, UserError, World, scene_world
from perceive import images, segments as to_segments  # the model's input forms

METHODS = ("ours", "nophysics", "oracle-pixels", "oracle-objects")
ORACLES = ("oracle-pixels", "oracle-objects")
THRESHOLDS = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0)  # accuracy-vs-threshold curve
RECT = SHAPES.index("horizontal_rectangle")
A_SHAPE, A_X, A_Y, A_Z, A_YAW, A_RGB = 0, 1, 2, 3, 4, slice(5, 8)  # columns of an action
A_XYZ = slice(A_X, A_Z + 1)
TIMERS = data.Timers()  # where the seconds of a planned action go (printed by ``run``)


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
    goal_source: str = "files"
    "files: goal segments from the set's png and masks.npz; render: our render of the goal's json state"
    search: str = "cem"
    "lines 4-5: cem (the paper's one CEM) | per-goal (one CEM per goal object left, on its distance alone) | restarts (--restarts CEMs); all share one budget"
    restarts: int = 2
    "independent CEMs of --search restarts (each gets 1/restarts of the samples of every round)"
    action_range: str = "train"
    "the box actions are drawn from: train (the training data's held block, TRAIN_RANGE; default: it builds more, README section 3) | goals (where goal blocks lie, GOAL_RANGE)"
    shape_floor: float = 0.02
    "CEM: no shape's probability drops below this"
    footprint: bool = True
    "x bounds per shape: a block's footprint stays where a cube's can be in the box (rectangles |x| <= 1.35 in train); at the box edge a rectangle is cut by the image border and its segment passes for a cube's (README section 3)"
    settle_steps: int = 1000
    "physics steps after a release (1000 = 2 s, the original's horizon; stops early at rest)"
    threshold: float = 0.2
    "a build succeeds when every shape matches and the largest matched error is below this"
    shadows: bool = False
    "shadow maps in our renders of placed blocks (the training data has none; sampled blocks never need them)"
    oracle_shadows: bool = False
    "shadow maps in the oracles' renders and in goals made with --goal-source render (the pngs have them; far slower, see README)"
    batch: int = 500
    "samples per model call"
    extra_terms: bool = False
    "beyond Algorithm 1 for the block world: add Sec. 4.4's two pixel terms (the Sawyer's cost, pixel_terms) to d_m; ours and nophysics"
    w_obs: float = 10.0
    "--extra-terms: weight of L2(f_render(o_bar), s_goal) (mean squared [0, 1] pixel error, times the mean distance between goal objects)"
    w_move: float = 10.0
    "--extra-terms: weight of L2(f_render(o_m), f_render(o_bar)), how far f_physics moves the new block (same units)"
    extra_frac: float = 0.25
    "--extra-terms: the pixel terms are rendered for this best fraction (by d_m) of each batch; the rest get the batch's largest"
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
}


# ==============================================================================================
# ALGO LOGIC: Algorithm 1 and what it runs with (Sec. 2.5), the metric (Sec. 4.2)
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
#   15      Execute action a_m* and remove object g_m* from the goal: O_goal = O_goal \ {o_{g_m*}^goal}
#   16  end while
#
# Sec. 2.5: "we used CEM starting from a uniform distribution with five iterations, 1000 samples per
# iteration, and used the top 10% of samples to fit the subsequent iteration's sampling distribution"
# (--paper).  Here lines 4-5 are `search_actions` (--search cem, the paper's, by default; per-goal
# and restarts share the same budget), and line 14 takes the best action of every sample drawn
# (the paper does not say which round's samples line 14 sees; README, Differences from the paper).
def algorithm1(S_goal, percept, physics_new, observe, segment_placed, execute, search, on_step=None, *,
               embed=None, extra_cost=None) -> list[dict]:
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

    Two optional hooks, for variants of the paper's algorithm (None, the default, is the paper's):

    embed           actions (M, 8) numpy -> o_m torch (M, 1, D): replaces lines 6-8's
                    f_percept(observe(a)) (``observe`` is then not called), e.g. an embedder of
                    actions, o_m = f_embed(a_m) (Sec. 4.4), or lines 6 and 8 overlapped over two
                    processes (``RenderProcess.encode``, the same values)
    extra_cost      (actions (M, 8), o_m (M, D), o_bar (M, D), goal_index (M,) numpy ints into the
                    original S_goal / O_goal rows) -> torch or numpy (M,): added to d_m before line
                    14 (so CEM minimises the sum as well)

    Returns one record per executed action: the action, its cost d (d_m*, plus extra_cost), the
    goal object removed, and all the samples scored for it with their costs.
    """
    O_goal = percept(S_goal[None])[0]  # 1: O_goal = f_percept(S_goal)   (N, D)
    remaining = list(range(len(O_goal)))  #    which o_goal are still in O_goal
    steps = []
    while remaining:  # 2: while O_goal is nonempty
        S_curr = segment_placed()  # 3: segment the objects already placed   (n, ...)
        O_curr = percept(S_curr[None])[0]  # 8 (its S_curr part), encoded once per step   (n, D)
        O_left = O_goal[remaining]  # (R, D)
        scored = []  # every (a_m, d_m, g_m) of this step

        def cost_fn(a, r=None):  # 4: for m = 1..M, all M at once; a (M, 8) drawn by `search` (5)
            o_m, o_bar, d_m, g_m = score_actions(a, observe, percept, physics_new, O_curr, O_left, embed)  # 6-12
            goal_index = np.asarray(remaining)[g_m.numpy()]  # (M,) rows of the original O_goal
            d = d_m.numpy()
            if extra_cost is not None:
                d = d + np.asarray(torch.as_tensor(extra_cost(a, o_m, o_bar, goal_index)).double())
            scored.append((np.asarray(a), d, goal_index))
            if r is None:
                return d
            d_r = (o_bar.double() - O_left[r].double()).norm(dim=1).numpy()  # ||o_r^goal - o_bar||_2, goal r alone
            if extra_cost is not None:
                d_r = d_r + np.asarray(torch.as_tensor(extra_cost(a, o_m, o_bar, np.full(len(a), remaining[r]))).double())
            return d_r

        cost_fn.R = len(remaining)  # a search may also score against goal object r < R alone: cost_fn(a, r)
        search(cost_fn)  # 4-5 (13): sample and score M actions (search_actions: CEM, one per goal object, restarts)
        a_all, d_all, g_all = (np.concatenate([s[i] for s in scored]) for i in range(3))  # (M * iters, ...)
        m_star = int(np.argmin(d_all))  # 14: m* = argmin_m d_m
        k = int(g_all[m_star])  #     g_m*, as an index into the original O_goal
        execute(a_all[m_star])  # 15: execute a_m* in MuJoCo ...
        remaining.remove(k)  #     ... and remove o_{g_m*}^goal from O_goal
        steps.append(dict(action=a_all[m_star], d=float(d_all[m_star]), goal_object=k, samples=a_all, d_all=d_all,
                          S_curr=S_curr))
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
# Lines 4-5: actions and the cross-entropy method (Sec. 2.5)
# ----------------------------------------------------------------------------------------------
def action_block(a: np.ndarray) -> Block:
    """An action (shape id, x, y, z, yaw, r, g, b) as the block it drops.

    >>> b = action_block(np.array([1, 0.5, -0.2, 1.0, 0.0, 1, 0, 0])); b.shape, b.pos.tolist()
    ('horizontal_rectangle', [0.5, -0.2, 1.0])
    """
    return Block(SHAPES[int(a[A_SHAPE])], a[A_X:A_Z + 1], data.yaw_quat(float(a[A_YAW])), np.clip(a[A_RGB], 0, 1))


# The box of (x, y, z) a block is dropped from, as (low, high).  TRAIN_RANGE is where the training
# data holds its block (x ~ U[-1.75, 1.75], y ~ U[-0.5, 0], z ~ U[0, 3]; z down to a block on the
# floor).  GOAL_RANGE is where goal blocks lie, from the Table 1 sets and goals/sawyer, with a margin
# of about 0.1: x -2.30..2.13 (spike), y -0.93..0.24 (spike, stacked; two fallen stacked blocks at
# y 1.11 and 1.82 are left out), z up to 2.30; the release height keeps the training data's 3.0
# (test_o2p2.py checks that every goal block but those two lies inside it).  The model never saw a
# held block outside TRAIN_RANGE, so GOAL_RANGE asks it to generalise (README, Differences).
TRAIN_RANGE = ((-1.75, -0.5, -0.1), (1.75, 0.0, 3.0))
GOAL_RANGE = ((-2.4, -1.05, -0.1), (2.4, 0.35, 3.0))
RANGES = {"goals": GOAL_RANGE, "train": TRAIN_RANGE}


def action_ranges(cfg: PlanConfig) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of the continuous part (x, y, z, yaw, r, g, b), from --action-range.

    >>> lo, hi = action_ranges(PlanConfig(action_range="train")); lo[:3].tolist(), hi[:3].tolist()
    ([-1.75, -0.5, -0.1], [1.75, 0.0, 3.0])
    """
    if cfg.action_range not in RANGES:
        raise UserError(f"unknown --action-range {cfg.action_range!r}: use one of {', '.join(RANGES)}")
    (x0, y0, z0), (x1, y1, z1) = RANGES[cfg.action_range]
    return np.array([x0, y0, z0, 0.0, 0.0, 0.0, 0.0]), np.array([x1, y1, z1, np.pi, 1.0, 1.0, 1.0])


def x_margins(cfg: PlanConfig) -> np.ndarray:
    """How far inside the box's x bounds each shape's centre must stay (--footprint): the part of
    its half length beyond a cube's, so that every shape's footprint stays inside the footprint a
    cube can have in the box.  Beyond the paper: at the training box's edge, x = +-1.75, a
    rectangle (half length 0.8) reaches x +-2.55, past the image border (about +-1.9 at the front
    of a block at y = 0: the camera at y = 5 with fovy 45), and its visible segment is the size of a
    cube's; no goal rectangle lies beyond |x| = 1.11 (README section 3).

    >>> x_margins(PlanConfig()).tolist(), x_margins(PlanConfig(footprint=False)).tolist()
    ([0.0, 0.4, 0.0], [0.0, 0.0, 0.0])
    """
    return np.array([HALF[s][0] - HALF["cube"][0] if cfg.footprint else 0.0 for s in SHAPES])


def action_dist(cfg: PlanConfig, k: int = 1) -> "ActionDist":
    """Line 5's uniform distribution over actions for a config: its box, shape floor and x margins."""
    return ActionDist(*action_ranges(cfg), k=k, floor=cfg.shape_floor, x_margin=x_margins(cfg))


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


SEARCHES = ("cem", "per-goal", "restarts")


def search_actions(kind: str, cost_fn, R: int, dist, rng: np.random.Generator, iters: int = 5, samples: int = 1000,
                   elite_frac: float = 0.1, restarts: int = 2) -> list[dict]:
    """Lines 4-5 by one of SEARCHES, all on one budget of ``iters`` rounds of ``samples`` draws:

    cem        one CEM on d_m (Sec. 2.5)
    per-goal   R CEMs (R goal objects left); CEM r minimises the distance to goal object r alone,
               ``cost_fn(x, r)``, and draws samples / R a round
    restarts   ``restarts`` independent CEMs on d_m, each drawing samples / restarts a round

    ``cost_fn(x)`` -> d_m (M,); ``cost_fn(x, r)`` -> the distance to the r-th goal object left.  Every
    draw goes through ``cost_fn``, so line 14 still takes the best d_m of them all.  Returns the
    result of each CEM (``cem``'s dicts).

    Two goal objects at 0.2 and 0.8 on a line; one CEM per goal object finds each:
    >>> goals = np.array([0.2, 0.8])
    >>> cost = lambda x, r=None: np.abs(x - goals).min(1) if r is None else np.abs(x[:, 0] - goals[r])
    >>> rs = search_actions("per-goal", cost, 2, BoxGaussian([0], [1]), np.random.default_rng(0), 4, 100)
    >>> [round(float(r["x"][0]), 1) for r in rs]
    [0.2, 0.8]
    """
    if kind == "cem":
        return [cem(cost_fn, dist, rng, iters, samples, elite_frac)]
    if kind not in SEARCHES:
        raise UserError(f"unknown --search {kind!r}: use one of {', '.join(SEARCHES)}")
    n = R if kind == "per-goal" else restarts
    check_split(kind, samples, n)
    split = [samples // n + (i < samples % n) for i in range(n)]  # the round's samples, shared out
    if kind == "per-goal":
        return [cem(lambda x, r=r: cost_fn(x, r), dist, rng, iters, m, elite_frac) for r, m in enumerate(split)]
    return [cem(cost_fn, dist, rng, iters, m, elite_frac) for m in split]


def check_split(kind: str, samples: int, n: int) -> None:
    """A search that shares a round's samples over n CEMs needs at least 2 for each."""
    if n < 1 or samples < 2 * n:
        what = "goal objects left" if kind == "per-goal" else "restarts"
        raise UserError(f"--search {kind} shares {samples} samples a round over {n} {what}, but each CEM needs "
                        f"at least 2: raise the samples to {2 * max(n, 1)} or more, or use --search cem")


# ----------------------------------------------------------------------------------------------
# Line 6: observe sampled actions as segments
# ----------------------------------------------------------------------------------------------
class ActionRenderer:
    """Algorithm 1, line 6, for a batch: each sampled block held alone at its pose, seen as a
    segment (the image masked to the block), exactly as ``data.render_segment`` sees it, in one
    public ``mujoco.Renderer`` draw instead of two.

    The floor is hidden (geom group 2 switched off): without shadows a lone block's pixels do not
    depend on the floor, and the sky is black, so the block's mask at 128 is rgb > 0 and needs no
    segmentation render.  The block is pasted over one cached render of the empty scene, and only
    the part of the 64-pixel image it reaches is downsampled.  The result equals
    ``data.render_segment`` bit for bit (test_o2p2.py checks it); blocks darker than ``DARK`` (max
    rgb), whose pixels could read 0, go through ``data.render_segment`` itself.

    A batch (``__call__``, ``segments``) does the same arithmetic for all its samples at once: each
    sample only moves its block's body (``mj_kinematics``, no reset) and renders into one buffer;
    then every block whose 64-pixel rows and columns fit in a window of ``WIN`` is pasted over
    the floor, downsampled and masked in that window, all windows in one numpy pass (the same
    float32 operations as ``data.downsample2``, so still bit for bit).  Blocks that do not fit, and
    dark ones, take ``segment``.  What a sample costs: results/NOTES.md (Planning speed)."""

    DARK = 0.05
    WIN = (12, 20, 32)  # the windows (64-pixel rows and columns) a batch downsamples a block in, smallest that fits
    CHUNK = 200  # samples rendered into the buffer at a time (200 x 128 x 128 x 3 bytes)

    def __init__(self):
        self.world = World({s: 1 for s in SHAPES}, shadows=False)  # capacity 1 per shape, reused
        self.ref = World({s: 1 for s in SHAPES}, shadows=False)  # data.render_segment, for dark blocks
        w, m = self.world, self.world.model
        w.reset([])
        self.bg = w._render128(False).astype(np.float32)  # the empty scene at 128: floor + black sky
        self.full = self.bg.copy()  # work buffer; every sample restores what it changed
        m.geom_group[m.geom("floor").id] = 2
        w.opt.geomgroup[2] = 0  # the floor is not drawn from now on (it still exists)
        self.cam = mujoco.MjvCamera()  # the training camera, as World.render's camera="cam" makes it
        self.cam.type, self.cam.fixedcamid = mujoco.mjtCamera.mjCAMERA_FIXED, m.camera("cam").id
        self.buf = np.zeros((self.CHUNK, data.RENDER, data.RENDER, 3), np.uint8)  # the batch's renders

    def segment(self, block: Block) -> tuple[np.ndarray, np.ndarray]:
        """(segment uint8 (64, 64, 3), mask bool (64, 64)) of one block held at its pose."""
        if block.rgb.max() < self.DARK:
            return data.render_segment(self.ref, block)
        self.world.reset([block])
        rgb = self.world._render128(False)  # (128, 128, 3) the block alone over a black sky
        m128 = (rgb[..., 0] | rgb[..., 1] | rgb[..., 2]) > 0  # (128, 128) its pixels (rgb.any(-1), 20x faster)
        seg, mask = np.zeros((data.IMG, data.IMG, 3), np.uint8), np.zeros((data.IMG, data.IMG), bool)
        rows, cols = np.flatnonzero(m128.any(1)), np.flatnonzero(m128.any(0))
        if not len(rows):
            return seg, mask  # out of view
        a0, a1, b0, b1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1  # the block's pixels at 128
        j0, j1 = max((a0 - 1) // 2, 0), min(a1 // 2, data.IMG - 1)  # the 64-pixel rows/cols it reaches
        k0, k1 = max((b0 - 1) // 2, 0), min(b1 // 2, data.IMG - 1)
        part, m = self.full[a0:a1, b0:b1], m128[a0:a1, b0:b1]
        part[m] = rgb[a0:a1, b0:b1][m]  # the block over the floor, as data.render_segment sees it
        img = np.clip(np.round(data.downsample2_window(self.full, j0, j1, k0, k1)), 0, 255).astype(np.uint8)
        part[...] = self.bg[a0:a1, b0:b1]  # restore the work buffer
        msk = data.downsample2_window(m128[..., None].astype(np.float32), j0, j1, k0, k1)[..., 0] > 0
        seg[j0:j1 + 1, k0:k1 + 1] = img * msk[..., None]
        mask[j0:j1 + 1, k0:k1 + 1] = msk
        return seg, mask

    def segments(self, blocks: list[Block]) -> tuple[np.ndarray, np.ndarray]:
        """``segment`` for many blocks: (segments uint8 (M, 64, 64, 3), masks bool (M, 64, 64))."""
        M = len(blocks)
        seg, mask = np.zeros((M, data.IMG, data.IMG, 3), np.uint8), np.zeros((M, data.IMG, data.IMG), bool)
        for c0 in range(0, M, self.CHUNK):
            chunk = blocks[c0:c0 + self.CHUNK]
            dark = [b.rgb.max() < self.DARK for b in chunk]
            slow, fast = [k for k, x in enumerate(dark) if x], np.array([k for k, x in enumerate(dark) if not x], int)
            rgb = self._render_many([chunk[k] for k in fast])  # (F, 128, 128, 3), +z up
            rows = self.buf[:len(fast)].reshape(len(fast), data.RENDER, -1).any(2)[:, ::-1]  # (F, 128) rows that hold the block
            cols = rgb.any(1).any(-1)  # (F, 128)
            seen = rows.any(1)
            a0, a1 = rows.argmax(1), data.RENDER - rows[:, ::-1].argmax(1)  # first and past-last row at 128
            b0, b1 = cols.argmax(1), data.RENDER - cols[:, ::-1].argmax(1)
            j0, j1 = np.maximum((a0 - 1) // 2, 0), np.minimum(a1 // 2, data.IMG - 1)  # 64-pixel rows it reaches
            k0, k1 = np.maximum((b0 - 1) // 2, 0), np.minimum(b1 // 2, data.IMG - 1)
            size = np.maximum(j1 - j0, k1 - k0) + 1
            left = seen.copy()
            for S in self.WIN:  # the smallest window each block fits
                f = np.flatnonzero(left & (size <= S))
                left[f] = False
                if not len(f):
                    continue
                s0, t0 = np.minimum(j0[f], data.IMG - S), np.minimum(k0[f], data.IMG - S)  # window corners   (F',)
                img, msk = self._window(rgb, f, s0, t0, S)  # (F', S, S, 3), (F', S, S)
                for i, k in enumerate(fast[f]):
                    seg[c0 + k, s0[i]:s0[i] + S, t0[i]:t0[i] + S] = img[i]
                    mask[c0 + k, s0[i]:s0[i] + S, t0[i]:t0[i] + S] = msk[i]
            slow += [int(k) for k in fast[left]]  # too big for the largest window
            for k in slow:
                seg[c0 + k], mask[c0 + k] = self.segment(chunk[k])
        return seg, mask

    def _render_many(self, blocks: list[Block]) -> np.ndarray:
        """Each block alone at its pose over a black sky: uint8 (F, 128, 128, 3), rows as World._render128."""
        w, m, d = self.world, self.world.model, self.world.data
        w.reset([])  # every body parked (``segment`` may have left one in view)
        r = w.renderer
        for i, b in enumerate(blocks):
            body = w.slots[b.shape][0]
            qa = m.jnt_qposadr[m.body_jntadr[body]]
            parked = d.qpos[qa:qa + 7].copy()
            d.qpos[qa:qa + 3] = b.pos  # as World.set_block
            d.qpos[qa + 3:qa + 7] = b.quat / np.linalg.norm(b.quat)
            m.mat_rgba[m.geom_matid[m.body_geomadr[body]]] = [*b.rgb, 1.0]
            mujoco.mj_kinematics(m, d)  # the poses are all a render reads
            r.update_scene(d, camera=self.cam, scene_option=w.opt)
            r.render(out=self.buf[i])
            d.qpos[qa:qa + 7] = parked
        return self.buf[:len(blocks), ::-1]  # the camera's up is world -z (World._render128)

    def _window(self, rgb, f, s0, t0, S) -> tuple[np.ndarray, np.ndarray]:
        """Blocks ``f`` of ``rgb`` over the floor, downsampled and masked in the windows of 64-pixel rows
        s0..s0+S-1 and columns t0..t0+S-1: the 2S+2 rows and columns of the 128 image each needs (zero
        beyond the image, as ``data.downsample2`` pads), then the [1 3 3 1] / 8 kernel, rows first.
        rgb uint8 (F, 128, 128, 3); f, s0, t0 (F',) -> (segments uint8 (F', S, S, 3), masks bool (F', S, S))."""
        n, L = data.RENDER, 2 * S + 2
        crop = np.zeros((len(f), L, L, 3), np.uint8)
        back = np.zeros((len(f), L, L, 3), np.float32)
        for i, k in enumerate(f):  # rows 2 s0 - 1 .. 2 s0 + 2S of the 128 image, clipped to it
            r0, c0 = 2 * s0[i] - 1, 2 * t0[i] - 1
            ra, rb, ca, cb = max(r0, 0), min(r0 + L, n), max(c0, 0), min(c0 + L, n)
            crop[i, ra - r0:rb - r0, ca - c0:cb - c0] = rgb[k, ra:rb, ca:cb]
            back[i, ra - r0:rb - r0, ca - c0:cb - c0] = self.bg[ra:rb, ca:cb]
        m = (crop[..., 0] | crop[..., 1] | crop[..., 2]) > 0  # (F', L, L) the block's pixels
        full = np.where(m[..., None], crop.astype(np.float32), back)  # as segment's work buffer (0 beyond the image)
        img = self._down(self._down(full, s0, 1), t0, 2)
        msk = self._down(self._down(m.astype(np.float32), s0, 1), t0, 2) > 0
        return np.clip(np.round(img), 0, 255).astype(np.uint8) * msk[..., None], msk

    @staticmethod
    def _down(p: np.ndarray, s0: np.ndarray, axis: int) -> np.ndarray:
        """data._window_rows along ``axis`` for windows of 2S+2 inputs starting at 64-pixel s0 (F,)."""
        p = np.moveaxis(p, axis, 1)  # (F, 2S+2, ...)
        out = p[:, 0:-2:2] * 1 + p[:, 1:-1:2] * 3 + p[:, 2::2] * 3 + p[:, 3::2] * 1  # (F, S, ...)
        j = s0[:, None] + np.arange(out.shape[1])  # (F, S) the 64-pixel index of each output
        w = np.where((j == 0) | (j == data.IMG - 1), np.float32(7.0), np.float32(8.0)).astype(np.float32)
        return np.moveaxis(out / w.reshape(w.shape + (1,) * (out.ndim - 2)), 1, axis)

    def __call__(self, actions: np.ndarray) -> torch.Tensor:
        """actions (M, 8) -> segments s_m as the model's input, float (M, 3, 64, 64)."""
        with TIMERS("render", len(actions)):
            seg, mask = self.segments([action_block(a) for a in actions])
            return to_segments(seg, mask[:, None])[:, 0]

    def close(self):
        self.world.close()
        self.ref.close()


def _render_worker(conn) -> None:
    """The second process of ``RenderProcess``: receives action chunks (k, 8), sends back
    ``ActionRenderer.segments`` of each (uint8 (k, 64, 64, 3), bool (k, 64, 64)); None stops it."""
    r = ActionRenderer()
    conn.send("ready")
    while (a := conn.recv()) is not None:
        conn.send(r.segments([action_block(x) for x in a]))
    r.close()


class RenderProcess:
    """Line 6 in a second process (``--render-process``), overlapped with line 8: while f_percept
    encodes chunk c of the samples, the other process renders chunk c+1.  The segments are
    ``ActionRenderer``'s, so every value is unchanged; only the wall clock falls (towards the larger
    of line 6 and line 8 instead of their sum), and only where a second core is free.

    ``__call__`` renders without overlap (for callers that want segments); ``encode(a, percept)``
    is lines 6-8, f_percept(observe(a)), pipelined (``Episode`` passes it to ``algorithm1``)."""

    CHUNK = 100  # samples per hand-over: small enough that the first chunk's wait is short

    def __init__(self):
        ctx = multiprocessing.get_context("spawn")  # a fresh interpreter: its own GL context, nothing forked
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_render_worker, args=(child,), daemon=True)
        self.proc.start()
        if not self.conn.poll(120) or self.conn.recv() != "ready":  # its imports and GL context take ~2 s
            raise UserError("the render process did not start; run without --render-process")

    def _chunks(self, actions):
        return [np.asarray(actions[i:i + self.CHUNK]) for i in range(0, len(actions), self.CHUNK)]

    def _get(self) -> torch.Tensor:
        seg, mask = self.conn.recv()
        return to_segments(seg, mask[:, None])[:, 0]  # (k, 3, 64, 64)

    def __call__(self, actions: np.ndarray) -> torch.Tensor:
        with TIMERS("render", len(actions)):
            out = []
            for c in self._chunks(actions):
                self.conn.send(c)
                out.append(self._get())
            return torch.cat(out)

    def encode(self, actions: np.ndarray, percept) -> torch.Tensor:
        """Lines 6 and 8 for the new block, overlapped: actions (M, 8) -> o_m (M, 1, D)."""
        chunks, out = self._chunks(actions), []
        self.conn.send(chunks[0])
        for i in range(len(chunks)):
            with TIMERS("render wait", len(chunks[i])):  # the time f_percept did not cover
                s = self._get()
            if i + 1 < len(chunks):
                self.conn.send(chunks[i + 1])
            out.append(percept(s[:, None]))  # (k, 1, D)
        return torch.cat(out)

    def close(self):
        if self.proc.is_alive():
            self.conn.send(None)
            self.proc.join(timeout=10)


# ----------------------------------------------------------------------------------------------
# Lines 8-10: f_percept and f_physics as Algorithm 1 calls them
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


def pixel_terms(f_render, O_goal: torch.Tensor, S_goal: torch.Tensor, w_obs: float = 10.0, w_move: float = 10.0,
                frac: float = 0.25):
    """Sec. 4.4's two pixel terms as ``algorithm1``'s ``extra_cost`` hook: "a pixelwise L2 distance
    between the observed and rendered object segments and between the rendered object segments
    before and after use of the physics module",

        d_m += c * (w_obs * L2(f_render(o_bar), s_goal) + w_move * L2(f_render(o_m), f_render(o_bar)))

    with L2 the mean squared pixel error, s_goal the segment of the goal object nearest o_bar and c
    the mean distance between the goal's object vectors (so the weights do not depend on the
    model's scale).  The second term is large when f_physics moves the new block, e.g. when it
    is predicted to fall.  f_render runs only for the best ``frac`` of each batch by d_m; the
    rest get the batch's largest term.  The Sawyer (sawyer_sim.py) plans with it; plan.py's
    ``--extra-terms`` adds it to the block world, beyond the paper's Algorithm 1.
    f_render: O (B, 1, D) -> (I_hat, ...); O_goal (N, D); S_goal (N, 3, 64, 64).

    A toy f_render that paints the first 3 numbers of o as a colour; w_move only, so the cost is
    c times the squared colour change (c = sqrt(2), the distance between the two goal vectors):

    >>> f = lambda O: (O[:, 0, :3, None, None].expand(-1, 3, 64, 64),)
    >>> cost = pixel_terms(f, torch.eye(4)[:2], torch.zeros(2, 3, 64, 64), w_obs=0.0, w_move=3.0, frac=1.0)
    >>> o_m, o_bar = torch.zeros(2, 4), torch.tensor([[0.0, 0, 0, 0], [1, 0, 0, 0]])
    >>> [round(x, 3) for x in cost(None, o_m, o_bar, np.array([0, 0])).tolist()]   # 3 * sqrt(2) * 1/3
    [0.0, 1.414]

    The per-goal search scores each batch twice (against the nearest goal object, then against its
    own): a second call with the same ``o_bar`` renders only what the first did not (``calls``
    holds the size of each f_render batch; frac 0.5 renders the best one of the two samples):

    >>> calls = []; g = lambda O: (calls.append(len(O)) or f(O)[0],)
    >>> cost = pixel_terms(g, torch.eye(4)[:2], torch.zeros(2, 3, 64, 64), frac=0.5)
    >>> _ = cost(None, o_m, o_bar, np.array([0, 0])); _ = cost(None, o_m, o_bar, np.array([1, 0])); calls
    [2]
    >>> _ = cost(None, o_m, o_bar.clone(), np.array([1, 0])); calls   # a new batch renders again
    [2, 2]
    """
    c = float(torch.pdist(O_goal).mean()) if len(O_goal) > 1 else float(O_goal.norm(dim=1).mean())
    cache = dict(o_bar=None, R={})  # sample index -> (f_render(o_bar), f_render(o_m)) for the last o_bar

    def rendered(o_m, o_bar, best):  # (k,) -> R_bar, R_m (k, 3, 64, 64), reusing the last call's renders
        if cache["o_bar"] is not o_bar:
            cache.update(o_bar=o_bar, R={})
        new = [i for i in best.tolist() if i not in cache["R"]]
        if new:
            R = f_render(torch.cat([o_bar[new], o_m[new]])[:, None])[0]  # f_render(o_bar), f_render(o_m)   (2k', 3, 64, 64)
            cache["R"].update({i: (R[j], R[len(new) + j]) for j, i in enumerate(new)})
        pairs = [cache["R"][i] for i in best.tolist()]
        return torch.stack([p[0] for p in pairs]), torch.stack([p[1] for p in pairs])

    @torch.no_grad()
    def extra_cost(a, o_m, o_bar, goal_index):
        d = (o_bar - O_goal[goal_index]).norm(dim=1)  # line 12's d_m again, to choose whom to render   (M,)
        k = max(1, int(np.ceil(frac * len(o_bar))))
        best = torch.argsort(d)[:k]  # (k,)
        R_bar, R_m = rendered(o_m, o_bar, best)  # (k, 3, 64, 64) each
        term = c * (w_obs * ((R_bar - S_goal[goal_index[best.numpy()]]) ** 2).mean((1, 2, 3))
                    + w_move * ((R_m - R_bar) ** 2).mean((1, 2, 3)))  # (k,)
        out = torch.full((len(o_bar),), float(term.max()))
        out[best] = term
        return out

    return extra_cost


# ----------------------------------------------------------------------------------------------
# The four methods: the functions algorithm1 is run with
# ----------------------------------------------------------------------------------------------
class Episode:
    """The state of one build: the MuJoCo world, the blocks placed so far, and the functions
    ``algorithm1`` needs for a method."""

    def __init__(self, method: str, goal: dict, cfg: PlanConfig, rng: np.random.Generator, learned: Learned | None,
                 renderer: ActionRenderer | None):
        self.method, self.goal, self.cfg, self.rng, self.learned, self.renderer = method, goal, cfg, rng, learned, renderer
        self.oracle = method in ORACLES
        n = len(goal["blocks"])
        self.world = scene_world(n, cfg.shadows)  # the real world: line 15 and line 3
        self.placed: list[Block] = []

    def S_goal(self) -> torch.Tensor:
        img, masks = goal_views(self.goal, self.cfg)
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

    def observe(self, actions: np.ndarray) -> torch.Tensor:
        if not self.oracle:
            return self.renderer(actions)  # (M, 3, 64, 64)
        with TIMERS("simulate", len(actions)):
            out, sim = [], oracle_world(self.placed, self.cfg.oracle_shadows)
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

    def search(self, cost_fn):
        iters, samples = (self.cfg.oracle_iters, self.cfg.oracle_samples) if self.oracle else (self.cfg.iters, self.cfg.samples)
        return search_actions(self.cfg.search, cost_fn, getattr(cost_fn, "R", 1),
                              action_dist(self.cfg), self.rng, iters, samples,
                              self.cfg.elite_frac, self.cfg.restarts)

    def run(self, on_step=None, **hooks) -> list[dict]:
        if isinstance(self.renderer, RenderProcess) and not self.oracle:  # lines 6 and 8 overlapped, same values
            hooks.setdefault("embed", lambda a: self.renderer.encode(a, self.percept))
        S_goal = self.S_goal()
        if self.cfg.extra_terms and not self.oracle:  # beyond Algorithm 1: Sec. 4.4's pixel terms in d_m
            hooks.setdefault("extra_cost", pixel_terms(lambda O: self.learned.model.render(O, None),
                                                       self.percept(S_goal[None])[0], S_goal, self.cfg.w_obs,
                                                       self.cfg.w_move, self.cfg.extra_frac))
        return algorithm1(S_goal, self.percept, self.physics_new, self.observe, self.segment_placed,
                          self.execute, self.search, on_step, **hooks)


def oracle_world(placed: list[Block], shadows: bool = False) -> World:
    """The oracles' simulator: room for the placed blocks and one more block of any shape, and no
    more, since every parked body still costs MuJoCo collision checks (results/NOTES.md: a drop
    onto 3 placed blocks, 21.7 CPU ms in scene_world(5)'s 16 bodies, 13.0 in this world's 7).
    Cached in ``data.WORLDS``.

    >>> w = oracle_world([Block("cube", [0, 0, 0])]); sorted(w.capacity.values())
    [1, 1, 2]
    """
    cap = tuple(sum(b.shape == s for b in placed) + 1 for s in SHAPES)
    key = ("oracle", cap, shadows)
    if key not in data.WORLDS:
        data.WORLDS[key] = World(dict(zip(SHAPES, cap)), shadows=shadows)
    return data.WORLDS[key]


def goal_views(goal: dict, cfg: PlanConfig) -> tuple[np.ndarray, np.ndarray]:
    """The goal image (64, 64, 3) and its visible masks (N, 64, 64): the set's own files, or our
    render of the goal's json state (``--goal-source render``)."""
    if cfg.goal_source == "files" and goal.get("image") is not None and goal.get("masks") is not None:
        return goal["image"], goal["masks"]
    w = scene_world(len(goal["blocks"]), cfg.oracle_shadows)
    w.reset(goal["blocks"])
    return w.render(), w.masks()


# ----------------------------------------------------------------------------------------------
# The metric (SPEC.md; OP3's public code)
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
    ``threshold``.

    >>> g = [Block("cube", [0, 0, 0]), Block("cube", [1, 0, 0])]
    >>> r = score_build(g, [Block("cube", [1, 0, 0.3]), Block("cube", [0, 0, 0])]); r["success"], r["max_error"]
    (True, 0.03)
    >>> score_build(g, [Block("cube", [1, 0, 0]), Block("tetrahedron", [0, 0, 0])])["success"]
    False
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
# Plumbing: building every goal of a folder, and the command line
# ==============================================================================================
def check_method(method: str) -> str:
    if method not in METHODS:
        raise UserError(f"unknown method {method!r}: use one of {', '.join(METHODS)}")
    return method


def check_config(cfg: PlanConfig) -> None:
    """Bad settings as one clear message, before anything slow starts."""
    check_method(cfg.method)
    if cfg.goal_source not in ("files", "render"):
        raise UserError(f"--goal-source must be files or render, not {cfg.goal_source!r}")
    if cfg.goals.startswith("random:") and not cfg.goals[7:].isdigit():
        raise UserError(f"--goals random:K needs a number of goals K, got {cfg.goals!r}")
    if cfg.limit < 0:
        raise UserError(f"--limit must be 0 (all goals) or a positive number, got {cfg.limit}")
    if cfg.search not in SEARCHES:
        raise UserError(f"unknown --search {cfg.search!r}: use one of {', '.join(SEARCHES)}")
    if cfg.search == "restarts":
        check_split("restarts", cfg.oracle_samples if cfg.method in ORACLES else cfg.samples, cfg.restarts)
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
    if not 0 < cfg.extra_frac <= 1:
        raise UserError(f"--extra-frac must be in (0, 1], got {cfg.extra_frac}")
    if cfg.precision not in ("fp32", "bf16"):
        raise UserError(f"--precision must be fp32 or bf16, not {cfg.precision!r}")
    if cfg.batch < 1 or cfg.settle_steps < 1:
        raise UserError("--batch and --settle-steps must be positive")
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise UserError("--device cuda asked for, but torch sees no CUDA GPU; use --device cpu")
    action_ranges(cfg)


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
    ``episode`` makes each build (default ``Episode``; experiments/savp.py passes its pixel planner)."""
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
                 built=[b.to_json() for b in ep.placed],
                 actions=[dict(shape=SHAPES[int(st["action"][A_SHAPE])], x=st["action"][A_X], y=st["action"][A_Y],
                               z=st["action"][A_Z], yaw=st["action"][A_YAW], rgb=st["action"][A_RGB].tolist(),
                               d=st["d"], goal_object=st["goal_object"]) for st in steps])
        data.write_json(out / set_dir.name / f"{goal['id']}.json", r)
        results.append(r)
        pics.append(np.concatenate([goal_views(goal, cfg)[0], frame(built_img, s["success"])], 1))
    if pics:
        data.write_png(out / f"{set_dir.name}.png", data.image_grid([pics[i:i + 4] for i in range(0, len(pics), 4)]))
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
        renderer = RenderProcess() if cfg.render_process else ActionRenderer()
    goals = {s: data.load_goals(s)[cfg.first: cfg.first + cfg.limit if cfg.limit else None] for s in sets}
    if cfg.search == "per-goal":  # the first step shares its samples over every goal object
        check_split("per-goal", cfg.oracle_samples if method in ORACLES else cfg.samples,
                    max((len(g["blocks"]) for gs in goals.values() for g in gs), default=1))
    prog = data.Progress(sum(len(g["blocks"]) for gs in goals.values() for g in gs), unit="actions", every=5.0, name="plan")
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
                   seconds_per_action=sec, search=cfg.search,
                   cem=dict(iters=iters, samples=samples, elite_frac=cfg.elite_frac),
                   time_share={k: round(v, 3) for k, v in TIMERS.items()}, accuracy_vs_threshold=curve,
                   per_set={s.name: [r["success"] for r in results if r["set"] == s.name] for s in sets},
                   config=asdict(cfg))
    data.write_json(out / summary_name, summary)
    if not quiet:
        print(f"seconds/action {sec:.2f} (mean over {n_actions} actions; --search {cfg.search}, {iters} x {samples} "
              f"samples; {TIMERS.share()})")
        print("accuracy vs threshold: " + "  ".join(f"{t:g}: {100 * a:.0f}%" for t, a in curve))
        print(f"wrote {out}/{summary_name}, per-goal json and goal | built pictures")
        print(f"accuracy {100 * n_ok / max(n, 1):.1f}% ({n_ok}/{n})  method {method}  goals {cfg.goals}")
    return summary


MOVED = {"--table": "table1", "--figures": "figures", "--diagnose": "diagnose"}  # flags that became experiments/ scripts


def parse(argv=None) -> PlanConfig:
    """The command line as a checked PlanConfig; ``--random-goals K`` is short for ``--goals random:K``.

    >>> c = parse(["--random-goals", "3", "--paper"]); c.goals, c.iters
    ('random:3', 5)
    """
    argv, out = list(sys.argv[1:] if argv is None else argv), []
    while argv:
        a = argv.pop(0)
        if a in MOVED:
            raise UserError(f"{a} is now its own script: run `python -m experiments.{MOVED[a]}` with the same "
                            f"other flags (experiments/{MOVED[a]}.py; the README lists the commands)")
        elif a == "--random-goals" and argv:
            out += ["--goals", f"random:{argv.pop(0)}"]
        else:
            out.append(a)
    cfg = data.cli(PlanConfig, PRESETS, out, description=__doc__.split("\n")[0])
    check_config(cfg)
    return cfg


def main(argv=None):
    run(parse(argv))


if __name__ == "__main__":
    data.main_guard(main)
