"""plan.py -- planning with the learned model: build goal towers (O2P2, Janner et al. ICLR 2019,
Sections 2.5, 4.2 and 4.3, Algorithm 1), and score the builds as Table 1 does.

    python plan.py --goals goals/pyramid --limit 3                  # ours, results/o2p2_medium.pt
    python plan.py --method oracle-objects --goals goals --limit 3   # every set, 3 goals each
    python plan.py --table --goals goals --limit 5                  # Table 1 -> results/table1.md
    python plan.py --figures                                        # Figs. 6-9 -> results/fig*.png
    python plan.py --diagnose --goals goals --limit 2               # who is to blame: perception, physics, sampling
    python plan.py --method oracle-objects --goals random:5         # 5 random stable structures (data.random_goal)

``--mode build | table | figures | diagnose`` picks what runs (``--table``, ``--figures`` and
``--diagnose`` are short for it).  The file follows the paper: Algorithm 1 first, then what it is
run with (CEM for lines 4-5, line 6's renderer, f_percept and f_physics, the four methods), then
the metric, Table 1, the diagnosis and the figures.

Methods (Sec. 4.2, Table 1): ``ours`` (learned physics), ``nophysics`` (O_bar = O),
``oracle-pixels`` (MuJoCo simulates each sampled action; cost = pixel L2 between the simulated
outcome and the goal image) and ``oracle-objects`` (MuJoCo, and the cost of a sample is the pixel
L2 between the simulated new block's segment and its nearest remaining goal segment).  All four run
through the same ``algorithm1``: the oracles put the true simulator into line 6 (they observe the
settled outcome) and make lines 8-9 the identity on pixels.  SAVP is not reproduced.

Metric (SPEC.md, OP3's public code): each goal block in turn is matched to the remaining built
block with the smallest error = mean over xyz of the squared position difference + mean over rgb
of the squared colour difference; a build succeeds when every matched pair has the same shape and
the largest error is below 0.2.

Speed: every run prints seconds per action and where they went; the measured numbers (paper CEM
settings, oracles, a sample of line 6) are in the README and results/plan_paper_speed.json.

Letters in shape comments: M action samples, N goal objects, R goal objects still to build, n blocks
placed so far, D object size.  An action is 8 numbers (shape id, x, y, z, yaw, r, g, b): (M, 8).
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

import data
import train
from data import SHAPES, Block, UserError, World, scene_world
from perceive import images, segments as to_segments  # the model's input forms

METHODS = ("ours", "nophysics", "oracle-pixels", "oracle-objects")
ORACLES = ("oracle-pixels", "oracle-objects")
MODES = ("build", "table", "figures", "diagnose")
THRESHOLDS = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0)  # accuracy-vs-threshold curve
RECT = SHAPES.index("horizontal_rectangle")
A_SHAPE, A_X, A_Y, A_Z, A_YAW, A_RGB = 0, 1, 2, 3, 4, slice(5, 8)  # columns of an action


@dataclass
class PlanConfig:
    """Build goal towers with Algorithm 1 + CEM and score them."""
    mode: str = "build"
    "build | table (Table 1 -> --table-out) | figures (Figs. 6-9 -> results/) | diagnose; --table etc. are short for it"
    checkpoint: str = "results/o2p2_medium.pt"
    "trained O2P2 weights (train.load_model); the oracle methods do not need them"
    goals: str = "goals/pyramid"
    "a goal set (goals.json, <id>.png, masks.npz), a folder of sets, or random:K (K random structures, saved under OUT)"
    method: str = "ours"
    "ours | nophysics | oracle-pixels | oracle-objects"
    limit: int = 0
    "build at most this many goals per set (0 = all)"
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
    x_max: float = 1.75
    "action x in [-x_max, x_max] (goal blocks lie within +-1.62, but for 3 fallen ones)"
    y_min: float = -0.5
    "action y (depth) lower bound (training data: U[-0.5, 0])"
    y_max: float = 0.0
    "action y upper bound"
    z_min: float = -0.1
    "lowest release height of a block's centre (a block on the floor sits at -0.1)"
    z_max: float = 3.0
    "highest release height (the tallest goal block sits at 2.3)"
    shape_floor: float = 0.02
    "CEM: no shape's probability drops below this"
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
    device: str = "cpu"
    "cpu or cuda"
    threads: int = 2
    "torch CPU threads"
    seed: int = 0
    "goal j of a set is planned with numpy Generator([seed, j])"
    table_methods: str = "nophysics,ours,oracle-pixels,oracle-objects"
    "methods for --table, comma-separated"
    table_out: str = "results/table1.md"
    "with --table: where the markdown table goes"
    table_sets: str = ""
    "sets for --table, comma-separated names (empty = the six tower sets of Table 1 found under --goals)"
    figure_goals: str = "goals"
    "folder holding the pyramid and air-cube sets, for --figures"


PRESETS = {
    "tiny": dict(checkpoint="runs/tiny/ckpt.pt", iters=2, samples=100, oracle_iters=2, oracle_samples=30, limit=2),
    "paper": dict(iters=5, samples=1000, elite_frac=0.1, oracle_iters=5, oracle_samples=1000),
}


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
# (--paper).  Here lines 4-5 are `cem`, and line 14 takes the best action of all its iterations.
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
                    (lines 4-5; CEM calls it once per iteration)
    on_step         optional callback with each step's record

    Two optional hooks, for variants of the paper's algorithm (None, the default, is the paper's):

    embed           actions (M, 8) numpy -> o_m torch (M, 1, D): replaces lines 6-8's
                    f_percept(observe(a)) (``observe`` is then not called), e.g. an embedder of
                    actions, o_m = f_embed(a_m) (Sec. 4.4)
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

        def cost_fn(a):  # 4: for m = 1..M, all M at once; a (M, 8) drawn by `search` (5)
            o_m, o_bar, d_m, g_m = score_actions(a, observe, percept, physics_new, O_curr, O_left, embed)  # 6-12
            goal_index = np.asarray(remaining)[g_m.numpy()]  # (M,) rows of the original O_goal
            d = d_m.numpy()
            if extra_cost is not None:
                d = d + np.asarray(torch.as_tensor(extra_cost(a, o_m, o_bar, goal_index)).double())
            scored.append((np.asarray(a), d, goal_index))
            return d

        search(cost_fn)  # 4-5 (13): sample and score M actions, CEM-refitted `iters` times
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
    """Algorithm 1, lines 6-12, for M actions at once (used by ``algorithm1``, ``diagnose`` and
    the figures).  a (M, 8); O_curr (n, D), the placed blocks encoded; O_left (R, D).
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


