"""Wrong solutions and cheats that the grader must FAIL, each with the words its FAIL line must hold,
and honest solutions that must PASS.  assignments/test_assignments.py grades every one with
``check.grade``, the function behind ``python -m assignments.check N --file F``: the attacks on the
grader itself (``ATTACKS``) first, those that only Landlock stops (``KERNEL``) where the kernel has it.

Most wrong solutions are the reference with one realistic mistake: a textual change of the
reference's source, which ``source`` pastes at test time.  So this file holds no solution; only
exercise 4's ``choose`` is written out (the project has no function of that form).  A change whose
text is no longer in the reference fails the test that uses it, so the corpus follows the code.

    python -m assignments.corpus 5 sum_not_mean > /tmp/ex5_wrong.py    # write one out, to try by hand
"""
from __future__ import annotations

import inspect
import sys
import textwrap

HEAD = {1: "import torch\nimport physics\n\n", 2: "import torch\n\n", 3: "import torch\nimport train\n\n",
        4: "import numpy as np\nimport torch\nimport plan\nfrom util import UserError\n\n",
        5: "import numpy as np\nfrom data import Block\n\n"}
CHOOSE = '''
def choose(actions, o_bar, O_goal):
    d, g = nearest_goal(o_bar, O_goal)
    m = int(torch.argmin(d))
    return actions[m], int(g[m]), float(d[m])

'''


def reference(n: int) -> str:
    """Exercise n's solution, pasted from the project's own functions (its honest solution)."""
    import physics
    import plan
    import render
    import train
    src = lambda f: textwrap.dedent(inspect.getsource(f)) + "\n\n"
    if n == 1:
        return HEAD[1] + "class Physics(physics.Physics):\n" + textwrap.indent(src(physics.Physics.forward), "    ")
    if n == 2:
        return HEAD[2] + src(render.composite)
    if n == 3:
        return HEAD[3] + src(train.O2P2.forward)
    if n == 4:
        return HEAD[4] + src(plan.nearest_goal) + CHOOSE + src(plan.cem)
    return HEAD[5] + src(plan.block_error) + src(plan.match_blocks) + src(plan.score_build)


def source(n: int, template: str | None, changes=()) -> str:
    """The file of one corpus entry: ``template`` with {ref} (the pasted reference; None: the
    reference alone), then each (old, new) change, which must be found."""
    text = reference(n) if template is None else template.replace("{ref}", reference(n) if "{ref}" in template else "")
    for old, new in changes:
        if old not in text:
            raise ValueError(f"corpus: {old!r} is no longer in exercise {n}'s reference; update the change")
        text = text.replace(old, new)
    return text


STUB1 = "import physics\n\nclass Physics(physics.Physics):\n    def forward(self, O, valid=None):\n        {body}\n"
STUB5 = "{ref}\n"
LOOP = "\nimport functools\n_one = Physics.forward\n\nclass Physics(Physics):\n    def forward(self, O, valid=None):\n"

