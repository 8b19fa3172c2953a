"""experiments/sawyer_eval.py -- the simulated Sawyer of sawyer_sim.py builds the 25 goals of
goals/sawyer from camera images (O2P2, Janner et al. ICLR 2019, Sec. 3.4 and appendix "Sawyer results").

    python -m experiments.sawyer_eval                         # 25 goals, last line `sawyer built n/25`
    python -m experiments.sawyer_eval --no-extra-terms        # an ablation (also --no-nn-masks, --no-mean-fill, --no-embedder)
    python -m experiments.sawyer_eval --true-actions          # pick and place alone, with the goals' true actions
    python -m experiments.sawyer_eval --seeds 0,1             # one run per seed, the mean last (one run varies by ~2 goals)
    python -m experiments.sawyer_eval --oracle-masks          # MuJoCo's true masks in place of segmentation (an upper bound)
    python -m experiments.sawyer_eval --probe-segments        # the count probe: segments against the true masks, no building
    python -m experiments.sawyer_eval --diagnose-shapes       # each goal rectangle's cost against cubes in its place
    python -m experiments.sawyer_eval --diagnose-segments     # each goal block's segment against its true mask, and a figure
    python -m experiments.sawyer_eval --true-at goal          # true masks in one place only (goal, line3, embedder): a diagnosis
    python -m experiments.sawyer_eval --make-goals            # (re)write goals/sawyer

The layer cut (on by default, ``--no-layer-cut`` turns it off; beyond the paper: it uses the
blocks' known height; ``EvalBuilder``, through ``segment``'s ``refine`` hook) and ``--no-edge-aware``
(the plain chaining) change the segmentation for every one of these.  Outputs go under
runs/sawyer/ by default: OUT.json (every goal, the config), OUT.png (goal | final camera image,
green = built) and OUT_strip.png (the first build frame by frame); the probe writes
runs/sawyer/probe.json and probe.png.  The committed results are refreshed with ``--out
results/sawyer_eval --strip results/sawyer_strip.png`` (and ``--true-actions --out
results/sawyer_true_actions``).  Measured numbers: README and results/NOTES.md.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

import data
import util
import mujoco  # after data: data sets MUJOCO_GL
import plan
from data import Block
from util import UserError
from experiments.closed_loop import supports
from experiments.common import parse_seeds
from observe import A_SHAPE, A_X
from perceive import images
from sawyer_sim import (PICKABLE, SHAPES, WORKSPACE, Builder, SawyerConfig, SawyerWorld, SegConfig, colour_filter,
                        pixel_terms, segment)


@dataclass
class SawyerEvalConfig(SawyerConfig):
    """Build goal towers with the simulated Sawyer from camera images (Sec. 3.4), and score them."""
    true_actions: bool = False
    "instead of planning: pick and place every goal block at its true pose; how often within --place-tol"
    make_goals: bool = False
    "(re)write the goal set --goals: 15 random stable structures (seed 2019) + 10 bridge goals"
    goals: str = "goals/sawyer"
    "the goal set (made with --make-goals if missing)"
    limit: int = 0
    "build at most this many goals (0 = all)"
    out: str = ""
    "output prefix: PREFIX.json, PREFIX.png (default runs/sawyer/eval, with --true-actions runs/sawyer/true_actions)"
    strip: str = ""
    "where the frame strip of the first build goes (default PREFIX_strip.png)"
    place_tol: float = 0.1
    "with --true-actions: a placement counts when the block rests within this of its target (max over x, y, z)"
    probe_segments: bool = False
    "instead of building: segment the goal images, the views while building and 4 recoloured copies of each goal; compare with MuJoCo's true masks"
    diagnose_shapes: bool = False
    "instead of building: for each goal rectangle that rests on others, teacher-forced (the layers below it in place), d_m and the two pixel terms of the true rectangle and of cubes in its place"
    seeds: str = ""
    "comma-separated seeds, e.g. 0,1: one evaluation each (PREFIX_seedS.*), then their mean (one run varies by about 2 goals)"
    layer_cut: bool = True
    "beyond the paper (the blocks' known height and the camera's pose): also split segments at the image rows where the block layers (0.8 high) meet; never for the held-block views"
    true_at: str = ""
    "not the method, a diagnosis: MuJoCo's true masks in place of segmentation steps 1-2 in these places only, comma-separated from goal (the goal segments), line3 (the placed blocks), embedder (its targets)"
    diagnose_segments: bool = False
    "instead of building: each goal block's segment against its true mask (IoU, lost and added pixels by cause, IoU after step 4) and a figure goal | segments | true masks | f_render(f_percept(segments))"


PRESETS = {"tiny": dict(limit=2, samples=60, iters=2, embed_steps=300),
           "paper": dict(iters=5, samples=1000)}


def make_goals(folder: str = "goals/sawyer", n_random: int = 15, seed: int = 2019, quiet: bool = False) -> Path:
    """25 goals of cubes and rectangles, 2 to 5 blocks: ``n_random`` from data.random_goal (numpy
    Generator(seed), block counts 2, 3, 4, 5 in turn; a structure with a block outside WORKSPACE
    is drawn again), then the shared bridge goals (5 blocks, cubes and rectangles only).  Written
    as a goal set (goals.json, <id>.png = the training camera's image, masks.npz)."""
    rng = np.random.default_rng(seed)
    goals = []
    inside = lambda b: all(WORKSPACE[k][0] - 0.01 <= v <= WORKSPACE[k][1] + 0.01 for k, v in zip("xyz", b.pos))  # resting blocks sink ~1e-3
    while len(goals) < n_random:
        n = 2 + len(goals) % 4
        g = data.random_goal(rng, n, shapes=PICKABLE)  # the two shapes the arm picks
        if all(b.shape in PICKABLE and inside(b) for b in g["blocks"]):
            goals.append({**g, "id": len(goals)})
            if not quiet:
                print(f"goal {len(goals) - 1}: {n} blocks", flush=True)
    for g in data.load_goals("goals/bridge"):
        if len(goals) < 25 and all(b.shape in PICKABLE and inside(b) for b in g["blocks"]):
            goals.append({"id": len(goals), "blocks": g["blocks"], "image": g["image"], "masks": g["masks"]})
    out = data.save_goal_set(goals, folder)
    meta = json.loads((out / "goals.json").read_text())
    meta["source"] = (f"sawyer_sim.make_goals: goals 0-{n_random - 1} from data.random_goal (numpy Generator({seed}), "
                      f"cubes and rectangles only), goals {n_random}-{len(goals) - 1} = goals/bridge (the public towers)")
    util.write_json(out / "goals.json", meta)
    return out


def load_sawyer_goals(cfg: SawyerEvalConfig) -> list[dict]:
    if not (Path(cfg.goals) / "goals.json").exists():
        if cfg.goals != "goals/sawyer":
            raise UserError(f"no goals.json in {cfg.goals}: make the set with "
                            f"`python -m experiments.sawyer_eval --make-goals --goals {cfg.goals}`")
        make_goals(cfg.goals)
    goals = data.load_goals(cfg.goals)[: cfg.limit or None]
    for g in goals:
        for b in g["blocks"]:
            if b.shape not in PICKABLE:
                raise UserError(f"{cfg.goals}, goal {g['id']}: a {b.shape}, which the arm cannot pick "
                                f"(its parallel gripper holds only {' and '.join(PICKABLE)})")
    return goals


def evaluate(cfg: SawyerEvalConfig, builder: Builder | None = None) -> dict:
    """Build every goal; write OUT.json, OUT.png (goal | final camera image) and the frame strip."""
    t_start = time.time()
    out = cfg.out or "runs/sawyer/eval"
    strip = cfg.strip or f"{out}_strip.png"
    goals = load_sawyer_goals(cfg)
    builder = builder or make_builder(cfg)
    prog = util.Progress(len(goals), unit="goals", name="sawyer", every=0.0)
    results, pics = [], []
    for j, g in enumerate(goals):
        r = builder.build(g, np.random.default_rng([cfg.seed, j]), record=j == 0)
        if j == 0 and r["frames"]:
            f = r["frames"]
            pick = np.linspace(0, len(f) - 1, min(12, len(f))).round().astype(int)
            util.write_png(strip,
                           util.image_grid([[r["goal_image"]] + [f[i] for i in pick]]).repeat(2, 0).repeat(2, 1))
        pics.append(np.concatenate([r["goal_image"], plan.frame(r["final_image"], r["success"])], 1))
        results.append({k: v for k, v in r.items() if k not in ("goal_image", "final_image", "frames")})
        n_ok = sum(x["success"] for x in results)
        prog.update(j + 1, built=f"{n_ok}/{j + 1}", segs=f"{r['n_segments']}/{r['n_goal']}",
                    err=float(min(r["max_error"], 99.0)), s_plan=r["plan_seconds_per_action"])
    n_ok = sum(r["success"] for r in results)
    n_act = sum(len(r["actions"]) for r in results)
    summary = dict(built=n_ok, n=len(results), paper="17/25",
                   plan_seconds_per_action=sum(r["plan_seconds_per_action"] * len(r["actions"]) for r in results) / max(n_act, 1),
                   segments_match=sum(r["n_segments"] == r["n_goal"] for r in results),
                   embedder_loss=[builder.embed_loss[0], builder.embed_loss[-1]] if builder.embed_loss else None,
                   seconds=time.time() - t_start, config=asdict(cfg), goals=results)
    util.write_json(out + ".json", summary)
    util.write_png(out + ".png", util.image_grid([pics[i:i + 5] for i in range(0, len(pics), 5)]).repeat(2, 0).repeat(2, 1))
    print(f"wrote {out}.json, {out}.png (goal | final camera image, green = built)"
          + (f", {strip}" if results else ""))
    print(f"seconds/planned action {summary['plan_seconds_per_action']:.2f} (CEM {cfg.iters} x {cfg.samples}, "
          f"{'embedder' if cfg.embedder else 'rendering path'}); segment count right on {summary['segments_match']}/{len(results)} goals; "
          f"{summary['seconds']:.0f}s in all")
    print(f"sawyer built {n_ok}/{len(results)} (seed {cfg.seed})")
    return summary


def true_actions(cfg: SawyerEvalConfig) -> dict:
    """Pick and place alone: every goal's blocks, bottom up, at their true poses (data.true_action).
    Counts the placements that come to rest within ``place_tol`` (max over x, y, z) of the target."""
    goals = load_sawyer_goals(cfg)
    w = SawyerWorld(6)
    errs, built = [], 0
    t0 = time.time()
    for g in goals:
        w.reset([])
        for b in sorted(g["blocks"], key=lambda b: b.pos[2]):
            r = w.pick_and_place(data.true_action(b))
            errs.append(float(np.abs(r["rest"].pos - b.pos).max()))
        built += plan.score_build(g["blocks"], w.blocks(), cfg.threshold)["success"]
    ok = sum(e < cfg.place_tol for e in errs)
    out = dict(placements=len(errs), within_tol=ok, tol=cfg.place_tol, median_error=float(np.median(errs)),
               goals_built=built, n_goals=len(goals), seconds_per_pick_and_place=(time.time() - t0) / max(len(errs), 1),
               errors=errs)
    path = (cfg.out or "runs/sawyer/true_actions") + ".json"
    util.write_json(path, {**out, "config": asdict(cfg)})
    print(f"wrote {path}")
    print(f"pick and place with the true actions: {ok}/{len(errs)} blocks within {cfg.place_tol} of their target "
          f"(median error {out['median_error']:.3f}); goals built {built}/{len(goals)}; "
          f"{out['seconds_per_pick_and_place']:.2f}s per pick and place")
    return out


def probe_views(goals: list[dict], rng: np.random.Generator, copies: int = 4) -> list[tuple[str, int, list]]:
    """The scenes the count probe shows the real camera: (kind, goal id, blocks).  Each goal; the
    structure while it is built (its first k blocks bottom up, k = 1 .. n-1, as the camera sees
    them between actions); ``copies`` copies of each goal in random colours (data.random_rgb)."""
    views = []
    for g in goals:
        views.append(("goal images", g["id"], g["blocks"]))
    for g in goals:
        up = sorted(g["blocks"], key=lambda b: b.pos[2])
        views += [("views while building", g["id"], up[:k]) for k in range(1, len(up))]
    for g in goals:
        for _ in range(copies):
            views.append(("recoloured goals", g["id"], [Block(b.shape, b.pos, b.quat, data.random_rgb(rng)) for b in g["blocks"]]))
    return views


def overlap(masks: np.ndarray, true: np.ndarray) -> dict:
    """Segments (K, H, W) against true masks (N, H, W): whether K = N, each block's best IoU, and
    how many blocks share their segment (the segment holding most of their pixels) with another."""
    inter = (true[:, None] & masks[None]).sum((2, 3))  # (N, K)
    union = (true[:, None] | masks[None]).sum((2, 3))
    iou = (inter / np.maximum(union, 1)).max(1) if len(masks) else np.zeros(len(true))
    owner = inter.argmax(1) if len(masks) else np.full(len(true), -1)
    owner = np.where(inter.max(1, initial=0) > 0, owner, -1)
    shared = sum(o >= 0 and (owner == o).sum() > 1 for o in owner)
    return dict(n_true=len(true), n_seg=len(masks), right=len(masks) == len(true), iou=iou.round(3).tolist(),
                merged=int(shared), missed=int((owner < 0).sum()))


def probe_segments(cfg: SawyerEvalConfig) -> dict:
    """The count probe: segmentation steps 1-2 (as ``cfg`` sets them: --edge-aware, --layer-cut)
    on the real camera's images of ``probe_views`` and on the goal set's own images (the
    training camera, its masks.npz), against the true visible masks.  Prints one line per kind
    of view; writes PREFIX.json and PREFIX.png (goal image | segments | true masks)."""
    goals = load_sawyer_goals(cfg)
    missing = [g["id"] for g in goals if g["masks"] is None or g["image"] is None]
    if missing:
        raise UserError(f"{cfg.goals} has no true masks (masks.npz) or image for goal {missing[0]}: the count probe "
                        f"compares segments with them; write the set with "
                        f"`python -m experiments.sawyer_eval --make-goals --goals {cfg.goals}`")
    t0 = time.time()
    w = SawyerWorld(6)
    seg = SegConfig(mean_fill=False, nn_masks=False, edge_aware=cfg.edge_aware, absorb_thin=cfg.absorb_thin, grow=cfg.grow,
                    blend=cfg.blend, face_w=cfg.face_w)

    def refine(camera):  # segment's hook: --layer-cut at this camera's layer rows, else none
        if not cfg.layer_cut:
            return None
        rows = layer_rows(w, camera)
        return lambda m: layer_cut(m, rows, seg.min_pixels)

    real, train_cam = refine("real"), refine("cam")
    rows, pics = [], []
    for kind, gid, blocks in probe_views(goals, np.random.default_rng([cfg.seed, 7])):
        w.reset(blocks)
        img = w.camera()
        true = w.camera_masks()
        masks = segment(img, seg, None, None, real)[1]
        rows.append(dict(kind=kind, goal=gid, **overlap(masks, true)))
        if kind == "goal images":
            pics.append([img, label_image(masks), label_image(true)])
    for g in goals:  # the stored goal images: the training camera, no shadows or noise
        masks = segment(g["image"], seg, None, None, train_cam)[1]
        rows.append(dict(kind="stored goal images", goal=g["id"], **overlap(masks, g["masks"][g["masks"].any((1, 2))])))
    w.close()
    summary = {}
    for kind in dict.fromkeys(r["kind"] for r in rows):
        rs = [r for r in rows if r["kind"] == kind]
        iou = np.concatenate([r["iou"] for r in rs])
        s = dict(views=len(rs), right=sum(r["right"] for r in rs), under=sum(r["n_seg"] < r["n_true"] for r in rs),
                 over=sum(r["n_seg"] > r["n_true"] for r in rs), blocks=len(iou), merged=sum(r["merged"] for r in rs),
                 missed=sum(r["missed"] for r in rs), iou_mean=float(iou.mean()), iou_median=float(np.median(iou)),
                 iou_below_half=int((iou < 0.5).sum()))
        summary[kind] = s
        print(f"probe {kind:<20s} count right {s['right']:3d}/{s['views']} ({100 * s['right'] / s['views']:.0f}%; "
              f"{s['under']} under, {s['over']} over)  {s['blocks']} blocks: IoU mean {s['iou_mean']:.2f}, "
              f"median {s['iou_median']:.2f}, {s['iou_below_half']} below 0.5; {s['merged']} in merged segments, "
              f"{s['missed']} missed", flush=True)
    out = cfg.out or "runs/sawyer/probe"
    variant = (("edge-aware" if cfg.edge_aware else "plain linking") + ("" if cfg.absorb_thin else ", thin rims kept")
               + ("" if cfg.grow else ", not grown") + (f", grown into blends > {cfg.blend}" if cfg.grow and cfg.blend else "")
               + (f" + side faces < {cfg.face_w} columns" if cfg.face_w else "") + (" + layer cut" if cfg.layer_cut else ""))
    util.write_json(out + ".json", dict(variant=variant, summary=summary, views=rows, seconds=time.time() - t0,
                                        config=asdict(cfg)))
    util.write_png(out + ".png", util.image_grid([sum(pics[i:i + 5], []) for i in range(0, len(pics), 5)]).repeat(2, 0).repeat(2, 1))
    print(f"wrote {out}.json, {out}.png (goal image | segments | true masks); {variant}; {time.time() - t0:.0f}s")
    return summary


def label_image(masks: np.ndarray) -> np.ndarray:
    """Masks (K, H, W) -> one uint8 image (H, W, 3), mask k in a fixed colour k (black: none)."""
    palette = np.array([[230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200], [245, 130, 48],
                        [145, 30, 180], [70, 240, 240], [240, 50, 230]], np.uint8)
    img = np.zeros((*masks.shape[1:], 3), np.uint8)
    for k, m in enumerate(masks):
        img[m] = palette[k % len(palette)]
    return img


# ----------------------------------------------------------------------------------------------
# Beyond the paper: --layer-cut splits segments where the block layers meet
# ----------------------------------------------------------------------------------------------
def layer_rows(w: SawyerWorld, camera: str = "real", y: float = 0.15, layers: int = 3) -> list[float]:
    """The image rows (64 x 64, row 0 at the top, as ``camera()``) where blocks resting in layers
    meet, z = FLOOR_Z + 0.8 k (k = 1..layers), seen on the blocks' front faces at the workspace's
    middle depth (y = -0.25 + 0.4): pinhole projection with the camera's pose and fovy."""
    m, d = w.model, w.data
    mujoco.mj_forward(m, d)  # the camera's pose (fixed in the world) is valid after a forward pass
    c = m.camera(camera).id
    pos, R = d.cam_xpos[c], d.cam_xmat[c].reshape(3, 3)  # R: the camera's axes (columns) in the world
    f = data.IMG / 2 / np.tan(np.radians(m.cam_fovy[c]) / 2)  # focal length in pixels
    rows = []
    for k in range(1, layers + 1):
        p = R.T @ (np.array([0.0, y, data.FLOOR_Z + 2 * data.HALF["cube"][2] * k]) - pos)  # camera frame, looks along -z
        rows.append(float(data.IMG / 2 + f * p[1] / -p[2]))  # the image is flipped: the camera's up is world -z
    return rows


def layer_cut(masks: np.ndarray, rows, min_pixels: int = 20) -> np.ndarray:
    """Split every mask at the image ``rows`` where the block layers meet (blocks are 0.8 high, so
    blocks at rest on each other meet there), so that two stacked blocks of one colour become two
    segments.  A piece smaller than ``min_pixels`` or than 3 rows (a quarter of a layer: the rows
    are known to a pixel) stays with the nearest larger piece of its mask.  bool (K, H, W) ->
    bool (K', H, W), largest first.

    >>> m = np.zeros((1, 8, 4), bool); m[0, 1:7] = True
    >>> layer_cut(m, [4.0], 4).sum((1, 2)).tolist(), layer_cut(m, [6.0], 4).sum((1, 2)).tolist()
    ([12, 12], [24])
    """
    if not len(rows) or not len(masks):
        return masks
    H = masks.shape[1]
    band = np.searchsorted(np.sort(np.asarray(rows, float)), np.arange(H) + 0.5)  # (H,) the layer of each image row
    out = []
    for m in masks:
        size = np.bincount(band, weights=m.sum(1), minlength=len(rows) + 1)  # pixels of m in each layer
        height = np.bincount(band, weights=m.any(1), minlength=len(rows) + 1)  # rows of m in each layer
        present = np.flatnonzero(size)
        big = present[(size[present] >= min_pixels) & (height[present] >= 3)]
        big = big if len(big) else present[[size[present].argmax()]]
        owner = big[np.abs(np.arange(len(size))[:, None] - big[None]).argmin(1)]  # each layer -> nearest big layer
        out += [m & (owner[band] == b)[:, None] for b in big]
    out = np.stack(out)
    return out[np.argsort(-out.sum((1, 2)), kind="stable")]


TRUE_AT = ("goal", "line3", "embedder")


def true_places(true_at: str) -> set[str]:
    """--true-at's places, or one line.

    >>> sorted(true_places("goal,embedder")), sorted(true_places(""))
    (['embedder', 'goal'], [])
    """
    at = set(filter(None, true_at.split(",")))
    if at - set(TRUE_AT):
        raise UserError(f"--true-at takes a comma-separated list of {', '.join(TRUE_AT)}, not {true_at!r}")
    return at


class EvalBuilder(Builder):
    """The method's Builder with the evaluation's two changes to segmentation.  ``--layer-cut``: camera
    segments (goal and line 3, not the embedder's held-block views, which hang at any height) are cut
    at the real camera's layer rows, through ``segment``'s ``refine`` hook.  ``--true-at``: MuJoCo's
    true masks in place of steps 1-2 in the places named (a diagnosis; ``--oracle-masks`` is all three)."""

    def __init__(self, cfg: SawyerEvalConfig, quiet: bool = False):
        self.at = set(TRUE_AT) if cfg.oracle_masks else true_places(cfg.true_at)
        super().__init__(replace(cfg, oracle_masks="embedder" in self.at), quiet)  # the embedder's targets
        self.cfg = cfg
        self.rows = layer_rows(self.world) if cfg.layer_cut else None

    def camera_segments(self, refine=None, place: str = "goal"):
        oracle = place in self.at
        cut = None if oracle or self.rows is None else (lambda m: layer_cut(m, self.rows, self.seg.min_pixels))
        img = self.world.camera()
        segs, masks = segment(img, self.seg, self.index, self.world.camera_masks() if oracle else None, cut)
        return (images(segs) if len(segs) else torch.zeros(0, 3, data.IMG, data.IMG)), masks

    def observe_camera(self) -> torch.Tensor:
        return self.camera_segments(place="line3")[0]



def make_builder(cfg: SawyerEvalConfig) -> Builder:
    return EvalBuilder(cfg) if cfg.layer_cut or cfg.true_at or cfg.oracle_masks else Builder(cfg)


def rectangle_steps(goal: dict) -> list[tuple[int, list[Block]]]:
    """The goal's rectangles that rest on other blocks (closed_loop.supports), each with the blocks of
    the layers below it (here the cube under it and the rectangle on the floor beside it, which
    rests on nothing):

    >>> g = dict(blocks=[Block("cube", [0, 0, -0.1]), Block("horizontal_rectangle", [0, 0, 0.7]), Block("horizontal_rectangle", [2, 0, -0.1])])
    >>> [(k, len(below)) for k, below in rectangle_steps(g)]
    [(1, 2)]
    """
    blocks = goal["blocks"]
    return [(k, [c for c in blocks if c.pos[2] < b.pos[2] - 0.4])  # the layers below (a layer is 0.8 high)
            for k, (b, on) in enumerate(zip(blocks, supports(blocks))) if b.shape == "horizontal_rectangle" and on]


def diagnose_shapes(cfg: SawyerEvalConfig, builder: Builder | None = None) -> dict:
    """Why cubes go where rectangles belong: for each goal rectangle resting on others, the layers
    below it in place (teacher-forced), the cost of the true rectangle against the cheapest cube
    at its place or 0.2-0.4 beside it along x, split into d_m, the observed-segment term and the
    before/after-physics term (sawyer_sim.pixel_terms, every sample rendered)."""
    builder = builder or make_builder(cfg)  # (fits the embedder: outside no_grad)
    w, learned = builder.world, builder.learned
    f_render = lambda O: builder.model.render(O, None)
    rows = []
    with torch.no_grad():
        for g in load_sawyer_goals(cfg):
            steps = rectangle_steps(g)
            if not steps:
                continue
            w.reset(g["blocks"])
            S_goal = builder.camera_segments()[0]  # the goal's segments (N, 3, 64, 64)
            if not len(S_goal):
                continue
            O_goal = learned.percept(S_goal[None])[0]  # (N, D)
            for k, below in steps:
                w.reset(below)
                O_curr = learned.percept(builder.observe_camera()[None])[0]  # (n, D)
                rect = data.true_action(g["blocks"][k])  # (8,)
                cubes = np.repeat(rect[None], 5, 0)
                cubes[:, A_SHAPE] = SHAPES.index("cube")
                cubes[:, A_X] += [0.0, -0.2, 0.2, -0.4, 0.4]
                a = np.concatenate([rect[None], cubes])  # (6, 8): the rectangle, then the cubes
                o_m, o_bar, d_m, g_m = plan.score_actions(a, builder.renderer, learned.percept, learned.physics_new,
                                                          O_curr, O_goal, builder.embed if cfg.embedder else None)
                terms = [pixel_terms(f_render, O_goal, S_goal, wo, wm, 1.0)(a, o_m, o_bar, g_m.numpy()).numpy()
                         for wo, wm in ((cfg.w_obs, 0.0), (0.0, cfg.w_move))]
                d, obs, move = d_m.numpy(), terms[0], terms[1]
                total = d + obs + move
                j = 1 + int(np.argmin(total[1:]))  # the cheapest cube
                rows.append(dict(goal=g["id"], block=k, segments=len(S_goal), n_goal=len(g["blocks"]),
                                 rect=dict(d=float(d[0]), obs=float(obs[0]), move=float(move[0])),
                                 cube=dict(d=float(d[j]), obs=float(obs[j]), move=float(move[j]), dx=float(cubes[j - 1, A_X] - rect[A_X])),
                                 cube_wins_d=bool(d[1:].min() < d[0]), cube_wins_total=bool(total[j] < total[0])))
                r = rows[-1]
                print(f"goal {g['id']:2d} block {k}  segments {len(S_goal)}/{len(g['blocks'])}  rectangle d {d[0]:6.0f} obs {obs[0]:6.0f} "
                      f"move {move[0]:6.0f}  |  best cube d {d[j]:6.0f} obs {obs[j]:6.0f} move {move[j]:6.0f}"
                      f"  {'cube' if r['cube_wins_total'] else 'rectangle'} wins", flush=True)
    n = len(rows)
    mean = lambda who, t: float(np.mean([r[who][t] for r in rows])) if rows else float("nan")
    summary = dict(steps=n, cube_wins_d=sum(r["cube_wins_d"] for r in rows),
                   cube_wins_total=sum(r["cube_wins_total"] for r in rows),
                   mean_move=dict(rect=mean("rect", "move"), cube=mean("cube", "move")),
                   mean_obs=dict(rect=mean("rect", "obs"), cube=mean("cube", "obs")), rows=rows, config=asdict(cfg))
    out = cfg.out or "runs/sawyer/diagnose_shapes"
    util.write_json(out + ".json", summary)
    print(f"wrote {out}.json")
    print(f"rectangle steps {n}: a cube costs less on d_m in {summary['cube_wins_d']}/{n}, on d_m + pixel terms in "
          f"{summary['cube_wins_total']}/{n}; mean move term rectangle {summary['mean_move']['rect']:.0f} cube "
          f"{summary['mean_move']['cube']:.0f}, mean obs term rectangle {summary['mean_obs']['rect']:.0f} cube {summary['mean_obs']['cube']:.0f}")
    return summary


LOST = ("rim", "dark", "pale", "split", "neighbour")  # why a true-mask pixel is not in the block's segment
ADDED = ("neighbour", "arm", "background")  # what a segment pixel outside the block's true mask is


def arm_mask(w: SawyerWorld) -> np.ndarray:
    """The arm's visible pixels in the real camera, bool (64, 64), by the true masks' rule."""
    w.real.enable_segmentation_rendering()
    w.real.update_scene(w.data, camera="real", scene_option=w.opt)
    seg = w.real.render()[::-1][..., 0]
    w.real.disable_segmentation_rendering()
    return data.visible_masks(seg, np.array(sorted(w.arm_geoms))).any(0)


def block_causes(img: np.ndarray, masks: np.ndarray, true: np.ndarray, arm: np.ndarray, seg: SegConfig) -> list[dict]:
    """Each block's segment (the one holding most of its true pixels) against its true mask:
    IoU, and every pixel lost or added counted by one cause.  Lost (in the true mask, not the
    segment): ``rim`` on the true mask's 1-pixel border and in no segment (the blended edge);
    ``dark`` / ``pale`` dropped by the colour filter, value below ``val_min`` (a side face or
    shadow) / saturation below ``sat_min`` (a highlight); ``split`` in a segment that is no
    block's (a face cut off, or a piece under ``min_pixels``); ``neighbour`` in another block's
    segment.  Added: ``neighbour`` another block's true pixel, ``arm``, ``background`` (floor,
    shadow, the grown rim).  masks (K, H, W), true (N, H, W), arm (H, W).

    >>> t = np.zeros((2, 6, 6), bool); t[0, :, :3] = True; t[1, :, 3:] = True   # two blocks side by side
    >>> img = np.full((6, 6, 3), 200, np.uint8); img[..., 1:] = 40
    >>> [(r["iou"], r["added"]["neighbour"]) for r in block_causes(img, (t[0] | t[1])[None], t, np.zeros((6, 6), bool), SegConfig())]
    [(0.5, 18), (0.5, 18)]
    """
    x = img.astype(np.float32) / 255
    mx, mn = x.max(-1), x.min(-1)
    passed = colour_filter(img, seg.sat_min, seg.val_min)
    K = len(masks)
    inter = (true[:, None] & masks[None]).sum((2, 3)) if K else np.zeros((len(true), 0))  # (N, K)
    owner = np.where(inter.max(1, initial=0) > 0, inter.argmax(1) if K else -1, -1)  # (N,)
    which = np.full(img.shape[:2], -1)  # the segment of each pixel (the first, where grown masks overlap)
    for k in range(K - 1, -1, -1):
        which[masks[k]] = k
    owned = set(owner[owner >= 0].tolist())
    p = np.pad(true, ((0, 0), (1, 1), (1, 1)))
    border = true & ~(p[:, :-2, 1:-1] & p[:, 2:, 1:-1] & p[:, 1:-1, :-2] & p[:, 1:-1, 2:])  # (N, H, W)
    rows = []
    for n, t in enumerate(true):
        S = masks[owner[n]] if owner[n] >= 0 else np.zeros_like(t)
        lost, add = t & ~S, S & ~t
        free = lost & (which < 0)
        lo = dict(rim=free & border[n], dark=free & ~border[n] & ~passed & (mx <= seg.val_min),
                  pale=free & ~border[n] & ~passed & (mx > seg.val_min),
                  split=lost & (which >= 0) & ~np.isin(which, list(owned)) | free & ~border[n] & passed,
                  neighbour=lost & (which >= 0) & np.isin(which, list(owned - {owner[n]})))
        other = np.delete(true, n, 0).any(0)
        ad = dict(neighbour=add & other, arm=add & ~other & arm, background=add & ~other & ~arm)
        rows.append(dict(iou=round(float((t & S).sum() / max((t | S).sum(), 1)), 3), pixels=int(t.sum()),
                         lost={c: int(v.sum()) for c, v in lo.items()}, added={c: int(v.sum()) for c, v in ad.items()}))
    return rows


def diagnose_segments(cfg: SawyerEvalConfig, builder: Builder | None = None) -> dict:
    """Each goal block of ``cfg.goals`` in the real camera: its segment (steps 1-2, as ``cfg`` sets
    them) against its true mask (``block_causes``), the IoU after step 4 (the nearest training
    mask), and a figure: goal image | our segments | true masks | f_render(f_percept(.)) of our
    segments | of the true masks' segments (steps 3-4 on both)."""
    builder = builder or make_builder(replace(cfg, embedder=False))  # the model and the mask index; no embedder
    w, seg = builder.world, replace(builder.seg, mean_fill=False, nn_masks=False)
    cut = (lambda m: layer_cut(m, builder.rows, seg.min_pixels)) if getattr(builder, "rows", None) else None
    render = lambda S: (builder.model.render(builder.learned.percept(S[None]), None)[0][0].clamp(0, 1) * 255).byte().permute(1, 2, 0).numpy()
    rows, pics = [], []
    with torch.no_grad():
        for g in load_sawyer_goals(cfg):
            w.reset(g["blocks"])
            img, true, arm = w.camera(), w.camera_masks(), arm_mask(w)
            masks = segment(img, seg, None, None, cut)[1]  # steps 1-2 (grown)
            S_ours, nn = segment(img, builder.seg, builder.index, None, cut)  # steps 1-4, what the model sees
            S_true = segment(img, builder.seg, builder.index, true)[0]
            for n, r in enumerate(block_causes(img, masks, true, arm, seg)):
                b = g["blocks"][n]
                iou_nn = float(((nn & true[n]).sum((1, 2)) / np.maximum((nn | true[n]).sum((1, 2)), 1)).max(initial=0))
                top = b.shape == "horizontal_rectangle" and b.pos[2] > data.FLOOR_Z + 1.0
                rows.append(dict(goal=g["id"], block=n, shape=b.shape, top_rectangle=bool(top), n_seg=len(masks),
                                 n_goal=len(true), iou_nn=round(iou_nn, 3), **r))
            pics.append([img, label_image(masks), label_image(true),
                         render(images(S_ours)) if len(S_ours) else np.zeros_like(img), render(images(S_true))])
    groups = {"all blocks": rows, "raised rectangles": [r for r in rows if r["top_rectangle"]],
              "other blocks": [r for r in rows if not r["top_rectangle"]]}
    summary = {}
    for name, rs in groups.items():
        if not rs:
            continue
        px = sum(r["pixels"] for r in rs)
        s = dict(blocks=len(rs), iou=float(np.mean([r["iou"] for r in rs])), iou_nn=float(np.mean([r["iou_nn"] for r in rs])),
                 below_half=sum(r["iou"] < 0.5 for r in rs), pixels=px,
                 lost={c: sum(r["lost"][c] for r in rs) for c in LOST}, added={c: sum(r["added"][c] for r in rs) for c in ADDED})
        summary[name] = s
        print(f"{name:<17s} {s['blocks']:3d} blocks: IoU {s['iou']:.2f} (after step 4 {s['iou_nn']:.2f}), {s['below_half']} below 0.5; "
              f"of {px} true pixels lost " + ", ".join(f"{c} {100 * v / px:.1f}%" for c, v in s["lost"].items())
              + "; added " + ", ".join(f"{c} {100 * v / px:.1f}%" for c, v in s["added"].items()), flush=True)
    out = cfg.out or "runs/sawyer/diagnose_segments"
    util.write_json(out + ".json", dict(summary=summary, blocks=rows, config=asdict(cfg)))
    util.write_png(out + ".png", util.image_grid([sum(pics[i:i + 2], []) for i in range(0, len(pics), 2)]))  # two goals a row
    print(f"wrote {out}.json, {out}.png (goal | our segments | true masks | f_render of ours | f_render of the true masks')")
    return summary


def evaluate_seeds(cfg: SawyerEvalConfig) -> dict:
    """``evaluate`` once per seed of --seeds with one Builder (the model, mask index and
    embedder do not depend on the seed), each to PREFIX_seedS; the last line is the mean."""
    seeds = parse_seeds(cfg.seeds)
    out = cfg.out or "runs/sawyer/eval"
    builder = make_builder(cfg)
    built = []
    for s in seeds:
        built.append(evaluate(replace(cfg, seed=s, out=f"{out}_seed{s}", strip=cfg.strip and f"{cfg.strip[:-4]}_seed{s}.png"),
                              builder)["built"])
    n = len(load_sawyer_goals(cfg))
    mean = float(np.mean(built))
    util.write_json(out + "_seeds.json", dict(seeds=seeds, built=built, mean=mean, n=n, config=asdict(cfg)))
    print(f"wrote {out}_seeds.json")
    print(f"sawyer built mean {mean:.1f}/{n} over seeds {','.join(map(str, seeds))} ({', '.join(f'{b}/{n}' for b in built)})")
    return dict(seeds=seeds, built=built, mean=mean)


def main(argv=None):
    cfg = util.cli(SawyerEvalConfig, PRESETS, argv, description=__doc__.split("\n")[0])
    if cfg.iters < 1 or cfg.samples < 2 or not 0 < cfg.extra_frac <= 1:
        raise UserError("--iters must be >= 1, --samples >= 2 and --extra-frac in (0, 1]")
    plan.check_search(cfg.search)
    true_places(cfg.true_at)
    plan.check_order(cfg.order)
    if cfg.seeds:
        parse_seeds(cfg.seeds)  # a bad list is refused before anything runs
    builds = not (cfg.make_goals or cfg.probe_segments or cfg.true_actions or cfg.diagnose_shapes or cfg.diagnose_segments)
    if builds and cfg.search == "per-goal":  # the first step shares its samples over every goal object, as plan.run
        plan.check_split("per-goal", cfg.samples, max((len(g["blocks"]) for g in load_sawyer_goals(cfg)), default=1))
    if cfg.make_goals:
        print(f"wrote {make_goals(cfg.goals)}")
    elif cfg.probe_segments:
        probe_segments(cfg)
    elif cfg.diagnose_shapes:
        diagnose_shapes(cfg)
    elif cfg.diagnose_segments:
        diagnose_segments(cfg)
    elif cfg.seeds:
        evaluate_seeds(cfg)
    elif cfg.true_actions:
        true_actions(cfg)
    else:
        evaluate(cfg)


if __name__ == "__main__":
    util.main_guard(main)
