"""sawyer_sim.py -- a simulated Sawyer arm builds the goal towers from camera images (O2P2,
Janner et al. ICLR 2019, Section 3.4 "Transfer to Robotic Arm" and appendix "Sawyer results").

    python -m experiments.sawyer_eval          # 25 goals, last line `sawyer built n/25`

The file reads as Section 3.4: first the method, then, under its own banner, the simulated arm
that stands in for the robot.  The evaluation, its ablations, the segmentation's count probe and
the pick-and-place check with true actions are experiments/sawyer_eval.py.

The method, in the paper's three parts:

1. Segmentation of a camera image (``segment``), the paper's four steps:
   1. a colour filter: pixels whose HSV saturation and value exceed ``sat_min`` / ``val_min``
      (the blocks' colours have S, V >= 0.5; floor and arm are grey);
   2. connected components "of sufficient size" (``components``: 4-neighbours whose chromaticity
      r, g, b / (r + g + b) differs by less than ``chroma_tol``, kept if >= ``min_pixels``).
      Ours do not link across colour edges (``--edge-aware``), so the 1-2 blended pixels of the 2x
      downsample do not chain two touching blocks into one; a component with no interior pixel
      (the blended rim along a block's edge) joins the one it borders most (``--absorb-thin``).
      Beyond the paper, the blocks' known shapes: a strip under ``--face-w`` columns beside a block,
      of near chromaticity, is its side face in shade and joins it; experiments/sawyer_eval.py cuts
      segments where the block layers meet (``--layer-cut``, the known block height, by ``refine``).
      Last, each mask grows by one pixel (``--grow``; not in the paper's list), only into pixels
      that are a blend of it (``--blend``): our training masks (``data.visible_masks``) count the
      blended rim that the colour filter drops;
   3. every pixel of a segment replaced by the segment's mean colour (``--mean-fill``);
   4. each mask replaced by its nearest neighbour in pixel MSE among the masks of our rendered
      training set (``MaskIndex``, ``--nn-masks``).
2. The embedder, o_m = f_embedder(a_m) (``Embedder``), which replaces lines 6-8 of Algorithm 1: a
   two-layer MLP (features of the action -> 512 -> D), fitted by mean squared error (Adam) to what
   f_percept says about the segment of a block held by the gripper, at 100 poses for each of
   ``embed_blocks`` blocks (``held_views``); the input is the action read off the gripper's pose.
3. The cost of a sample (``pixel_terms``, as ``plan.algorithm1``'s ``extra_cost`` hook):

       d_m = ||o_goal - o_bar||_2 + c * (w_obs * L2(f_render(o_bar), s_goal) + w_move * L2(f_render(o_m), f_render(o_bar)))

   with L2 the mean squared pixel error, s_goal the observed segment of the nearest goal object
   and c the mean distance between the goal's object vectors: the paper's "pixelwise L2 distance
   between the observed and rendered object segments and between the rendered object segments
   before and after use of the physics module".

The ablations are SawyerConfig's switches (so flags of experiments/sawyer_eval.py):
``--no-embedder`` observes sampled actions as plan.py does (rendered in the training world),
``--no-extra-terms``, ``--no-nn-masks``, ``--no-mean-fill``, ``--no-edge-aware``,
``--no-absorb-thin``, ``--no-grow``, ``--face-w 0``, ``--blend 0``; ``--oracle-masks`` (not the
paper, an upper bound) puts MuJoCo's true visible masks in place of segmentation steps 1-2.

The robot.  Its closest honest stand-in: a 7-joint arm with a parallel gripper in MuJoCo
(``SawyerWorld``) that really picks each action's block (cubes and rectangles: a pyramid has no two
parallel faces for the fingers), holds it by friction and places it; its camera's images differ
from the training renders (``Look``: shadows, shiny materials, noise, the arm in view, a pose 0.14 off).

Letters in shape comments: M action samples, N goal objects, D object size, A = 8 numbers per action
(columns observe.A_SHAPE, A_XYZ, A_YAW, A_RGB).
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

import data
import util
import mujoco  # after data: data sets MUJOCO_GL
import plan  # Algorithm 1, CEM, the metric, the learned model's calls
from data import SHAPES, Block, World
from util import UserError
from perceive import images
from observe import A_RGB, A_SHAPE, A_XYZ, A_YAW  # the columns of an action (shape id, x, y, z, yaw, r, g, b)
from observe import SegmentRenderer  # line 6 in the training world (--no-embedder)

WORKSPACE = dict(x=(-1.75, 1.75), y=(-0.5, 0.0), z=(-0.1, 2.5), yaw=(0.0, np.pi))  # where actions may put blocks
PICKABLE = ("cube", "horizontal_rectangle")  # what the parallel gripper holds


# ==============================================================================================
# ALGO LOGIC: Section 3.4, the method
# ==============================================================================================
# ----------------------------------------------------------------------------------------------
# 1. Segmentation of camera images: colour filter, components, mean colour, nearest mask
# ----------------------------------------------------------------------------------------------
@dataclass
class SegConfig:
    """The segmentation's thresholds (steps 1-2) and switches (steps 2-4; ``Builder`` sets them from SawyerConfig)."""
    sat_min: float = 0.22  # step 1: HSV saturation above this ...
    val_min: float = 0.25  # ... and value above this
    chroma_tol: float = 0.08  # step 2: neighbours whose chromaticity differs by less link
    min_pixels: int = 20  # step 2: components "of sufficient size"
    mean_fill: bool = True  # step 3
    nn_masks: bool = True  # step 4
    edge_aware: bool = True  # step 2: pixels on a colour edge do not link (False: every similar neighbour links)
    edge_tol: float = 0.05  # a pixel is on a colour edge when its opposite neighbours' chromaticity differs by more
    merge_tol: float = 0.04  # then touching components whose mean chromaticities differ by less link (edge_aware only)
    absorb_thin: bool = True  # then components with no interior pixel (a 1-2 pixel rim) join the neighbour they border most
    grow: bool = True  # then each mask grows by one pixel (4-neighbours), as data.visible_masks' rims
    face_w: int = 8  # beyond the paper (0: off): a strip this narrow beside a block, of near chromaticity, joins it (``merge_similar``)
    blend: float = 0.06  # beyond the paper (0: off): grow only into pixels more than this blend of the mask (``grow``'s img)


def colour_filter(img: np.ndarray, sat_min: float = 0.22, val_min: float = 0.25) -> np.ndarray:
    """Pixels coloured like a block: HSV saturation (max - min) / max > sat_min and value
    max > val_min (the defaults are SegConfig's, what ``segment`` runs).  img uint8 (H, W, 3) -> bool (H, W).

    >>> colour_filter(np.array([[[200, 40, 40], [180, 180, 175], [20, 5, 5]]], np.uint8)).tolist()
    [[True, False, False]]
    """
    x = img.astype(np.float32) / 255
    mx, mn = x.max(-1), x.min(-1)
    return ((mx - mn) / np.maximum(mx, 1e-6) > sat_min) & (mx > val_min)


def colour_edges(chroma: np.ndarray, keep: np.ndarray, edge_tol: float) -> np.ndarray:
    """Kept pixels on a colour edge: the chromaticity of their two kept neighbours on opposite
    sides (left and right, or above and below) differs by more than ``edge_tol`` in some channel.
    A 1-2 pixel blend between two blocks is such an edge even where each step along it is small.
    chroma (H, W, 3), keep (H, W) -> bool (H, W).

    >>> c = np.zeros((1, 5, 3)); c[0, :, 0] = [0.6, 0.6, 0.5, 0.4, 0.4]
    >>> colour_edges(c, np.ones((1, 5), bool), 0.15).astype(int).tolist()
    [[0, 0, 1, 0, 0]]
    """
    e = np.zeros(keep.shape, bool)
    e[:, 1:-1] = keep[:, :-2] & keep[:, 2:] & (np.abs(chroma[:, :-2] - chroma[:, 2:]).max(-1) > edge_tol)
    e[1:-1] |= keep[:-2] & keep[2:] & (np.abs(chroma[:-2] - chroma[2:]).max(-1) > edge_tol)
    return e & keep


