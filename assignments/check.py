"""The grader of the course assignments: PASS, or FAIL and what is wrong in a line or two.

    python -m assignments.check 3                # exercise 3 against assignments/ex3_supervision.py
    python -m assignments.check 3 --reference    # ... against the project's own code (it passes)
    python -m assignments.check 3 --file my.py   # ... against another copy of the exercise
    python -m assignments.check                  # exercises 1-5, then the wiring of exercise 6
    python -m assignments.check 5 --seed 1234    # the random cases of an earlier run, to replay a FAIL

As in real autograders, the graded code runs in a process apart from the grader.  This process
draws the cases (hand-made ones, and random ones from --seed, fresh each run), runs each exercise
in a child process (assignments/sandbox.py) with a time limit, reads back what the student's code
computed, computes the reference answers itself and gives the verdict.  Nothing the student's file
does in its own process (exit, atexit, printing, patching the grader, reading the stack) can change
the verdict, and a hang, an exit or a crash is a FAIL that names it.  Per exercise: ``cases_N``
(parent), ``answer_N`` (the child's probes beyond the cases' plain calls), ``verify_N`` (parent).
Exit status 0 when every checked exercise passes, 1 otherwise, 2 for a bad command line.
"""
from __future__ import annotations

import argparse
import importlib
import math
import os
import secrets
import signal
import sys
import tempfile
import time
import types
from pathlib import Path

import numpy as np
import torch

from assignments import sandbox
from assignments.sandbox import Answers, encode

HERE = Path(__file__).resolve().parent
TIMEOUT = 60.0  # seconds a child may take (--timeout)
_core = getattr(np, "_core", None) or np.core  # numpy 2, numpy 1
SAFE = [_core.multiarray._reconstruct, _core.multiarray.scalar, np.ndarray, np.dtype, bytes] + [  # what answers may hold
    getattr(np.dtypes, n) for n in dir(np.dtypes) if n.endswith("DType") and n not in ("ObjectDType", "StringDType", "VoidDType")]


class Fail(Exception):
    """A failed check: its message is what the student reads."""


def expect(ok, msg: str) -> None:
    if not ok:
        raise Fail(msg)


def close(a, b, tol: float = 1e-5) -> bool:
    a, b = torch.as_tensor(a).double(), torch.as_tensor(b).double()
    return a.shape == b.shape and bool(torch.isfinite(a).all()) and bool(((a - b).abs() <= tol * (1 + b.abs())).all())


def worst(a, b) -> str:
    """Where a differs most from b: 'max |difference| 0.31 at [1, 2, 0]'."""
    diff = torch.nan_to_num((torch.as_tensor(a).double() - torch.as_tensor(b).double()).abs(), nan=math.inf)
    return f"max |difference| {float(diff.max()):.3g} at {[int(x) for x in np.unravel_index(int(diff.argmax()), diff.shape)]}"


def kind(x) -> str:
    """'a tensor of shape (6,)', 'a float', 'None', 'a Spy': what a value is, for a message."""
    if isinstance(x, (torch.Tensor, np.ndarray)):
        return f"a {'tensor' if isinstance(x, torch.Tensor) else 'numpy array'} of shape {tuple(x.shape)}"
    return "a " + x[8:-1] if isinstance(x, str) and x.startswith("<object ") else "None" if x is None else f"a {type(x).__name__}"


def get(ans: dict, key: str, shape=None, what: str = ""):
    """The student's answer ``key`` (with ``shape``: a tensor of that shape); a FAIL where the child caught an exception."""
    v = ans.get(key, {"__error__": f"the child sent no answer for {key!r}"})
    if isinstance(v, dict) and "__error__" in v:
        raise Fail(v["__error__"])
    if shape is not None:
        expect(isinstance(v, torch.Tensor), f"{what} should be a torch.Tensor, got {kind(v)}")
        expect(tuple(v.shape) == tuple(shape), f"{what} has shape {tuple(v.shape)}, expected {tuple(shape)}")
    return v


def same(ans: dict, key: str, want: torch.Tensor, what: str, msg: str, tol: float = 1e-5) -> torch.Tensor:
    """The student's tensor ``key``, which must have want's shape and values; else FAIL with msg and the worst difference."""
    got = get(ans, key, want.shape, what)
    expect(close(got, want, tol), f"{msg} ({worst(got, want)})")
    return got


# -- The parent: a child with a time limit, its answers, the verdict -------------------------------
def run_child(n: int, cases: dict, file: str | None, reference: bool, timeout: float) -> dict:
    """The child's answers, or a Fail that names what happened to it."""
    with tempfile.TemporaryDirectory(prefix="o2p2_check_") as tmp:
        t = Path(tmp)
        torch.save(cases, t / "cases.pt")
        cmd = ["--child", str(n), "--cases", str(t / "cases.pt"), "--answers", str(t / "answers.pt"), "--status", str(t / "status")] \
            + (["--file", str(Path(file).resolve())] if file else []) + ["--reference"] * reference
        try:
            code = sandbox.run(cmd, str(t / "log"), timeout)  # forked from a process that imported torch once
        except RuntimeError as e:
            raise Fail(str(e))
        phase = ((t / "status").read_text().split() if (t / "status").exists() else []) or ["starting"]
        if phase[-1] == "answered" and code is not None:
            try:
                with torch.serialization.safe_globals(SAFE):
                    return torch.load(t / "answers.pt", weights_only=True)
            except Exception as e:
                raise Fail(f"the answers of your code's process could not be read ({type(e).__name__}): it wrote over them")
        when = {"importing": "while being imported", "running": "while running your code"}.get(phase[-1], "while starting")
        expect(code is not None, f"timed out after {timeout:g} s {when} (an endless loop? --timeout changes the limit)")
        if code < 0:
            raise Fail(f"was killed by {signal.Signals(-code).name} {when}" + (" (out of memory?)" if code == -9 else ""))
        tail = (t / "log").read_bytes().decode(errors="replace").strip().splitlines()[-1:] or [""]
        raise Fail(f"exited with status {code} {when}, before sending its answers" + (f"; its last line: {tail[0][:200]}" if code else ""))


