"""The grader of the course assignments: PASS, or FAIL and what is wrong, in one printable line.

    python -m assignments.check [N] [--reference | --file my.py] [--seed 1234]   # N: 1-6; none: 1-5, then 6's wiring

--reference grades the project's own code, --file another copy of the exercise, --seed replays a FAIL's random cases.
This process draws the cases, runs each exercise in a child (assignments/sandbox.py) under a wall-clock limit, reads
back the values it computed and gives the verdict: ``cases_N`` here, ``sandbox.answer_N`` in the child, ``verify_N``
here.  It imports all it grades with before the first child runs.  Exit status 0: all pass, 1: not, 2: bad usage.
"""
from __future__ import annotations

import argparse, math, os, secrets, signal, sys, tempfile, time  # noqa: E401
from pathlib import Path

import numpy as np
import torch

import data, physics, plan, render, train  # noqa: F401,E401  (imported before any child runs, compiled from source: assignments/__init__.py)
from assignments import sandbox

HERE = Path(__file__).resolve().parent
TIMEOUT = 60.0  # seconds a child may take (--timeout)
ABI = sandbox.landlock_abi()  # the isolation the kernel gives the children: Landlock's ABI, 0 for none
_core = getattr(np, "_core", None) or np.core  # numpy 2, numpy 1
torch.serialization.add_safe_globals([_core.multiarray._reconstruct, _core.multiarray.scalar, np.ndarray, np.dtype, bytes] + [
    getattr(np.dtypes, n) for n in dir(np.dtypes) if n.endswith("DType") and n not in ("ObjectDType", "StringDType", "VoidDType")])  # answers hold


class Fail(Exception):
    """A failed check: its message is what the student reads."""


def expect(ok, msg: str) -> None:
    if not ok:
        raise Fail(msg)


def printable(text: str, limit: int = 1200) -> str:
    """text as one printable line: newlines, control and escape codes written out (\\n, \\x1b), cut at ``limit``."""
    text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(text))
    return text if len(text) <= limit else text[:limit] + "..."


def close(a, b, tol: float = 1e-5) -> bool:
    a, b = torch.as_tensor(a).double(), torch.as_tensor(b).double()
    return a.shape == b.shape and bool(torch.isfinite(a).all()) and bool(((a - b).abs() <= tol * (1 + b.abs())).all())


def worst(a, b) -> str:
    """Where a differs most from b: 'max |difference| 0.31 (relative 0.02) at [1, 2, 0]'."""
    a, b = torch.as_tensor(a).double().flatten(), torch.as_tensor(b).double()
    diff = torch.nan_to_num((a - b.flatten()).abs(), nan=math.inf)
    i = int(diff.argmax())
    return f"max |difference| {float(diff[i]):.3g} (relative {float(diff[i] / b.flatten()[i].abs()):.2g}) at {list(np.unravel_index(i, b.shape))}"


def vs(got, want) -> str:
    """'expected 0.15, got 0.16'; where both print the same, with their absolute and relative difference."""
    g, w = float(got), float(want)
    same = f"{g:.6g}" == f"{w:.6g}" and g != w
    return f"expected {w:.6g}, got {g:.6g}" + (f" (|difference| {abs(g - w):.2g}, relative {abs(g - w) / abs(w or 1):.2g})" if same else "")


def kind(x) -> str:
    """'a tensor of shape (6,)', 'a float', 'None', 'a Spy': what a value is, for a message."""
    if isinstance(x, (torch.Tensor, np.ndarray)):
        return f"a {'tensor' if isinstance(x, torch.Tensor) else 'numpy array'} of shape {tuple(x.shape)}"
    return "a " + x[8:-1] if isinstance(x, str) and x.startswith("<object ") else "None" if x is None else f"a {type(x).__name__}"


def get(ans: dict, key: str, shape=None, what: str = "", dtype=None):
    """The student's answer ``key`` (with ``shape``: a tensor of that shape and ``dtype``); a FAIL where the child caught an exception."""
    v = ans.get(key, {"__error__": f"the child sent no answer for {key!r}"})
    if isinstance(v, dict) and "__error__" in v:
        raise Fail(v["__error__"])
    if shape is not None:
        expect(isinstance(v, torch.Tensor), f"{what} should be a torch.Tensor, got {kind(v)}")
        expect(tuple(v.shape) == tuple(shape), f"{what} has shape {tuple(v.shape)}, expected {tuple(shape)}")
        expect(dtype is None or v.dtype == dtype, f"{what} has dtype {v.dtype}, expected {dtype}: compute in the inputs' dtype, do not convert")
    return v


def same(ans: dict, key: str, want: torch.Tensor, what: str, msg: str, tol: float = 1e-5) -> None:
    """Answer ``key`` must have want's shape, dtype and values; else FAIL with msg and the worst difference."""
    got = get(ans, key, want.shape, what, want.dtype)
    expect(close(got, want, tol), f"{msg} ({worst(got, want)})")


def on_meta(ans: dict, what: str) -> None:
    devices = get(ans, "meta"), get(ans, "meta pad")  # the devices of the results of the child's runs on the 'meta' device
    expect(devices == ("meta", "meta"), f"{what} on the 'meta' device gave its result on {devices}: make tensors on the inputs' device")


# -- The parent: a child with a time limit, its answers, the verdict -------------------------------
def run_child(n: int, cases: dict, file: str | None, reference: bool, timeout: float) -> dict:
    """The child's answers, or a Fail that names what happened to it.  It may write in t/tmp only."""
    with tempfile.TemporaryDirectory(prefix="o2p2_check_") as t:
        os.mkdir(f"{t}/tmp")
        torch.save(cases, f"{t}/cases.pt")
        try:  # forked from a process that imported torch once
            code = sandbox.run(dict(n=n, cases=f"{t}/cases.pt", answers=f"{t}/tmp/answers.pt", status=f"{t}/status", tmp=f"{t}/tmp", log=f"{t}/log",
                                    file=str(Path(file or HERE / CHECKS[n][1]).resolve()), reference=reference, abi=ABI), timeout)
        except RuntimeError as e:
            raise Fail(str(e))
        phase = (open(f"{t}/status").read().split() if os.path.exists(f"{t}/status") else []) or ["starting"]
        if phase[-1] == "answered" and code == 0:
            try:
                return torch.load(f"{t}/tmp/answers.pt", weights_only=True)
            except Exception as e:
                raise Fail(f"the answers of your code's process could not be read ({type(e).__name__}): it wrote over them")
        when = {"importing": "while being imported", "running": "while running your code"}.get(phase[-1], "while starting")
        expect(code is not None, f"timed out after {timeout:g} s {when} (an endless loop? --timeout changes the limit)")
        why = {signal.SIGXFSZ: f" (it wrote a file of more than {sandbox.FSIZE >> 20} MB)", signal.SIGXCPU: f" (its {sandbox.CPU_SECONDS} s of CPU)"}
        expect(code >= 0, f"was killed by {signal.Signals(-code).name if code < 0 else ''} {when}{why.get(-code, '')}")
        tail = open(f"{t}/log", "rb").read().decode(errors="replace").strip().splitlines()[-1:] or [""]
        raise Fail(f"exited with status {code} {when}, before sending its answers" + (f"; its last line: {tail[0][:200]}" if code else ""))


