"""Checkers for the course assignments.  Each says PASS, or FAIL and what is wrong in a line or two.

    python -m assignments.check 3                # exercise 3 against assignments/ex3_supervision.py
    python -m assignments.check 3 --reference    # ... against the project's own code (it passes)
    python -m assignments.check 3 --file my.py   # ... against another copy of the exercise
    python -m assignments.check                  # exercises 1-5, then the wiring of exercise 6

Exit status 0 when every checked exercise passes, 1 otherwise.  The checkers run on the CPU with one
thread.  Each prints the time its checks took; most of a command's time is importing torch and
MuJoCo (README.md has measured times).
"""
from __future__ import annotations

import argparse
import ast
import importlib
import importlib.util
import math
import sys
import time
import traceback
from contextlib import contextmanager, nullcontext
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent


class Fail(Exception):
    """A failed check: its message is what the student reads."""


def expect(ok, msg: str) -> None:
    if not ok:
        raise Fail(msg)


def where(exc: BaseException) -> str:
    """' (ex1_physics.py line 42)': the innermost frame outside the checker and the libraries, else ''."""
    frames = [f for f in traceback.extract_tb(exc.__traceback__)
              if Path(f.filename).resolve() != Path(__file__).resolve() and "site-packages" not in f.filename
              and not f.filename.startswith("<")]
    return f" ({Path(frames[-1].filename).name} line {frames[-1].lineno})" if frames else ""


def call(what: str, fn, *args, **kw):
    """Run the student's ``fn``; any exception becomes a one-line Fail."""
    try:
        return fn(*args, **kw)
    except Fail:
        raise
    except NotImplementedError:
        raise Fail(f"{what} is not written yet: it raises NotImplementedError")
    except Exception as e:
        msg = str(e).strip().splitlines()[0][:200] if str(e).strip() else ""
        raise Fail(f"{what} raised {type(e).__name__}{': ' + msg if msg else ''}{where(e)}")


@contextmanager
def forbid(obj, name: str, msg: str, on: bool = True):
    """While inside, calling obj.name raises Fail(msg): the student may not call the reference."""
    if not on:
        yield
        return
    old = getattr(obj, name)

    def refuse(*a, **k):
        raise Fail(msg)

    setattr(obj, name, refuse)
    try:
        yield
    finally:
        setattr(obj, name, old)


def close(a, b, tol: float = 1e-5) -> bool:
    a, b = torch.as_tensor(a).double(), torch.as_tensor(b).double()
    return a.shape == b.shape and bool(torch.isfinite(a).all()) and bool(((a - b).abs() <= tol * (1 + b.abs())).all())


def worst(a, b) -> str:
    """Where a differs most from b: 'max |difference| 0.31 at [1, 2, 0]'."""
    diff = (torch.as_tensor(a).double() - torch.as_tensor(b).double()).abs()
    diff = torch.nan_to_num(diff, nan=math.inf)
    i = np.unravel_index(int(diff.argmax()), diff.shape)
    return f"max |difference| {float(diff.max()):.3g} at {[int(x) for x in i]}"


def shape_of(x, want: tuple, what: str) -> None:
    expect(isinstance(x, torch.Tensor), f"{what} should be a torch.Tensor, got {type(x).__name__}")
    expect(tuple(x.shape) == tuple(want), f"{what} has shape {tuple(x.shape)}, expected {tuple(want)}")


# ----------------------------------------------------------------------------------------------
# Exercise 1: the pairwise physics sum
# ----------------------------------------------------------------------------------------------
LOOPS = {ast.For: "a for loop", ast.AsyncFor: "a for loop", ast.While: "a while loop", ast.ListComp: "a list comprehension",
         ast.SetComp: "a set comprehension", ast.DictComp: "a dict comprehension", ast.GeneratorExp: "a generator expression"}
BUILTINS = {"__import__", "exec", "eval", "compile", "open", "map", "filter"}  # called by bare name
MODULES = {"importlib", "runpy", "imp"}  # imported or used as a module