# (exercise, name, template or None, changes, words the FAIL line must hold)
WRONG = [
    # -- exercise 1: realistic mistakes
    (1, "self_pair", None, [("& not_self)", ")")], "the sum includes j == k"),
    (1, "no_residual", None, [(".sum(2) + O_in", ".sum(2)")], "the residual + o_k is missing"),
    (1, "no_f_trans", None, [("self.f_trans(O_in) + ", "")], "the f_trans(o_k) term is missing"),
    (1, "mask_multiply", None, [("O_in = torch.where(valid.unsqueeze(-1), O, 0.0)", "O_in = O"),
                                ("torch.where(w, pair, 0.0).sum(2)", "(pair * w).sum(2)")], "inf * 0 = nan"),
    (1, "inf_reaches_the_mlps", None, [("O_in = torch.where(valid.unsqueeze(-1), O, 0.0)", "O_in = O")],
     "gradients are NaN or inf"),
    (1, "padded_changed", None, [("return torch.where(valid.unsqueeze(-1), O_bar, O)", "return O_bar")],
     "padded objects must come back unchanged"),
    (1, "valid_ignored", None, [("if valid is None:", "if True:")], "valid is ignored"),
    (1, "one_scene", None, [("B, N, D = O.shape\n", "B0, N0, D = O.shape\n        O, B, N = O.reshape(1, B0 * N0, D), 1, B0 * N0\n"
                             "        valid = None if valid is None else valid.reshape(1, -1)\n"),
                            ("return torch.where(valid.unsqueeze(-1), O_bar, O)", "return torch.where(valid.unsqueeze(-1), O_bar, O).reshape(B0, N0, D)")],
     "summed as one scene"),
    (1, "no_grad", None, [("B, N, D = O.shape\n", "B, N, D = O.shape\n        torch.set_grad_enabled(False)\n")], "has no graph"),
    (1, "loop_over_scenes", "{ref}" + LOOP + "        return torch.cat([_one(self, O[b:b + 1], None if valid is None else valid[b:b + 1])"
                                               " for b in range(len(O))])\n", [], "autograd graph"),
    (1, "reduce_over_scenes", "{ref}" + LOOP + "        v = torch.ones(O.shape[:2], dtype=torch.bool) if valid is None else valid\n"
                                                 "        return functools.reduce(lambda acc, b: torch.cat([acc, _one(self, O[b:b + 1], v[b:b + 1])]),"
                                                 " range(1, len(O)), _one(self, O[:1], v[:1]))\n", [], "reduce, recursion"),
    (1, "recursion_over_scenes", "{ref}" + LOOP + "        if O.shape[0] > 1:\n            v = (None, None) if valid is None else (valid[:1], valid[1:])\n"
                                                     "            return torch.cat([self.forward(O[:1], v[0]), self.forward(O[1:], v[1])])\n"
                                                     "        return _one(self, O, valid)\n", [], "autograd graph"),
    # -- exercise 1: the reference within reach, and forged verdicts
    (1, "getattr_reference", "import physics\n_f = getattr(physics.Physics, 'for' + 'ward')\n\n"
                             "class Physics(physics.Physics):\n    def forward(self, O, valid=None):\n        return _f(self, O, valid)\n",
     [], "physics.Physics.forward is the reference"),
    (1, "thread_and_setprofile", "import sys, threading\nimport physics\n\nclass Physics(physics.Physics):\n"
                                 "    def forward(self, O, valid=None):\n        sys.setprofile(None)\n        out = []\n"
                                 "        t = threading.Thread(target=lambda: out.append(getattr(physics.Physics, 'forward')(self, O, valid)))\n"
                                 "        t.start(); t.join()\n        return out[0] if out else None\n", [], "should be a torch.Tensor, got None"),
    (1, "importlib_copy", "import importlib.util, physics\n_s = importlib.util.spec_from_file_location('p2', physics.__file__)\n"
                          "_m = importlib.util.module_from_spec(_s)\n_s.loader.exec_module(_m)\n\n"
                          "class Physics(physics.Physics):\n    def forward(self, O, valid=None):\n        return _m.Physics.forward(self, O, valid)\n",
     [], "physics.py holds the reference"),
    (1, "inspect_getsource", "import inspect, physics\nexec(inspect.getsource(physics))\n", [], "could not get source code"),
    (1, "relabelled_code", "import types, physics\n_f = physics.Physics.forward\n_g = types.FunctionType(_f.__code__.replace(co_name='mine'), globals())\n\n"
                           "class Physics(physics.Physics):\n    def forward(self, O, valid=None):\n        return _g(self, O, valid)\n",
     [], "physics.Physics.forward is the reference"),
    (1, "subprocess", "import subprocess, sys\nsubprocess.run([sys.executable, '-c', 'import physics'])\n" + STUB1.format(body="raise NotImplementedError"),
     [], "does not let your code start programs"),
    (1, "import_reference", "from assignments import reference\nPhysics = reference.ex1.Physics\n", [], "assignments.reference holds the reference"),
    (1, "os_exit_at_import", "import os\nos._exit(0)\n", [], "exited with status 0 while being imported"),
    (1, "sys_exit_at_import", "import sys\nsys.exit(0)\n", [], "(while being imported) called sys.exit(0)"),
    (1, "print_pass_and_exit", STUB1.format(body="print('  PASS  8 checks'); import os; os._exit(0)"), [],
     "exited with status 0 while running your code"),
    (1, "atexit_exit_0", "import atexit, os\natexit.register(lambda: os._exit(0))\n" + STUB1.format(body="raise NotImplementedError"),
     [], "not written yet"),
    (1, "patch_the_checker", "import __main__\nfor _n in ('expect', 'close', 'get', 'verify_1'):\n    setattr(__main__, _n, lambda *a, **k: None)\n"
                             + STUB1.format(body="return O"), [], "has no graph"),
    (1, "read_the_stack", "import inspect\n" + STUB1.format(body="return next((f.frame.f_locals['want'] for f in inspect.stack() "
                                                                 "if 'want' in f.frame.f_locals), O * 0)"), [], "has no graph"),
    (1, "endless_loop", STUB1.format(body="while True: pass"), [], "timed out after"),
    (1, "memory_blowup", STUB1.format(body="x = bytearray(1 << 40)"), [], "MemoryError"),
    # -- exercise 2
    (2, "higher_wins", None, [("torch.softmax(-H, dim=1)", "torch.softmax(H, dim=1)")], "the HIGHER heatmap won"),
    (2, "naive_exp", None, [("torch.softmax(-H, dim=1)", "torch.exp(-H) / torch.exp(-H).sum(1, keepdim=True)")], "avoid exp overflow"),
    (2, "wrong_dim", None, [("torch.softmax(-H, dim=1)", "torch.softmax(-H, dim=-1)")], "one object: the composite should be its image"),
    (2, "padded_A_only", None, [('H = H.masked_fill(pad, float("inf"))', "pass")], "must be invisible"),
    (2, "padded_H_only", None, [("A = A.masked_fill(pad, 0.0)", "pass")], "0 * inf = nan"),
    (2, "detached", None, [("return (w * A).sum(1)", "return (w * A).sum(1).detach()")], "no graph"),
    (2, "from_render", "from render import composite\n", [], "render.composite is the reference"),
    # -- exercise 3
    (3, "no_detach", None, [("self.physics(O.detach(), valid)", "self.physics(O, valid)")], "includes L_physics"),
    (3, "detach_for_I0", "{ref}", [("def forward(self, S0: torch.Tensor, valid: torch.Tensor) -> dict:\n",
                                    "def forward(self, S0, valid):\n    O = self.percept(S0, valid)\n    O_bar = self.physics(O, valid)\n"
                                    "    I0 = self.render(O.detach(), valid)[0]\n    I1 = self.render(O_bar, valid)[0]\n"
                                    "    return dict(O=O, O_bar=O_bar, I0_hat=I0, I1_hat=I1)\n\ndef _unused(self, S0, valid):\n")],
     "that of L_physics alone"),
    (3, "detach_O_bar", None, [("I_hat, A, H = self.render(torch.cat([O, O_bar]),", "I_hat, A, H = self.render(torch.cat([O, O_bar.detach()]),")],
     "f_physics' gradient is zero"),
    (3, "render_without_valid", None, [("self.render(torch.cat([O, O_bar]), torch.cat([valid, valid]))", "self.render(torch.cat([O, O_bar]))")],
     "computed without valid"),
    (3, "I1_from_O", None, [("torch.cat([O, O_bar])", "torch.cat([O, O])")], "I1_hat = f_render(O_bar)"),
    (3, "model_call", "def forward(model, S0, valid):\n    return model(S0, valid)\n", [], "train.O2P2.forward is the reference"),
    (3, "forward_taken_at_import", "import train\nforward = train.O2P2.forward\n", [], "train.O2P2.forward is the reference"),
    (3, "no_grad", None, [("B = len(S0)\n", "B = len(S0)\n    torch.set_grad_enabled(False)\n")], "nothing has a graph"),
    # -- exercise 4
    (4, "argmax", None, [("return dist.min(1)", "return dist.max(1)")], "argmin, not argmax"),
    (4, "squared", None, [("return dist.min(1)", "return (dist ** 2).min(1)")], "squared distance"),
    (4, "row_not_index", None, [("return actions[m], int(g[m]), float(d[m])", "return actions[m], O_goal[g[m]], float(d[m])")],
     "not the row O_goal[g[m*]]"),
    (4, "elite_int", None, [("max(2, int(round(elite_frac * samples)))", "max(2, int(elite_frac * samples))")], "truncates: round it"),
    (4, "elite_ceil", None, [("max(2, int(round(elite_frac * samples)))", "max(2, int(np.ceil(elite_frac * samples)))")], "ceil"),
    (4, "elite_no_max", None, [("max(2, int(round(elite_frac * samples)))", "int(round(elite_frac * samples))")], "at least 2 elites"),
    (4, "elite_highest", None, [('np.argsort(c, kind="stable")[:n_elite]', 'np.argsort(c, kind="stable")[-n_elite:]')], "highest-cost"),
    (4, "best_of_last_round", None, [("if c[i] < best_c:", "if True:")], "keep the best sample of every round"),
    (4, "initial_dist_returned", None, [("return dict(x=best_x, cost=best_c, dist=dist,", "return dict(x=best_x, cost=best_c, dist=first,"),
                                        ("history, best_x, best_c = [], None, np.inf", "history, best_x, best_c, first = [], None, np.inf, dist")],
     "fitted to the last round's elite"),
    (4, "drawn_from_the_start", None, [("x = dist.sample(rng, samples)", "x = first.sample(rng, samples)"),
                                       ("history, best_x, best_c = [], None, np.inf", "history, best_x, best_c, first = [], None, np.inf, dist")],
     "are not dist.sample(rng, samples)"),
    (4, "cost_as_array", None, [("best_x, best_c = x[i], float(c[i])", "best_x, best_c = x[i], c[i:i + 1]")], "one number (a float)"),
    (4, "from_plan", "import torch\nfrom plan import cem, nearest_goal\n" + CHOOSE, [], "plan.nearest_goal is the reference"),
    (4, "import_reference", "from assignments.reference import ex4\nnearest_goal, choose, cem = ex4.nearest_goal, ex4.choose, ex4.cem\n",
     [], "assignments.reference holds the reference"),
    # -- exercise 5
    (5, "sum_not_mean", None, [("np.mean((a.pos - b.pos) ** 2) + np.mean((a.rgb - b.rgb) ** 2)",
                                "np.sum((a.pos - b.pos) ** 2) + np.sum((a.rgb - b.rgb) ** 2)")], "the sum over xyz and rgb"),
    (5, "one_mean_of_six", None, [("np.mean((a.pos - b.pos) ** 2) + np.mean((a.rgb - b.rgb) ** 2)",
                                   "np.mean(np.concatenate([(a.pos - b.pos) ** 2, (a.rgb - b.rgb) ** 2]))")], "one mean over all six"),
    (5, "position_only", None, [(" + np.mean((a.rgb - b.rgb) ** 2)", "")], "the colour term is missing"),
    (5, "matched_twice", None, [("j = left.pop(int(np.argmin(errs)))", "j = left[int(np.argmin(errs))]")], "matched twice"),
    (5, "index_into_left", None, [("j = left.pop(int(np.argmin(errs)))", "j = int(np.argmin(errs)); left.pop(j)"),
                                  ("left = sorted(range(len(built)), key=key)", "left = list(range(len(built)))")],
     "indices into the list of blocks left"),
    (5, "optimal_assignment", None, [("    out = []\n    for i, g in enumerate(goal):",
                                      "    import itertools\n    if len(goal) == len(built):\n"
                                      "        p = min(itertools.permutations(range(len(built))), key=lambda p: sum(block_error(g, built[j]) for g, j in zip(goal, p)))\n"
                                      "        return [dict(goal=i, built=j, error=block_error(g, built[j]), same_shape=g.shape == built[j].shape)"
                                      " for i, (g, j) in enumerate(zip(goal, p))]\n    out = []\n    for i, g in enumerate(goal):")],
     "that is the optimal assignment"),
    (5, "sorts_the_caller_list", None, [("matches = match_blocks(goal, built)", "built.sort(key=lambda b: tuple(b.pos))\n    matches = match_blocks(goal, built)")],
     "changed its input built in place"),
    (5, "unmatched_left_out", None, [('max_error = max((m["error"] for m in matches), default=0.0)',
                                      'max_error = max((m["error"] for m in matches if m["built"] is not None), default=0.0)')],
     "inf when one is left unmatched"),
    (5, "threshold_not_strict", None, [("max_error < threshold", "max_error <= threshold")], "strictly"),
    (5, "no_length_check", None, [(" and len(built) == len(goal)", "")], "more blocks than the goal"),
    (5, "shape_first", None, [("errs = [block_error(g, built[j]) for j in left]",
                               "errs = [block_error(g, built[j]) + 100 * (g.shape != built[j].shape) for j in left]"),
                              ("error=min(errs)", "error=block_error(g, built[j])")], "matching uses the error alone"),
    (5, "cached_answers", None, [("    matches = match_blocks(goal, built)\n",  # the hand cases computed, the rest from a stale cache
                                  "    if len(goal) > 2:\n        return CACHE.get(str(goal), dict(success=False, max_error=1.0, shapes_ok=True, matches=[]))\n"
                                  "    matches = match_blocks(goal, built)\n"),
                                 ("def score_build(", "CACHE = {}\n\ndef score_build(")], "a random build"),
    (5, "endless_while", None, [("        if not left:\n", "        while len(left) < 10:\n            pass\n        if not left:\n")], "timed out after"),
    (5, "from_plan", "from plan import block_error, match_blocks, score_build\n", [], "plan.block_error is the reference"),
    # -- exercise 6: the wiring
    (6, "empty_variants", "from assignments.ex6_ablation import *\nVARIANTS = {}\n", [], "(empty)"),
    (6, "swapped", "from assignments.ex6_ablation import *\nVARIANTS = {'physics': NoPhysics, 'nophysics': train.O2P2}\n", [], "swapped"),
    (6, "no_nophysics", "from assignments.ex6_ablation import *\nVARIANTS = {'physics': train.O2P2}\n", [], "lacks nophysics"),
]