def grade(n: int, file: str | None = None, reference: bool = False, seed: int | None = None,
          timeout: float = TIMEOUT) -> tuple[bool, str, float]:
    """(passed, message, seconds) of exercise n: cases from ``seed``, answers from a child, the verdict here."""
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
        text = str(e).strip().splitlines()[0][:200] if str(e).strip() else ""
        ok, msg = False, (f"the checker could not use what your code returned ({type(e).__name__}{': ' + text if text else ''}): "
                          "check the types and shapes your functions return against their docstrings")
    return ok, msg + ("" if ok else f"  [random cases: --seed {seed}]"), time.perf_counter() - t0


def _seed(rng) -> int:
    return int(rng.integers(2 ** 31))


def _padding(rng, B: int, N: int) -> torch.Tensor:
    v = torch.from_numpy(rng.random((B, N)) < 0.7)
    v[:, 0] = True
    return v


# -- Exercise 1: the pairwise physics sum ----------------------------------------------------------
def cases_1(rng) -> dict:
    import physics
    D, g = 6, torch.Generator().manual_seed(_seed(rng))
    torch.manual_seed(_seed(rng))
    O, valid = torch.randn(3, 4, D, generator=g), torch.tensor([[1, 1, 1, 1], [1, 1, 1, 0], [1, 0, 0, 0]]).bool()
    B, N, garbage = int(rng.integers(2, 5)), int(rng.integers(3, 7)), {}
    for name, fill in {"100": 100.0, "-1e4": -1e4, "random values of size ~1e4": None, "inf": math.inf}.items():
        garbage[name] = O.clone()
        garbage[name][~valid] = torch.randn(garbage[name][~valid].shape, generator=g) * 1e4 if fill is None else fill
    return dict(D=D, state=physics.Physics(D, 16).state_dict(), O=O, valid=valid, garbage=garbage, Or=torch.randn(B, N, D, generator=g),
                vr=_padding(rng, B, N), perm=torch.from_numpy(rng.permutation(4)), big=torch.randn(6, 8, D, generator=g))


def answer_1(sol, c: dict, ans: Answers) -> None:
    f = ans.call("init", "Physics(D, hidden)", sol.Physics, c["D"], 16)
    if f is None or ans.call("load", "load_state_dict", lambda: (f.load_state_dict(c["state"]), 0)[1]) is None:
        return
    O, valid = c["O"], c["valid"]
    out = ans.call("all", "Physics.forward", f, O, None)
    ans["graph"] = bool(isinstance(out, torch.Tensor) and out.requires_grad)
    for key, args in [("one", (O[:, :1], None)), ("pad", (O, valid)), ("random", (c["Or"], c["vr"])), ("solo", (O[1:2], valid[1:2])),
                      ("perm", (O[:, c["perm"]], valid[:, c["perm"]]))] + [("garbage " + k, (v, valid)) for k, v in c["garbage"].items()]:
        ans.call(key, "Physics.forward", f, *args)

    def grads():  # the parameters' gradients, with inf in the padded slots
        f(c["garbage"]["inf"], valid)[valid].sum().backward()
        return [p.grad if p.grad is not None else torch.zeros_like(p) for p in f.parameters()]
    ans.call("grads", "Physics.forward (its backward pass)", grads)
    n = [0, 0]  # the loop rule: the MLPs run as many times for 6 scenes of 8 as for 3 of 4
    for i, m in enumerate((f.f_trans, f.f_interact)):
        m.register_forward_hook(lambda *a, i=i: n.__setitem__(i, n[i] + 1))

    def calls(O, v):
        n[:] = [0, 0]
        with torch.no_grad():
            f(O, v)
        return list(n)
    ans.call("calls small", "Physics.forward", calls, O, valid)
    ans.call("calls big", "Physics.forward", calls, c["big"], torch.ones(6, 8, dtype=torch.bool))