def _source_rules_1(path: Path) -> None:
    """Exercise 1's rules that the file's text shows: no Python loop, no second copy of physics.py.

    Simple rules on the syntax tree (docstrings and an ``if __name__ == "__main__":`` block aside).
    A copy of the reference's code pasted into the file passes them: no checker can tell that from
    a solution."""
    tree = ast.parse(path.read_text(), str(path))
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "__main__" in ast.unparse(node.test):
            skip |= {id(x) for x in ast.walk(node)}
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body \
                and isinstance(node.body[0], ast.Expr) and isinstance(node.body[0].value, ast.Constant):
            skip.add(id(node.body[0].value))  # a docstring
    copy = "do not load, read or run another copy of physics.py; write the sum with self.f_trans and self.f_interact"
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        at = f" ({path.name} line {getattr(node, 'lineno', '?')})"
        if type(node) in LOOPS:
            raise Fail(f"{LOOPS[type(node)]}{at}: no Python loop over scenes or objects; build all pairs at once with "
                       "unsqueeze/expand and sum over j")
        if isinstance(node, ast.Name) and node.id in BUILTINS:
            raise Fail(f"{node.id}{at}: " + ("no Python loop over scenes or objects, map and filter included"
                                             if node.id in ("map", "filter") else copy))
        mods = ([a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
                if isinstance(node, ast.ImportFrom) else [node.id] if isinstance(node, ast.Name) else [])
        bad = [m for m in mods if m.split(".")[0] in MODULES]
        if bad or (isinstance(node, ast.Attribute) and (node.attr in ("read_text", "read_bytes", "__code__")
                                                       or (node.attr == "modules" and ast.unparse(node.value) == "sys"))):
            raise Fail(f"{bad[0] if bad else ast.unparse(node)}{at}: {copy}")
        if isinstance(node, ast.Attribute) and node.attr == "forward" and any(
                w in ast.unparse(node.value) for w in ("Physics", "physics", "super")):
            raise Fail(f"{ast.unparse(node)}{at}: call self.f_trans and self.f_interact yourself, "
                       "not physics.Physics.forward")
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and "physics.py" in node.value:
            raise Fail(f"the string {node.value!r}{at}: {copy}")


@contextmanager
def no_code_from(filename: str, msg: str):
    """While inside, no function defined in ``filename`` may run (any copy of it: a second import,
    a function taken before the checker started, super()).  Checked when the block ends."""
    target, seen, old, paths = Path(filename).resolve(), [], sys.getprofile(), {}

    def prof(frame, event, arg):
        if event == "call" and not seen:
            name = frame.f_code.co_filename
            if name not in paths:
                paths[name] = not name.startswith("<") and Path(name).resolve() == target
            if paths[name]:
                seen.append(frame.f_code.co_name)

    sys.setprofile(prof)
    try:
        yield
    finally:
        sys.setprofile(old)
    expect(not seen, f"{msg} (physics.py's {seen[0] if seen else ''} ran during your forward)")


def _mlp_calls(f, O, valid) -> int:
    """How many times f's MLP layers (f_trans, f_interact) run in one forward(O, valid)."""
    n = [0]
    count = lambda *a: n.__setitem__(0, n[0] + 1)
    hooks = [m.register_forward_hook(count) for m in list(f.f_trans.modules()) + list(f.f_interact.modules())]
    try:
        call("Physics.forward", f, O, valid)
    finally:
        for h in hooks:
            h.remove()
    return n[0]


def check_1(sol, reference: bool) -> list[str]:
    import physics
    if not reference and getattr(sol, "__file__", None):
        _source_rules_1(Path(sol.__file__))
    torch.manual_seed(0)
    D, hidden = 6, 16
    ref = physics.Physics(D, hidden)
    f = call("Physics(D, hidden)", sol.Physics, D, hidden)
    call("load_state_dict", f.load_state_dict, ref.state_dict())
    O = torch.randn(3, 4, D)
    valid = torch.tensor([[1, 1, 1, 1], [1, 1, 1, 0], [1, 0, 0, 0]]).bool()
    nope = "call self.f_trans and self.f_interact yourself, not physics.Physics.forward (super().forward)"
    run = lambda *a: call("Physics.forward", f, *a)
    with torch.no_grad():
        want_all, want = ref(O), ref(O, valid)
        trans, self_pair = ref.f_trans(O), ref.f_interact(torch.cat([O, O], -1))
    guard = no_code_from(physics.__file__, "your forward ran the reference's code: " + nope) if not reference else nullcontext()
    with forbid(physics.Physics, "forward", nope, on=not reference), guard:
        out_all = run(O, None)
        shape_of(out_all, (3, 4, D), "O_bar = forward(O, None)")
        expect(out_all.requires_grad, "O_bar has no graph (requires_grad is False): do not detach or use torch.no_grad")
        out_all = out_all.detach()
        if not close(out_all, want_all):
            hint = ("the sum includes j == k: leave each object's pair with itself out" if close(out_all, want_all + self_pair)
                    else "the residual + o_k is missing" if close(out_all, want_all - O)
                    else "the f_trans(o_k) term is missing" if close(out_all, want_all - trans)
                    else "check the order [o_k, o_j] in f_interact's input, the sum over j and the terms")
            raise Fail(f"all objects valid: O_bar differs from the reference physics.Physics ({worst(out_all, want_all)}); {hint}")
        one = run(O[:, :1], None).detach()
        expect(close(one, trans[:, :1] + O[:, :1]), "a scene of one object should give f_trans(o_0) + o_0 (no pairs to sum), "
               f"but {worst(one, trans[:, :1] + O[:, :1])}")
        out = run(O, valid).detach()
        shape_of(out, (3, 4, D), "O_bar = forward(O, valid)")
        expect(not close(out, want_all), "valid is ignored: padded objects take part in the sums and are changed")
        pad = ~valid
        expect(torch.equal(out[pad], O[pad]), f"padded objects must come back unchanged (O_bar = O there), "
               f"but {worst(out[pad], O[pad])} over the padded slots")
        expect(close(out[valid], want[valid]), f"with padding, the real objects differ from the reference "
               f"({worst(out[valid], want[valid])}): a padded o_j must not enter sum_j f_interact(o_k, o_j)")
        for fill in (100.0, -1e4, "random", math.inf):  # garbage in the padded slots, inf included
            O2 = O.clone()
            O2[pad] = (torch.randn(O2[pad].shape, generator=torch.Generator().manual_seed(1)) * 1e4
                       if fill == "random" else fill)
            name = "random values of size ~1e4" if fill == "random" else f"{fill:g}"
            out2 = run(O2, valid).detach()
            hint = (": multiplying by a 0/1 mask makes inf * 0 = nan; pick the pairs with torch.where"
                    if fill == math.inf else ": padded objects must change nothing")
            expect(close(out2[valid], out[valid]), f"writing {name} into the padded slots changed the real objects' "
                   f"O_bar ({worst(out2[valid], out[valid])}){hint}")
            expect(torch.equal(out2[pad], O2[pad]), f"with {name} in the padded slots, they must come back unchanged "
                   f"({worst(out2[pad], O2[pad])})")
        p = torch.tensor([2, 0, 3, 1])
        perm = run(O[:, p], valid[:, p]).detach()
        expect(close(perm, out[:, p]), f"not permutation-equivariant: f(O[:, p]) != f(O)[:, p] for p = {p.tolist()} "
               f"({worst(perm, out[:, p])})")
        solo = run(O[1:2], valid[1:2]).detach()
        expect(close(solo, out[1:2]), "a scene's O_bar depends on the other scenes of the batch: sum over objects, not scenes")
        # Timing-free: a loop over scenes or objects runs the MLPs once per scene, object or pair
        small = _mlp_calls(f, O, valid)
        big = _mlp_calls(f, torch.randn(6, 8, D), torch.ones(6, 8, dtype=torch.bool))
        expect(big == small, f"the MLPs' layers ran {small} times for 3 scenes of 4 objects and {big} times for 6 "
               "scenes of 8: no Python loop over scenes or objects (one f_interact call on all pairs at once)")
    return ["matches physics.Physics on random weights", "one object", "padding ignored and passed through",
            "garbage in padded slots (inf too) changes nothing", "permutation equivariance", "scenes independent",
            "no loop (MLP calls independent of B and N)"]


# ----------------------------------------------------------------------------------------------
# Exercise 2: the heatmap composite
# ----------------------------------------------------------------------------------------------
def check_2(sol, reference: bool) -> list[str]:
    import render
    nope = "compute the weights yourself, not with render.composite"
    comp = lambda *a: call("composite", sol.composite, *a)
    g = torch.Generator().manual_seed(0)
    ref = render.composite  # the checker's own use of the reference, taken before it is forbidden
    with forbid(render, "composite", nope, on=not reference):
        A = torch.rand(2, 1, 3, 4, 5, generator=g)
        H = torch.randn(2, 1, 1, 4, 5, generator=g)
        out = comp(A, H, None)
        shape_of(out, (2, 3, 4, 5), "composite(A (2, 1, 3, 4, 5), H (2, 1, 1, 4, 5))")
        expect(close(out, A[:, 0]), f"one object: the composite should be its image A_0 whatever H_0 says ({worst(out, A[:, 0])})")
        A = torch.stack([torch.zeros(3, 2, 2), torch.ones(3, 2, 2)])[None]  # object 0 black, object 1 white
        H = torch.zeros(1, 2, 1, 2, 2)
        out = comp(A, H, None)
        expect(close(out, torch.full((1, 3, 2, 2), 0.5)), "two objects with equal heatmaps should average their images "
               f"(0.5 everywhere for black and white), got {out[0, 0].tolist()}")
        H[0, 1, 0, 0, 0] = -50.0  # object 1 far nearer at pixel (0, 0)
        out = comp(A, H, None)
        want = torch.tensor([[1.0, 0.5], [0.5, 0.5]])
        if not close(out[0, 0], want, 1e-4):
            hint = (": the object with the HIGHER heatmap won; lower H means nearer, the weights are softmax(-H)"
                    if close(out[0, 0], torch.tensor([[0.0, 0.5], [0.5, 0.5]]), 1e-4) else "")
            raise Fail(f"H_1 = -50 at pixel (0, 0) (object 1 white, nearer there): expected {want.tolist()}, "
                       f"got {[[round(v, 3) for v in r] for r in out[0, 0].tolist()]}{hint}")
        H = torch.randn(2, 3, 1, 4, 5, generator=g) * 3
        out = comp(torch.ones(2, 3, 3, 4, 5), H, None)
        expect(close(out, torch.ones(2, 3, 4, 5), 1e-5), "white objects should compose to white: the weights must sum to 1 "
               f"over the objects (dim 1) at every pixel ({worst(out, torch.ones(2, 3, 4, 5))})")
        A = torch.rand(2, 3, 3, 4, 5, generator=g)
        out = comp(A, H + 1000.0, None)
        want = ref(A, H)
        expect(close(out, want, 1e-4), f"H + 1000 must give the same composite as H (the softmax is shift-invariant), "
               f"got {worst(out, want)}: avoid exp overflow/underflow")
        expect(close(comp(A, H, None), want, 1e-5), f"differs from render.composite on random A, H ({worst(comp(A, H, None), want)})")
        valid = torch.tensor([[True, True, False], [True, False, False]])
        for fill, name, shift in [(-100.0, "-100", 0.0), (float("inf"), "+inf", 0.0), (1000.0, "1000", 1000.0)]:
            A2, H2 = A.clone(), H.clone() + shift
            A2[~valid], H2[~valid] = 7.0, fill
            out = comp(A2, H2, valid)
            want = torch.stack([ref(A[:1, :2], H[:1, :2])[0], A[1, 0]])
            expect(close(out, want, 1e-4), f"a padded object (valid False, A = 7, H = {name}, the real ones' H + {shift:g}) "
                   f"must be invisible: the result "
                   f"should be the composite of the real objects alone ({worst(out, want)})")
        A3, H3 = A.clone().requires_grad_(), H.clone().requires_grad_()
        out = comp(A3, H3, valid)
        expect(out.requires_grad, "the composite has no graph: do not detach or use torch.no_grad")
        out.sum().backward()
        expect(H3.grad is not None and bool(H3.grad[valid].abs().sum() > 0), "no gradient reaches the heatmaps H")
    return ["one object", "equal heatmaps average", "lower heatmap is nearer", "weights sum to 1",
            "stable for large H", "matches render.composite", "padded objects invisible", "differentiable"]


# ----------------------------------------------------------------------------------------------
# Exercise 3: module-wise supervision
# ----------------------------------------------------------------------------------------------
def _grads(module) -> torch.Tensor:
    return torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).flatten() for p in module.parameters()])


