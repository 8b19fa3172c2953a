"""data.py -- the block world of O2P2 (Janner et al., ICLR 2019), Section 3.1.

    python data.py --tiny                          # 1024 pairs into data/tiny, about a minute on 2 cores
    python data.py --n 60000 --out data/train      # the paper's training set

The paper: "we simulated dropping a block on top of a platform containing up to four other blocks
... 60,000 training images using the MuJoCo simulator ... ground truth segmentations corresponding
to visible portions of objects". Each training pair is (I0, I1): I0 shows one block held mid-air
above 1-4 settled blocks, I1 shows the scene after the held block was released and everything
came to rest. The facts below come from the authors' generator; goals/README.md summarises them,
and ``python -m experiments.compare_goals --goals goals`` checks them by re-rendering the authors'
goal towers in this world (results/compare_goals.txt).

Scene (world frame: x right, y away from the camera is negative, z up)
- physics: timestep 0.002 s, MuJoCo's default contacts; gravity -9.81 z.
- camera at (0, 5, 1), euler (-1.57, 0, 0), fovy 45: it looks along -y. Its up vector is world -z,
  so every rendered image is flipped vertically (``render``).
- lights: diffuse 1.5, direction (0, -1, 0), at (0, 4, 4) and (0, 4, 1); MuJoCo's default headlight.
- floor: plane at z = -0.5, 10 x 10 (its far edge shows at y = -5), rgba 0.9, material emission
  0.25.  Invisible walls (they collide, they are never drawn): y = -4 behind the blocks, x = -3 and
  x = +3 at the sides.
- materials: the sampled rgb, specular 0, shininess 0, emission 0.25.
- shapes (meshes, body frame at the bounding-box centre; their names: ``SHAPES``):
  cube 0.8 x 0.8 x 0.8;  horizontal_rectangle 1.6 x 0.8 x 0.8 (long axis x);  tetrahedron, a
  0.8 x 0.8 base and height 0.8, its mesh raised TETRAHEDRON_LIFT = 0.007 in its frame: fitted to
  the goal images (the json tetrahedra rest lower than the cubes do; air-triangle mask IoU
  0.979 -> 0.994, results/compare_goals.txt).
- images: rendered at 128 x 128 and downsampled (antialiased bilinear, kernel [1 3 3 1]/8) to 64.
  A block's visible mask is its id in MuJoCo's segmentation render at 128, downsampled the same
  way, then > 0 (this reproduces the original's one-pixel dilation).

Sampling one pair (``sample_pair``)
- 1-4 resting blocks, shapes uniform; x ~ U[-0.5, 0.5], y ~ U[-0.5, 0], started as a column at
  z = 0, 1, 2, ...; yaw ~ U[0, pi] for cubes and tetrahedra, 0 for the rectangle;
  colour HSV with H ~ U[0, 1], S ~ U[0.5, 1], V ~ U[0.5, 1].
- the resting blocks settle (cap 2000 steps) while the held block is kept out of the way.
- the held block: half the time above a random resting block, otherwise x ~ U[-1.75, 1.75],
  y ~ U[-0.5, 0], z ~ U[0, 3]; resampled until it overlaps nothing.  I0 is rendered now.
  Beyond the paper, ``--off-support F`` first puts a share F of held blocks above a resting block
  but 0.3-1.0 off its centre, so that more of them tip or slide off.
- release and settle (cap 1000 steps = 2 s, the original's fixed horizon); I1 is rendered.

Steady state (``World.settle``): every block's |qvel| stays below ``STEADY_TOL`` for
``STEADY_PATIENCE`` steps, or the step cap is reached.  The original ran a fixed number of steps;
the early stop gives the same resting state at a third of the cost.

Stored per pair, padded to K = 5 objects with ``valid``: I0, I1 (uint8 64x64x3); M0, M1 visible
masks (K, 64, 64); shape id, pos, quat (w, x, y, z) in both; rgb.  The held block is object 0.

The file follows that order: the scene and ``World`` (physics, rendering, masks), sampling a pair,
storing pairs (shards, generation, resume, loading), then the goals.  The world is also what
planning acts in (Sec. 2.5, Algorithm 1, line 15: ``World.drop``); ``random_goal`` makes new goal
structures.  The plumbing every script shares is util.py.
"""
from __future__ import annotations

import colorsys
import dataclasses
import importlib.util
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

if not os.environ.get("MUJOCO_GL"):  # must happen before `import mujoco`
    os.environ["MUJOCO_GL"] = "egl"  # headless GPU-less GL; "osmesa" is the fallback
if importlib.util.find_spec("triton"):  # torch's CUDA build: triton before any GL context, else it binds to Mesa's LLVM and segfaults (NOTES 18)
    import triton  # noqa: F401,E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from util import Progress, UserError, atomic_write, cli, image_grid, main_guard, read_png, worker_map, write_json, write_png  # noqa: E402  (the shared toolbox, util.py)

# The shapes.  "tetrahedron" is the data's name, kept because the goal json files use it; the
# paper calls it "triangle" (accepted as an alias); and it is in fact a square pyramid, a 0.8 x 0.8
# base and height 0.8 (``_vertices``).  The code calls it tetrahedron throughout.
SHAPES = ("cube", "horizontal_rectangle", "tetrahedron")  # shape id = index here
SHAPE_ALIASES = {"triangle": "tetrahedron", "rectangle": "horizontal_rectangle"}
HALF = {"cube": (0.4, 0.4, 0.4), "horizontal_rectangle": (0.8, 0.4, 0.4), "tetrahedron": (0.4, 0.4, 0.4)}
K = 5                 # objects per training pair (1-4 resting + 1 held), padded
IMG = 64              # image side the model sees
RENDER = 128          # image side MuJoCo renders at, downsampled 2x
FLOOR_Z = -0.5
STEADY_TOL = 0.005    # m/s and rad/s
STEADY_PATIENCE = 50  # steps (0.1 s) every speed must stay under STEADY_TOL
PARK_Y = 60.0         # unused blocks float (gravity compensated) behind the camera
TETRAHEDRON_LIFT = 0.007  # its mesh sits this much above its bounding-box centre (fitted to the goal pngs)