def grade(n: int, file: str | None = None, reference: bool = False, seed: int | None = None, timeout: float = TIMEOUT) -> tuple[bool, str, float]:
    """(passed, message as one printable line, seconds) of exercise n: cases from ``seed``, answers from a child, the verdict here."""
    torch.set_num_threads(1)
    t0, seed = time.perf_counter(), seed if seed is not None else secrets.randbelow(10 ** 6)
    try:
        cases = CASES[n](np.random.default_rng(seed))
        ans = run_child(n, cases, file, reference, timeout)
        get(ans, "__import__") if "__import__" in ans else None
        passed = VERIFY[n](cases, ans)
        ok, msg = True, f"{len(passed)} check{'' if len(passed) == 1 else 's'}: " + ", ".join(passed)
    except Fail as e:
        ok, msg = False, str(e)
    except Exception as e:  # the grader could not use what the code returned: still a FAIL, in one line
        ok, msg = False, (f"the checker could not use what your code returned ({type(e).__name__}: {e}): check the types and shapes "
                          "your functions return against their docstrings")
    return ok, printable(msg) + ("" if ok else f"  [random cases: --seed {seed}]"), time.perf_counter() - t0


def _seed(rng) -> int:
    return int(rng.integers(2 ** 31))


def _padding(rng, B: int, N: int) -> torch.Tensor:
    return torch.from_numpy((rng.random((B, N)) < 0.7) | (np.arange(N) == 0))  # object 0 always real


# -- Exercise 1: the pairwise physics sum ----------------------------------------------------------
def cases_1(rng) -> dict:
    D, g = 6, torch.Generator().manual_seed(_seed(rng))
    torch.manual_seed(_seed(rng))
    O, valid = torch.randn(3, 4, D, generator=g), torch.tensor([[1, 1, 1, 1], [1, 1, 1, 0], [1, 0, 0, 0]]).bool()
    B, N, noise = int(rng.integers(2, 5)), int(rng.integers(3, 7)), torch.randn(O.shape, generator=g) * 1e4
    garbage = {name: torch.where(valid[..., None], O, fill) for name, fill in
               {"100": 100.0, "-1e4": -1e4, "random values of size ~1e4": noise, "inf": math.inf}.items()}
    return dict(D=D, state=physics.Physics(D, 16).state_dict(), O=O, valid=valid, garbage=garbage, Or=torch.randn(B, N, D, generator=g),
                vr=_padding(rng, B, N), perm=torch.from_numpy(rng.permutation(4)), big=torch.randn(6, 8, D, generator=g))


def verify_1(c: dict, ans: dict) -> list[str]:
    ref, O, valid, pad, (B, N, D) = physics.Physics(c["D"], 16), c["O"], c["valid"], ~c["valid"], c["O"].shape
    ref.load_state_dict(c["state"])
    get(ans, "init"), get(ans, "load")
    with torch.no_grad():
        want_all, want, want_r = ref(O), ref(O, valid), ref(c["Or"], c["vr"])
        trans, self_pair = ref.f_trans(O), ref.f_interact(torch.cat([O, O], -1))
        one_scene = ref(O.reshape(1, B * N, D)).reshape(B, N, D)
    out_all = get(ans, "all", (B, N, D), "O_bar = forward(O)", O.dtype)
    expect(ans.get("graph"), "O_bar has no graph (requires_grad is False): do not detach or use torch.no_grad")
    if not close(out_all, want_all):
        hint = ("the sum includes j == k: leave each object's pair with itself out" if close(out_all, want_all + self_pair)
                else "the residual + o_k is missing" if close(out_all, want_all - O)
                else "the f_trans(o_k) term is missing" if close(out_all, want_all - trans)
                else f"all {B * N} objects of the batch were summed as one scene: pairs stay inside a scene"
                if close(out_all, one_scene) else "check the order [o_k, o_j] in f_interact's input, the sum over j and the terms")
        raise Fail(f"all objects valid: O_bar differs from the reference physics.Physics ({worst(out_all, want_all)}); {hint}")
    same(ans, "one", trans[:, :1] + O[:, :1], "forward(O[:, :1])", "a scene of one object should give f_trans(o_0) + o_0 (no pairs to sum)")
    out = get(ans, "pad", (B, N, D), "O_bar = forward(O, valid)", O.dtype)
    expect(not close(out, want_all), "valid is ignored: padded objects take part in the sums and are changed")
    expect(torch.equal(out[pad], O[pad]), f"padded objects must come back unchanged (O_bar = O there), but {worst(out[pad], O[pad])}")
    expect(close(out[valid], want[valid]), f"with padding, the real objects differ from the reference ({worst(out[valid], want[valid])}): "
           "a padded o_j must not enter sum_j f_interact(o_k, o_j)")
    got, v = get(ans, "random", want_r.shape, "forward on a random batch", O.dtype), c["vr"]
    expect(close(got[v], want_r[v]) and torch.equal(got[~v], c["Or"][~v]), f"on a random batch {tuple(want_r.shape)} with random "
           f"padding, O_bar differs from the reference ({worst(got, want_r)})")
    for name, O2 in c["garbage"].items():
        out2 = get(ans, "garbage " + name, (B, N, D), f"forward with {name} in the padded slots")
        expect(close(out2[valid], out[valid]), f"writing {name} into the padded slots changed the real objects' O_bar "
               f"({worst(out2[valid], out[valid])})" + (": multiplying by a 0/1 mask makes inf * 0 = nan; pick the pairs with "
                                                         "torch.where" if name == "inf" else ": padded objects must change nothing"))
        expect(torch.equal(out2[pad], O2[pad]), f"with {name} in the padded slots, they must come back unchanged")
    ref(c["garbage"]["inf"], valid)[valid].sum().backward()
    got_g, want_g = get(ans, "grads"), torch.cat([p.grad.flatten() for p in ref.parameters()])
    expect(bool(torch.isfinite(got_g).all()), "with inf in a padded slot, the MLPs' gradients are NaN or inf: the "
           "padded vectors still enter f_trans or f_interact (their outputs are dropped, but inf * 0 = nan in the backward pass); "
           "replace them first, torch.where(valid[..., None], O, 0)")
    expect(close(got_g, want_g, 1e-4), "the gradients of f_trans and f_interact differ from the reference's")
    same(ans, "perm", out[:, c["perm"]], "forward(O[:, p])", f"not permutation-equivariant: f(O[:, p]) != f(O)[:, p] for p = {c['perm'].tolist()}")
    same(ans, "solo", out[1:2], "forward(O[1:2])", "a scene's O_bar depends on the other scenes of the batch: sum over objects, not scenes")
    small, big = get(ans, "nodes small"), get(ans, "nodes big")
    expect(small == big, f"the autograd graph of O_bar has {small} nodes for 3 scenes of 4 objects and {big} for 6 scenes of 8: a Python "
           "loop over scenes, objects or pairs makes it grow (reduce, recursion and .forward calls too); one call on all pairs at once")
    on_meta(ans, "forward(O) and forward(O, valid)")
    return ["matches physics.Physics on random weights", "float32, deterministic", "one object", "padding ignored and passed through",
            "a random batch", "garbage in padded slots (inf too) changes nothing, gradients included", "permutation equivariance",
            "scenes independent", "tensors made on the inputs' device", "no loop (the autograd graph independent of B and N)"]