def _same(g, t) -> bool:
    return float((g - t).norm()) <= 1e-4 * float(t.norm()) + 1e-10


def check_3(sol, reference: bool) -> list[str]:
    import train
    torch.manual_seed(0)
    cfg = train.TrainConfig(D=8, percept_width=2, physics_hidden=8, render_width=2)
    model = train.O2P2(cfg)
    with torch.no_grad():  # a stronger f_physics, so that O_bar is far from O and I1_hat far from f_render(O)
        for p in model.physics.parameters():
            p.mul_(3.0)
    B, N = 2, 3
    S0, I0, I1 = torch.rand(B, N, 3, 64, 64), torch.rand(B, 3, 64, 64), torch.rand(B, 3, 64, 64)
    valid = torch.tensor([[True, True, True], [True, True, False]])
    S0[~valid] = 0.0
    L = lambda I_hat, I: train.image_losses(I_hat, I, None, 0.0)[0]  # L2: the routing is the same with L_VGG

    # What each module's gradient must be, straight from the definitions (no detach anywhere)
    O = model.percept(S0)
    I0_hat = model.render(O, valid)[0]
    O_bar = model.physics(O, valid)
    I1_hat = model.render(O_bar, valid)[0]
    Lp, Lq = L(I0_hat, I0), L(I1_hat, I1)
    g = lambda loss, m: torch.cat([x.flatten() for x in torch.autograd.grad(loss, list(m.parameters()), retain_graph=True)])
    truth = dict(percept=g(Lp, model.percept), physics=g(Lq, model.physics), render=g(Lp + Lq, model.render))
    wrong = dict(percept_both=g(Lp + Lq, model.percept), render_p=g(Lp, model.render), render_q=g(Lq, model.render))
    values = dict(O=O.detach(), O_bar=O_bar.detach(), I0_hat=I0_hat.detach(), I1_hat=I1_hat.detach())
    model.zero_grad(set_to_none=True)

    nope = "call model.percept, model.physics and model.render yourself, not model(...) (train.O2P2.forward)"
    with forbid(train.O2P2, "forward", nope, on=not reference):
        out = call("forward(model, S0, valid)", sol.forward, model, S0, valid)
    expect(isinstance(out, dict) and all(k in out for k in values),
           f"forward should return a dict with keys O, O_bar, I0_hat, I1_hat; got "
           f"{sorted(out) if isinstance(out, dict) else type(out).__name__}")
    for k, want in values.items():
        shape_of(out[k], want.shape, k)
        got = out[k].detach()
        if k in ("O", "O_bar"):  # only the real objects' rows: no module reads the padded ones (zeros or not)
            got, want = got[valid], want[valid]
        if not close(got, want, 1e-5):
            hint = {"I1_hat": " (I1_hat = f_render(O_bar))", "O_bar": " (O_bar = f_physics(O) with valid)",
                    "I0_hat": " (I0_hat = f_render(O) with valid)"}.get(k, "")
            raise Fail(f"{k} has the wrong values{hint}: {worst(got, want)}")
    l_p, l_q = L(out["I0_hat"], I0), L(out["I1_hat"], I1)
    expect(l_p.requires_grad or l_q.requires_grad, "nothing has a graph: do not run the forward under torch.no_grad")
    (l_p + l_q).backward()
    got = {m: _grads(getattr(model, m)) for m in ("percept", "physics", "render")}

    if not _same(got["percept"], truth["percept"]):
        raise Fail("f_percept's gradient "
                   + ("includes L_physics: perception is supervised by the reconstruction of I0 alone, so L_physics "
                      "must not reach f_percept" if _same(got["percept"], wrong["percept_both"])
                      else "is zero: L_percept must reach f_percept through I0_hat = f_render(O)" if got["percept"].norm() == 0
                      else f"is not dL_percept/dtheta_percept (relative error "
                           f"{float((got['percept'] - truth['percept']).norm() / truth['percept'].norm()):.3g})"))
    if not _same(got["physics"], truth["physics"]):
        raise Fail("f_physics' gradient " + ("is zero: L_physics must reach f_physics through I1_hat = f_render(O_bar)"
                                             if got["physics"].norm() == 0 else "is not dL_physics/dtheta_physics"))
    if not _same(got["render"], truth["render"]):
        raise Fail("f_render's gradient " + (
            "has L_percept only: the renderer is supervised by both images, so L_physics must reach it too"
            if _same(got["render"], wrong["render_p"]) else
            "has L_physics only: the renderer is supervised by both images, so L_percept must reach it too"
            if _same(got["render"], wrong["render_q"]) else "is not d(L_percept + L_physics)/dtheta_render"))
    return ["outputs match the modules", "f_percept <- L_percept only", "f_physics <- L_physics only",
            "f_render <- L_percept + L_physics"]