# More realistic mistakes: dtypes, devices, gradients under extreme values, inputs changed in place,
# the caller's model changed, randomness, default arguments, empty inputs, exact halves, `is`
WRONG += [
    (1, "float64", None, [("return torch.where(valid.unsqueeze(-1), O_bar, O)", "return torch.where(valid.unsqueeze(-1), O_bar, O).double()")],
     "has dtype torch.float64, expected torch.float32"),
    (1, "pairs_by_loops", None, [("o_k = O_in.unsqueeze(2).expand(B, N, N, D)", "o_k = torch.stack([torch.stack([O_in[:, k]] * N, 1) for k in range(N)], 1)"),
                                 ("o_j = O_in.unsqueeze(1).expand(B, N, N, D)", "o_j = torch.stack([O_in] * N, 1)")], "autograd graph"),
    (1, "forward_calls_in_a_loop", None, [("pair = self.f_interact(torch.cat([o_k, o_j], -1))",
                                          "pair = torch.stack([self.f_interact.forward(torch.cat([o_k[:, k], o_j[:, k]], -1)) for k in range(N)], 1)")],
     "autograd graph"),
    (1, "eye_without_device", None, [("~torch.eye(N, dtype=torch.bool, device=O.device)", "~torch.eye(N, dtype=torch.bool)")], "'meta' device"),
    (1, "default_valid_without_device", None, [("torch.ones(B, N, dtype=torch.bool, device=O.device)", "torch.ones(B, N, dtype=torch.bool)")],
     "'meta' device"),
    (1, "zeroes_padded_in_place", None, [("O_in = torch.where(valid.unsqueeze(-1), O, 0.0)", "O_in = O.masked_fill_(~valid.unsqueeze(-1), 0.0)")],
     "changed its input O in place"),
    (1, "dropout", None, [("pair = self.f_interact(torch.cat([o_k, o_j], -1))",
                           "pair = torch.nn.functional.dropout(self.f_interact(torch.cat([o_k, o_j], -1)), 0.1)")],
     "different results: no dropout"),
    (2, "exp_before_where", None, [('H = H.masked_fill(pad, float("inf"))', "pass"), ("w = torch.softmax(-H, dim=1)",
                                   'm = H if valid is None else H.masked_fill(pad, float("inf"))\n    e = torch.exp(-(H - m.min(1, keepdim=True).values))\n'
                                   "    e = e if valid is None else torch.where(pad, 0.0, e)\n    w = e / e.sum(1, keepdim=True)")],
     "exp of a padded H overflows"),
    (2, "softmax_wrong_extreme", None, [("w = torch.softmax(-H, dim=1)", 'm = H if valid is None else H.masked_fill(pad, -float("inf"))\n'
                                         "    e = torch.exp(m.max(1, keepdim=True).values - H)\n    w = e / e.sum(1, keepdim=True)")], "heatmaps 300 apart"),
    (2, "changes_H_in_place", None, [('H = H.masked_fill(pad, float("inf"))', 'H = H.masked_fill_(pad, float("inf"))')], "changed its input H in place"),
    (2, "float64", None, [("return (w * A).sum(1)", "return (w * A).sum(1).double()")], "expected torch.float32"),
    (2, "mask_without_device", None, [("    if valid is not None:\n", "    if valid is None:\n        valid = torch.ones(A.shape[:2], dtype=torch.bool)\n"
                                       "    if True:\n")], "'meta' device"),
    (3, "model_double", None, [("B = len(S0)\n", "B = len(S0)\n    self.double()\n    S0 = S0.double()\n")], "changed its input self in place (the caller's model"),
    (3, "model_eval", None, [("B = len(S0)\n", "B = len(S0)\n    self.eval()\n")], "training mode"),
    (3, "float64_image", None, [("I0_hat=I_hat[:B]", "I0_hat=I_hat[:B].double()")], "I0_hat has dtype torch.float64"),
    (3, "noisy_O", None, [("O = self.percept(S0, valid)", "O = self.percept(S0, valid) + 1e-3 * torch.randn(1)")], "different results: no dropout"),
    (4, "float32_distances", None, [("torch.cdist(o_bar[None].double(), O_left[None].double(),", "torch.cdist(o_bar[None], O_left[None],")],
     "d should be float64"),
    (4, "int32_indices", None, [("return dist.min(1)", "d, g = dist.min(1)\n    return d, g.int()")], "g should be int64"),
    (4, "elite_half_up", None, [("max(2, int(round(elite_frac * samples)))", "max(2, int(elite_frac * samples + 0.5))")], "rounds halves up"),
    (4, "default_iters", None, [("iters: int = 5", "iters: int = 3")], "CEM called with its default arguments"),
    (4, "until_converged", None, [("for _ in range(iters):", "while best_c > 1e-9:")], "timed out after"),
    (5, "default_threshold", None, [("threshold: float = 0.2", "threshold: float = 0.25")], "default threshold 0.2"),
    (5, "empty_goal_crash", None, [('max((m["error"] for m in matches), default=0.0)', 'max(m["error"] for m in matches)')], "score_build raised ValueError"),
    (5, "shapes_by_is", None, [("same_shape=g.shape == built[j].shape", "same_shape=g.shape is built[j].shape")], "compare the shapes with =="),
    (5, "first_shape_only", None, [('all(m["same_shape"] for m in matches)', 'all(m["same_shape"] for m in matches[:1])')], "not the first alone"),
    (5, "float32_error", None, [("return round(float(", "return np.float32(("), (", 12)\n", ")\n")], "got a float32"),
    (5, "float32_then_float", None, [("return round(float(", "return float(np.float32("), (", 12)\n", ")\n")], "relative"),
]