def verify_1(c: dict, ans: dict) -> list[str]:
    import physics
    ref = physics.Physics(c["D"], 16)
    ref.load_state_dict(c["state"])
    O, valid, pad = c["O"], c["valid"], ~c["valid"]
    B, N, D = O.shape
    get(ans, "init"), get(ans, "load")
    with torch.no_grad():
        want_all, want, want_r = ref(O), ref(O, valid), ref(c["Or"], c["vr"])
        trans, self_pair = ref.f_trans(O), ref.f_interact(torch.cat([O, O], -1))
        one_scene = ref(O.reshape(1, B * N, D)).reshape(B, N, D)
    out_all = get(ans, "all", (B, N, D), "O_bar = forward(O, None)")
    expect(ans.get("graph"), "O_bar has no graph (requires_grad is False): do not detach or use torch.no_grad")
    if not close(out_all, want_all):
        hint = ("the sum includes j == k: leave each object's pair with itself out" if close(out_all, want_all + self_pair)
                else "the residual + o_k is missing" if close(out_all, want_all - O)
                else "the f_trans(o_k) term is missing" if close(out_all, want_all - trans)
                else f"all {B * N} objects of the batch were summed as one scene: pairs stay inside a scene"
                if close(out_all, one_scene) else "check the order [o_k, o_j] in f_interact's input, the sum over j and the terms")
        raise Fail(f"all objects valid: O_bar differs from the reference physics.Physics ({worst(out_all, want_all)}); {hint}")
    same(ans, "one", trans[:, :1] + O[:, :1], "forward(O[:, :1])", "a scene of one object should give f_trans(o_0) + o_0 (no pairs to sum)")
    out = get(ans, "pad", (B, N, D), "O_bar = forward(O, valid)")
    expect(not close(out, want_all), "valid is ignored: padded objects take part in the sums and are changed")
    expect(torch.equal(out[pad], O[pad]), f"padded objects must come back unchanged (O_bar = O there), but {worst(out[pad], O[pad])}")
    expect(close(out[valid], want[valid]), f"with padding, the real objects differ from the reference ({worst(out[valid], want[valid])}): "
           "a padded o_j must not enter sum_j f_interact(o_k, o_j)")
    got, v = get(ans, "random", want_r.shape, "forward on a random batch"), c["vr"]
    expect(close(got[v], want_r[v]) and torch.equal(got[~v], c["Or"][~v]), f"on a random batch {tuple(want_r.shape)} with random "
           f"padding, O_bar differs from the reference ({worst(got, want_r)})")
    for name, O2 in c["garbage"].items():
        out2 = get(ans, "garbage " + name, (B, N, D), f"forward with {name} in the padded slots")
        expect(close(out2[valid], out[valid]), f"writing {name} into the padded slots changed the real objects' O_bar "
               f"({worst(out2[valid], out[valid])})" + (": multiplying by a 0/1 mask makes inf * 0 = nan; pick the pairs with "
                                                         "torch.where" if name == "inf" else ": padded objects must change nothing"))
        expect(torch.equal(out2[pad], O2[pad]), f"with {name} in the padded slots, they must come back unchanged")
    ref(c["garbage"]["inf"], valid)[valid].sum().backward()
    got_g, want_g = get(ans, "grads"), [p.grad for p in ref.parameters()]
    expect(all(bool(torch.isfinite(g).all()) for g in got_g), "with inf in a padded slot, the MLPs' gradients are NaN or inf: the "
           "padded vectors still enter f_trans or f_interact (their outputs are dropped, but inf * 0 = nan in the backward pass); "
           "replace them first, torch.where(valid[..., None], O, 0)")
    expect(len(got_g) == len(want_g) and all(close(a, b, 1e-4) for a, b in zip(got_g, want_g)),
           "the gradients of f_trans and f_interact differ from the reference's")
    same(ans, "perm", out[:, c["perm"]], "forward(O[:, p])", f"not permutation-equivariant: f(O[:, p]) != f(O)[:, p] for p = {c['perm'].tolist()}")
    same(ans, "solo", out[1:2], "forward(O[1:2])", "a scene's O_bar depends on the other scenes of the batch: sum over objects, not scenes")
    small, big = get(ans, "calls small"), get(ans, "calls big")
    expect(small == big, f"f_trans and f_interact ran {small} times for 3 scenes of 4 objects and {big} times for 6 scenes of 8: no "
           "Python loop over scenes, objects or pairs (reduce and recursion included); one call on all pairs at once")
    return ["matches physics.Physics on random weights", "one object", "padding ignored and passed through", "a random batch",
            "garbage in padded slots (inf too) changes nothing, gradients included", "permutation equivariance",
            "scenes independent", "no loop (MLP calls independent of B and N)"]


# -- Exercise 2: the heatmap composite -------------------------------------------------------------
PADS = [("A 7, H -100", 7.0, -100.0, 0.0), ("A 7, H +inf", 7.0, math.inf, 0.0), ("A 7, H 1000, the real H + 1000", 7.0, 1000.0, 1000.0),
        ("A inf, H 0", math.inf, 0.0, 0.0)]  # what a padded slot holds


def cases_2(rng) -> dict:
    g = torch.Generator().manual_seed(_seed(rng))
    bw, near = torch.stack([torch.zeros(3, 2, 2), torch.ones(3, 2, 2)])[None], torch.zeros(1, 2, 1, 2, 2)  # black, white
    near[0, 1, 0, 0, 0] = -50.0  # object 1 far nearer at pixel (0, 0)
    A, H = torch.rand(2, 3, 3, 4, 5, generator=g), torch.randn(2, 3, 1, 4, 5, generator=g) * 3
    A1, H1, valid = torch.rand(2, 1, 3, 4, 5, generator=g), torch.randn(2, 1, 1, 4, 5, generator=g), torch.tensor([[1, 1, 0], [1, 0, 0]]).bool()
    B, N = int(rng.integers(1, 4)), int(rng.integers(2, 6))
    Ar, Hr, vr = torch.rand(B, N, 3, 6, 7, generator=g), torch.randn(B, N, 1, 6, 7, generator=g) * 5, _padding(rng, B, N)
    calls = [("one", (A1, H1, None)), ("equal", (bw, torch.zeros(1, 2, 1, 2, 2), None)), ("near", (bw, near, None)),
             ("white", (torch.ones_like(A), H, None)), ("shift", (A, H + 1000.0, None)), ("random", (A, H, None)), ("random padded", (Ar, Hr, vr))]
    for name, a_fill, h_fill, shift in PADS:
        A2, H2 = A.clone(), H.clone() + shift
        A2[~valid], H2[~valid] = a_fill, h_fill
        calls.append(("pad " + name, (A2, H2, valid)))
    return dict(calls=[(k, "composite", args, "") for k, args in calls], A1=A1, A=A, H=H, valid=valid, Ar=Ar, Hr=Hr, vr=vr)


def _weighted(out: torch.Tensor) -> torch.Tensor:  # a loss whose gradient differs at every pixel
    return (out * torch.linspace(0, 1, out.numel()).view(out.shape)).sum()


def answer_2(sol, c: dict, ans: Answers) -> None:
    def grads():
        A, H = c["A"].clone().requires_grad_(), c["H"].clone().requires_grad_()
        out = sol.composite(A, H, c["valid"])
        return None if not out.requires_grad else (_weighted(out).backward(), [A.grad, H.grad])[1]
    ans.call("grads", "composite (its backward pass)", grads)