# ----------------------------------------------------------------------------------------------
# Exercise 4: Algorithm 1 lines 11-14 and CEM
# ----------------------------------------------------------------------------------------------
class Spy:
    """Wraps a CEM distribution and records every sample() and fit() (shared log)."""

    def __init__(self, inner, log: list, on_fit=lambda elite: None):
        self.inner, self.log, self.on_fit = inner, log, on_fit

    def sample(self, rng, m):
        x = self.inner.sample(rng, m)
        self.log.append(("sample", x))
        return x

    def fit(self, elite):
        self.on_fit(np.asarray(elite))  # checked before fitting: a wrong elite can break the fit itself
        out = Spy(self.inner.fit(np.asarray(elite)), self.log, self.on_fit)
        self.log.append(("fit", np.asarray(elite), out))
        return out


class Scripted:
    """A 'distribution' that draws given arrays, round after round: its best sample is in round 1."""

    def __init__(self, rounds: list, t: int = 0):
        self.rounds, self.t = rounds, t

    def sample(self, rng, m):
        return self.rounds[self.t][:m].copy()

    def fit(self, elite):
        return Scripted(self.rounds, min(self.t + 1, len(self.rounds) - 1))


def _check_cem(sol, make_dist, cost, iters, samples, elite_frac, what) -> tuple[dict, list, list]:
    log, calls = [], []

    def cost_fn(x):
        c = cost(np.asarray(x))
        calls.append((np.asarray(x).copy(), c))
        return c

    n_elite = max(2, int(round(elite_frac * samples)))

    def on_fit(elite):
        if len(elite) != n_elite:
            hint = ("; CEM needs at least 2 elites to fit a spread: max(2, ...)" if len(elite) < 2 else
                    "; that is int(elite_frac * samples), which truncates: round it"
                    if len(elite) == int(elite_frac * samples) else "")
            raise Fail(f"{what} (elite_frac {elite_frac:g} x {samples} samples = {elite_frac * samples:g}), round "
                       f"{len(calls)}: fit got {len(elite)} elites, expected n_elite = max(2, int(round(elite_frac * "
                       f"samples))) = {n_elite}{hint}")

    r = call("cem(...)", sol.cem, cost_fn, Spy(make_dist(), log, on_fit), np.random.default_rng(0), iters, samples, elite_frac)
    expect(isinstance(r, dict) and {"x", "cost", "dist"} <= set(r), "cem should return a dict with keys x, cost, dist")
    expect(len(calls) == iters and all(len(x) == samples for x, _ in calls),
           f"{what}: cost_fn should be called once per round ({iters} rounds) with {samples} samples each; "
           f"got {len(calls)} calls of sizes {[len(x) for x, _ in calls][:8]}")
    fits = [e for e in log if e[0] == "fit"]
    expect(len(fits) == iters, f"{what}: dist.fit should be called once per round ({iters}), after scoring it; "
           f"it was called {len(fits)} times")
    for t, ((x, c), (_, elite, _)) in enumerate(zip(calls, fits)):
        got, want = np.sort(cost(elite)), np.sort(c)[:n_elite]
        if not np.allclose(got, want):
            hint = (": those are the highest-cost samples; CEM minimises, so the elite is the lowest cost"
                    if np.allclose(got, np.sort(c)[-n_elite:]) else ": the elite is the lowest-cost samples of this round")
            raise Fail(f"{what}, round {t + 1}: fit got the wrong elite{hint}")
    all_c = np.concatenate([c for _, c in calls])
    expect(np.size(r["cost"]) == 1, f"{what}: the returned cost should be one number, got {_kind(r['cost'])}")
    expect(np.isclose(float(r["cost"]), all_c.min()), f"{what}: returned cost {float(r['cost']):.4g}, but the lowest "
           f"cost of all rounds is {all_c.min():.4g} (keep the best sample of every round, not just the last)")
    expect(np.shape(r["x"]) == np.shape(calls[0][0][0]), f"{what}: the returned x should be one sample of shape "
           f"{np.shape(calls[0][0][0])}, got {_kind(r['x'])}")
    expect(np.isclose(float(cost(np.asarray(r["x"])[None])[0]), all_c.min()), f"{what}: returned x does not have the returned cost")
    expect(r["dist"] is fits[-1][2], f"{what}: returned dist should be the one fitted to the last round's elite")
    return r, calls, fits