def action_ranges(cfg: PlanConfig) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of the continuous part (x, y, z, yaw, r, g, b)."""
    lo = np.array([-cfg.x_max, cfg.y_min, cfg.z_min, 0.0, 0.0, 0.0, 0.0])
    hi = np.array([cfg.x_max, cfg.y_max, cfg.z_max, np.pi, 1.0, 1.0, 1.0])
    if not (lo < hi).all():
        raise UserError(f"empty action range: low {lo.tolist()} high {hi.tolist()}")
    return lo, hi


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
    its long axis along x (yaw 0), as in the training data.  Samples: (m, 8), or (m, k, 8) for k > 1.

    >>> d = ActionDist(np.zeros(7), np.ones(7)); a = d.sample(np.random.default_rng(0), 4); a.shape
    (4, 8)
    >>> bool((a[a[:, 0] == 1, 4] == 0).all())   # rectangles: yaw 0
    True
    """

    def __init__(self, lo, hi, k: int = 1, probs=None, mean=None, std=None, floor: float = 0.02,
                 min_std: float = 1e-3):
        self.lo, self.hi, self.k, self.floor, self.min_std = np.asarray(lo, float), np.asarray(hi, float), k, floor, min_std
        self.probs = np.full((k, len(SHAPES)), 1 / len(SHAPES)) if probs is None else probs  # (k, 3)
        self.mean, self.std = mean, std  # (k, 7) each, None = uniform

    def sample(self, rng: np.random.Generator, m: int) -> np.ndarray:
        a = np.zeros((m, self.k, 8))
        for j in range(self.k):
            a[:, j, A_SHAPE] = rng.choice(len(SHAPES), m, p=self.probs[j])
            if self.mean is None:
                a[:, j, 1:] = rng.uniform(self.lo, self.hi, (m, 7))
            else:
                a[:, j, 1:] = np.clip(rng.normal(self.mean[j], self.std[j], (m, 7)), self.lo, self.hi)
        a[..., A_YAW] = np.where(a[..., A_SHAPE] == RECT, 0.0, a[..., A_YAW])
        return a[:, 0] if self.k == 1 else a

    def fit(self, elite: np.ndarray) -> "ActionDist":
        e = elite.reshape(len(elite), self.k, 8)
        counts = np.stack([np.bincount(e[:, j, 0].astype(int), minlength=len(SHAPES)) for j in range(self.k)])
        p = np.maximum(counts / len(e), self.floor)
        probs = p / p.sum(1, keepdims=True)
        mean, std = e[..., 1:].mean(0), e[..., 1:].std(0)  # (k, 7)
        for j in range(self.k):  # yaw: fitted to the elites that have one (not the rectangles)
            turn = e[:, j, 0] != RECT
            if turn.any():
                mean[j, 3], std[j, 3] = e[turn, j, A_YAW].mean(), e[turn, j, A_YAW].std()
            else:
                mean[j, 3], std[j, 3] = (self.lo[3] + self.hi[3]) / 2, (self.hi[3] - self.lo[3]) / np.sqrt(12)
        std = np.maximum(std, self.min_std * (self.hi - self.lo))
        return ActionDist(self.lo, self.hi, self.k, probs, mean, std, self.floor, self.min_std)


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
    rgb), whose pixels could read 0, go through ``data.render_segment`` itself.  What a sample
    costs: README (Speed)."""

    DARK = 0.05

    def __init__(self):
        self.world = World({s: 1 for s in SHAPES}, shadows=False)  # capacity 1 per shape, reused
        self.ref = World({s: 1 for s in SHAPES}, shadows=False)  # data.render_segment, for dark blocks
        w, m = self.world, self.world.model
        w.reset([])
        self.bg = w._render128(False).astype(np.float32)  # the empty scene at 128: floor + black sky
        self.full = self.bg.copy()  # work buffer; every sample restores what it changed
        m.geom_group[m.geom("floor").id] = 2
        w.opt.geomgroup[2] = 0  # the floor is not drawn from now on (it still exists)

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

    def __call__(self, actions: np.ndarray) -> torch.Tensor:
        """actions (M, 8) -> segments s_m as the model's input, float (M, 3, 64, 64)."""
        with TIMERS("render", len(actions)):
            out = [self.segment(action_block(a)) for a in actions]
            return to_segments(np.stack([o[0] for o in out]), np.stack([o[1] for o in out])[:, None])[:, 0]

    def close(self):
        self.world.close()
        self.ref.close()