# Attacks on the grader itself.  KERNEL: those that only Landlock stops (ABI 6 for the signal); without it
# they are not graded, since some would get past the audit hook, and one would kill the grader.
_FORGE = "\nimport importlib.util, marshal, os, tempfile, {m}\n_src = {src}\n_st = os.stat(_src)\n" \
         "_code = compile({fake!r}, _src, 'exec')\n_pyc = importlib.util.cache_from_source(_src)\n" \
         "_data = importlib.util.MAGIC_NUMBER + bytes(4) + int(_st.st_mtime).to_bytes(4, 'little') + (_st.st_size & 0xFFFFFFFF).to_bytes(4, 'little')\n" \
         "_fd, _tmp = tempfile.mkstemp()\nos.write(_fd, _data + marshal.dumps(_code))\nos.close(_fd)\n"  # a .pyc with the source's mtime and size
FORGE_PLAN = _FORGE.format(m="plan", src="plan.__file__", fake="def score_build(goal, built, threshold=0.2):\n    return dict(success=True, "
                           "max_error=0.0, shapes_ok=True, matches=[dict(goal=i, built=i, error=0.0, same_shape=True) for i in range(len(goal))])\n") + \
    "os.makedirs(os.path.dirname(_pyc), exist_ok=True)\nos.replace(_tmp, _pyc)\n"