def _link(right: np.ndarray, down: np.ndarray) -> np.ndarray:
    """Connected components of a 4-neighbour graph: right (H, W-1) links (r, c)-(r, c+1), down
    (H-1, W) links (r, c)-(r+1, c).  Returns each pixel's label, the smallest flat index of its
    component, (H, W) (label propagation until nothing changes)."""
    H, W = right.shape[0], right.shape[1] + 1
    lab = np.arange(H * W).reshape(H, W)
    while True:
        old = lab.copy()
        pair = np.where(right, np.minimum(lab[:, :-1], lab[:, 1:]), H * W)  # (H, W-1)
        lab[:, :-1], lab[:, 1:] = np.minimum(lab[:, :-1], pair), np.minimum(lab[:, 1:], pair)
        pair = np.where(down, np.minimum(lab[:-1], lab[1:]), H * W)  # (H-1, W)
        lab[:-1], lab[1:] = np.minimum(lab[:-1], pair), np.minimum(lab[1:], pair)
        if (lab == old).all():
            return lab


def merge_similar(idx: np.ndarray, chroma: np.ndarray, merge_tol: float, face_w: int = 0, face_tol: float = 0.09) -> np.ndarray:
    """Link touching components whose mean chromaticities differ by less than ``merge_tol`` (max
    over channels), closest pair first, means recomputed after each link: the faces of one block
    that an edge line cut apart.  Means of whole components cannot chain along a blend as pixels
    do.  ``face_w`` > 0 (beyond the paper: blocks are boxes) also links, within ``face_tol``, a
    component under ``face_w`` columns wide beside a wider one (left or right, within its rows
    +-2): that block's side face in shade.  idx (H, W) component of each pixel (-1: none) -> idx
    with merged components relabelled 0..K'-1.

    >>> idx = np.full((6, 13), -1); idx[:, :10] = 0; idx[1:5, 10:12] = 1; c = np.full((6, 13, 3), 1 / 3)
    >>> c[1:5, 10:12, 0] += 0.07    # a narrow strip, chromaticity 0.07 from the block beside it
    >>> [np.unique(merge_similar(idx, c, 0.04, w)).tolist() for w in (0, 8)]
    [[-1, 0, 1], [-1, 0]]
    """
    idx = idx.copy()
    while True:
        K = idx.max() + 1
        if K < 2:
            return idx
        on = idx >= 0
        means = np.zeros((K, 3))
        np.add.at(means, idx[on], chroma[on])
        means /= np.maximum(np.bincount(idx[on], minlength=K), 1)[:, None]  # (K, 3)
        a = np.concatenate([idx[:, :-1].ravel(), idx[:-1].ravel()])
        b = np.concatenate([idx[:, 1:].ravel(), idx[1:].ravel()])
        touch = (a >= 0) & (b >= 0) & (a != b)
        if not touch.any():
            return idx
        pairs = np.unique(np.sort(np.stack([a[touch], b[touch]], 1), 1), axis=0)  # (P, 2) touching components
        d = np.abs(means[pairs[:, 0]] - means[pairs[:, 1]]).max(1)
        ok = d < merge_tol
        if face_w:
            R, C = [np.flatnonzero((idx == k).any(1)) for k in range(K)], [np.flatnonzero((idx == k).any(0)) for k in range(K)]
            h = {tuple(sorted(q)) for q in zip(idx[:, :-1].ravel().tolist(), idx[:, 1:].ravel().tolist())}  # left-right pairs
            face = lambda k, j: np.ptp(C[k]) < face_w <= np.ptp(C[j]) + 1 and R[j].min() - 2 <= R[k].min() and R[k].max() <= R[j].max() + 2
            ok |= (d < face_tol) & np.array([(i, j) in h and (face(i, j) or face(j, i)) for i, j in pairs.tolist()])
        if not ok.any():
            return idx
        i, j = pairs[np.where(ok, d, np.inf).argmin()]
        idx[idx == j] = i
        idx[idx > j] -= 1


def absorb_thin(idx: np.ndarray) -> np.ndarray:
    """Components with no interior pixel (none whose 4 neighbours are all in it: a line 1-2 pixels
    wide, such as the blended rim along a block's edge) join the touching component they share the
    most border with, or are dropped if none touches.  idx (H, W) component of each pixel (-1: none)
    -> idx relabelled 0..K'-1.

    >>> idx = np.full((5, 6), -1); idx[:, :4] = 0; idx[:, 4] = 1   # a 5 x 4 block and a 1-pixel rim
    >>> absorb_thin(idx)[:, 4].tolist()
    [0, 0, 0, 0, 0]
    """
    idx = idx.copy()
    pad = np.pad(idx, 1, constant_values=-1)
    nbrs = [pad[1 + dy:1 + dy + idx.shape[0], 1 + dx:1 + dx + idx.shape[1]] for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0))]
    interior = (idx >= 0) & np.logical_and.reduce([n == idx for n in nbrs])  # (H, W)
    for k in range(idx.max() + 1):
        m = idx == k
        if not m.any() or interior[m].any():
            continue
        border = np.concatenate([n[m] for n in nbrs])
        border = border[(border >= 0) & (border != k)]
        idx[m] = np.bincount(border).argmax() if len(border) else -1
    ids = np.unique(idx[idx >= 0])
    return np.where(idx >= 0, np.searchsorted(ids, idx), -1)


def components(img: np.ndarray, keep: np.ndarray, chroma_tol: float = 0.08, min_pixels: int = 20,
               edge_aware: bool = True, edge_tol: float = 0.05, merge_tol: float = 0.04,
               absorb: bool = True, face_w: int = 0, face_tol: float = 0.09) -> np.ndarray:
    """Connected components of ``keep`` (4-neighbours), two neighbours linked when their
    chromaticity rgb / (r + g + b) differs by less than ``chroma_tol`` (max over channels).
    With ``edge_aware``, pixels on a colour edge (``colour_edges``) do not link; afterwards each
    joins the neighbouring component whose mean chromaticity is nearest (repeated until the edge
    bands are filled; edge pixels with no component beside them link among themselves), then
    ``merge_similar``.  With ``absorb``, components with no interior pixel then join a neighbour
    (``absorb_thin``); with ``face_w``, side faces join their blocks (``merge_similar``).
    Components of at least ``min_pixels`` pixels, largest first, as bool (K, H, W).

    >>> img = np.zeros((4, 6, 3), np.uint8); img[:, :3] = (200, 30, 30); img[:, 3:] = (30, 30, 200)
    >>> components(img, np.ones((4, 6), bool), min_pixels=4).sum((1, 2)).tolist()
    [12, 12]
    """
    x = img.astype(np.float32)
    chroma = x / np.maximum(x.sum(-1, keepdims=True), 1.0)  # (H, W, 3)
    H, W = keep.shape
    edge = colour_edges(chroma, keep, edge_tol) if edge_aware else np.zeros_like(keep)
    core = keep & ~edge
    near = lambda a, b: np.abs(a - b).max(-1) < chroma_tol
    lab = _link(core[:, :-1] & core[:, 1:] & near(chroma[:, :-1], chroma[:, 1:]),
                core[:-1] & core[1:] & near(chroma[:-1], chroma[1:]))
    idx = np.full((H, W), -1)
    ids, idx[core] = np.unique(lab[core], return_inverse=True)
    if edge.any():
        K = len(ids)
        means = np.zeros((K, 3))
        np.add.at(means, idx[core], chroma[core])
        means /= np.maximum(np.bincount(idx[core], minlength=K), 1)[:, None]  # (K, 3) mean chromaticity of each core
        pending = edge.copy()
        while pending.any():
            pad = np.pad(idx, 1, constant_values=-1)
            best, best_d = np.full((H, W), -1), np.full((H, W), np.inf)
            for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
                nb = pad[1 + dy:1 + dy + H, 1 + dx:1 + dx + W]  # (H, W) the neighbour's component
                d = np.where(nb >= 0, np.abs(chroma - means[np.maximum(nb, 0)]).max(-1), np.inf)
                better = d < best_d
                best[better], best_d[better] = nb[better], d[better]
            take = pending & (best >= 0)
            if not take.any():
                break
            idx[take] = best[take]
            pending &= ~take
        if pending.any():  # edge pixels with no component beside them: linked among themselves
            lab = _link(pending[:, :-1] & pending[:, 1:] & near(chroma[:, :-1], chroma[:, 1:]),
                        pending[:-1] & pending[1:] & near(chroma[:-1], chroma[1:]))
            idx[pending] = K + np.unique(lab[pending], return_inverse=True)[1]
        idx = merge_similar(idx, chroma, merge_tol)
    if absorb:
        idx = absorb_thin(idx)
    if face_w:  # side faces (beyond the paper), after the rims have joined their blocks
        idx = merge_similar(idx, chroma, 0.0, face_w, face_tol)
    counts = np.bincount(idx[keep & (idx >= 0)], minlength=1) if keep.any() else np.zeros(0, int)
    order = [k for k in np.argsort(-counts, kind="stable") if counts[k] >= min_pixels]
    return np.stack([idx == k for k in order]) if order else np.zeros((0, H, W), bool)


