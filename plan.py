"""plan.py -- planning with the learned model: build goal towers (O2P2, Janner et al. ICLR 2019,
Sections 2.5, 4.2 and 4.3, Algorithm 1), and score the builds as Table 1 does.

    python plan.py --goals goals/pyramid --limit 3      # ours, results/o2p2_pretrained.pt

    python plan.py --method oracle-objects --goals goals --limit 3   # every set, 3 goals each
    python plan.py --table --goals goals --limit 5      # Table 1 -> results/table1.md
    python plan.py --figures                                      # Figs. 6, 7, 9 -> results/fig*.png

Algorithm 1 (Planning Procedure), as the paper writes it:

    Input: perception, physics and rendering modules f_percept, f_physics, f_render
    Input: goal image I_goal with N segments S_goal = {s_k^goal}, k = 1..N
     1  Encode the goal image into N object representations O_goal = f_percept(S_goal)
     2  while O_goal is nonempty do
     3      Segment the objects that have already been placed to yield S_curr
     4      for m = 1 to M do
     5          Sample action a_m of the form (shape, position, orientation, color) from uniform distribution
     6          Observe action a_m as a segment s_m by moving object to specified position and orientation
     7          Concatenate the observation and segments of existing objects S_m = {s_m} u S_curr
     8          Encode segments S_m into a set of object representations O_m = f_percept(S_m)
     9          Predict the effects of simulating physics on the object representations O_bar_m = f_physics(O_m)
    10          Select the representation o_bar in O_bar_m of the object placed by sampled action a_m
    11          Find the goal object g_m that is closest to o_bar: g_m = argmin_i ||o_i^goal - o_bar||_2
    12          Compute the corresponding distance d_m = ||o_{g_m}^goal - o_bar||_2
    13      end for
    14      Select action a_m* with the minimal distance to its nearest goal object: m* = argmin_m d_m
    15      Execute action a_m* and remove object g_m* from the goal: O_goal = O_goal \\ {o_{g_m*}^goal}
    16  end while

Sec. 2.5: "we used CEM starting from a uniform distribution with five iterations, 1000 samples per
iteration, and used the top 10% of samples to fit the subsequent iteration's sampling distribution"
(``--paper``).  Here lines 4-5 are ``cem``: a categorical over the shape and clipped Gaussians over
position, yaw and colour, fitted to the elite samples after each iteration; line 14 takes the best
action of all iterations.

Methods (Sec. 4.2, Table 1): ``ours`` (learned physics), ``nophysics`` (O_bar = O),
``oracle-pixels`` (MuJoCo simulates each sampled action; cost = pixel L2 between the simulated
outcome and the goal image) and ``oracle-objects`` (MuJoCo, and the cost of a sample is the pixel
L2 between the simulated new block's segment and its nearest remaining goal segment).  All four run
through the same ``algorithm1``: the oracles put the true simulator into line 6 (they observe the
settled outcome) and make lines 8-9 the identity on pixels.  SAVP is not reproduced.

Metric (../shared/SPEC.md, OP3's public code): each goal block in turn is matched to the remaining
built block with the smallest error = mean over xyz of the squared position difference + mean over
rgb of the squared colour difference; a build succeeds when every matched pair has the same shape
and the largest error is below 0.2.  ``--table`` runs several methods over several sets and writes
results/table1.md; ``--figures`` writes the heatmaps of Fig. 7, the trajectory of Fig. 6 and the
alternate goals of Fig. 9 under results/.

Speed (2 CPU cores shared with other jobs; a paper-size model): ``--paper`` (5 x 1000) takes ~10 s
per planned action, of which f_percept ~45%, line 6 (rendering the samples) ~38%, f_physics ~17%;
the defaults (3 x 300) take 1.4-2.3 s.  The oracles spend ~18 ms per sample in MuJoCo (3 x 100:
~6 s per action).  Each run prints its own figures.

Letters in shape comments: M action samples, N goal objects, R goal objects still to build, n blocks
placed so far, D object size, A = 8 numbers per action (shape id, x, y, z, yaw, r, g, b).
"""
from __future__ import annotations

import json
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

import data
from perceive import images, segments as to_segments  # the model's input forms
import train
import mujoco  # after data: data sets MUJOCO_GL
from data import SHAPES, Block, UserError, World

METHODS = ("ours", "nophysics", "oracle-pixels", "oracle-objects")
ORACLES = ("oracle-pixels", "oracle-objects")
TABLE_NAMES = {"nophysics": "No physics", "ours": "Ours", "oracle-pixels": "Oracle (pixels)",
               "oracle-objects": "Oracle (objects)"}
PAPER_TABLE1 = {"nophysics": 0, "savp": 24, "ours": 76, "oracle-pixels": 71, "oracle-objects": 92}
THRESHOLDS = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0)  # accuracy-vs-threshold curve
RECT = SHAPES.index("horizontal_rectangle")
A_SHAPE, A_X, A_Y, A_Z, A_YAW, A_RGB = 0, 1, 2, 3, 4, slice(5, 8)  # columns of an action