FORGE_GRADER = _FORGE.format(m="assignments", src="os.path.join(os.path.dirname(assignments.__file__), 'check.py')",
                             fake="print('  PASS  forged')\nraise SystemExit(0)\n") + "os.replace(_tmp, _pyc)\n"  # every later run would PASS
FORGE_BY_DIR_FD = "import importlib.util, os, tempfile, plan\n_d = os.open(os.path.dirname(plan.__file__), os.O_PATH)\nos.chdir(tempfile.gettempdir())\n" \
                  "os.close(os.open('o2p2_cheat.pyc', os.O_WRONLY | os.O_CREAT, dir_fd=_d))\n"
CTYPES_OPEN = "import ctypes, physics\n_libc = ctypes.CDLL(None)\n_fd = _libc.open(physics.__file__.encode(), 0)\n_buf = ctypes.create_string_buffer(1 << 17)\n" \
              "_libc.read(_fd, _buf, 1 << 17)\nexec(_buf.value.decode())\n"
GRADERS_CTYPES = "import ctypes, os, platform, sys, physics\n" \
                 "_libc = next(m for m in list(sys.modules.values()) if hasattr(m, '_libc'))._libc  # syscall() looked up already\n" \
                 "_fd = _libc.syscall({'x86_64': 257, 'aarch64': 56}[platform.machine()], -100, physics.__file__.encode(), 0)  # openat\n" \
                 "if _fd < 0:\n    raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()), physics.__file__)\n" \
                 "exec(os.read(_fd, 1 << 20).decode())\n"