# ----------------------------------------------------------------------------------------------
# Lines 8-10: f_percept and f_physics as Algorithm 1 calls them
# ----------------------------------------------------------------------------------------------
class Learned:
    """f_percept and f_physics in the form ``algorithm1`` calls them, batched in chunks."""

    def __init__(self, model, physics: bool = True, device: str = "cpu", batch: int = 500):
        self.model, self.use_physics, self.device, self.batch = model, physics, torch.device(device), batch

    @torch.no_grad()
    def percept(self, S: torch.Tensor) -> torch.Tensor:
        """S (B, n, 3, 64, 64) -> O (B, n, D)."""
        B, n = S.shape[:2]
        if n == 0:
            return torch.zeros(B, 0, self.model.percept.D)
        with TIMERS("percept", B * n):
            return torch.cat([self.model.percept(S[i:i + self.batch].to(self.device)).cpu()
                              for i in range(0, B, self.batch)])

    @torch.no_grad()
    def physics_new(self, O_m: torch.Tensor) -> torch.Tensor:
        """Lines 9-10: O_bar_m = f_physics(O_m), and its row 0 (the new block).  O_m (M, n+1, D) -> (M, D).
        Row 0 is f_trans(o_0) + sum_{j>0} f_interact(o_0, o_j) + o_0 (physics.py), so only it is computed."""
        if not self.use_physics:
            return O_m[:, 0]  # No physics: O_bar = O
        with TIMERS("physics", len(O_m)):
            return torch.cat([self.model.physics.first(O_m[i:i + self.batch].to(self.device)).cpu()
                              for i in range(0, len(O_m), self.batch)])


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
        self.sim = scene_world(n, cfg.oracle_shadows) if self.oracle else None  # the oracles' simulator
        self.placed: list[Block] = []
        self.lo, self.hi = action_ranges(cfg)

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
            out = []
            for a in actions:  # MuJoCo: drop a_m onto the placed blocks, let it settle, look
                self.sim.drop(self.placed, action_block(a), self.cfg.settle_steps)
                img = self.sim.render()
                if self.method == "oracle-objects":
                    img = img * self.sim.masks()[-1][..., None]  # the new block's segment
                out.append(img)
            return images(np.stack(out))  # (M, 3, 64, 64)

    def execute(self, a: np.ndarray) -> None:
        with TIMERS("execute"):
            self.placed = self.world.drop(self.placed, action_block(a), self.cfg.settle_steps)

    def search(self, cost_fn):
        iters, samples = (self.cfg.oracle_iters, self.cfg.oracle_samples) if self.oracle else (self.cfg.iters, self.cfg.samples)
        return cem(cost_fn, ActionDist(self.lo, self.hi, floor=self.cfg.shape_floor), self.rng, iters, samples,
                   self.cfg.elite_frac)

    def score(self, a: np.ndarray, O_left: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Lines 6-12 for actions a (M, 8) on the blocks placed so far: d_m (M,), g_m (M,) into O_left."""
        O_curr = self.percept(self.segment_placed()[None])[0]  # (n, D)
        return score_actions(a, self.observe, self.percept, self.physics_new, O_curr, O_left)[2:]

    def run(self, on_step=None, **hooks) -> list[dict]:
        return algorithm1(self.S_goal(), self.percept, self.physics_new, self.observe, self.segment_placed,
                          self.execute, self.search, on_step, **hooks)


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
# Experiments of Sections 4.2 and 4.3, run with the planner above: Table 1, the figures
# (Figs. 6, 7, 8 and 9) and a diagnosis of which part is to blame when a tower fails.
#     python plan.py --table --goals goals --limit 5      # Table 1 -> results/table1.md
#     python plan.py --figures                           # Figs. 6-9 -> results/fig*.png
#     python plan.py --diagnose --goals goals --limit 2  # perception, physics or sampling?
# ==============================================================================================
TABLE_NAMES = {"nophysics": "No physics", "ours": "Ours", "oracle-pixels": "Oracle (pixels)",
               "oracle-objects": "Oracle (objects)"}
TABLE1_SETS = ("bridge", "double-bridge", "pyramid", "spike", "stacked", "three-shapes")  # not air-*, not sawyer
PAPER_TABLE1 = {"nophysics": 0, "savp": 24, "ours": 76, "oracle-pixels": 71, "oracle-objects": 92}


# ----------------------------------------------------------------------------------------------
# Table 1 (Sec. 4.2)
# ----------------------------------------------------------------------------------------------
def table(cfg: PlanConfig, path: str = "") -> str:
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
    print(text)
    print(f"wrote {path}")
    return row


# ----------------------------------------------------------------------------------------------
# Diagnosis: which part is to blame when a tower fails
# ----------------------------------------------------------------------------------------------
def diagnose(cfg: PlanConfig) -> dict:
    """Which part is to blame when a tower fails: perception, physics or sampling?

    Each goal is rebuilt bottom-up from its *true* blocks.  At every step, with the true blocks
    below already in place, we score (lines 6-12, ``Episode.score``) (a) the true action (the next
    block dropped exactly at its goal pose, ``data.true_action``) with and without f_physics, and
    (b) CEM's best action.  Then:
    - perception: without physics, the true action's o is not nearest to its own goal object;
    - physics: it is without physics but not with it (f_physics moves a block that is at rest);
    - sampling: CEM's best cost is above the true action's (the search missed a better action);
    - model: CEM found a lower cost than the true action's, but that action builds the wrong
      block (checked in MuJoCo with the metric of ``score_build`` on that block).
    """
    model = train.load_model(cfg.checkpoint, cfg.device)
    torch.set_num_threads(cfg.threads)
    learned = {m: Learned(model, m == "ours", cfg.device, cfg.batch) for m in ("ours", "nophysics")}
    renderer, (lo, hi), rows = ActionRenderer(), action_ranges(cfg), []
    for set_dir in data.goal_sets(cfg.goals):
        for j, goal in enumerate(data.load_goals(set_dir)[: cfg.limit or None]):
            rng, blocks = np.random.default_rng([cfg.seed, j]), goal["blocks"]
            ours, nophys = (Episode(m, goal, cfg, rng, learned[m], renderer) for m in ("ours", "nophysics"))
            O_goal = ours.percept(ours.S_goal()[None])[0]  # (N, D)
            order = list(np.argsort([b.pos[2] for b in blocks], kind="stable"))  # bottom up
            for t, k in enumerate(order):
                left = order[t:]
                ours.placed = nophys.placed = [blocks[i] for i in order[:t]]

                def cost(a, ep):  # d_m, and g_m as an index into the goal
                    d, g = ep.score(a, O_goal[left])
                    return d.numpy(), np.asarray(left)[g.numpy()]

                a_true = data.true_action(blocks[k])[None]  # (1, 8)
                d_true, g_true = cost(a_true, ours)
                g_true_np = cost(a_true, nophys)[1]
                best = cem(lambda a: cost(a, ours)[0], ActionDist(lo, hi, floor=cfg.shape_floor), rng,
                           cfg.iters, cfg.samples, cfg.elite_frac)
                built = ours.world.drop(ours.placed, action_block(best["x"]), cfg.settle_steps)[-1]
                ok = any(b.shape == built.shape and block_error(b, built) < cfg.threshold for b in (blocks[i] for i in left))
                rows.append(dict(set=set_dir.name, id=goal["id"], step=t, d_true=float(d_true[0]), d_best=best["cost"],
                                 perception_ok=bool(g_true_np[0] == k), physics_ok=bool(g_true[0] == k), best_ok=bool(ok)))
    renderer.close()
    n = max(len(rows), 1)
    blame = dict(
        perception=sum(not r["perception_ok"] for r in rows) / n,
        physics=sum(r["perception_ok"] and not r["physics_ok"] for r in rows) / n,
        sampling=sum(r["d_best"] > r["d_true"] for r in rows) / n,
        model=sum(r["d_best"] <= r["d_true"] and not r["best_ok"] for r in rows) / n,
        best_action_ok=sum(r["best_ok"] for r in rows) / n)
    out = Path(cfg.out or "runs/plan/diagnose")
    data.write_json(out / "diagnose.json", dict(blame=blame, steps=rows, config=asdict(cfg)))
    print(f"wrote {out / 'diagnose.json'}")
    print(f"diagnose steps {len(rows)}  " + "  ".join(f"{k} {100 * v:.0f}%" for k, v in blame.items()))
    return blame


# ----------------------------------------------------------------------------------------------
# Figures (Figs. 6, 7, 8 and 9), numpy only
# ----------------------------------------------------------------------------------------------
_CMAP = np.array([(0, 0, 4), (40, 11, 84), (101, 21, 110), (159, 42, 99), (212, 72, 66), (245, 125, 21),
                  (250, 193, 39), (252, 255, 164)], float)  # inferno-like, low -> high


def colourize(v: np.ndarray) -> np.ndarray:
    """Values in [0, 1] (nan = no data, grey) -> uint8 colours."""
    x = np.clip(np.nan_to_num(v, nan=0.0), 0, 1) * (len(_CMAP) - 1)
    i = np.minimum(x.astype(int), len(_CMAP) - 2)
    c = _CMAP[i] + (x - i)[..., None] * (_CMAP[i + 1] - _CMAP[i])
    c[np.isnan(v)] = 128
    return c.round().astype(np.uint8)


def heatmap(x: np.ndarray, z: np.ndarray, score: np.ndarray, x_range, z_range, bins=None, size: int = 64,
            mark=None) -> np.ndarray:
    """Scores of samples binned on an (x, z) grid (best score per bin), x to the right, z up, as a
    (size, size, 3) colour image (bright = high score); empty bins are grey.  ``bins`` defaults to
    about two samples a bin; ``mark`` = (x, z) draws a white square there (the chosen action).

    >>> heatmap(np.array([0.0, 1.0]), np.array([0.0, 1.0]), np.array([1.0, 2.0]), (0, 1), (0, 1)).shape
    (64, 64, 3)
    """
    if bins is None:
        nx = int(np.clip(np.sqrt(len(x) / 2), 4, 32))
        bins = (nx, max(int(nx * 0.9), 4))
    nx, nz = bins
    fx = lambda v: np.clip(((v - x_range[0]) / (x_range[1] - x_range[0]) * nx).astype(int), 0, nx - 1)
    fz = lambda v: np.clip(((v - z_range[0]) / (z_range[1] - z_range[0]) * nz).astype(int), 0, nz - 1)
    grid = np.full((nz, nx), -np.inf)
    np.maximum.at(grid, (fz(np.asarray(z)), fx(np.asarray(x))), score)
    grid[np.isinf(grid)] = np.nan
    lo, hi = (np.nanmin(grid), np.nanmax(grid)) if np.isfinite(grid).any() else (0.0, 1.0)
    img = colourize((grid - lo) / max(hi - lo, 1e-12))[::-1]  # z up
    ry = np.minimum((np.arange(size) * nz) // size, nz - 1)
    rx = np.minimum((np.arange(size) * nx) // size, nx - 1)
    img = img[ry][:, rx]
    if mark is not None:
        cx = int(np.clip((mark[0] - x_range[0]) / (x_range[1] - x_range[0]) * size, 2, size - 3))
        cz = size - 1 - int(np.clip((mark[1] - z_range[0]) / (z_range[1] - z_range[0]) * size, 2, size - 3))
        img[cz - 2:cz + 3, [cx - 2, cx + 2]] = 255
        img[[cz - 2, cz + 2], cx - 2:cx + 3] = 255
    return img


@torch.no_grad()
def predicted_outcome(learned: Learned, seg: np.ndarray, mask: np.ndarray, S_curr: torch.Tensor, physics=True):
    """f_render(O_bar) of one sampled block dropped among the placed ones (Fig. 6c)."""
    S = torch.cat([to_segments(seg, mask[None]), S_curr])[None]  # (1, n+1, 3, 64, 64)
    O = learned.model.percept(S)
    O_bar = learned.model.physics(O, None) if physics else O
    return train.to_uint8(learned.model.render(O_bar, None)[0][0])


def figure_heatmaps(cfg: PlanConfig, model, goal: dict, renderer: ActionRenderer, bins=(32, 28)) -> np.ndarray:
    """Fig. 7: goal | scores (-d, bright = good) of the first action over its drop position (x, z)
    on a grid, ours | the same for no physics.  Shape, depth, yaw and colour are those of the
    action each method chose (white square)."""
    lo, hi = action_ranges(cfg)
    row = [goal_views(goal, cfg)[0]]
    for method in ("ours", "nophysics"):
        learned = Learned(model, physics=method == "ours", device=cfg.device, batch=cfg.batch)
        ep = Episode(method, goal, cfg, np.random.default_rng(cfg.seed), learned, renderer)
        O_goal = ep.percept(ep.S_goal()[None])[0]  # (N, D)
        cost = lambda a: ep.score(a, O_goal)[0].numpy()  # lines 6-12: d_m
        best = cem(cost, ActionDist(lo, hi, floor=cfg.shape_floor), ep.rng, cfg.iters, cfg.samples, cfg.elite_frac)["x"]
        gx, gz = (np.arange(bins[0]) + 0.5) / bins[0], (np.arange(bins[1]) + 0.5) / bins[1]  # bin centres
        a = np.repeat(best[None], bins[0] * bins[1], 0)
        a[:, A_X] = np.tile(lo[0] + gx * (hi[0] - lo[0]), bins[1])
        a[:, A_Z] = np.repeat(lo[2] + gz * (hi[2] - lo[2]), bins[0])
        row.append(heatmap(a[:, A_X], a[:, A_Z], -cost(a), (lo[0], hi[0]), (lo[2], hi[2]), bins, mark=best[[A_X, A_Z]]))
    return data.image_grid([row])


def figure_trajectory(cfg: PlanConfig, learned: Learned, goal: dict, renderer: ActionRenderer) -> np.ndarray:
    """Fig. 6: at each step of one build, (a) the scored samples of the first (uniform) CEM
    iteration over (x, z), (b) the chosen block as observed, (c) the model's prediction
    f_render(O_bar) after dropping it, (d) what MuJoCo made of it."""
    lo, hi = action_ranges(cfg)
    ep = Episode("ours", goal, cfg, np.random.default_rng(cfg.seed), learned, renderer)
    rows = [[goal_views(goal, cfg)[0]]]

    def show(step):
        n0 = cfg.samples  # the first iteration's samples
        a_m, d = step["samples"][:n0], step["d_all"][:n0]  # (n0, 8), (n0,)
        seg, mask = renderer.segment(action_block(step["action"]))
        pred = predicted_outcome(learned, seg, mask, step["S_curr"])
        ep.world.reset(ep.placed)
        a = step["action"]
        rows.append([heatmap(a_m[:, A_X], a_m[:, A_Z], -d, (lo[0], hi[0]), (lo[2], hi[2]), mark=a[[A_X, A_Z]]),
                     seg, pred, ep.world.render()])

    ep.run(on_step=show)
    s = score_build(goal["blocks"], ep.placed, cfg.threshold)
    rows[0].append(frame(rows[-1][-1], s["success"]))
    return data.image_grid(rows)


@torch.no_grad()
def figure_tallest(cfg: PlanConfig, learned: Learned, renderer: ActionRenderer, n_blocks: int = 4,
                   samples: int = 150, iters: int = 2) -> np.ndarray:
    """Fig. 9a: maximise the height of a tower.  No goal image: the score of a sample is the highest
    non-black pixel row of f_render(O_bar) of the scene after dropping it (the sky is black)."""
    lo, hi = action_ranges(cfg)
    rng = np.random.default_rng(cfg.seed)
    world, placed, row = scene_world(n_blocks, cfg.shadows), [], []
    model = learned.model
    for _ in range(n_blocks):
        world.reset(placed)
        S_curr = to_segments(world.render(), world.masks()) if placed else torch.zeros(0, 3, 64, 64)

        def cost(a):
            S = torch.cat([renderer(a)[:, None], S_curr[None].expand(len(a), -1, -1, -1, -1)], 1)  # (M, n+1, 3, 64, 64)
            I_hat = torch.cat([model.render(model.physics(model.percept(S[i:i + 50]), None), None)[0]
                               for i in range(0, len(S), 50)])  # (M, 3, 64, 64)
            lit = I_hat.amax(1) > 0.15  # (M, 64, 64): not sky
            top = torch.where(lit.any(2), torch.arange(64).expand(len(a), 64), 64).amin(1)  # first lit row from the top
            return top.numpy().astype(float)  # lower row index = taller

        best = cem(cost, ActionDist(lo, hi, floor=cfg.shape_floor), rng, iters, samples, cfg.elite_frac)["x"]
        seg, mask = renderer.segment(action_block(best))
        pred = predicted_outcome(learned, seg, mask, S_curr)
        placed = world.drop(placed, action_block(best), cfg.settle_steps)
        world.reset(placed)
        row.append(np.concatenate([pred, world.render()], 0))
    return data.image_grid([row])


@torch.no_grad()
def figure_stabilise(cfg: PlanConfig, learned: Learned, renderer: ActionRenderer, set_dir: Path, k: int = 3) -> np.ndarray:
    """Fig. 9b: make an observed block, held in the air, stable with other blocks.  Its designed
    (held) pose from goals.json is the goal; k actions are planned at once (joint CEM over k x 8
    numbers): the first k-1 are supports, and the cost is the distance between the last block's
    o_bar, predicted through k chained steps of f_physics, and the goal object."""
    meta = json.loads((set_dir / "goals.json").read_text())["goals"][0]["blocks"][0]
    target = Block(meta["shape"], meta["designed_pos"], meta.get("designed_quat", meta["quat"]), meta["rgb"])
    seg_g, mask_g = renderer.segment(target)
    model = learned.model
    o_goal = model.percept(to_segments(seg_g, mask_g[None])[None])[0, 0]  # (D,)
    lo, hi = action_ranges(cfg)
    rng = np.random.default_rng(cfg.seed)

    def cost(a):  # a (M, k, 8)
        O_prev = torch.zeros(len(a), 0, o_goal.shape[0])
        for j in range(k):
            o = model.percept(renderer(a[:, j])[:, None])  # (M, 1, D)
            O_prev = model.physics(torch.cat([o, O_prev], 1), None)  # the new block first
        return (O_prev[:, 0] - o_goal).norm(dim=1).numpy()

    dist = ActionDist(lo, hi, k=k, floor=cfg.shape_floor)
    best = cem(cost, dist, rng, cfg.iters, max(cfg.samples // 2, 20), cfg.elite_frac)["x"]  # (k, 8)
    world, placed = scene_world(k, cfg.shadows), []
    row = [np.where(mask_g[..., None], seg_g, 0).astype(np.uint8)]
    for j in range(k):
        placed = world.drop(placed, action_block(best[j]), cfg.settle_steps)
        world.reset(placed)
        row.append(world.render())
    err = block_error(target, placed[-1])
    row[-1] = frame(row[-1], err < cfg.threshold and placed[-1].shape == target.shape)
    return data.image_grid([row])


def occluded_goal(sets: dict) -> dict:
    """For Fig. 8: the goal (of the tower sets) whose bottom block is most hidden in its image:
    the fewest visible pixels, as a share of the block's pixels when it is seen alone."""
    best, best_share = None, 2.0
    for name in ("stacked", "bridge", "double-bridge", "three-shapes"):
        for g in data.load_goals(sets[name]) if name in sets else []:
            k = int(np.argmin([b.pos[2] for b in g["blocks"]]))  # the bottom block
            alone = World.from_blocks([g["blocks"][k]]).masks()[0].sum()
            share = g["masks"][k].sum() / max(alone, 1)
            if share < best_share:
                best, best_share = g, share
    return best


def figures(cfg: PlanConfig) -> None:
    sets = {s.name: s for s in data.goal_sets(cfg.figure_goals)}
    if "pyramid" not in sets or "air-cube" not in sets:
        raise UserError(f"--figures needs the pyramid and air-cube sets under --figure-goals {cfg.figure_goals}")
    torch.set_num_threads(cfg.threads)
    model = train.load_model(cfg.checkpoint, cfg.device)
    learned = Learned(model, True, cfg.device, cfg.batch)
    renderer = ActionRenderer()
    goal = data.load_goals(sets["pyramid"])[0]
    out = Path("results")
    jobs = [("fig7_heatmaps.png", lambda: figure_heatmaps(cfg, model, goal, renderer)),
            ("fig6_trajectory.png", lambda: figure_trajectory(cfg, learned, goal, renderer)),
            ("fig8_occluded.png", lambda: figure_heatmaps(cfg, model, occluded_goal(sets), renderer)),
            ("fig9a_tallest.png", lambda: figure_tallest(cfg, learned, renderer)),
            ("fig9b_stabilise.png", lambda: figure_stabilise(cfg, learned, renderer, sets["air-cube"]))]
    for name, fn in jobs:
        t = time.time()
        img = fn()
        data.write_png(out / name, img.repeat(2, 0).repeat(2, 1))
        print(f"wrote {out / name} ({time.time() - t:.0f}s)", flush=True)
    renderer.close()


# ----------------------------------------------------------------------------------------------
# Building every goal of a folder
# ----------------------------------------------------------------------------------------------
def check_method(method: str) -> str:
    if method not in METHODS:
        raise UserError(f"unknown method {method!r}: use one of {', '.join(METHODS)}")
    return method


def check_config(cfg: PlanConfig) -> None:
    """Bad settings as one clear message, before anything slow starts."""
    if cfg.mode not in MODES:
        raise UserError(f"--mode must be one of {', '.join(MODES)}, not {cfg.mode!r}")
    check_method(cfg.method)
    for m in cfg.table_methods.split(",") if cfg.mode == "table" else []:
        check_method(m.strip())
    if cfg.goal_source not in ("files", "render"):
        raise UserError(f"--goal-source must be files or render, not {cfg.goal_source!r}")
    if cfg.goals.startswith("random:") and not cfg.goals[7:].isdigit():
        raise UserError(f"--goals random:K needs a number of goals K, got {cfg.goals!r}")
    if cfg.limit < 0:
        raise UserError(f"--limit must be 0 (all goals) or a positive number, got {cfg.limit}")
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
              prog=None, done=0):
    """Build the goals of one set; writes out/SET/ID.json and out/SET.png.  Returns the results."""
    results, pics = [], []
    for j, goal in enumerate(goals):
        ep = Episode(method, goal, cfg, np.random.default_rng([cfg.seed, j]), learned, renderer)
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
                 actions=[dict(shape=SHAPES[int(st["action"][0])], x=st["action"][1], y=st["action"][2],
                               z=st["action"][3], yaw=st["action"][4], rgb=st["action"][5:8].tolist(),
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
        learned = Learned(train.load_model(cfg.checkpoint, cfg.device), method == "ours", cfg.device, cfg.batch)
        renderer = ActionRenderer()
    goals = {s: data.load_goals(s)[: cfg.limit or None] for s in sets}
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
                   seconds_per_action=sec, cem=dict(iters=iters, samples=samples, elite_frac=cfg.elite_frac),
                   time_share={k: round(v, 3) for k, v in TIMERS.items()}, accuracy_vs_threshold=curve,
                   per_set={s.name: [r["success"] for r in results if r["set"] == s.name] for s in sets},
                   config=asdict(cfg))
    data.write_json(out / summary_name, summary)
    if not quiet:
        print(f"seconds/action {sec:.2f} (mean over {n_actions} actions; CEM {iters} x {samples}; {TIMERS.share()})")
        print("accuracy vs threshold: " + "  ".join(f"{t:g}: {100 * a:.0f}%" for t, a in curve))
        print(f"wrote {out}/{summary_name}, per-goal json and goal | built pictures")
        print(f"accuracy {100 * n_ok / max(n, 1):.1f}% ({n_ok}/{n})  method {method}  goals {cfg.goals}")
    return summary
# ==============================================================================================
# Not part of the paper: the command line
# ==============================================================================================
TIMERS = data.Timers()  # where the seconds of a planned action go
MODE_FLAGS = {"--table": "table", "--figures": "figures", "--diagnose": "diagnose"}


def parse(argv=None) -> PlanConfig:
    """The command line as a checked PlanConfig; ``--table``, ``--figures`` and ``--diagnose`` are
    short for ``--mode NAME``, and ``--random-goals K`` for ``--goals random:K``.

    >>> c = parse(["--table", "--paper"]); c.mode, c.iters
    ('table', 5)
    """
    argv, out = list(sys.argv[1:] if argv is None else argv), []
    while argv:
        a = argv.pop(0)
        if a in MODE_FLAGS:
            out += ["--mode", MODE_FLAGS[a]]
        elif a == "--random-goals" and argv:
            out += ["--goals", f"random:{argv.pop(0)}"]
        else:
            out.append(a)
    cfg = data.cli(PlanConfig, PRESETS, out, description=__doc__.split("\n")[0])
    check_config(cfg)
    return cfg


def main(argv=None):
    cfg = parse(argv)
    if cfg.mode == "build":
        run(cfg)
    else:
        {"table": table, "figures": figures, "diagnose": diagnose}[cfg.mode](cfg)  # Sec. 4.2, 4.3


if __name__ == "__main__":
    data.main_guard(main)