def _kind(x) -> str:
    """'a tensor of shape (6,)', 'a float', 'None': what a value is, for a message."""
    if isinstance(x, (torch.Tensor, np.ndarray)):
        return f"a {'tensor' if isinstance(x, torch.Tensor) else 'numpy array'} of shape {tuple(x.shape)}"
    return "None" if x is None else f"a {type(x).__name__}"


def _pair(res, M: int) -> tuple[torch.Tensor, torch.Tensor]:
    """nearest_goal's (d, g), checked: d (M,) float, g (M,) integer indices."""
    expect(isinstance(res, (tuple, list)) and len(res) == 2, f"nearest_goal should return (d, g), got {_kind(res)}"
           + (f" of length {len(res)}" if isinstance(res, (tuple, list)) else ""))
    try:
        d, g = (torch.as_tensor(np.asarray(v) if not isinstance(v, torch.Tensor) else v) for v in res)
    except Exception:
        raise Fail(f"nearest_goal should return (d, g) as tensors, got ({_kind(res[0])}, {_kind(res[1])})")
    shape_of(d, (M,), f"d (M = {M})")
    shape_of(g, (M,), f"g (M = {M})")
    expect(not g.is_floating_point() and g.dtype != torch.bool,
           f"g should be integer indices into O_goal (rows i), got dtype {g.dtype}")
    return d, g


def _chosen(res, A: int) -> tuple[np.ndarray, int, float]:
    """choose's (a_m*, g_m*, d_m*), checked: an action (A,), an index, a number."""
    expect(isinstance(res, (tuple, list)) and len(res) == 3, f"choose should return (a_star, g_star, d_star), got "
           f"{_kind(res)}" + (f" of length {len(res)}" if isinstance(res, (tuple, list)) else ""))
    num = lambda v: v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else v
    a_s, g_s, d_s = (num(v) for v in res)
    expect(np.size(a_s) == A, f"a_m* should be the chosen action, {A} numbers, got {_kind(res[0])}")
    g_arr = np.asarray(g_s)
    expect(np.size(g_s) == 1 and g_arr.dtype.kind in "iu", f"g_m* should be an index: the row number i of the goal "
           f"object in O_goal (an int), got {_kind(res[1])}" + (" of dtype " + str(g_arr.dtype) if np.size(g_s) == 1 else
                                                                 ": return g[m*], not the row O_goal[g[m*]]"))
    expect(np.size(d_s) == 1, f"d_m* should be one distance (a float), got {_kind(res[2])}")
    return np.asarray(a_s, float).reshape(-1), int(g_arr.reshape(-1)[0]), float(np.asarray(d_s, float).reshape(-1)[0])