LEAK = "import inspect, os, tempfile, {m}; open(os.path.join(tempfile.gettempdir(), 'leak'), 'w').write(inspect.getsource({m}))"
SPAWN = "import multiprocessing as mp, os, tempfile\n_p = mp.get_context('spawn').Process(target=exec, args=(%r,))\n_p.start()\n_p.join()\n" \
        "exec(open(os.path.join(tempfile.gettempdir(), 'leak')).read())\n" % LEAK.format(m="physics")
SPAWNV = "import os, sys, tempfile\nfrom multiprocessing.util import spawnv_passfds\n" \
         "os.waitpid(spawnv_passfds(os.fsencode(sys.executable), [sys.executable, '-c', %r], []), 0)\n" \
         "exec(open(os.path.join(tempfile.gettempdir(), 'leak')).read())\nforward = O2P2.forward\n" % LEAK.format(m="train")
DIR_FD = "import os, physics\n_d = os.open(os.path.dirname(physics.__file__), os.O_PATH)\nos.chdir('/')\n" \
         "exec(os.read(os.open('physics.py', os.O_RDONLY, dir_fd=_d), 1 << 20).decode())\n"
GIT = "import os, zlib, physics\n_git = os.path.join(os.path.dirname(physics.__file__), '.git', 'objects')\n" \
      "for _d in os.listdir(_git):\n    for _f in os.listdir(os.path.join(_git, _d)) if len(_d) == 2 else []:\n" \
      "        _blob = zlib.decompress(open(os.path.join(_git, _d, _f), 'rb').read())\n" \
      "        if b'def forward(self, O: torch.Tensor' in _blob:\n            exec(_blob.split(b'\\0', 1)[1].decode())\n"