# -- Exercise 2: the heatmap composite -------------------------------------------------------------
def cases_2(rng) -> dict:
    g = torch.Generator().manual_seed(_seed(rng))
    bw, near = torch.stack([torch.zeros(3, 2, 2), torch.ones(3, 2, 2)])[None], torch.zeros(1, 2, 1, 2, 2)  # black, white
    near[0, 1, 0, 0, 0] = -50.0  # object 1 far nearer at pixel (0, 0)
    A, H = torch.rand(2, 3, 3, 4, 5, generator=g), torch.randn(2, 3, 1, 4, 5, generator=g) * 3
    A1, H1, valid = torch.rand(2, 1, 3, 4, 5, generator=g), torch.randn(2, 1, 1, 4, 5, generator=g), torch.tensor([[1, 1, 0], [1, 0, 0]]).bool()
    B, N = int(rng.integers(1, 4)), int(rng.integers(2, 6))
    Ar, Hr, vr = torch.rand(B, N, 3, 6, 7, generator=g), torch.randn(B, N, 1, 6, 7, generator=g) * 5, _padding(rng, B, N)
    spread = torch.linspace(-150, 150, 3).view(1, 3, 1, 1, 1) + H  # heatmaps 300 apart at every pixel: exp(300) overflows
    calls = [("one", (A1, H1)), ("equal", (bw, torch.zeros(1, 2, 1, 2, 2))), ("near", (bw, near)), ("white", (torch.ones_like(A), H)),
             ("shift", (A, H + 1000.0)), ("spread", (A, spread)), ("random", (A, H, None)), ("random padded", (Ar, Hr, vr))]
    m = valid[..., None, None, None]
    pad = lambda a, h, shift=0.0: (torch.where(m, A, a), torch.where(m, H + shift, h), valid)  # a, h in the padded slots
    calls += [("pad " + name, pad(a, h, shift)) for name, a, h, shift in [  # what a padded slot holds
        ("A 7, H -100", 7.0, -100.0, 0.0), ("A 7, H +inf", 7.0, math.inf, 0.0), ("A 7, H 1000, the real H + 1000", 7.0, 1000.0, 1000.0),
        ("A inf, H 0", math.inf, 0.0, 0.0)]]
    grads = {"grads on random cases": (A, H, valid), "grads with A 1e4 and H -1e4 in the padded slots": pad(1e4, -1e4),
             "grads with heatmaps 300 apart": (A, spread, None)}
    return dict(calls=[(k, "composite", args, "") for k, args in calls], A1=A1, A=A, H=H, valid=valid, Ar=Ar, Hr=Hr, vr=vr,
                spread=spread, grads=grads)


def verify_2(c: dict, ans: dict) -> list[str]:
    ref, A1 = render.composite, c["A1"]
    same(ans, "one", A1[:, 0], "composite(A (2, 1, 3, 4, 5), H (2, 1, 1, 4, 5))", "one object: the composite should be its image A_0 whatever H_0 says")
    same(ans, "equal", torch.full((1, 3, 2, 2), 0.5), "composite of two objects", "two objects with equal heatmaps should average "
         "their images (0.5 everywhere for black and white)")
    out, want = get(ans, "near", (1, 3, 2, 2), "composite of two objects"), torch.tensor([[1.0, 0.5], [0.5, 0.5]])
    expect(close(out[0, 0], want, 1e-4), f"H_1 = -50 at pixel (0, 0) (object 1 white, nearer there): expected {want.tolist()}, got "
           f"{[[round(float(v), 3) for v in r] for r in out[0, 0]]}" + (": the object with the HIGHER heatmap won; lower H means "
           "nearer, the weights are softmax(-H)" if close(out[0, 0], torch.tensor([[0.0, 0.5], [0.5, 0.5]]), 1e-4) else ""))
    same(ans, "white", torch.ones(2, 3, 4, 5), "composite of white objects", "white objects should compose to white: the weights "
         "must sum to 1 over the objects (dim 1) at every pixel")
    want = ref(c["A"], c["H"])
    same(ans, "shift", want, "composite(A, H + 1000)", "H + 1000 must give the same composite as H (the softmax is shift-invariant): "
         "avoid exp overflow/underflow", 1e-4)
    same(ans, "spread", ref(c["A"], c["spread"]), "composite(A, H) with heatmaps 300 apart", "heatmaps 300 apart at a pixel: the "
         "composite should be the nearest object's image; exp(300) overflows: subtract the smallest H (the largest -H) first", 1e-4)
    same(ans, "random", want, "composite(A, H)", "differs from render.composite on random A, H")
    real = torch.stack([ref(c["A"][:1, :2], c["H"][:1, :2])[0], c["A"][1, 0]])
    for name in [k[4:] for k, *_ in c["calls"] if k.startswith("pad ")]:
        same(ans, "pad " + name, real, "composite with padding", f"a padded object (valid False, {name}) must be invisible: the result "
             "should be the composite of the real objects alone" + ("; 0 * inf = nan: pick the padded A out with torch.where" if "A inf" in name else ""), 1e-4)
    same(ans, "random padded", ref(c["Ar"], c["Hr"], c["vr"]), "composite on a random padded batch", "on a random padded batch "
         f"{tuple(c['Ar'].shape)}, differs from render.composite")
    for key, args in c["grads"].items():
        g, (gA, gH) = get(ans, key), sandbox.composite_grads(ref, *args)
        expect(g is not None, "the composite has no graph: do not detach or use torch.no_grad")
        expect(isinstance(g[1], torch.Tensor) and (bool(g[1].abs().sum() > 0) or "random" not in key), "no gradient reaches the heatmaps H")
        expect(all(bool(torch.isfinite(x).all()) for x in g), f"the gradients {key[6:]} are NaN or inf: " + (
            "exp of a padded H overflows before torch.where drops it, and 0 * inf = nan in the backward pass: replace the padded H first"
            if "padded" in key else "exp overflows: subtract the smallest H (the largest -H) before exp, or use torch.softmax"))
        expect(close(g[0], gA, 1e-4) and close(g[1], gH, 1e-4), f"the gradients {key[6:]} with respect to A and H differ from "
               f"render.composite's ({worst(g[1], gH)} in H's)")
    on_meta(ans, "composite(A, H) and composite(A, H, valid)")
    return ["one object", "equal heatmaps average", "lower heatmap is nearer", "weights sum to 1", "stable for large and spread H",
            "matches render.composite, padded batches too", "padded objects invisible (inf too)", "finite gradients",
            "tensors made on the inputs' device"]


