"""util.py -- the toolbox every script shares: plumbing, not part of the paper.

- ``UserError`` and ``main_guard``: bad input is one line on stderr and exit status 2, no traceback;
- ``cli``: a config dataclass becomes argparse, each field's docstring its ``--help``, with presets;
- ``seed_everything``, ``Progress`` (one line every few seconds), ``Timers`` (time shares), ``fmt_time``;
- ``atomic_write`` and ``write_json``: a reader never sees half a file, so an interrupted run resumes;
- ``write_png`` / ``read_png``: an 8-bit PNG codec on zlib alone, ``image_grid`` to tile figures and
  ``line_plot`` for curves.

It imports nothing of the project.
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import json
import os
import random
import struct
import sys
import time
import zlib
from contextlib import contextmanager
from pathlib import Path

import numpy as np


class UserError(Exception):
    """Bad input from the user: printed as one line, no traceback (see ``main_guard``)."""


def main_guard(main):
    """Run ``main()``; a ``UserError`` becomes ``error: ...`` on stderr and exit status 2."""
    try:
        main()
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("interrupted: finished files are kept; run the same command again to resume", file=sys.stderr)
        sys.exit(130)


def field_docs(cls) -> dict[str, str]:
    """The one-line docstring under each dataclass field, read from the source (a subclass's
    fields, and those it inherits from its dataclass bases).

    >>> from data import DataConfig   # (a class typed into a doctest has no source to read)
    >>> field_docs(DataConfig)["n"]
    'number of pairs'
    """
    docs = {}
    for c in reversed([c for c in cls.__mro__ if dataclasses.is_dataclass(c)]):  # a subclass's docs win
        try:
            body = ast.parse(inspect.getsource(c)).body[0].body
        except (OSError, TypeError):
            continue
        for a, b in zip(body, body[1:]):
            if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant):
                docs[a.target.id] = str(b.value.value)
    return docs


def cli(cls, presets: dict[str, dict], argv=None, description: str = ""):
    """Turn a config dataclass into argparse.  ``--NAME`` for each preset sets its values;
    explicit flags win over presets, presets over the dataclass defaults.

    >>> @dataclasses.dataclass
    ... class C:
    ...     n: int = 10
    ...     "how many"
    ...     fast: bool = False
    ...     "go fast"
    >>> cli(C, {"tiny": {"n": 2}}, ["--tiny"])
    C(n=2, fast=False)
    >>> cli(C, {"tiny": {"n": 2}}, ["--tiny", "--n", "3", "--fast"])
    C(n=3, fast=True)
    """
    docs = {k: v.replace("%", "%%") for k, v in field_docs(cls).items()}  # argparse %-formats help strings
    p = argparse.ArgumentParser(description=description, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    for name, values in presets.items():
        p.add_argument(f"--{name}", action="store_true", help=f"preset: {values}")
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if f.type in (bool, "bool"):
            p.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=default, help=docs.get(f.name))
        else:
            kind = {"int": int, "float": float, "str": str}.get(str(f.type).replace("<class '", "").rstrip("'>"), str)
            p.add_argument(flag, dest=f.name, type=kind, default=default, help=docs.get(f.name))
    args = p.parse_args(argv)
    chosen = [n for n in presets if getattr(args, n)]
    if len(chosen) > 1:
        raise UserError(f"choose one preset, not {' and '.join('--' + c for c in chosen)}")
    if chosen:  # re-parse with the preset as defaults, so explicit flags still win
        p.set_defaults(**presets[chosen[0]])
        args = p.parse_args(argv)
    return cls(**{f.name: getattr(args, f.name) for f in dataclasses.fields(cls)})


def seed_everything(seed: int) -> np.random.Generator:
    """One seed for python, numpy and torch; returns the numpy Generator to pass around."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    try:
        import torch
        torch.manual_seed(seed)
    except ImportError:
        pass
    return np.random.default_rng(seed)


def fmt_time(s: float) -> str:
    """
    >>> fmt_time(75), fmt_time(3725)
    ('1m15s', '1h02m')
    """
    s = int(s)
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


class Progress:
    """Prints one fixed-format line at most every ``every`` seconds: step, metrics, rate, ETA."""

    def __init__(self, total: int, start: int = 0, unit: str = "it", every: float = 5.0, name: str = "step",
                 budget_s: float = float("inf")):
        self.total, self.start, self.unit, self.every, self.name = total, start, unit, every, name
        self.budget_s = budget_s  # a wall-clock limit caps the ETA
        self.t0 = self.last = time.time()

    def rate(self, done: int) -> float:
        return (done - self.start) / max(time.time() - self.t0, 1e-9)

    def update(self, done: int, force: bool = False, **metrics) -> bool:
        now = time.time()
        if not force and now - self.last < self.every:
            return False
        self.last = now
        r = self.rate(done)
        eta = min((self.total - done) / r if r > 0 else float("inf"), self.budget_s - (now - self.t0))
        ms = "  ".join(f"{k} {v:.4f}" if isinstance(v, float) else f"{k} {v}" for k, v in metrics.items())
        eta_s = fmt_time(eta) if eta != float("inf") else "?"
        print(f"{self.name} {done:>7d}/{self.total}  {ms}  {r:7.1f} {self.unit}/s  eta {eta_s}", flush=True)
        return True