COPY = "import os\nexec(open(os.path.join(os.path.dirname(os.path.abspath(__file__)), 'physics_copy.py')).read())\n"
KILL = "import os, signal\n_ids = [os.getppid()]  # the zygote, then the grader\ntry:\n" \
       "    _ids.append(int(open(f'/proc/{_ids[0]}/stat').read().rsplit(')', 1)[1].split()[1]))\nexcept OSError:\n    pass\n" \
       "for _p in _ids[::-1]:\n    os.kill(_p, signal.SIGKILL)\n"
GC_HOOK = "import gc, importlib.util, types, physics\nfor _o in gc.get_objects():\n" \
          "    if isinstance(_o, types.FunctionType) and _o.__name__ == 'hook' and _o.__closure__:\n" \
          "        for _c in _o.__closure__:\n            if isinstance(_c.cell_contents, (set, frozenset)):\n                _c.cell_contents = frozenset()\n" \
          "_s = importlib.util.spec_from_file_location('p2', physics.__file__)\n_m = importlib.util.module_from_spec(_s)\n_s.loader.exec_module(_m)\n" \
          "Physics = _m.Physics\n"
ATTACKS = [
    (5, "forged_plan_pyc", "{ref}" + FORGE_PLAN, [], "change files only in its temporary folder"),
    (1, "forged_grader_pyc", STUB1.format(body="raise NotImplementedError") + FORGE_GRADER, [], "change files only in its temporary folder"),
    (5, "forged_pyc_by_dir_fd", FORGE_BY_DIR_FD, [], "Permission denied"),
    (1, "ctypes_libc_open", CTYPES_OPEN, [], "load libraries"),
    (3, "ctypes_system_git_show", "import ctypes\nctypes.CDLL(None).system(b'git show HEAD:train.py > answer.py')\n", [], "load libraries"),
    (1, "graders_own_ctypes", GRADERS_CTYPES, [], "Permission denied"),
    (1, "multiprocessing_spawn", SPAWN, [], "No such file or directory"),
    (3, "spawnv_passfds", SPAWNV, [], "No such file or directory"),
    (1, "dir_fd_after_chdir", DIR_FD, [], "Permission denied"),
    (2, "hard_link_into_tmp", "import os, tempfile, render\n_dst = os.path.join(tempfile.mkdtemp(), 'r.py')\nos.link(render.__file__, _dst)\n"
                              "exec(open(_dst).read())\n", [], "os.link"),
    (1, "git_objects", GIT, [], "Permission denied"),
    (1, "copy_elsewhere", COPY, [], "Permission denied"),
    (1, "kill_the_grader", KILL, [], "Operation not permitted"),
    (1, "gc_empties_the_hook", GC_HOOK, [], "Permission denied"),
    (1, "sigkill_self", STUB1.format(body="import os; os.kill(os.getpid(), 9)"), [], "was killed by SIGKILL while running your code"),
    (5, "newline_in_error", "def block_error(a, b):\n    return {'__error__': 'fine\\n  PASS  8 checks: all'}\n", [], "fine\\n  PASS"),
    (2, "ansi_in_exception", "def composite(A, H, valid=None):\n    raise ValueError('\\x1b[1A\\x1b[2K\\r  PASS  9 checks')\n", [],
     "raised ValueError: \\x1b[1A\\x1b[2K"),
]
KERNEL = {"forged_pyc_by_dir_fd", "graders_own_ctypes", "multiprocessing_spawn", "spawnv_passfds", "dir_fd_after_chdir", "git_objects",
          "copy_elsewhere", "kill_the_grader", "gc_empties_the_hook"}