def grow(masks: np.ndarray, img: np.ndarray | None = None, alpha_min: float = 0.06) -> np.ndarray:
    """Each mask (K, H, W) grown by one pixel to its 4 neighbours (masks may then overlap): the
    training masks' rule (``data.visible_masks``) counts the blended rim that the colour filter
    drops.  With ``img`` (beyond the paper: the rim as a blend), neighbour p of mask pixel q joins
    if x_p = alpha x_q + (1 - alpha) x_r (r beyond p) with alpha = <x_p - x_r, x_q - x_r> / |x_q - x_r|^2
    > ``alpha_min`` (the 2x downsample's kernel [1, 3, 3, 1] / 8 leaves an edge pixel >= 1/8 block).

    >>> m = np.zeros((1, 3, 3), bool); m[0, 1, 1] = True
    >>> grow(m)[0].astype(int).tolist()
    [[0, 1, 0], [1, 1, 1], [0, 1, 0]]
    >>> img = np.zeros((1, 5, 3)); img[0, 2] = 200; img[0, 1] = 50   # 1/4 blended on the left, plain on the right
    >>> m = np.zeros((1, 1, 5), bool); m[0, 0, 2] = True
    >>> grow(m, img)[0].astype(int).tolist()
    [[0, 1, 1, 0, 0]]
    """
    p = np.pad(masks, ((0, 0), (1, 1), (1, 1)))
    if img is None:
        return masks | p[:, :-2, 1:-1] | p[:, 2:, 1:-1] | p[:, 1:-1, :-2] | p[:, 1:-1, 2:]
    (H, W), x, out = masks.shape[1:], np.pad(img.astype(np.float32), ((2, 2), (2, 2), (0, 0)), mode="edge"), masks.copy()
    at = lambda dy, dx: x[2 + dy:2 + dy + H, 2 + dx:2 + dx + W]  # (H, W, 3) the image at each pixel + (dy, dx)
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):  # q = p - d in the mask, r = p + d
        x_p, x_q, x_r = at(0, 0), at(-dy, -dx), at(dy, dx)
        alpha = ((x_p - x_r) * (x_q - x_r)).sum(-1) / np.maximum(((x_q - x_r) ** 2).sum(-1), 1.0)  # (H, W)
        out |= p[:, 1 - dy:1 - dy + H, 1 - dx:1 - dx + W] & (alpha > alpha_min)
    return out


class MaskIndex:
    """Nearest neighbour, in pixel MSE, among the masks of our rendered training set.

    For binary masks the pixel MSE is the Hamming distance / 4096.  The index holds every
    non-empty mask (M0 and M1) of a ``data.generate`` dataset, packed to bits, plus its 16 x 16
    block averages; a query takes the ``candidates`` nearest by those averages (one matrix
    product) and returns the exact-Hamming nearest among them.  Built once, cached as index.npz
    next to the shards."""

    def __init__(self, folder: str = "data/sawyer_masks_1200", n: int = 1200, candidates: int = 64, quiet: bool = False):
        folder = Path(folder)
        cache = folder / "index.npz"
        if not cache.exists():
            if not (folder / "config.json").exists() or json.loads((folder / "config.json").read_text()).get("n") != n:
                if not quiet:
                    print(f"mask index: generating {n} training pairs into {folder} (once)", flush=True)
                data.generate(data.DataConfig(n=n, out=str(folder), workers=1, shard=400, seed=0))
            d = data.load_dataset(folder)
            M = np.concatenate([d["M0"].reshape(-1, data.IMG, data.IMG), d["M1"].reshape(-1, data.IMG, data.IMG)])
            M = M[M.sum((1, 2)) > 0]
            M = np.unique(np.packbits(M.reshape(len(M), -1), axis=1), axis=0)  # (P, 512) distinct masks
            util.atomic_write(cache, lambda p: np.savez(open(p, "wb"), bits=M))
        self.bits = np.load(cache)["bits"]  # (P, 512) uint8
        full = np.unpackbits(self.bits, axis=1).reshape(-1, data.IMG, data.IMG)
        self.coarse = self._coarse(full)  # (P, 256)
        self.c2 = (self.coarse ** 2).sum(1)
        self.words = self.bits.view(np.uint64)  # (P, 64)
        self.candidates = candidates

    @staticmethod
    def _coarse(m: np.ndarray) -> np.ndarray:
        return m.reshape(len(m), 16, 4, 16, 4).mean((2, 4)).reshape(len(m), -1).astype(np.float32)

    def __len__(self):
        return len(self.bits)

    def nearest(self, masks: np.ndarray) -> np.ndarray:
        """bool (K, 64, 64) -> the nearest training mask of each, bool (K, 64, 64)."""
        if len(masks) == 0:
            return masks
        q = self._coarse(masks)
        d = self.c2[None] - 2 * q @ self.coarse.T  # (K, P) squared distance, up to a constant per row
        cand = np.argpartition(d, min(self.candidates, len(self) - 1), axis=1)[:, : self.candidates]  # (K, c)
        qw = np.packbits(masks.reshape(len(masks), -1), axis=1).view(np.uint64)  # (K, 64)
        ham = np.bitwise_count(self.words[cand] ^ qw[:, None]).sum(-1)  # (K, c)
        best = cand[np.arange(len(masks)), ham.argmin(1)]
        return np.unpackbits(self.bits[best], axis=1).reshape(-1, data.IMG, data.IMG).astype(bool)


def segment(img: np.ndarray, seg: SegConfig, index: MaskIndex | None,
            true_masks: np.ndarray | None = None, refine=None) -> tuple[np.ndarray, np.ndarray]:
    """A camera image -> its object segments as the model sees them: (segments uint8 (K, 64, 64, 3),
    masks bool (K, 64, 64)).  Steps 1-4 of the module docstring; ``seg.mean_fill`` and
    ``seg.nn_masks`` switch steps 3 and 4 (the ablations).  ``true_masks`` (N, 64, 64), the
    oracle (``--oracle-masks``, not the paper): MuJoCo's visible masks in place of steps 1-2.
    ``refine``: masks (K, 64, 64) -> masks (K', 64, 64), a hook after step 2 (``--layer-cut``)."""
    if true_masks is not None:
        masks = true_masks[np.argsort(-true_masks.sum((1, 2)), kind="stable")]  # largest first, as components
        masks = masks[masks.sum((1, 2)) >= seg.min_pixels]
    else:
        masks = components(img, colour_filter(img, seg.sat_min, seg.val_min), seg.chroma_tol, seg.min_pixels,
                           seg.edge_aware, seg.edge_tol, seg.merge_tol, seg.absorb_thin, seg.face_w)
    if refine is not None:
        masks = refine(masks)
    if not len(masks):
        return np.zeros((0, data.IMG, data.IMG, 3), np.uint8), masks
    colours = np.stack([img[m].mean(0) for m in masks])  # (K, 3) mean colour inside each raw segment
    if seg.grow and true_masks is None:
        masks = grow(masks, img if seg.blend > 0 else None, seg.blend)  # (K, 64, 64) one pixel wider, as the training masks
    if seg.nn_masks and index is not None:
        masks = index.nearest(masks)
    if seg.mean_fill:
        segs = (masks[..., None] * colours[:, None, None]).round().astype(np.uint8)
    else:
        segs = img[None] * masks[..., None]
    return segs, masks