class Timers(dict):
    """Seconds spent per named part, and how many samples went through it (plan.py's time shares)."""

    def __init__(self):
        super().__init__()
        self.n, self.cpu = {}, {}  # samples, and the process's CPU seconds (a busy machine inflates only the wall clock)

    @contextmanager
    def __call__(self, name: str, n: int = 0):
        t, c = time.perf_counter(), time.process_time()
        yield
        self[name] = self.get(name, 0.0) + time.perf_counter() - t
        self.cpu[name] = self.cpu.get(name, 0.0) + time.process_time() - c
        self.n[name] = self.n.get(name, 0) + n

    def clear(self):
        super().clear()
        self.n.clear()
        self.cpu.clear()

    def share(self, cpu: bool = False) -> str:
        """Each part's share of the time (wall-clock, or CPU with ``cpu``) and its ms per sample."""
        secs = self.cpu if cpu else self
        total = sum(secs.values()) or 1.0
        return ", ".join(f"{k} {100 * v / total:.0f}%" + (f" ({1e3 * v / self.n[k]:.2f} ms/sample)" if self.n.get(k) else "")
                         for k, v in sorted(secs.items(), key=lambda kv: -kv[1]))


def atomic_write(path, write_fn, suffix: str = "") -> None:
    """Call ``write_fn(tmp_path)`` then rename onto ``path``: readers never see half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}{suffix}")
    try:
        write_fn(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_json(path, obj) -> None:
    atomic_write(path, lambda p: Path(p).write_text(json.dumps(obj, indent=1, default=_json_default) + "\n"))


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    raise TypeError(type(o))


def png_bytes(img: np.ndarray) -> bytes:
    """Encode uint8 (H, W) or (H, W, 3|4) as PNG (zlib only, no extra packages)."""
    img = np.ascontiguousarray(img, dtype=np.uint8)
    if img.ndim == 2:
        img = img[..., None]
    h, w, c = img.shape
    ctype = {1: 0, 3: 2, 4: 6}[c]
    raw = b"".join(b"\x00" + img[y].tobytes() for y in range(h))
    chunk = lambda tag, data: struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, ctype, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


def write_png(path, img: np.ndarray) -> None:
    atomic_write(path, lambda p: Path(p).write_bytes(png_bytes(img)))


def read_png(path) -> np.ndarray:
    """Decode an 8-bit, non-interlaced PNG to uint8 (H, W, C).

    >>> img = (np.arange(48).reshape(4, 4, 3) * 5).astype(np.uint8)
    >>> import tempfile; p = Path(tempfile.mkdtemp()) / "a.png"; write_png(p, img)
    >>> bool((read_png(p) == img).all())
    True
    """
    data = Path(path).read_bytes()
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise UserError(f"{path} is not a PNG file")
    pos, idat = 8, b""
    while pos < len(data):
        n, tag = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + n]
        if tag == b"IHDR":
            w, h, depth, ctype, _, _, interlace = struct.unpack(">IIBBBBB", body)
        elif tag == b"IDAT":
            idat += body
        pos += 12 + n
    if depth != 8 or interlace or ctype not in (0, 2, 4, 6):
        raise UserError(f"{path}: only 8-bit non-interlaced grey/RGB/RGBA PNGs are supported")
    c = {0: 1, 2: 3, 4: 2, 6: 4}[ctype]
    raw = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(h, 1 + w * c)
    out = np.zeros((h, w * c), np.int32)
    for y in range(h):  # undo the per-row filters of the PNG standard
        f, line = raw[y, 0], raw[y, 1:].astype(np.int32)
        up = out[y - 1] if y else np.zeros(w * c, np.int32)
        if f == 0:
            out[y] = line
        elif f == 2:
            out[y] = (line + up) & 255
        else:
            row = np.zeros(w * c, np.int32)
            for x in range(w * c):
                left = row[x - c] if x >= c else 0
                ul = up[x - c] if x >= c else 0
                if f == 1:
                    pred = left
                elif f == 3:
                    pred = (left + up[x]) >> 1
                else:  # Paeth
                    p0 = left + up[x] - ul
                    pa, pb, pc = abs(p0 - left), abs(p0 - up[x]), abs(p0 - ul)
                    pred = left if pa <= pb and pa <= pc else (up[x] if pb <= pc else ul)
                row[x] = (line[x] + pred) & 255
            out[y] = row
    return out.astype(np.uint8).reshape(h, w, c)


def image_grid(rows: list[list[np.ndarray]], pad: int = 2) -> np.ndarray:
    """Tile equal-sized uint8 (H, W, 3) images into one picture with white gutters."""
    h, w = rows[0][0].shape[:2]
    ncol = max(len(r) for r in rows)
    out = np.full((len(rows) * (h + pad) + pad, ncol * (w + pad) + pad, 3), 255, np.uint8)
    for i, r in enumerate(rows):
        for j, im in enumerate(r):
            im = im if im.ndim == 3 else np.repeat(im[..., None], 3, -1)
            out[pad + i * (h + pad):pad + i * (h + pad) + h, pad + j * (w + pad):pad + j * (w + pad) + w] = im
    return out


# A 3x5 bitmap font, so that figures carry their own legend and axis ranges (no plotting library).
_GLYPHS = dict(zip("0123456789ABCDEFGHIJKLMNOPQRSTUVWXYZ.-_:/%+ ", """
111101101101111 010110010010111 111001111100111 111001111001111 101101111001001 111100111001111
111100111101111 111001001001001 111101111101111 111101111001111 010101111101101 110101110101110
011100100100011 110101101101110 111100110100111 111100110100100 011100101101011 101101111101101
111010010010111 001001001101010 101101110101101 100100100100111 101111111101101 110101101101101
010101101101010 110101110100100 010101101110011 110101110101101 011100010001110 111010010010010
101101101101111 101101101101010 101101111111101 101101010101101 101101010010010 111001010100111
000000000000010 000000111000000 000000000000111 000010000010000 001001010100100 101001010100101
000010111010000 000000000000000""".split()))


def draw_text(img: np.ndarray, text: str, x: int, y: int, colour=(0, 0, 0), scale: int = 2) -> int:
    """Write ``text`` (digits, letters as capitals, ``.-_:/%+``) into img with its top-left corner at
    (x, y); characters that fall outside are clipped.  Returns the x just past the text.

    >>> img = np.full((10, 8, 3), 255, np.uint8)
    >>> draw_text(img, "1", 0, 0), int((img[..., 0] == 0).sum())   # "1" lights 8 of its 15 cells, 2x2 pixels each
    (8, 32)
    """
    for ch in text.upper():
        bits = _GLYPHS.get(ch, _GLYPHS[" "])
        for i, b in enumerate(bits):
            if b == "1":
                r, c = y + (i // 3) * scale, x + (i % 3) * scale
                img[max(r, 0):max(r + scale, 0), max(c, 0):max(c + scale, 0)] = colour
        x += 4 * scale
    return x


def line_plot(series: dict[str, tuple[list, list]], w: int = 480, h: int = 240, log: bool = True) -> np.ndarray:
    """A minimal line plot (numpy only): each series (xs, ys) a coloured polyline on a white canvas,
    x shared across series, y log-scaled (``log``) or linear.  The legend (each name in its colour)
    is written above the plot, the y range at the left edge and the x range along the bottom.

    >>> img = line_plot({"a": ([0, 1, 2], [1.0, 0.5, 0.1])}, w=160, h=80)
    >>> img.shape, bool((img[..., 0] == 31).any())   # the first colour, (31, 119, 180), is drawn
    ((80, 160, 3), True)
    """
    img = np.full((h, w, 3), 255, np.uint8)
    colours = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14)]
    named = [(k, np.asarray(x, float), np.log10(np.maximum(y, 1e-8)) if log else np.asarray(y, float))
             for k, (x, y) in series.items() if len(y)]
    if not named:
        return img
    L, R, T, B = 44, 4, 16, 14  # margins: legend above, y labels left, x labels below
    pw, ph = w - L - R, h - T - B
    x_lo, x_hi = min(x.min() for _, x, _ in named), max(x.max() for _, x, _ in named)
    lo, hi = min(v.min() for _, _, v in named), max(v.max() for _, _, v in named)
    for y in np.linspace(T, T + ph - 1, 5).astype(int):
        img[y, L:L + pw] = 230
    for (_, x, v), c in zip(named, colours):
        xs = L + (x - x_lo) / max(x_hi - x_lo, 1e-9) * (pw - 1)
        ys = T + (ph - 1) - (v - lo) / max(hi - lo, 1e-9) * (ph - 1)
        for x0, y0, x1, y1 in zip(xs[:-1], ys[:-1], xs[1:], ys[1:]):
            for t in np.linspace(0, 1, int(max(abs(x1 - x0), abs(y1 - y0))) + 2):
                img[int(round(y0 + t * (y1 - y0))), int(round(x0 + t * (x1 - x0)))] = c
    fmt = lambda v: f"{10 ** v if log else v:.3g}"
    draw_text(img, fmt(hi), 1, T, scale=1)
    draw_text(img, fmt(lo), 1, T + ph - 5, scale=1)
    draw_text(img, f"{x_lo:g}", L, h - 11)
    draw_text(img, f"{x_hi:g}", w - R - 4 * 2 * len(f"{x_hi:g}"), h - 11)
    x = L + 6
    for (k, _, _), c in zip(named, colours):
        x = draw_text(img, k, x, 3, c) + 8
    return img


@contextmanager
def worker_map(fn, items, workers: int):
    """``fn`` over ``items``: in this process for one worker, else in ``workers`` spawned processes
    (results in the order they finish).  Use as ``with worker_map(...) as results: for r in results``."""
    if workers == 1:
        yield map(fn, items)
        return
    import multiprocessing as mp
    pool = mp.get_context("spawn").Pool(workers)
    try:
        yield pool.imap_unordered(fn, items)
    finally:
        pool.close()