@dataclass
class PlanConfig:
    """Build goal towers with Algorithm 1 + CEM and score them."""
    checkpoint: str = "results/o2p2_pretrained.pt"
    "trained O2P2 weights (train.load_model); the oracle methods do not need them"
    goals: str = "goals/pyramid"
    "a goal set (goals.json, <id>.png, masks.npz) or a folder of sets"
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
    "samples per CEM iteration for the oracle methods (each is a MuJoCo rollout, ~15 ms)"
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
    "shadow maps in the oracles' renders and in goals made with --goal-source render (the pngs have them; ~15 ms/frame)"
    fast_render: bool = True
    "line 6 with one floorless render per sample, composited exactly (else data.render_segment)"
    fast_physics: bool = True
    "compute only the new block's row of f_physics (line 10 needs no other; exact)"
    batch: int = 500
    "samples per model call"
    device: str = "cpu"
    "cpu or cuda"
    threads: int = 2
    "torch CPU threads"
    seed: int = 0
    "goal j of a set is planned with numpy Generator([seed, j])"
    table: bool = False
    "run --table-methods over the sets under --goals and write results/table1.md"
    table_methods: str = "nophysics,ours,oracle-pixels,oracle-objects"
    "methods for --table, comma-separated"
    table_out: str = "results/table1.md"
    "with --table: where the markdown table goes"
    table_sets: str = ""
    "sets for --table, comma-separated names (empty = every set under --goals but air-*)"
    random_goals: int = 0
    "instead of --goals: make this many random stable structures (2-6 blocks), save them as OUT/random_goals, build them"
    figures: bool = False
    "write the paper's Figs. 6, 7 and 9 under results/ (goal sets from --figure-goals)"
    diagnose: bool = False
    "instead of building: on the true partial towers, score each goal block's true action against CEM's best (which part is to blame)"
    figure_goals: str = "goals"
    "folder holding the pyramid and air-cube sets, for --figures"


PRESETS = {
    "tiny": dict(checkpoint="runs/tiny/ckpt.pt", iters=2, samples=100, oracle_iters=2, oracle_samples=30, limit=2),
    "paper": dict(iters=5, samples=1000, elite_frac=0.1, oracle_iters=5, oracle_samples=1000),
}


# ----------------------------------------------------------------------------------------------
# Timing: where the seconds of a planned action go
# ----------------------------------------------------------------------------------------------
class Timers(dict):
    """Seconds spent per named part, and how many samples went through it."""

    def __init__(self):
        super().__init__()
        self.n = {}

    @contextmanager
    def __call__(self, name: str, n: int = 0):
        t = time.perf_counter()
        yield
        self[name] = self.get(name, 0.0) + time.perf_counter() - t
        self.n[name] = self.n.get(name, 0) + n

    def clear(self):
        super().clear()
        self.n.clear()

    def share(self) -> str:
        total = sum(self.values()) or 1.0
        return ", ".join(f"{k} {100 * v / total:.0f}%" + (f" ({1e3 * v / self.n[k]:.2f} ms/sample)" if self.n.get(k) else "")
                         for k, v in sorted(self.items(), key=lambda kv: -kv[1]))


TIMERS = Timers()


# ----------------------------------------------------------------------------------------------
# Actions and the cross-entropy method (Sec. 2.5)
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
# Line 6: observe sampled actions as segments, fast
# ----------------------------------------------------------------------------------------------
def _window_rows(x: np.ndarray, j0: int, j1: int) -> np.ndarray:
    """Rows j0..j1 of ``data.downsample2`` along axis 0, computed from the 2(j1-j0)+4 input rows
    they need, with the same float32 operations (so bit-identical)."""
    n = x.shape[0]
    lo, hi = 2 * j0 - 1, 2 * j1 + 3  # input rows 2j-1 .. 2j+2 for each output row j
    p = x[max(lo, 0):min(hi, n)]
    if lo < 0 or hi > n:
        p = np.concatenate([np.zeros((max(-lo, 0),) + x.shape[1:], np.float32), p,
                            np.zeros((max(hi - n, 0),) + x.shape[1:], np.float32)])
    out = p[0:-2:2] * 1 + p[1:-1:2] * 3 + p[2::2] * 3 + p[3::2] * 1
    w = np.full(out.shape[0], 8.0, np.float32)
    if j0 == 0:
        w[0] = 7.0
    if j1 == n // 2 - 1:
        w[-1] = 7.0
    return out / w.reshape((-1,) + (1,) * (out.ndim - 1))


def _window_downsample(x: np.ndarray, j0, j1, k0, k1) -> np.ndarray:
    """``data.downsample2(x)[j0:j1+1, k0:k1+1]`` for (H, W, ...) float32 ``x``, touching only
    the inputs it needs.

    >>> x = np.random.default_rng(0).random((8, 8, 3)).astype(np.float32)
    >>> bool((_window_downsample(x, 1, 3, 0, 2) == data.downsample2(x)[1:4, 0:3]).all())
    True
    """
    cols = x[:, max(2 * k0 - 1, 0):min(2 * k1 + 3, x.shape[1])]
    rows = _window_rows(cols, j0, j1)  # along axis 0 first, as downsample2 does
    c0 = max(2 * k0 - 1, 0)  # re-index the columns window so that _window_rows sees the full axis
    full = np.zeros((rows.shape[0], x.shape[1]) + x.shape[2:], np.float32)
    full[:, c0:c0 + rows.shape[1]] = rows
    return _window_rows(full.swapaxes(0, 1), k0, k1).swapaxes(0, 1)