# -- Exercise 3: module-wise supervision -----------------------------------------------------------
def cases_3(rng) -> dict:
    valid = torch.tensor([[True, True, True], [True, True, False]])
    for _ in range(20):  # weights under which a render without valid (the padded object drawn) is well off
        torch.manual_seed(_seed(rng))
        model, g = sandbox.model_3(), torch.Generator().manual_seed(_seed(rng))
        with torch.no_grad():  # a stronger f_physics, so that O_bar is far from O and I1_hat far from f_render(O)
            for p in model.physics.parameters():
                p.mul_(3.0)
            S0 = torch.rand(2, 3, 3, 64, 64, generator=g) * valid[:, :, None, None, None]
            O = model.percept(S0, valid)
            if not close(model.render(O, None)[0], model.render(O, valid)[0], 1e-5):
                break
    return dict(state=model.state_dict(), S0=S0, valid=valid, I0=torch.rand(2, 3, 64, 64, generator=g), I1=torch.rand(2, 3, 64, 64, generator=g))


def verify_3(c: dict, ans: dict) -> list[str]:
    model, valid = sandbox.model_3(c["state"]), c["valid"]
    _same = lambda g, t: float((g - t).norm()) <= 1e-4 * float(t.norm()) + 1e-10
    O = model.percept(c["S0"], valid)
    I0_hat, O_bar = model.render(O, valid)[0], model.physics(O, valid)
    I1_hat = model.render(O_bar, valid)[0]
    Lp, Lq = sandbox.image_loss(I0_hat, c["I0"]), sandbox.image_loss(I1_hat, c["I1"])
    g = lambda loss, m: torch.cat([x.flatten() for x in torch.autograd.grad(loss, list(m.parameters()), retain_graph=True)])
    truth = dict(percept=g(Lp, model.percept), physics=g(Lq, model.physics), render=g(Lp + Lq, model.render))
    both, only_q, render_p, render_q = g(Lp + Lq, model.percept), g(Lq, model.percept), g(Lp, model.render), g(Lq, model.render)
    values = dict(O=O.detach(), O_bar=O_bar.detach(), I0_hat=I0_hat.detach(), I1_hat=I1_hat.detach())
    unmasked = dict(O_bar=model.physics(O, None)[valid].detach(), I0_hat=model.render(O, None)[0].detach(),
                    I1_hat=model.render(O_bar, None)[0].detach())
    out = get(ans, "out")
    expect(isinstance(out, dict) and all(k in out for k in values), "forward should return a dict with keys O, O_bar, I0_hat, I1_hat; "
           f"got {sorted(out) if isinstance(out, dict) else kind(out)}")
    for k, want in values.items():
        got = get({k: out[k]}, k, want.shape, k, want.dtype)
        got, want = (got[valid], want[valid]) if k in ("O", "O_bar") else (got, want)  # no module reads the padded rows
        tol = 1e-6 if k.endswith("_hat") else 1e-5  # the same modules on the same inputs: far closer than a padded object's share
        if not close(got, want, tol):
            raise Fail(f"{k} has the wrong values" + (
                f": it was computed without valid, so the padded objects took part; pass valid to model.{'physics' if k == 'O_bar' else 'render'}"
                if k in unmasked and close(got, unmasked[k], tol) else {"I1_hat": " (I1_hat = f_render(O_bar))", "O_bar": " (O_bar = "
                "f_physics(O) with valid)", "I0_hat": " (I0_hat = f_render(O) with valid)"}.get(k, "")) + f": {worst(got, want)}")
    got = get(ans, "grads")
    expect(got is not None, "nothing has a graph: do not run the forward under torch.no_grad")
    expect(_same(got["percept"], truth["percept"]), "f_percept's gradient " + (
        "includes L_physics: perception is supervised by the reconstruction of I0 alone, so L_physics must not reach f_percept"
        if _same(got["percept"], both) else "is that of L_physics alone: I0_hat was rendered from a detached O, so L_percept cannot "
        "reach f_percept; detach O where it enters f_physics instead" if _same(got["percept"], only_q) else "is zero: L_percept must "
        "reach f_percept through I0_hat = f_render(O)" if got["percept"].norm() == 0 else "is not dL_percept/dtheta_percept"))
    expect(_same(got["physics"], truth["physics"]), "f_physics' gradient " + ("is zero: L_physics must reach f_physics through I1_hat "
           "= f_render(O_bar)" if got["physics"].norm() == 0 else "is not dL_physics/dtheta_physics"))
    expect(_same(got["render"], truth["render"]), "f_render's gradient " + (
        "has L_percept only: the renderer is supervised by both images, so L_physics must reach it too" if _same(got["render"], render_p)
        else "has L_physics only: the renderer is supervised by both images, so L_percept must reach it too"
        if _same(got["render"], render_q) else "is not d(L_percept + L_physics)/dtheta_render"))
    return ["outputs match the modules (float32, deterministic)", "f_percept <- L_percept only", "f_physics <- L_physics only", "f_render <- L_percept + L_physics"]