def verify_2(c: dict, ans: dict) -> list[str]:
    import render
    ref, A1 = render.composite, c["A1"]
    same(ans, "one", A1[:, 0], "composite(A (2, 1, 3, 4, 5), H (2, 1, 1, 4, 5))", "one object: the composite should be its image A_0 whatever H_0 says")
    out = get(ans, "equal", (1, 3, 2, 2), "composite of two objects")
    expect(close(out, torch.full((1, 3, 2, 2), 0.5)), "two objects with equal heatmaps should average their images (0.5 everywhere "
           f"for black and white), got {out[0, 0].tolist()}")
    out, want = get(ans, "near", (1, 3, 2, 2), "composite of two objects"), torch.tensor([[1.0, 0.5], [0.5, 0.5]])
    expect(close(out[0, 0], want, 1e-4), f"H_1 = -50 at pixel (0, 0) (object 1 white, nearer there): expected {want.tolist()}, got "
           f"{[[round(float(v), 3) for v in r] for r in out[0, 0]]}" + (": the object with the HIGHER heatmap won; lower H means "
           "nearer, the weights are softmax(-H)" if close(out[0, 0], torch.tensor([[0.0, 0.5], [0.5, 0.5]]), 1e-4) else ""))
    same(ans, "white", torch.ones(2, 3, 4, 5), "composite of white objects", "white objects should compose to white: the weights "
         "must sum to 1 over the objects (dim 1) at every pixel")
    want = ref(c["A"], c["H"])
    same(ans, "shift", want, "composite(A, H + 1000)", "H + 1000 must give the same composite as H (the softmax is shift-invariant): "
         "avoid exp overflow/underflow", 1e-4)
    same(ans, "random", want, "composite(A, H)", "differs from render.composite on random A, H")
    real = torch.stack([ref(c["A"][:1, :2], c["H"][:1, :2])[0], c["A"][1, 0]])
    for name, *_ in PADS:
        same(ans, "pad " + name, real, "composite with padding", f"a padded object (valid False, {name}) must be invisible: the result "
             "should be the composite of the real objects alone" + ("; 0 * inf = nan: pick the padded A out with torch.where" if "A inf" in name else ""), 1e-4)
    same(ans, "random padded", ref(c["Ar"], c["Hr"], c["vr"]), "composite on a random padded batch", "on a random padded batch "
         f"{tuple(c['Ar'].shape)}, differs from render.composite")
    g = get(ans, "grads")
    expect(g is not None, "the composite has no graph: do not detach or use torch.no_grad")
    A, H = c["A"].clone().requires_grad_(), c["H"].clone().requires_grad_()
    _weighted(ref(A, H, c["valid"])).backward()
    expect(isinstance(g[1], torch.Tensor) and bool(g[1][c["valid"]].abs().sum() > 0), "no gradient reaches the heatmaps H")
    expect(close(g[0], A.grad, 1e-4) and close(g[1], H.grad, 1e-4), f"the gradients with respect to A and H differ from "
           f"render.composite's ({worst(g[1], H.grad)} in H's)")
    return ["one object", "equal heatmaps average", "lower heatmap is nearer", "weights sum to 1", "stable for large H",
            "matches render.composite, padded batches too", "padded objects invisible (inf too)", "gradients"]


# -- Exercise 3: module-wise supervision -----------------------------------------------------------
def _model_3(state=None):
    import train
    model = train.O2P2(train.TrainConfig(D=8, percept_width=2, physics_hidden=8, render_width=2))
    return model if state is None else (model.load_state_dict(state), model)[1]


def cases_3(rng) -> dict:
    valid = torch.tensor([[True, True, True], [True, True, False]])
    for _ in range(20):  # weights under which a render without valid (the padded object drawn) is well off
        torch.manual_seed(_seed(rng))
        model, g = _model_3(), torch.Generator().manual_seed(_seed(rng))
        with torch.no_grad():  # a stronger f_physics, so that O_bar is far from O and I1_hat far from f_render(O)
            for p in model.physics.parameters():
                p.mul_(3.0)
            S0 = torch.rand(2, 3, 3, 64, 64, generator=g) * valid[:, :, None, None, None]
            O = model.percept(S0, valid)
            if not close(model.render(O, None)[0], model.render(O, valid)[0], 1e-5):
                break
    return dict(state=model.state_dict(), S0=S0, valid=valid, I0=torch.rand(2, 3, 64, 64, generator=g), I1=torch.rand(2, 3, 64, 64, generator=g))


def _L(I_hat, I):
    import train
    return train.image_losses(I_hat, I, None, 0.0)[0]  # L2: the routing is the same with L_VGG


def _grads(module) -> torch.Tensor:
    return torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).flatten() for p in module.parameters()])


def answer_3(sol, c: dict, ans: Answers) -> None:
    model = _model_3(c["state"])
    out = ans.call("out", "forward(model, S0, valid)", sol.forward, model, c["S0"], c["valid"])
    if isinstance(out, dict) and all(isinstance(out.get(k), torch.Tensor) for k in ("I0_hat", "I1_hat")):
        loss = lambda: _L(out["I0_hat"], c["I0"]) + _L(out["I1_hat"], c["I1"])
        ans.call("grads", "the backward pass of L_percept + L_physics through your forward", lambda: None if not loss().requires_grad
                 else (loss().backward(), {m: _grads(getattr(model, m)) for m in ("percept", "physics", "render")})[1])


def _same(g, t) -> bool:
    return float((g - t).norm()) <= 1e-4 * float(t.norm()) + 1e-10


def verify_3(c: dict, ans: dict) -> list[str]:
    model, valid = _model_3(c["state"]), c["valid"]
    O = model.percept(c["S0"], valid)
    I0_hat, O_bar = model.render(O, valid)[0], model.physics(O, valid)
    I1_hat = model.render(O_bar, valid)[0]
    Lp, Lq = _L(I0_hat, c["I0"]), _L(I1_hat, c["I1"])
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
        got = get({k: out[k]}, k, want.shape, k)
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
    return ["outputs match the modules", "f_percept <- L_percept only", "f_physics <- L_physics only", "f_render <- L_percept + L_physics"]


# -- Exercise 4: Algorithm 1 lines 11-14 and CEM ---------------------------------------------------
QUAD_C = [0.3, 0.7, 0.5, 0.6, 0.2, 0.8, 0.4]  # the quadratic's minimum (x .. b); the shape's is id 2


def cost_4(k: dict):
    """A CEM case's cost: a quadratic over plan.ActionDist's actions, or x^2 of a scripted one."""
    return (lambda x: ((x[:, 1:] - np.asarray(k["c"])) ** 2).sum(1) + 0.5 * (x[:, 0] != 2)) if "c" in k else (lambda x: x[:, 0] ** 2)