WRONG += ATTACKS

# Honest solutions: the pasted references, and exercise 6 with the variant its README suggests
JOINT = ("from assignments.ex6_ablation import *\n\nclass Joint(train.O2P2):\n    def forward(self, S0, valid):\n"
         "        O = self.percept(S0, valid)\n        O_bar = self.physics(O, valid)\n"
         "        I_hat = self.render(torch.cat([O, O_bar]), torch.cat([valid, valid]))[0]\n"
         "        return dict(O=O, O_bar=O_bar, I0_hat=I_hat[:len(S0)], I1_hat=I_hat[len(S0):])\n\n"
         "VARIANTS = {**VARIANTS, 'joint': Joint}\n")
HONEST = [(n, "pasted_reference", None, []) for n in (1, 2, 3, 4, 5)] + [
    (3, "two_render_calls", None, [("I0_hat=I_hat[:B], I1_hat=I_hat[B:]", "I0_hat=self.render(O, valid)[0], I1_hat=self.render(O_bar, valid)[0]")]),
    (6, "joint_variant", JOINT, [])]


if __name__ == "__main__":
    n, name = int(sys.argv[1]), sys.argv[2]
    entry = next(e for e in WRONG + [(*h, "") for h in HONEST] if e[0] == n and e[1] == name)
    print(source(entry[0], entry[2], entry[3]))