# ----------------------------------------------------------------------------------------------
# ALGO LOGIC: blocks and the MuJoCo scene
# ----------------------------------------------------------------------------------------------
@dataclass
class Block:
    """One block: ``shape`` in SHAPES, ``pos`` (3,), ``quat`` (w, x, y, z), ``rgb`` in [0, 1]."""
    shape: str
    pos: np.ndarray
    quat: np.ndarray = field(default_factory=lambda: np.array([1.0, 0, 0, 0]))
    rgb: np.ndarray = field(default_factory=lambda: np.array([0.8, 0.2, 0.2]))

    def __post_init__(self):
        self.shape = SHAPE_ALIASES.get(self.shape, self.shape)
        if self.shape not in SHAPES:
            raise UserError(f"unknown shape {self.shape!r}: use one of {', '.join(SHAPES)} (or 'triangle')")
        self.pos = np.asarray(self.pos, float).reshape(3)
        self.quat = np.asarray(self.quat, float).reshape(4)
        self.rgb = np.asarray(self.rgb, float).reshape(3)

    def to_json(self) -> dict:
        return {"shape": self.shape, "pos": self.pos.round(6).tolist(), "quat": self.quat.round(6).tolist(),
                "rgb": self.rgb.round(6).tolist()}


def yaw_quat(yaw: float) -> np.ndarray:
    """Rotation about z as (w, x, y, z).

    >>> yaw_quat(0.0).tolist()
    [1.0, 0.0, 0.0, 0.0]
    """
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def _vertices(shape: str, lift: float = TETRAHEDRON_LIFT) -> str:
    hx, hy, hz = HALF[shape]
    if shape == "tetrahedron":  # a square pyramid, frame at the bounding-box centre, the mesh raised by `lift`
        v = [(sx * hx, sy * hy, lift - hz) for sx in (-1, 1) for sy in (-1, 1)] + [(0, 0, lift + hz)]
    else:
        v = [(sx * hx, sy * hy, sz * hz) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    return " ".join(f"{c:g}" for p in v for c in p)


@dataclass(frozen=True)
class Scene:
    """What the MJCF holds besides the blocks: the training scene by default.  sawyer_sim.py's
    world changes the look and adds its arm through the empty fields (MJCF text put in place)."""
    name: str = "o2p2 block world"
    block_material: str = 'specular="0" shininess="0" emission="0.25"'  # attributes of each block's material
    block_density: float | None = None  # None: MuJoCo's default, 1000
    floor: str = '<material name="floor" rgba="0.9 0.9 0.9 1" emission="0.25"/>'
    floor_size: float = 5.0  # half side: a 10 x 10 floor
    lights: str = ('<light diffuse="1.5 1.5 1.5" dir="0 -1 0" pos="0 4 4"/>\n'
                   '    <light diffuse="1.5 1.5 1.5" dir="0 -1 0" pos="0 4 1"/>')
    side_walls: bool = True  # the invisible walls at x = -3 and x = +3
    option: str = ""  # inside <option>
    visual: str = ""  # inside <visual>, after <quality>
    default: str = ""  # inside <default>
    assets: str = ""  # after the floor's material
    cameras: str = ""  # after the training camera "cam"
    bodies: str = ""  # before the blocks
    actuators: str = ""


def scene_xml(capacity: dict[str, int], tetrahedron_lift: float = TETRAHEDRON_LIFT, scene: Scene = Scene()) -> str:
    """MJCF of the scene with ``capacity[shape]`` blocks of each shape (unused ones are parked).

    >>> mujoco.MjModel.from_xml_string(scene_xml({"cube": 2})).nbody   # the world and two cubes
    3
    """
    bodies, mats = [], []
    density = f' density="{scene.block_density:g}"' if scene.block_density is not None else ""
    for s in SHAPES:
        for i in range(capacity.get(s, 0)):
            n = f"{s}_{i}"
            mats.append(f'<material name="m_{n}" rgba="0.5 0.5 0.5 1" {scene.block_material}/>')
            bodies.append(f'<body name="{n}" pos="{len(bodies) * 3} {PARK_Y} 0" gravcomp="1"><freejoint/>'
                          f'<geom name="{n}" type="mesh" mesh="{s}" material="m_{n}"{density}/></body>')
    meshes = "".join(f'<mesh name="{s}" vertex="{_vertices(s, tetrahedron_lift)}"/>' for s in SHAPES)
    wall = 'rgba="0 0 0 0" group="3"'  # invisible (group 3 is never drawn) but collides
    sides = (f'<geom name="wall_left" type="box" pos="-3.1 0 0" size="0.1 20 20" {wall}/>'
             f'<geom name="wall_right" type="box" pos="3.1 0 0" size="0.1 20 20" {wall}/>') if scene.side_walls else ""
    f = scene.floor_size
    return f"""<mujoco model="{scene.name}">
  <compiler angle="radian"/>
  <option timestep="0.002">{scene.option}</option>
  <visual><global offwidth="{RENDER}" offheight="{RENDER}"/><quality offsamples="0" shadowsize="2048"/>{scene.visual}</visual>
  <default>{scene.default}</default>
  <asset>{meshes}
    {scene.floor}{scene.assets}
    {''.join(mats)}
  </asset>
  <worldbody>
    <camera name="cam" pos="0 5 1" euler="-1.57 0 0" fovy="45"/>{scene.cameras}
    {scene.lights}
    <geom name="floor" type="plane" pos="0 0 {FLOOR_Z}" size="{f:g} {f:g} 0.1" material="floor"/>
    <geom name="wall_back" type="box" pos="0 -4.1 0" size="20 0.1 20" {wall}/>
    {sides}{scene.bodies}
    {''.join(bodies)}
  </worldbody>
  <actuator>{scene.actuators}</actuator>
</mujoco>"""


# ----------------------------------------------------------------------------------------------
# ALGO LOGIC: the World: physics, rendering, masks
# ----------------------------------------------------------------------------------------------
class World:
    """A MuJoCo block world holding up to ``capacity[shape]`` blocks of each shape.

    The model is compiled once; ``reset(blocks)`` moves the needed bodies into the scene and
    parks the rest behind the camera with gravity compensation, so resetting costs microseconds
    (compiling the XML and making a GL context cost milliseconds).

    >>> w = World.from_blocks([Block("cube", [0, 0, 1.0])])
    >>> steps = w.settle()
    >>> round(float(w.blocks()[0].pos[2]), 2)   # resting on the floor: -0.5 + 0.4
    -0.1
    >>> w.masks().shape, w.render().shape, w.render().dtype
    ((1, 64, 64), (64, 64, 3), dtype('uint8'))
    """

    def __init__(self, capacity: dict[str, int] | int = 5, shadows: bool = False,
                 tetrahedron_lift: float = TETRAHEDRON_LIFT, scene: Scene = Scene()):
        self.capacity = {s: capacity for s in SHAPES} if isinstance(capacity, int) else dict(capacity)
        self.model = mujoco.MjModel.from_xml_string(scene_xml(self.capacity, tetrahedron_lift, scene))
        self.tetrahedron_lift = tetrahedron_lift
        self.data = mujoco.MjData(self.model)
        self.slots = {s: [self.model.body(f"{s}_{i}").id for i in range(self.capacity.get(s, 0))] for s in SHAPES}
        self.renderer = None
        self.shadows = shadows
        self.active: list[int] = []  # body ids of the blocks in the scene, in the order given
        self.shape_of: list[str] = []
        self.opt = mujoco.MjvOption()
        self.opt.geomgroup[3] = 0  # the invisible walls

    @classmethod
    def from_blocks(cls, blocks: list[Block], shadows: bool = False) -> "World":
        """Build a model that fits exactly these blocks and put them in it."""
        cap = {s: sum(b.shape == s for b in blocks) for s in SHAPES}
        w = cls(cap, shadows=shadows)
        w.reset(blocks)
        return w

    # -- state ------------------------------------------------------------------------------
    def _qadr(self, body: int) -> tuple[int, int]:
        j = self.model.body_jntadr[body]
        return self.model.jnt_qposadr[j], self.model.jnt_dofadr[j]

    def reset(self, blocks: list[Block]) -> None:
        """Put ``blocks`` in the scene (at rest), park every other body."""
        m, d = self.model, self.data
        need = {s: sum(b.shape == s for b in blocks) for s in SHAPES}
        for s in SHAPES:
            if need[s] > len(self.slots[s]):
                raise UserError(f"{need[s]} blocks of shape {s} but this World holds {len(self.slots[s])}: "
                                f"make it with World(capacity=...) or World.from_blocks")
        mujoco.mj_resetData(m, d)
        self.active, self.shape_of = [], []
        used = {s: 0 for s in SHAPES}
        for b in blocks:
            body = self.slots[b.shape][used[b.shape]]
            used[b.shape] += 1
            self.active.append(body)
            self.shape_of.append(b.shape)
        for s in SHAPES:
            for body in self.slots[s][used[s]:]:
                self._park(body)
        for i, b in enumerate(blocks):
            self.set_block(i, b)
        mujoco.mj_forward(m, d)

    def _park(self, body: int) -> None:
        qa, va = self._qadr(body)
        self.data.qpos[qa:qa + 7] = [3.0 * body, PARK_Y, 0, 1, 0, 0, 0]
        self.data.qvel[va:va + 6] = 0
        self.model.body_gravcomp[body] = 1.0

    def set_block(self, i: int, b: Block) -> None:
        """Move active block ``i`` to ``b``'s pose and colour, at rest."""
        body = self.active[i]
        qa, va = self._qadr(body)
        self.data.qpos[qa:qa + 3] = b.pos
        self.data.qpos[qa + 3:qa + 7] = b.quat / np.linalg.norm(b.quat)
        self.data.qvel[va:va + 6] = 0
        self.model.body_gravcomp[body] = 0.0
        self.model.mat_rgba[self.model.geom_matid[self.model.body_geomadr[body]]] = [*b.rgb, 1.0]

    def blocks(self) -> list[Block]:
        """The ground-truth state of every active block, in the order given to ``reset``."""
        out = []
        for body, s in zip(self.active, self.shape_of):
            qa, _ = self._qadr(body)
            rgb = self.model.mat_rgba[self.model.geom_matid[self.model.body_geomadr[body]]][:3]
            out.append(Block(s, self.data.qpos[qa:qa + 3].copy(), self.data.qpos[qa + 3:qa + 7].copy(), rgb.copy()))
        return out

    def speeds(self) -> np.ndarray:
        """Largest |qvel| component of each active block."""
        return np.array([np.abs(self.data.qvel[self._qadr(b)[1]:self._qadr(b)[1] + 6]).max() for b in self.active])

    # -- physics ----------------------------------------------------------------------------
    def hold(self, i: int) -> None:
        """Hold active block ``i`` in mid-air: zero velocity and gravity compensated, so it stays
        exactly where it is (the scene is built so that nothing touches it)."""
        body = self.active[i]
        self.data.qvel[self._qadr(body)[1]:][:6] = 0
        self.model.body_gravcomp[body] = 1.0

    def release(self, i: int) -> None:
        """Let go of active block ``i``: gravity acts on it again."""
        self.model.body_gravcomp[self.active[i]] = 0.0

    def step(self, n: int = 1) -> None:
        """Simulate ``n`` physics steps of 0.002 s."""
        mujoco.mj_step(self.model, self.data, nstep=n)

    def settle(self, max_steps: int = 1000, tol: float = STEADY_TOL, patience: int = STEADY_PATIENCE,
               every: int = 10) -> int:
        """Step until every block's speed stays below ``tol`` for ``patience`` steps (checked every
        ``every`` steps), or ``max_steps``.  Returns the number of steps taken."""
        dofs = np.concatenate([np.arange(6) + self._qadr(b)[1] for b in self.active])
        calm, t = 0, 0
        while t < max_steps:
            n = min(every, max_steps - t)
            self.step(n)
            t += n
            calm = calm + n if np.abs(self.data.qvel[dofs]).max() < tol else 0
            if calm >= patience:
                break
        return t

    def overlaps(self, i: int, margin: float = 0.0, forward: bool = True) -> bool:
        """Does active block ``i`` penetrate anything (floor, walls, another block)?  ``forward=False``
        runs only MuJoCo's kinematics and collision, the same contacts at a tenth of the cost, for
        callers that do not render or step next (plan.hand_lift)."""
        if forward:
            mujoco.mj_forward(self.model, self.data)
        else:
            mujoco.mj_kinematics(self.model, self.data)
            mujoco.mj_collision(self.model, self.data)
        geom = self.model.body_geomadr[self.active[i]]
        for c in self.data.contact[:self.data.ncon]:
            if geom in (c.geom1, c.geom2) and c.dist < -margin:
                return True
        return False

    def drop(self, placed: list[Block], block: Block, settle_steps: int = 1000) -> list[Block]:
        """Hold ``block`` at its pose beside the ``placed`` blocks, release it, let everything
        settle; returns the new state (``placed`` then the new block).  A hand cannot put a block
        inside another: a pose that overlaps something is raised by 0.05 until it overlaps nothing.
        ``self.let_go`` keeps the pose it was let go at, the hand's own record (plan.Episode.released).
        (Planning's Algorithm 1, line 15, and the oracles' simulator.)"""
        block = Block(block.shape, block.pos.copy(), block.quat, block.rgb)
        self.reset(placed + [block])
        self.let_go = self.raise_clear(len(placed), block)
        self.settle(max_steps=settle_steps)
        return self.blocks()

    def raise_clear(self, i: int, block: Block, forward: bool = True) -> Block:
        """Active block ``i``, at ``block``'s pose, raised by 0.05 until it overlaps nothing: where
        a hand that cannot put a block inside another lets go (``drop``; plan.hand_lift shows line 6
        the same pose).  ``block`` is raised in place and returned."""
        while self.overlaps(i, margin=1e-3, forward=forward) and block.pos[2] < 8:
            block.pos[2] += 0.05
            self.set_block(i, block)
        return block

    # -- rendering --------------------------------------------------------------------------
    def _render128(self, segmentation: bool) -> np.ndarray:
        if self.renderer is None:
            self.renderer = mujoco.Renderer(self.model, RENDER, RENDER)
            self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = self.shadows
        r = self.renderer
        if segmentation:
            r.enable_segmentation_rendering()
        else:
            r.disable_segmentation_rendering()
        r.update_scene(self.data, camera="cam", scene_option=self.opt)
        return r.render()[::-1]  # the camera's up is world -z: flip so +z is up in the image

    def render(self) -> np.ndarray:
        """RGB, uint8 (64, 64, 3): rendered at 128 and downsampled."""
        return np.clip(np.round(downsample2(self._render128(False))), 0, 255).astype(np.uint8)

    def masks(self) -> np.ndarray:
        """Visible (occlusion-aware) mask of each active block, bool (N, 64, 64)."""
        return visible_masks(self._render128(True)[..., 0], self.model.body_geomadr[self.active])

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None


WORLDS: dict[tuple, World] = {}  # scene_world's cache, keyed by (n, shadows); plan.oracle_world's too


def scene_world(n: int, shadows: bool = False) -> World:
    """A World that fits n blocks of any shapes, kept in ``WORLDS`` (compiling one costs milliseconds)."""
    key = (n, shadows)
    if key not in WORLDS:
        WORLDS[key] = World({s: max(n, 1) for s in SHAPES}, shadows=shadows)
    return WORLDS[key]


# ----------------------------------------------------------------------------------------------
# ALGO LOGIC: images and masks, rendered at 128 and downsampled to 64
# ----------------------------------------------------------------------------------------------
def downsample2(x: np.ndarray) -> np.ndarray:
    """Antialiased bilinear 2x downsample (PIL / torch ``antialias=True``): separable kernel
    [1, 3, 3, 1] / 8 at stride 2, renormalised at the borders.  (H, W, ...) -> (H/2, W/2, ...).

    >>> downsample2(np.ones((4, 4))).tolist()
    [[1.0, 1.0], [1.0, 1.0]]
    """
    x = np.asarray(x, np.float32)

    def along(a, axis):
        a = np.moveaxis(a, axis, 0)
        p = np.concatenate([a[:1] * 0, a, a[:1] * 0], 0)  # zero pad, renormalise below
        out = p[0:-2:2] * 1 + p[1:-1:2] * 3 + p[2::2] * 3 + p[3::2] * 1
        wsum = np.full(out.shape[0], 8.0, np.float32)
        wsum[0] = wsum[-1] = 7.0
        out = out / wsum.reshape((-1,) + (1,) * (out.ndim - 1))
        return np.moveaxis(out, 0, axis)

    return along(along(x, 0), 1)


def _window_rows(x: np.ndarray, j0: int, j1: int) -> np.ndarray:
    """Rows j0..j1 of ``downsample2`` along axis 0, computed from the 2(j1-j0)+4 input rows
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


def downsample2_window(x: np.ndarray, j0, j1, k0, k1) -> np.ndarray:
    """``downsample2(x)[j0:j1+1, k0:k1+1]`` for (H, W, ...) float32 ``x``, touching only
    the inputs it needs.

    >>> x = np.random.default_rng(0).random((8, 8, 3)).astype(np.float32)
    >>> bool((downsample2_window(x, 1, 3, 0, 2) == downsample2(x)[1:4, 0:3]).all())
    True
    """
    c0 = max(2 * k0 - 1, 0)
    rows = _window_rows(x[:, c0:min(2 * k1 + 3, x.shape[1])], j0, j1)  # along axis 0 first, as downsample2 does
    full = np.zeros((rows.shape[0], x.shape[1]) + x.shape[2:], np.float32)  # the columns back in place,
    full[:, c0:c0 + rows.shape[1]] = rows  # so that _window_rows sees the whole axis
    return _window_rows(full.swapaxes(0, 1), k0, k1).swapaxes(0, 1)


def visible_masks(seg: np.ndarray, geoms: np.ndarray) -> np.ndarray:
    """The one mask rule: each geom's pixels in a segmentation render at 128 (geom id per pixel,
    -1 for background), downsampled as the images are, then > 0 (this reproduces the original's
    one-pixel dilation).  seg (128, 128), geoms (N,) -> bool (N, 64, 64).

    >>> seg = np.full((4, 4), -1); seg[0, 0] = 7
    >>> visible_masks(seg, np.array([7, 8])).astype(int).tolist()
    [[[1, 0], [0, 0]], [[0, 0], [0, 0]]]
    """
    full = (seg[None] == np.asarray(geoms)[:, None, None]).astype(np.float32)  # (N, 128, 128)
    return downsample2(full.transpose(1, 2, 0)).transpose(2, 0, 1) > 0


def render_segment(world: World, block: Block) -> tuple[np.ndarray, np.ndarray]:
    """Algorithm 1, line 6: the block alone at its pose in ``world``, the image masked to it.
    Returns (segment uint8 (64, 64, 3), mask bool (64, 64))."""
    world.reset([block])
    mask = world.masks()[0]  # (64, 64)
    return world.render() * mask[..., None], mask


# ----------------------------------------------------------------------------------------------
# ALGO LOGIC: sampling a training pair
# ----------------------------------------------------------------------------------------------
def random_rgb(rng: np.random.Generator) -> np.ndarray:
    return np.array(colorsys.hsv_to_rgb(rng.uniform(0, 1), rng.uniform(0.5, 1), rng.uniform(0.5, 1)))


def random_yaw(shape: str, rng: np.random.Generator) -> np.ndarray:
    return yaw_quat(0.0 if shape == "horizontal_rectangle" else rng.uniform(0, np.pi))


def sample_pair(world: World, rng: np.random.Generator, max_resting: int = 4, off_support: float = 0.0) -> dict:
    """Sample one (I0, I1) pair (``world`` holds K blocks of every shape): unpadded arrays (N
    blocks, held block first) and a few counters.

    ``off_support`` (not in the paper; 0 keeps the original sampling, draw for draw): the share of
    held blocks put above a resting block but off its centre, |dx| ~ U[0.3, 1.0], dy ~ U[-0.25,
    0.25], so that some tip or slide off, as blocks the planner places on an edge do."""
    n_rest = int(rng.integers(1, max_resting + 1))
    shapes = [SHAPES[i] for i in rng.integers(0, 3, n_rest + 1)]  # shapes[0] is the held block
    rest = [Block(s, [rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0), float(z)], random_yaw(s, rng), random_rgb(rng))
            for z, s in enumerate(shapes[1:])]
    held = Block(shapes[0], [0, PARK_Y, 20.0], random_yaw(shapes[0], rng), random_rgb(rng))
    world.reset([held] + rest)
    world.hold(0)  # the held block waits out of view while the platform settles
    steps_rest = world.settle(max_steps=2000)
    settled = world.blocks()
    for tries in range(1, 101):
        if off_support > 0 and rng.random() < off_support:  # above a block, off its centre (not in the paper)
            b = settled[1 + int(rng.integers(n_rest))]
            dx = rng.choice([-1.0, 1.0]) * rng.uniform(0.3, 1.0)
            pos = [b.pos[0] + dx, b.pos[1] + rng.uniform(-0.25, 0.25), b.pos[2] + 0.8 + rng.uniform(0.0, 0.4)]
        elif rng.random() < 0.5:  # above an existing block
            b = settled[1 + int(rng.integers(n_rest))]
            # differs from the original (z = b.z + U(0.4, 0.8), which always overlaps and is resampled):
            # the 0.4-0.8 gap is measured from b's centre to the held block's bottom face plus 0.4.
            pos = [b.pos[0], b.pos[1], b.pos[2] + 0.8 + rng.uniform(0.0, 0.4)]
        else:
            pos = [rng.uniform(-1.75, 1.75), rng.uniform(-0.5, 0), rng.uniform(0, 3)]
        held.pos = np.array(pos)
        world.set_block(0, held)
        world.hold(0)
        if not world.overlaps(0):
            break
    I0, M0, S0 = world.render(), world.masks(), world.blocks()
    world.release(0)
    steps_drop = world.settle(max_steps=1000)
    I1, M1, S1 = world.render(), world.masks(), world.blocks()
    return dict(I0=I0, I1=I1, M0=M0, M1=M1, S0=S0, S1=S1, steps=steps_rest + steps_drop, tries=tries)


def drop_pair(world: World, placed: list[Block], held: Block, settle_steps: int = 1000) -> dict:
    """One (I0, I1) pair of a given state: ``held`` mid-air over the ``placed`` blocks (I0), then
    released and settled (I1), exactly as ``sample_pair`` makes them (held block first).  The pose
    is raised by 0.05 until it overlaps nothing, as ``World.drop`` does for the planner's actions.
    Planning visits such states (experiments/planner_pairs.py collects them for training).

    >>> w = scene_world(2); p = drop_pair(w, [Block("cube", [0, 0, -0.1])], Block("cube", [0, 0, 1.5]))
    >>> len(p["S0"]), round(float(p["S1"][0].pos[2]), 1)   # the held cube lands on the other: -0.1 + 0.8
    (2, 0.7)
    """
    held = Block(held.shape, held.pos.copy(), held.quat, held.rgb)
    world.reset([held] + list(placed))
    world.raise_clear(0, held)
    world.hold(0)
    I0, M0, S0 = world.render(), world.masks(), world.blocks()
    world.release(0)
    steps = world.settle(max_steps=settle_steps)
    I1, M1, S1 = world.render(), world.masks(), world.blocks()
    return dict(I0=I0, I1=I1, M0=M0, M1=M1, S0=S0, S1=S1, steps=steps, tries=1)


# ----------------------------------------------------------------------------------------------
# Storing pairs: padded, in shards, generated by workers, resumed, loaded
# ----------------------------------------------------------------------------------------------
@dataclass
class DataConfig:
    """Generate (I0, I1) training pairs of the block world."""
    n: int = 2000
    "number of pairs"
    out: str = "data/train"
    "output folder (shards + config.json); an interrupted run resumes here"
    seed: int = 0
    "pair i is sampled from numpy Generator([seed, i]): data depends on the seed only"
    workers: int = 2
    "processes (one MuJoCo world and GL context each)"
    shard: int = 500
    "pairs per shard file, at most: a small job is cut into one shard per worker (a dataset keeps the shard size it was started with)"
    shadows: bool = False
    "render shadow maps (the goal images have them; far slower per frame: results/NOTES.md gives the cost)"
    off_support: float = 0.0
    "share of held blocks placed above a resting block but off its centre, to tip or slide off (not in the paper; 0 = the original sampling)"


DATA_PRESETS = {"tiny": dict(n=1024, out="data/tiny", shard=256), "paper": dict(n=60000, out="data/train")}
_STORED = ("n", "seed", "shard", "shadows", "off_support")  # config fields written to config.json
_DEFINING = ("n", "seed", "shadows", "off_support")  # those that define the data (the shard size is only its layout)


def pad_pair(p: dict, K: int = K) -> dict:
    """Pad one ``sample_pair`` result to K objects: the arrays stored in a shard."""
    n = len(p["S0"])
    if n > K:
        raise UserError(f"a pair of {n} objects does not fit a dataset of K = {K} objects per scene")
    out = {"I0": p["I0"], "I1": p["I1"], "valid": np.arange(K) < n,
           "M0": np.zeros((K, IMG, IMG), bool), "M1": np.zeros((K, IMG, IMG), bool),
           "shape": np.full(K, -1, np.int8), "rgb": np.zeros((K, 3), np.float32)}
    out["M0"][:n], out["M1"][:n] = p["M0"], p["M1"]
    for t in "01":
        out["pos" + t], out["quat" + t] = np.zeros((K, 3), np.float32), np.zeros((K, 4), np.float32)
        for k, b in enumerate(p["S" + t]):
            out["pos" + t][k], out["quat" + t][k] = b.pos, b.quat
    for k, b in enumerate(p["S0"]):
        out["shape"][k], out["rgb"][k] = SHAPES.index(b.shape), b.rgb
    return out


def write_shard(path, pairs: list[dict]) -> None:
    """Padded pairs (``pad_pair``) as one shard file, atomically; masks stored as bits."""
    arrays = {k: np.stack([p[k] for p in pairs]) for k in pairs[0]}
    arrays["M0"] = np.packbits(arrays["M0"], axis=-1)  # (S, K, 64, 8): masks stored as bits
    arrays["M1"] = np.packbits(arrays["M1"], axis=-1)
    atomic_write(path, lambda p: np.savez(open(p, "wb"), **arrays))


def load_shard(path) -> dict[str, np.ndarray]:
    """One shard's arrays, masks unpacked to bool (P, K, 64, 64)."""
    with np.load(path) as z:
        out = {k: z[k] for k in z.files}
    for m in ("M0", "M1"):
        if m in out:  # a dataset may lack M1 (the probes then say so)
            out[m] = np.unpackbits(out[m], axis=-1, count=IMG).astype(bool)
    return out