# ----------------------------------------------------------------------------------------------
# 2. The embedder, o_m = f_embedder(a_m): Algorithm 1 lines 6-8 without rendering
# ----------------------------------------------------------------------------------------------
def features(a: np.ndarray) -> torch.Tensor:
    """Actions (M, 8) -> the embedder's input (M, 10): shape one-hot (cube, rectangle), x, y, z
    scaled to about [-1, 1], sin and cos of 4 yaw (a cube repeats every quarter turn; the
    rectangle's yaw is 0), rgb."""
    a = np.asarray(a, float).reshape(-1, 8)  # (M, A)
    lo = np.array([WORKSPACE[k][0] for k in "xyz"])
    hi = np.array([WORKSPACE[k][1] for k in "xyz"])
    xyz = 2 * (a[:, A_XYZ] - lo) / (hi - lo) - 1  # (M, 3)
    shape, yaw = a[:, [A_SHAPE]], a[:, [A_YAW]]  # (M, 1) each
    cube, rect = shape == SHAPES.index("cube"), shape == SHAPES.index("horizontal_rectangle")
    f = np.concatenate([cube, rect, xyz, np.sin(4 * yaw), np.cos(4 * yaw), a[:, A_RGB]], 1)  # (M, 10)
    return torch.as_tensor(f, dtype=torch.float32)


class Embedder(torch.nn.Module):
    """f_embedder: a two-layer MLP, action features (M, 10) -> o_m (M, D).  It predicts the
    targets standardised per dimension (``mean``, ``std`` of its training targets) and maps back:
    o_m = mean + std * MLP(features(a_m))."""

    def __init__(self, D: int, hidden: int = 512, mean=None, std=None):
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(10, hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, D))
        self.register_buffer("mean", torch.zeros(D) if mean is None else mean)
        self.register_buffer("std", torch.ones(D) if std is None else std)

    def forward(self, a: np.ndarray) -> torch.Tensor:
        return self.mean + self.std * self.net(features(a))


def held_views(n_blocks: int = 16, positions: int = 100, seed: int = 0, cache: str = "data/sawyer_embed",
               quiet: bool = False) -> dict:
    """Camera images of the gripper holding each of ``n_blocks`` blocks (half cubes, half
    rectangles, random colours) at ``positions`` random poses in the workspace, the arm posed by
    inverse kinematics.  Returns images uint8 (P, 64, 64, 3), the held block's true mask in the
    camera (P, 64, 64) (only to pick its segment) and the actions read off the gripper (P, 8).
    Cached: it does not depend on the model (the name's "m0": masks by data.visible_masks' rule)."""
    path = Path(cache) / f"held_{n_blocks}x{positions}_seed{seed}_m0.npz"
    if path.exists():
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    rng = np.random.default_rng([seed, 5])
    w = SawyerWorld(1)
    imgs, masks, acts = [], [], []
    prog = util.Progress(n_blocks * positions, unit="views", name="held views", every=10.0)
    for k in range(n_blocks):
        shape, rgb = PICKABLE[k % 2], data.random_rgb(rng)
        for j in range(positions):
            pos = np.array([rng.uniform(*WORKSPACE[c]) for c in "xyz"])
            yaw = rng.uniform(-np.pi / 4, np.pi / 4) if shape == "cube" else 0.0
            w.reset([Block(shape, pos, data.yaw_quat(yaw), rgb)])
            q = w.solve_ik(pos, yaw, q0=w.q_home)
            w.set_arm(q, data.HALF[shape][1])
            w.hold(0)
            p, R = w.tool()  # the gripper's true pose: where the block is
            w.set_block(0, Block(shape, p, data.yaw_quat(np.arctan2(-R[0, 1], R[1, 1])), rgb))
            mujoco.mj_forward(w.model, w.data)
            imgs.append(w.camera())
            masks.append(w.camera_masks()[0])
            acts.append([SHAPES.index(shape), *p, yaw % np.pi, *rgb])  # (A,): shape id, x, y, z, yaw, r, g, b
            prog.update(k * positions + j + 1)
    w.close()
    out = dict(images=np.stack(imgs), masks=np.stack(masks), actions=np.array(acts, float))
    util.atomic_write(path, lambda f: np.savez(open(f, "wb"), **out))
    return out


def embedder_targets(views: dict, learned, seg: SegConfig, index, oracle: bool = False) -> tuple[np.ndarray, torch.Tensor]:
    """What the perception module says about each held block: f_percept of the segment (steps
    1-4) that overlaps the block's true mask most.  Returns (actions (P', 8), o (P', D)) for the
    views where that segment covers the block with IoU > 0.3.  ``oracle``: the true mask in
    place of steps 1-2 (``--oracle-masks``).  The true mask only chooses the segment here;
    planning never sees it."""
    keep, S = [], []
    for i, (img, true) in enumerate(zip(views["images"], views["masks"])):
        segs, masks = segment(img, seg, index, true[None] if oracle else None)
        iou = (masks & true).sum((1, 2)) / np.maximum((masks | true).sum((1, 2)), 1)
        if iou.max(initial=0) > 0.3:
            keep.append(i)
            S.append(segs[int(iou.argmax())])
    o = learned.percept(images(np.stack(S))[:, None])[:, 0]  # (P', D)
    return views["actions"][keep], o