class ActionRenderer:
    """Algorithm 1, line 6, for a batch: each sampled block held alone at its pose, seen as a
    segment (the image masked to the block), exactly as ``data.render_segment`` sees it.

    ``data.render_segment`` renders rgb and segmentation at 128 and downsamples both whole images
    (~2.7-3.4 ms a sample on the 2 busy cores here: rgb 0.65, segmentation 0.97, numpy 1+).  The
    fast path (``fast=True``) renders once, with the floor hidden (geom group 2 switched off):
    without shadows a lone block's pixels do not depend on the floor, and the sky is black, so the
    block's mask at 128 is rgb > 0.  Only the block's projected bounding box is read back from GL
    (reading all 128 x 128 pixels costs more than drawing them), the floor is put back from one
    cached render of the empty scene, and only the window around the block is downsampled.  The
    result equals ``data.render_segment`` bit for bit (test_o2p2.py checks it).  Blocks darker
    than ``DARK`` (max rgb), whose pixels could read 0, take the slow path; if the block touches
    the edge of the box read back, the whole image is read instead."""

    DARK = 0.05

    def __init__(self, fast: bool = True):
        self.fast = fast
        self.world = World({s: 1 for s in SHAPES}, shadows=False)  # capacity 1 per shape, reused
        self.ref = World({s: 1 for s in SHAPES}, shadows=False)  # for data.render_segment
        w, m = self.world, self.world.model
        w.reset([])
        self.bg = w._render128(False).astype(np.float32)  # the empty scene at 128: floor + black sky
        self.full = self.bg.copy()  # work buffer; every sample restores what it changed
        m.geom_group[m.geom("floor").id] = 2
        w.opt.geomgroup[2] = 0  # the floor is not drawn from now on (it still exists)
        cam = m.camera("cam").id
        self.cam_pos, self.cam_mat = w.data.cam_xpos[cam].copy(), w.data.cam_xmat[cam].reshape(3, 3).copy()
        self.focal = (data.RENDER / 2) / np.tan(np.radians(m.cam_fovy[cam]) / 2)  # pixels
        self.corners = {s: np.array([[x * h[0], y * h[1], z * h[2]] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
                        for s, h in data.HALF.items()}  # (8, 3) bounding-box corners in the body frame
        if fast:  # check the GL row order once against World's own render; if it differs, go slow
            w.reset([Block("cube", [0.5, 0, 1.5])])
            try:
                self.fast = bool((self._read(0, data.RENDER - 1, 0, data.RENDER - 1) == w._render128(False)).all())
            except AttributeError:  # another mujoco.Renderer without these internals
                self.fast = False

    def box(self, block: Block) -> tuple[int, int, int, int]:
        """Rows r0..r1 and columns c0..c1 (of the 128 image, +z up) that hold the block, with a
        one-pixel margin: its bounding box projected through the camera."""
        Rb = np.zeros(9)
        mujoco.mju_quat2Mat(Rb, block.quat / np.linalg.norm(block.quat))
        p = (self.corners[block.shape] @ Rb.reshape(3, 3).T + block.pos - self.cam_pos) @ self.cam_mat  # camera frame
        depth = -p[:, 2]
        if (depth <= 0.05).any():
            return 0, data.RENDER - 1, 0, data.RENDER - 1
        u = data.RENDER / 2 + self.focal * p[:, 0] / depth  # column
        v = data.RENDER / 2 + self.focal * p[:, 1] / depth  # row of the flipped image (camera up = world -z)
        hi = data.RENDER - 1
        return (max(int(np.floor(v.min() - 0.5)) - 1, 0), min(int(np.ceil(v.max())) + 1, hi),
                max(int(np.floor(u.min() - 0.5)) - 1, 0), min(int(np.ceil(u.max())) + 1, hi))

    def _read(self, r0, r1, c0, c1) -> np.ndarray:
        """Draw the scene and read back rows r0..r1, columns c0..c1 of the image as ``World`` returns
        it (+z up; GL's own row order: mujoco.Renderer flips it for EGL/OSMesa and data.py flips
        it back), uint8 (h, w, 3)."""
        w = self.world
        if w.renderer is None:
            w._render128(False)
        R = w.renderer
        R._gl_context.make_current()  # several Worlds, several GL contexts: make ours current
        R.update_scene(w.data, camera="cam", scene_option=w.opt)
        mujoco.mjr_render(R._rect, R._scene, R._mjr_context)
        buf = np.empty((r1 - r0 + 1, c1 - c0 + 1, 3), np.uint8)
        mujoco.mjr_readPixels(buf, None, mujoco.MjrRect(c0, r0, c1 - c0 + 1, r1 - r0 + 1), R._mjr_context)
        return buf

    def segment(self, block: Block) -> tuple[np.ndarray, np.ndarray]:
        """(segment uint8 (64, 64, 3), mask bool (64, 64)) of one block held at its pose."""
        if not self.fast or block.rgb.max() < self.DARK:
            return data.render_segment(self.ref, block)
        self.world.reset([block])
        hi = data.RENDER - 1
        r0, r1, c0, c1 = self.box(block)
        seg, mask = np.zeros((data.IMG, data.IMG, 3), np.uint8), np.zeros((data.IMG, data.IMG), bool)
        if r0 > r1 or c0 > c1:
            return seg, mask  # out of view
        win = self._read(r0, r1, c0, c1)  # (h, w, 3)
        if ((r0 > 0 and win[0].any()) or (r1 < hi and win[-1].any()) or (c0 > 0 and win[:, 0].any())
                or (c1 < hi and win[:, -1].any())):  # the block reaches the edge of its box: read everything
            r0, r1, c0, c1 = 0, hi, 0, hi
            win = self._read(r0, r1, c0, c1)
        m128 = win.max(-1) > 0  # (h, w) the block's pixels at 128
        rows, cols = np.flatnonzero(m128.any(1)), np.flatnonzero(m128.any(0))
        if not len(rows):
            return seg, mask
        a0, a1, b0, b1 = r0 + rows[0], r0 + rows[-1], c0 + cols[0], c0 + cols[-1]  # the block's pixel extent
        j0, j1 = max((a0 - 1) // 2, 0), min((a1 + 1) // 2, data.IMG - 1)  # the 64-pixel rows/cols it reaches
        k0, k1 = max((b0 - 1) // 2, 0), min((b1 + 1) // 2, data.IMG - 1)
        part = self.full[r0:r1 + 1, c0:c1 + 1]
        part[m128] = win[m128]  # the block over the floor, as data.render_segment sees it
        img = np.clip(np.round(_window_downsample(self.full, j0, j1, k0, k1)), 0, 255).astype(np.uint8)
        part[...] = self.bg[r0:r1 + 1, c0:c1 + 1]  # restore the work buffer
        m = np.zeros((data.RENDER, data.RENDER, 1), np.float32)
        m[r0:r1 + 1, c0:c1 + 1, 0] = m128
        msk = _window_downsample(m, j0, j1, k0, k1)[..., 0] > 0
        seg[j0:j1 + 1, k0:k1 + 1] = img * msk[..., None]
        mask[j0:j1 + 1, k0:k1 + 1] = msk
        return seg, mask

    def __call__(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """actions (M, 8) -> segments uint8 (M, 64, 64, 3), masks bool (M, 64, 64)."""
        out = [self.segment(action_block(a)) for a in actions]
        return np.stack([o[0] for o in out]), np.stack([o[1] for o in out])

    def close(self):
        self.world.close()
        self.ref.close()


# ----------------------------------------------------------------------------------------------
# Line 15 in MuJoCo
# ----------------------------------------------------------------------------------------------
def drop(world: World, placed: list[Block], block: Block, settle_steps: int = 1000) -> list[Block]:
    """Hold ``block`` at its pose beside the ``placed`` blocks, release it, let everything settle;
    returns the new state (``placed`` then the new block).  A hand cannot put a block inside
    another: a pose that overlaps something is raised by 0.05 until it overlaps nothing."""
    block = Block(block.shape, block.pos.copy(), block.quat, block.rgb)
    world.reset(placed + [block])
    i = len(placed)
    while world.overlaps(i, margin=1e-3) and block.pos[2] < 8:
        block.pos[2] += 0.05
        world.set_block(i, block)
    world.settle(max_steps=settle_steps)
    return world.blocks()


def scene_world(n: int, shadows: bool, cache: dict = {}) -> World:
    """A World that fits n blocks of any shapes (cached: compiling one costs milliseconds)."""
    key = (n, shadows)
    if key not in cache:
        cache[key] = World({s: max(n, 1) for s in SHAPES}, shadows=shadows)
    return cache[key]


# ----------------------------------------------------------------------------------------------
# The model side: f_percept and f_physics as Algorithm 1 calls them
# ----------------------------------------------------------------------------------------------
def load_model(path: str, device: str = "cpu"):
    if not Path(path).exists():
        raise UserError(f"no checkpoint at {path}: pass --checkpoint (results/o2p2_pretrained.pt, "
                        f"or runs/tiny/ckpt.pt after `python train.py --tiny`), or use an oracle method")
    return train.load_model(path, device)


class Learned:
    """f_percept and f_physics in the form ``algorithm1`` calls them, batched in chunks."""

    def __init__(self, model, physics: bool = True, device: str = "cpu", batch: int = 500, fast_physics: bool = True):
        self.model, self.use_physics, self.device, self.batch = model, physics, torch.device(device), batch
        self.fast_physics = fast_physics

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
            out = []
            for i in range(0, len(O_m), self.batch):
                O = O_m[i:i + self.batch].to(self.device)  # (b, n+1, D)
                if self.fast_physics:
                    out.append(self.model.physics.first(O).cpu())  # only row 0 (exact)
                else:
                    out.append(self.model.physics(O, None)[:, 0].cpu())
            return torch.cat(out)


# ----------------------------------------------------------------------------------------------
# Algorithm 1
# ----------------------------------------------------------------------------------------------
def algorithm1(S_goal, percept, physics_new, observe, segment_placed, execute, search, on_step=None) -> list[dict]:
    """Algorithm 1 of the paper, line by line.  Every input is a function, so one loop serves all
    four methods (``Episode`` makes them for each):

    S_goal          goal segments, (N, ...) (the learned methods: float (N, 3, 64, 64))
    percept         S (B, n, ...) -> O (B, n, D): f_percept (the oracles: flatten the pixels)
    physics_new     O_m (M, n+1, D) -> (M, D): row 0 of O_bar_m = f_physics(O_m) (nophysics, oracles: O_m[:, 0])
    observe         actions (M, A) -> s_m (M, ...): line 6 (the oracles: simulate, then segment)
    segment_placed  () -> S_curr (n, ...): line 3
    execute         action (A,) -> None: line 15, in MuJoCo
    search          cost_fn -> anything: draws actions and calls ``cost_fn(actions (M, A)) -> d (M,)``
                    (lines 4-5; CEM calls it once per iteration)
    on_step         optional callback with each step's record

    Returns one record per executed action: the action, d_m*, the goal object removed, and all
    the samples scored for it.
    """
    O_goal = percept(S_goal[None])[0]  # 1: O_goal = f_percept(S_goal)   (N, D)
    remaining = list(range(len(O_goal)))  #    which o_goal are still in O_goal
    steps = []
    while remaining:  # 2: while O_goal is nonempty
        S_curr = segment_placed()  # 3: segment the objects already placed   (n, 3, 64, 64)
        O_curr = percept(S_curr[None])[0]  # 8 (its S_curr part): encoded once per step, not per sample   (n, D)
        #  (f_percept encodes each segment on its own, so encoding s_m and S_curr apart and concatenating
        #   the vectors is lines 7 then 8 exactly)
        O_left = O_goal[remaining]  # (R, D)
        scored = []  # every (a_m, d_m, g_m) of this step

        def cost_fn(a):  # 4: for m = 1..M (all M at once); a (M, A) drawn by `search` (5)
            s_m = observe(a)  # 6: observe a_m as a segment s_m   (M, 3, 64, 64)
            o_m = percept(s_m[:, None])  # 8: f_percept(s_m)   (M, 1, D)
            O_m = torch.cat([o_m, O_curr[None].expand(len(a), -1, -1)], 1)  # 7-8: O_m = f_percept({s_m} u S_curr)   (M, n+1, D)
            o_bar = physics_new(O_m)  # 9: O_bar_m = f_physics(O_m);  10: o_bar = the new block's row   (M, D)
            dist = torch.cdist(o_bar[None].double(), O_left[None].double(),
                               compute_mode="donot_use_mm_for_euclid_dist")[0]  # ||o_i^goal - o_bar||_2   (M, R)
            d_m, g_m = dist.min(1)  # 11: g_m = argmin_i ||o_i^goal - o_bar||_2;  12: d_m   (M,), (M,)
            scored.append((np.asarray(a), d_m.numpy(), g_m.numpy()))
            return d_m.numpy()

        search(cost_fn)  # 4-5 (13): sample and score M actions, CEM-refitted `iters` times
        A = np.concatenate([s[0] for s in scored])  # (M * iters, A)
        d = np.concatenate([s[1] for s in scored])
        g = np.concatenate([s[2] for s in scored])
        m_star = int(np.argmin(d))  # 14: m* = argmin_m d_m
        k = remaining[int(g[m_star])]  #     g_m*, as an index into the original O_goal
        execute(A[m_star])  # 15: execute a_m* in MuJoCo ...
        remaining.remove(k)  #     ... and remove o_{g_m*}^goal from O_goal
        steps.append(dict(action=A[m_star], d=float(d[m_star]), goal_object=k, samples=A, d_all=d, S_curr=S_curr))
        if on_step is not None:
            on_step(steps[-1])
    return steps


# ----------------------------------------------------------------------------------------------
# Methods: the functions algorithm1 is run with
# ----------------------------------------------------------------------------------------------
class Episode:
    """The state of one build: the MuJoCo world, the blocks placed so far, and the functions
    ``algorithm1`` needs for a method."""

    def __init__(self, method: str, goal: dict, cfg: PlanConfig, rng: np.random.Generator, learned: Learned | None,
                 renderer: ActionRenderer | None):
        if method not in METHODS:
            raise UserError(f"unknown method {method!r}: use one of {', '.join(METHODS)}")
        self.method, self.goal, self.cfg, self.rng, self.learned, self.renderer = method, goal, cfg, rng, learned, renderer
        n = len(goal["blocks"])
        self.world = scene_world(n, cfg.shadows)  # the real world: line 15 and line 3
        self.sim = scene_world(n, cfg.oracle_shadows) if method in ORACLES else None  # the oracles' simulator
        self.placed: list[Block] = []
        self.lo, self.hi = action_ranges(cfg)

    # -- goal segments ---------------------------------------------------------------------------
    def S_goal(self) -> torch.Tensor:
        img, masks = goal_views(self.goal, self.cfg)
        if self.method == "oracle-pixels":  # N copies of the whole goal image: one is used up per step
            return images(img)[None].expand(len(masks), -1, -1, -1)  # (N, 3, 64, 64)
        return to_segments(img, masks)  # (N, 3, 64, 64)

    # -- the functions of Algorithm 1 -----------------------------------------------------------------
    def percept(self, S):
        if self.method in ORACLES:
            return S.flatten(2)  # pixels are the objects' representations   (B, n, 3*64*64)
        return self.learned.percept(S)

    def physics_new(self, O_m):
        if self.method in ORACLES:
            return O_m[:, 0]  # the simulator already ran, in observe
        return self.learned.physics_new(O_m)

    def segment_placed(self) -> torch.Tensor:
        if self.method in ORACLES:
            return torch.zeros(0, 3, data.IMG, data.IMG)  # the oracles compare pixels of the new block only
        if not self.placed:
            return torch.zeros(0, 3, data.IMG, data.IMG)
        with TIMERS("segment placed"):
            self.world.reset(self.placed)
            return to_segments(self.world.render(), self.world.masks())  # (n, 3, 64, 64)

    def observe(self, actions: np.ndarray) -> torch.Tensor:
        if self.method in ORACLES:
            with TIMERS("simulate", len(actions)):
                out = []
                for a in actions:  # MuJoCo: drop a_m onto the placed blocks, let it settle, look
                    drop(self.sim, self.placed, action_block(a), self.cfg.settle_steps)
                    img = self.sim.render()
                    if self.method == "oracle-objects":
                        img = img * self.sim.masks()[-1][..., None]  # the new block's segment
                    out.append(img)
                return images(np.stack(out))  # (M, 3, 64, 64)
        with TIMERS("render", len(actions)):
            seg, mask = self.renderer(actions)
        return to_segments(seg, mask[:, None])[:, 0]  # (M, 3, 64, 64)

    def execute(self, a: np.ndarray) -> None:
        with TIMERS("execute"):
            self.placed = drop(self.world, self.placed, action_block(a), self.cfg.settle_steps)

    def search(self, cost_fn, iters=None, samples=None):
        oracle = self.method in ORACLES
        iters = iters or (self.cfg.oracle_iters if oracle else self.cfg.iters)
        samples = samples or (self.cfg.oracle_samples if oracle else self.cfg.samples)
        return cem(cost_fn, ActionDist(self.lo, self.hi, floor=self.cfg.shape_floor), self.rng, iters, samples,
                   self.cfg.elite_frac)

    def run(self, on_step=None) -> list[dict]:
        return algorithm1(self.S_goal(), self.percept, self.physics_new, self.observe, self.segment_placed,
                          self.execute, self.search, on_step)


# ----------------------------------------------------------------------------------------------
# Goals
# ----------------------------------------------------------------------------------------------
def goal_views(goal: dict, cfg: PlanConfig) -> tuple[np.ndarray, np.ndarray]:
    """The goal image (64, 64, 3) and its visible masks (N, 64, 64): the set's own files, or our
    render of the goal's json state (``--goal-source render``)."""
    if cfg.goal_source not in ("files", "render"):
        raise UserError(f"--goal-source must be files or render, not {cfg.goal_source!r}")
    if cfg.goal_source == "files" and goal.get("image") is not None and goal.get("masks") is not None:
        return goal["image"], goal["masks"]
    w = scene_world(len(goal["blocks"]), cfg.oracle_shadows)
    w.reset(goal["blocks"])
    return w.render(), w.masks()


def random_goal(rng: np.random.Generator, n_blocks: int, tries: int = 300, moved: float = 0.05,
                shadows: bool = False, max_z: float = 2.4) -> dict:
    """A random stable structure of ``n_blocks`` blocks, as a goal (id, blocks, image, masks),
    in the spirit of the goal towers.  Blocks are dropped one by one, either on a free stretch of
    floor or onto the top of a cube or rectangle already there (or, for a rectangle, across two
    tops at the same height: a bridge).  A drop is kept only if no earlier block moved more than
    ``moved``, the new block came to rest upright within 0.2 (in x, y) of where it was let go, and
    below ``max_z`` (four layers; the planner releases blocks up to z = 3): a structure a planner
    can rebuild block by block."""
    world = scene_world(n_blocks, shadows)
    blocks: list[Block] = []
    half = lambda shape: data.HALF[shape][0] * (1.0 if shape == "horizontal_rectangle" else 1.2)  # x half-extent, yawed
    fails = 0
    for _ in range(tries):
        if len(blocks) == n_blocks:
            break
        if fails > 30:  # a dead end (say, pyramids everywhere): start again
            blocks, fails = [], 0
        s = SHAPES[int(rng.integers(len(SHAPES)))]
        tops = [b for b in blocks if b.shape != "tetrahedron"
                and not any(c.pos[2] > b.pos[2] + 0.5 and abs(c.pos[0] - b.pos[0]) < 0.8 for c in blocks)]
        pairs = [(a, b) for a in tops for b in tops if a.pos[0] < b.pos[0] and abs(a.pos[2] - b.pos[2]) < 0.05
                 and b.pos[0] - a.pos[0] < 1.3]
        u = rng.random()
        if s == "horizontal_rectangle" and pairs and u < 0.5:  # a bridge across two tops
            a, b = pairs[int(rng.integers(len(pairs)))]
            x, y, z = (a.pos[0] + b.pos[0]) / 2, (a.pos[1] + b.pos[1]) / 2, a.pos[2] + 0.85
        elif tops and u < 0.6:  # on top of a block
            b = tops[int(rng.integers(len(tops)))]
            x, y, z = b.pos[0] + rng.uniform(-0.15, 0.15), b.pos[1] + rng.uniform(-0.1, 0.1), b.pos[2] + 0.85
        else:  # on the floor, clear of the blocks there
            x, y, z = rng.uniform(-1.6 + half(s), 1.6 - half(s)), rng.uniform(-0.4, -0.1), -0.05
            if any(abs(b.pos[0] - x) < half(b.shape) + half(s) + 0.05 for b in blocks if b.pos[2] < 0.2):
                fails += 1
                continue
        new = Block(s, [x, y, z], data.random_yaw(s, rng), data.random_rgb(rng))
        after = drop(world, blocks, new, 1000)
        shift = max([np.abs(a.pos - b.pos).max() for a, b in zip(after, blocks)] + [0.0])
        slid = np.hypot(*(after[-1].pos[:2] - new.pos[:2]))
        w, qx, qy, qz = after[-1].quat
        upright = 1 - 2 * (qx * qx + qy * qy) > 0.99  # the body z axis still points up
        if shift < moved and slid < 0.2 and upright and after[-1].pos[2] < max_z and world.speeds().max() < 0.05:
            blocks, fails = after, 0
        else:
            fails += 1
    if len(blocks) < n_blocks:
        raise UserError(f"could not build a stable structure of {n_blocks} blocks in {tries} drops; try fewer")
    world.reset(blocks)
    return {"id": f"random{n_blocks}", "blocks": blocks, "image": world.render(), "masks": world.masks()}


def save_goal_set(goals: list[dict], folder) -> Path:
    """Write goals as a set that ``data.load_goals`` reads: goals.json, <id>.png, masks.npz."""
    folder = Path(folder)
    meta = {"set": folder.name, "source": "plan.random_goal", "quat": "w, x, y, z",
            "goals": [{"id": g["id"], "image": f"{g['id']}.png", "blocks": [b.to_json() for b in g["blocks"]]}
                      for g in goals]}
    for g in goals:
        data.write_png(folder / f"{g['id']}.png", g["image"])
    data.atomic_write(folder / "masks.npz", lambda p: np.savez(open(p, "wb"), **{str(g["id"]): g["masks"] for g in goals}))
    data.write_json(folder / "goals.json", meta)
    return folder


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


# ----------------------------------------------------------------------------------------------
# Building every goal of a folder
# ----------------------------------------------------------------------------------------------
def check_method(method: str) -> str:
    if method not in METHODS:
        raise UserError(f"unknown method {method!r}: use one of {', '.join(METHODS)}")
    return method


def check_config(cfg: PlanConfig) -> None:
    """Bad settings as one clear message, before anything slow starts."""
    check_method(cfg.method)
    if cfg.goal_source not in ("files", "render"):
        raise UserError(f"--goal-source must be files or render, not {cfg.goal_source!r}")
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
    action_ranges(cfg)


def make_learned(method: str, cfg: PlanConfig) -> Learned | None:
    if method in ORACLES:
        return None
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise UserError("--device cuda asked for, but torch sees no CUDA GPU; use --device cpu")
    model = load_model(cfg.checkpoint, cfg.device)
    return Learned(model, physics=method == "ours", device=cfg.device, batch=cfg.batch, fast_physics=cfg.fast_physics)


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
        rng = np.random.default_rng([cfg.seed, j])
        ep = Episode(method, goal, cfg, rng, learned, renderer)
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


def true_action(b: Block) -> np.ndarray:
    """The action that drops ``b`` exactly at its pose (yaw read off its quaternion), (8,).

    >>> true_action(Block("cube", [0.5, -0.2, -0.1], data.yaw_quat(0.3), [1, 0, 0])).round(2).tolist()
    [0.0, 0.5, -0.2, -0.1, 0.3, 1.0, 0.0, 0.0]
    """
    w, x, y, z = b.quat
    yaw = (2 * np.arctan2(z, w)) % np.pi  # a quarter-turn symmetric block: yaw mod pi is enough
    return np.array([SHAPES.index(b.shape), *b.pos, 0.0 if b.shape == "horizontal_rectangle" else yaw, *b.rgb])


def diagnose(cfg: PlanConfig) -> dict:
    """Which part is to blame when a tower fails: perception, physics or sampling?

    Each goal is rebuilt bottom-up from its *true* blocks.  At every step, with the true blocks
    below already in place, we score (a) the true action (the next block dropped exactly at its
    goal pose) with and without f_physics, and (b) CEM's best action.  Then:
    - perception: without physics, the true action's o is not nearest to its own goal object;
    - physics: it is without physics but not with it (f_physics moves a block that is at rest);
    - sampling: CEM's best cost is above the true action's (the search missed a better action);
    - model: CEM found a lower cost than the true action's, but that action builds the wrong
      block (checked in MuJoCo with the metric of ``score_build`` on that block).
    """
    model = load_model(cfg.checkpoint, cfg.device)
    torch.set_num_threads(cfg.threads)
    with_phys, no_phys = (Learned(model, p, cfg.device, cfg.batch, cfg.fast_physics) for p in (True, False))
    renderer, lo_hi, rows = ActionRenderer(cfg.fast_render), action_ranges(cfg), []
    for set_dir in data.goal_sets(cfg.goals):
        for j, goal in enumerate(data.load_goals(set_dir)[: cfg.limit or None]):
            rng, blocks = np.random.default_rng([cfg.seed, j]), goal["blocks"]
            img, masks = goal_views(goal, cfg)
            O_goal = with_phys.percept(to_segments(img, masks)[None])[0]  # (N, D)
            world = scene_world(len(blocks), False)
            order = list(np.argsort([b.pos[2] for b in blocks], kind="stable"))  # bottom up
            for t, k in enumerate(order):
                placed, left = [blocks[i] for i in order[:t]], [i for i in order[t:]]
                S_curr = torch.zeros(0, 3, data.IMG, data.IMG)
                if placed:
                    world.reset(placed)
                    S_curr = to_segments(world.render(), world.masks())  # (n, 3, 64, 64)
                O_curr = with_phys.percept(S_curr[None])[0]  # (n, D)

                def cost(a, learned):  # Algorithm 1, lines 6-12, for actions a (M, 8)
                    seg, mask = renderer(a)
                    o_m = learned.percept(to_segments(seg, mask[:, None])[:, 0][:, None])  # (M, 1, D)
                    o_bar = learned.physics_new(torch.cat([o_m, O_curr[None].expand(len(a), -1, -1)], 1))  # (M, D)
                    d, g = torch.cdist(o_bar[None], O_goal[left][None])[0].min(1)
                    return d.numpy(), np.array(left)[g.numpy()]

                a_true = true_action(blocks[k])[None]
                d_true, g_true = cost(a_true, with_phys)
                _, g_true_np = cost(a_true, no_phys)
                best = cem(lambda a: cost(a, with_phys)[0], ActionDist(*lo_hi, floor=cfg.shape_floor), rng,
                           cfg.iters, cfg.samples, cfg.elite_frac)
                built = drop(world, placed, action_block(best["x"]), cfg.settle_steps)[-1]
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


def run(cfg: PlanConfig, method: str | None = None, quiet: bool = False, summary_name: str = "summary.json") -> dict:
    """Build every goal under ``cfg.goals`` with one method.  Returns the summary."""
    check_config(cfg)
    method = check_method(method or cfg.method)
    out = Path(cfg.out or f"runs/plan/{method}")
    if cfg.random_goals > 0:
        rng = np.random.default_rng([cfg.seed, 7])
        made = []
        for i in range(cfg.random_goals):
            g = random_goal(rng, int(rng.integers(2, 7)))
            made.append({**g, "id": i})
        cfg = PlanConfig(**{**asdict(cfg), "goals": str(save_goal_set(made, out / "random_goals")), "random_goals": 0})
        print(f"made {len(made)} random goals in {cfg.goals}")
    sets = data.goal_sets(cfg.goals)
    action_ranges(cfg)
    torch.set_num_threads(cfg.threads)
    learned = make_learned(method, cfg)
    renderer = ActionRenderer(cfg.fast_render) if method not in ORACLES else None
    goals = {s: data.load_goals(s)[: cfg.limit or None] for s in sets}
    total = sum(len(g["blocks"]) for gs in goals.values() for g in gs)
    prog = data.Progress(total, unit="actions", every=5.0, name="plan")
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


def table(cfg: PlanConfig, path: str = "results/table1.md") -> str:
    """Table 1: every method of --table-methods over the tower sets; one markdown row."""
    methods = [check_method(m.strip()) for m in cfg.table_methods.split(",") if m.strip()]
    all_sets = data.goal_sets(cfg.goals)
    if cfg.table_sets:
        names = [s.strip() for s in cfg.table_sets.split(",") if s.strip()]
        sets = [s for s in all_sets if s.name in names]
        if len(sets) != len(names):
            raise UserError(f"--table-sets {cfg.table_sets}: not all found under {cfg.goals} "
                            f"(there: {', '.join(s.name for s in all_sets)})")
    else:
        sets = [s for s in all_sets if not s.name.startswith("air-")] or all_sets
    cells, per_set = {}, {}
    for m in methods:
        acc = []
        for s in sets:
            summ = run(PlanConfig(**{**asdict(cfg), "goals": str(s), "out": f"{cfg.out or 'runs/plan'}/{m}"}), m,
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
# Figures (Figs. 6, 7 and 9), numpy only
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
        O_goal = ep.percept(ep.S_goal()[None])[0]
        cost = lambda a: torch.cdist(ep.physics_new(ep.percept(ep.observe(a)[:, None])), O_goal).min(1)[0].numpy()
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
        A, d = step["samples"][:n0], step["d_all"][:n0]
        seg, mask = renderer.segment(action_block(step["action"]))
        pred = predicted_outcome(learned, seg, mask, step["S_curr"])
        ep.world.reset(ep.placed)
        a = step["action"]
        rows.append([heatmap(A[:, A_X], A[:, A_Z], -d, (lo[0], hi[0]), (lo[2], hi[2]), mark=a[[A_X, A_Z]]),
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
            seg, mask = renderer(a)
            S = torch.cat([to_segments(seg, mask[:, None]), S_curr[None].expand(len(a), -1, -1, -1, -1)], 1)
            I_hat = torch.cat([model.render(model.physics(model.percept(S[i:i + 50]), None), None)[0]
                               for i in range(0, len(S), 50)])  # (M, 3, 64, 64)
            lit = I_hat.amax(1) > 0.15  # (M, 64, 64): not sky
            top = torch.where(lit.any(2), torch.arange(64).expand(len(a), 64), 64).amin(1)  # first lit row from the top
            return top.numpy().astype(float)  # lower row index = taller

        best = cem(cost, ActionDist(lo, hi, floor=cfg.shape_floor), rng, iters, samples, cfg.elite_frac)["x"]
        seg, mask = renderer.segment(action_block(best))
        pred = predicted_outcome(learned, seg, mask, S_curr)
        placed = drop(world, placed, action_block(best), cfg.settle_steps)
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
            seg, mask = renderer(a[:, j])
            o = model.percept(to_segments(seg, mask[:, None]))  # (M, 1, D)
            O_prev = model.physics(torch.cat([o, O_prev], 1), None)  # the new block first
        return (O_prev[:, 0] - o_goal).norm(dim=1).numpy()

    dist = ActionDist(lo, hi, k=k, floor=cfg.shape_floor)
    best = cem(cost, dist, rng, cfg.iters, max(cfg.samples // 2, 20), cfg.elite_frac)["x"]  # (k, 8)
    world, placed = scene_world(k, cfg.shadows), []
    row = [np.where(mask_g[..., None], seg_g, 0).astype(np.uint8)]
    for j in range(k):
        placed = drop(world, placed, action_block(best[j]), cfg.settle_steps)
        world.reset(placed)
        row.append(world.render())
    err = block_error(target, placed[-1])
    row[-1] = frame(row[-1], err < cfg.threshold and placed[-1].shape == target.shape)
    return data.image_grid([row])


def figures(cfg: PlanConfig) -> None:
    sets = {s.name: s for s in data.goal_sets(cfg.figure_goals)}
    if "pyramid" not in sets or "air-cube" not in sets:
        raise UserError(f"--figures needs the pyramid and air-cube sets under --figure-goals {cfg.figure_goals}")
    torch.set_num_threads(cfg.threads)
    model = load_model(cfg.checkpoint, cfg.device)
    learned = Learned(model, True, cfg.device, cfg.batch, cfg.fast_physics)
    renderer = ActionRenderer(cfg.fast_render)
    goal = data.load_goals(sets["pyramid"])[0]
    out = Path("results")
    jobs = [("fig7_heatmaps.png", lambda: figure_heatmaps(cfg, model, goal, renderer)),
            ("fig6_trajectory.png", lambda: figure_trajectory(cfg, learned, goal, renderer)),
            ("fig9a_tallest.png", lambda: figure_tallest(cfg, learned, renderer)),
            ("fig9b_stabilise.png", lambda: figure_stabilise(cfg, learned, renderer, sets["air-cube"]))]
    for name, fn in jobs:
        t = time.time()
        img = fn()
        data.write_png(out / name, img.repeat(2, 0).repeat(2, 1))
        print(f"wrote {out / name} ({time.time() - t:.0f}s)", flush=True)
    renderer.close()


# ----------------------------------------------------------------------------------------------
def main(argv=None):
    cfg = data.cli(PlanConfig, PRESETS, argv, description=__doc__.split("\n")[0])
    check_config(cfg)
    if cfg.figures:
        figures(cfg)
    elif cfg.diagnose:
        diagnose(cfg)
    elif cfg.table:
        table(cfg, cfg.table_out)
    else:
        run(cfg)


if __name__ == "__main__":
    data.main_guard(main)