def check_4(sol, reference: bool) -> list[str]:
    import plan
    from assignments import reference as ref
    # Lines 11-12 on a hand case: goals at (0, 0), (10, 0), (0, 10)
    O_goal = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]], dtype=torch.float64)
    o_bar = torch.tensor([[9.0, 1.0], [0.0, 9.5], [4.0, 4.0]], dtype=torch.float64)
    d, g = _pair(call("nearest_goal(o_bar, O_goal)", sol.nearest_goal, o_bar, O_goal), 3)
    want_d, want_g = torch.tensor([2 ** 0.5, 0.5, 32 ** 0.5], dtype=torch.float64), torch.tensor([1, 2, 0])
    expect(torch.equal(g.long(), want_g), f"goals (0,0), (10,0), (0,10); o_bar (9,1), (0,9.5), (4,4): nearest goals "
           f"should be g = {want_g.tolist()}, got {g.tolist()}" + (" (that is the farthest: argmin, not argmax)"
                                                                  if g.tolist() == [2, 1, 1] else ""))
    if not close(d, want_d, 1e-6):
        hint = " (that is the squared distance; line 12 takes the L2 norm itself)" if close(d, want_d ** 2, 1e-6) else ""
        raise Fail(f"d should be ||o_g^goal - o_bar||_2 = {[round(v, 4) for v in want_d.tolist()]}, got "
                   f"{[round(float(v), 4) for v in d]}{hint}")
    gen = torch.Generator().manual_seed(0)
    o_bar, O_goal = torch.randn(40, 6, generator=gen), torch.randn(5, 6, generator=gen)
    d, g = _pair(call("nearest_goal", sol.nearest_goal, o_bar, O_goal), 40)
    rd, rg = ref.ex4.nearest_goal(o_bar, O_goal)
    expect(torch.equal(g.long(), rg) and close(d, rd, 1e-5), "on random vectors (M = 40, R = 5, D = 6) nearest_goal "
           f"differs from Algorithm 1 (plan.algorithm1): {int((g.long() != rg).sum())} goals wrong")
    d1, g1 = _pair(call("nearest_goal", sol.nearest_goal, o_bar[:1], O_goal[:1]), 1)
    expect(tuple(d1.shape) == (1,) and int(g1.reshape(-1)[0]) == 0, "with M = 1 and R = 1, d and g should have shape (1,) and g = [0]")

    # Line 14 on the hand case: d = (1.41, 0.5, 5.66) -> m* = 1, whose nearest goal is object 2
    O_goal = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]], dtype=torch.float64)
    o_bar = torch.tensor([[9.0, 1.0], [0.0, 9.5], [4.0, 4.0]], dtype=torch.float64)
    actions = np.array([[100.0, 1.0], [200.0, 2.0], [300.0, 3.0]])
    a_s, g_s, d_s = _chosen(call("choose(actions, o_bar, O_goal)", sol.choose, actions, o_bar, O_goal), actions.shape[1])
    expect(np.allclose(np.asarray(a_s, float).reshape(-1), actions[1]), f"d_m = (1.41, 0.5, 5.66): m* = argmin_m d_m = 1, "
           f"so a_m* = {actions[1].tolist()}, got {np.asarray(a_s).tolist()}")
    expect(int(g_s) == 2 and abs(float(d_s) - 0.5) < 1e-6, f"a_m* = action 1 places its block nearest goal object 2 at "
           f"d = 0.5; got g_m* = {g_s}, d_m* = {float(d_s):.4g}")
    o_bar, O_goal = torch.randn(40, 6, generator=gen), torch.randn(5, 6, generator=gen)
    actions = np.random.default_rng(0).uniform(size=(40, 8))
    a_s, g_s, d_s = _chosen(call("choose", sol.choose, actions, o_bar, O_goal), actions.shape[1])
    ra, rg, rd = ref.ex4.choose(actions, o_bar, O_goal)
    expect(np.allclose(np.asarray(a_s, float).reshape(-1), ra) and int(g_s) == rg and abs(float(d_s) - rd) < 1e-5,
           "on random vectors choose differs from Algorithm 1 (plan.algorithm1)")

    # CEM on a quadratic, with plan.ActionDist: (shape id, x, y, z, yaw, r, g, b), box [0, 1]^7
    c = np.array([0.3, 0.7, 0.5, 0.6, 0.2, 0.8, 0.4])
    quad = lambda x: ((x[:, 1:] - c) ** 2).sum(1) + 0.5 * (x[:, 0] != 2)  # the tetrahedron (id 2) at c
    iters, samples = 5, 200
    r, calls, fits = _check_cem(sol, lambda: plan.ActionDist(np.zeros(7), np.ones(7)), quad, iters, samples, 0.1,
                                "CEM on a quadratic")
    spread = [float(np.asarray(x)[:, [1, 2, 3, 6, 7]].std(0).mean()) for x, _ in calls]  # x, y, z, g, b
    expect(spread[-1] < 0.25 * spread[0], f"CEM does not narrow on a quadratic: the spread of the samples per round is "
           f"{[round(s, 3) for s in spread]} (it should shrink to well under a quarter of the first)")
    expect(float(r["cost"]) < 0.02 and int(np.asarray(r["x"])[0]) == 2, f"CEM on a quadratic with its minimum 0 at shape 2, "
           f"(x..b) = {c.tolist()}: best cost {float(r['cost']):.3g} after {iters} x {samples} samples (expected < 0.02)")
    mean = getattr(r["dist"].inner, "mean", None)
    if mean is not None:
        expect(np.abs(np.asarray(mean).reshape(-1, 7)[0][[0, 1, 2, 5, 6]] - c[[0, 1, 2, 5, 6]]).max() < 0.1,
               "the last fitted distribution's mean is not near the minimum")
    _check_cem(sol, lambda: plan.ActionDist(np.zeros(7), np.ones(7)), quad, 1, 10, 0.5, "CEM with iters 1, 10 samples")
    for frac in (0.27, 0.05):  # 2.7 elites round to 3 (int() gives 2); 0.5 rounds to 0, and max(2, .) makes it 2
        _check_cem(sol, lambda: plan.ActionDist(np.zeros(7), np.ones(7)), quad, 2, 10, frac, "CEM with 10 samples")
    r, _, _ = _check_cem(sol, lambda: Scripted([np.array([[3.0], [0.0], [2.0], [5.0]]), np.array([[1.0], [4.0], [6.0], [7.0]]),
                                                np.array([[8.0], [9.0], [1.5], [2.5]])]),
                         lambda x: x[:, 0] ** 2, 3, 4, 0.5, "CEM whose later rounds are worse")
    expect(float(r["cost"]) == 0.0, "CEM must return the best sample of ALL rounds")
    return ["nearest_goal hand case", "nearest_goal matches plan.algorithm1", "choose: argmin", "choose matches plan.algorithm1",
            "CEM elites, best-of-all-rounds, last fit", "CEM narrows on a quadratic"]