def cases_4(rng) -> dict:
    g, ten = torch.Generator().manual_seed(_seed(rng)), "CEM with 10 samples"
    M, R, D = int(rng.integers(20, 60)), int(rng.integers(2, 8)), int(rng.integers(3, 9))
    goal, bar = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]], dtype=torch.float64), torch.tensor([[9.0, 1.0], [0.0, 9.5], [4.0, 3.0]], dtype=torch.float64)
    o_bar, O_goal, actions = torch.randn(M, D, generator=g), torch.randn(R, D, generator=g), rng.uniform(size=(M, 8))
    cems = [dict(name="CEM on a quadratic", c=QUAD_C, iters=5, samples=200, frac=0.1),
            dict(name="CEM with iters 1, 10 samples", c=QUAD_C, iters=1, samples=10, frac=0.5),
            dict(name=ten, c=QUAD_C, iters=2, samples=10, frac=0.27),  # round 3, int 2, ceil 3
            dict(name=ten, c=QUAD_C, iters=2, samples=10, frac=0.21),  # round 2, int 2, ceil 3
            dict(name=ten, c=QUAD_C, iters=2, samples=10, frac=0.05),  # round 0, so max(2, .) = 2
            dict(name="CEM on a random quadratic", c=np.round(rng.uniform(0.2, 0.8, 7), 3).tolist(), iters=int(rng.integers(2, 4)),
                 samples=int(rng.integers(10, 41)), frac=float(np.round(rng.uniform(0.05, 0.5), 3))),
            dict(name="CEM whose later rounds are worse", iters=3, samples=4, frac=0.5,
                 rounds=[[[3.0], [0.0], [2.0], [5.0]], [[1.0], [4.0], [6.0], [7.0]], [[8.0], [9.0], [1.5], [2.5]]])]
    for k in cems:
        k["seed"] = _seed(rng)
    calls = [("hand", "nearest_goal", (bar, goal)), ("random", "nearest_goal", (o_bar, O_goal)), ("one", "nearest_goal", (o_bar[:1], O_goal[:1])),
             ("choose hand", "choose", (np.array([[100.0, 1.0], [200.0, 2.0], [300.0, 3.0]]), bar, goal)), ("choose random", "choose", (actions, o_bar, O_goal))]
    return dict(calls=[(k, f, a, "") for k, f, a in calls], o_bar=o_bar, O_goal=O_goal, actions=actions, cems=cems)


def spy(inner, log: list) -> types.SimpleNamespace:
    """A CEM distribution that logs every fit(): [the elite, the distribution fitted to it]."""
    def fit(elite):
        log.append([np.array(elite, copy=True), spy(inner.fit(np.asarray(elite)), log)])
        return log[-1][1]
    return types.SimpleNamespace(sample=inner.sample, fit=fit)


def scripted(rounds: list, t: int = 0) -> types.SimpleNamespace:
    """A 'distribution' that draws given arrays, round after round: its best sample is in round 1."""
    return types.SimpleNamespace(sample=lambda rng, m: np.array(rounds[t], float)[:m], fit=lambda e: scripted(rounds, min(t + 1, len(rounds) - 1)))


def answer_4(sol, c: dict, ans: Answers) -> None:
    import plan
    for i, k in enumerate(c["cems"]):
        log, calls, cost = [], [], cost_4(k)
        inner = plan.ActionDist(np.zeros(7), np.ones(7)) if "c" in k else scripted(k["rounds"])
        r = ans.call(f"cem {i}", "cem(...)", sol.cem, lambda x: (calls.append(np.array(x, copy=True)), cost(np.asarray(x)))[1],
                     spy(inner, log), np.random.default_rng(k["seed"]), k["iters"], k["samples"], k["frac"])
        ans[f"cem {i} log"] = encode(dict(calls=calls, elites=[e[0] for e in log], dist=next(
            (j for j, e in enumerate(log) if isinstance(r, dict) and r.get("dist") is e[1]), -1)))


def _pair(res, M: int) -> tuple[torch.Tensor, torch.Tensor]:
    """nearest_goal's (d, g), checked: d (M,) float, g (M,) integer indices."""
    expect(isinstance(res, (tuple, list)) and len(res) == 2 and all(isinstance(v, (torch.Tensor, np.ndarray)) for v in res),
           f"nearest_goal should return (d, g), two tensors, got {kind(res)}" + (f" of {', '.join(map(kind, res))}" if isinstance(res, (tuple, list)) else ""))
    d, g = (get({"v": torch.as_tensor(v)}, "v", (M,), f"{n} (M = {M})") for n, v in zip("dg", res))
    expect(not g.is_floating_point() and g.dtype != torch.bool, f"g should be integer indices into O_goal (rows i), got dtype {g.dtype}")
    return d, g


def _chosen(res, A: int, D: int) -> tuple[np.ndarray, int, float]:
    """choose's (a_m*, g_m*, d_m*), checked: an action (A,), an index, a number."""
    expect(isinstance(res, (tuple, list)) and len(res) == 3, f"choose should return (a_star, g_star, d_star), got {kind(res)}"
           + (f" of length {len(res)}" if isinstance(res, (tuple, list)) else ""))
    a_s, g_s, d_s = (v.numpy() if isinstance(v, torch.Tensor) else np.array([]) if isinstance(v, str) else np.asarray(v) for v in res)
    expect(np.size(a_s) == A, f"a_m* should be the chosen action, {A} numbers, got {kind(res[0])}")
    expect(np.size(g_s) == 1 and g_s.dtype.kind in "iu", f"g_m* should be an index: the row number i of the goal object in O_goal "
           f"(an int), got {kind(res[1])}" + (" of dtype " + str(g_s.dtype) if np.size(g_s) == 1 else
                                             ": return g[m*], not the row O_goal[g[m*]]" if np.size(g_s) == D else ""))
    expect(np.size(d_s) == 1, f"d_m* should be one distance (a float), got {kind(res[2])}")
    return a_s.astype(float).reshape(-1), int(g_s.reshape(-1)[0]), float(d_s.astype(float).reshape(-1)[0])