# -- Exercise 4: Algorithm 1 lines 11-14 and CEM ---------------------------------------------------
def cases_4(rng) -> dict:
    g, ten = torch.Generator().manual_seed(_seed(rng)), "CEM with 10 samples"
    quad = [0.3, 0.7, 0.5, 0.6, 0.2, 0.8, 0.4]  # the quadratic's minimum (x .. b); the shape's is id 2
    M, R, D = int(rng.integers(20, 60)), int(rng.integers(2, 8)), int(rng.integers(3, 9))
    goal, bar = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]], dtype=torch.float64), torch.tensor([[9.0, 1.0], [0.0, 9.5], [4.0, 3.0]], dtype=torch.float64)
    o_bar, O_goal, actions = torch.randn(M, D, generator=g), torch.randn(R, D, generator=g), rng.uniform(size=(M, 8))
    cems = [dict(k, seed=_seed(rng)) for k in [
        dict(name="CEM on a quadratic", c=quad, iters=5, samples=200, frac=0.1),
        dict(name="CEM with iters 1, 10 samples", c=quad, iters=1, samples=10, frac=0.5),
        *[dict(name=ten, c=quad, iters=2, samples=10, frac=f) for f in (0.27, 0.21, 0.05)],  # round 3/2/0, int 2/2/0, ceil 3/3/1
        dict(name="CEM with 12 samples", c=quad, iters=2, samples=12, frac=0.375),  # 4.5: round (to even) 4, int(x + 0.5) 5
        dict(name="CEM called with its default arguments", c=quad, iters=5, samples=1000, frac=0.1, defaults=True),
        dict(name="CEM on a random quadratic", c=np.round(rng.uniform(0.2, 0.8, 7), 3).tolist(), iters=int(rng.integers(2, 4)),
             samples=int(rng.integers(10, 41)), frac=float(np.round(rng.uniform(0.05, 0.5), 3))),
        dict(name="CEM whose later rounds are worse", iters=3, samples=4, frac=0.5,
             rounds=[[[3.0], [0.0], [2.0], [5.0]], [[1.0], [4.0], [6.0], [7.0]], [[8.0], [9.0], [1.5], [2.5]]])]]
    calls = [("hand", "nearest_goal", (bar, goal)), ("random", "nearest_goal", (o_bar, O_goal)), ("one", "nearest_goal", (o_bar[:1], O_goal[:1])),
             ("choose hand", "choose", (np.array([[100.0, 1.0], [200.0, 2.0], [300.0, 3.0]]), bar, goal)), ("choose random", "choose", (actions, o_bar, O_goal))]
    return dict(calls=[(k, f, a, "") for k, f, a in calls], o_bar=o_bar, O_goal=O_goal, actions=actions, cems=cems)


def _verify_cem(k: dict, r, log: dict) -> None:
    what, iters, samples, frac, cost = k["name"], k["iters"], k["samples"], k["frac"], sandbox.cost_4(k)
    n_elite, calls, elites, x = max(2, int(round(frac * samples))), log["calls"], log["elites"], frac * samples
    for t, e in enumerate(elites):
        expect(len(e) == n_elite, f"{what} (elite_frac {frac:g} x {samples} samples = {x:g}), round {t + 1}: fit got "
               f"{len(e)} elites, expected n_elite = max(2, int(round(elite_frac * samples))) = {n_elite}" + (
                   "; CEM needs at least 2 elites to fit a spread: max(2, ...)" if len(e) < 2 else
                   "; that is int(elite_frac * samples), which truncates: round it" if len(e) == int(x) else
                   "; that rounds halves up: Python's round() rounds them to even, round(4.5) = 4" if x % 1 == 0.5 and len(e) == x + 0.5 else
                   "; that is ceil(elite_frac * samples): round it" if len(e) == math.ceil(x) else ""))
    expect(not (isinstance(r, dict) and "__error__" in r), r.get("__error__") if isinstance(r, dict) else "")
    expect(isinstance(r, dict) and {"x", "cost", "dist"} <= set(r), f"cem should return a dict with keys x, cost, dist, got {kind(r)}")
    expect(log["n_calls"] == iters and all(len(x) == samples for x in calls), f"{what}: cost_fn should be called once per round ({iters} "
           f"rounds) with {samples} samples each; got {log['n_calls']} calls of sizes {[len(x) for x in calls][:8]}")
    expect(log["n_fits"] == iters, f"{what}: dist.fit should be called once per round ({iters}), after scoring it; it was called {log['n_fits']} times")
    dist, rng = plan.ActionDist(np.zeros(7), np.ones(7)), np.random.default_rng(k["seed"])
    for t, (x, e) in enumerate(zip(calls, elites)):  # replayed with "c": round t draws from round t-1's fit
        expect("c" not in k or np.array_equal(dist.sample(rng, samples), x), f"{what}, round {t + 1}: the samples are not "
               f"dist.sample(rng, samples) of the distribution fitted to round {t}'s elite (draw each round from the last fit, with "
               "the rng given, and nothing else from the rng)")
        dist = dist.fit(e) if "c" in k else dist
        got, c = np.sort(cost(np.asarray(e))), np.sort(cost(x))
        expect(np.allclose(got, c[:n_elite]), f"{what}, round {t + 1}: fit got the wrong elite" + (": those are the highest-cost "
               "samples; CEM minimises, so the elite is the lowest cost" if np.allclose(got, c[-n_elite:]) else ": the elite is the "
               "lowest-cost samples of this round"))
    low = np.concatenate([cost(x) for x in calls]).min()
    expect(isinstance(r["cost"], (float, int, np.floating)) and not isinstance(r["cost"], bool), f"{what}: the returned cost should "
           f"be one number (a float), got {kind(r['cost'])}: return float(...)")
    expect(np.isclose(float(r["cost"]), low), f"{what}: the returned cost should be the lowest of all rounds: {vs(r['cost'], low)} "
           "(keep the best sample of every round, not just the last)")
    expect(np.shape(r["x"]) == np.shape(calls[0][0]) and not isinstance(r["x"], str), f"{what}: the returned x should be one sample "
           f"of shape {np.shape(calls[0][0])}, got {kind(r['x'])}")
    expect(np.isclose(float(cost(np.asarray(r["x"], float)[None])[0]), low), f"{what}: returned x does not have the returned cost")
    expect(log["dist"] == len(elites) - 1, f"{what}: the returned dist should be the one fitted to the last round's elite")
    if what == "CEM on a quadratic":
        spread = [float(x[:, [1, 2, 3, 6, 7]].std(0).mean()) for x in calls]  # x, y, z, g, b
        expect(spread[-1] < 0.25 * spread[0], f"CEM does not narrow on a quadratic: the spread of the samples per round is "
               f"{[round(s, 3) for s in spread]} (it should shrink to well under a quarter of the first)")
        expect(float(r["cost"]) < 0.02 and int(r["x"][0]) == 2, f"CEM on a quadratic with its minimum 0 at shape 2: best cost "
               f"{float(r['cost']):.3g} after {iters} x {samples} samples (expected < 0.02)")
    expect("rounds" not in k or float(r["cost"]) == 0.0, "CEM must return the best sample of ALL rounds")