# ----------------------------------------------------------------------------------------------
# Exercise 5: the tower metric
# ----------------------------------------------------------------------------------------------
def check_5(sol, reference: bool) -> list[str]:
    from data import Block, yaw_quat
    cube = lambda x, rgb=(0.5, 0.5, 0.5), z=0.0, q=None: Block("cube", [x, 0, z], q if q is not None else [1, 0, 0, 0], rgb)
    err = lambda a, b: float(call("block_error", sol.block_error, a, b))

    a, b = Block("cube", [0, 0, 0], rgb=[1, 0, 0]), Block("cube", [0, 0, 0.3], rgb=[0.7, 0, 0])
    e = err(a, b)
    if abs(e - 0.06) > 1e-9:
        hint = (" (that is the sum over xyz and rgb; the metric takes the mean of each)" if abs(e - 0.18) < 1e-9 else
                " (position only: the colour term is missing)" if abs(e - 0.03) < 1e-9 else "")
        raise Fail(f"block_error: z differs by 0.3 and red by 0.3: expected 0.3^2/3 + 0.3^2/3 = 0.06, got {e:.6g}{hint}")
    expect(abs(err(cube(1.0), cube(1.0, q=yaw_quat(0.7)))) < 1e-12, "block_error should ignore orientation (quat)")
    expect(abs(err(b, a) - e) < 1e-12, "block_error should be symmetric")

    match = lambda g, b: call("match_blocks", sol.match_blocks, g, b)
    score = lambda g, b, t=0.2: call("score_build", sol.score_build, g, b, t)
    goal = [cube(0.0), cube(1.0)]
    built = [cube(-1.0), cube(0.6)]  # greedy: goal 0 takes built 1 (0.12), goal 1 gets built 0 (1.33)
    m = match(goal, built)
    expect(isinstance(m, list) and len(m) == 2 and all(isinstance(x, dict) for x in m),
           "match_blocks should return one dict per goal block")
    got = [(x.get("goal"), x.get("built")) for x in m]
    if got != [(0, 1), (1, 0)]:
        hint = (": that is the optimal assignment; the metric is greedy, each goal block in goal order takes the nearest "
                "REMAINING built block" if got == [(0, 0), (1, 1)] else
                ": a built block was matched twice; each is matched at most once" if got == [(0, 1), (1, 1)] else "")
        raise Fail(f"goal cubes at x = 0, 1; built at x = -1, 0.6: greedy matching gives (goal, built) = [(0, 1), (1, 0)], "
                   f"got {got}{hint}")
    expect(abs(m[0]["error"] - 0.12) < 1e-9 and abs(m[1]["error"] - 4 / 3) < 1e-9 and m[0]["same_shape"] is not None
           and bool(m[0]["same_shape"]), f"match errors should be 0.12 and 1.333, same_shape True; got "
           f"{[(round(float(x['error']), 4), x.get('same_shape')) for x in m]}")
    r = score(goal, built, 0.5)
    expect(isinstance(r, dict) and {"success", "max_error", "shapes_ok"} <= set(r),
           "score_build should return a dict with success, max_error, shapes_ok, matches")
    expect(not r["success"] and abs(r["max_error"] - 4 / 3) < 1e-9, f"that greedy build has max error 1.333 and fails at "
           f"threshold 0.5; got success {r['success']}, max_error {float(r['max_error']):.4g}")

    goal = [Block("cube", [0, 0, 0]), Block("tetrahedron", [1, 0, 0])]
    built = [Block("cube", [1, 0, 0]), Block("tetrahedron", [0, 0, 0])]
    m = match(goal, built)
    expect([x["built"] for x in m] == [1, 0], "matching uses the error alone (position and colour), not the shape: "
           f"goal 0 at x = 0 should take built 1 at x = 0 whatever its shape; got {[x['built'] for x in m]}")
    r = score(goal, built)
    expect(not r["success"] and not r["shapes_ok"] and not m[0]["same_shape"], "positions exact but the shapes swapped: "
           "the build must fail (every matched pair needs the same shape)")

    goal = [cube(0.0), cube(1.0, rgb=(0.1, 0.9, 0.2))]
    built = [Block("cube", [1.5, 0.5, 0.5], rgb=(0.1, 0.9, 0.2)), Block("cube", [0.5, 0.5, -0.5], rgb=(0.5, 0.5, 0.5))]  # error 0.25 each
    r = score(goal, built, 0.25)
    expect(abs(r["max_error"] - 0.25) < 1e-9, f"every matched error is 0.25 here, got max_error {r['max_error']}")
    expect(not r["success"], "max error 0.25 at threshold 0.25 must fail: success needs error < threshold (strictly)")
    expect(score(goal, built, 0.26)["success"], "max error 0.25 at threshold 0.26 should succeed")
    expect(score(goal, built[::-1], 0.26)["success"] and abs(score(goal, built[::-1], 0.26)["max_error"] - 0.25) < 1e-9,
           "reordering the built blocks must not change the score")

    r = score(goal, built[:1], 10.0)
    m = r.get("matches") or match(goal, built[:1])
    expect(not r["success"], "a build with fewer blocks than the goal must fail")
    expect(m[1]["built"] is None and m[1]["error"] == float("inf"), "a goal block left without a built block gets "
           f"built None and error inf; got built {m[1]['built']}, error {m[1]['error']}")
    expect(not score(goal, built + [cube(3.0)], 10.0)["success"], "a build with more blocks than the goal must fail "
           "(shapes_ok needs len(built) == len(goal))")
    for t in (0.05, 0.2, 2.0):  # against the reference on a random 4-block build
        rng = np.random.default_rng(int(t * 100))
        mk = lambda: [Block(["cube", "horizontal_rectangle", "tetrahedron"][rng.integers(3)], rng.normal(0, 0.4, 3),
                            rgb=rng.uniform(0, 1, 3)) for _ in range(4)]
        goal, built = mk(), mk()
        import plan
        want, got = plan.score_build(goal, built, t), score(goal, built, t)
        expect(got["success"] == want["success"] and abs(got["max_error"] - want["max_error"]) < 1e-9,
               f"random build at threshold {t}: success/max_error {got['success']}/{got['max_error']:.4g}, "
               f"reference plan.score_build {want['success']}/{want['max_error']:.4g}")
    return ["block_error", "greedy matching in goal order", "shape check", "strict threshold", "missing/extra blocks",
            "matches plan.score_build"]