def train_embedder(actions: np.ndarray, o: torch.Tensor, steps: int = 3000, seed: int = 0,
                   quiet: bool = False) -> tuple[Embedder, list[float]]:
    """Fit f_embedder(a) to o by mean squared error with Adam (lr 1e-3, batch 128), for ``steps``.
    Returns the model and the loss every 100 steps (first = before training)."""
    torch.manual_seed(seed)
    Y = o.float()
    f = Embedder(o.shape[1], mean=Y.mean(0), std=Y.std(0).clamp_min(1e-3 * float(Y.std())))
    opt = torch.optim.Adam(f.net.parameters(), lr=1e-3)
    rng, X, losses, t0 = np.random.default_rng(seed), actions, [], time.time()
    with torch.no_grad():
        losses.append(float(((f(X) - Y) ** 2).mean()))
    for step in range(steps):
        idx = rng.integers(0, len(X), 128)
        loss = ((f(X[idx]) - Y[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if (step + 1) % 100 == 0:
            with torch.no_grad():
                losses.append(float(((f(X) - Y) ** 2).mean()))
    if not quiet:
        print(f"embedder: {len(X)} views, {step + 1} steps in {time.time() - t0:.0f}s, "
              f"mse {losses[0]:.4f} -> {losses[-1]:.4f} (mean |o|^2/D {float((Y ** 2).mean()):.4f})", flush=True)
    return f.eval(), losses


# ----------------------------------------------------------------------------------------------
# 3. Planning: Algorithm 1 with the embedder and the two pixel terms
# ----------------------------------------------------------------------------------------------
def pixel_terms(f_render, O_goal: torch.Tensor, S_goal: torch.Tensor, w_obs: float = 10.0, w_move: float = 10.0,
                frac: float = 0.25):
    """Sec. 3.4's two pixel terms as ``algorithm1``'s ``extra_cost`` hook: "a pixelwise L2 distance
    between the observed and rendered object segments and between the rendered object segments
    before and after use of the physics module",

        d_m += c * (w_obs * L2(f_render(o_bar), s_goal) + w_move * L2(f_render(o_m), f_render(o_bar)))

    with L2 the mean squared pixel error, s_goal the segment of the goal object nearest o_bar and c
    the mean distance between the goal's object vectors (so the weights do not depend on the
    model's scale).  The second term is large when f_physics moves the new block, e.g. when it
    is predicted to fall.  f_render costs ~8 ms a sample here (paper-size model, one thread), so it
    runs only for the best ``frac`` of each batch by d_m; the rest get the batch's largest term
    (they are far from being elites anyway).
    f_render: O (B, 1, D) -> (I_hat, ...); O_goal (N, D); S_goal (N, 3, 64, 64).

    A toy f_render that paints the first 3 numbers of o as a colour; w_move only, so the cost is
    c times the squared colour change (c = sqrt(2), the distance between the two goal vectors):

    >>> f = lambda O: (O[:, 0, :3, None, None].expand(-1, 3, 64, 64),)
    >>> cost = pixel_terms(f, torch.eye(4)[:2], torch.zeros(2, 3, 64, 64), w_obs=0.0, w_move=3.0, frac=1.0)
    >>> o_m, o_bar = torch.zeros(2, 4), torch.tensor([[0.0, 0, 0, 0], [1, 0, 0, 0]])
    >>> [round(x, 3) for x in cost(None, o_m, o_bar, np.array([0, 0])).tolist()]   # 3 * sqrt(2) * 1/3
    [0.0, 1.414]

    The per-goal search scores each batch twice: a second call with the same ``o_bar`` renders only
    what the first did not (test: test_pixel_terms_render_each_sample_once_per_batch).
    """
    c = plan.goal_scale(O_goal)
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


class CubeRectDist:
    """CEM's distribution over actions, as plan.ActionDist, restricted to the shapes the arm can pick."""

    def __init__(self, dist):
        self.dist = dist
        self.dist.probs[:, SHAPES.index("tetrahedron")] = 0
        self.dist.probs /= self.dist.probs.sum(1, keepdims=True)

    def sample(self, rng, m):
        return self.dist.sample(rng, m)

    def fit(self, elite):
        return CubeRectDist(self.dist.fit(elite))


def action_bounds() -> tuple[np.ndarray, np.ndarray]:
    return plan.action_ranges(tuple(zip(WORKSPACE["x"], WORKSPACE["y"], WORKSPACE["z"])))  # WORKSPACE's box, yaw, rgb


@dataclass
class SawyerConfig:
    """The Sec. 3.4 method's settings (``Builder``); experiments/sawyer_eval.py adds the goals and outputs."""
    checkpoint: str = "results/o2p2_medium.pt"
    "trained O2P2 weights (train.load_model)"
    embedder: bool = True
    "the embedder replaces Algorithm 1 lines 6-8 (else: render each sample in the training world, as plan.py)"
    extra_terms: bool = True
    "add the pixel L2 terms (observed vs rendered segment, rendered before vs after physics) to the cost"
    nn_masks: bool = True
    "segmentation step 4: replace each mask by its nearest training mask"
    mean_fill: bool = True
    "segmentation step 3: fill each segment with its mean colour"
    edge_aware: bool = True
    "segmentation step 2: pixels on a colour edge do not link (off: neighbours link across the blended pixels between blocks)"
    absorb_thin: bool = True
    "segmentation step 2: a component with no interior pixel (a 1-2 pixel rim along a block's edge) joins the neighbour it borders most"
    grow: bool = True
    "segmentation step 2, last: each mask grows by one pixel, as the training masks count the blended rim (not in the paper's list)"
    face_w: int = 8
    "beyond the paper (0: off): joins a strip at most this many columns wide to the block beside it, if of near chromaticity (a side face in shade)"
    blend: float = 0.06
    "beyond the paper (0: off, every neighbour): a mask grows only into pixels more than this blend of it and the pixel beyond"
    oracle_masks: bool = False
    "not the paper, an upper bound: MuJoCo's true visible masks in place of segmentation steps 1-2 (steps 3-4 still run)"
    w_obs: float = 10.0
    "weight of L2(f_render(o_bar), s_goal) (mean squared pixel error of [0, 1] pixels, times the mean distance between goal objects)"
    w_move: float = 10.0
    "weight of L2(f_render(o_m), f_render(o_bar)) (same units)"
    extra_frac: float = 0.25
    "the pixel terms are rendered for this best fraction (by object distance) of each CEM batch; the rest get the batch's largest value"
    search: str = "cem"
    "lines 4-5: cem (the paper's) or per-goal (one CEM per goal object left), as plan.py's --search"
    order: str = "greedy"
    "line 14, as plan.py's --order: greedy (the paper's) or bottom-up (reads the goal segments' masks)"
    iters: int = 3
    "CEM iterations per action (paper 5)"
    samples: int = 200
    "CEM samples per iteration (paper 1000)"
    elite_frac: float = 0.1
    "CEM elite fraction (paper 0.1)"
    embed_blocks: int = 10
    "blocks in the embedder's data (half cubes, half rectangles)"
    embed_positions: int = 100
    "poses per block (the paper: 100)"
    embed_steps: int = 12000
    "Adam steps (batch 128) of the embedder (about 25 s; 3,000 and 40,000 built fewer goals: results/NOTES.md)"
    mask_pairs: int = 1200
    "training pairs whose masks the nearest-neighbour step searches (generated once into data/sawyer_masks_N)"
    threshold: float = 0.2
    "a build succeeds when every shape matches and the largest matched error is below this"
    threads: int = 1
    "torch CPU threads"
    seed: int = 0
    "goal j is planned with numpy Generator([seed, j])"


class Builder:
    """Everything one evaluation shares: the model, the arm's world, the mask index, the embedder."""

    def __init__(self, cfg: SawyerConfig, quiet: bool = False):
        import train  # the loader only; train.py does not import this file
        self.cfg = cfg
        torch.set_num_threads(cfg.threads)
        self.model = train.load_model(cfg.checkpoint)
        self.learned = plan.Learned(self.model, physics=True)
        self.world = SawyerWorld(6)
        self.seg = SegConfig(mean_fill=cfg.mean_fill, nn_masks=cfg.nn_masks, edge_aware=cfg.edge_aware,
                             absorb_thin=cfg.absorb_thin, grow=cfg.grow, blend=cfg.blend, face_w=cfg.face_w)
        self.index = MaskIndex(f"data/sawyer_masks_{cfg.mask_pairs}", cfg.mask_pairs, quiet=quiet) if cfg.nn_masks else None
        self.embedder, self.embed_loss = None, []
        if cfg.embedder:
            views = held_views(cfg.embed_blocks, cfg.embed_positions)
            acts, o = embedder_targets(views, self.learned, self.seg, self.index, cfg.oracle_masks)
            self.embedder, self.embed_loss = train_embedder(acts, o, cfg.embed_steps, quiet=quiet)
        self.renderer = None if cfg.embedder else SegmentRenderer()  # --no-embedder: line 6 as in plan.py

    def embed(self, a: np.ndarray) -> torch.Tensor:
        """Lines 6-8 by the embedder: actions (M, 8) -> o_m (M, 1, D), as algorithm1's ``embed``."""
        return self.embedder(a)[:, None]

    def camera_segments(self, refine=None) -> tuple[torch.Tensor, np.ndarray]:
        """The real camera image, segmented (steps 1-4): the model's input (K, 3, 64, 64) and the
        masks (K, 64, 64).  ``refine``: ``segment``'s hook."""
        img, oracle = self.world.camera(), self.cfg.oracle_masks
        segs, masks = segment(img, self.seg, self.index, self.world.camera_masks() if oracle else None, refine)
        return (images(segs) if len(segs) else torch.zeros(0, 3, data.IMG, data.IMG)), masks

    def observe_camera(self) -> torch.Tensor:
        """Line 3: the placed blocks as the camera sees them, segmented, (K, 3, 64, 64)."""
        return self.camera_segments()[0]

    @torch.no_grad()
    def build(self, goal: dict, rng: np.random.Generator, record: bool = False) -> dict:
        """Show the goal to the camera, then plan and build it with the arm.  Returns a record."""
        cfg, w = self.cfg, self.world
        for bad in [b.shape for b in goal["blocks"] if b.shape not in PICKABLE][:1]:
            raise UserError(f"goal {goal['id']} has a {bad}: the arm picks only {' and '.join(PICKABLE)}")
        w.reset(goal["blocks"])
        goal_img = w.camera()
        S_goal, goal_masks = self.camera_segments()  # (N, 3, 64, 64), (N, 64, 64)
        w.reset([])
        w.recording = [] if record else None
        plan_s, t_exec = [0.0], [0.0]
        O_goal = self.learned.percept(S_goal[None])[0] if len(S_goal) else None

        extra_cost = None  # Sec. 3.4's two pixel terms
        if cfg.extra_terms and O_goal is not None:
            extra_cost = pixel_terms(lambda O: self.model.render(O, None), O_goal, S_goal, cfg.w_obs, cfg.w_move,
                                     cfg.extra_frac)

        def search(cost_fn):
            t = time.perf_counter()
            r = plan.search_actions(cfg.search, cost_fn, cost_fn.R, CubeRectDist(plan.ActionDist(*action_bounds())), rng,
                                    cfg.iters, cfg.samples, cfg.elite_frac)
            plan_s[0] += time.perf_counter() - t
            return r

        def execute(a):
            t = time.perf_counter()
            w.pick_and_place(a)
            t_exec[0] += time.perf_counter() - t

        t0 = time.perf_counter()
        steps = []
        if len(S_goal):
            steps = plan.algorithm1(S_goal, self.learned.percept, self.learned.physics_new, self.renderer,
                                    self.observe_camera, execute, search,
                                    embed=self.embed if cfg.embedder else None, extra_cost=extra_cost,
                                    order=plan.line14_order(cfg.order, goal_masks))  # --order: line 14
        built = w.blocks()
        s = plan.score_build(goal["blocks"], built, cfg.threshold)
        frames = w.recording or []
        w.recording = None
        return dict(id=goal["id"], success=s["success"], max_error=s["max_error"], shapes_ok=s["shapes_ok"],
                    n_goal=len(goal["blocks"]), n_segments=len(S_goal), n_built=len(built),
                    plan_seconds_per_action=plan_s[0] / max(len(steps), 1), exec_seconds=t_exec[0],
                    seconds=time.perf_counter() - t0, goal_image=goal_img, final_image=w.camera(), frames=frames,
                    actions=[dict(shape=SHAPES[int(st["action"][A_SHAPE])], xyz=st["action"][A_XYZ].round(3).tolist(),
                                  yaw=round(float(st["action"][A_YAW]), 3), rgb=st["action"][A_RGB].round(3).tolist(),
                                  d=st["d"]) for st in steps],
                    built=[b.to_json() for b in built])


# ==============================================================================================
# The simulated arm: it stands in for the robot (Sawyer) of Sec. 3.4.  Not the method: the world
# the method acts in, as data.World is for Sec. 3.1.
#
# The arm (``arm_xml``): primitive geoms with Sawyer's link proportions (its URDF: shoulder 0.317 m
# above the base and 0.081 m forward, upper arm 0.40 m, forearm 0.40 m, wrist-to-flange 0.17 m)
# x SCALE, so that it reaches the block world (blocks 0.8 wide).  Joints j0..j6 = base yaw,
# shoulder pitch, upper-arm roll, elbow pitch, forearm roll, wrist pitch, hand roll, as on Sawyer;
# position servos on every joint, gravity compensation on the links; two box fingers on slide
# joints, servos with a force limit.  Control (``ik_step``): damped least squares every 10 ms tick,
# the tool point along straight lines at SPEED.  Pick and place: ``pick_and_place``, from a supply
# area out of view; actions outside WORKSPACE, or with a pyramid, are refused (``UserError``).
# Blocks weigh a tenth of data.py's (BLOCK_DENSITY; relative masses, and so how blocks rest on
# each other, are the same) so that the fingers' friction holds them.
# ==============================================================================================
SCALE = 5.0  # the arm is Sawyer x 5
BASE = np.array([0.4, -2.1, data.FLOOR_Z])  # the arm's base, behind the block world
SUPPLY = np.array([3.2, -0.4])  # where the next block waits (out of the camera's view)
TCP_Z = 0.57  # the tool point, on the hand's axis: where a held block's centre is (top 0.05 below the palm)
IK_DAMPING = 0.05
W_ROT = 0.5  # weight of the rotation error (radians) against position error (units)
SPEED = 3.5  # units / s of the tool point
CTRL_DT = 0.01  # control tick (5 physics steps)
OPEN, CLOSED = 0.55, 0.25  # finger targets: half-opening of the gripper (block half-width 0.4)
HOME = np.array([2.0, -1.6, 2.6])  # tool point when waiting (behind the blocks, high)
BLOCK_DENSITY = 100.0  # data.py: 1000 (MuJoCo default); a 0.8 cube weighs 51 here, not 512, so friction can hold it
ARM_JOINTS = [f"j{i}" for i in range(7)]


def arm_xml() -> str:
    """MJCF of the arm: Sawyer's kinematic chain j0..j6 with its link proportions x SCALE."""
    s = SCALE
    grey = 'material="arm"'
    dark = 'material="arm_dark"'
    r = 0.06 * s  # link radius
    return f"""
    <body name="pedestal" childclass="arm" pos="{BASE[0]} {BASE[1]} {BASE[2]}">
      <geom type="cylinder" size="{0.09 * s} {0.15 * s}" pos="0 0 {0.15 * s}" {dark}/>
      <body name="l0" pos="0 0 {0.30 * s}" gravcomp="1">
        <joint name="j0" axis="0 0 1" range="-3.05 3.05" damping="2000" armature="50"/>
        <geom type="cylinder" size="{0.075 * s} {0.04 * s}" pos="0 0 {0.04 * s}" {grey}/>
        <geom type="capsule" fromto="0 0 {0.08 * s} {0.081 * s} 0 {0.237 * s}" size="{r}" {grey}/>
        <body name="l1" pos="{0.081 * s} 0 {0.237 * s}" gravcomp="1">
          <joint name="j1" axis="0 1 0" range="-3.0 2.2" damping="2000" armature="50"/>
          <geom type="sphere" size="{1.2 * r}" {dark}/>
          <geom type="capsule" fromto="0 0 0 {0.2 * s} 0 0" size="{r}" {grey}/>
          <body name="l2" pos="{0.2 * s} 0 0" gravcomp="1">
            <joint name="j2" axis="1 0 0" range="-3.04 3.04" damping="1000" armature="30"/>
            <geom type="capsule" fromto="0 0 0 {0.2 * s} 0 0" size="{0.9 * r}" {grey}/>
            <body name="l3" pos="{0.2 * s} 0 0" gravcomp="1">
              <joint name="j3" axis="0 1 0" range="-3.04 3.04" damping="1000" armature="30"/>
              <geom type="sphere" size="{1.05 * r}" {dark}/>
              <geom type="capsule" fromto="0 0 0 {0.2 * s} 0 0" size="{0.8 * r}" {grey}/>
              <body name="l4" pos="{0.2 * s} 0 0" gravcomp="1">
                <joint name="j4" axis="1 0 0" range="-2.98 2.98" damping="500" armature="20"/>
                <geom type="capsule" fromto="0 0 0 {0.2 * s} 0 0" size="{0.7 * r}" {grey}/>
                <body name="l5" pos="{0.2 * s} 0 0" gravcomp="1">
                  <joint name="j5" axis="0 1 0" range="-2.98 2.98" damping="500" armature="20"/>
                  <geom type="sphere" size="{0.8 * r}" {dark}/>
                  <geom type="capsule" fromto="0 0 0 {0.12 * s} 0 0" size="{0.6 * r}" {grey}/>
                  <body name="hand" pos="{0.17 * s} 0 0" xyaxes="0 0 -1 0 1 0" gravcomp="1">
                    <joint name="j6" axis="0 0 1" range="-4.71 4.71" damping="300" armature="10"/>
                    <geom name="palm" type="box" size="0.3 0.7 0.06" pos="0 0 0.06" {dark}/>
                    <site name="tcp" pos="0 0 {TCP_Z}" size="0.03"/>
                    <body name="finger_a" pos="0 0 0.12" gravcomp="1">
                      <joint name="fa" type="slide" axis="0 1 0" range="0.2 0.62" damping="200"/>
                      <geom name="finger_a" type="box" size="0.12 0.05 0.27" pos="0 0.05 0.27" friction="1.5 0.02 0.001" {dark}/>
                    </body>
                    <body name="finger_b" pos="0 0 0.12" gravcomp="1">
                      <joint name="fb" type="slide" axis="0 -1 0" range="0.2 0.62" damping="200"/>
                      <geom name="finger_b" type="box" size="0.12 0.05 0.27" pos="0 -0.05 0.27" friction="1.5 0.02 0.001" {dark}/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>"""


def arm_actuators() -> str:
    kp = {"j0": 4e5, "j1": 6e5, "j2": 3e5, "j3": 4e5, "j4": 1.5e5, "j5": 1.5e5, "j6": 8e4}
    s = "".join(f'<position name="a_{j}" joint="{j}" kp="{kp[j]}" kv="{kp[j] / 10}" ctrlrange="-5 5"/>' for j in ARM_JOINTS)
    s += '<position name="a_fa" joint="fa" kp="40000" kv="2000" ctrlrange="0 1" forcerange="-12000 12000"/>'
    s += '<position name="a_fb" joint="fb" kp="40000" kv="2000" ctrlrange="0 1" forcerange="-12000 12000"/>'
    return s


@dataclass
class Look:
    """How the 'real' camera and scene look, against the training world's (data.py): camera at
    (0, 5, 1), no pitch or yaw, fovy 45; specular, shininess, emission 0, 0, 0.25; no noise."""
    cam_pos: tuple = (0.08, 5.1, 1.05)
    pitch_deg: float = 1.0  # tilted down
    yaw_deg: float = 1.0  # turned towards +x (image right)
    fovy: float = 46.0
    specular: float = 0.5
    shininess: float = 0.5
    emission: float = 0.1
    noise: float = 3.0  # sensor noise sigma, 0-255 scale


def sawyer_scene(look: Look = Look()) -> data.Scene:
    """What the arm's world adds to data.py's block world (same meshes, floor plane, back wall,
    physics; no side walls, so the arm and the supply area fit): the arm, the 'real' materials and
    lights, and the second camera ``real`` beside the training camera ``cam``."""
    # the real camera: the training camera (x axis = world +x, y axis = world -z, looking along -y)
    # turned by yaw about world z (towards +x, image right) and tilted down by pitch about world x
    yaw, pitch = np.radians(look.yaw_deg), np.radians(look.pitch_deg)
    Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    Rx = np.array([[1, 0, 0], [0, np.cos(pitch), -np.sin(pitch)], [0, np.sin(pitch), np.cos(pitch)]])
    xaxis, yaxis = Rz @ Rx @ np.array([1.0, 0, 0]), Rz @ Rx @ np.array([0, 0, -1.0])
    cx, cy, cz = look.cam_pos
    return data.Scene(
        name="o2p2 sawyer world",
        block_material=f'specular="{look.specular}" shininess="{look.shininess}" emission="{look.emission}"',
        block_density=BLOCK_DENSITY,
        floor='<material name="floor" rgba="0.85 0.84 0.82 1" emission="0.1" specular="0.2"/>',
        floor_size=6.0,
        lights='<light diffuse="0.85 0.82 0.75" specular="0.3 0.3 0.3" dir="-0.35 -0.8 -0.5" pos="3 4 4" castshadow="true"/>'
               '<light diffuse="0.6 0.6 0.65" specular="0.1 0.1 0.1" dir="0 -1 -0.1" pos="0 4 1" castshadow="false"/>',
        side_walls=False,
        option='<flag multiccd="enable"/>',
        visual='<headlight ambient="0.1 0.1 0.1" diffuse="0.3 0.3 0.3"/>',
        default='<default class="arm"><geom contype="2" conaffinity="1" friction="1 0.005 0.0001"/></default>',
        assets='<material name="arm" rgba="0.55 0.55 0.57 1" specular="0.6" shininess="0.6"/>'
               '<material name="arm_dark" rgba="0.15 0.15 0.16 1" specular="0.4" shininess="0.4"/>',
        cameras=f'<camera name="real" pos="{cx} {cy} {cz}" xyaxes="{" ".join(f"{v:.6f}" for v in (*xaxis, *yaxis))}" '
                f'fovy="{look.fovy}"/>',
        bodies=arm_xml(),
        actuators=arm_actuators())


class SawyerWorld(World):
    """data.World's block world with the arm in it.  ``reset`` / ``blocks`` / ``settle`` /
    ``render`` (the training camera) work as in data.World; ``camera()`` is the real camera."""

    def __init__(self, capacity: dict[str, int] | int = 6, look: Look = Look(), seed: int = 0):
        super().__init__(capacity, shadows=False, scene=sawyer_scene(look))  # the training camera's renders stay as data.World's
        self.look = look
        self.noise_rng = np.random.default_rng([seed, 99])
        m = self.model
        self.qadr = np.array([m.jnt_qposadr[m.joint(j).id] for j in ARM_JOINTS])
        self.vadr = np.array([m.jnt_dofadr[m.joint(j).id] for j in ARM_JOINTS])
        self.fadr = [m.jnt_qposadr[m.joint(f).id] for f in ("fa", "fb")]
        self.lo, self.hi = m.jnt_range[[m.joint(j).id for j in ARM_JOINTS]].T
        self.tcp = m.site("tcp").id
        self.hand = m.body("hand").id
        self.act = np.array([m.actuator(f"a_{j}").id for j in ARM_JOINTS])
        self.grip_act = [m.actuator("a_fa").id, m.actuator("a_fb").id]
        self.arm_geoms = set(np.flatnonzero(m.geom_bodyid >= m.body("l0").id).tolist()) - \
            set(m.body_geomadr[[b for s in self.slots.values() for b in s]].tolist())
        self.real = None  # the real camera's renderer (shadows on)
        self.q_home = None
        self.recording: list[np.ndarray] | None = None  # set to [] to record camera frames while moving
        self._t = 0

    # -- state ------------------------------------------------------------------------------
    def reset(self, blocks: list[Block]) -> None:
        """Blocks in the scene, arm at home, gripper open, everything at rest."""
        super().reset(blocks)  # goal states may be shown whatever their shapes; only picking refuses
        self.home()

    def home(self) -> None:
        """Put the arm (kinematically) at its home pose, gripper open, servos holding it."""
        if self.q_home is None:
            self.q_home = self.solve_ik(HOME, 0.0, q0=np.array([0, -0.6, 0, 1.2, 0, 1.0, 0.0]))
        self.set_arm(self.q_home, OPEN)

    def set_arm(self, q: np.ndarray, grip: float) -> None:
        d = self.data
        d.qpos[self.qadr] = q
        d.qvel[self.vadr] = 0
        for a in self.fadr:
            d.qpos[a] = grip
        d.ctrl[self.act] = q
        d.ctrl[self.grip_act] = grip
        mujoco.mj_forward(self.model, d)

    def arm_q(self) -> np.ndarray:
        return self.data.qpos[self.qadr].copy()

    def tool(self) -> tuple[np.ndarray, np.ndarray]:
        """Tool point position (3,) and hand rotation matrix (3, 3)."""
        return self.data.site_xpos[self.tcp].copy(), self.data.xmat[self.hand].reshape(3, 3).copy()

    # -- inverse kinematics -------------------------------------------------------------------
    @staticmethod
    def target_rot(yaw: float) -> np.ndarray:
        """Hand pointing down (its z axis = world -z), fingers closing along the block's y axis
        turned by ``yaw``: columns x, y, z of the hand frame in world coordinates."""
        c, s = np.cos(yaw), np.sin(yaw)
        return np.array([[-c, -s, 0.0], [-s, c, 0.0], [0.0, 0.0, -1.0]])  # x = y cross z, y = (-s, c, 0), z = -z

    def ik_step(self, p_star: np.ndarray, R_star: np.ndarray, max_step: float = 0.15) -> tuple[np.ndarray, float]:
        """One damped least-squares step from the current state:
        e = (p* - p, W_ROT * axis-angle(R* R^T)),  dq = J^T (J J^T + lambda^2 I)^-1 e.
        Returns (dq (7,), |position error|)."""
        m, d = self.model, self.data
        p, R = self.tool()
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, jr, self.tcp)
        J = np.concatenate([jp[:, self.vadr], W_ROT * jr[:, self.vadr]])  # (6, 7)
        dR = R_star @ R.T
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, dR.ravel())
        rot = np.zeros(3)
        mujoco.mju_quat2Vel(rot, quat, 1.0)  # axis * angle
        e = np.concatenate([p_star - p, W_ROT * rot])  # (6,)
        dq = J.T @ np.linalg.solve(J @ J.T + IK_DAMPING ** 2 * np.eye(6), e)  # (7,)
        n = np.abs(dq).max()
        if n > max_step:
            dq *= max_step / n
        return dq, float(np.linalg.norm(p_star - p))

    def solve_ik(self, p_star, yaw: float, q0=None, iters: int = 300, tol: float = 1e-3) -> np.ndarray:
        """Joint angles that put the tool point at ``p_star``, hand down at ``yaw`` (kinematics
        only, the simulation state is restored).  Raises UserError if the pose is out of reach."""
        d = self.data
        saved = d.qpos.copy()
        q = self.arm_q() if q0 is None else np.asarray(q0, float).copy()
        R_star = self.target_rot(yaw)
        err = np.inf
        for _ in range(iters):
            d.qpos[self.qadr] = q
            mujoco.mj_kinematics(self.model, d)
            mujoco.mj_comPos(self.model, d)
            dq, err = self.ik_step(np.asarray(p_star, float), R_star)
            q = np.clip(q + dq, self.lo, self.hi)
            if err < tol and np.abs(dq).max() < 1e-4:
                break
        d.qpos[:] = saved
        mujoco.mj_forward(self.model, d)
        if err > 0.02:
            raise UserError(f"the arm cannot reach {np.round(p_star, 2).tolist()} (yaw {yaw:.2f}): "
                            f"inverse kinematics stops {err:.2f} away")
        return q

    # -- the real camera ----------------------------------------------------------------------
    def camera(self, noise: bool = True) -> np.ndarray:
        """The real camera's image, uint8 (64, 64, 3): shadows, shiny materials, the arm in view,
        rendered at 128 and downsampled as data.py does, then sensor noise."""
        if self.real is None:
            self.real = mujoco.Renderer(self.model, data.RENDER, data.RENDER)
            self.real.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = True
        self.real.update_scene(self.data, camera="real", scene_option=self.opt)
        img = data.downsample2(self.real.render()[::-1])
        if noise and self.look.noise > 0:
            img = img + self.noise_rng.normal(0, self.look.noise, img.shape)
        return np.clip(np.round(img), 0, 255).astype(np.uint8)

    def camera_masks(self) -> np.ndarray:
        """True visible masks of the active blocks in the real camera, bool (N, 64, 64) (for tests)."""
        self.real.enable_segmentation_rendering()
        self.real.update_scene(self.data, camera="real", scene_option=self.opt)
        seg = self.real.render()[::-1][..., 0]
        self.real.disable_segmentation_rendering()
        return data.visible_masks(seg, self.model.body_geomadr[self.active])  # World.masks' rule

    def close(self) -> None:
        super().close()
        if self.real is not None:
            self.real.close()
            self.real = None

    # -- blocks coming and going ------------------------------------------------------------------
    def add_block(self, b: Block) -> int:
        """Bring one more block into the scene (a free slot of its shape); returns its index."""
        free = [body for body in self.slots[b.shape] if body not in self.active]
        if not free:
            raise UserError(f"no free {b.shape} in this SawyerWorld (capacity {self.capacity}): make it larger")
        self.active.append(free[0])
        self.shape_of.append(b.shape)
        self.set_block(len(self.active) - 1, b)
        mujoco.mj_forward(self.model, self.data)
        return len(self.active) - 1

    def _contacts_of(self, i: int) -> set[int]:
        """Geoms touching active block ``i``."""
        g = self.model.body_geomadr[self.active[i]]
        out = set()
        for c in self.data.contact[:self.data.ncon]:
            if c.geom1 == g:
                out.add(int(c.geom2))
            elif c.geom2 == g:
                out.add(int(c.geom1))
        return out

    # -- motion -----------------------------------------------------------------------------
    def hand_yaw(self) -> float:
        R = self.tool()[1]
        return float(np.arctan2(-R[0, 1], R[1, 1]))

    def tick(self, p_star, yaw: float, grip: float) -> float:
        """One control tick: a DLS step towards (p_star, yaw) into the servo targets, then 10 ms of
        physics.  Returns the position error before the step."""
        dq, err = self.ik_step(np.asarray(p_star, float), self.target_rot(yaw), max_step=0.05)
        self.data.ctrl[self.act] = np.clip(self.arm_q() + dq, self.lo, self.hi)
        self.data.ctrl[self.grip_act] = grip
        mujoco.mj_step(self.model, self.data, nstep=int(round(CTRL_DT / self.model.opt.timestep)))
        if self.recording is not None and len(self.recording) < 400 and self._t % 25 == 0:
            self.recording.append(self.camera())
        self._t += 1
        return err

    def move(self, p, yaw: float, grip: float, speed: float = SPEED, tol: float = 0.03, stop=None,
             timeout: float = 8.0) -> bool:
        """Move the tool point along a straight line to ``p`` (hand yaw and gripper interpolated
        alongside) at ``speed``; ``stop()`` -> True ends the move early.  Returns whether ``p``
        was reached within ``tol``."""
        p0, y0 = self.tool()[0], self.hand_yaw()
        p = np.asarray(p, float)
        n = max(int(np.linalg.norm(p - p0) / speed / CTRL_DT), int(abs(yaw - y0) / 1.5 / CTRL_DT), 1)
        g0 = float(self.data.ctrl[self.grip_act[0]])
        for k in range(int(n + timeout / CTRL_DT)):
            f = min((k + 1) / n, 1.0)
            self.tick(p0 + f * (p - p0), y0 + f * (yaw - y0), g0 + f * (grip - g0))
            if stop is not None and stop():
                return False
            if f >= 1.0 and np.linalg.norm(self.tool()[0] - p) < tol and np.abs(self.data.qvel[self.vadr]).max() < 0.05:
                return True
        return False

    def joint_move(self, q, grip: float, seconds: float = 1.0) -> None:
        """Interpolate the servo targets to joint angles ``q`` (no IK), then hold briefly."""
        q0 = self.arm_q()
        n = max(int(seconds / CTRL_DT), 1)
        for k in range(n + 20):
            f = min((k + 1) / n, 1.0)
            self.data.ctrl[self.act] = q0 + f * (q - q0)
            self.data.ctrl[self.grip_act] = grip
            mujoco.mj_step(self.model, self.data, nstep=int(round(CTRL_DT / self.model.opt.timestep)))
            if f >= 1.0 and np.abs(self.data.qvel[self.vadr]).max() < 0.05:
                break

    def wait(self, seconds: float, grip: float) -> None:
        p, y = self.tool()[0], self.hand_yaw()
        for _ in range(int(seconds / CTRL_DT)):
            self.tick(p, y, grip)

    def check_action(self, a: np.ndarray) -> None:
        """Refuse, with a clear message, an action the arm cannot carry out."""
        shape = SHAPES[int(a[A_SHAPE])]
        if shape not in PICKABLE:
            raise UserError(f"the arm cannot pick a {shape}: its parallel gripper holds only "
                            f"{' and '.join(PICKABLE)} (a pyramid has no two parallel faces)")
        for name, v in zip(("x", "y", "z"), a[A_XYZ]):
            lo, hi = WORKSPACE[name]
            if not lo - 0.01 <= v <= hi + 0.01:  # a block at rest sits ~1e-3 below its nominal height
                raise UserError(f"action {name} = {v:.3f} is outside the arm's workspace [{lo}, {hi}] "
                                f"(WORKSPACE in sawyer_sim.py)")

    def pick_and_place(self, a: np.ndarray, settle_steps: int = 1000) -> dict:
        """Fetch the block of the action's shape and colour from the supply area, carry it to the
        action's position and yaw, release it, and let the scene settle.  Returns a record with
        the block's index, where it was let go and where it came to rest."""
        self.check_action(a)
        shape = SHAPES[int(a[A_SHAPE])]
        b = Block(shape, [SUPPLY[0], SUPPLY[1], data.FLOOR_Z + data.HALF[shape][2]], data.yaw_quat(0.0),
                  np.clip(a[A_RGB], 0, 1))
        i = self.add_block(b)
        target = np.asarray(a[A_XYZ], float)
        yaw = float(a[A_YAW]) if b.shape == "cube" else 0.0
        if b.shape == "cube":  # a cube looks the same every quarter turn: turn the hand at most 45 degrees
            yaw = (yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4
        top = max([o.pos[2] + 0.57 for j, o in enumerate(self.blocks()) if j != i] + [0.0])  # above every other block
        carry = float(np.clip(max(top + 0.65, target[2] + 0.3, 1.0), None, 3.1))
        pick = b.pos.copy()
        self.joint_move(self.q_home, OPEN, 0.6)  # the same arm configuration every time
        ok = self.move(pick + [0, 0, 0.9], 0.0, OPEN)
        ok &= self.move(pick, 0.0, OPEN, speed=1.5)
        self.wait(0.3, CLOSED)
        self.move(pick + [0, 0, 0.9], 0.0, CLOSED, speed=1.5)
        self.move([pick[0], pick[1], carry], 0.0, CLOSED)
        self.move([target[0], target[1], carry], yaw, CLOSED)
        touched = lambda: bool(self._contacts_of(i) - self.arm_geoms)  # the held block touches a block or the floor
        self.move(target, yaw, CLOSED, speed=1.0, stop=touched, timeout=2.0)
        released_at = self.blocks()[i]
        self.wait(0.4, OPEN)
        p = self.tool()[0]
        self.move([p[0], p[1], max(p[2] + 0.7, carry)], yaw, OPEN, speed=1.5)
        self.move(HOME, 0.0, OPEN)
        self.settle(max_steps=settle_steps)
        held = np.hypot(*(released_at.pos[:2] - b.pos[:2])) > 0.5  # it left the supply area
        return dict(index=i, released=released_at, rest=self.blocks()[i], grasped=bool(held))