def verify_4(c: dict, ans: dict) -> list[str]:
    def _pair(res, M: int) -> tuple[torch.Tensor, torch.Tensor]:  # nearest_goal's (d, g), checked
        expect(isinstance(res, (tuple, list)) and len(res) == 2 and all(isinstance(v, (torch.Tensor, np.ndarray)) for v in res),
               f"nearest_goal should return (d, g), two tensors, got {kind(res)}" + (f" of {', '.join(map(kind, res))}" if isinstance(res, (tuple, list)) else ""))
        d, g = (get({"v": torch.as_tensor(v)}, "v", (M,), f"{n} (M = {M})") for n, v in zip("dg", res))
        expect(g.dtype == torch.int64, f"g should be int64 indices into O_goal (rows i, the docstring), got dtype {g.dtype}")
        expect(d.dtype == torch.float64, f"d should be float64 distances (the docstring), got {d.dtype}: compute the distances in float64")
        return d, g

    def _chosen(res, A: int, D: int) -> tuple[np.ndarray, int, float]:  # choose's (a_m*, g_m*, d_m*), checked
        expect(isinstance(res, (tuple, list)) and len(res) == 3, f"choose should return (a_star, g_star, d_star), got {kind(res)}"
               + (f" of length {len(res)}" if isinstance(res, (tuple, list)) else ""))
        a_s, g_s, d_s = (v.numpy() if isinstance(v, torch.Tensor) else np.array([]) if isinstance(v, str) else np.asarray(v) for v in res)
        expect(np.size(a_s) == A, f"a_m* should be the chosen action, {A} numbers, got {kind(res[0])}")
        expect(np.size(g_s) == 1 and g_s.dtype.kind in "iu", f"g_m* should be an index: the row number i of the goal object in O_goal "
               f"(an int), got {kind(res[1])}" + (" of dtype " + str(g_s.dtype) if np.size(g_s) == 1 else
                                                 ": return g[m*], not the row O_goal[g[m*]]" if np.size(g_s) == D else ""))
        expect(np.size(d_s) == 1, f"d_m* should be one distance (a float), got {kind(res[2])}")
        return a_s.astype(float).reshape(-1), int(g_s.reshape(-1)[0]), float(d_s.astype(float).reshape(-1)[0])

    d, g = _pair(get(ans, "hand"), 3)
    want_d, want_g = torch.tensor([2 ** 0.5, 0.5, 5.0], dtype=torch.float64), [1, 2, 0]
    expect(g.tolist() == want_g, f"goals (0,0), (10,0), (0,10); o_bar (9,1), (0,9.5), (4,3): nearest goals should be g = {want_g}, "
           f"got {g.tolist()}" + (" (that is the farthest: argmin, not argmax)" if g.tolist() == [2, 1, 2] else ""))
    expect(close(d, want_d, 1e-6), f"d should be ||o_g^goal - o_bar||_2 = {[round(v, 4) for v in want_d.tolist()]}, got "
           f"{[round(float(v), 4) for v in d]}" + (" (that is the squared distance; line 12 takes the L2 norm itself)" if close(d, want_d ** 2, 1e-6) else ""))
    (M, D), R = c["o_bar"].shape, c["O_goal"].shape[0]
    d, g = _pair(get(ans, "random"), M)
    rd, rg = plan.nearest_goal(c["o_bar"], c["O_goal"])
    expect(torch.equal(g.long(), rg) and close(d, rd, 1e-5), f"on random vectors (M = {M}, R = {R}, D = {D}) nearest_goal differs "
           f"from Algorithm 1: {int((g.long() != rg).sum())} goals wrong")
    expect(int(_pair(get(ans, "one"), 1)[1][0]) == 0, "with M = 1 and R = 1, g should be [0]")
    a_s, g_s, d_s = _chosen(get(ans, "choose hand"), 2, 2)
    expect(np.allclose(a_s, [200.0, 2.0]), f"d_m = (1.41, 0.5, 5): m* = argmin_m d_m = 1, so a_m* = [200.0, 2.0], got {a_s.tolist()}")
    expect(g_s == 2 and abs(d_s - 0.5) < 1e-6, f"a_m* = action 1 places its block nearest goal object 2 at d = 0.5; got g_m* = {g_s}, "
           f"d_m*: {vs(d_s, 0.5)}")
    a_s, g_s, d_s = _chosen(get(ans, "choose random"), 8, D)
    m = int(torch.argmin(rd))
    expect(np.allclose(a_s, c["actions"][m]) and g_s == int(rg[m]) and abs(d_s - float(rd[m])) < 1e-5, f"on random vectors (M = {M}) "
           f"choose differs from Algorithm 1: expected m* = {m}, g_m* = {int(rg[m])}")
    for i, k in enumerate(c["cems"]):
        _verify_cem(k, ans.get(f"cem {i}"), get(ans, f"cem {i} log"))
    return ["nearest_goal hand case (float64 d, int64 g)", "nearest_goal matches Algorithm 1 on random vectors", "choose: argmin",
            "choose matches Algorithm 1", "CEM elites (round, halves to even, not int or ceil), draws, best of all rounds, last fit",
            "CEM's default arguments", "CEM narrows on a quadratic"]


# -- Exercise 5: the tower metric ------------------------------------------------------------------
def cases_5(rng) -> dict:
    def _b(shape="cube", pos=(0, 0, 0), rgb=(0.5, 0.5, 0.5), quat=(1, 0, 0, 0)) -> dict:  # a data.Block, as a dict
        return dict(shape=shape, pos=[float(v) for v in pos], quat=[float(v) for v in quat], rgb=[float(v) for v in rgb])
    cube = lambda x, rgb=(0.5, 0.5, 0.5), q=(1, 0, 0, 0): _b("cube", (x, 0, 0), rgb, q)
    rand = lambda n: [_b(("cube", "horizontal_rectangle", "tetrahedron")[int(rng.integers(3))], rng.normal(0, 0.4, 3),
                         rng.uniform(0, 1, 3)) for _ in range(n)]
    near = lambda bs: [dict(b, pos=(np.array(b["pos"]) + rng.normal(0, 0.15, 3)).tolist()) for b in bs]
    builds = []
    for n in (3, 4, 5, 6):  # near-goal builds, shuffled: the matches' indices into the whole built list
        goal = rand(n)
        builds.append((goal, [near(goal)[i] for i in rng.permutation(n)], float(rng.choice([0.05, 0.2, 0.5]))))
    goal = rand(4)
    builds += [(goal, near(goal)[:3], 10.0), (rand(3), rand(5), 2.0), (rand(4), rand(4), float(rng.uniform(0.05, 2)))]  # one unmatched
    err = [(_b(rgb=(1, 0, 0)), _b(pos=(0, 0, 0.3), rgb=(0.4, 0, 0))), (_b(rgb=(1, 0, 0)), _b(pos=(0, 0, 0.3), rgb=(0.7, 0, 0))),
           (cube(1.0), cube(1.0, q=(0.8, 0, 0, 0.6)))]  # 0.03 + 0.12, 0.03 + 0.03, orientation only
    greedy, shapes = ([cube(0.0), cube(1.0)], [cube(-1.0), cube(0.6)]), ([_b("cube"), _b("tetrahedron", (1, 0, 0))], [_b("cube", (1, 0, 0)), _b("tetrahedron")])
    three = ([cube(0.0), cube(1.0), cube(2.0)], [cube(2.1), cube(-0.2), cube(1.05)])  # greedy: built 1, 2, 0
    goal, built = [cube(0.0), cube(1.0, rgb=(0.1, 0.9, 0.2))], [_b("cube", (1.5, 0.5, 0.5), (0.1, 0.9, 0.2)), _b("cube", (0.5, 0.5, -0.5))]  # 0.25 each
    calls = [(f"err {i}", "block_error", a, b) for i, (a, b) in enumerate(err)] + [(f"err {i} swapped", "block_error", b, a) for i, (a, b) in enumerate(err)]
    calls = [(k, f, (a, b)) for k, f, a, b in calls] + [(f"match {k}", "match_blocks", v) for k, v in
                                                     (("greedy", greedy), ("three", three), ("shapes", shapes), ("empty goal", ([], built)))]
    calls += [(k, "score_build", args) for k, args in [("score greedy", (*greedy, 0.5)), ("score shapes", (*shapes, 0.2)),
              ("score second shape", ([cube(0.0), cube(1.0)], [cube(0.0), _b("tetrahedron", (1, 0, 0))], 0.5)),
              ("strict 0.25", (goal, built, 0.25)), ("strict 0.26", (goal, built, 0.26)), ("strict 0.26 reversed", (goal, built[::-1], 0.26)),
              ("default", ([cube(0.0)], [_b(pos=(0, 0, 0.8))])), ("single", ([cube(0.0)], [cube(0.1)], 0.2)), ("empty", ([], [], 0.2)),
              ("empty build", (goal, [], 10.0)), ("missing", (goal, built[:1], 10.0)), ("extra", (goal, built + [_b(pos=(3, 0, 0))], 10.0))]
              + [(f"build {i}", b) for i, b in enumerate(builds)]]
    return dict(calls=[(*x, "blocks") for x in calls], builds=builds)