def _verify_cem(k: dict, r, log: dict) -> None:
    import plan
    what, iters, samples, frac, cost = k["name"], k["iters"], k["samples"], k["frac"], cost_4(k)
    n_elite, calls, elites = max(2, int(round(frac * samples))), log["calls"], log["elites"]
    for t, e in enumerate(elites):
        expect(len(e) == n_elite, f"{what} (elite_frac {frac:g} x {samples} samples = {frac * samples:g}), round {t + 1}: fit got "
               f"{len(e)} elites, expected n_elite = max(2, int(round(elite_frac * samples))) = {n_elite}" + (
                   "; CEM needs at least 2 elites to fit a spread: max(2, ...)" if len(e) < 2 else
                   "; that is int(elite_frac * samples), which truncates: round it" if len(e) == int(frac * samples) else
                   "; that is ceil(elite_frac * samples): round it" if len(e) == math.ceil(frac * samples) else ""))
    expect(not (isinstance(r, dict) and "__error__" in r), r.get("__error__") if isinstance(r, dict) else "")
    expect(isinstance(r, dict) and {"x", "cost", "dist"} <= set(r), f"cem should return a dict with keys x, cost, dist, got {kind(r)}")
    expect(len(calls) == iters and all(len(x) == samples for x in calls), f"{what}: cost_fn should be called once per round ({iters} "
           f"rounds) with {samples} samples each; got {len(calls)} calls of sizes {[len(x) for x in calls][:8]}")
    expect(len(elites) == iters, f"{what}: dist.fit should be called once per round ({iters}), after scoring it; it was called {len(elites)} times")
    if "c" in k:  # replayed here: round t's draws are dist.sample(rng, samples) of the fit to round t-1's elite
        dist, rng = plan.ActionDist(np.zeros(7), np.ones(7)), np.random.default_rng(k["seed"])
        for t, (x, e) in enumerate(zip(calls, elites)):
            expect(np.array_equal(dist.sample(rng, samples), x), f"{what}, round {t + 1}: the samples are not dist.sample(rng, samples) "
                   f"of the distribution fitted to round {t}'s elite (draw each round from the last fit, with the rng given, and "
                   "nothing else from the rng)")
            dist = dist.fit(e)
    for t, (x, e) in enumerate(zip(calls, elites)):
        got, c = np.sort(cost(np.asarray(e))), np.sort(cost(x))
        expect(np.allclose(got, c[:n_elite]), f"{what}, round {t + 1}: fit got the wrong elite" + (": those are the highest-cost "
               "samples; CEM minimises, so the elite is the lowest cost" if np.allclose(got, c[-n_elite:]) else ": the elite is the "
               "lowest-cost samples of this round"))
    low = np.concatenate([cost(x) for x in calls]).min()
    expect(isinstance(r["cost"], (float, int, np.floating)) and not isinstance(r["cost"], bool), f"{what}: the returned cost should "
           f"be one number (a float), got {kind(r['cost'])}: return float(...)")
    expect(np.isclose(float(r["cost"]), low), f"{what}: returned cost {float(r['cost']):.4g}, but the lowest cost of all rounds is "
           f"{low:.4g} (keep the best sample of every round, not just the last)")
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
    import plan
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
    expect(g_s == 2 and abs(d_s - 0.5) < 1e-6, f"a_m* = action 1 places its block nearest goal object 2 at d = 0.5; got g_m* = {g_s}, d_m* = {d_s:.4g}")
    a_s, g_s, d_s = _chosen(get(ans, "choose random"), 8, D)
    m = int(torch.argmin(rd))
    expect(np.allclose(a_s, c["actions"][m]) and g_s == int(rg[m]) and abs(d_s - float(rd[m])) < 1e-5, f"on random vectors (M = {M}) "
           f"choose differs from Algorithm 1: expected m* = {m}, g_m* = {int(rg[m])}")
    for i, k in enumerate(c["cems"]):
        _verify_cem(k, ans.get(f"cem {i}"), get(ans, f"cem {i} log"))
    return ["nearest_goal hand case", "nearest_goal matches Algorithm 1 on random vectors", "choose: argmin", "choose matches "
            "Algorithm 1", "CEM elites (round, not int or ceil), draws, best of all rounds, last fit", "CEM narrows on a quadratic"]


# -- Exercise 5: the tower metric ------------------------------------------------------------------
def _b(shape="cube", pos=(0, 0, 0), rgb=(0.5, 0.5, 0.5), quat=(1, 0, 0, 0)) -> dict:
    return dict(shape=shape, pos=[float(v) for v in pos], quat=[float(v) for v in quat], rgb=[float(v) for v in rgb])


def cases_5(rng) -> dict:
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
    calls = [(k, f, (a, b), "blocks") for k, f, a, b in calls] + [(f"match {k}", "match_blocks", v, "watched") for k, v in
                                                               (("greedy", greedy), ("three", three), ("shapes", shapes))]
    calls += [(k, "score_build", args, "watched") for k, args in [("score greedy", (*greedy, 0.5)), ("score shapes", (*shapes, 0.2)),
              ("strict 0.25", (goal, built, 0.25)), ("strict 0.26", (goal, built, 0.26)), ("strict 0.26 reversed", (goal, built[::-1], 0.26)),
              ("missing", (goal, built[:1], 10.0)), ("extra", (goal, built + [_b(pos=(3, 0, 0))], 10.0))] + [(f"build {i}", b) for i, b in enumerate(builds)]]
    return dict(calls=calls, builds=builds)