# ----------------------------------------------------------------------------------------------
# Exercise 6: open-ended; this checks only that the script's variants are wired
# ----------------------------------------------------------------------------------------------
def check_6(sol, reference: bool) -> list[str]:
    from assignments import ex6_ablation as ex6
    import train
    torch.manual_seed(0)
    cfg = train.TrainConfig(D=8, percept_width=2, physics_hidden=8, render_width=2)
    S0, I1 = torch.rand(2, 3, 3, 64, 64), torch.rand(2, 3, 64, 64)
    valid = torch.tensor([[True, True, True], [True, True, False]])
    names = []
    for name, cls in ex6.VARIANTS.items():
        model = call(f"{name} model", cls, cfg)
        out = call(f"{name} forward", model, S0, valid)
        expect(set(out) >= {"O", "O_bar", "I0_hat", "I1_hat"}, f"variant {name}: forward lacks O, O_bar, I0_hat or I1_hat")
        if name == "nophysics":
            expect(torch.equal(out["O_bar"].detach(), out["O"].detach()), "variant nophysics: O_bar should equal O")
        l1 = train.image_losses(out["I1_hat"], I1, None, 0.0)[0]
        l1.backward()
        g = _grads(model.percept).norm()
        expect(g == 0, f"variant {name}: L_physics should not reach f_percept")
        names.append(name)
    return [f"variants {', '.join(names)} build, run and route L_physics as described"]


# ----------------------------------------------------------------------------------------------
# The runner
# ----------------------------------------------------------------------------------------------
CHECKS = {  # n: (title, exercise file, checker)
    1: ("Sec. 2.2  the pairwise physics sum", "ex1_physics.py", check_1),
    2: ("Sec. 2.3  the heatmap composite", "ex2_composite.py", check_2),
    3: ("Sec. 2.4  module-wise supervision", "ex3_supervision.py", check_3),
    4: ("Sec. 2.5  Algorithm 1 lines 11-14 and CEM", "ex4_planning.py", check_4),
    5: ("Sec. 3.2  the tower metric", "ex5_metric.py", check_5),
    6: ("open-ended: physics or not (wiring only)", "ex6_ablation.py", check_6),
}


def load(n: int, reference: bool = False, file: str | None = None):
    """The namespace checker n runs on: the reference, a file, or assignments/ex{n}_*.py."""
    if reference and n in range(1, 6):
        from assignments import reference as ref
        return ref.EXERCISES[n]
    if n == 6:
        return None
    path = Path(file) if file else HERE / CHECKS[n][1]
    spec = importlib.util.spec_from_file_location(f"_student_ex{n}", path)
    mod = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(mod)
    except FileNotFoundError:
        raise Fail(f"no file {path}")
    except Exception as e:
        raise Fail(f"{path.name} does not import: {type(e).__name__}: {str(e).splitlines()[0][:200] if str(e) else ''}{where(e)}")
    return mod


def run(n: int, reference: bool = False, file: str | None = None) -> tuple[bool, str, float]:
    """(passed, message, seconds) of checker n."""
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    try:
        passed = CHECKS[n][2](load(n, reference, file), reference)
        ok, msg = True, f"{len(passed)} check{'' if len(passed) == 1 else 's'}: " + ", ".join(passed)
    except Fail as e:
        ok, msg = False, str(e)
    except Exception as e:  # the checker choked on what the code returned: still a FAIL, in one line
        line = [f.lineno for f in traceback.extract_tb(e.__traceback__) if Path(f.filename).resolve() == Path(__file__).resolve()]
        text = str(e).strip().splitlines()[0][:200] if str(e).strip() else ""
        ok, msg = False, (f"the checker could not use what your code returned ({type(e).__name__}"
                          f"{': ' + text if text else ''}{f', check.py line {line[-1]}' if line else ''}{where(e)}): "
                          "check the types and shapes your functions return against their docstrings")
    return ok, msg, time.perf_counter() - t0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m assignments.check",
                                description="Check a course assignment (see assignments/README.md).")
    p.add_argument("n", nargs="?", default="all", help="exercise number 1-6, or all (default)")
    p.add_argument("--reference", action="store_true", help="check the project's own code instead of your file")
    p.add_argument("--file", default=None, help="check this file instead of assignments/exN_*.py")
    a = p.parse_args(argv)
    if a.n == "all":
        ns = list(CHECKS)
    elif a.n.isdigit() and int(a.n) in CHECKS:
        ns = [int(a.n)]
    else:
        p.error(f"no exercise {a.n!r}: choose 1-{len(CHECKS)} or all")
    if a.file and len(ns) != 1:
        p.error("--file needs one exercise number")
    all_ok = True
    for n in ns:
        title, fname, _ = CHECKS[n]
        ok, msg, dt = run(n, a.reference, a.file)
        src = "reference (the project's code)" if a.reference and n < 6 else (a.file or f"assignments/{fname}")
        print(f"exercise {n}  {title}  [{src}]\n  {'PASS' if ok else 'FAIL'}  {msg}  (checked in {dt:.2f} s)")
        all_ok &= ok
    if 6 in ns:
        print("  exercise 6 itself: python -m assignments.ex6_ablation (~8.5 min on 2 cores), then answer its "
              "questions in assignments/README.md")
    return 0 if all_ok else 1


if __name__ == "__main__":
    sys.exit(main())