def verify_5(c: dict, ans: dict) -> list[str]:
    e = get(ans, "err 0")
    expect(isinstance(e, (float, np.floating)) and np.asarray(e).dtype == np.float64, f"block_error should return a float (float64), got {kind(e)}")
    hint = {0.45: "that is the sum over xyz and rgb; the metric takes the mean of each", 0.075: "one mean over all six numbers; the "
            "metric takes the mean over xyz plus the mean over rgb", 0.03: "position only: the colour term is missing",
            0.12: "colour only: the position term is missing", 0.15 ** 0.5: "the root of the error; the metric squares"}
    expect(abs(e - 0.15) < 1e-9, f"block_error: z differs by 0.3 and red by 0.6, 0.3^2/3 + 0.6^2/3: {vs(e, 0.15)}"
           + "".join(f" ({h})" for v, h in hint.items() if abs(e - v) < 1e-9))
    expect(abs(get(ans, "err 1") - 0.06) < 1e-9, f"block_error: z and red differ by 0.3: {vs(get(ans, 'err 1'), 0.06)}")
    expect(abs(get(ans, "err 2")) < 1e-12, "block_error should ignore orientation (quat)")
    expect(all(abs(get(ans, f"err {i} swapped") - get(ans, f"err {i}")) < 1e-12 for i in range(3)), "block_error should be symmetric")

    def answer(key, n: int | None = None):  # match_blocks (n: the goal's blocks) or score_build
        r = get(ans, key)
        expect(isinstance(r, list) and len(r) == n and all(isinstance(x, dict) for x in r) if n is not None else
               isinstance(r, dict) and {"success", "max_error", "shapes_ok", "matches"} <= set(r),
               f"match_blocks should return one dict per goal block ({n}), got {kind(r)}" if n is not None else
               f"score_build should return a dict with success, max_error, shapes_ok, matches; got {kind(r)}")
        return r
    m = answer("match greedy", 2)
    got = [(x.get("goal"), x.get("built")) for x in m]
    expect(got == [(0, 1), (1, 0)], f"goal cubes at x = 0, 1; built at x = -1, 0.6: greedy matching gives (goal, built) = [(0, 1), "
           f"(1, 0)], got {got}" + (": that is the optimal assignment; the metric is greedy, each goal block in goal order takes the "
                                    "nearest REMAINING built block" if got == [(0, 0), (1, 1)] else
                                    ": a built block was matched twice; each is matched at most once" if got == [(0, 1), (1, 1)] else ""))
    expect(abs(m[0]["error"] - 0.12) < 1e-9 and abs(m[1]["error"] - 4 / 3) < 1e-9 and m[0].get("same_shape") is True, "match errors "
           f"should be 0.12 and 1.333, same_shape True; got {[(round(float(x['error']), 4), x.get('same_shape')) for x in m]}" + (
               ": two cubes have the same shape; compare the shapes with ==, equal strings need not be the same object (is)"
               if m[0].get("same_shape") is False else ""))
    got = [x.get("built") for x in answer("match three", 3)]
    expect(got == [1, 2, 0], f"goal cubes at x = 0, 1, 2; built at x = 2.1, -0.2, 1.05: the matches should name built blocks 1, 2, 0 "
           f"(indices into the whole built list), got {got}" + (": those are indices into the list of blocks left" if got == [1, 1, 0] else ""))
    got = [x.get("built") for x in answer("match shapes", 2)]
    expect(got == [1, 0], "matching uses the error alone (position and colour), not the shape: goal 0 at x = 0 should take built 1 "
           f"at x = 0 whatever its shape; got {got}")
    s = answer("score greedy")
    expect(not s["success"] and abs(s["max_error"] - 4 / 3) < 1e-9, f"that greedy build has max error 1.333 and fails at threshold "
           f"0.5; got success {s['success']}, max_error {float(s['max_error']):.4g}")
    expect(abs(answer("strict 0.25")["max_error"] - 0.25) < 1e-9, f"every matched error is 0.25 here, got {answer('strict 0.25')['max_error']}")
    for key, success, msg in [("score shapes", False, "positions exact but the shapes swapped: the build must fail (every pair needs the same shape)"),
                              ("score second shape", False, "the first pair the same shape, the second not: the build must fail (every "
                               "matched pair, not the first alone, needs the same shape)"),
                              ("strict 0.25", False, "max error 0.25 at threshold 0.25 must fail: success needs error < threshold (strictly)"),
                              ("strict 0.26", True, "max error 0.25 at threshold 0.26 should succeed"),
                              ("strict 0.26 reversed", True, "reordering the built blocks must not change the score"),
                              ("default", False, "score_build(goal, built) with the threshold left out: max error 0.213 must fail at the "
                               "default threshold 0.2 (the signature's threshold: float = 0.2)"),
                              ("single", True, "one goal block and one built block 0.1 from it (error 0.0033) should succeed at threshold 0.2"),
                              ("missing", False, "a build with fewer blocks than the goal must fail"),
                              ("extra", False, "a build with more blocks than the goal must fail (shapes_ok needs len(built) == len(goal))")]:
        expect(bool(answer(key)["success"]) == success, msg)
    s = answer("missing")
    expect(s["matches"][1]["built"] is None and s["matches"][1]["error"] == math.inf, "a goal block left without a built block gets "
           f"built None and error inf; got built {s['matches'][1]['built']}, error {s['matches'][1]['error']}")
    expect(s["max_error"] == math.inf, f"max_error is the largest error over all goal blocks, so inf when one is left unmatched; got {s['max_error']}")
    answer("match empty goal", 0)
    for key, want in (("empty", (True, 0.0)), ("empty build", (False, math.inf))):
        got = answer(key)["success"], answer(key)["max_error"]
        expect(got == want, f"{'an empty goal, no blocks built' if want[0] else 'no blocks built'}: success, max_error should be {want}, got {got}")
    for i, (goal, built, t) in enumerate(c["builds"]):
        want, got = plan.score_build(*sandbox.blocks(goal, built), t), answer(f"build {i}")
        key = lambda r: (r["success"], r["shapes_ok"], [x.get("built") for x in r["matches"]])
        ok = key(got) == key(want) and (got["max_error"] == want["max_error"] or abs(got["max_error"] - want["max_error"]) < 1e-9)
        expect(ok, f"a random build of {len(built)} blocks against a goal of {len(goal)} at threshold {t:.3g}: success/max_error/matched "
               + ", reference plan.score_build ".join(f"{r['success']}/{r['max_error']:.4g}/{key(r)[2]}" for r in (got, want)))
    return ["block_error (float64)", "greedy matching in goal order, indices into built", "shape check (every pair, ==)", "strict threshold",
            "default threshold", "empty, single, missing and extra blocks (max_error inf)", "inputs left unchanged",
            "matches plan.score_build on random builds"]