def verify_5(c: dict, ans: dict) -> list[str]:
    import plan
    from data import Block
    e = get(ans, "err 0")
    expect(isinstance(e, (float, int, np.floating)) and not isinstance(e, bool), f"block_error should return a float, got {kind(e)}")
    hint = {0.45: "that is the sum over xyz and rgb; the metric takes the mean of each", 0.075: "one mean over all six numbers; the "
            "metric takes the mean over xyz plus the mean over rgb", 0.03: "position only: the colour term is missing",
            0.12: "colour only: the position term is missing", 0.15 ** 0.5: "the root of the error; the metric squares"}
    expect(abs(e - 0.15) < 1e-9, f"block_error: z differs by 0.3 and red by 0.6: expected 0.3^2/3 + 0.6^2/3 = 0.15, got {float(e):.6g}"
           + "".join(f" ({h})" for v, h in hint.items() if abs(e - v) < 1e-9))
    expect(abs(get(ans, "err 1") - 0.06) < 1e-9, f"block_error: z and red differ by 0.3: expected 0.06, got {float(get(ans, 'err 1')):.6g}")
    expect(abs(get(ans, "err 2")) < 1e-12, "block_error should ignore orientation (quat)")
    expect(all(abs(get(ans, f"err {i} swapped") - get(ans, f"err {i}")) < 1e-12 for i in range(3)), "block_error should be symmetric")

    def answer(key, n: int | None = None):  # match_blocks (n: the goal's blocks) or score_build
        r, fn = get(ans, key), "match_blocks" if n else "score_build"
        expect(not r["mutated"], f"{fn} changed the lists it was given (sorted or popped them): work on a copy")
        expect(isinstance(r["out"], list) and len(r["out"]) == n and all(isinstance(x, dict) for x in r["out"]) if n else
               isinstance(r["out"], dict) and {"success", "max_error", "shapes_ok", "matches"} <= set(r["out"]),
               f"match_blocks should return one dict per goal block ({n}), got {kind(r['out'])}" if n else
               f"score_build should return a dict with success, max_error, shapes_ok, matches; got {kind(r['out'])}")
        return r["out"]
    m = answer("match greedy", 2)
    got = [(x.get("goal"), x.get("built")) for x in m]
    expect(got == [(0, 1), (1, 0)], f"goal cubes at x = 0, 1; built at x = -1, 0.6: greedy matching gives (goal, built) = [(0, 1), "
           f"(1, 0)], got {got}" + (": that is the optimal assignment; the metric is greedy, each goal block in goal order takes the "
                                    "nearest REMAINING built block" if got == [(0, 0), (1, 1)] else
                                    ": a built block was matched twice; each is matched at most once" if got == [(0, 1), (1, 1)] else ""))
    expect(abs(m[0]["error"] - 0.12) < 1e-9 and abs(m[1]["error"] - 4 / 3) < 1e-9 and m[0].get("same_shape") is True, "match errors "
           f"should be 0.12 and 1.333, same_shape True; got {[(round(float(x['error']), 4), x.get('same_shape')) for x in m]}")
    got = [x.get("built") for x in answer("match three", 3)]
    expect(got == [1, 2, 0], f"goal cubes at x = 0, 1, 2; built at x = 2.1, -0.2, 1.05: the matches should name built blocks 1, 2, 0 "
           f"(indices into the whole built list), got {got}" + (": those are indices into the list of blocks left" if got == [1, 1, 0] else ""))
    got = [x.get("built") for x in answer("match shapes", 2)]
    expect(got == [1, 0], "matching uses the error alone (position and colour), not the shape: goal 0 at x = 0 should take built 1 "
           f"at x = 0 whatever its shape; got {got}")
    s = answer("score greedy")
    expect(not s["success"] and abs(s["max_error"] - 4 / 3) < 1e-9, f"that greedy build has max error 1.333 and fails at threshold "
           f"0.5; got success {s['success']}, max_error {float(s['max_error']):.4g}")
    expect(not answer("score shapes")["success"] and not answer("score shapes")["shapes_ok"], "positions exact but the shapes "
           "swapped: the build must fail (every matched pair needs the same shape)")
    s = answer("strict 0.25")
    expect(abs(s["max_error"] - 0.25) < 1e-9, f"every matched error is 0.25 here, got max_error {s['max_error']}")
    expect(not s["success"], "max error 0.25 at threshold 0.25 must fail: success needs error < threshold (strictly)")
    expect(answer("strict 0.26")["success"], "max error 0.25 at threshold 0.26 should succeed")
    expect(answer("strict 0.26 reversed")["success"], "reordering the built blocks must not change the score")
    s = answer("missing")
    expect(not s["success"], "a build with fewer blocks than the goal must fail")
    expect(s["matches"][1]["built"] is None and s["matches"][1]["error"] == math.inf, "a goal block left without a built block gets "
           f"built None and error inf; got built {s['matches'][1]['built']}, error {s['matches'][1]['error']}")
    expect(s["max_error"] == math.inf, f"max_error is the largest error over all goal blocks, so inf when one is left unmatched; got {s['max_error']}")
    expect(not answer("extra")["success"], "a build with more blocks than the goal must fail (shapes_ok needs len(built) == len(goal))")
    mk = lambda bs: [Block(b["shape"], b["pos"], b["quat"], b["rgb"]) for b in bs]
    for i, (goal, built, t) in enumerate(c["builds"]):
        want, got = plan.score_build(mk(goal), mk(built), t), answer(f"build {i}")
        ok = (got["success"] == want["success"] and got["shapes_ok"] == want["shapes_ok"] and [x.get("built") for x in got["matches"]]
              == [x["built"] for x in want["matches"]] and (got["max_error"] == want["max_error"] or abs(got["max_error"] - want["max_error"]) < 1e-9))
        expect(ok, f"a random build of {len(built)} blocks against a goal of {len(goal)} at threshold {t:.3g}: success/max_error/matched "
               f"{got['success']}/{got['max_error']:.4g}/{[x.get('built') for x in got['matches']]}, reference plan.score_build "
               f"{want['success']}/{want['max_error']:.4g}/{[x['built'] for x in want['matches']]}")
    return ["block_error", "greedy matching in goal order, indices into built", "shape check", "strict threshold",
            "missing/extra blocks (max_error inf)", "inputs left unchanged", "matches plan.score_build on random builds"]


# -- Exercise 6: open-ended; this checks only that the script's variants are wired -----------------
def cases_6(rng) -> dict:
    g = torch.Generator().manual_seed(_seed(rng))
    return dict(seed=_seed(rng), S0=torch.rand(2, 3, 3, 64, 64, generator=g), I1=torch.rand(2, 3, 64, 64, generator=g),
                valid=torch.tensor([[True, True, True], [True, True, False]]))


