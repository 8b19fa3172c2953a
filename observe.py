"""observe.py -- Algorithm 1, line 6 (O2P2, Janner et al. ICLR 2019, Sec. 2.5): observe a sampled
action as a segment, "by moving object to specified position and orientation".

    python observe.py        # 1000 random actions as segments: ms per sample, and equal to data.render_segment

An action is 8 numbers, (shape id, x, y, z, yaw, r, g, b); ``action_block`` is the block it holds.
``data.render_segment`` is line 6 for one block, as the training data sees it (the block alone in
the scene, the image masked to it).  Planning draws it for every sample, 900 to 5000 times per
action, so ``SegmentRenderer`` draws the same pixels faster, bit for bit, and ``SegmentProcess``
runs it in a second process beside f_percept (plan.py's --render-process).  These draw MuJoCo
segments; f_render (render.py) is the model's decoder and is not used here.
"""
from __future__ import annotations

import multiprocessing
import os
import time

os.environ.setdefault("LP_NUM_THREADS", "0")  # Mesa's software GL draws in the calling thread: no thread handoffs per frame
import numpy as np  # noqa: E402
import torch  # noqa: E402

import data  # noqa: E402  (sets MUJOCO_GL before mujoco is imported)
import util
import mujoco  # noqa: E402
from data import SHAPES, Block, World  # noqa: E402
from util import UserError
from perceive import segments as to_segments  # noqa: E402  (the model's input form)

A_SHAPE, A_X, A_Y, A_Z, A_YAW, A_RGB = 0, 1, 2, 3, 4, slice(5, 8)  # columns of an action (M, 8)
A_XYZ = slice(A_X, A_Z + 1)
TIMERS = util.Timers()  # where the seconds of a planned action go, line 6's among them (plan.TIMERS; printed by plan.run)


def action_block(a: np.ndarray) -> Block:
    """An action (shape id, x, y, z, yaw, r, g, b) as the block it drops (data.true_action's inverse).

    >>> b = action_block(np.array([1, 0.5, -0.2, 1.0, 0.0, 1, 0, 0])); b.shape, b.pos.tolist()
    ('horizontal_rectangle', [0.5, -0.2, 1.0])
    """
    return Block(SHAPES[int(a[A_SHAPE])], a[A_XYZ], data.yaw_quat(float(a[A_YAW])), np.clip(a[A_RGB], 0, 1))


class SegmentRenderer:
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
    """The second process of ``SegmentProcess``: receives action chunks (k, 8), sends back
    ``SegmentRenderer.segments`` of each (uint8 (k, 64, 64, 3), bool (k, 64, 64)); None stops it."""
    r = SegmentRenderer()
    conn.send("ready")
    while (a := conn.recv()) is not None:
        conn.send(r.segments([action_block(x) for x in a]))
    r.close()


class SegmentProcess:
    """Line 6 in a second process (``--render-process``), overlapped with line 8: while f_percept
    encodes chunk c of the samples, the other process renders chunk c+1.  The segments are
    ``SegmentRenderer``'s, so every value is unchanged; only the wall clock falls (towards the larger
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




if __name__ == "__main__":
    lo, hi = np.array([0, -1.75, -0.5, -0.1, 0, 0, 0, 0]), np.array([2.999, 1.75, 0.0, 3.0, np.pi, 1, 1, 1])
    A = np.random.default_rng(0).uniform(lo, hi, (1000, 8))  # plan.py's training box, uniform
    A[:, A_SHAPE] = np.floor(A[:, A_SHAPE])
    r, ref = SegmentRenderer(), World({s: 1 for s in SHAPES})
    t = time.perf_counter()
    seg, mask = r.segments([action_block(a) for a in A])
    ms = 1e3 * (time.perf_counter() - t) / len(A)
    same = all((seg[i] == s).all() and (mask[i] == m).all()
               for i, (s, m) in enumerate(data.render_segment(ref, action_block(a)) for a in A[:50]))
    print(f"line 6: {ms:.2f} ms per sample ({len(A)} random actions); the first 50 equal data.render_segment: {same}")
    r.close()
    ref.close()