def shard_paths(cfg: DataConfig) -> list[Path]:
    return [Path(cfg.out) / f"shard_{i:05d}.npz" for i in range((cfg.n + cfg.shard - 1) // cfg.shard)]


def _gen_shard(args) -> tuple[int, float, int]:
    cfg, lift, idx, path = args
    world = _worker_world(cfg.shadows, lift)
    lo, hi = idx * cfg.shard, min((idx + 1) * cfg.shard, cfg.n)
    pairs, steps = [], 0
    for i in range(lo, hi):
        p = sample_pair(world, np.random.default_rng([cfg.seed, i]), off_support=cfg.off_support)
        steps += p["steps"]
        pairs.append(pad_pair(p))
    write_shard(path, pairs)
    return idx, hi - lo, steps


_WORLD = None


def _worker_world(shadows: bool, lift: float) -> World:
    global _WORLD
    if _WORLD is None or (_WORLD.shadows, _WORLD.tetrahedron_lift) != (shadows, lift):
        _WORLD = World(K, shadows=shadows, tetrahedron_lift=lift)
    return _WORLD


def generate(cfg: DataConfig) -> None:
    """Write ``cfg.n`` pairs as shards under ``cfg.out``; skips shards already there (resume)."""
    if cfg.n <= 0:
        raise UserError(f"--n must be a positive number of pairs, got {cfg.n}")
    if cfg.shard <= 0 or cfg.workers <= 0:
        raise UserError("--shard and --workers must be positive")
    if not 0.0 <= cfg.off_support <= 1.0:
        raise UserError(f"--off-support is a share of the pairs, in [0, 1]; got {cfg.off_support}")
    out = Path(cfg.out)
    if (out / "config.json").exists():  # resume: the data is the stored one, in the stored shard size
        old = {"off_support": 0.0, **json.loads((out / "config.json").read_text())}  # older folders: the original sampling
        if old.get("n") < cfg.n and all(old.get(k) == getattr(cfg, k) for k in _DEFINING if k != "n"):
            # pair i depends on (seed, i) alone, so a dataset grows by adding pairs n_old .. n-1
            last = shard_paths(dataclasses.replace(cfg, n=old["n"], shard=old["shard"]))[-1]
            if old["n"] % old["shard"] and last.exists():
                last.unlink()  # the partial last shard is remade at full size
            print(f"growing {out} from {old['n']} to {cfg.n} pairs")
            old["n"] = cfg.n
            write_json(out / "config.json", old)
        if any(old.get(k) != getattr(cfg, k) for k in _DEFINING):
            raise UserError(f"{out} holds another dataset ({ {k: old.get(k) for k in _DEFINING} }); "
                            f"use another --out, or delete {out} to regenerate")
        cfg = dataclasses.replace(cfg, shard=old.get("shard", cfg.shard))
        lift = old.get("pyramid_lift", 0.0)  # the lift's key in config.json; datasets made before the fit: 0
    elif out.exists() and any(out.glob("shard_*.npz")):
        raise UserError(f"{out} has shards but no config.json: use another --out or delete it")
    else:  # pair i comes from Generator([seed, i]) whatever the shard size: cut small jobs so every worker has one
        cfg, lift = dataclasses.replace(cfg, shard=min(cfg.shard, -(-cfg.n // cfg.workers))), TETRAHEDRON_LIFT
        write_json(out / "config.json", {**{k: getattr(cfg, k) for k in _STORED}, "pyramid_lift": lift})
    todo = [(cfg, lift, i, p) for i, p in enumerate(shard_paths(cfg)) if not p.exists()]
    done = cfg.n - sum(min(cfg.shard, cfg.n - i * cfg.shard) for _, _, i, _ in todo)
    if done:
        print(f"resuming: {done} of {cfg.n} pairs already in {out}")
    prog = Progress(cfg.n, start=done, unit="pairs", name="pairs")
    t0, steps = time.time(), 0
    with worker_map(_gen_shard, todo, cfg.workers) as results:
        for _, n, s in results:
            done, steps = done + n, steps + s
            prog.update(done, force=done == cfg.n, shards=f"{len(list(out.glob('shard_*.npz')))}/{len(shard_paths(cfg))}")
    dt = time.time() - t0
    if todo:
        n_new = sum(min(cfg.shard, cfg.n - i * cfg.shard) for _, _, i, _ in todo)
        print(f"generated {n_new} pairs in {dt:.1f}s: {n_new / dt:.1f} pairs/s with {cfg.workers} workers, "
              f"{steps / n_new:.0f} physics steps per pair")
    write_png(out / "samples.png", sample_figure(load_shard(shard_paths(cfg)[0])))
    print(f"wrote {out / 'samples.png'} (I0 | its masks | I1 | its masks)")
    print(f"dataset {out}  pairs {cfg.n}  shards {len(shard_paths(cfg))}")


def sample_figure(d: dict, n: int = 4) -> np.ndarray:
    """Rows of I0 | its K masks | I1 | its K masks, for the first ``n`` pairs (held block first)."""
    grey = lambda m: np.repeat(m[..., None].astype(np.uint8) * 255, 3, -1)
    return image_grid([[d["I0"][i]] + [grey(m) for m in d["M0"][i]] + [d["I1"][i]] + [grey(m) for m in d["M1"][i]]
                       for i in range(min(n, len(d["I0"])))])


def load_dataset(folder) -> dict[str, np.ndarray]:
    """All shards of a dataset folder as numpy arrays (masks unpacked to bool (P, K, 64, 64))."""
    folder = Path(folder)
    if not (folder / "config.json").exists():
        raise UserError(f"no dataset at {folder} (no config.json): make one with "
                        f"`python data.py --out {folder}` (or --tiny)")
    cfg = json.loads((folder / "config.json").read_text())
    if "files" in cfg:  # a dataset of planner builds (experiments/planner_pairs.py): shards of any size
        if not cfg["files"]:
            raise UserError(f"{folder} holds no pairs yet: let its collection (experiments/planner_pairs.py) write a shard")
        parts = [load_shard(folder / f) for f in cfg["files"]]
        return {k: np.concatenate([q[k] for q in parts]) for k in parts[0]}
    paths = shard_paths(DataConfig(n=cfg["n"], shard=cfg["shard"], out=str(folder)))
    missing = [i for i, p in enumerate(paths) if not p.exists()]
    if missing:
        have = cfg["n"] - sum(min(cfg["shard"], cfg["n"] - i * cfg["shard"]) for i in missing)
        raise UserError(f"{folder} holds {have} of its {cfg['n']} pairs ({len(missing)} of {len(paths)} shards missing): "
                        f"resume it with `python data.py --out {folder} --n {cfg['n']} --seed {cfg['seed']}`")
    parts = []
    for p in paths:
        try:
            parts.append(load_shard(p))
        except Exception as e:  # zipfile / pickle / value errors all mean the same to a user
            raise UserError(f"corrupt shard {p} ({type(e).__name__}): delete it and rerun "
                            f"`python data.py --out {folder} --n {cfg['n']} --seed {cfg['seed']}` to remake it")
    return {k: np.concatenate([q[k] for q in parts]) for k in parts[0]}


def pad_objects(d: dict[str, np.ndarray], K: int) -> dict[str, np.ndarray]:
    """A dataset's arrays with the object axis (axis 1 of valid, masks, shape, rgb, poses) padded
    to ``K``: datasets of different scene sizes join (train.py --extra-data).

    >>> d = {"I0": np.zeros((2, 64, 64, 3)), "valid": np.ones((2, 5), bool), "shape": np.zeros((2, 5), np.int8)}
    >>> e = pad_objects(d, 10); e["valid"].shape, int(e["valid"][0].sum()), int(e["shape"][0, -1]), e["I0"].shape
    ((2, 10), 5, -1, (2, 64, 64, 3))
    """
    out = {}
    for k, a in d.items():
        if k in ("I0", "I1") or a.ndim < 2 or a.shape[1] == K:
            out[k] = a
            continue
        if a.shape[1] > K:
            raise UserError(f"cannot pad {k} of {a.shape[1]} objects down to {K}")
        width = [(0, 0), (0, K - a.shape[1])] + [(0, 0)] * (a.ndim - 2)
        out[k] = np.pad(a, width, constant_values=-1 if k == "shape" else 0)
    return out


# ----------------------------------------------------------------------------------------------
# Goals: the authors' goal towers, new ones (Sec. 3.3), the action that rebuilds a goal block
# ----------------------------------------------------------------------------------------------
def goal_sets(folder) -> list[Path]:
    """``folder`` itself if it holds goals.json, else its sub-folders that do."""
    folder = Path(folder)
    if (folder / "goals.json").exists():
        return [folder]
    sets = sorted(p.parent for p in folder.glob("*/goals.json"))
    if not sets:
        raise UserError(f"no goals.json in {folder} or its sub-folders: point at a goal set such as goals/pyramid")
    return sets


def load_goals(set_dir) -> list[dict]:
    """A goal set as a list of {id, blocks: [Block], image: uint8 or None, masks: bool or None}."""
    set_dir = Path(set_dir)
    path = set_dir / "goals.json"
    if not path.exists():
        raise UserError(f"{set_dir} has no goals.json: point at a goal set such as goals/pyramid")
    try:
        meta = json.loads(path.read_text())
        masks = np.load(set_dir / "masks.npz") if (set_dir / "masks.npz").exists() else None
        goals = []
        for g in meta["goals"]:
            try:
                blocks = [Block(b["shape"], b["pos"], b["quat"], b["rgb"]) for b in g["blocks"]]
            except UserError as e:
                raise UserError(f"{path}, goal {g.get('id')}: {e}")
            img = set_dir / g.get("image", f"{g['id']}.png")
            goals.append({"id": g["id"], "blocks": blocks,
                          "image": read_png(img)[..., :3] if img.exists() else None,
                          "masks": masks[str(g["id"])] if masks is not None and str(g["id"]) in masks else None})
    except (KeyError, TypeError, ValueError) as e:
        raise UserError(f"malformed goal file {path} ({type(e).__name__}: {e}); each goal needs "
                        f"id and blocks with shape, pos, quat, rgb")
    return goals


def save_goal_set(goals: list[dict], folder) -> Path:
    """Write goals as a set that ``load_goals`` reads: goals.json, <id>.png, masks.npz."""
    folder = Path(folder)
    meta = {"set": folder.name, "source": "data.random_goal", "quat": "w, x, y, z",
            "goals": [{"id": g["id"], "image": f"{g['id']}.png", "blocks": [b.to_json() for b in g["blocks"]]}
                      for g in goals]}
    for g in goals:
        write_png(folder / f"{g['id']}.png", g["image"])
    atomic_write(folder / "masks.npz", lambda p: np.savez(open(p, "wb"), **{str(g["id"]): g["masks"] for g in goals}))
    write_json(folder / "goals.json", meta)
    return folder


def random_goal(rng: np.random.Generator, n_blocks: int, tries: int = 300, moved: float = 0.05,
                shadows: bool = False, max_z: float = 2.4, shapes: tuple[str, ...] = SHAPES) -> dict:
    """A random stable structure of ``n_blocks`` blocks, as a goal (id, blocks, image, masks),
    in the spirit of the goal towers.  Blocks are dropped one by one, either on a free stretch of
    floor or onto the top of a cube or rectangle already there (or, for a rectangle, across two
    tops at the same height: a bridge).  A drop is kept only if no earlier block moved more than
    ``moved``, the new block came to rest upright within 0.2 (in x, y) of where it was let go, and
    below ``max_z`` (four layers; the planner releases blocks up to z = 3): a structure a planner
    can rebuild block by block.  Each block's shape is drawn uniformly from ``shapes``."""
    world = scene_world(n_blocks, shadows)
    blocks: list[Block] = []
    half = lambda shape: HALF[shape][0] * (1.0 if shape == "horizontal_rectangle" else 1.2)  # x half-extent, yawed
    fails = 0
    for _ in range(tries):
        if len(blocks) == n_blocks:
            break
        if fails > 30:  # a dead end (say, tetrahedra everywhere): start again
            blocks, fails = [], 0
        s = shapes[int(rng.integers(len(shapes)))]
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
        new = Block(s, [x, y, z], random_yaw(s, rng), random_rgb(rng))
        after = world.drop(blocks, new, 1000)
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


def true_action(b: Block) -> np.ndarray:
    """The planner's action (shape id, x, y, z, yaw, r, g, b) that drops ``b`` exactly at its pose
    (yaw read off its quaternion), (8,).

    >>> true_action(Block("cube", [0.5, -0.2, -0.1], yaw_quat(0.3), [1, 0, 0])).round(2).tolist()
    [0.0, 0.5, -0.2, -0.1, 0.3, 1.0, 0.0, 0.0]
    """
    w, x, y, z = b.quat
    yaw = (2 * np.arctan2(z, w)) % np.pi  # a quarter-turn symmetric block: yaw mod pi is enough
    return np.array([SHAPES.index(b.shape), *b.pos, 0.0 if b.shape == "horizontal_rectangle" else yaw, *b.rgb])


def main(argv=None):
    generate(cli(DataConfig, DATA_PRESETS, argv, description=__doc__.split("\n")[0]))


if __name__ == "__main__":
    main_guard(main)