def answer_6(sol, c: dict, ans: Answers) -> None:
    import train
    variants = getattr(sol, "VARIANTS", None)
    ans["variants"] = encode(list(variants) if isinstance(variants, dict) else variants)
    for name, cls in (variants.items() if isinstance(variants, dict) else ()):
        ans[f"subclass {name}"] = isinstance(cls, type) and issubclass(cls, train.O2P2)

        def run(cls=cls):
            torch.manual_seed(c["seed"])
            model = cls(train.TrainConfig(D=8, percept_width=2, physics_hidden=8, render_width=2))
            out = model(c["S0"], c["valid"])
            _L(out["I1_hat"], c["I1"]).backward()
            return dict(O=out["O"], O_bar=out["O_bar"], I0_hat=out["I0_hat"], I1_hat=out["I1_hat"], by_L_physics=float(_grads(model.percept).norm()))
        ans.call(f"run {name}", f"variant {name}", run)


def verify_6(c: dict, ans: dict) -> list[str]:
    names = get(ans, "variants")
    expect(isinstance(names, list) and names, f"VARIANTS should map variant names to train.O2P2 classes; got {kind(names)}"
           + (" (empty)" if isinstance(names, list) else ""))
    missing = [n for n in ("physics", "nophysics") if n not in names]
    expect(not missing, f"VARIANTS lacks {', '.join(missing)}: the table compares physics with nophysics")
    torch.manual_seed(c["seed"])
    with torch.no_grad():
        want = _model_3()(c["S0"], c["valid"])
    for name in names:
        expect(get(ans, f"subclass {name}"), f"variant {name} is not a subclass of train.O2P2")
        r = get(ans, f"run {name}")
        expect(isinstance(r, dict) and all(isinstance(r.get(k), torch.Tensor) for k in ("O", "O_bar", "I0_hat", "I1_hat")),
               f"variant {name}: forward lacks O, O_bar, I0_hat or I1_hat")
        if name in ("physics", "nophysics"):  # the two the table compares: the same start, exercise 3's routing
            expect(close(r["O"], want["O"]) and close(r["I0_hat"], want["I0_hat"]), f"variant {name}: f_percept or f_render do not "
                   "start from train.O2P2's weights for the same seed")
            expect(name == "nophysics" or not torch.equal(r["O_bar"], r["O"]), "variant physics: O_bar equals O; that is the "
                   "nophysics model (are the two swapped?)")
            expect(name == "nophysics" or close(r["I1_hat"], want["I1_hat"]), "variant physics: its forward differs from "
                   "train.O2P2's, the model as the paper trains it")
            expect(name == "physics" or torch.equal(r["O_bar"], r["O"]), "variant nophysics: O_bar should equal O (f_physics the identity)")
            expect(r["by_L_physics"] == 0, f"variant {name}: L_physics should not reach f_percept")
    return [f"variants {', '.join(names)} build and run; physics is train.O2P2 and nophysics its O_bar = O, both routing L_physics as described"]


# -- The runner ------------------------------------------------------------------------------------
CHECKS = {  # n: (title, exercise file)
    1: ("Sec. 2.2  the pairwise physics sum", "ex1_physics.py"), 2: ("Sec. 2.3  the heatmap composite", "ex2_composite.py"),
    3: ("Sec. 2.4  module-wise supervision", "ex3_supervision.py"), 4: ("Sec. 2.5  Algorithm 1 lines 11-14 and CEM", "ex4_planning.py"),
    5: ("Sec. 3.2  the tower metric", "ex5_metric.py"), 6: ("open-ended: physics or not (wiring only)", "ex6_ablation.py")}
CASES = {1: cases_1, 2: cases_2, 3: cases_3, 4: cases_4, 5: cases_5, 6: cases_6}
ANSWER = {1: answer_1, 2: answer_2, 3: answer_3, 4: answer_4, 6: answer_6}  # the child's probes beyond the plain calls
VERIFY = {1: verify_1, 2: verify_2, 3: verify_3, 4: verify_4, 5: verify_5, 6: verify_6}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m assignments.check", description="Check a course assignment (see assignments/README.md).")
    p.add_argument("n", nargs="?", default="all", help="exercise number 1-6, or all (default)")
    p.add_argument("--reference", action="store_true", help="check the project's own code instead of your file")
    p.add_argument("--file", default=None, help="check this file instead of assignments/exN_*.py")
    p.add_argument("--seed", type=int, default=None, help="the random cases' seed (default: a fresh one, printed with a FAIL)")
    p.add_argument("--timeout", type=float, default=TIMEOUT, help="seconds each exercise's process may take")
    for hidden in ("--child", "--cases", "--answers", "--status"):  # the child's own arguments
        p.add_argument(hidden, type=int if hidden == "--child" else str, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child:  # the child process (assignments/sandbox.py): the student's file, or the reference
        ref = importlib.import_module("assignments.reference").EXERCISES[a.child] if a.reference and a.child < 6 else None
        sandbox.child(a.child, a.cases, a.answers, a.status, a.file or str(HERE / CHECKS[a.child][1]), ref is None, ref, ANSWER.get(a.child))
        return 0
    ns = list(CHECKS) if a.n == "all" else [int(a.n)] if a.n.isdigit() and int(a.n) in CHECKS else None
    if ns is None:
        p.error(f"no exercise {a.n!r}: choose 1-{len(CHECKS)} or all")
    if a.file and (len(ns) != 1 or not Path(a.file).is_file()):
        p.error("--file needs one exercise number" if len(ns) != 1 else f"no file {a.file}: give the path of your copy of exercise {ns[0]}")
    if a.timeout <= 0:
        p.error("--timeout must be a positive number of seconds")
    all_ok = True
    for n in ns:
        ok, msg, dt = grade(n, a.file, a.reference, a.seed, a.timeout)
        src = "reference (the project's code)" if a.reference and n < 6 else (a.file or f"assignments/{CHECKS[n][1]}")
        print(f"exercise {n}  {CHECKS[n][0]}  [{src}]\n  {'PASS' if ok else 'FAIL'}  {msg}  (checked in {dt:.2f} s)", flush=True)
        all_ok &= ok
    if 6 in ns:
        print("  exercise 6 itself: python -m assignments.ex6_ablation (~8.5 min on 2 cores), then answer its questions in assignments/README.md")
    return 0 if all_ok else 1


if __name__ == "__main__":
    code = main()
    if "--child" in sys.argv:
        sys.stdout.flush()
        os._exit(code)  # the child ends here: no atexit hook of the student's file runs after its answers
    sys.exit(code)