# -- Exercise 6: open-ended; this checks only that the script's variants are wired -----------------
def cases_6(rng) -> dict:
    g = torch.Generator().manual_seed(_seed(rng))
    return dict(seed=_seed(rng), S0=torch.rand(2, 3, 3, 64, 64, generator=g), I1=torch.rand(2, 3, 64, 64, generator=g),
                valid=torch.tensor([[True, True, True], [True, True, False]]))


def verify_6(c: dict, ans: dict) -> list[str]:
    names = get(ans, "variants")
    expect(isinstance(names, list) and names, f"VARIANTS should map variant names to train.O2P2 classes; got {kind(names)}"
           + (" (empty)" if isinstance(names, list) else ""))
    missing = [n for n in ("physics", "nophysics") if n not in names]
    expect(not missing, f"VARIANTS lacks {', '.join(missing)}: the table compares physics with nophysics")
    torch.manual_seed(c["seed"])
    with torch.no_grad():
        want = sandbox.model_3()(c["S0"], c["valid"])
    for name in names:
        expect(get(ans, f"subclass {name}"), f"variant {name} is not a subclass of train.O2P2")
        r = get(ans, f"run {name}")
        expect(isinstance(r, dict) and all(isinstance(r.get(k), torch.Tensor) for k in ("O", "O_bar", "I0_hat", "I1_hat")),
               f"variant {name}: forward lacks O, O_bar, I0_hat or I1_hat")
        if name in ("physics", "nophysics"):  # the two the table compares: the same start, exercise 3's routing
            expect(close(r["O"], want["O"]) and close(r["I0_hat"], want["I0_hat"]), f"variant {name}: f_percept or f_render do not "
                   "start from train.O2P2's weights for the same seed")
            expect(name == "nophysics" or not torch.equal(r["O_bar"], r["O"]), "variant physics: O_bar equals O (are the two swapped?)")
            expect(name == "nophysics" or close(r["I1_hat"], want["I1_hat"]), "variant physics: its forward differs from train.O2P2's")
            expect(name == "physics" or torch.equal(r["O_bar"], r["O"]), "variant nophysics: O_bar should equal O (f_physics the identity)")
            expect(r["by_L_physics"] == 0, f"variant {name}: L_physics should not reach f_percept")
    return [f"variants {', '.join(names)} build and run; physics is train.O2P2 and nophysics its O_bar = O, both routing L_physics as described"]


# -- The runner ------------------------------------------------------------------------------------
CHECKS = {  # n: (title, exercise file)
    1: ("Sec. 2.2  the pairwise physics sum", "ex1_physics.py"), 2: ("Sec. 2.3  the heatmap composite", "ex2_composite.py"),
    3: ("Sec. 2.4  module-wise supervision", "ex3_supervision.py"), 4: ("Sec. 2.5  Algorithm 1 lines 11-14 and CEM", "ex4_planning.py"),
    5: ("Sec. 3.2  the tower metric", "ex5_metric.py"), 6: ("open-ended: physics or not (wiring only)", "ex6_ablation.py")}
CASES, VERIFY = ({n: globals()[f"{step}_{n}"] for n in CHECKS} for step in ("cases", "verify"))  # cases_N, verify_N


class Parser(argparse.ArgumentParser):
    def error(self, message):  # a bad command line: one line, status 2
        self.exit(2, f"{self.prog}: {printable(message)}\n")


def main(argv=None) -> int:
    p = Parser(prog="python -m assignments.check", description="Check a course assignment (see assignments/README.md).")
    p.add_argument("n", nargs="?", default="all", help="exercise number 1-6, or all (default)")
    p.add_argument("--reference", action="store_true", help="check the project's own code instead of your file")
    p.add_argument("--file", default=None, help="check this file instead of assignments/exN_*.py")
    p.add_argument("--seed", type=int, default=None, help="the random cases' seed (default: a fresh one, printed with a FAIL)")
    p.add_argument("--timeout", type=float, default=TIMEOUT, help="seconds each exercise's process may take")
    a = p.parse_args(argv)
    ns = list(CHECKS) if a.n == "all" else [int(a.n)] if a.n.isdigit() and int(a.n) in CHECKS else p.error(f"no exercise {a.n!r}: choose 1-6 or all")
    if a.file and (len(ns) != 1 or not Path(a.file).is_file()) or not a.timeout > 0:
        p.error("--timeout must be a positive number of seconds" if not a.timeout > 0 else "--file needs one exercise number" if len(ns) != 1
                else f"no file {a.file}: give the path of your copy of exercise {ns[0]}")
    if ABI < 6:
        print("isolation: audit hook only (no Landlock on this kernel)" if not ABI else f"isolation: Landlock ABI {ABI}, which guards files "
              "but not signals (ABI 6): your code could stop the grader")
    all_ok = True
    for n in ns:
        ok, msg, dt = grade(n, a.file, a.reference, a.seed, a.timeout)
        src = "reference (the project's code)" if a.reference and n < 6 else printable(a.file or f"assignments/{CHECKS[n][1]}")
        print(f"exercise {n}  {CHECKS[n][0]}  [{src}]\n  {'PASS' if ok else 'FAIL'}  {msg}  (checked in {dt:.2f} s)", flush=True)
        all_ok &= ok
    if 6 in ns:
        print("  exercise 6 itself: python -m assignments.ex6_ablation (~8.5 min on 2 cores), then answer its questions in assignments/README.md")
    return 0 if all_ok else 1


if __name__ == "__main__":
    sys.exit(main())
